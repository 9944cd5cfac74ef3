//! The bare-loop jitter peer: a loop that only sleeps to absolute deadlines and records how
//! late each wake-up was. Run next to the control loop in the same run (same machine, same
//! load, same scheduling setup) it separates the OS's wake-up jitter from the loop's own.

use std::sync::atomic::{AtomicBool, Ordering};

use crate::clock::Clock;
use crate::latency::LatencyRecorder;
use crate::ticker::{OverrunPolicy, Ticker};

/// Sleeps `ticks` times to deadlines `start + k·period` (period = 1/`rate_hz`, rounded to
/// ns, at least 1 ns) and records each wake-up's lateness in ns. It uses the control loop's
/// own [`Ticker`] (skipping missed periods, phase kept), so the two differ only by the work
/// done between ticks. Allocates nothing: the recorder's capacity was fixed when it was made.
///
/// It ends early, before its next sleep, once `stop` is set: the run it measures beside
/// has ended (its duration, or Ctrl-C), and waiting out the remaining ticks would keep
/// that run from returning.
///
/// A rate that is not finite and positive, or so low that the last deadline would not fit
/// in a `u64` of ns, records nothing (the recorder's count shows it) rather than sleeping
/// forever or overflowing.
pub fn bare_sleep_loop<C: Clock + ?Sized>(
    clock: &C,
    rate_hz: f64,
    ticks: u64,
    stop: &AtomicBool,
    recorder: &mut LatencyRecorder,
) {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return;
    }
    // `as` saturates; the checked arithmetic below refuses the saturated case.
    let period_ns = ((1e9 / rate_hz).round() as u64).max(1);
    let start_ns = clock.now_ns();
    let last_deadline = ticks
        .checked_add(1)
        .and_then(|n| n.checked_mul(period_ns))
        .and_then(|span| span.checked_add(start_ns));
    if last_deadline.is_none() {
        return;
    }
    let mut ticker = Ticker::new(start_ns, period_ns, OverrunPolicy::SkipMissed);
    for _ in 0..ticks {
        if stop.load(Ordering::Acquire) {
            return;
        }
        recorder.record(ticker.wait(clock).late_ns);
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::AtomicU64;

    use super::*;
    use crate::clock::SimClock;

    #[test]
    fn sim_clock_wakes_exactly_on_time() {
        let clock = SimClock::new(1_000);
        let mut rec = LatencyRecorder::with_capacity(100);
        bare_sleep_loop(&clock, 50.0, 100, &AtomicBool::new(false), &mut rec);
        let s = rec.summary(1.0);
        assert_eq!((s.count, s.max, s.p50), (100, 0.0, 0.0));
        assert_eq!(
            clock.now_ns(),
            1_000 + 100 * 20_000_000,
            "slept to every deadline"
        );
    }

    /// Wakes a fixed time after each deadline, like a kernel with constant wake-up latency.
    struct LateClock {
        now: AtomicU64,
        late_ns: u64,
    }

    impl Clock for LateClock {
        fn now_ns(&self) -> u64 {
            self.now.load(Ordering::SeqCst)
        }
        fn sleep_until(&self, deadline_ns: u64) {
            self.now
                .fetch_max(deadline_ns + self.late_ns, Ordering::SeqCst);
        }
    }

    #[test]
    fn records_each_wake_up_lateness() {
        let clock = LateClock {
            now: AtomicU64::new(0),
            late_ns: 1_234,
        };
        let mut rec = LatencyRecorder::with_capacity(10);
        bare_sleep_loop(&clock, 1_000.0, 10, &AtomicBool::new(false), &mut rec);
        let s = rec.summary(1.0);
        assert_eq!((s.count, s.p50, s.max), (10, 1_234.0, 1_234.0));
        // Lateness does not drift the deadlines: the last one is still start + 10 periods.
        assert_eq!(clock.now_ns(), 10 * 1_000_000 + 1_234);
    }

    /// Sets `stop` on its `after`th sleep, as the run's end would.
    struct StoppingClock {
        inner: SimClock,
        sleeps: AtomicU64,
        after: u64,
        stop: AtomicBool,
    }

    impl Clock for StoppingClock {
        fn now_ns(&self) -> u64 {
            self.inner.now_ns()
        }
        fn sleep_until(&self, deadline_ns: u64) {
            self.inner.sleep_until(deadline_ns);
            if self.sleeps.fetch_add(1, Ordering::SeqCst) + 1 == self.after {
                self.stop.store(true, Ordering::SeqCst);
            }
        }
    }

    #[test]
    fn stops_when_the_run_stops() {
        let clock = StoppingClock {
            inner: SimClock::new(0),
            sleeps: AtomicU64::new(0),
            after: 3,
            stop: AtomicBool::new(false),
        };
        let mut rec = LatencyRecorder::with_capacity(100);
        bare_sleep_loop(&clock, 50.0, 100, &clock.stop, &mut rec);
        assert_eq!(rec.count(), 3, "the wake-up that saw the stop is the last");
        assert_eq!(clock.now_ns(), 3 * 20_000_000);
    }

    #[test]
    fn bad_rates_record_nothing() {
        for rate in [
            0.0,
            -5.0,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e-300,
        ] {
            let clock = SimClock::new(0);
            let mut rec = LatencyRecorder::with_capacity(4);
            bare_sleep_loop(&clock, rate, 4, &AtomicBool::new(false), &mut rec);
            assert_eq!(rec.count(), 0, "rate {rate}");
            assert_eq!(clock.now_ns(), 0, "rate {rate}: no sleeping either");
        }
    }

    #[test]
    fn very_high_rates_floor_at_one_ns() {
        let clock = SimClock::new(0);
        let mut rec = LatencyRecorder::with_capacity(8);
        bare_sleep_loop(&clock, 1e12, 8, &AtomicBool::new(false), &mut rec);
        assert_eq!((rec.count(), clock.now_ns()), (8, 8));
    }
}
