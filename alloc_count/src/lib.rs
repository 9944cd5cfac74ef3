//! A counting global allocator: the system allocator, plus two counters that the
//! no-allocation tests and the run report's `allocations_after_start` read.
//!
//! - [`all_allocations`]: every thread's allocations. For a binary without a test harness
//!   (libtest's own threads allocate now and then), where every thread is the test's.
//! - [`allocations`] / [`allocations_in`]: only the threads that opted in, with
//!   [`count_this_thread`] or for the length of [`allocations_in`] — the run's own threads,
//!   or one test among others running in parallel — so a test harness or an in-process
//!   simulator does not muddy the figure.
//!
//! Both count allocations and reallocations (not frees). Counting costs a thread-local flag
//! test and one or two relaxed atomic adds; the allocation itself is the system
//! allocator's. The counters only move when [`CountingAllocator`] is the global allocator:
//!
//! ```ignore
//! #[global_allocator]
//! static ALLOC: midmoe_alloc_count::CountingAllocator = midmoe_alloc_count::CountingAllocator;
//! ```
//!
//! The crate needs `std`: the system allocator and the per-thread flag are std's.
#![warn(missing_docs)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Allocations by every thread.
static ALL: AtomicU64 = AtomicU64::new(0);
/// Allocations by the threads whose `COUNTED` flag was set.
static COUNTED_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static INSTALLED: AtomicBool = AtomicBool::new(false);

thread_local! {
    // Const-initialised and without a destructor: safe to touch from inside the allocator.
    static COUNTED: Cell<bool> = const { Cell::new(false) };
}

/// The system allocator, counting every allocation and reallocation; install it with
/// `#[global_allocator]`.
pub struct CountingAllocator;

// SAFETY: every call is forwarded unchanged to `System`; the counters are plain atomics and
// a const thread local without a destructor, none of which allocates.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: forwarded with the caller's layout, under the caller's contract.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: `ptr` came from this allocator, i.e. from `System`, with `layout`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as for `realloc`.
        unsafe { System.dealloc(ptr, layout) }
    }
}

fn count() {
    ALL.fetch_add(1, Ordering::Relaxed);
    // try_with: the allocator also runs while a thread's locals are torn down.
    if COUNTED.try_with(Cell::get).unwrap_or(false) {
        COUNTED_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
    if !INSTALLED.load(Ordering::Relaxed) {
        INSTALLED.store(true, Ordering::Relaxed);
    }
}

/// From now on, this thread's allocations count in [`allocations`] (for the rest of the
/// thread's life: there is no opting out, except around [`allocations_in`]).
pub fn count_this_thread() {
    COUNTED.with(|c| c.set(true));
}

/// Allocations so far by the threads that opted in, or `None` when [`CountingAllocator`] is
/// not the global allocator (it has never been called, so there is nothing to count with).
pub fn allocations() -> Option<u64> {
    INSTALLED
        .load(Ordering::Relaxed)
        .then(|| COUNTED_ALLOCATIONS.load(Ordering::Relaxed))
}

/// Allocations this thread made inside `f`, counting the thread only for the duration (it
/// is left as it was before). Needs [`CountingAllocator`] installed, or it is always 0 —
/// so pair a zero expectation with a control that expects a count. Other threads that count
/// and run meanwhile add to it.
pub fn allocations_in(f: impl FnOnce()) -> u64 {
    let was = COUNTED.with(Cell::get);
    let before = COUNTED_ALLOCATIONS.load(Ordering::Relaxed);
    COUNTED.with(|c| c.set(true));
    f();
    COUNTED.with(|c| c.set(was));
    COUNTED_ALLOCATIONS.load(Ordering::Relaxed) - before
}

/// Allocations so far by every thread, counted or not; 0 when [`CountingAllocator`] is not
/// the global allocator (so pair a zero expectation with a control that expects a count).
pub fn all_allocations() -> u64 {
    ALL.load(Ordering::Relaxed)
}

#[cfg(test)]
mod tests {
    use std::hint::black_box;
    use std::sync::Mutex;

    use super::*;

    #[global_allocator]
    static ALLOC: CountingAllocator = CountingAllocator;

    /// The counters are process-wide and libtest runs tests in parallel: one at a time here.
    static SERIAL: Mutex<()> = Mutex::new(());

    fn serial() -> std::sync::MutexGuard<'static, ()> {
        SERIAL.lock().unwrap_or_else(|e| e.into_inner())
    }

    #[test]
    fn a_counted_allocation_is_counted() {
        let _serial = serial();
        assert!(allocations().is_some(), "installed");
        let n = allocations_in(|| {
            drop(black_box(Box::new(1u64)));
            let mut v: Vec<u8> = black_box(Vec::with_capacity(1));
            v.extend_from_slice(black_box(&[1, 2, 3, 4, 5, 6, 7, 8, 9]));
            drop(black_box(v));
        });
        // The box, the vector, its growth (a reallocation).
        assert_eq!(n, 3);
    }

    #[test]
    fn an_uncounted_thread_is_not_counted() {
        let _serial = serial();
        let counted_before = allocations().unwrap();
        let all_before = all_allocations();
        std::thread::spawn(|| {
            for i in 0..100u64 {
                drop(black_box(Box::new(i)));
            }
        })
        .join()
        .unwrap();
        // This thread, outside `allocations_in` (it was left as it was), neither.
        assert_eq!(allocations_in(|| {}), 0);
        drop(black_box(Box::new(0u64)));
        assert_eq!(allocations().unwrap(), counted_before);
        // The global count saw them all.
        assert!(all_allocations() >= all_before + 101);
    }

    #[test]
    fn a_thread_that_opts_in_is_counted_until_it_ends() {
        let _serial = serial();
        let before = allocations().unwrap();
        std::thread::spawn(|| {
            count_this_thread();
            for i in 0..10u64 {
                drop(black_box(Box::new(i)));
            }
        })
        .join()
        .unwrap();
        assert!(allocations().unwrap() >= before + 10);
    }
}
