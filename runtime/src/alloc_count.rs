//! A counting global allocator for the binary and the tests: the run report's
//! `allocations_after_start` and the no-allocation tests read it. It counts the
//! allocations of the threads that opted in with [`count_this_thread`] — the run's own
//! threads — so an in-process simulator or a test harness does not muddy the figure.
//! Counting is a thread-local flag test and one relaxed atomic add; the allocation itself
//! is the system allocator's.
//!
//! ```ignore
//! #[global_allocator]
//! static ALLOC: runtime::alloc_count::CountingAllocator = runtime::alloc_count::CountingAllocator;
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static INSTALLED: AtomicBool = AtomicBool::new(false);

thread_local! {
    // Const-initialised and without a destructor: safe to touch from inside the allocator.
    static COUNTED: Cell<bool> = const { Cell::new(false) };
}

/// From now on, this thread's allocations are counted.
pub fn count_this_thread() {
    COUNTED.with(|c| c.set(true));
}

/// The system allocator, counting every allocation and reallocation (all threads).
pub struct CountingAllocator;

// SAFETY: every call is forwarded unchanged to `System`; the counters are plain atomics.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: `ptr` came from this allocator (i.e. from System) with `layout`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
}

fn count() {
    if COUNTED.try_with(Cell::get).unwrap_or(false) {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
    if !INSTALLED.load(Ordering::Relaxed) {
        INSTALLED.store(true, Ordering::Relaxed);
    }
}

/// Allocations this thread made inside `f` (counting it only for the duration), as the
/// no-allocation tests measure a call; needs [`CountingAllocator`] installed. Other counted
/// threads running meanwhile would add to it.
pub fn allocations_in(f: impl FnOnce()) -> u64 {
    let was = COUNTED.with(Cell::get);
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    COUNTED.with(|c| c.set(true));
    f();
    COUNTED.with(|c| c.set(was));
    ALLOCATIONS.load(Ordering::Relaxed) - before
}

/// Allocations so far by the counted threads, or `None` when [`CountingAllocator`] is not the
/// global allocator (nothing to count with).
pub fn allocations() -> Option<u64> {
    INSTALLED
        .load(Ordering::Relaxed)
        .then(|| ALLOCATIONS.load(Ordering::Relaxed))
}
