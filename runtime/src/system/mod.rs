//! The whole system on threads: a camera thread, one thread per expert, the policy thread,
//! the control thread (fixed rate, absolute deadlines, SCHED_FIFO where permitted) and one
//! bus thread per arm, joined by triple buffers (latest value wins):
//!
//! ```text
//! cameras ─FrameSet─▶ policy ─ChunkMsg─▶ control ─ArmCommandMsg─▶ bus (per arm)
//!    └─CameraFrame─▶ experts ─ExpertOutput─▶ policy ◀─JointStateMsg─ control ◀─ArmStateMsg─┘
//! ```
//! Every thread owns its model state and buffers; nothing is shared but the buffers'
//! atomics and a stop flag. Threads hand their recorders back when they stop and the
//! report is built from them.

pub mod bus;
pub mod control;
#[cfg(any(test, feature = "testing"))]
pub mod loop_fixture;
pub mod messages;
pub mod policy_thread;
pub mod record;
mod report;
#[cfg(test)]
mod tests;
mod threads;
pub(crate) use threads::EXPERT_NICE;
pub use threads::{BUS_OFFSET_NS, EPOCH_DELAY_NS};
mod wire;
pub use wire::preflight;
pub mod workers;

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use firmware_bridge::arm::ArmDescription;
use firmware_bridge::transport::Transport;
use models::policy::PolicyParts;
use serde::Deserialize;

use crate::chunk::Blend;
use crate::clock::Clock;
use crate::observe::Camera;
use crate::safety::{JointLimit, SafetyConfig, SafetyError, aloha_limits};
use crate::telemetry::RunReport;
use bus::ArmBus;
use messages::ArmStateMsg;
use policy_thread::{ExpertSchedule, StalenessConfig};
use record::Recording;

/// Every run-time option (the `[run]` table of `midmoe run --config FILE`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SystemConfig {
    /// Control rate, Hz (default: the `aloha-sim` rig's).
    pub rate_hz: f64,
    /// How long the control loop runs, seconds (rounded to whole ticks, at least one).
    pub duration_s: f64,
    /// How successive chunks are blended when played back.
    pub blend: Blend,
    /// Each arm's safety layer: watchdog, faults, hold and torque-off policy.
    pub safety: SafetyConfig,
    /// Per-tick bound on each joint's command change, degrees (default: the `aloha-sim`
    /// rig's step bound).
    pub max_step_deg: f32,
    /// Per-tick bound on the gripper command change, normalised units (default: the rig's).
    pub gripper_max_step: f32,
    /// When the policy treats an expert output as too old, and what it does then.
    pub staleness: StalenessConfig,
    /// Expert rate, Hz (0: as fast as frames come), on [`ExpertSchedule::Threads`].
    pub expert_hz: f64,
    /// Where the experts run: their own threads, inline in the policy's pipeline, or
    /// chosen at start by measurement (`auto`).
    pub expert_schedule: ExpertSchedule,
    /// Camera capture rate, Hz (ALOHA's cameras give 50–60 fps; a new observation waits
    /// up to one period for fresh frames, and that wait is part of how long a chunk must
    /// reach, see `launch::warmup`).
    pub camera_hz: f64,
    /// Robustness probe: σ of the noise added to every expert output (0 = off).
    pub perturb_sigma: f32,
    /// Seed of the policy's DDIM noise and (one stream per expert) the robustness probe's.
    pub seed: u64,
    /// Seed of the robustness probe's noise instead of `seed`, so that runs with the same
    /// DDIM noise can differ in the probe's alone (`midmoe eval --world`'s realisations).
    pub probe_seed: Option<u64>,
    /// SCHED_FIFO priority of the control and bus threads (None: leave SCHED_OTHER).
    pub fifo_priority: Option<u8>,
    /// CPU the control thread is pinned to (None: the last CPU).
    pub control_cpu: Option<usize>,
    /// Lock the process's memory (`mlockall`) so the control thread never page-faults.
    pub mlockall: bool,
    /// Turn torque off when the run ends (or on Ctrl-C).
    pub torque_off_at_exit: bool,
    /// Fault injection: expert `0` stops publishing after `1` seconds.
    pub stall_expert: Option<(usize, f64)>,
    /// Fault injection: every chunk after this many seconds carries a NaN.
    pub nan_after_s: Option<f64>,
    /// On a lockstep clock, where computing takes no simulated time: how long each stage
    /// takes in simulated time. Each output is published only once its stage's latency has
    /// passed since its input was taken (`None`: as soon as it is computed — real time).
    pub emulated_latency: Option<EmulatedLatency>,
}

/// Simulated time each stage takes on a lockstep clock (configured, so a run depends on
/// seeds only; a measured figure — the warm-up's, say — may be written here).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EmulatedLatency {
    /// From a camera tick to its frames reaching the policy and the experts, ms.
    pub camera_ms: f64,
    /// One expert run, ms.
    pub expert_ms: f64,
    /// One policy inference (observation to chunk), ms.
    pub policy_ms: f64,
}

impl Default for EmulatedLatency {
    /// A camera's frame a tick late, the compact expert and policy at about their speed on
    /// a 2-core CPU.
    fn default() -> Self {
        Self {
            camera_ms: 5.0,
            expert_ms: 10.0,
            policy_ms: 90.0,
        }
    }
}

impl SystemConfig {
    /// The safety layer's limits for `arm` under this config's step bound (degrees through
    /// `f32::to_radians`): what a run commands within, and what a judge of its ticks checks.
    pub fn arm_limits(&self, arm: &ArmDescription) -> Result<Vec<JointLimit>, SafetyError> {
        aloha_limits(arm, self.max_step_deg.to_radians(), self.gripper_max_step)
    }
}

impl EmulatedLatency {
    fn ns(ms: f64) -> u64 {
        (ms.max(0.0) * 1e6) as u64
    }
}

impl Default for SystemConfig {
    /// The defaults on the `aloha-sim` rig ([`SystemConfig::for_rig`]).
    fn default() -> Self {
        Self::for_rig(midmoe_rig::Rig::aloha_sim())
    }
}

impl SystemConfig {
    /// The defaults on `rig`: its control rate and per-tick step bound, the rest the same
    /// on every rig.
    pub fn for_rig(rig: &midmoe_rig::Rig) -> Self {
        Self {
            rate_hz: rig.control_rate_hz(),
            duration_s: 10.0,
            blend: Blend::default(),
            safety: SafetyConfig::default(),
            max_step_deg: rig.step_bound().joint_deg,
            gripper_max_step: rig.step_bound().gripper,
            staleness: StalenessConfig::default(),
            expert_hz: 5.0,
            expert_schedule: ExpertSchedule::Auto,
            camera_hz: 50.0,
            perturb_sigma: 0.0,
            seed: 0,
            probe_seed: None,
            fifo_priority: Some(80),
            control_cpu: None,
            mlockall: true,
            torque_off_at_exit: true,
            stall_expert: None,
            nan_after_s: None,
            emulated_latency: None,
        }
    }
}

/// Why the system could not run.
#[derive(Debug, thiserror::Error)]
pub enum SystemError {
    /// The run's configuration is inconsistent; the text says how.
    #[error("{0}")]
    Config(String),
    /// An arm's safety limits refused its configuration.
    #[error("arm {arm}")]
    Safety {
        /// The arm.
        arm: String,
        /// What the safety layer refused.
        #[source]
        source: crate::safety::SafetyError,
    },
    /// The action chunker refused its configuration.
    #[error(transparent)]
    Chunk(#[from] crate::chunk::ChunkError),
    /// The arms' joints and the model's action width disagree.
    #[error(
        "the arms have {joints} joints in all; the model's actions have {dim} values (at most 32 are driven)"
    )]
    ActionWidth {
        /// Joints of all arms together.
        joints: usize,
        /// Values in one model action.
        dim: usize,
    },
    /// Another number of inputs than the model takes.
    #[error("{what}: {got} given, the model takes {want}")]
    Count {
        /// What was counted.
        what: &'static str,
        /// How many were given.
        got: usize,
        /// How many the model takes.
        want: usize,
    },
    /// A camera's frame size differs from the others'.
    #[error("camera {name}: {height}×{width}, all cameras must share one size")]
    CameraSize {
        /// The camera.
        name: String,
        /// Its frame height.
        height: usize,
        /// Its frame width.
        width: usize,
    },
    /// A thread of the run panicked (the field names which).
    #[error("a {0} thread panicked")]
    ThreadPanicked(&'static str),
    /// The OS refused to start a thread.
    #[error("cannot start the {thread} thread")]
    Spawn {
        /// The thread's name.
        thread: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}

/// One arm ready to run: its bus brought up and its first state read.
pub struct ReadyArm {
    /// What the report calls it (ALOHA: left, right).
    pub name: String,
    /// The arm on its bus, brought up (torque on, holding where it was).
    pub bus: ArmBus<Box<dyn Transport>>,
    /// The state read at bring-up: the bus thread publishes it first.
    pub initial: ArmStateMsg,
}

/// Names and numbers the report carries that the system cannot know itself.
pub struct RunLabels {
    /// The model's name, as the report shows it.
    pub model: String,
    /// The compute backend the model runs on, as the report shows it.
    pub backend: String,
}

impl SystemConfig {
    /// Refuses what cannot run, naming the option.
    pub fn validate(&self) -> Result<(), SystemError> {
        check(self)
    }
}

/// The control rates a run may have, Hz: at least a tick a second (the watchdog and the
/// per-tick step bound are counted in ticks: a slower loop holds a stale goal for seconds,
/// and one sleep would outlast a Ctrl-C), at most one per millisecond (a bus cycle of two
/// X-series arms at 1 Mbps takes about that).
pub const RATE_RANGE_HZ: std::ops::RangeInclusive<f64> = 1.0..=1000.0;
/// The longest run, seconds (30 days): the report's recorders are sized at the start.
pub const MAX_DURATION_S: f64 = 30.0 * 86_400.0;
/// The fastest camera or expert rate, Hz.
pub const MAX_SENSOR_HZ: f64 = 1000.0;

fn check(cfg: &SystemConfig) -> Result<(), SystemError> {
    let bad = |what: String| Err(SystemError::Config(what));
    if !(cfg.rate_hz.is_finite() && RATE_RANGE_HZ.contains(&cfg.rate_hz)) {
        return bad(format!(
            "rate_hz {} is outside {}–{} Hz (at least a tick a second for the watchdog and the per-tick bound, at most one per bus cycle)",
            cfg.rate_hz,
            RATE_RANGE_HZ.start(),
            RATE_RANGE_HZ.end()
        ));
    }
    if !(cfg.duration_s.is_finite() && cfg.duration_s > 0.0 && cfg.duration_s <= MAX_DURATION_S) {
        return bad(format!(
            "duration_s {} must be positive and at most {MAX_DURATION_S} s (30 days)",
            cfg.duration_s
        ));
    }
    if !(cfg.camera_hz.is_finite() && cfg.camera_hz > 0.0 && cfg.camera_hz <= MAX_SENSOR_HZ) {
        return bad(format!(
            "camera_hz {} must be positive and at most {MAX_SENSOR_HZ}",
            cfg.camera_hz
        ));
    }
    if !(cfg.expert_hz.is_finite() && cfg.expert_hz >= 0.0 && cfg.expert_hz <= MAX_SENSOR_HZ) {
        return bad(format!(
            "expert_hz {} must be within 0–{MAX_SENSOR_HZ} (0: every camera frame)",
            cfg.expert_hz
        ));
    }
    if !(cfg.perturb_sigma.is_finite() && cfg.perturb_sigma >= 0.0) {
        return bad("perturb_sigma must be ≥ 0 and finite".to_owned());
    }
    if let Some(s) = cfg.nan_after_s.filter(|s| !(s.is_finite() && *s >= 0.0)) {
        return bad(format!("nan_after_s {s} must be ≥ 0 and finite"));
    }
    if let Some((j, s)) = cfg
        .stall_expert
        .filter(|(_, s)| !(s.is_finite() && *s >= 0.0))
    {
        return bad(format!(
            "stall_expert {j}@{s}: the time must be ≥ 0 and finite"
        ));
    }
    if cfg.expert_schedule == ExpertSchedule::Inline
        && (cfg.perturb_sigma > 0.0 || cfg.stall_expert.is_some())
    {
        return bad(
            "expert_schedule inline runs no robustness probe or stalled expert: use threads"
                .to_owned(),
        );
    }
    if !(cfg.max_step_deg.is_finite() && cfg.max_step_deg > 0.0) {
        return bad("max_step_deg must be positive and finite".to_owned());
    }
    if !(cfg.staleness.max_age_ms.is_finite() && cfg.staleness.max_age_ms >= 0.0) {
        return bad("staleness.max_age_ms must be ≥ 0 and finite".to_owned());
    }
    Ok(())
}

/// Runs everything for `cfg.duration_s` (or until `stop` is set, e.g. by Ctrl-C) and
/// returns the report. The arms hold when the run ends; torque goes off if configured.
pub fn run_system(
    cfg: &SystemConfig,
    parts: PolicyParts,
    cameras: Vec<Box<dyn Camera>>,
    arms: Vec<ReadyArm>,
    clock: Arc<dyn Clock>,
    stop: Arc<AtomicBool>,
    labels: RunLabels,
) -> Result<RunReport, SystemError> {
    run_system_recorded(cfg, parts, cameras, arms, clock, stop, labels, false)
        .map(|(report, _)| report)
}

/// As [`run_system`]; with `record`, also every tick's measured joints and every expert
/// output (see [`record`]), preallocated for the whole run.
#[allow(clippy::too_many_arguments)]
pub fn run_system_recorded(
    cfg: &SystemConfig,
    parts: PolicyParts,
    cameras: Vec<Box<dyn Camera>>,
    arms: Vec<ReadyArm>,
    clock: Arc<dyn Clock>,
    stop: Arc<AtomicBool>,
    labels: RunLabels,
    record: bool,
) -> Result<(RunReport, Option<Recording>), SystemError> {
    run_wired(
        cfg, parts, cameras, arms, &*clock, &stop, &labels, record, None,
    )
}

/// Wire, start and join the threads, then build the report; `fail_spawn` (tests) names a
/// thread whose start fails.
#[allow(clippy::too_many_arguments)]
fn run_wired(
    cfg: &SystemConfig,
    parts: PolicyParts,
    cameras: Vec<Box<dyn Camera>>,
    arms: Vec<ReadyArm>,
    clock: &dyn Clock,
    stop: &AtomicBool,
    labels: &RunLabels,
    record: bool,
    fail_spawn: Option<&str>,
) -> Result<(RunReport, Option<Recording>), SystemError> {
    let wiring = wire::wire(cfg, parts, cameras, arms, record)?;
    let period_ns = wiring.period_ns;
    let joined = threads::run_threads(wiring, clock, stop, fail_spawn)?;
    Ok(report::build_report(
        labels,
        cfg.rate_hz,
        cfg.perturb_sigma,
        period_ns,
        joined,
    ))
}
