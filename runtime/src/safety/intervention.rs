//! What the safety layer did, counted per kind, and the mode it is in.

use std::fmt;

/// One kind of safety action. Each is counted once per tick on which it acted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Intervention {
    /// A target value lay outside its joint's `[min, max]`.
    Clamped,
    /// A target moved more than `max_step` from the previous write.
    RateLimited,
    /// A target value was NaN or infinite (or the target had the wrong length): held.
    NonFinite,
    /// The chunk player was starved for a tick, within the watchdog's grace: held.
    Starved,
    /// No fresh chunk for `hold_after_ns`: held.
    WatchdogHold,
    /// No fresh chunk for `torque_off_after_ns`: torque off, latched.
    WatchdogTorqueOff,
    /// `max_failed_reads` consecutive failed reads: stopped.
    ReadsFailed,
    /// A servo reported a hardware error: torque off, latched.
    HardwareAlert,
    /// No valid measured position yet: nothing commanded.
    NoState,
}

impl Intervention {
    /// Every kind, in counting order.
    pub const ALL: [Intervention; 9] = [
        Intervention::Clamped,
        Intervention::RateLimited,
        Intervention::NonFinite,
        Intervention::Starved,
        Intervention::WatchdogHold,
        Intervention::WatchdogTorqueOff,
        Intervention::ReadsFailed,
        Intervention::HardwareAlert,
        Intervention::NoState,
    ];

    /// The snake_case name used in reports and telemetry.
    pub const fn name(self) -> &'static str {
        match self {
            Intervention::Clamped => "clamped",
            Intervention::RateLimited => "rate_limited",
            Intervention::NonFinite => "non_finite",
            Intervention::Starved => "starved",
            Intervention::WatchdogHold => "watchdog_hold",
            Intervention::WatchdogTorqueOff => "watchdog_torque_off",
            Intervention::ReadsFailed => "reads_failed",
            Intervention::HardwareAlert => "hardware_alert",
            Intervention::NoState => "no_state",
        }
    }

    const fn index(self) -> usize {
        self as usize
    }
}

impl fmt::Display for Intervention {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Ticks on which each [`Intervention`] acted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InterventionCounts {
    counts: [u64; Intervention::ALL.len()],
}

impl InterventionCounts {
    /// Ticks on which `kind` acted.
    pub fn get(&self, kind: Intervention) -> u64 {
        self.counts[kind.index()]
    }

    /// Every kind with its count, in [`Intervention::ALL`] order.
    pub fn iter(&self) -> impl Iterator<Item = (Intervention, u64)> + '_ {
        Intervention::ALL.iter().map(|&kind| (kind, self.get(kind)))
    }

    /// Ticks with an intervention, summed over kinds (a tick with two counts twice).
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    pub(super) fn add(&mut self, kind: Intervention) {
        self.counts[kind.index()] += 1;
    }
}

impl fmt::Display for InterventionCounts {
    /// `clamped=3 rate_limited=10 …`, every kind.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (k, (kind, count)) in self.iter().enumerate() {
            if k > 0 {
                f.write_str(" ")?;
            }
            write!(f, "{kind}={count}")?;
        }
        Ok(())
    }
}

/// What the arm is doing after the latest tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArmMode {
    /// Commanding the policy's (clamped, rate-limited) target.
    Active,
    /// Writing nothing this tick, for the reason given; resumes by itself.
    Holding(Intervention),
    /// Not commanding until a valid read arrives ([`Intervention::ReadsFailed`]).
    Stopped(Intervention),
    /// Torque off, latched until [`super::ArmSafety::reset_torque_off`].
    TorqueOff(Intervention),
}
