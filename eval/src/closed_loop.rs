//! Closed-loop evaluation: the whole runtime (`run_system`, as `midmoe run` wires it) on two
//! simulated ALOHA arms served on pseudo-terminals, synthetic cameras, for `--duration`
//! seconds — once unperturbed (seed `--seed`), then once per realisation j with the
//! robustness probe on (`--perturb σ`: ε ~ N(0, σ²) on every expert output) and seed
//! `stream_seed(seed, j, 0)`, as the brief asks: a realisation differs from run 0 in its
//! probe noise and its seed (cameras, DDIM noise), and the system's thread timing is not
//! reproducible anyway.
//!
//! **SS** comes from the unperturbed run's record (`runtime::system::record`), scored by
//! [`score_recording`] as the world's episodes are.
//!
//! **P** is `TaskSuccessPerformance` over one episode per run, with the task-success
//! predicate of [`success`](super::success).
//!

use firmware_bridge::arm::ArmDescription;
use models::metrics::{TaskSuccessPerformance, robustness_index};
use models::tuning::{KernelPolicy, Selection};
use runtime::launch::{BusSpec, SimOptions};
use runtime::observe::{Camera, CameraSource, aloha_synthetic_cameras};
use runtime::session::{PolicySource, Rig, RunSpec, Session, SessionError};
use runtime::system::SystemConfig;
use runtime::system::record::Recording;
use runtime::telemetry::RunReport;

use super::error::EvalError;
use super::plots::{PlotRequest, plot_expert};
use super::report::{EvalReport, Robustness};
use super::score::{ExpertTally, Scored, Scorer, score_recording};
use super::setup::{EvalSetup, stream_seed};
use super::success::judge;

pub(crate) struct ClosedLoopOptions {
    pub duration_s: f64,
    pub camera_size: (usize, usize),
    pub expert_hz: f64,
    pub success_radius_m: f64,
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
    let mut backend = String::new();
    let mut notes = Vec::new();
    for r in 0..=setup.realisations {
        let (seed, sigma) = if r == 0 {
            (setup.seed, 0.0)
        } else {
            (stream_seed(setup.seed, r, 0), setup.sigma)
        };
        let (report, recording, placement) =
            one_run(setup, opts, &arm, seed, sigma).map_err(|e| EvalError::Run {
                run: r,
                source: Box::new(e),
            })?;
        let outcome = judge(
            r,
            seed,
            sigma,
            &report,
            &recording,
            &arm,
            setup,
            opts.success_radius_m,
        )?;
        let mut p = TaskSuccessPerformance::new();
        p.add_episode(outcome.success);
        performance.push(p.value()?);
        if r == 0 {
            backend = placement;
            frames = recording.ticks.len() as u64;
            let keep = if setup.plots.is_some() {
                setup.plot_frames
            } else {
                0
            };
            let (unscored, scored) = score_recording(&scorer, &recording, &mut tallies, keep)?;
            if let Some(dir) = &setup.plots {
                plots = plot_scored(setup, opts, &tallies, &scored, dir)?;
            }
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
        backend,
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
            ri: Some(ri),
        },
        frames,
        episodes: outcomes.len(),
        skipped_episodes: Vec::new(),
        runs: outcomes,
        plots,
        notes,
        world: None,
    })
}

/// One recorded run of the whole system on two simulated arms; also where the policy ran.
fn one_run(
    setup: &EvalSetup,
    opts: &ClosedLoopOptions,
    arm: &ArmDescription,
    seed: u64,
    sigma: f32,
) -> Result<(RunReport, Recording, String), EvalError> {
    let (h, w) = opts.camera_size;
    let spec = RunSpec {
        arm: arm.clone(),
        system: SystemConfig {
            duration_s: opts.duration_s,
            perturb_sigma: sigma,
            seed,
            expert_hz: opts.expert_hz,
            ..SystemConfig::default()
        },
        backend: setup.backend,
        // The built-in rules: the kernels are not what is evaluated.
        kernels: KernelPolicy {
            selection: Some(Selection::Fixed),
            file: None,
        },
        sim: SimOptions {
            seed,
            ..SimOptions::default()
        },
        record: true,
        ..RunSpec::new(
            Rig::Devices {
                buses: vec![BusSpec::Sim, BusSpec::Sim],
                cameras: CameraSource::Synthetic,
                camera_size: (h, w),
            },
            PolicySource {
                cfg: setup.cfg.clone(),
                weights: &setup.weights,
                origin: setup.weights_origin.clone(),
            },
        )
    };
    let session = Session::start(spec).map_err(session_err)?;
    let placement = session.placement().to_owned();
    let done = session.run().map_err(session_err)?.run;
    if done.interrupted {
        return Err(EvalError::Interrupted);
    }
    let recording = done.recording.ok_or(EvalError::NoRecord)?;
    Ok((done.report, recording, placement))
}

/// A session's error as a closed-loop run reports it.
fn session_err(e: SessionError) -> EvalError {
    match e {
        SessionError::Launch(e) => EvalError::Launch(e),
        other => EvalError::Model(models::with_sources(&other)),
    }
}

/// Plots of scored outputs on the run's synthetic frames (a pure function of (seed,
/// camera, time): redrawn here).
fn plot_scored(
    setup: &EvalSetup,
    opts: &ClosedLoopOptions,
    tallies: &[ExpertTally],
    scored: &[Scored],
    dir: &std::path::Path,
) -> Result<Vec<std::path::PathBuf>, EvalError> {
    let (h, w) = opts.camera_size;
    let mut files = Vec::new();
    for s in scored {
        let tally = &tallies[s.expert];
        let mut cams = aloha_synthetic_cameras(h, w, setup.seed);
        let cam = &mut cams[setup.cfg.experts[tally.index].camera];
        let mut rgb = vec![0u8; cam.frame_len()];
        cam.capture(s.obs_ns, &mut rgb)
            .map_err(|e| EvalError::Model(format!("synthetic camera: {e}")))?;
        let k = s.tick;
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
            rep: &s.rep,
            traces: &s.traces,
            adherence: s.adherence,
            title: &format!(
                "closed loop tick {k} e{} {}",
                tally.index,
                tally.kind.name()
            ),
        })?;
        files.push(file);
    }
    Ok(files)
}
