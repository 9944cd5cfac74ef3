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
pub mod loop_fixture;
pub mod messages;
pub mod policy_thread;
pub mod record;
pub mod workers;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread;

use firmware_bridge::transport::Transport;
use models::policy::PolicyParts;
use serde::Deserialize;

use crate::alloc_count;
use crate::chunk::{Blend, ChunkPlayer, PlayerConfig};
use crate::clock::Clock;
use crate::jitter::bare_sleep_loop;
use crate::latency::LatencyRecorder;
use crate::observe::Camera;
use crate::rt::{RtRequest, apply_to_current_thread};
use crate::safety::{ArmSafety, SafetyConfig, aloha_limits};
use crate::sync::triple_buffer::triple_buffer;
use crate::telemetry::{ArmReport, ExpertReport, RtReport, RunReport, ms, us};
use bus::{ArmBus, BusSchedule, run_bus};
use control::{ArmPort, ControlLoop, run_control};
use messages::{
    ArmCommandMsg, ArmStateMsg, CameraFrame, ChunkMsg, ExpertOutput, FrameSet, JointStateMsg,
};
use policy_thread::{NanAfter, PolicyWorker, StalenessConfig};
use record::{ExpertRecorder, Recording, TickRecorder};
use workers::{CameraWorker, ExpertWorker, StallAfter};

/// Every run-time option (the `[run]` table of `midmoe run --config FILE`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SystemConfig {
    /// Control rate, Hz (ALOHA: 50).
    pub rate_hz: f64,
    pub duration_s: f64,
    pub blend: Blend,
    pub safety: SafetyConfig,
    /// Per-tick bound on each joint's command change, degrees (LeRobot ALOHA: 5).
    pub max_step_deg: f32,
    /// Per-tick bound on the gripper command change (normalised units).
    pub gripper_max_step: f32,
    pub staleness: StalenessConfig,
    /// Expert rate, Hz (0: as fast as frames come).
    pub expert_hz: f64,
    /// Camera capture rate, Hz.
    pub camera_hz: f64,
    /// Robustness probe: σ of the noise added to every expert output (0 = off).
    pub perturb_sigma: f32,
    pub seed: u64,
    /// SCHED_FIFO priority of the control and bus threads (None: leave SCHED_OTHER).
    pub fifo_priority: Option<u8>,
    /// CPU the control thread is pinned to (None: the last CPU).
    pub control_cpu: Option<usize>,
    pub mlockall: bool,
    /// Turn torque off when the run ends (or on Ctrl-C).
    pub torque_off_at_exit: bool,
    /// Fault injection: expert `0` stops publishing after `1` seconds.
    pub stall_expert: Option<(usize, f64)>,
    /// Fault injection: every chunk after this many seconds carries a NaN.
    pub nan_after_s: Option<f64>,
}

impl Default for SystemConfig {
    fn default() -> Self {
        Self {
            rate_hz: 50.0,
            duration_s: 10.0,
            blend: Blend::default(),
            safety: SafetyConfig::default(),
            max_step_deg: 5.0,
            gripper_max_step: 0.1,
            staleness: StalenessConfig::default(),
            expert_hz: 5.0,
            camera_hz: 25.0,
            perturb_sigma: 0.0,
            seed: 0,
            fifo_priority: Some(80),
            control_cpu: None,
            mlockall: true,
            torque_off_at_exit: true,
            stall_expert: None,
            nan_after_s: None,
        }
    }
}

/// Why the system could not run.
#[derive(Debug, thiserror::Error)]
pub enum SystemError {
    #[error("{0}")]
    Config(String),
    #[error("arm {arm}: {source}")]
    Safety {
        arm: String,
        #[source]
        source: crate::safety::SafetyError,
    },
    #[error(transparent)]
    Chunk(#[from] crate::chunk::ChunkError),
    #[error(
        "the arms have {joints} joints in all; the model's actions have {dim} values (at most 32 are driven)"
    )]
    ActionWidth { joints: usize, dim: usize },
    #[error("{what}: {got} given, the model takes {want}")]
    Count {
        what: &'static str,
        got: usize,
        want: usize,
    },
    #[error("camera {name}: {height}×{width}, all cameras must share one size")]
    CameraSize {
        name: String,
        height: usize,
        width: usize,
    },
    #[error("a {0} thread panicked")]
    ThreadPanicked(&'static str),
    #[error("cannot start a thread: {0}")]
    Spawn(#[source] std::io::Error),
}

/// The experts' nice value: below the policy thread's share of a busy CPU (nice 5 ≈ a third
/// of nice 0's weight), since the policy's latency decides whether chunks keep up and a
/// stale expert is masked anyway.
const EXPERT_NICE: i32 = 5;

/// One arm ready to run: its bus brought up and its first state read.
pub struct ReadyArm {
    /// What the report calls it (ALOHA: left, right).
    pub name: String,
    pub bus: ArmBus<Box<dyn Transport>>,
    pub initial: ArmStateMsg,
}

/// Names and numbers the report carries that the system cannot know itself.
pub struct RunLabels {
    pub model: String,
    pub backend: String,
}

impl SystemConfig {
    /// Refuses what cannot run, naming the option.
    pub fn validate(&self) -> Result<(), SystemError> {
        check(self)
    }
}

fn check(cfg: &SystemConfig) -> Result<(), SystemError> {
    let bad = |what: &str| Err(SystemError::Config(what.to_owned()));
    if !(cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0) {
        return bad("rate_hz must be positive and finite");
    }
    if !(cfg.duration_s.is_finite() && cfg.duration_s > 0.0) {
        return bad("duration_s must be positive and finite");
    }
    if !(cfg.camera_hz.is_finite() && cfg.camera_hz > 0.0) {
        return bad("camera_hz must be positive and finite");
    }
    if !(cfg.expert_hz.is_finite() && cfg.expert_hz >= 0.0) {
        return bad("expert_hz must be ≥ 0 and finite");
    }
    if !(cfg.perturb_sigma.is_finite() && cfg.perturb_sigma >= 0.0) {
        return bad("perturb_sigma must be ≥ 0 and finite");
    }
    if !(cfg.max_step_deg.is_finite() && cfg.max_step_deg > 0.0) {
        return bad("max_step_deg must be positive and finite");
    }
    if !(cfg.staleness.max_age_ms.is_finite() && cfg.staleness.max_age_ms >= 0.0) {
        return bad("staleness.max_age_ms must be ≥ 0 and finite");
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
    check(cfg)?;
    let model = &parts.cfg;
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
    let joints: usize = arms.iter().map(|a| a.bus.arm().joints().len()).sum();
    if joints != dim || dim > 2 * messages::MAX_JOINTS {
        return Err(SystemError::ActionWidth { joints, dim });
    }
    let period_ns = (1e9 / cfg.rate_hz) as u64;
    let ticks = (cfg.duration_s * cfg.rate_hz).round().max(1.0) as u64;
    let capacity = (ticks as usize + 16).min(1 << 20);
    // An expert publishes at most once per camera frame.
    let expert_capacity = ((cfg.duration_s * cfg.camera_hz).ceil() as usize + 16).min(1 << 20);

    // The buffers between the threads, all allocated here.
    let (to_policy, frames_for_policy) = triple_buffer(&FrameSet::new(cameras.len(), h, w));
    let (chunk_tx, chunk_rx) = triple_buffer(&ChunkMsg::new(model.action.chunk * dim));
    let (joint_tx, joint_rx) = triple_buffer(&JointStateMsg::new());
    let mut to_experts = Vec::new();
    let mut expert_workers = Vec::new();
    let mut expert_readers = Vec::new();
    let stall = cfg.stall_expert;
    for (j, runner) in parts.experts.into_iter().enumerate() {
        let (ftx, frx) = triple_buffer(&CameraFrame::new(h, w));
        to_experts.push((runner.camera(), ftx));
        let out = ExpertOutput::new(runner.head_output().len(), runner.embed().len());
        let (etx, erx) = triple_buffer(&out);
        expert_readers.push(erx);
        let name = format!("{j}:{}", model.experts[j].kind.name());
        expert_workers.push(ExpertWorker {
            name,
            runner,
            frames: frx,
            out: etx,
            period_ns: if cfg.expert_hz > 0.0 {
                (1e9 / cfg.expert_hz) as u64
            } else {
                0
            },
            perturb_sigma: cfg.perturb_sigma,
            seed: cfg.seed ^ (0x9E37_79B9_7F4A_7C15u64.wrapping_mul(j as u64 + 1)),
            stall: stall.filter(|(e, _)| *e == j).map(|(_, s)| StallAfter {
                after_ns: (s * 1e9) as u64,
            }),
            record: record
                .then(|| ExpertRecorder::new(model.experts[j].kind.out_dim(), expert_capacity)),
        });
    }
    let camera_worker = CameraWorker {
        cameras,
        to_policy,
        to_experts,
        period_ns: (1e9 / cfg.camera_hz) as u64,
    };
    let policy = PolicyWorker {
        cfg: model.clone(),
        head: parts.head,
        frames: frames_for_policy,
        joints: joint_rx,
        experts: expert_readers,
        chunks: chunk_tx,
        staleness: cfg.staleness,
        seed: cfg.seed,
        nan_after: cfg.nan_after_s.map(|s| NanAfter {
            after_ns: (s * 1e9) as u64,
        }),
    };
    let player = ChunkPlayer::new(PlayerConfig {
        dim,
        chunk_len: model.action.chunk,
        step_ns: period_ns,
        blend: cfg.blend,
        max_chunks: model.action.chunk.max(2),
    })?;

    let rt_request = RtRequest {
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
    let arm_names: Vec<String> = arms.iter().map(|a| a.name.clone()).collect();
    // Every arm's safety layer before any thread starts (a bad limit is an error, not a
    // half-started run).
    let safeties = arms
        .iter()
        .zip(&arm_names)
        .map(|(arm, name)| {
            let err = |source| SystemError::Safety {
                arm: name.clone(),
                source,
            };
            let limits = aloha_limits(
                arm.bus.arm(),
                cfg.max_step_deg.to_radians(),
                cfg.gripper_max_step,
            )
            .map_err(err)?;
            ArmSafety::new(&limits, cfg.safety).map_err(err)
        })
        .collect::<Result<Vec<_>, _>>()?;

    // Progress the main thread watches to end the warm-up; the bus threads' own stop flag
    // is set only after the control loop has ended, so the arms are read to the last tick.
    let chunks_published = AtomicU64::new(0);
    let expert_runs: Vec<AtomicU64> = (0..expert_workers.len())
        .map(|_| AtomicU64::new(0))
        .collect();
    let bus_stop = AtomicBool::new(false);
    let start_ns = clock.now_ns();
    // The control loop's first tick, late enough for every thread to have started; the
    // bus threads run their own tickers from it (see `bus::BusSchedule`).
    let epoch_ns = start_ns + 50_000_000;
    thread::scope(|s| -> Result<(RunReport, Option<Recording>), SystemError> {
        let clock: &dyn Clock = &*clock;
        let stop: &AtomicBool = &stop;
        let spawn = |name: &str| thread::Builder::new().name(name.to_owned());

        // A thread that cannot start ends the run: every started thread sees the stop flags
        // (the scope joins them), so a failed start never hangs.
        let spawn_failed = |e: std::io::Error| {
            stop.store(true, Ordering::Release);
            bus_stop.store(true, Ordering::Release);
            SystemError::Spawn(e)
        };
        let mut ports = Vec::new();
        let mut bus_handles = Vec::new();
        let mut offset = 0;
        for ((a, arm), safety) in arms.into_iter().enumerate().zip(safeties) {
            let n = arm.bus.arm().joints().len();
            let (cmd_tx, cmd_rx) = triple_buffer(&ArmCommandMsg::new(n));
            let (state_tx, state_rx) = triple_buffer(&arm.initial);
            let (bus_rt, bus_stop) = (&bus_rt, &bus_stop);
            let h = spawn(&format!("bus-{a}"))
                .spawn_scoped(s, move || {
                    alloc_count::count_this_thread();
                    let _ = apply_to_current_thread(bus_rt);
                    let schedule = BusSchedule {
                        epoch_ns,
                        period_ns,
                        offset_ns: 100_000,
                    };
                    run_bus(
                        arm.bus,
                        clock,
                        schedule,
                        cmd_rx,
                        state_tx,
                        arm.initial,
                        bus_stop,
                        capacity,
                    )
                })
                .map_err(spawn_failed)?;
            ports.push(ArmPort::new(
                arm_names[a].clone(),
                offset,
                n,
                state_rx,
                cmd_tx,
                None,
                safety,
            ));
            bus_handles.push(h);
            offset += n;
        }

        let cam = spawn("cameras")
            .spawn_scoped(s, move || {
                alloc_count::count_this_thread();
                camera_worker.run(clock, stop, capacity)
            })
            .map_err(spawn_failed)?;
        let mut experts = Vec::new();
        for (e, runs) in expert_workers.into_iter().zip(&expert_runs) {
            experts.push(
                spawn("expert")
                    .spawn_scoped(s, move || {
                        alloc_count::count_this_thread();
                        // Raising one's own nice is always permitted.
                        let _ = crate::rt::set_this_thread_nice(EXPERT_NICE);
                        e.run(clock, start_ns, stop, runs, capacity)
                    })
                    .map_err(SystemError::Spawn)?,
            );
        }
        let published = &chunks_published;
        let pol = spawn("policy")
            .spawn_scoped(s, move || {
                alloc_count::count_this_thread();
                policy.run(clock, start_ns, stop, published, capacity)
            })
            .map_err(spawn_failed)?;

        // The peer: a bare absolute-deadline sleep loop with the same real-time settings,
        // half a period out of phase so the two never wake together.
        let rt_request = &rt_request;
        let bare = spawn("bare-loop")
            .spawn_scoped(s, move || {
                let _ = apply_to_current_thread(rt_request);
                clock.sleep_until(clock.now_ns() + period_ns / 2);
                let mut r = LatencyRecorder::with_capacity(capacity);
                bare_sleep_loop(clock, cfg.rate_hz, ticks, stop, &mut r);
                r
            })
            .map_err(spawn_failed)?;

        let dim_for_loop = dim;
        let control = spawn("control")
            .spawn_scoped(s, move || {
                alloc_count::count_this_thread();
                let outcome = apply_to_current_thread(rt_request);
                if let Some(w) = outcome.warning() {
                    eprintln!("warning: control thread: {w}");
                }
                let mut ctl = ControlLoop::new(
                    ports,
                    chunk_rx,
                    joint_tx,
                    player,
                    dim_for_loop,
                    3 * period_ns + 50_000_000,
                    capacity,
                );
                if record {
                    ctl = ctl.with_recorder(TickRecorder::new(dim_for_loop, capacity));
                }
                let timing =
                    run_control(&mut ctl, clock, epoch_ns, period_ns, ticks, stop, capacity);
                (ctl, timing, outcome)
            })
            .map_err(spawn_failed)?;

        // Warm-up ends with the first chunk; allocations are counted from there.
        let mut allocs_at_start = None;
        while !control.is_finished() {
            let warm = chunks_published.load(Ordering::Acquire) >= 2
                && expert_runs.iter().all(|r| r.load(Ordering::Acquire) >= 1);
            if allocs_at_start.is_none() && warm {
                allocs_at_start = alloc_count::allocations();
            }
            clock.sleep_until(clock.now_ns() + 10_000_000);
        }
        let allocs_at_end = alloc_count::allocations();
        // The control loop has ended (or died): everything else stops now, whatever the
        // join says, so an early return below never leaves the scope waiting on a thread.
        stop.store(true, Ordering::Release);
        bus_stop.store(true, Ordering::Release);
        let (mut ctl, timing, outcome) = control
            .join()
            .map_err(|_| SystemError::ThreadPanicked("control"))?;
        let policy_stats = pol
            .join()
            .map_err(|_| SystemError::ThreadPanicked("policy"))?;
        let mut expert_stats: Vec<_> = experts
            .into_iter()
            .map(|h| h.join().map_err(|_| SystemError::ThreadPanicked("expert")))
            .collect::<Result<_, _>>()?;
        let _cam_stats = cam
            .join()
            .map_err(|_| SystemError::ThreadPanicked("camera"))?;
        let bare_r = bare
            .join()
            .map_err(|_| SystemError::ThreadPanicked("bare loop"))?;
        let mut bus_stats = Vec::new();
        for h in bus_handles {
            bus_stats.push(h.join().map_err(|_| SystemError::ThreadPanicked("bus"))?);
        }

        let mut report = RunReport {
            model: labels.model.clone(),
            backend: labels.backend.clone(),
            duration_s: (clock.now_ns() - start_ns) as f64 * 1e-9,
            rate_hz: cfg.rate_hz,
            ticks: timing.ticks,
            missed_ticks: timing.missed_ticks,
            tick_jitter_us: us(&timing.jitter_ns).into(),
            bare_loop_jitter_us: us(&bare_r).into(),
            control_tick_us: us(&timing.tick_ns).into(),
            control_tick_cpu_us: us(&timing.tick_cpu_ns).into(),
            policy_ms: ms(&policy_stats.policy_ns).into(),
            trunks_ms: ms(&policy_stats.trunks_ns).into(),
            encoder_ms: ms(&policy_stats.encoder_ns).into(),
            ddim_step_ms: ms(&policy_stats.ddim_step_ns).into(),
            chunks: ctl.stats.chunks,
            chunks_starved: ctl.stats.starved,
            chunk_age_ms: ms(&ctl.stats.chunk_age_ns).into(),
            experts: BTreeMap::new(),
            safety_interventions: 0,
            safety_by_kind: BTreeMap::new(),
            bus_errors: bus_stats.iter().map(|b| b.bus_errors).sum(),
            arms: Vec::new(),
            allocations_after_start: allocs_at_start
                .zip(allocs_at_end)
                .map(|(a, b)| b.saturating_sub(a)),
            rt: RtReport {
                sched_fifo: outcome.fifo.as_ref().ok().copied(),
                cpu: outcome.affinity.as_ref().ok().copied(),
                mlockall: outcome.mlockall.is_ok(),
                warning: outcome.warning(),
            },
            perturb_sigma: cfg.perturb_sigma,
            samples_ms: BTreeMap::new(),
        };
        // Raw samples for histograms, after every thread has stopped (nothing on a hot path).
        let mut samples = |name: String, r: &crate::latency::LatencyRecorder| {
            report
                .samples_ms
                .insert(name, crate::telemetry::samples_ms(r));
        };
        for e in &expert_stats {
            samples(format!("expert.{}", e.name), &e.run_ns);
        }
        samples("trunks".into(), &policy_stats.trunks_ns);
        samples("encoder_fusion_kv".into(), &policy_stats.encoder_ns);
        samples("ddim_step".into(), &policy_stats.ddim_step_ns);
        samples("policy".into(), &policy_stats.policy_ns);
        samples("control_tick_wall".into(), &timing.tick_ns);
        samples("control_tick_cpu".into(), &timing.tick_cpu_ns);
        samples("chunk_age".into(), &ctl.stats.chunk_age_ns);
        for (j, e) in expert_stats.iter().enumerate() {
            report.experts.insert(
                e.name.clone(),
                ExpertReport {
                    ms: ms(&e.run_ns).into(),
                    staleness_ms: ms(&policy_stats.staleness_ns[j]).into(),
                    runs: e.runs,
                    masked: policy_stats.masked[j],
                },
            );
        }
        for (port, b) in ctl.arms.iter().zip(&bus_stats) {
            for (kind, n) in port.safety.interventions().iter() {
                *report.safety_by_kind.entry(kind.to_string()).or_default() += n;
                report.safety_interventions += n;
            }
            report.arms.push(ArmReport {
                name: port.name.clone(),
                writes: port.writes,
                failed_reads: port.failed_reads,
                bus_behind: port.bus_behind,
                warmup_ticks: port.warmup_ticks,
                bus_errors: b.bus_errors,
                retries: b.retries,
                max_writes_while_failing: port.max_writes_while_failing,
                final_mode: format!("{:?}", port.safety.state()),
                bus_cycle_ms: ms(&b.cycle_ns).into(),
            });
            report.samples_ms.insert(
                format!("bus_cycle.{}", port.name),
                crate::telemetry::samples_ms(&b.cycle_ns),
            );
        }
        let recording = ctl.take_recorder().map(|ticks| Recording {
            period_ns,
            ticks,
            experts: expert_stats
                .iter_mut()
                .filter_map(|e| e.record.take())
                .collect(),
        });
        Ok((report, recording))
    })
}
