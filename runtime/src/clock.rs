//! The clock is injected so tests and simulations run on simulated time, deterministically.

use std::sync::atomic::{AtomicU64, Ordering};

/// Monotonic time in nanoseconds and a way to sleep until an absolute instant.
pub trait Clock: Send + Sync {
    /// Nanoseconds since an arbitrary fixed origin; never goes backwards.
    fn now_ns(&self) -> u64;
    /// Sleeps until `deadline_ns` (absolute, on this clock). Returns at once if it has passed.
    fn sleep_until(&self, deadline_ns: u64);
    /// A place for a thread about to start among the clock's participants (only a lockstep
    /// clock has them: time then waits for that thread). Reserve it before spawning, move
    /// it in, and [`ClockSeat::sit`] on the thread for as long as it uses the clock.
    fn seat(&self) -> ClockSeat {
        ClockSeat::none()
    }
}

/// A reserved participant place ([`Clock::seat`]); nothing for a real clock.
#[derive(Debug)]
pub struct ClockSeat(Option<crate::lockstep::Seat>);

/// A thread's participation, held while it uses the clock; leaves on drop.
#[derive(Debug)]
pub struct SeatGuard(#[allow(dead_code)] Option<crate::lockstep::Participant>);

impl ClockSeat {
    /// No seat: the clock does not wait for threads.
    pub const fn none() -> Self {
        Self(None)
    }

    pub(crate) fn lockstep(seat: crate::lockstep::Seat) -> Self {
        Self(Some(seat))
    }

    /// Takes the seat on the calling thread.
    pub fn sit(self) -> SeatGuard {
        SeatGuard(self.0.map(crate::lockstep::Seat::sit))
    }
}

/// `CLOCK_MONOTONIC`, sleeping with `clock_nanosleep(TIMER_ABSTIME)`: an absolute deadline
/// does not drift with the time spent working, unlike a relative sleep.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    }

    fn sleep_until(&self, deadline_ns: u64) {
        let ts = libc::timespec {
            tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
            tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
        };
        loop {
            // SAFETY: `ts` is a valid timespec; the remainder pointer may be null with
            // TIMER_ABSTIME.
            let rc = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    std::ptr::null_mut(),
                )
            };
            // EINTR: a signal woke us early; the deadline is absolute, so just sleep again.
            if rc != libc::EINTR {
                break;
            }
        }
    }
}

/// Simulated time: `sleep_until` jumps the clock forward, so a loop "runs" at its rate
/// instantly and every run gives the same ticks.
#[derive(Debug, Default)]
pub struct SimClock {
    now: AtomicU64,
}

impl SimClock {
    /// A clock starting at `start_ns`, ns.
    pub const fn new(start_ns: u64) -> Self {
        Self {
            now: AtomicU64::new(start_ns),
        }
    }
    /// Moves time forward by `ns` (work that "took" that long).
    pub fn advance(&self, ns: u64) {
        self.now.fetch_add(ns, Ordering::SeqCst);
    }
}

impl Clock for SimClock {
    fn now_ns(&self) -> u64 {
        self.now.load(Ordering::SeqCst)
    }
    fn sleep_until(&self, deadline_ns: u64) {
        self.now.fetch_max(deadline_ns, Ordering::SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_clock_sleeps_to_an_absolute_deadline() {
        let c = MonotonicClock;
        let t0 = c.now_ns();
        c.sleep_until(t0 + 2_000_000);
        assert!(c.now_ns() >= t0 + 2_000_000);
        // A passed deadline returns immediately (no assertion on how fast: shared machine).
        c.sleep_until(t0);
    }

    #[test]
    fn sim_clock_jumps() {
        let c = SimClock::new(10);
        c.sleep_until(5);
        assert_eq!(c.now_ns(), 10);
        c.sleep_until(100);
        c.advance(7);
        assert_eq!(c.now_ns(), 107);
    }
}
