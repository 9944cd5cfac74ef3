//! The triple buffer allocates nothing after construction: a counting global allocator
//! around input/publish/write/update/read/has_update, on one thread and on two.
//!
//! Every thread's allocations count, so this binary has no test harness: libtest's own
//! threads allocate now and then and would make the count noisy (the house pattern, as in
//! models/tests/no_alloc.rs).
#![cfg_attr(loom, allow(dead_code, unused_imports))]

use midmoe_alloc_count::{CountingAllocator, all_allocations};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[cfg(not(loom))]
fn main() {
    the_counter_counts();
    one_thread_allocates_nothing();
    two_threads_allocate_nothing();
    println!("triple_buffer_no_alloc: 3 passed, 0 failed");
}

// The loom build runs only the loom models; this binary has nothing to check there.
#[cfg(loom)]
fn main() {}

/// Guards against a counter that never counts (which would pass the tests below).
#[cfg(not(loom))]
fn the_counter_counts() {
    let before = all_allocations();
    let v = std::hint::black_box(vec![1u8; 64]);
    assert!(
        all_allocations() > before,
        "the counting allocator saw no allocation"
    );
    drop(v);
}

#[cfg(not(loom))]
fn one_thread_allocates_nothing() {
    use midmoe_sync::triple_buffer;

    // An embedding-like payload: a Vec allocated once, filled in place.
    let (mut w, mut r) = triple_buffer(&vec![0.0f32; 512]);
    // A plain array payload, moved in whole by `write`.
    let (mut aw, mut ar) = triple_buffer(&[0u64; 16]);
    let before = all_allocations();
    let mut sum = 0.0f32;
    for k in 0..1_000u32 {
        for (i, x) in w.input().iter_mut().enumerate() {
            *x = (k + i as u32) as f32;
        }
        w.publish();
        assert!(r.has_update());
        assert!(r.update());
        sum += r.output()[1];
        sum += r.read()[2];
        aw.write([u64::from(k); 16]);
        assert_eq!(ar.read()[15], u64::from(k));
    }
    let after = all_allocations();
    std::hint::black_box(sum);
    assert_eq!(after - before, 0, "allocations after construction");
}

#[cfg(not(loom))]
fn two_threads_allocate_nothing() {
    use std::sync::{Arc, Barrier};

    use midmoe_sync::triple_buffer;

    const PUBLISHES: u64 = 100_000;
    let (mut w, mut r) = triple_buffer(&vec![0u64; 256]);
    // ready: both threads started; go: counting began; done: the writer finished.
    let barriers = Arc::new([Barrier::new(2), Barrier::new(2), Barrier::new(2)]);
    let writer_barriers = Arc::clone(&barriers);
    let writer = std::thread::spawn(move || {
        let [ready, go, done] = &*writer_barriers;
        ready.wait();
        go.wait();
        for seq in 1..=PUBLISHES {
            w.input().fill(seq);
            w.publish();
        }
        done.wait();
    });
    let [ready, go, done] = &*barriers;
    ready.wait();
    let before = all_allocations();
    go.wait();
    let mut last = 0;
    while last < PUBLISHES {
        last = r.read()[255];
        std::hint::spin_loop();
    }
    done.wait();
    let after = all_allocations();
    writer.join().unwrap();
    assert_eq!(after - before, 0, "allocations while two threads hand off");
}
