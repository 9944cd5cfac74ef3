//! A simulated clock that advances only when every participating thread waits on it: the
//! lockstep mode's clock, where an outcome may depend on seeds only, never on how fast the
//! machine is. A thread that is computing holds simulated time still; once every
//! participant sleeps, time jumps to the earliest deadline. [`SimClock`](crate::clock::SimClock),
//! by contrast, lets any thread's sleep push time forward for all.
//!
//! Participants due at the same instant run **one at a time, in seat order** (the order
//! they took their seats): each runs until it sleeps again, then the next is released.
//! Two threads that meet at one simulated instant (a producer publishing, a consumer
//! reading) therefore always meet in the same order, whatever the machine's scheduler does:
//! that is what makes a lockstep run reproducible to the bit. Only the threads' start (up
//! to their first sleep) runs in parallel.
//!
//! A thread takes part through a [`Seat`] ([`LockstepClock::seat`], `Send`, so the spawner
//! can reserve it before the thread exists and time cannot run ahead of a thread that has
//! not started) turned into a [`Participant`] on the thread ([`Seat::sit`]); dropping
//! either leaves, so a thread that ends never stalls the others. A sleep from a thread that
//! is not a participant returns at once without moving time, since time could not wait for
//! it. An advance hook ([`LockstepClock::with_advance_hook`]) runs each time time moves,
//! before anyone wakes: the simulated world steps there.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use crate::clock::Clock;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SeatState {
    /// Reserved or running: time cannot move.
    Awake,
    /// Asleep until this instant.
    Asleep(u64),
    /// Left.
    Gone,
}

#[derive(Debug)]
struct State {
    seats: Vec<SeatState>,
}

/// Called with the new time, each time time moves (before any participant wakes).
pub type AdvanceHook = Box<dyn Fn(u64) + Send + Sync>;

struct Shared {
    now: AtomicU64,
    state: Mutex<State>,
    wake: Condvar,
    hook: Option<AdvanceHook>,
}

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared")
            .field("now", &self.now)
            .field("state", &self.state)
            .field("hook", &self.hook.is_some())
            .finish()
    }
}

/// The lockstep clock; cheap to clone (the clones share one time).
#[derive(Debug, Clone)]
pub struct LockstepClock {
    shared: Arc<Shared>,
}

/// A reserved place among the participants, not yet taken by a thread: time cannot move
/// while it is held. Give it to the thread that will use the clock, which calls
/// [`Seat::sit`]; dropping it untaken leaves.
#[derive(Debug)]
pub struct Seat {
    clock: LockstepClock,
    index: usize,
    taken: bool,
}

/// One thread's membership of a [`LockstepClock`]; leaves on drop. It stays on the thread
/// that joined (not `Send`): membership is that thread's.
#[derive(Debug)]
pub struct Participant {
    // Held for its drop (which leaves).
    #[allow(dead_code)]
    seat: Seat,
    _this_thread: std::marker::PhantomData<*const ()>,
}

thread_local! {
    /// The seat this thread sits in, per clock (a sleep from a thread with none could never
    /// be waited for).
    static SEATS: std::cell::RefCell<Vec<(usize, usize)>> = const { std::cell::RefCell::new(Vec::new()) };
}

fn clock_id(shared: &Arc<Shared>) -> usize {
    Arc::as_ptr(shared) as usize
}

impl LockstepClock {
    /// A clock at `start_ns` with no participant yet.
    pub fn new(start_ns: u64) -> Self {
        Self::build(start_ns, None)
    }

    /// A clock at `start_ns` that calls `hook(now)` each time time moves, before any
    /// participant wakes (with the clock's lock held: the hook must not use the clock).
    pub fn with_advance_hook(start_ns: u64, hook: AdvanceHook) -> Self {
        Self::build(start_ns, Some(hook))
    }

    fn build(start_ns: u64, hook: Option<AdvanceHook>) -> Self {
        Self {
            shared: Arc::new(Shared {
                now: AtomicU64::new(start_ns),
                state: Mutex::new(State { seats: Vec::new() }),
                wake: Condvar::new(),
                hook,
            }),
        }
    }

    /// Reserves a seat: from now on time cannot move until it is taken and its thread
    /// sleeps, or it is dropped.
    pub fn seat(&self) -> Seat {
        let mut s = self.lock();
        s.seats.push(SeatState::Awake);
        Seat {
            clock: self.clone(),
            index: s.seats.len() - 1,
            taken: false,
        }
    }

    /// Makes the calling thread a participant until the guard drops (a seat taken at
    /// once).
    pub fn join(&self) -> Participant {
        self.seat().sit()
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A participant that panicked still runs its guard's drop; the state stays whole.
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// If nobody is awake, moves time to the earliest deadline and wakes the one sleeper
    /// due first (lowest seat at equal deadlines).
    fn release_next(&self, s: &mut State) {
        if s.seats.contains(&SeatState::Awake) {
            return;
        }
        let next = s
            .seats
            .iter()
            .enumerate()
            .filter_map(|(i, st)| match st {
                SeatState::Asleep(d) => Some((*d, i)),
                _ => None,
            })
            .min();
        let Some((deadline, seat)) = next else {
            return;
        };
        let before = self.shared.now.load(Ordering::Acquire);
        if deadline > before {
            self.shared.now.store(deadline, Ordering::Release);
            if let Some(hook) = &self.shared.hook {
                hook(deadline);
            }
        }
        s.seats[seat] = SeatState::Awake;
        self.shared.wake.notify_all();
    }

    fn seat_of_this_thread(&self) -> Option<usize> {
        let id = clock_id(&self.shared);
        SEATS.with(|seats| {
            seats
                .borrow()
                .iter()
                .find(|(c, _)| *c == id)
                .map(|(_, s)| *s)
        })
    }
}

impl Seat {
    /// Takes the seat on the calling thread.
    pub fn sit(mut self) -> Participant {
        self.taken = true;
        let id = clock_id(&self.clock.shared);
        SEATS.with(|seats| seats.borrow_mut().push((id, self.index)));
        Participant {
            seat: self,
            _this_thread: std::marker::PhantomData,
        }
    }
}

impl Drop for Seat {
    fn drop(&mut self) {
        if self.taken {
            let id = clock_id(&self.clock.shared);
            let index = self.index;
            SEATS.with(|seats| seats.borrow_mut().retain(|&(c, s)| (c, s) != (id, index)));
        }
        let mut s = self.clock.lock();
        if let Some(st) = s.seats.get_mut(self.index) {
            *st = SeatState::Gone;
        }
        self.clock.release_next(&mut s);
    }
}

impl Clock for LockstepClock {
    fn now_ns(&self) -> u64 {
        self.shared.now.load(Ordering::Acquire)
    }

    fn sleep_until(&self, deadline_ns: u64) {
        let Some(seat) = self.seat_of_this_thread() else {
            return;
        };
        let mut s = self.lock();
        s.seats[seat] = SeatState::Asleep(deadline_ns);
        self.release_next(&mut s);
        // Woken when this seat is released (its deadline has come and its turn with it).
        while s.seats[seat] != SeatState::Awake {
            s = self.shared.wake.wait(s).unwrap_or_else(|e| e.into_inner());
        }
    }

    fn seat(&self) -> crate::clock::ClockSeat {
        crate::clock::ClockSeat::lockstep(LockstepClock::seat(self))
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

    /// Threads due at one instant run one at a time in seat order, each until it sleeps;
    /// the advance hook sees every new time once, before anyone wakes; a seat reserved
    /// before its thread starts holds time.
    #[test]
    fn one_instant_runs_its_threads_in_seat_order_after_the_hook() {
        let run = |jitter: u64| {
            let log = Arc::new(Mutex::new(Vec::new()));
            let hook_log = Arc::clone(&log);
            let clock = LockstepClock::with_advance_hook(
                0,
                Box::new(move |t| hook_log.lock().unwrap().push(format!("t={t}"))),
            );
            let seats: Vec<Seat> = (0..3).map(|_| clock.seat()).collect();
            std::thread::scope(|sc| {
                for (i, seat) in seats.into_iter().enumerate() {
                    let (clock, log) = (clock.clone(), Arc::clone(&log));
                    sc.spawn(move || {
                        // Late starters: the reserved seat keeps time at 0 meanwhile.
                        std::thread::sleep(Duration::from_micros((jitter * (3 - i as u64)) % 2000));
                        let _me = seat.sit();
                        for k in 1..=3u64 {
                            clock.sleep_until(k * 10);
                            std::thread::sleep(Duration::from_micros((jitter * i as u64) % 500));
                            log.lock().unwrap().push(format!("{i}@{}", clock.now_ns()));
                        }
                    });
                }
            });
            log.lock().unwrap().clone()
        };
        let first = run(1);
        assert_eq!(
            first,
            [
                "t=10", "0@10", "1@10", "2@10", "t=20", "0@20", "1@20", "2@20", "t=30", "0@30",
                "1@30", "2@30"
            ]
        );
        for jitter in [7, 300, 1999] {
            assert_eq!(run(jitter), first, "jitter {jitter}");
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
