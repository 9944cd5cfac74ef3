//! Wiring: every buffer between the threads and every thread's state, allocated and checked
//! before any thread starts (a bad option or limit is an error, never a half-started run).

use firmware_bridge::arm::{ArmDescription, MAX_JOINTS};
use models::config::ModelConfig;
use models::policy::PolicyParts;

use super::messages::{CameraFrame, ChunkMsg, ExpertOutput, FrameSet, JointStateMsg};
use super::policy_thread::{ExpertSchedule, InlineExpert, NanAfter, PolicyWorker};
use super::record::{ChunkRecorder, ExpertRecorder};
use super::workers::{CameraWorker, ExpertWorker, StallAfter};
use super::{EmulatedLatency, ReadyArm, SystemConfig, SystemError, check};
use crate::chunk::{ChunkPlayer, PlayerConfig};
use crate::observe::Camera;
use crate::rt::RtRequest;
use crate::safety::{ArmSafety, aloha_limits};
use crate::sync::triple_buffer::{Reader, Writer, triple_buffer};

/// The seed of expert `j`'s robustness-probe noise: one stream per expert.
fn expert_seed(seed: u64, j: usize) -> u64 {
    seed ^ (0x9E37_79B9_7F4A_7C15u64.wrapping_mul(j as u64 + 1))
}

/// Everything the threads of one run own, ready to start.
pub(super) struct Wiring {
    pub cfg: SystemConfig,
    /// Joints of all arms together (= the model's action width).
    pub dim: usize,
    pub period_ns: u64,
    pub ticks: u64,
    /// Samples each per-tick recorder holds.
    pub capacity: usize,
    pub record: bool,
    pub camera: CameraWorker,
    pub experts: Vec<ExpertWorker>,
    pub policy: PolicyWorker,
    pub player: ChunkPlayer,
    pub chunks: Reader<ChunkMsg>,
    pub joints: Writer<JointStateMsg>,
    pub arms: Vec<(ReadyArm, ArmSafety)>,
    /// The control thread's real-time settings (the bare-loop peer takes the same).
    pub control_rt: RtRequest,
    pub bus_rt: RtRequest,
}

/// Every check [`wire`] makes that needs no arm on its bus — the options, the cameras
/// against the model, the arms' joints against its action width, each arm's safety limits
/// — so that a run refused is refused before any arm is torqued. `arms`: each arm's name
/// and description, in bus order.
pub fn preflight(
    cfg: &SystemConfig,
    model: &ModelConfig,
    cameras: &[Box<dyn Camera>],
    arms: &[(&str, &ArmDescription)],
) -> Result<(), SystemError> {
    check(cfg)?;
    if let Some((j, _)) = cfg.stall_expert.filter(|(j, _)| *j >= model.experts.len()) {
        return Err(SystemError::Config(format!(
            "stall_expert {j}: the model has {} experts (0–{})",
            model.experts.len(),
            model.experts.len().saturating_sub(1)
        )));
    }
    if cameras.len() != model.cameras.count {
        return Err(SystemError::Count {
            what: "cameras",
            got: cameras.len(),
            want: model.cameras.count,
        });
    }
    let (h, w) = cameras.first().map_or((0, 0), |c| (c.height(), c.width()));
    if let Some(c) = cameras.iter().find(|c| (c.height(), c.width()) != (h, w)) {
        return Err(SystemError::CameraSize {
            name: c.name().to_owned(),
            height: c.height(),
            width: c.width(),
        });
    }
    let dim = model.action.dim;
    let joints: usize = arms.iter().map(|(_, a)| a.joints().len()).sum();
    if joints != dim || dim > 2 * MAX_JOINTS {
        return Err(SystemError::ActionWidth { joints, dim });
    }
    for (name, arm) in arms {
        safety_of(cfg, name, arm)?;
    }
    Ok(())
}

/// Arm `name`'s safety state machine under `cfg`'s limits.
fn safety_of(
    cfg: &SystemConfig,
    name: &str,
    arm: &ArmDescription,
) -> Result<ArmSafety, SystemError> {
    let err = |source| SystemError::Safety {
        arm: name.to_owned(),
        source,
    };
    let limits =
        aloha_limits(arm, cfg.max_step_deg.to_radians(), cfg.gripper_max_step).map_err(err)?;
    ArmSafety::new(&limits, cfg.safety).map_err(err)
}

/// Checks the run against the model ([`preflight`]) and allocates everything it needs.
pub(super) fn wire(
    cfg: &SystemConfig,
    parts: PolicyParts,
    cameras: Vec<Box<dyn Camera>>,
    arms: Vec<ReadyArm>,
    record: bool,
) -> Result<Wiring, SystemError> {
    let named: Vec<(&str, &ArmDescription)> = arms
        .iter()
        .map(|a| (a.name.as_str(), a.bus.arm()))
        .collect();
    preflight(cfg, &parts.cfg, &cameras, &named)?;
    let model = &parts.cfg;
    let (h, w) = cameras.first().map_or((0, 0), |c| (c.height(), c.width()));
    let dim = model.action.dim;
    let period_ns = (1e9 / cfg.rate_hz) as u64;
    let ticks = (cfg.duration_s * cfg.rate_hz).round().max(1.0) as u64;
    let capacity = (ticks as usize + 16).min(1 << 20);
    // An expert publishes at most once per camera frame.
    let expert_capacity = ((cfg.duration_s * cfg.camera_hz).ceil() as usize + 16).min(1 << 20);

    let (to_policy, frames_for_policy) = triple_buffer(&FrameSet::new(cameras.len(), h, w));
    let (chunk_tx, chunk_rx) = triple_buffer(&ChunkMsg::new(model.action.chunk * dim));
    let (joint_tx, joint_rx) = triple_buffer(&JointStateMsg::new());
    let mut to_experts = Vec::new();
    let mut experts = Vec::new();
    let mut expert_readers = Vec::new();
    let mut inline = Vec::new();
    // `auto` is resolved by the launcher's warm-up; a run started without one is threaded.
    // The record (closed-loop eval) is made by expert threads only.
    let inline_schedule = cfg.expert_schedule == ExpertSchedule::Inline && !record;
    for (j, runner) in parts.experts.into_iter().enumerate() {
        let kind = model.experts[j].kind;
        if inline_schedule {
            let out = ExpertOutput::new(runner.head_output().len(), runner.embed().len());
            inline.push(InlineExpert {
                name: format!("{j}:{}", kind.name()),
                runner,
                out,
            });
            continue;
        }
        let (ftx, frx) = triple_buffer(&CameraFrame::new(h, w));
        to_experts.push((runner.camera(), ftx));
        let out = ExpertOutput::new(runner.head_output().len(), runner.embed().len());
        let (etx, erx) = triple_buffer(&out);
        expert_readers.push(erx);
        experts.push(ExpertWorker {
            name: format!("{j}:{}", kind.name()),
            runner,
            frames: frx,
            out: etx,
            period_ns: if cfg.expert_hz > 0.0 {
                (1e9 / cfg.expert_hz) as u64
            } else {
                0
            },
            perturb_sigma: cfg.perturb_sigma,
            seed: expert_seed(cfg.probe_seed.unwrap_or(cfg.seed), j),
            stall: cfg
                .stall_expert
                .filter(|(e, _)| *e == j)
                .map(|(_, s)| StallAfter {
                    after_ns: (s * 1e9) as u64,
                }),
            record: record.then(|| ExpertRecorder::new(kind.out_dim(), expert_capacity)),
            latency_ns: cfg
                .emulated_latency
                .map_or(0, |l| EmulatedLatency::ns(l.expert_ms)),
        });
    }
    let camera = CameraWorker {
        cameras,
        to_policy,
        to_experts,
        period_ns: (1e9 / cfg.camera_hz) as u64,
        latency_ns: cfg
            .emulated_latency
            .map_or(0, |l| EmulatedLatency::ns(l.camera_ms)),
    };
    let policy = PolicyWorker {
        cfg: model.clone(),
        head: parts.head,
        frames: frames_for_policy,
        joints: joint_rx,
        experts: expert_readers,
        inline,
        chunk_reach_ns: model.action.chunk as u64 * period_ns,
        chunks: chunk_tx,
        staleness: cfg.staleness,
        seed: cfg.seed,
        nan_after: cfg.nan_after_s.map(|s| NanAfter {
            after_ns: (s * 1e9) as u64,
        }),
        latency_ns: cfg
            .emulated_latency
            .map_or(0, |l| EmulatedLatency::ns(l.policy_ms)),
        // A chunk needs a new frame set: at most one per camera frame.
        record: record.then(|| {
            ChunkRecorder::new(
                model.action.chunk * dim,
                model.experts.len(),
                expert_capacity,
            )
        }),
    };
    let player = ChunkPlayer::new(PlayerConfig {
        dim,
        chunk_len: model.action.chunk,
        step_ns: period_ns,
        blend: cfg.blend,
        max_chunks: model.action.chunk.max(2),
    })?;
    let control_rt = RtRequest {
        fifo_priority: cfg.fifo_priority,
        cpu: Some(
            cfg.control_cpu
                .unwrap_or_else(|| crate::rt::cpu_count().saturating_sub(1)),
        ),
        lock_memory: cfg.mlockall,
    };
    let bus_rt = RtRequest {
        fifo_priority: cfg.fifo_priority.map(|p| p.saturating_sub(1).max(1)),
        cpu: None,
        lock_memory: false,
    };
    let arms = arms
        .into_iter()
        .map(|arm| {
            let safety = safety_of(cfg, &arm.name, arm.bus.arm())?;
            Ok((arm, safety))
        })
        .collect::<Result<Vec<_>, SystemError>>()?;
    Ok(Wiring {
        cfg: cfg.clone(),
        dim,
        period_ns,
        ticks,
        capacity,
        record,
        camera,
        experts,
        policy,
        player,
        chunks: chunk_rx,
        joints: joint_tx,
        arms,
        control_rt,
        bus_rt,
    })
}
