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
//! the run's end are not scored (no clamping: the arm is not at rest there). A tick whose
//! read was incomplete (a bus cycle late under load) takes the last complete read up to
//! `MAX_READ_GAP` ticks back; an output with a point of τ past such a gap is skipped.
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
use runtime::system::record::{Recording, TickRecorder};
use runtime::telemetry::RunReport;

use super::plots::{PlotRequest, plot_expert};
use super::report::{EvalReport, Robustness};
use super::score::{ExpertTally, Scorer, decode};
use super::success::judge;
use super::{EvalError, EvalSetup, stream_seed};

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
        let outcome = judge(r, seed, sigma, &report, &recording, &arm, setup, opts)?;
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

/// How many ticks a point of τ may fall after the last complete joint read (the arms'
/// measured position is held over a short gap: a bus cycle late under load).
const MAX_READ_GAP: usize = 5;

/// For each tick, the latest tick at or before it whose read was complete, if it is at
/// most [`MAX_READ_GAP`] ticks back.
fn measured_ticks(ticks: &TickRecorder) -> Vec<Option<usize>> {
    let mut last = None;
    (0..ticks.len())
        .map(|k| {
            if ticks.complete(k) {
                last = Some(k);
            }
            last.filter(|&m| k - m <= MAX_READ_GAP)
        })
        .collect()
}

/// An output scored, kept for a plot.
pub(crate) struct Scored {
    /// The tick its horizon starts at.
    pub tick: usize,
    /// Which expert (index into the tallies).
    pub expert: usize,
    /// When its frame was captured, run clock.
    pub obs_ns: u64,
    pub rep: models::representation::Representation,
    pub traces: models::metrics::ArmTraces,
    pub adherence: Option<f32>,
}

/// SS from a run's record (module docs) into `tallies`; returns how many outputs were not
/// scored because their horizon ran past the end, and the first `keep` scored outputs of
/// each expert (for plots).
pub(crate) fn score_recording(
    scorer: &Scorer<'_>,
    rec: &Recording,
    tallies: &mut [ExpertTally],
    keep: usize,
) -> Result<(u64, Vec<Scored>), EvalError> {
    let ticks = &rec.ticks;
    let len = ticks.len();
    let horizon = scorer.horizon();
    let span = horizon.points * horizon.stride;
    let measured = measured_ticks(ticks);
    let qpos = |k: usize| {
        measured
            .get(k)
            .copied()
            .flatten()
            .map_or(&[][..], |m| ticks.qpos(m))
    };
    let mut unscored = 0;
    let mut kept = Vec::new();
    for (e, (tally, outputs)) in tallies.iter_mut().zip(&rec.experts).enumerate() {
        let mut kept_here = 0;
        for i in 0..outputs.len() {
            let Some((obs, k)) = outputs
                .obs_time_ns(i)
                .and_then(|t| Some((t, ticks.first_at_or_after(t)?)))
            else {
                unscored += 1;
                continue;
            };
            if k + span >= len {
                unscored += 1;
                continue;
            }
            let needed =
                std::iter::once(k).chain((1..=horizon.points).map(|p| k + p * horizon.stride));
            if !needed.into_iter().all(|q| measured[q].is_some()) {
                tally.skip(format!(
                    "output {i}: no complete joint read within {MAX_READ_GAP} ticks of a point of its horizon"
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
            tally.record(format_args!("output {i}"), &outcome);
            if kept_here < keep {
                kept.push(Scored {
                    tick: k,
                    expert: e,
                    obs_ns: obs,
                    adherence: outcome.as_ref().ok().copied(),
                    rep,
                    traces,
                });
                kept_here += 1;
            }
        }
    }
    Ok((unscored, kept))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_read_gaps_hold_the_last_measurement() {
        let mut t = TickRecorder::new(1, 16);
        let complete = [
            false, true, false, true, false, false, false, false, false, false, false,
        ];
        for (k, c) in complete.iter().enumerate() {
            t.record(k as u64, *c, &[k as f32]);
        }
        let m = measured_ticks(&t);
        assert_eq!(
            m,
            [
                None,
                Some(1),
                Some(1),
                Some(3),
                Some(3),
                Some(3),
                Some(3),
                Some(3),
                Some(3),
                None,
                None
            ]
        );
    }
}
