//! Closed-loop evaluation: the whole runtime (`run_system`, as `midmoe run` wires it) on two
//! simulated ALOHA arms served on pseudo-terminals, synthetic cameras, for `--duration`
//! seconds — once unperturbed (seed `--seed`), then once per realisation j with the
//! robustness probe on (`--perturb σ`: ε ~ N(0, σ²) on every expert output) and seed
//! `stream_seed(seed, j, 0)`, as the brief asks: a realisation differs from run 0 in its
//! probe noise and its seed (cameras, DDIM noise), and the system's thread timing is not
//! reproducible anyway.
//!
//! **SS** comes from the unperturbed run's record (`runtime::system::record`): each
//! output expert E published is compared with τ from the *measured* joints of the ticks
//! after its frame was captured (first tick at or after the capture time, then 10 points
//! every `horizon_stride` ticks), projected into E's camera. Outputs whose horizon runs past
//! the run's end are not scored (no clamping: the arm is not at rest there), nor those
//! whose horizon includes an incomplete read.
//!
//! **P** is `TaskSuccessPerformance` over one episode per run. The task-success predicate on
//! the simulated bus (no objects to move there, so the task is "behave"): a run succeeds
//! when
//! 1. the safety layer never had to protect the arms — no non-finite target, no watchdog
//!    hold or torque-off, no failed-read stop, no hardware alert, every arm still `Active`
//!    at the end (clamping and rate-limiting shape commands and are allowed);
//! 2. every measured joint of every complete tick stayed within its joint limits (tolerance
//!    [`LIMIT_TOLERANCE`] for the servo model's overshoot);
//! 3. each arm's end effector ends within `--success-radius` metres of where it started
//!    (the start pose is the target: a policy that flails ends elsewhere).
//!
//! A failed run scores the performance's ε floor (so RI is defined even when P_0 fails:
//! RI is then the ratio of floors or 1/ε-sized — read it with the per-run outcomes, which
//! the JSON carries).

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use firmware_bridge::arm::ArmDescription;
use firmware_bridge::driver::{Driver, DriverConfig, SyncReadMode};
use firmware_bridge::sim::{PtySim, SimConfig, serve_pty};
use firmware_bridge::transport::Transport;
use firmware_bridge::transport::serial::SerialTransport;
use models::geometry::ArmSide;
use models::metrics::{TaskSuccessPerformance, robustness_index};
use models::policy::{Frame, Policy};
use runtime::clock::{Clock, MonotonicClock};
use runtime::observe::{Camera, aloha_synthetic_cameras};
use runtime::safety::aloha_limits;
use runtime::system::bus::ArmBus;
use runtime::system::record::Recording;
use runtime::system::{ReadyArm, RunLabels, SystemConfig, run_system_recorded};
use runtime::telemetry::RunReport;

use super::plots::{PlotRequest, plot_expert};
use super::report::{EvalReport, Robustness, RunOutcome};
use super::score::{ExpertTally, Scorer, decode};
use super::{EvalError, EvalSetup, stream_seed};

/// Default task-success radius: 10 cm of end-effector drift from the start pose.
pub const DEFAULT_SUCCESS_RADIUS_M: f64 = 0.10;
/// Measured joints may pass a limit by this much (radians, or normalised gripper units).
pub const LIMIT_TOLERANCE: f32 = 0.02;
/// Interventions that mean the safety layer had to protect the arms.
const PROTECTIVE: [&str; 5] = [
    "non_finite",
    "watchdog_hold",
    "watchdog_torque_off",
    "reads_failed",
    "hardware_alert",
];

pub(crate) struct ClosedLoopOptions {
    pub duration_s: f64,
    pub camera_size: (usize, usize),
    pub expert_hz: f64,
    pub success_radius_m: f64,
}

pub(crate) fn parse_size(s: &str) -> Result<(usize, usize), EvalError> {
    let bad = || {
        EvalError::Model(format!(
            "--camera-size {s:?}: expected HEIGHTxWIDTH, e.g. 480x640"
        ))
    };
    let (h, w) = s.split_once('x').ok_or_else(bad)?;
    let (h, w) = (
        h.parse::<usize>().map_err(|_| bad())?,
        w.parse::<usize>().map_err(|_| bad())?,
    );
    if !(8..=4096).contains(&h) || !(8..=4096).contains(&w) {
        return Err(bad());
    }
    Ok((h, w))
}

pub(crate) fn evaluate(
    setup: &EvalSetup,
    opts: &ClosedLoopOptions,
) -> Result<EvalReport, EvalError> {
    let arm = ArmDescription::aloha_follower();
    let scorer = Scorer::new(&setup.rig, setup.horizon_stride, setup.lambda_depth);
    let mut tallies = ExpertTally::for_model(&setup.cfg.experts);
    let mut outcomes = Vec::new();
    let mut performance = Vec::new();
    let mut plots = Vec::new();
    let mut frames = 0;
    let mut notes = Vec::new();
    for r in 0..=setup.realisations {
        let (seed, sigma) = if r == 0 {
            (setup.seed, 0.0)
        } else {
            (stream_seed(setup.seed, r, 0), setup.sigma)
        };
        let (report, recording) = one_run(setup, opts, &arm, seed, sigma)
            .map_err(|why| EvalError::Run { run: r, why })?;
        let outcome = judge(r, seed, sigma, &report, &recording, &arm, setup, opts)?;
        let mut p = TaskSuccessPerformance::new();
        p.add_episode(outcome.success);
        performance.push(p.value()?);
        if r == 0 {
            frames = recording.ticks.len() as u64;
            let unscored =
                score_recording(setup, &scorer, &recording, opts, &mut tallies, &mut plots)?;
            notes.push(format!(
                "closed loop: {} ticks recorded in the unperturbed run; {unscored} expert outputs not scored (their τ runs past the run's end)",
                recording.ticks.len()
            ));
        }
        outcomes.push(outcome);
    }
    let p0 = performance[0];
    let perturbed = performance[1..].to_vec();
    let ri = robustness_index(p0, &perturbed)?;
    notes.push(format!(
        "P = task success on the simulated bus (no protective safety action, joints within limits, end effectors within {} m of their start); a failed run scores the floor",
        opts.success_radius_m
    ));
    Ok(EvalReport {
        mode: "closed_loop",
        model: setup.cfg.name.clone(),
        label: setup.label.clone(),
        seed: setup.seed,
        horizon_points: scorer.horizon().points,
        horizon_stride: scorer.horizon().stride,
        lambda_depth: setup.lambda_depth,
        experts: tallies.iter().map(|t| t.finish()).collect(),
        robustness: Robustness {
            sigma: setup.sigma,
            realisations: setup.realisations,
            performance: "task_success",
            p0,
            perturbed,
            ri,
        },
        frames,
        episodes: outcomes.len(),
        skipped_episodes: Vec::new(),
        runs: outcomes,
        plots,
        notes,
    })
}

/// One recorded run of the whole system on two simulated arms.
fn one_run(
    setup: &EvalSetup,
    opts: &ClosedLoopOptions,
    arm: &ArmDescription,
    seed: u64,
    sigma: f32,
) -> Result<(RunReport, Recording), String> {
    let cfg = &setup.cfg;
    let sys = SystemConfig {
        duration_s: opts.duration_s,
        perturb_sigma: sigma,
        seed,
        expert_hz: opts.expert_hz,
        ..SystemConfig::default()
    };
    sys.validate().map_err(|e| e.to_string())?;
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
    let start = clock.now_ns();
    let (h, w) = opts.camera_size;
    let mut cameras: Vec<Box<dyn Camera>> = aloha_synthetic_cameras(h, w, seed)
        .into_iter()
        .map(|c| Box::new(c) as Box<dyn Camera>)
        .collect();
    // int8 experts: input ranges calibrated on frames of the run's own cameras.
    let mut calibration: Vec<Vec<Vec<u8>>> = Vec::new();
    for k in 0..4u64 {
        let mut set = Vec::new();
        for c in cameras.iter_mut() {
            let mut buf = vec![0u8; c.frame_len()];
            c.capture(start + k * 250_000_000, &mut buf)
                .map_err(|e| format!("camera {}: {e}", c.name()))?;
            set.push(buf);
        }
        calibration.push(set);
    }
    let views: Vec<Vec<Frame<'_>>> = calibration
        .iter()
        .map(|set| {
            set.iter()
                .map(|data| Frame {
                    data,
                    height: h,
                    width: w,
                })
                .collect()
        })
        .collect();
    let policy = Policy::new(cfg, &setup.weights, &views, seed).map_err(|e| e.to_string())?;
    let mut sims: Vec<PtySim> = Vec::new();
    let mut arms = Vec::new();
    for (i, name) in ["left", "right"].into_iter().enumerate() {
        let mut config = SimConfig::from_arm(arm);
        config.return_delay = Some(0);
        config.seed = seed.wrapping_add(i as u64);
        let sim = serve_pty(config, None).map_err(|e| format!("simulator: {e}"))?;
        let transport: Box<dyn Transport> = Box::new(
            SerialTransport::open(sim.client_path(), arm.baud_rate())
                .map_err(|e| format!("bus: {e}"))?,
        );
        sims.push(sim);
        let driver = Driver::new(
            transport,
            DriverConfig {
                return_delay_us: 0,
                ..DriverConfig::default()
            },
        )
        .map_err(|e| format!("driver: {e}"))?;
        let (bus, initial) = ArmBus::bring_up(driver, arm.clone(), SyncReadMode::Fast, true)
            .map_err(|e| format!("arm {name}: {e}"))?;
        arms.push(ReadyArm {
            name: name.to_owned(),
            bus,
            initial,
        });
    }
    let labels = RunLabels {
        model: cfg.name.clone(),
        backend: "cpu".to_owned(),
    };
    let stop = Arc::new(AtomicBool::new(false));
    let result = run_system_recorded(
        &sys,
        policy.into_parts(),
        cameras,
        arms,
        clock,
        stop,
        labels,
        true,
    );
    for sim in sims {
        let _ = sim.stop();
    }
    let (report, recording) = result.map_err(|e| e.to_string())?;
    let recording = recording.ok_or("the run returned no record")?;
    Ok((report, recording))
}

/// The task-success predicate (module docs) for one run.
#[allow(clippy::too_many_arguments)]
fn judge(
    run: usize,
    seed: u64,
    sigma: f32,
    report: &RunReport,
    rec: &Recording,
    arm: &ArmDescription,
    setup: &EvalSetup,
    opts: &ClosedLoopOptions,
) -> Result<RunOutcome, EvalError> {
    let mut failures = Vec::new();
    for kind in PROTECTIVE {
        if let Some(&n) = report.safety_by_kind.get(kind)
            && n > 0
        {
            failures.push(format!("safety {kind} ×{n}"));
        }
    }
    for a in &report.arms {
        if a.final_mode != "Active" {
            failures.push(format!("arm {} ended {}", a.name, a.final_mode));
        }
    }
    let limits = aloha_limits(arm, 5f32.to_radians(), 0.1)
        .map_err(|e| EvalError::Model(format!("arm limits: {e}")))?;
    let n = limits.len();
    let ticks = &rec.ticks;
    let complete: Vec<usize> = (0..ticks.len()).filter(|&k| ticks.complete(k)).collect();
    let mut outside = 0u64;
    for &k in &complete {
        for (j, &q) in ticks.qpos(k).iter().enumerate() {
            let l = &limits[j % n];
            if !(q >= l.min - LIMIT_TOLERANCE && q <= l.max + LIMIT_TOLERANCE) {
                outside += 1;
            }
        }
    }
    if outside > 0 {
        failures.push(format!(
            "{outside} measured joint values outside their limits"
        ));
    }
    let mut drift = Vec::new();
    match (complete.first(), complete.last()) {
        (Some(&first), Some(&last)) => {
            let bimanual = setup.rig.bimanual();
            for side in [ArmSide::Left, ArmSide::Right] {
                let a = bimanual.end_effector(ticks.qpos(first), side)?;
                let b = bimanual.end_effector(ticks.qpos(last), side)?;
                let d = (b.translation.vector - a.translation.vector).norm();
                drift.push(d);
                if d > opts.success_radius_m {
                    failures.push(format!(
                        "{side:?} end effector ended {d:.3} m from its start (radius {} m)",
                        opts.success_radius_m
                    ));
                }
            }
        }
        _ => failures.push("no complete joint read".into()),
    }
    Ok(RunOutcome {
        run,
        seed,
        sigma,
        success: failures.is_empty(),
        failures,
        ticks: ticks.len(),
        end_effector_drift_m: drift,
        safety_interventions: report.safety_interventions,
    })
}

/// SS from a run's record (module docs); returns how many outputs were not scored because
/// their horizon ran past the end.
fn score_recording(
    setup: &EvalSetup,
    scorer: &Scorer<'_>,
    rec: &Recording,
    opts: &ClosedLoopOptions,
    tallies: &mut [ExpertTally],
    plots: &mut Vec<std::path::PathBuf>,
) -> Result<u64, EvalError> {
    let ticks = &rec.ticks;
    let len = ticks.len();
    let span = scorer.horizon().points * scorer.horizon().stride;
    let qpos = |k: usize| ticks.qpos(k);
    let (h, w) = opts.camera_size;
    let mut unscored = 0;
    for (tally, outputs) in tallies.iter_mut().zip(&rec.experts) {
        let mut plotted = 0;
        for i in 0..outputs.len() {
            let Some(k) = outputs
                .obs_time_ns(i)
                .and_then(|t| ticks.first_at_or_after(t))
            else {
                unscored += 1;
                continue;
            };
            if k + span >= len {
                unscored += 1;
                continue;
            }
            if !(k..=k + span).all(|q| ticks.complete(q)) {
                tally.skip(format!(
                    "output {i}: an incomplete joint read within its horizon"
                ));
                continue;
            }
            let rep = match decode(tally.kind, outputs.head(i)) {
                Ok(rep) => rep,
                Err(why) => {
                    tally.skip(format!("output {i}: {why}"));
                    continue;
                }
            };
            let traces = scorer.traces(tally.camera, qpos, len, k)?;
            let outcome = scorer.adherence(&rep, &traces);
            if plotted < setup.plot_frames
                && let Some(dir) = &setup.plots
                && let Some(obs) = outputs.obs_time_ns(i)
            {
                // Synthetic frames are a pure function of (seed, camera, time): redraw it.
                let mut cams = aloha_synthetic_cameras(h, w, setup.seed);
                let cam = &mut cams[setup.cfg.experts[tally.index].camera];
                let mut rgb = vec![0u8; cam.frame_len()];
                cam.capture(obs, &mut rgb)
                    .map_err(|e| EvalError::Model(format!("synthetic camera: {e}")))?;
                let file = dir.join(format!(
                    "closed_loop_k{k:04}_e{}_{}.png",
                    tally.index,
                    tally.kind.name()
                ));
                plot_expert(&PlotRequest {
                    path: &file,
                    rgb: &rgb,
                    height: h,
                    width: w,
                    rep: &rep,
                    traces: &traces,
                    adherence: outcome.as_ref().ok().copied().flatten(),
                    title: &format!(
                        "closed loop tick {k} e{} {}",
                        tally.index,
                        tally.kind.name()
                    ),
                })?;
                plots.push(file);
                plotted += 1;
            }
            tally.add(outcome)?;
        }
    }
    Ok(unscored)
}

#[cfg(test)]
mod tests {
    use super::parse_size;

    #[test]
    fn camera_sizes_parse_or_are_refused() {
        assert_eq!(parse_size("48x64").unwrap(), (48, 64));
        assert!(parse_size("48").is_err());
        assert!(parse_size("4x64").is_err());
        assert!(parse_size("axb").is_err());
    }
}
