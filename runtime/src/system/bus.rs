//! One arm's bus thread: for every command the control thread publishes, one bus cycle —
//! sync write the goals (unless holding), then one state read — and the state published
//! back. Goals are converted to pulses through the arm description, which refuses anything
//! outside the joint limits, so even a bug upstream cannot put such a goal on the bus.

use std::sync::atomic::{AtomicBool, Ordering};

use firmware_bridge::arm::{ArmDescription, MAX_JOINTS};
use firmware_bridge::driver::{Driver, DriverError, ServoState, SyncReadMode};
use firmware_bridge::transport::Transport;

use super::messages::{ArmCommandKind, ArmCommandMsg, ArmStateMsg, ReadStatus};
use crate::clock::Clock;
use crate::latency::LatencyRecorder;
use crate::sync::triple_buffer::{Reader, Writer};
use crate::ticker::{OverrunPolicy, Ticker};

/// Tries per servo for the start-up ping and set-up writes (a reply lost to a busy host
/// at start-up is not a dead servo).
const SETUP_ATTEMPTS: u32 = 5;

/// Why an arm's bus could not be brought up.
#[derive(Debug, thiserror::Error)]
pub enum BusSetupError {
    /// A servo did not answer its ping.
    #[error("arm '{arm}': servo {id} does not answer ping")]
    Ping {
        /// The arm's name in its description.
        arm: String,
        /// The servo.
        id: u8,
        /// What the last attempt got.
        #[source]
        source: DriverError,
    },
    /// The first state read failed.
    #[error("arm '{arm}': cannot read the start-up state")]
    InitialRead {
        /// The arm's name in its description.
        arm: String,
        /// What the last attempt got.
        #[source]
        source: DriverError,
    },
    /// Writing the start pose as the goal, or torque on, failed.
    #[error("arm '{arm}': cannot switch torque on")]
    Torque {
        /// The arm's name in its description.
        arm: String,
        /// What the last attempt got.
        #[source]
        source: DriverError,
    },
    /// A joint starts outside its limits: nothing is commanded.
    #[error(
        "arm '{arm}': joint {joint} is at {value:.4}, outside its limits [{min:.4}, {max:.4}] — move it inside by hand (or fix the arm description) before starting"
    )]
    OutsideLimits {
        /// The arm's name in its description.
        arm: String,
        /// The joint.
        joint: String,
        /// Where it is (rad, or normalised for a gripper).
        value: f64,
        /// Its lower limit.
        min: f64,
        /// Its upper limit.
        max: f64,
    },
    /// More joints than the fixed per-arm arrays hold.
    #[error("arm '{arm}' has {joints} joints; at most {MAX_JOINTS}")]
    TooManyJoints {
        /// How many joints the description has.
        joints: usize,
        /// The arm's name in its description.
        arm: String,
    },
}

impl BusSetupError {
    /// Whether a fresh bring-up can help: a reply lost or damaged on the wire (a busy host,
    /// a bus just powered). A joint outside its limits or a refused request would fail again.
    pub fn is_retryable(&self) -> bool {
        match self {
            Self::Ping { source, .. }
            | Self::InitialRead { source, .. }
            | Self::Torque { source, .. } => source.is_retryable(),
            Self::OutsideLimits { .. } | Self::TooManyJoints { .. } => false,
        }
    }
}

/// What the bus thread measured, handed back when it stops.
#[derive(Debug)]
pub struct BusStats {
    /// Per cycle: write + read time, ns.
    pub cycle_ns: LatencyRecorder,
    /// Cycles commanded to write goals ([`ArmCommandKind::Write`]).
    pub writes: u64,
    /// Cycles whose read was not [`ReadStatus::Ok`].
    pub failed_reads: u64,
    /// Every fault the bus showed, retried away or not: servo errors and refused or failed
    /// writes, plus the driver's timed-out and unparseable transaction attempts.
    pub bus_errors: u64,
    /// Transaction attempts the driver repeated.
    pub retries: u64,
    /// The link itself failed (the run goes on reading nothing for this arm).
    pub link_error: Option<String>,
}

/// One arm on one bus.
pub struct ArmBus<T: Transport> {
    driver: Driver<T>,
    arm: ArmDescription,
    ids: Vec<u8>,
    write_ids: Vec<u8>,
    mode: SyncReadMode,
    states: [Result<ServoState, DriverError>; MAX_JOINTS],
    goals: [(u8, i32); MAX_JOINTS],
    torque_off_sent: bool,
    torque_off_at_exit: bool,
    /// The run's own exit was reached (where `--keep-torque` may leave torque on).
    run_ended: bool,
}

impl<T: Transport> Drop for ArmBus<T> {
    /// Every way out after torque-on passes here: an arm dropped before its run ended (a
    /// run refused after bring-up, an error return, a bus thread that panicked) goes limp
    /// rather than holding torque with nothing commanding it, and a run that ended turns
    /// torque off as configured if its own attempt failed. Best effort: a dead link can
    /// take nothing more.
    fn drop(&mut self) {
        if !self.torque_off_sent && (self.torque_off_at_exit || !self.run_ended) {
            self.torque_off_sent = self.torque_off().is_ok();
        }
    }
}

impl<T: Transport> ArmBus<T> {
    /// Pings every servo, reads where the arm is, writes that as the goal (so torque-on
    /// does not jump to a stale Goal Position), and turns torque on.
    pub fn bring_up(
        mut driver: Driver<T>,
        arm: ArmDescription,
        mode: SyncReadMode,
        torque_off_at_exit: bool,
    ) -> Result<(Self, ArmStateMsg), BusSetupError> {
        let name = arm.name().to_owned();
        let n = arm.joints().len();
        if n > MAX_JOINTS {
            return Err(BusSetupError::TooManyJoints {
                joints: n,
                arm: name,
            });
        }
        for id in arm.all_ids() {
            retry(|| driver.ping(id).map(drop)).map_err(|source| BusSetupError::Ping {
                arm: name.clone(),
                id,
                source,
            })?;
        }
        let mut bus = Self {
            ids: arm.read_ids(),
            write_ids: arm.write_ids(),
            driver,
            arm,
            mode,
            states: std::array::from_fn(|_| Err(DriverError::Aborted { id: 0 })),
            goals: [(0, 0); MAX_JOINTS],
            torque_off_sent: false,
            torque_off_at_exit,
            run_ended: false,
        };
        let mut first = ArmStateMsg::new(n);
        retry(|| {
            let _ = bus.cycle(None, &mut first, 0);
            match first.status {
                ReadStatus::Ok => Ok(()),
                _ => Err(bus.first_error()),
            }
        })
        .map_err(|source| BusSetupError::InitialRead {
            arm: name.clone(),
            source,
        })?;
        for (slot, (joint, s)) in bus
            .goals
            .iter_mut()
            .zip(bus.arm.joints().iter().zip(&bus.states))
        {
            if let Ok(s) = s {
                *slot = (joint.id, s.position_raw);
            }
        }
        let (driver, goals) = (&mut bus.driver, &bus.goals[..n]);
        retry(|| driver.sync_write_goal_positions(goals)).map_err(|source| {
            BusSetupError::Torque {
                arm: name.clone(),
                source,
            }
        })?;
        let (driver, write_ids) = (&mut bus.driver, &bus.write_ids);
        retry(|| driver.torque_enable(write_ids, true)).map_err(|source| {
            BusSetupError::Torque {
                arm: name.clone(),
                source,
            }
        })?;
        Ok((bus, first))
    }

    /// The arm's description.
    pub fn arm(&self) -> &ArmDescription {
        &self.arm
    }

    /// Takes the first servo error of the last read (start-up only).
    fn first_error(&mut self) -> DriverError {
        let n = self.arm.joints().len();
        self.states[..n]
            .iter_mut()
            .find(|s| s.is_err())
            .and_then(|s| std::mem::replace(s, Err(DriverError::Aborted { id: 0 })).err())
            .unwrap_or(DriverError::Aborted { id: 0 })
    }

    /// One cycle: the goals written (unless `goals` is None: hold), then one state read
    /// into `out`, stamped `now_ns`. A goal the arm description refuses writes nothing this
    /// cycle (never a part of the goals).
    pub fn cycle(
        &mut self,
        goals: Option<&[f32]>,
        out: &mut ArmStateMsg,
        now_ns: u64,
    ) -> CycleOutcome {
        let n = self.arm.joints().len();
        let mut outcome = CycleOutcome {
            write: WriteOutcome::NotAsked,
            link_error: None,
        };
        if let Some(goals) = goals {
            let mut refused = false;
            for ((joint, slot), &g) in self.arm.joints().iter().zip(&mut self.goals).zip(goals) {
                let pulses = if joint.gripper.is_some() {
                    joint.gripper_goal_pulses(f64::from(g))
                } else {
                    joint.goal_pulses(f64::from(g))
                };
                match pulses {
                    Ok(p) => *slot = (joint.id, p),
                    Err(_) => refused = true,
                }
            }
            outcome.write = if refused {
                out.bus_errors += 1;
                WriteOutcome::Refused
            } else {
                match self.driver.sync_write_goal_positions(&self.goals[..n]) {
                    Ok(()) => WriteOutcome::Written,
                    Err(DriverError::Transport(e)) => {
                        out.bus_errors += 1;
                        outcome.link_error = Some(e);
                        WriteOutcome::Failed(None)
                    }
                    Err(e) => {
                        out.bus_errors += 1;
                        WriteOutcome::Failed(Some(e))
                    }
                }
            };
        }
        let read = self
            .driver
            .read_state(&self.ids, self.mode, &mut self.states[..n]);
        if let Err(DriverError::Transport(e)) = read {
            outcome.link_error.get_or_insert(e);
        }
        let mut status = ReadStatus::Ok;
        for ((joint, state), pos) in self
            .arm
            .joints()
            .iter()
            .zip(&self.states[..n])
            .zip(&mut out.positions)
        {
            match state {
                Ok(s) => {
                    if s.alert {
                        status = ReadStatus::Alert;
                    }
                    let v = if joint.gripper.is_some() {
                        joint.pulses_to_gripper_normalized(s.position_raw)
                    } else {
                        Ok(joint.pulses_to_radians(s.position_raw))
                    };
                    match v {
                        Ok(v) => *pos = v as f32,
                        Err(_) => status = ReadStatus::Failed,
                    }
                }
                Err(_) => {
                    if status != ReadStatus::Alert {
                        status = ReadStatus::Failed;
                    }
                    out.bus_errors += 1;
                }
            }
        }
        out.status = status;
        out.time_ns = now_ns;
        out.joints = n;
        outcome
    }

    /// Every servo's result of the last state read, in joint order.
    pub fn last_states(&self) -> &[Result<ServoState, DriverError>] {
        &self.states[..self.arm.joints().len()]
    }

    /// The goals of the last write, `(servo id, pulses)` in joint order.
    pub fn last_goals(&self) -> &[(u8, i32)] {
        &self.goals[..self.arm.joints().len()]
    }

    /// Turns torque off on every servo (the hold at the end of a run).
    pub fn torque_off(&mut self) -> Result<(), DriverError> {
        self.driver.torque_enable(&self.write_ids, false)
    }
}

/// What became of a cycle's goal write.
#[derive(Debug)]
pub enum WriteOutcome {
    /// The cycle held: nothing was to be written.
    NotAsked,
    /// The goals went out.
    Written,
    /// A goal was outside its joint's limits: nothing was written.
    Refused,
    /// The write failed (`None`: at the link, see [`CycleOutcome::link_error`]).
    Failed(Option<DriverError>),
}

/// What one [`ArmBus::cycle`] did beyond the state it wrote.
#[derive(Debug)]
pub struct CycleOutcome {
    /// The goal write.
    pub write: WriteOutcome,
    /// The link itself failed (nothing more can be commanded or read).
    pub link_error: Option<firmware_bridge::transport::TransportError>,
}

fn retry(mut f: impl FnMut() -> Result<(), DriverError>) -> Result<(), DriverError> {
    let mut attempt = 0;
    loop {
        match f() {
            Ok(()) => return Ok(()),
            Err(e) if attempt + 1 < SETUP_ATTEMPTS && e.is_retryable() => attempt += 1,
            Err(e) => return Err(e),
        }
    }
}

/// When the bus thread looks for the control thread's command: its own absolute-deadline
/// ticker, `schedule.offset_ns` after each control tick, then every `POLL_NS` for at most
/// half a period. It is never woken by the control thread: a cross-CPU wake-up costs the
/// control tick tens of µs of CPU on a VM, a timer costs it nothing.
#[derive(Debug, Clone, Copy)]
pub struct BusSchedule {
    /// The control loop's first tick.
    pub epoch_ns: u64,
    /// The control period, ns.
    pub period_ns: u64,
    /// How long after each control tick the bus thread first looks, ns.
    pub offset_ns: u64,
}

const POLL_NS: u64 = 100_000;

/// The bus thread's loop: one cycle per command, the state published after each. Ends when
/// `stop` is set; turns torque off then if configured.
#[allow(clippy::too_many_arguments)]
pub fn run_bus<T: Transport>(
    mut bus: ArmBus<T>,
    clock: &dyn Clock,
    schedule: BusSchedule,
    mut commands: Reader<ArmCommandMsg>,
    mut state: Writer<ArmStateMsg>,
    initial: ArmStateMsg,
    stop: &AtomicBool,
    capacity: usize,
) -> BusStats {
    let mut stats = BusStats {
        cycle_ns: LatencyRecorder::with_capacity(capacity),
        writes: 0,
        failed_reads: 0,
        bus_errors: 0,
        retries: 0,
        link_error: None,
    };
    let mut seq = initial.seq;
    *state.input() = ArmStateMsg {
        time_ns: clock.now_ns(),
        ..initial
    };
    state.publish();
    let mut last_errors = initial.bus_errors;
    let mut ticker = Ticker::new(
        schedule.epoch_ns + schedule.offset_ns,
        schedule.period_ns.max(1),
        OverrunPolicy::SkipMissed,
    );
    while !stop.load(Ordering::Acquire) {
        let tick = ticker.wait(clock);
        let give_up = tick.deadline_ns + schedule.period_ns / 2;
        let mut got = commands.update();
        while !got && clock.now_ns() < give_up && !stop.load(Ordering::Relaxed) {
            clock.sleep_until(clock.now_ns() + POLL_NS);
            got = commands.update();
        }
        if !got {
            continue;
        }
        let cmd = *commands.output();
        let began = clock.now_ns();
        let out = state.input();
        out.bus_errors = last_errors;
        let outcome = match cmd.kind {
            ArmCommandKind::Write => {
                stats.writes += 1;
                bus.cycle(Some(&cmd.goals[..cmd.joints]), out, began)
            }
            ArmCommandKind::Hold => bus.cycle(None, out, began),
            ArmCommandKind::TorqueOff => {
                if !bus.torque_off_sent {
                    bus.torque_off_sent = bus.torque_off().is_ok();
                }
                bus.cycle(None, out, began)
            }
        };
        let done = clock.now_ns();
        seq += 1;
        out.seq = seq;
        out.cmd_seq = cmd.seq;
        out.cycle_ns = done.saturating_sub(began);
        if out.status != ReadStatus::Ok {
            stats.failed_reads += 1;
        }
        last_errors = out.bus_errors;
        stats.cycle_ns.record(out.cycle_ns);
        state.publish();
        if outcome.link_error.is_some() && stats.link_error.is_none() {
            stats.link_error = Some(format!("arm '{}': the bus link failed", bus.arm().name()));
        }
    }
    // Every fault the bus showed, recovered by a retry or not: a servo error that no
    // retry fixed, plus every timed-out or unparseable transaction attempt.
    let d = bus.driver.stats();
    stats.bus_errors = last_errors + d.timeouts + d.parse_errors;
    stats.retries = d.retries;
    if bus.torque_off_at_exit && !bus.torque_off_sent {
        bus.torque_off_sent = bus.torque_off().is_ok();
    }
    bus.run_ended = true;
    stats
}
