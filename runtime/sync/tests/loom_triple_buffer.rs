//! Exhaustive interleavings of the triple buffer under loom (`--cfg loom`, see
//! scripts/test.sh): the reader never sees a torn value or one older than it has already
//! seen, it sees the last value once the writer is done, and every payload is dropped
//! exactly once.
//!
//! Bound: none. These models are small enough to explore exhaustively (every interleaving,
//! no preemption bound): about 34 000 executions in all, a few seconds in release. Measured
//! executions per preemption bound for 4 publishes × 4 reads: 2 542 (LOOM_MAX_PREEMPTIONS=3),
//! 5 937 (4), 12 098 (5), 31 617 (unbounded). If the models grow, bound them with
//! `LOOM_MAX_PREEMPTIONS=3`, which still finds every ordering bug seeded while writing them
//! (a Relaxed publish swap, an Acquire-only update swap, a writer keeping the published slot).
#![cfg(loom)]

use std::sync::Mutex;

use loom::sync::Arc;
use loom::sync::atomic::{AtomicUsize, Ordering};
use loom::thread;
use midmoe_sync::triple_buffer;

/// Writes `seq` into both fields of the writer's slot with a scheduling point in between,
/// so a reader given a half-written slot would see the two fields differ.
fn write_in_two_steps(w: &mut midmoe_sync::Writer<[u64; 2]>, seq: u64, step: &AtomicUsize) {
    w.input()[0] = seq;
    step.fetch_add(1, Ordering::Relaxed);
    w.input()[1] = seq;
    w.publish();
}

fn check(value: &[u64; 2], seen: &mut u64) {
    assert_eq!(value[0], value[1], "torn value {value:?}");
    assert!(value[0] >= *seen, "went back from {seen} to {}", value[0]);
    *seen = value[0];
}

fn publishes_against_reads(publishes: u64, reads: usize) {
    loom::model(move || {
        let (mut w, mut r) = triple_buffer(&[0u64; 2]);
        let step = Arc::new(AtomicUsize::new(0));
        let writer_step = Arc::clone(&step);
        let writer = thread::spawn(move || {
            for seq in 1..=publishes {
                write_in_two_steps(&mut w, seq, &writer_step);
            }
        });
        let mut seen = 0;
        for i in 0..reads {
            // Mix the two ways of reading.
            if i % 2 == 0 {
                check(r.read(), &mut seen);
            } else {
                let had = r.has_update();
                let took = r.update();
                assert!(!had || took, "has_update said yes, update took nothing");
                check(r.output(), &mut seen);
            }
        }
        writer.join().unwrap();
        check(r.read(), &mut seen);
        assert_eq!(
            seen, publishes,
            "the last value is visible after the writer is done"
        );
        assert!(!r.update(), "nothing newer than the last value");
    });
}

#[test]
fn two_publishes_against_three_reads() {
    publishes_against_reads(2, 3);
}

#[test]
fn three_publishes_against_two_reads() {
    publishes_against_reads(3, 2);
}

#[test]
fn three_publishes_against_three_reads() {
    publishes_against_reads(3, 3);
}

#[test]
fn four_publishes_against_four_reads() {
    publishes_against_reads(4, 4);
}

/// A payload that logs its id when dropped; clones get fresh ids.
struct Tracked {
    id: u64,
    ids: std::sync::Arc<Ids>,
}

#[derive(Default)]
struct Ids {
    next: std::sync::atomic::AtomicU64,
    dropped: Mutex<Vec<u64>>,
}

impl Tracked {
    fn new(ids: &std::sync::Arc<Ids>) -> Self {
        Self {
            id: ids.next.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            ids: std::sync::Arc::clone(ids),
        }
    }
}

impl Clone for Tracked {
    fn clone(&self) -> Self {
        Self::new(&self.ids)
    }
}

impl Drop for Tracked {
    fn drop(&mut self) {
        self.ids.dropped.lock().unwrap().push(self.id);
    }
}

#[test]
fn every_payload_is_dropped_exactly_once() {
    loom::model(|| {
        let ids = std::sync::Arc::new(Ids::default());
        let initial = Tracked::new(&ids);
        let (mut w, mut r) = triple_buffer(&initial);
        drop(initial);
        let writer_ids = std::sync::Arc::clone(&ids);
        let writer = thread::spawn(move || {
            for _ in 0..2 {
                w.write(Tracked::new(&writer_ids));
            }
            // The writer end is dropped here, possibly before the reader's.
        });
        r.update();
        let _ = r.output().id;
        writer.join().unwrap();
        r.update();
        drop(r);
        let created = ids.next.load(std::sync::atomic::Ordering::Relaxed);
        let mut dropped = ids.dropped.lock().unwrap().clone();
        dropped.sort_unstable();
        assert_eq!(
            dropped,
            (0..created).collect::<Vec<_>>(),
            "each id dropped once"
        );
        // 1 initial + 3 slot clones + 2 written.
        assert_eq!(created, 6);
    });
}
