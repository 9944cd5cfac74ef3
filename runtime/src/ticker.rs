//! Fixed-rate ticks on absolute deadlines with an explicit overrun policy.

use crate::clock::Clock;

/// What to do when work overran one or more periods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OverrunPolicy {
    /// Drop the missed ticks and keep the original phase (deadline = start + k·period):
    /// a control loop wants fresh ticks, not a burst of stale ones.
    #[default]
    SkipMissed,
    /// Run the missed ticks back to back until caught up (for loops that must count every
    /// period, e.g. a recorder).
    CatchUp,
}

/// One tick as it happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Index of this tick's period since the start (gaps show skipped periods).
    pub index: u64,
    /// The absolute deadline this tick was scheduled for.
    pub deadline_ns: u64,
    /// How late the wake-up was (jitter), ns.
    pub late_ns: u64,
    /// Periods skipped just before this tick.
    pub missed: u64,
}

/// Schedules ticks at `start + k·period` on an injected clock.
#[derive(Debug, Clone)]
pub struct Ticker {
    period_ns: u64,
    start_ns: u64,
    next_index: u64,
    policy: OverrunPolicy,
}

impl Ticker {
    /// A ticker whose first tick is one period after `start_ns`.
    pub const fn new(start_ns: u64, period_ns: u64, policy: OverrunPolicy) -> Self {
        Self {
            period_ns: if period_ns == 0 { 1 } else { period_ns },
            start_ns,
            next_index: 1,
            policy,
        }
    }

    /// The tick period, ns.
    pub const fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Sleeps until the next deadline and reports the tick.
    pub fn wait<C: Clock + ?Sized>(&mut self, clock: &C) -> Tick {
        let now = clock.now_ns();
        let mut missed = 0;
        if self.policy == OverrunPolicy::SkipMissed {
            // Deadlines already past by a whole period are dropped.
            let due = self.start_ns + self.next_index * self.period_ns;
            if now > due {
                missed = (now - due) / self.period_ns;
                self.next_index += missed;
            }
        }
        let deadline_ns = self.start_ns + self.next_index * self.period_ns;
        clock.sleep_until(deadline_ns);
        let woke = clock.now_ns();
        let tick = Tick {
            index: self.next_index,
            deadline_ns,
            late_ns: woke.saturating_sub(deadline_ns),
            missed,
        };
        self.next_index += 1;
        tick
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::SimClock;

    #[test]
    fn ticks_on_absolute_deadlines() {
        let clock = SimClock::new(0);
        let mut t = Ticker::new(0, 20, OverrunPolicy::SkipMissed);
        for k in 1..=5 {
            clock.advance(7); // work shorter than a period never shifts the phase
            let tick = t.wait(&clock);
            assert_eq!((tick.index, tick.deadline_ns, tick.missed), (k, 20 * k, 0));
        }
    }

    #[test]
    fn skip_missed_keeps_phase() {
        let clock = SimClock::new(0);
        let mut t = Ticker::new(0, 20, OverrunPolicy::SkipMissed);
        t.wait(&clock); // tick 1 at 20
        clock.advance(65); // now 85: deadlines 40, 60, 80 are past
        let tick = t.wait(&clock);
        assert_eq!((tick.index, tick.deadline_ns, tick.missed), (4, 80, 2));
        assert_eq!(tick.late_ns, 5);
        assert_eq!(t.wait(&clock).deadline_ns, 100);
    }

    #[test]
    fn catch_up_runs_every_period() {
        let clock = SimClock::new(0);
        let mut t = Ticker::new(0, 20, OverrunPolicy::CatchUp);
        t.wait(&clock);
        clock.advance(65);
        let ticks: Vec<_> = (0..3).map(|_| t.wait(&clock).deadline_ns).collect();
        assert_eq!(ticks, vec![40, 60, 80]);
    }
}
