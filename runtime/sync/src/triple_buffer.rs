//! A wait-free single-producer / single-consumer "latest value" handoff of preallocated
//! payloads: the writer publishes whole values, the reader takes the newest one whenever it
//! looks, and neither ever waits for the other, allocates or locks.
//!
//! Three slots, each owned by exactly one party at any time: the writer's *input*, the
//! reader's *output*, and the shared *back* slot in between. Publishing swaps input and back;
//! updating swaps output and back. One atomic byte holds the back slot's index plus a
//! "dirty" bit saying it holds a value the reader has not taken yet.
//!
//! The slots are recycled: after [`Writer::publish`], [`Writer::input`] is a slot holding an
//! *older* value (whatever was there before), not a copy of the one just published. Writers
//! that fill the payload in place must overwrite every field they use on every publish.

use std::cell::Cell;
use std::marker::PhantomData;

use crate::{Arc, AtomicU8, Ordering, UnsafeCell};

/// Low two bits of the shared byte: the back slot's index (0..=2).
const INDEX_MASK: u8 = 0b011;
/// Set by the writer when it publishes, cleared by the reader when it takes the value.
const DIRTY: u8 = 0b100;

struct Shared<T> {
    slots: [UnsafeCell<T>; 3],
    /// Back slot index | DIRTY.
    back: AtomicU8,
}

// SAFETY: the index protocol gives each slot exactly one owner (writer, reader or "back",
// which neither touches) at any time, and ownership changes only through AcqRel swaps of
// `back`, so a slot is never accessed from two threads at once. Values move between threads,
// hence `T: Send`; they are never shared, so `T: Sync` is not needed.
unsafe impl<T: Send> Sync for Shared<T> {}

/// The producing end. Send (when `T: Send`), not Clone: there is one writer.
///
/// ```
/// let (mut w, mut r) = midmoe_sync::triple_buffer(&[0u64; 4]);
/// std::thread::spawn(move || w.write([7; 4])).join().unwrap();
/// assert_eq!(r.read(), &[7; 4]);
/// // Both ends are Send (the Reader's compile-fail check below fails only for Sync).
/// fn send<S: Send>() {}
/// send::<midmoe_sync::Reader<u32>>();
/// send::<midmoe_sync::Writer<u32>>();
/// ```
pub struct Writer<T> {
    shared: Arc<Shared<T>>,
    input: u8,
    /// Not Sync: one thread drives each end.
    _not_sync: PhantomData<Cell<()>>,
}

/// The consuming end. Send (when `T: Send`), not Clone: there is one reader. Not Sync, since
/// `output(&self)` hands out `&T` and `T` need not be Sync:
///
/// ```compile_fail
/// fn sync<S: Sync>() {}
/// sync::<midmoe_sync::Reader<u32>>();
/// ```
pub struct Reader<T> {
    shared: Arc<Shared<T>>,
    output: u8,
    _not_sync: PhantomData<Cell<()>>,
}

/// A triple buffer whose three slots start as clones of `initial`. The only clones (and the
/// only allocations) are made here; nothing after this allocates.
pub fn triple_buffer<T: Clone + Send>(initial: &T) -> (Writer<T>, Reader<T>) {
    // Writer owns slot 0, reader slot 1, back is slot 2 (clean: nothing published yet).
    let shared = Arc::new(Shared {
        slots: [
            UnsafeCell::new(initial.clone()),
            UnsafeCell::new(initial.clone()),
            UnsafeCell::new(initial.clone()),
        ],
        back: AtomicU8::new(2),
    });
    let writer = Writer {
        shared: Arc::clone(&shared),
        input: 0,
        _not_sync: PhantomData,
    };
    let reader = Reader {
        shared,
        output: 1,
        _not_sync: PhantomData,
    };
    (writer, reader)
}

impl<T: Send> Writer<T> {
    /// The slot the writer owns; fill it in place, then [`publish`](Self::publish). After a
    /// publish it holds an old value (see the module docs).
    #[inline]
    pub fn input(&mut self) -> &mut T {
        let ptr = self.shared.slots[usize::from(self.input)].with_mut(|p| p);
        // SAFETY: the writer owns slot `input` exclusively until it swaps it into `back`
        // (publish takes `&mut self`, so this borrow has ended by then); the Acquire half of
        // that earlier swap made the reader's last accesses to it happen-before ours.
        unsafe { &mut *ptr }
    }

    /// Makes the input slot the latest value; the writer gets the old back slot as its new
    /// input. Wait-free: one atomic swap.
    #[inline]
    pub fn publish(&mut self) {
        // Mark the end of our writes for loom's access tracking (no-op otherwise).
        self.shared.slots[usize::from(self.input)].with_mut(|_| ());
        // Release: our writes to the input slot happen-before the reader's Acquire swap that
        // takes it. Acquire: the slot we get back may be one the reader just handed back
        // (its output), so its reads of it happen-before our coming writes.
        let old = self.shared.back.swap(self.input | DIRTY, Ordering::AcqRel);
        self.input = old & INDEX_MASK;
    }

    /// `*input() = value; publish()`. The old value in the slot is dropped here.
    #[inline]
    pub fn write(&mut self, value: T) {
        *self.input() = value;
        self.publish();
    }
}

impl<T: Send> Reader<T> {
    /// Whether a value newer than [`output`](Self::output) has been published. A hint: the
    /// answer can go from false to true at any moment (never back, until `update`).
    #[inline]
    pub fn has_update(&self) -> bool {
        // Relaxed: this only decides whether to swap; the swap itself synchronises.
        self.shared.back.load(Ordering::Relaxed) & DIRTY != 0
    }

    /// Takes the latest published value if there is one the reader has not taken; returns
    /// whether it did. Wait-free: one load, at most one swap.
    #[inline]
    pub fn update(&mut self) -> bool {
        if !self.has_update() {
            return false;
        }
        // Mark the end of our reads of the output slot for loom (no-op otherwise).
        self.shared.slots[usize::from(self.output)].with(|_| ());
        // Only the reader clears DIRTY, so having seen it set it is still set now.
        // Acquire: the writer's writes to the slot we take happen-before our reads.
        // Release: our reads of the slot we hand back happen-before the writer's Acquire
        // swap that gets it, so it never overwrites a value we are still reading.
        let old = self.shared.back.swap(self.output, Ordering::AcqRel);
        debug_assert!(old & DIRTY != 0, "only the reader clears the dirty bit");
        self.output = old & INDEX_MASK;
        true
    }

    /// The value taken by the last [`update`](Self::update) (the initial value until then).
    #[inline]
    pub fn output(&self) -> &T {
        let ptr = self.shared.slots[usize::from(self.output)].with(|p| p);
        // SAFETY: the reader owns slot `output` exclusively until `update` (which takes
        // `&mut self`, ending this borrow) swaps it into `back`; the writer's writes to it
        // happen-before this through the Acquire half of the swap that gave it to us.
        unsafe { &*ptr }
    }

    /// `update(); output()`: the latest value.
    #[inline]
    pub fn read(&mut self) -> &T {
        self.update();
        self.output()
    }
}

impl<T> std::fmt::Debug for Writer<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Writer")
            .field("input", &self.input)
            .finish_non_exhaustive()
    }
}

impl<T> std::fmt::Debug for Reader<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Reader")
            .field("output", &self.output)
            .finish_non_exhaustive()
    }
}

#[cfg(all(test, not(loom)))]
mod tests {
    use super::*;

    #[test]
    fn reader_sees_initial_until_first_publish() {
        let (mut w, mut r) = triple_buffer(&7u32);
        assert!(!r.has_update());
        assert!(!r.update());
        assert_eq!(*r.output(), 7);
        *w.input() = 8;
        assert!(!r.has_update(), "unpublished writes are invisible");
        w.publish();
        assert!(r.has_update());
        assert_eq!(*r.read(), 8);
        assert!(!r.has_update());
    }

    #[test]
    fn latest_value_wins() {
        let (mut w, mut r) = triple_buffer(&0u32);
        for v in 1..=5 {
            w.write(v);
        }
        assert!(r.update());
        assert_eq!(*r.output(), 5);
        assert!(!r.update(), "the value is taken once");
        assert_eq!(*r.output(), 5, "output stays until the next update");
    }

    #[test]
    fn input_after_publish_holds_an_old_value() {
        // The documented recycling: a fresh input slot is not a copy of the last publish.
        let (mut w, mut r) = triple_buffer(&0u32);
        w.write(1);
        assert_eq!(*w.input(), 0);
        r.update();
        w.write(2);
        assert_eq!(*w.input(), 0, "got the reader's old output slot back");
    }

    #[test]
    fn alternating_publish_and_update_cycles_all_slots() {
        let (mut w, mut r) = triple_buffer(&0u64);
        for v in 1..=100 {
            *w.input() = v;
            w.publish();
            assert_eq!(*r.read(), v);
        }
    }

    #[test]
    fn ends_are_send() {
        fn send<S: Send>(_: &S) {}
        let (w, r) = triple_buffer(&vec![0.0f32; 4]);
        send(&w);
        send(&r);
    }
}
