//! Two-way fork/join on a persistent helper thread that allocates nothing per call.
//!
//! Why not rayon or gemm's threading: measured here with a counting allocator, `rayon::join`
//! from outside its pool allocates now and then (158 times per 10 000 calls: its injector
//! queue grows in blocks) and `gemm` allocates its packing buffer on every call (1 per call,
//! 2 with two threads). A robot computer's hot path must not allocate, and its CPU has few
//! big cores, so kernels split their work in two: the caller runs one half, a helper thread
//! (started on first use) the other.
//!
//! Only one join runs at a time; a join that finds the helper busy (nested or concurrent
//! callers) runs both halves itself, so it can never deadlock. A caller that finishes its
//! half before the helper has *started* the other takes that half back and runs it too: on
//! a machine whose other core is busy, the helper may not be scheduled for milliseconds.

use std::any::Any;
use std::cell::UnsafeCell;
use std::ops::Range;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};
use std::thread::{self, Thread};

const IDLE: u8 = 0;
const READY: u8 = 1;
const DONE: u8 = 2;
/// The helper took the job (a caller can no longer take it back).
const RUNNING: u8 = 3;
/// Spins before parking: kernels run back to back, and a wake-up costs tens of µs.
const SPIN: u32 = 20_000;

/// A type-erased `FnOnce` living on the caller's stack for the duration of one join.
struct JobRef {
    data: *const (),
    call: unsafe fn(*const ()) -> Option<Box<dyn Any + Send>>,
}

struct Helper {
    /// Set once the helper thread has finished its own start-up allocations.
    started: AtomicBool,
    busy: AtomicBool,
    state: AtomicU8,
    job: UnsafeCell<Option<JobRef>>,
    caller: UnsafeCell<Option<Thread>>,
    thread: OnceLock<Thread>,
}

// SAFETY: `job` and `caller` are written only by the caller that won `busy`, before the
// Release store of READY, and read by the helper after its Acquire load of READY; the caller
// reads nothing back until the helper's Release store of DONE.
unsafe impl Sync for Helper {}

static HELPER: OnceLock<&'static Helper> = OnceLock::new();

fn helper() -> &'static Helper {
    HELPER.get_or_init(|| {
        let h: &'static Helper = Box::leak(Box::new(Helper {
            started: AtomicBool::new(false),
            busy: AtomicBool::new(false),
            state: AtomicU8::new(IDLE),
            job: UnsafeCell::new(None),
            caller: UnsafeCell::new(None),
            thread: OnceLock::new(),
        }));
        let t = thread::Builder::new()
            .name("midmoe-kernel-helper".into())
            .spawn(move || helper_loop(h))
            .expect("cannot start the kernel helper thread");
        let _ = h.thread.set(t.thread().clone());
        while !h.started.load(Ordering::Acquire) {
            thread::yield_now();
        }
        h
    })
}

fn wait_for(state: &AtomicU8, want: u8) {
    for _ in 0..SPIN {
        if state.load(Ordering::Acquire) == want {
            return;
        }
        std::hint::spin_loop();
    }
    while state.load(Ordering::Acquire) != want {
        thread::park();
    }
}

fn helper_loop(h: &'static Helper) {
    // The thread's handle is built lazily on its first `thread::current()` — which the first
    // `park` makes, allocating (its name). Do it now, before any caller measures anything.
    let _ = thread::current();
    h.started.store(true, Ordering::Release);
    loop {
        wait_for(&h.state, READY);
        if h.state
            .compare_exchange(READY, RUNNING, Ordering::AcqRel, Ordering::Acquire)
            .is_err()
        {
            // The caller took the job back and runs it itself.
            continue;
        }
        // SAFETY: READY was stored (Release) after the job was written; see `Helper`.
        let job = unsafe { (*h.job.get()).take() };
        let caller = unsafe { (*h.caller.get()).clone() };
        let panic = job.and_then(|j| unsafe { (j.call)(j.data) });
        // SAFETY: the caller waits for DONE before reading this slot again.
        unsafe {
            *h.job.get() = panic.map(|p| JobRef {
                data: Box::into_raw(Box::new(p)) as *const (),
                call: noop,
            })
        };
        h.state.store(DONE, Ordering::Release);
        if let Some(c) = caller {
            c.unpark();
        }
    }
}

unsafe fn noop(_: *const ()) -> Option<Box<dyn Any + Send>> {
    None
}

unsafe fn call_once<B: FnOnce()>(data: *const ()) -> Option<Box<dyn Any + Send>> {
    // SAFETY: `data` points at the caller's `UnsafeCell<Option<B>>`, alive until DONE.
    let cell = unsafe { &*(data as *const UnsafeCell<Option<B>>) };
    let f = unsafe { (*cell.get()).take() }?;
    catch_unwind(AssertUnwindSafe(f)).err()
}

/// Runs `a` on this thread and `b` on the helper, returning when both are done. A panic in
/// either is resumed here.
pub fn join<A: FnOnce() + Send, B: FnOnce() + Send>(a: A, b: B) {
    let h = helper();
    if h.busy
        .compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed)
        .is_err()
    {
        a();
        b();
        return;
    }
    let b_cell = UnsafeCell::new(Some(b));
    // SAFETY: we own `busy`; the helper is waiting for READY and touches neither slot yet.
    unsafe {
        *h.job.get() = Some(JobRef {
            data: &b_cell as *const _ as *const (),
            call: call_once::<B>,
        });
        *h.caller.get() = Some(thread::current());
    }
    h.state.store(READY, Ordering::Release);
    if let Some(t) = h.thread.get() {
        t.unpark();
    }
    let a_panic = catch_unwind(AssertUnwindSafe(a)).err();
    if h.state
        .compare_exchange(READY, IDLE, Ordering::Acquire, Ordering::Relaxed)
        .is_ok()
    {
        // The helper has not started `b` (descheduled or parked): run it here. The helper
        // reads the slots only after winning READY → RUNNING, which can no longer happen.
        // SAFETY: we own `busy` and the slots again (state IDLE, see above).
        let b = unsafe {
            *h.job.get() = None;
            *h.caller.get() = None;
            (*b_cell.get()).take()
        };
        let b_panic = b.and_then(|b| catch_unwind(AssertUnwindSafe(b)).err());
        h.busy.store(false, Ordering::Release);
        if let Some(p) = a_panic.or(b_panic) {
            resume_unwind(p);
        }
        return;
    }
    wait_for(&h.state, DONE);
    // SAFETY: DONE was stored (Release) after the helper's last write; it waits for READY.
    let b_panic = unsafe { (*h.job.get()).take() }.map(|j| {
        // SAFETY: the helper boxed the panic payload (see helper_loop).
        *unsafe { Box::from_raw(j.data as *mut Box<dyn Any + Send>) }
    });
    h.state.store(IDLE, Ordering::Relaxed);
    h.busy.store(false, Ordering::Release);
    if let Some(p) = a_panic.or(b_panic) {
        resume_unwind(p);
    }
}

/// A raw output pointer the two halves of a [`join`] share. Sound only where each half
/// writes parts the other never touches (every user claims disjoint tiles, channels or
/// blocks through an atomic counter and says so at its use).
#[derive(Clone, Copy)]
pub(crate) struct SharedMut(pub(crate) *mut f32);
// SAFETY: see the type's contract; the pointer itself is just an address.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

impl SharedMut {
    // A method, not `.0`: closures must capture the `Sync` wrapper, not the raw field.
    pub(crate) fn ptr(self) -> *mut f32 {
        self.0
    }
}

/// Work items `0..n` that the two halves of a [`join`] claim from opposite ends: half 0 the
/// lowest unclaimed, half 1 the highest. Each half's items stay contiguous (they meet once,
/// wherever the faster half got to), so neighbouring items that share cache lines of the
/// output (a panel's last columns, the next one's first) are written by one core: taken
/// alternately from one counter, every boundary line went back and forth between cores.
pub(crate) struct TwoEnded {
    /// Low 32 bits: the next item from the front; high 32: one past the next from the back.
    ends: AtomicU64,
}

impl TwoEnded {
    /// Items `0..n` (`n` is capped at `u32::MAX`).
    pub(crate) const fn new(n: usize) -> Self {
        let n = if n > u32::MAX as usize {
            u32::MAX as u64
        } else {
            n as u64
        };
        Self {
            ends: AtomicU64::new(n << 32),
        }
    }

    /// The next item of half `h` (0: from the front, otherwise from the back); `None` once
    /// every item is claimed.
    pub(crate) fn claim(&self, h: usize) -> Option<usize> {
        let mut cur = self.ends.load(Ordering::Relaxed);
        loop {
            let (front, back) = (cur & u64::from(u32::MAX), cur >> 32);
            if front >= back {
                return None;
            }
            let (next, item) = if h == 0 {
                (cur + 1, front)
            } else {
                (cur - (1 << 32), back - 1)
            };
            match self
                .ends
                .compare_exchange_weak(cur, next, Ordering::Relaxed, Ordering::Relaxed)
            {
                Ok(_) => return Some(item as usize),
                Err(seen) => cur = seen,
            }
        }
    }

    /// Whether every item is claimed.
    pub(crate) fn done(&self) -> bool {
        let cur = self.ends.load(Ordering::Relaxed);
        cur & u64::from(u32::MAX) >= cur >> 32
    }
}

/// The rows of `need` not yet in `filled` (at most two runs, one on each side), with
/// `filled` grown to cover `need`: for a half that fills its padded input rows as it
/// claims items from its end of a [`TwoEnded`] (its items, so its rows, stay contiguous).
/// Ranges apart from `filled` replace it.
pub(crate) fn rows_to_fill(filled: &mut Range<usize>, need: Range<usize>) -> [Range<usize>; 2] {
    if need.start >= filled.start && need.end <= filled.end {
        return [0..0, 0..0];
    }
    if filled.start >= filled.end || need.end < filled.start || need.start > filled.end {
        *filled = need.clone();
        return [need, 0..0];
    }
    let runs = [
        need.start..filled.start.max(need.start),
        filled.end.min(need.end)..need.end,
    ];
    *filled = filled.start.min(need.start)..filled.end.max(need.end);
    runs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_halves_run_and_see_their_data() {
        let mut v = vec![0u64; 1000];
        for round in 1..=2000u64 {
            let (lo, hi) = v.split_at_mut(500);
            join(
                || lo.iter_mut().for_each(|x| *x += round),
                || hi.iter_mut().for_each(|x| *x += 2 * round),
            );
        }
        let sum: u64 = (1..=2000).sum();
        assert!(v[..500].iter().all(|&x| x == sum));
        assert!(v[500..].iter().all(|&x| x == 2 * sum));
    }

    #[test]
    fn concurrent_and_nested_joins_fall_back_to_inline() {
        let total = std::sync::atomic::AtomicU64::new(0);
        std::thread::scope(|s| {
            for _ in 0..4 {
                s.spawn(|| {
                    for _ in 0..500 {
                        join(
                            || {
                                join(
                                    || {
                                        total.fetch_add(1, Ordering::Relaxed);
                                    },
                                    || {
                                        total.fetch_add(1, Ordering::Relaxed);
                                    },
                                )
                            },
                            || {
                                total.fetch_add(1, Ordering::Relaxed);
                            },
                        );
                    }
                });
            }
        });
        assert_eq!(total.load(Ordering::Relaxed), 4 * 500 * 3);
    }

    #[test]
    fn a_panic_in_the_helper_half_reaches_the_caller() {
        let r = std::panic::catch_unwind(|| join(|| {}, || panic!("boom")));
        assert!(r.is_err());
        // And the helper still works afterwards.
        let mut x = 0;
        join(|| {}, || x = 7);
        assert_eq!(x, 7);
    }

    #[test]
    fn two_ended_claims_each_item_once_and_contiguously() {
        for n in [0usize, 1, 2, 7, 1000] {
            let work = TwoEnded::new(n);
            let mut got = [Vec::new(), Vec::new()];
            let (lo, hi) = got.split_at_mut(1);
            join(
                || lo[0].extend(std::iter::from_fn(|| work.claim(0))),
                || hi[0].extend(std::iter::from_fn(|| work.claim(1))),
            );
            assert!(work.done());
            // Half 0 counts up from 0, half 1 down from n − 1, and together they hold 0..n.
            assert!(got[0].iter().enumerate().all(|(i, &v)| v == i));
            assert!(got[1].iter().enumerate().all(|(i, &v)| v == n - 1 - i));
            assert_eq!(got[0].len() + got[1].len(), n);
        }
    }

    #[test]
    fn rows_to_fill_returns_only_missing_rows() {
        let mut filled = 0..0;
        assert_eq!(rows_to_fill(&mut filled, 4..10), [4..10, 0..0]);
        assert_eq!(filled, 4..10);
        assert_eq!(rows_to_fill(&mut filled, 6..9), [0..0, 0..0]);
        assert_eq!(rows_to_fill(&mut filled, 8..14), [8..8, 10..14]);
        assert_eq!(rows_to_fill(&mut filled, 1..6), [1..4, 6..6]);
        assert_eq!(filled, 1..14);
        // Apart from what is filled: the new range replaces it.
        assert_eq!(rows_to_fill(&mut filled, 20..24), [20..24, 0..0]);
        assert_eq!(filled, 20..24);
    }
}
