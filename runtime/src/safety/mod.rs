//! The safety layer: always on between chunk playback and the servo bus, one [`ArmSafety`]
//! per arm, stepped once per control tick. It turns the policy's target into a
//! [`Command`] by these rules, checked in this order each tick:
//!
//! 1. **Hardware alert.** An [`ArmRead::Alert`] (a servo reported a hardware error) turns
//!    torque off and latches: every later tick says [`Command::TorqueOff`] (idempotent) until
//!    [`ArmSafety::reset_torque_off`]. The watchdog's torque-off (rule 4) latches the same way.
//! 2. **Failed reads.** A failed read, or an `Ok` read of the wrong length or with a
//!    non-finite value, counts as failed. Fewer than `max_failed_reads` in a row: carry on
//!    from the last valid measurement. That many in a row: **stopped** — nothing is written
//!    (the servos keep their last goal) until a valid read arrives, and the next write is then
//!    rate-limited from that fresh measurement, not from the last command.
//! 3. **No state.** Nothing is commanded before a valid measured position exists; the first
//!    write (and the first after a stop or a torque-off) is rate-limited from the latest
//!    measured position, moved inside the limits.
//! 4. **Watchdog.** The age of the policy's output is `now − last_fresh_ns`, counted from the
//!    first tick (and from the first tick after `reset_torque_off`) when the player has not
//!    been fresh since: a policy that never delivers trips it too. Age ≥ `hold_after_ns` →
//!    hold (write nothing; the servos keep the last safe goal). Age ≥ `torque_off_after_ns`
//!    (unless 0) → torque off, latched.
//! 5. **No target / bad target.** A starved tick (no target) holds. A target with any NaN or
//!    infinite value (or of the wrong length) holds the last safe command — NaN is never
//!    written.
//! 6. **Clamp** every value into its joint's `[min, max]`, then **rate-limit**: each joint
//!    moves at most `max_step` from the previous write (`|cmd − prev| ≤ max_step` holds
//!    exactly in `f32`).
//!
//! So every [`Command::Write`] is inside the limits and within `max_step` of the previous
//! write — across holds — or, after a stop or torque-off, of the measured position it
//! resumed from (clamped into the limits: a measurement outside them is first brought to the
//! nearest limit). Each rule that acts on a tick is counted once ([`InterventionCounts`]).
//! `step` allocates nothing: the state lives in fixed arrays of [`MAX_JOINTS`].

mod intervention;
mod limits;

use firmware_bridge::arm::MAX_JOINTS;

pub use intervention::{ArmMode, Intervention, InterventionCounts};
pub use limits::{JointLimit, SafetyConfig, aloha_limits};

/// Why limits or a config were refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SafetyError {
    /// No joint limits given.
    #[error("an arm needs at least one joint")]
    NoJoints,
    /// More than [`MAX_JOINTS`] joints.
    #[error("at most {MAX_JOINTS} joints per arm, got {got}")]
    TooManyJoints {
        /// Joints given.
        got: usize,
    },
    /// A joint limit that is not finite, has `min >= max`, or a `max_step` of 0 or less.
    #[error("joint {joint}: limits must be finite with min < max and max_step > 0")]
    BadLimit {
        /// Index of the joint.
        joint: usize,
    },
    /// `max_failed_reads` or `hold_after_ns` is 0.
    #[error("max_failed_reads and hold_after_ns must be at least 1")]
    BadConfig,
}

/// This tick's state read for one arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ArmRead<'a> {
    /// Measured joint values in action units (radians; normalised for a gripper).
    Ok(&'a [f32]),
    /// The read failed or was incomplete.
    Failed,
    /// A servo reported a hardware error.
    Alert,
}

/// What to send this arm this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command<'a> {
    /// Goal values, one per joint, in action units.
    Write(&'a [f32]),
    /// Write nothing: the servos keep their last goal.
    Hold,
    /// Turn torque off (repeated every tick while latched; idempotent).
    TorqueOff,
}

/// The safety state machine of one arm.
#[derive(Debug, Clone)]
pub struct ArmSafety {
    limits: [JointLimit; MAX_JOINTS],
    joints: usize,
    cfg: SafetyConfig,
    measured: [f32; MAX_JOINTS],
    has_measured: bool,
    /// Where the next write is rate-limited from: the last write, or (when
    /// `reference_is_write` is false) the latest measurement clamped into the limits, taken
    /// at the write.
    reference: [f32; MAX_JOINTS],
    reference_is_write: bool,
    last_write: [f32; MAX_JOINTS],
    ever_written: bool,
    consecutive_failed: u32,
    /// Start of the watchdog's count when the player has not been fresh since.
    watch_origin_ns: Option<u64>,
    torque_off: Option<Intervention>,
    mode: ArmMode,
    counts: InterventionCounts,
}

impl ArmSafety {
    /// The state machine for an arm with these joint limits (in command order), starting
    /// with no measured state.
    pub fn new(limits: &[JointLimit], cfg: SafetyConfig) -> Result<Self, SafetyError> {
        if limits.is_empty() {
            return Err(SafetyError::NoJoints);
        }
        if limits.len() > MAX_JOINTS {
            return Err(SafetyError::TooManyJoints { got: limits.len() });
        }
        for (joint, limit) in limits.iter().enumerate() {
            limit.check(joint)?;
        }
        if cfg.max_failed_reads == 0 || cfg.hold_after_ns == 0 {
            return Err(SafetyError::BadConfig);
        }
        let mut stored = [limits[0]; MAX_JOINTS];
        stored[..limits.len()].copy_from_slice(limits);
        Ok(Self {
            limits: stored,
            joints: limits.len(),
            cfg,
            measured: [0.0; MAX_JOINTS],
            has_measured: false,
            reference: [0.0; MAX_JOINTS],
            reference_is_write: false,
            last_write: [0.0; MAX_JOINTS],
            ever_written: false,
            consecutive_failed: 0,
            watch_origin_ns: None,
            torque_off: None,
            mode: ArmMode::Holding(Intervention::NoState),
            counts: InterventionCounts::default(),
        })
    }

    /// One tick. `target` is the chunk player's output for this arm (`None` when starved);
    /// `last_fresh_ns` is when the player last returned fresh (`None` = never).
    pub fn step(
        &mut self,
        now_ns: u64,
        read: ArmRead<'_>,
        target: Option<&[f32]>,
        last_fresh_ns: Option<u64>,
    ) -> Command<'_> {
        let origin = *self.watch_origin_ns.get_or_insert(now_ns);
        match read {
            ArmRead::Alert => {
                self.counts.add(Intervention::HardwareAlert);
                self.latch_torque_off(Intervention::HardwareAlert);
            }
            ArmRead::Ok(position) if self.is_valid(position) => self.take_measurement(position),
            ArmRead::Ok(_) | ArmRead::Failed => {
                self.consecutive_failed = self.consecutive_failed.saturating_add(1);
            }
        }
        if let Some(reason) = self.torque_off {
            self.mode = ArmMode::TorqueOff(reason);
            return Command::TorqueOff;
        }
        if self.consecutive_failed >= self.cfg.max_failed_reads {
            self.counts.add(Intervention::ReadsFailed);
            self.reference_is_write = false;
            self.mode = ArmMode::Stopped(Intervention::ReadsFailed);
            return Command::Hold;
        }
        if !self.has_measured {
            return self.hold(Intervention::NoState);
        }
        let fresh_ns = last_fresh_ns.map_or(origin, |fresh| fresh.max(origin));
        let age_ns = now_ns.saturating_sub(fresh_ns);
        if self.cfg.torque_off_after_ns > 0 && age_ns >= self.cfg.torque_off_after_ns {
            self.counts.add(Intervention::WatchdogTorqueOff);
            self.latch_torque_off(Intervention::WatchdogTorqueOff);
            self.mode = ArmMode::TorqueOff(Intervention::WatchdogTorqueOff);
            return Command::TorqueOff;
        }
        if age_ns >= self.cfg.hold_after_ns {
            return self.hold(Intervention::WatchdogHold);
        }
        let Some(target) = target else {
            return self.hold(Intervention::Starved);
        };
        if !self.is_valid(target) {
            return self.hold(Intervention::NonFinite);
        }
        self.write_towards(target)
    }

    /// Ticks on which each kind of intervention acted so far.
    pub fn interventions(&self) -> &InterventionCounts {
        &self.counts
    }

    /// The mode the arm is in now.
    pub fn state(&self) -> ArmMode {
        self.mode
    }

    /// The last [`Command::Write`] (what the servos were last told), if any.
    pub fn last_command(&self) -> Option<&[f32]> {
        self.ever_written.then(|| &self.last_write[..self.joints])
    }

    /// Number of joints.
    pub fn joints(&self) -> usize {
        self.joints
    }

    /// Lifts a latched torque-off. The next write is rate-limited from a fresh measurement
    /// (a limp arm has moved) and the watchdog counts from the next tick. The bus layer must
    /// turn torque back on before that write.
    pub fn reset_torque_off(&mut self) {
        self.torque_off = None;
        self.reference_is_write = false;
        self.watch_origin_ns = None;
        self.mode = ArmMode::Holding(Intervention::NoState);
    }

    fn is_valid(&self, values: &[f32]) -> bool {
        values.len() == self.joints && values.iter().all(|v| v.is_finite())
    }

    fn take_measurement(&mut self, position: &[f32]) {
        let n = self.joints;
        self.measured[..n].copy_from_slice(position);
        self.has_measured = true;
        self.consecutive_failed = 0;
    }

    fn latch_torque_off(&mut self, reason: Intervention) {
        // The first cause stays the reported one.
        self.torque_off.get_or_insert(reason);
        self.reference_is_write = false;
    }

    fn hold(&mut self, reason: Intervention) -> Command<'static> {
        self.counts.add(reason);
        self.mode = ArmMode::Holding(reason);
        Command::Hold
    }

    /// Clamps and rate-limits a valid target from the reference, and writes it.
    fn write_towards(&mut self, target: &[f32]) -> Command<'_> {
        if !self.reference_is_write {
            // (Re)starting: from the latest valid measurement, even if this tick's read failed.
            for ((reference, &measured), limit) in self
                .reference
                .iter_mut()
                .zip(&self.measured)
                .zip(&self.limits)
            {
                *reference = limit.clamp(measured);
            }
        }
        let (mut clamped, mut rate_limited) = (false, false);
        for (j, &wanted) in target.iter().enumerate() {
            let limit = self.limits[j];
            let inside = limit.clamp(wanted);
            clamped |= inside != wanted;
            let command = rate_limit(self.reference[j], inside, &limit);
            rate_limited |= command != inside;
            self.last_write[j] = command;
        }
        if clamped {
            self.counts.add(Intervention::Clamped);
        }
        if rate_limited {
            self.counts.add(Intervention::RateLimited);
        }
        let n = self.joints;
        self.reference[..n].copy_from_slice(&self.last_write[..n]);
        self.reference_is_write = true;
        self.ever_written = true;
        self.mode = ArmMode::Active;
        Command::Write(&self.last_write[..n])
    }
}

/// `target` (inside the limits) moved to within `max_step` of `from` (inside the limits),
/// such that `(result − from).abs() ≤ max_step` holds as computed in `f32`: `from ± max_step`
/// rounds, so the result is nudged towards `from` by an ulp at a time (a few at most), which
/// keeps it between two in-limit values.
fn rate_limit(from: f32, target: f32, limit: &JointLimit) -> f32 {
    let step = limit.max_step;
    let mut command = limit.clamp(target.max(from - step).min(from + step));
    for _ in 0..8 {
        if (command - from).abs() <= step {
            return command;
        }
        command = if command > from {
            command.next_down()
        } else {
            command.next_up()
        };
    }
    from
}

#[cfg(test)]
mod tests;
