//! Closed loop in the simulated world (`midmoe eval --world TASK`): N seeded episodes, each
//! a fresh one-episode world (`midmoe_world`) driven through the whole runtime as `midmoe
//! run --world` drives it — its two buses, its four cameras, the experts on their threads,
//! the triple buffers, chunk execution and the safety layer — in lockstep by default
//! (deterministic: the outcome depends on the seeds only), or on wall time (`--real-time`).
//!
//! - **Success** is the world's: gym-aloha's reward reaching the task's success reward
//!   before its time limit. The run ends with the episode ([`World::finished_flag`]).
//! - **P** is the success rate over the episodes, with a 95% Wilson interval; **RI(σ)** =
//!   mean_j P_j / P_0 with P_j the success rate of the same seeds with ε ~ N(0, σ²) on every
//!   expert output (realisation j: the same DDIM noise as the clean episode, the probe's
//!   noise seeded `stream_seed(seed, j, 0)`); not defined for a model without experts.
//! - **SS** comes from the unperturbed episodes' records: each expert output against τ of
//!   the measured joints after its frame, projected into its (fixed) camera as the world
//!   rendered it ([`score_recording`]).
//! - **Jerk**: RMS third difference of the arm joints (grippers left out) over dt³, of the
//!   goal positions the buses received and of the measured positions after a centred
//!   [`SMOOTHING_TAPS`]-tap moving average (raw 4096-count positions amplify quantisation
//!   by ~10⁵).
//!
//! Every episode's result is written to `OUT/LABEL/RUN/seed_S.json` as it ends (with the
//! world's record beside it and, for a failure, a PNG strip of the experts' camera with
//! their representations drawn): an interrupted evaluation starts again where it stopped.

use std::path::{Path, PathBuf};

use firmware_bridge::arm::ArmDescription;
use midmoe_world::cameras::pinhole;
use midmoe_world::episode::EpisodeRecord;
use midmoe_world::physics::CameraPose;
use midmoe_world::server::{ClockMode, FrameSnapshot, FramesHeader, WorldConfig};
use midmoe_world::task::Task;
use models::geometry::{Bimanual, PoeArm, RecordedCamera, RecordedCameras};
use models::metrics::robustness_index;
use models::tuning::{KernelPolicy, Selection};
use runtime::chunk::Blend;
use runtime::launch::WeightsOrigin;
use runtime::session::{PolicySource, Rig, RunSpec, Session, SessionError};
use runtime::system::SystemConfig;
use runtime::system::policy_thread::ExpertSchedule;
use serde::{Deserialize, Serialize};

use super::error::EvalError;
use super::report::{EvalReport, Robustness};
use super::score::{ExpertTally, Scorer, decode, score_recording};
use super::setup::{EvalSetup, sanitise, stream_seed};
use super::strip::{StripPanel, draw_strip};
use super::success::wilson_interval;
use super::world_result::{EpisodeResult, PerturbedRate, WorldResult};

/// How the world evaluation runs (`midmoe eval --world …`).
#[derive(Debug, Clone)]
pub struct WorldEval {
    /// The task.
    pub task: Task,
    /// Episodes (seeds `first_seed`, `first_seed + 1`, …).
    pub episodes: usize,
    /// The first episode's seed.
    pub first_seed: u64,
    /// On wall time (hardware in the loop) instead of lockstep.
    pub real_time: bool,
    /// Where each episode's result, record and failure strip go.
    pub out: PathBuf,
    /// Chunk blending (`None`: the run's default).
    pub blend: Option<Blend>,
    /// Lockstep: the emulated policy latency, ms (`None`: the runtime's default).
    pub policy_latency_ms: Option<f64>,
    /// Rendered frame size (height, width); `None`: the model's camera size.
    pub camera_size: Option<(usize, usize)>,
    /// int8 input ranges per model (`midmoe quantize --out`); `None`: calibrated at each
    /// episode's start on its own frames.
    pub calibration: Vec<Option<PathBuf>>,
    /// Every part of every model in f32 (no int8 experts or trunks).
    pub f32: bool,
}

/// A session's error as the episode of `seed` reports it.
fn session_err(seed: u64, e: SessionError) -> EvalError {
    match e {
        SessionError::Launch(e) => EvalError::Launch(e),
        SessionError::World(e) => EvalError::World(seed, Box::new(e)),
        other => EvalError::Session(seed, Box::new(other)),
    }
}

/// Taps of the centred moving average the measured positions are smoothed with before
/// their jerk is taken.
pub const SMOOTHING_TAPS: usize = 5;
/// A frame set is kept for failure strips every this many ns of an episode.
const SNAPSHOT_EVERY_NS: u64 = 1_000_000_000;
/// Seconds the run may outlast the task's time limit (it ends with the episode anyway).
const RUN_MARGIN_S: f64 = 2.0;

/// What a run directory was made with: a resumed evaluation must match it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct RunSettings {
    task: Task,
    model: String,
    weights: String,
    clock: String,
    blend: String,
    policy_latency_ms: Option<f64>,
    camera_size: (usize, usize),
    /// The int8 ranges file by content (`None`: calibrated on each episode's frames).
    #[serde(default)]
    calibration: Option<String>,
    #[serde(default)]
    f32: bool,
    #[serde(default = "default_expert_hz")]
    expert_hz: f64,
    sigma: f32,
    run: usize,
}

/// Settings written before expert rates were: the run's default.
fn default_expert_hz() -> f64 {
    SystemConfig::default().expert_hz
}

/// Evaluates one model in the world (module docs).
pub(crate) fn evaluate(
    setup: &EvalSetup,
    w: &WorldEval,
    index: usize,
) -> Result<EvalReport, EvalError> {
    let camera_size = w
        .camera_size
        .unwrap_or((setup.cfg.cameras.height, setup.cfg.cameras.width));
    let calibration_path = w.calibration.get(index).cloned().flatten();
    let calibration = match &calibration_path {
        Some(path) => Some(load_calibration(path, &setup.cfg.name)?),
        None => None,
    };
    // Weights and int8 ranges by content: the same checkpoint by another path is the same
    // run; other weights at the same path are not.
    let weights_id = match &setup.weights_origin {
        WeightsOrigin::Checkpoint(p) => format!("checkpoint {}", content_id(p)?),
        WeightsOrigin::Untrained(p) => format!("untrained checkpoint {}", content_id(p)?),
        WeightsOrigin::Seeded => "seeded".to_owned(),
    };
    let calibration_id = calibration_path.as_deref().map(content_id).transpose()?;
    let ctx = Context {
        setup,
        w,
        camera_size,
        calibration: calibration.as_ref(),
        weights_id,
        calibration_id,
    };
    let label_dir = w.out.join(sanitise(&setup.label));
    let seeds: Vec<u64> = (0..w.episodes as u64).map(|i| w.first_seed + i).collect();
    let clean = ctx.run_set(&label_dir, 0, 0.0, &seeds)?;
    // Perturbing a model without experts perturbs nothing: no RI for it.
    let has_experts = !setup.cfg.experts.is_empty();
    let mut perturbed = Vec::new();
    if has_experts {
        for j in 1..=setup.realisations {
            let runs = ctx.run_set(&label_dir, j, setup.sigma, &seeds)?;
            let successes = runs.iter().filter(|r| r.success).count();
            perturbed.push(PerturbedRate {
                realisation: j,
                successes,
                success_rate: successes as f64 / runs.len() as f64,
                wilson95: wilson_interval(successes, runs.len()),
                per_episode: runs,
            });
        }
    }
    let successes = clean.iter().filter(|r| r.success).count();
    let n = clean.len();
    let p0 = successes as f64 / n as f64;
    let ri = if has_experts && !perturbed.is_empty() {
        let pj: Vec<f64> = perturbed.iter().map(|p| p.success_rate).collect();
        Some(robustness_index(
            p0.max(models::metrics::SUCCESS_FLOOR),
            &pj,
        )?)
    } else {
        None
    };
    let mut tallies = ExpertTally::for_model(&setup.cfg.experts);
    for r in &clean {
        for (t, a) in tallies.iter_mut().zip(&r.adherence) {
            t.merge(a);
        }
    }
    let mean = |f: fn(&EpisodeResult) -> f64| clean.iter().map(f).sum::<f64>() / n as f64;
    let wall: f64 = clean.iter().map(|r| r.wall_s).sum();
    let render: f64 = clean.iter().map(|r| r.render_s).sum();
    let world = WorldResult {
        task: w.task,
        clock: ctx.clock_name(),
        blend: ctx.blend_name(),
        policy_latency_ms: ctx.policy_latency_ms(),
        policy_ms_p50: median(clean.iter().filter_map(|r| r.policy_ms_p50).collect()),
        starved_ticks: clean.iter().map(|r| r.starved_ticks).sum(),
        episodes: n,
        successes,
        success_rate: p0,
        wilson95: wilson_interval(successes, n),
        jerk_commanded: mean(|r| r.jerk_commanded),
        jerk_measured: mean(|r| r.jerk_measured),
        jerk_filter: format!(
            "centred {SMOOTHING_TAPS}-tap moving average of the measured positions, then the third difference over dt³"
        ),
        render_share: if wall > 0.0 { render / wall } else { 0.0 },
        mean_wall_s: wall / n as f64,
        perturbed: perturbed.clone(),
        per_episode: clean,
        out: label_dir,
    };
    let scorer_note = format!(
        "world {}: P = task success rate over {n} episodes (seeds {}..={}); SS over the unperturbed episodes' expert outputs",
        w.task,
        seeds[0],
        seeds[n - 1]
    );
    Ok(EvalReport {
        mode: "world",
        model: setup.cfg.name.clone(),
        backend: world
            .per_episode
            .first()
            .map_or_else(String::new, |r| r.backend.clone()),
        label: setup.label.clone(),
        seed: w.first_seed,
        horizon_points: models::config::TRACE_POINTS,
        horizon_stride: setup.horizon_stride,
        lambda_depth: setup.lambda_depth,
        experts: tallies.iter().map(ExpertTally::finish).collect(),
        robustness: Robustness {
            sigma: setup.sigma,
            realisations: perturbed.len(),
            performance: "task_success_rate",
            p0,
            perturbed: perturbed.iter().map(|p| p.success_rate).collect(),
            ri,
        },
        frames: world.per_episode.iter().map(|r| u64::from(r.steps)).sum(),
        episodes: n,
        skipped_episodes: Vec::new(),
        runs: Vec::new(),
        plots: world
            .per_episode
            .iter()
            .filter_map(|r| r.strip.clone())
            .collect(),
        notes: vec![scorer_note],
        world: Some(world),
    })
}

/// `OUT/success.png`: every row's success rate and each realisation's, with their 95%
/// Wilson intervals.
pub(crate) fn chart(rows: &[EvalReport], w: &WorldEval) -> Result<PathBuf, EvalError> {
    let mut bars = Vec::new();
    for row in rows {
        let Some(r) = &row.world else { continue };
        bars.push(midmoe_plot::RateBar {
            label: row.label.clone(),
            rate: r.success_rate,
            interval: r.wilson95,
        });
        for p in &r.perturbed {
            bars.push(midmoe_plot::RateBar {
                label: format!(
                    "{} sigma={} r{}",
                    row.label, row.robustness.sigma, p.realisation
                ),
                rate: p.success_rate,
                interval: p.wilson95,
            });
        }
    }
    let path = w.out.join("success.png");
    let title = format!(
        "{} success, 95% Wilson intervals ({})",
        w.task,
        if w.real_time { "real time" } else { "lockstep" }
    );
    midmoe_plot::rate_chart_png(&path, &bars, &title).map_err(|e| EvalError::Output {
        what: "--out",
        path: path.clone(),
        why: e.to_string(),
    })?;
    Ok(path)
}

/// The int8 input ranges at `path`, made for model `name`.
pub(crate) fn load_calibration(
    path: &Path,
    name: &str,
) -> Result<models::calibration::CalibrationFile, EvalError> {
    models::calibration::CalibrationFile::load(path, name).map_err(|e| {
        EvalError::Model(format!(
            "--calibration {}: {}",
            path.display(),
            models::with_sources(&e)
        ))
    })
}

/// What every episode of one model shares.
struct Context<'a> {
    setup: &'a EvalSetup,
    w: &'a WorldEval,
    camera_size: (usize, usize),
    calibration: Option<&'a models::calibration::CalibrationFile>,
    /// What the weights are, by content ([`content_id`]).
    weights_id: String,
    /// What the int8 ranges file is, by content (`None`: calibrated per episode).
    calibration_id: Option<String>,
}

/// A file by its content: `fnv1a64 <hex>, <n> bytes`.
fn content_id(path: &Path) -> Result<String, EvalError> {
    let bytes = std::fs::read(path).map_err(|e| EvalError::Output {
        what: "weights or calibration",
        path: path.to_owned(),
        why: e.to_string(),
    })?;
    Ok(format!(
        "fnv1a64 {:016x}, {} bytes",
        models::weights::fnv1a64(&bytes),
        bytes.len()
    ))
}

/// The settings whose values differ, `name: theirs (now ours)`, for a refusal to name.
fn differing(theirs: &RunSettings, ours: &RunSettings) -> String {
    let (a, b) = (
        serde_json::to_value(theirs).unwrap_or_default(),
        serde_json::to_value(ours).unwrap_or_default(),
    );
    let (Some(a), Some(b)) = (a.as_object(), b.as_object()) else {
        return String::new();
    };
    b.iter()
        .filter(|(k, v)| a.get(*k) != Some(*v))
        .map(|(k, v)| {
            let was = a.get(k).map_or("absent".to_owned(), |w| w.to_string());
            format!("{k}: {was} (now {v})")
        })
        .collect::<Vec<_>>()
        .join("; ")
}

impl Context<'_> {
    fn clock_name(&self) -> &'static str {
        if self.w.real_time {
            "real-time"
        } else {
            "lockstep"
        }
    }

    fn system(&self, run_seed: u64, sigma: f32) -> SystemConfig {
        let mut sys = SystemConfig {
            duration_s: f64::from(self.w.task.time_limit_steps())
                * midmoe_world::physics::CONTROL_PERIOD_NS as f64
                * 1e-9
                + RUN_MARGIN_S,
            perturb_sigma: sigma,
            seed: run_seed,
            expert_hz: self.setup.expert_hz,
            ..SystemConfig::default()
        };
        if let Some(b) = self.w.blend {
            sys.blend = b;
        }
        if !self.w.real_time {
            let lat = sys.emulated_latency.get_or_insert_with(Default::default);
            if let Some(ms) = self.w.policy_latency_ms {
                lat.policy_ms = ms;
            }
            // The warm-up's choice is a wall-clock measurement: not in a run that must repeat.
            sys.expert_schedule = ExpertSchedule::Threads;
        }
        sys
    }

    fn blend_name(&self) -> String {
        format!("{:?}", self.system(0, 0.0).blend)
    }

    fn policy_latency_ms(&self) -> Option<f64> {
        self.system(0, 0.0).emulated_latency.map(|l| l.policy_ms)
    }

    fn settings(&self, run: usize, sigma: f32) -> RunSettings {
        RunSettings {
            task: self.w.task,
            model: self.setup.cfg.name.clone(),
            weights: self.weights_id.clone(),
            calibration: self.calibration_id.clone(),
            clock: self.clock_name().to_owned(),
            blend: self.blend_name(),
            policy_latency_ms: self.policy_latency_ms(),
            camera_size: self.camera_size,
            f32: self.w.f32,
            expert_hz: self.setup.expert_hz,
            sigma,
            run,
        }
    }

    /// The episodes of run `run` (0: unperturbed) on `seeds`, resumed from `dir` where
    /// they are there already.
    fn run_set(
        &self,
        label_dir: &Path,
        run: usize,
        sigma: f32,
        seeds: &[u64],
    ) -> Result<Vec<EpisodeResult>, EvalError> {
        let dir = label_dir.join(if run == 0 {
            "clean".to_owned()
        } else {
            format!("sigma{sigma}_r{run}")
        });
        let out_err = |path: &Path, why: String| EvalError::Output {
            what: "--out",
            path: path.to_path_buf(),
            why,
        };
        std::fs::create_dir_all(&dir).map_err(|e| out_err(&dir, e.to_string()))?;
        let settings = self.settings(run, sigma);
        let settings_path = dir.join("settings.json");
        match std::fs::read_to_string(&settings_path) {
            Ok(text) => {
                let theirs: RunSettings = serde_json::from_str(&text)
                    .map_err(|e| out_err(&settings_path, e.to_string()))?;
                if theirs != settings {
                    return Err(out_err(
                        &settings_path,
                        format!(
                            "holds episodes of other settings ({}): give another --out or remove it",
                            differing(&theirs, &settings)
                        ),
                    ));
                }
            }
            Err(_) => write_atomic(&settings_path, &settings)?,
        }
        let mut results = Vec::with_capacity(seeds.len());
        for (i, &seed) in seeds.iter().enumerate() {
            let path = dir.join(format!("seed_{seed}.json"));
            // The clean episode's DDIM noise in every realisation: they differ in the
            // probe's noise alone.
            let run_seed = seed;
            let probe_seed = (run > 0).then(|| stream_seed(seed, run, 0));
            let result = match std::fs::read_to_string(&path) {
                Ok(text) => {
                    let r = serde_json::from_str::<EpisodeResult>(&text).map_err(|e| {
                        out_err(
                            &path,
                            format!("unreadable result ({e}): remove it to run the episode again"),
                        )
                    })?;
                    // A result is counted only for the episode it is of.
                    let found = (r.seed, r.run_seed, r.probe_seed, r.sigma.to_bits());
                    if found != (seed, run_seed, probe_seed, sigma.to_bits()) {
                        return Err(out_err(
                            &path,
                            format!(
                                "holds the result of world seed {} (run seed {}, probe {:?}, σ {}), read for world seed {seed} (run seed {run_seed}, probe {probe_seed:?}, σ {sigma}): remove it to run the episode again",
                                r.seed, r.run_seed, r.probe_seed, r.sigma
                            ),
                        ));
                    }
                    r
                }
                Err(_) => {
                    let r = self.episode(&dir, seed, run_seed, probe_seed, sigma, run == 0)?;
                    write_atomic(&path, &r)?;
                    r
                }
            };
            results.push(result);
            progress(&self.setup.label, run, &results, i + 1, seeds.len());
        }
        Ok(results)
    }

    /// One episode in a fresh world.
    fn episode(
        &self,
        dir: &Path,
        seed: u64,
        run_seed: u64,
        probe_seed: Option<u64>,
        sigma: f32,
        score: bool,
    ) -> Result<EpisodeResult, EvalError> {
        let setup = self.setup;
        let wall = std::time::Instant::now();
        let arm = ArmDescription::aloha_follower();
        let mut wc = WorldConfig::one_episode(
            self.w.task,
            seed,
            &arm,
            self.camera_size,
            if self.w.real_time {
                ClockMode::RealTime
            } else {
                ClockMode::Lockstep
            },
        );
        wc.records = Some(dir.to_owned());
        wc.snapshot_every_ns = Some(SNAPSHOT_EVERY_NS);
        let mut system = self.system(run_seed, sigma);
        system.probe_seed = probe_seed;
        let spec = RunSpec {
            arm,
            system,
            calibration: self.calibration.cloned(),
            backend: setup.backend,
            // The built-in rules on either clock: the kernels are not what is evaluated.
            kernels: KernelPolicy {
                selection: Some(Selection::Fixed),
                file: None,
            },
            record: true,
            ..RunSpec::new(
                Rig::World(Box::new(wc)),
                PolicySource {
                    cfg: setup.cfg.clone(),
                    weights: &setup.weights,
                    origin: setup.weights_origin.clone(),
                },
            )
        };
        let session = Session::start(spec).map_err(|e| session_err(seed, e))?;
        // The cameras' poses as rendered (for τ in the experts' cameras).
        let socket = session
            .world_socket()
            .ok_or_else(|| EvalError::Model(format!("world seed {seed}: no world")))?
            .to_owned();
        let mut pixels = Vec::new();
        let header = midmoe_world::client::WorldClient::connect(&socket)
            .and_then(|mut c| c.frames(&mut pixels))
            .map_err(|e| EvalError::World(seed, Box::new(e)))?;
        let placement = session.placement().to_owned();
        let end = session.run().map_err(|e| session_err(seed, e))?;
        let (done, summary) = (end.run, end.world);
        if done.interrupted {
            return Err(EvalError::Interrupted);
        }
        let ep = summary
            .as_ref()
            .and_then(|s| s.episodes.first())
            .ok_or_else(|| EvalError::Model(format!("world seed {seed}: no episode ended")))?;
        let record_path = ep
            .record
            .clone()
            .ok_or_else(|| EvalError::Model(format!("world seed {seed}: no record written")))?;
        let record: EpisodeRecord = std::fs::read(&record_path)
            .map_err(|e| e.to_string())
            .and_then(|b| serde_json::from_slice(&b).map_err(|e| e.to_string()))
            .map_err(|why| EvalError::Output {
                what: "world record",
                path: record_path.clone(),
                why,
            })?;
        let recording = done.recording.ok_or(EvalError::NoRecord)?;
        let chunks = recording.chunks.as_ref();
        let first = chunks.filter(|c| !c.actions.is_empty());
        let models = camera_models(&header, self.camera_size, recording.ticks.len());
        let scorer = Scorer::new(&models, setup.horizon_stride, setup.lambda_depth);
        let mut tallies = ExpertTally::for_model(&setup.cfg.experts);
        if score {
            score_recording(&scorer, &recording, &mut tallies, 0)?;
        }
        let strip = if ep.success {
            None
        } else {
            let path = dir.join(format!("seed_{seed}_failure.png"));
            let panels = strip_panels(setup, &ep.snapshots, &recording, &models);
            draw_strip(
                &path,
                &panels,
                &format!("{} {} seed {seed}: {:?}", setup.label, self.w.task, ep.end),
            )?;
            Some(path)
        };
        let dt = record.dt;
        Ok(EpisodeResult {
            seed,
            run_seed,
            probe_seed,
            sigma,
            success: ep.success,
            end: serde_json::to_value(ep.end)
                .ok()
                .and_then(|v| v.as_str().map(str::to_owned))
                .unwrap_or_default(),
            steps: ep.steps,
            max_reward: ep.max_reward,
            safety_interventions: done.report.safety_interventions,
            chunks: done.report.chunks_published,
            starved_ticks: done.report.chunks_starved,
            policy_ms_p50: Some(done.report.policy_ms.p50),
            jerk_commanded: rms_jerk(&record.commanded, dt, 1),
            jerk_measured: rms_jerk(&record.measured, dt, SMOOTHING_TAPS),
            record: record_path,
            digest: format!("{:016x}", ep.digest),
            strip,
            first_chunk: first.map_or_else(Vec::new, |c| c.actions.head(0).to_vec()),
            first_chunk_obs_ns: first.and_then(|c| c.actions.obs_time_ns(0)),
            first_chunk_masked: first.map_or_else(Vec::new, |c| c.masked(0).to_vec()),
            adherence: tallies.iter().map(ExpertTally::tally).cloned().collect(),
            backend: placement,
            wall_s: wall.elapsed().as_secs_f64(),
            render_s: summary
                .as_ref()
                .map_or(0.0, |s| s.mean_render_s * s.frame_sets as f64),
        })
    }
}

/// The world's cameras as the metrics take them: each camera's pose as first rendered,
/// held for every tick (the fixed cameras; a wrist camera's τ would need its pose per
/// tick, which the record does not keep: experts on wrist cameras score against it
/// unmoved).
fn camera_models(header: &FramesHeader, (h, w): (usize, usize), ticks: usize) -> RecordedCameras {
    let cameras = header
        .cameras
        .iter()
        .map(|c| {
            let pose = CameraPose {
                name: c.name.clone(),
                fovy_deg: c.fovy_deg,
                pos: c.pos,
                xmat: c.xmat,
            };
            let mut cam = pinhole(&pose, h, w);
            cam.name.clone_from(&c.name);
            RecordedCamera {
                name: c.name.clone(),
                frames: vec![cam; ticks.max(1)],
            }
        })
        .collect();
    RecordedCameras {
        arms: Bimanual {
            arm: PoeArm::vx300s(),
            left_base: midmoe_world::scripted::left_base(),
            right_base: midmoe_world::scripted::right_base(),
        },
        cameras,
    }
}

/// One panel per kept frame set: the experts' camera (the first expert's; `cam_high`
/// without experts) with every expert's latest output at that time.
fn strip_panels(
    setup: &EvalSetup,
    snapshots: &[FrameSnapshot],
    rec: &runtime::system::record::Recording,
    models: &RecordedCameras,
) -> Vec<StripPanel> {
    let camera = setup.cfg.experts.first().map_or(0, |e| e.camera);
    snapshots
        .iter()
        .filter_map(|s| {
            let (h, w) = (s.header.height, s.header.width);
            let len = h * w * 3;
            let rgb = s.pixels.get(camera * len..(camera + 1) * len)?.to_vec();
            let cam = models.cameras.get(camera)?.frames.first()?.clone();
            let reps = setup
                .cfg
                .experts
                .iter()
                .zip(&rec.experts)
                .filter(|(e, _)| e.camera == camera)
                .filter_map(|(e, outputs)| {
                    let i = (0..outputs.len()).rev().find(|&i| {
                        outputs
                            .obs_time_ns(i)
                            .is_some_and(|t| t <= s.header.time_ns)
                    })?;
                    decode(e.kind, outputs.head(i)).ok()
                })
                .collect();
            Some(StripPanel {
                rgb,
                height: h,
                width: w,
                camera: cam,
                reps,
                caption: format!("t={:.1}s", s.header.time_ns as f64 * 1e-9),
            })
        })
        .collect()
}

/// RMS over the arm joints (grippers left out) of the third difference over dt³, after a
/// centred `taps`-tap moving average (1: none); 0 for fewer than four samples.
pub fn rms_jerk(trajectory: &[[f64; 14]], dt: f64, taps: usize) -> f64 {
    const GRIPPERS: [usize; 2] = [6, 13];
    let half = taps / 2;
    let n = trajectory.len();
    let smooth = |k: usize, j: usize| {
        let lo = k.saturating_sub(half);
        let hi = (k + half).min(n - 1);
        (lo..=hi).map(|m| trajectory[m][j]).sum::<f64>() / (hi - lo + 1) as f64
    };
    // Only where the whole window fits, so the ends' shorter windows add no jerk.
    let (first, last) = (half, n.saturating_sub(half));
    if last < first + 4 {
        return 0.0;
    }
    let mut sum = 0.0;
    let mut count = 0usize;
    for j in (0..14).filter(|j| !GRIPPERS.contains(j)) {
        let x: Vec<f64> = (first..last).map(|k| smooth(k, j)).collect();
        for w in x.windows(4) {
            let d3 = (w[3] - 3.0 * w[2] + 3.0 * w[1] - w[0]) / dt.powi(3);
            sum += d3 * d3;
            count += 1;
        }
    }
    (sum / count as f64).sqrt()
}

/// The median of `v` (the mean of the middle two for an even count); `None` when empty.
fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    })
}

/// Writes JSON whole or not at all (`midmoe_plot::write_atomic`).
fn write_atomic<T: Serialize>(path: &Path, value: &T) -> Result<(), EvalError> {
    let err = |why: String| EvalError::Output {
        what: "--out",
        path: path.to_path_buf(),
        why,
    };
    let text = serde_json::to_vec_pretty(value).map_err(|e| err(e.to_string()))?;
    midmoe_plot::write_atomic(path, &text).map_err(|e| err(e.to_string()))
}

/// One progress line per episode on standard error: a bar, the count, the running rate.
fn progress(label: &str, run: usize, done: &[EpisodeResult], i: usize, n: usize) {
    const WIDTH: usize = 20;
    let filled = i * WIDTH / n.max(1);
    let last = &done[done.len() - 1];
    let ok = done.iter().filter(|r| r.success).count();
    eprintln!(
        "[{}{}] {i}/{n} {label} {} seed {}: {} in {} steps ({:.0} s) — {ok}/{i} succeeded",
        "#".repeat(filled),
        ".".repeat(WIDTH - filled),
        if run == 0 {
            "clean".to_owned()
        } else {
            format!("perturbed r{run}")
        },
        last.seed,
        if last.success { "success" } else { "failure" },
        last.steps,
        last.wall_s
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn medians_of_odd_even_and_empty_sets() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(Vec::new()), None);
    }

    #[test]
    fn a_constant_jerk_is_measured_and_grippers_are_left_out() {
        // x = t³ has third derivative 6 everywhere; the grippers jump every step.
        let dt = 0.02;
        let traj: Vec<[f64; 14]> = (0..50)
            .map(|k| {
                let t = k as f64 * dt;
                let mut v = [t * t * t; 14];
                v[6] = if k % 2 == 0 { 0.0 } else { 1.0 };
                v[13] = v[6];
                v
            })
            .collect();
        assert!((rms_jerk(&traj, dt, 1) - 6.0).abs() < 1e-6);
        // A moving average keeps a cubic's third difference (the window is symmetric).
        assert!((rms_jerk(&traj, dt, SMOOTHING_TAPS) - 6.0).abs() < 1e-3);
        assert_eq!(rms_jerk(&traj[..3], dt, 1), 0.0);
    }

    #[test]
    fn smoothing_takes_quantisation_steps_out_of_the_measured_jerk() {
        // A still arm read through 4096-count quantisation with random one-count flicker:
        // white noise, whose third difference the 5-tap average cuts by √(20 / 0.48) ≈ 6.5.
        let count = std::f64::consts::TAU / 4096.0;
        let mut state = 12345u64;
        let traj: Vec<[f64; 14]> = (0..2000)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                [if state >> 63 == 1 { count } else { 0.0 }; 14]
            })
            .collect();
        let raw = rms_jerk(&traj, 0.02, 1);
        let smooth = rms_jerk(&traj, 0.02, SMOOTHING_TAPS);
        assert!(
            raw > 5.5 * smooth && raw < 7.5 * smooth,
            "raw {raw}, smoothed {smooth}"
        );
    }
}
