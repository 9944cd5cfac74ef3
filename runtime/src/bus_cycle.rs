//! The bus layer alone at a fixed rate (`midmoe bus-cycle`): the arm brought up as a run
//! brings it up ([`ArmBus::bring_up`]), then at every tick one [`ArmBus::cycle`] — the
//! same sync write of the goals and fast state read the run's bus threads make — with the
//! goals following a slow sine around the middle of each joint's limits (a demo and soak
//! pattern), then torque off. The arm description refuses any goal outside the joint
//! limits, so nothing outside them reaches the bus.

use std::f64::consts::TAU;

use firmware_bridge::arm::{ArmDescription, Joint, MAX_JOINTS};
use firmware_bridge::driver::{Driver, DriverError, SyncReadMode};
use firmware_bridge::transport::{Transport, TransportError};

use crate::clock::Clock;
use crate::latency::{LatencyRecorder, Summary};
use crate::system::bus::{ArmBus, BusSetupError, WriteOutcome};
use crate::ticker::{OverrunPolicy, Ticker};

/// What to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusCycleConfig {
    /// Cycles per second (default: the `aloha-bench` rig's control rate).
    pub rate_hz: f64,
    /// How many cycles.
    pub cycles: u64,
    /// Plain or fast sync read for the state.
    pub mode: SyncReadMode,
    /// Amplitude of the demo motion, as a fraction of each joint's half range.
    pub amplitude: f64,
    /// Period of the demo motion, seconds.
    pub motion_period_s: f64,
}

impl Default for BusCycleConfig {
    fn default() -> Self {
        Self {
            rate_hz: midmoe_rig::Rig::aloha_bench().control_rate_hz(),
            cycles: 500,
            mode: SyncReadMode::Fast,
            amplitude: 0.1,
            motion_period_s: 4.0,
        }
    }
}

/// What a run measured.
#[derive(Debug, Clone, PartialEq)]
pub struct BusCycleReport {
    /// Cycles run.
    pub cycles: u64,
    /// Cycles where every servo's state was read.
    pub complete_reads: u64,
    /// Per-servo read failures (each one an `Err` for that servo, never a value).
    pub servo_read_errors: u64,
    /// Sync writes that failed at the transport.
    pub write_errors: u64,
    /// Ticks dropped because a cycle overran its period.
    pub missed_ticks: u64,
    /// Servo reads that came back with the hardware alert bit set.
    pub alerts: u64,
    /// Write + read time per cycle, µs.
    pub cycle_us: Summary,
    /// Wake-up lateness against the absolute deadline, µs.
    pub tick_jitter_us: Summary,
    /// The largest |present − goal| seen on the last cycle, pulses (shows tracking).
    pub last_tracking_error_pulses: u32,
    /// Errors by kind, in first-seen order, with counts.
    pub error_kinds: Vec<(String, u64)>,
}

/// Why the loop could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum BusCycleError {
    /// The arm did not come up.
    #[error("bring-up")]
    Setup(#[source] BusSetupError),
    /// Torque could not be switched off at the end.
    #[error("cannot switch torque off")]
    Torque(#[source] DriverError),
    /// The bus link failed mid-run (an adapter unplugged).
    #[error("the bus link failed")]
    Link(#[source] TransportError),
    /// The rate is not a positive finite number.
    #[error("rate {0} Hz is outside {lo}–{hi} Hz (the control loop's range)", lo = crate::system::RATE_RANGE_HZ.start(), hi = crate::system::RATE_RANGE_HZ.end())]
    BadRate(f64),
}

/// The demo goal of `joint` at time `t_s` (rad, or normalised for the gripper): a sine
/// around the middle of its limits.
fn demo_goal(joint: &Joint, t_s: f64, phase: f64, cfg: &BusCycleConfig) -> f32 {
    let s = (TAU * t_s / cfg.motion_period_s + phase).sin() * cfg.amplitude.clamp(0.0, 1.0);
    if joint.gripper.is_some() {
        return (0.5 + 0.5 * s) as f32;
    }
    let mid = 0.5 * (joint.min_radians + joint.max_radians);
    let half = 0.5 * (joint.max_radians - joint.min_radians);
    (mid + half * s) as f32
}

/// Counts one error of `kind`; only a new kind allocates (a handful per run at most).
fn count_error(kinds: &mut Vec<(String, u64)>, kind: &str) {
    match kinds.iter_mut().find(|(k, _)| k == kind) {
        Some((_, c)) => *c += 1,
        None => kinds.push((kind.to_owned(), 1)),
    }
}

/// Brings the arm up, runs the cycles, turns torque off.
pub fn run_bus_cycles<T: Transport, C: Clock + ?Sized>(
    driver: Driver<T>,
    arm: &ArmDescription,
    clock: &C,
    cfg: &BusCycleConfig,
) -> Result<BusCycleReport, BusCycleError> {
    if !(cfg.rate_hz.is_finite() && crate::system::RATE_RANGE_HZ.contains(&cfg.rate_hz)) {
        return Err(BusCycleError::BadRate(cfg.rate_hz));
    }
    let (mut bus, mut state) =
        ArmBus::bring_up(driver, arm.clone(), cfg.mode, true).map_err(BusCycleError::Setup)?;
    let joints = arm.joints();

    // Everything the loop touches is allocated here, before the first tick.
    let n = joints.len();
    let mut goals = [0f32; MAX_JOINTS];
    let capacity = usize::try_from(cfg.cycles)
        .unwrap_or(usize::MAX)
        .min(1 << 20);
    let mut cycle_ns = LatencyRecorder::with_capacity(capacity);
    let mut jitter_ns = LatencyRecorder::with_capacity(capacity);
    let mut error_kinds: Vec<(String, u64)> = Vec::with_capacity(16);
    let mut report = BusCycleReport {
        cycles: 0,
        complete_reads: 0,
        servo_read_errors: 0,
        write_errors: 0,
        missed_ticks: 0,
        alerts: 0,
        cycle_us: Summary::default(),
        tick_jitter_us: Summary::default(),
        last_tracking_error_pulses: 0,
        error_kinds: Vec::new(),
    };

    let period_ns = (1e9 / cfg.rate_hz) as u64;
    let start = clock.now_ns();
    let mut ticker = Ticker::new(start, period_ns, OverrunPolicy::SkipMissed);
    for _ in 0..cfg.cycles {
        let tick = ticker.wait(clock);
        report.missed_ticks += tick.missed;
        jitter_ns.record(tick.late_ns);
        let t_s = (tick.deadline_ns - start) as f64 * 1e-9;
        for (i, (joint, goal)) in joints.iter().zip(goals.iter_mut()).enumerate() {
            *goal = demo_goal(joint, t_s, i as f64 * 0.7, cfg);
        }
        let began = clock.now_ns();
        let outcome = bus.cycle(Some(&goals[..n]), &mut state, began);
        cycle_ns.record(clock.now_ns().saturating_sub(began));
        // A failed group read still fills every slot with its own error; a dead link ends
        // the run (nothing more can be commanded or read).
        if let Some(e) = outcome.link_error {
            return Err(BusCycleError::Link(e));
        }
        match &outcome.write {
            WriteOutcome::Failed(e) => {
                report.write_errors += 1;
                count_error(
                    &mut error_kinds,
                    e.as_ref().map_or("Transport", |e| e.kind_name()),
                );
            }
            WriteOutcome::Refused => {
                report.write_errors += 1;
                count_error(&mut error_kinds, "GoalOutsideLimits");
            }
            WriteOutcome::NotAsked | WriteOutcome::Written => {}
        }
        report.cycles += 1;
        report_read(&bus, &mut report, &mut error_kinds);
    }
    bus.torque_off().map_err(BusCycleError::Torque)?;
    report.cycle_us = cycle_ns.summary(1e-3);
    report.tick_jitter_us = jitter_ns.summary(1e-3);
    report.error_kinds = error_kinds;
    Ok(report)
}

/// Tallies the last read of `bus`: alerts, per-servo errors, tracking.
fn report_read<T: Transport>(
    bus: &ArmBus<T>,
    report: &mut BusCycleReport,
    error_kinds: &mut Vec<(String, u64)>,
) {
    let mut complete = true;
    let mut tracking = 0;
    for (state, (_, goal)) in bus.last_states().iter().zip(bus.last_goals()) {
        match state {
            Ok(s) => {
                report.alerts += u64::from(s.alert);
                tracking = tracking.max(s.position_raw.abs_diff(*goal));
            }
            Err(e) => {
                complete = false;
                report.servo_read_errors += 1;
                count_error(error_kinds, e.kind_name());
            }
        }
    }
    report.complete_reads += u64::from(complete);
    report.last_tracking_error_pulses = tracking;
}
