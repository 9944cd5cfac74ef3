//! A simulated clock that advances only when every participating thread waits on it: the
//! lockstep mode's clock, where an outcome may depend on seeds only, never on how fast the
//! machine is. A thread that is computing holds simulated time still; once every
//! participant sleeps, time jumps to the earliest deadline and exactly the threads due then
//! run. [`SimClock`](crate::clock::SimClock), by contrast, lets any thread's sleep push time
//! forward for all.
//!
//! Each thread that takes part holds a [`Participant`] (from [`LockstepClock::join`]) for as
//! long as it uses the clock; dropping it leaves, so a thread that ends never stalls the
//! others. A sleep from a thread that is not a participant returns at once without moving
//! time, since time could not wait for it.
//!
//! This is the primitive only: the run's threads do not use it yet.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use crate::clock::Clock;

#[derive(Debug)]
struct State {
    /// Threads that take part.
    participants: usize,
    /// The participants asleep: (ticket, deadline).
    waiting: Vec<(u64, u64)>,
    next_ticket: u64,
}

#[derive(Debug)]
struct Shared {
    now: AtomicU64,
    state: Mutex<State>,
    wake: Condvar,
}

/// The lockstep clock; cheap to clone (the clones share one time).
#[derive(Debug, Clone)]
pub struct LockstepClock {
    shared: Arc<Shared>,
}

/// One thread's membership of a [`LockstepClock`]; leaves on drop. It stays on the thread
/// that joined (not `Send`): membership is that thread's.
#[derive(Debug)]
pub struct Participant {
    clock: LockstepClock,
    _this_thread: std::marker::PhantomData<*const ()>,
}

thread_local! {
    /// How many lockstep memberships this thread holds (a sleep from a thread with none
    /// could never be waited for).
    static JOINED: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

impl LockstepClock {
    /// A clock at `start_ns` with no participant yet.
    pub fn new(start_ns: u64) -> Self {
        Self {
            shared: Arc::new(Shared {
                now: AtomicU64::new(start_ns),
                state: Mutex::new(State {
                    participants: 0,
                    waiting: Vec::new(),
                    next_ticket: 0,
                }),
                wake: Condvar::new(),
            }),
        }
    }

    /// Makes the calling thread a participant until the guard drops. Time cannot advance
    /// while this thread is awake.
    pub fn join(&self) -> Participant {
        self.lock().participants += 1;
        JOINED.with(|j| j.set(j.get() + 1));
        Participant {
            clock: self.clone(),
            _this_thread: std::marker::PhantomData,
        }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A participant that panicked still runs its guard's drop; the state stays whole.
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// If every participant waits, moves time to the earliest deadline and releases every
    /// waiter due then.
    fn advance_if_all_wait(&self, s: &mut State) {
        if s.participants == 0 || s.waiting.len() < s.participants {
            return;
        }
        let Some(next) = s.waiting.iter().map(|w| w.1).min() else {
            return;
        };
        let now = self.shared.now.load(Ordering::Acquire).max(next);
        self.shared.now.store(now, Ordering::Release);
        s.waiting.retain(|w| w.1 > now);
        self.shared.wake.notify_all();
    }
}

impl Drop for Participant {
    fn drop(&mut self) {
        JOINED.with(|j| j.set(j.get().saturating_sub(1)));
        let mut s = self.clock.lock();
        s.participants = s.participants.saturating_sub(1);
        self.clock.advance_if_all_wait(&mut s);
    }
}

impl Clock for LockstepClock {
    fn now_ns(&self) -> u64 {
        self.shared.now.load(Ordering::Acquire)
    }

    fn sleep_until(&self, deadline_ns: u64) {
        if deadline_ns <= self.now_ns() || JOINED.with(|j| j.get()) == 0 {
            return;
        }
        let mut s = self.lock();
        let ticket = s.next_ticket;
        s.next_ticket += 1;
        s.waiting.push((ticket, deadline_ns));
        self.advance_if_all_wait(&mut s);
        // Released when an advance removes this ticket (its deadline has come).
        while s.waiting.iter().any(|w| w.0 == ticket) {
            s = self.shared.wake.wait(s).unwrap_or_else(|e| e.into_inner());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicBool;
    use std::sync::{Barrier, mpsc};
    use std::time::Duration;

    /// Two participants with different periods, each doing a little real (and randomly
    /// long) work per step: the simulated times at which each wakes are the same in every
    /// run, and a busy thread holds time still.
    #[test]
    fn time_advances_only_when_every_participant_waits() {
        let run = |jitter_seed: u64| {
            let clock = LockstepClock::new(0);
            let (tx, rx) = mpsc::channel();
            // Both take part before either sleeps (a lone participant's time runs freely).
            let joined = Barrier::new(2);
            std::thread::scope(|sc| {
                for (name, period, steps) in [("a", 10u64, 6u64), ("b", 25, 3)] {
                    let (clock, tx, joined) = (clock.clone(), tx.clone(), &joined);
                    sc.spawn(move || {
                        let _me = clock.join();
                        joined.wait();
                        let mut r = jitter_seed ^ period;
                        for k in 1..=steps {
                            // Real work of 0–3 ms: simulated time must not move meanwhile.
                            r = r.wrapping_mul(6364136223846793005).wrapping_add(1);
                            let before = clock.now_ns();
                            std::thread::sleep(Duration::from_micros((r >> 33) % 3000));
                            assert_eq!(
                                clock.now_ns(),
                                before,
                                "{name}: time moved while it worked"
                            );
                            clock.sleep_until(k * period);
                            tx.send((clock.now_ns(), name)).unwrap();
                        }
                    });
                }
            });
            drop(tx);
            let mut wakes: Vec<(u64, &str)> = rx.iter().collect();
            // Two threads due at one instant may report in either order: the set per
            // instant is what must not change.
            wakes.sort();
            wakes
        };
        let first = run(1);
        assert_eq!(
            first,
            vec![
                (10, "a"),
                (20, "a"),
                (25, "b"),
                (30, "a"),
                (40, "a"),
                (50, "a"),
                (50, "b"),
                (60, "a"),
                (75, "b"),
            ]
        );
        for seed in 2..5 {
            assert_eq!(run(seed), first, "seed {seed}");
        }
    }

    /// A participant that leaves (ends) lets the others' time go on; a thread that never
    /// joined cannot move time.
    #[test]
    fn leaving_releases_the_others_and_strangers_cannot_move_time() {
        let clock = LockstepClock::new(100);
        clock.sleep_until(1_000);
        assert_eq!(
            clock.now_ns(),
            100,
            "a non-participant's sleep moves nothing"
        );
        let joined = Barrier::new(2);
        let left = AtomicBool::new(false);
        let (joined, left) = (&joined, &left);
        std::thread::scope(|sc| {
            let c = clock.clone();
            let waiter = sc.spawn(move || {
                let _me = c.join();
                joined.wait();
                c.sleep_until(500);
                // Time could move only once the other participant had gone.
                (c.now_ns(), left.load(Ordering::SeqCst))
            });
            let c = clock.clone();
            sc.spawn(move || {
                let me = c.join();
                joined.wait();
                std::thread::sleep(Duration::from_millis(20));
                assert_eq!(c.now_ns(), 100, "time moved while a participant was awake");
                left.store(true, Ordering::SeqCst);
                drop(me);
            });
            assert_eq!(waiter.join().unwrap(), (500, true));
        });
    }
}
