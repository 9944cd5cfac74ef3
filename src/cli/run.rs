//! `midmoe run`: the main job — the whole Mid-Level MoE system at a fixed control rate:
//! cameras (synthetic, or an ALOHA HDF5 episode), the int8 experts on their own threads,
//! the policy thread (trunks, encoder once, DDIM on cached K/V), the control thread and one
//! bus per arm (simulated on pseudo-terminals by default). Ends with the report table, and
//! with `--report FILE` the JSON report.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use clap::Args;
use firmware_bridge::arm::ArmDescription;
use firmware_bridge::sim::SimStats;
use models::calibration::CalibrationFile;
use runtime::chunk::Blend;
use runtime::clock::{Clock, MonotonicClock};
use runtime::launch::policy::{Calibration, build_policy};
use runtime::launch::warmup::rehearse;
use runtime::launch::{
    BusSpec, FinishedRun, LaunchConfig, PlacedPolicy, SimOptions, WeightsOrigin, launch,
};
use runtime::observe::synthetic::aloha_synthetic_cameras;
use runtime::observe::{Camera, CameraSource, parse_camera_size};
use runtime::system::SystemConfig;
use runtime::system::policy_thread::OnStale;
use serde::Deserialize;

use super::kernel_choice::KernelArgs;
use super::output::write_json;
use super::{Backend, CliError, FaultArgs};

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Built-in model (tiny, compact, paper, sim) or a config TOML [default: the one the
    /// checkpoint was trained for, else compact].
    #[arg(long)]
    model: Option<String>,
    /// A safetensors checkpoint of the whole policy (default: deterministic seeded weights).
    #[arg(long, value_name = "FILE")]
    weights: Option<PathBuf>,
    /// int8 input ranges from `midmoe quantize --out FILE`, made for this model and weights
    /// (default: calibrated at start-up on four observations from the run's own cameras).
    #[arg(long, value_name = "FILE")]
    calibration: Option<PathBuf>,
    /// One per arm, left then right: `sim`, `serial:PATH` or `can:IFACE[:BUS]` [default: sim sim].
    #[arg(long, value_name = "SPEC")]
    bus: Vec<String>,
    /// Arm description TOML for every arm (default: the built-in ALOHA follower).
    #[arg(long, value_name = "FILE")]
    arm: Option<PathBuf>,
    /// Seconds to run [default: 10].
    #[arg(long)]
    duration: Option<f64>,
    /// Control rate, Hz [default: 50].
    #[arg(long)]
    rate: Option<f64>,
    #[arg(long, value_enum)]
    backend: Option<Backend>,
    /// Chunk blending: none, ensemble (ACT temporal ensembling) or crossfade.
    #[arg(long)]
    blend: Option<String>,
    /// Robustness probe: σ of Gaussian noise added to every expert output.
    #[arg(long, value_name = "SIGMA")]
    perturb: Option<f32>,
    /// Write the JSON report here.
    #[arg(long, value_name = "FILE")]
    report: Option<PathBuf>,
    /// TOML holding every option (flags given on the command line win).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Cameras: synthetic, replay:FILE (an ALOHA-layout HDF5 episode; needs the `hdf5`
    /// feature) or world:SOCKET (a running `midmoe world`) [default: synthetic].
    #[arg(long, value_name = "SOURCE")]
    camera: Option<String>,
    /// Start the simulated world in this process and run in it: TASK[:SEED], e.g. lift:3
    /// (its buses and cameras replace --bus and --camera).
    #[arg(long, value_name = "TASK[:SEED]")]
    world: Option<String>,
    /// With --world: the world and the run on one lockstep clock (deterministic: the
    /// outcome depends on seeds only; kernels fixed unless --tuning, stages take their
    /// `emulated_latency`). A `midmoe world --clock lockstep` behind --camera world:SOCKET
    /// is joined the same way.
    #[arg(long)]
    lockstep: bool,
    /// Synthetic (and --world) camera size, HEIGHTxWIDTH [default: 480x640; --world: the
    /// model's].
    #[arg(long, value_name = "HxW")]
    camera_size: Option<String>,
    /// Expert rate, Hz (0: as fast as frames come) [default: 5].
    #[arg(long)]
    expert_hz: Option<f64>,
    /// Where the experts run: auto (chosen by measurement at start), threads (their own, at
    /// --expert-hz) or inline (one per policy cycle, in the policy's thread) [default: auto].
    #[arg(long, value_name = "HOW")]
    expert_schedule: Option<String>,
    /// Expert outputs older than this are masked (or waited for), ms [default: 500].
    #[arg(long)]
    max_staleness_ms: Option<f64>,
    /// What to do with a stale expert output: mask or wait.
    #[arg(long)]
    on_stale: Option<String>,
    /// Leave torque on when the run ends.
    #[arg(long)]
    keep_torque: bool,
    /// No real-time scheduling: SCHED_OTHER instead of SCHED_FIFO for the control, bus and
    /// simulator threads, no mlockall (shared machines, tests running side by side).
    #[arg(long)]
    no_realtime: bool,
    /// Drive real arms (`--bus serial:…` or `can:…`) without `--weights`, on the seeded
    /// random weights (refused otherwise).
    #[arg(long)]
    allow_untrained: bool,
    /// The default before the world: the compact model with seeded weights on two simulated
    /// servo buses and synthetic cameras (what a bare `midmoe run` would otherwise replace
    /// with the world).
    #[arg(long, conflicts_with = "world")]
    sim_bus: bool,
    /// Fault injection: expert J stops after S seconds, `J@S`.
    #[arg(long, value_name = "J@S")]
    stall_expert: Option<String>,
    /// Fault injection: every chunk after S seconds carries a NaN.
    #[arg(long, value_name = "S")]
    nan_after: Option<f64>,
    /// Fault injection: the simulated buses go silent after S seconds.
    #[arg(long, value_name = "S")]
    silence_after: Option<f64>,
    /// Seed of the run (initial DDIM noise, the robustness probe, the cameras); `--seed`
    /// seeds the simulator's faults.
    #[arg(long)]
    run_seed: Option<u64>,
    #[command(flatten)]
    faults: FaultArgs,
    #[command(flatten)]
    kernels: KernelArgs,
}

/// `--config FILE`: every option; `[run]` holds the run-time settings.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RunFile {
    model: Option<String>,
    weights: Option<PathBuf>,
    calibration: Option<PathBuf>,
    bus: Option<Vec<String>>,
    arm: Option<PathBuf>,
    backend: Option<String>,
    report: Option<PathBuf>,
    camera: Option<String>,
    world: Option<String>,
    camera_size: Option<String>,
    allow_untrained: Option<bool>,
    #[serde(default)]
    run: Option<SystemConfig>,
}

fn arg_err(e: impl std::fmt::Display) -> CliError {
    CliError::Argument(e.to_string())
}

pub fn run(args: RunArgs) -> Result<(), CliError> {
    let (done, report_path) = run_report(args)?;
    print!("{}", done.report.table());
    for stats in &done.sims {
        println!("{}", sim_summary(stats));
    }
    if let Some(path) = report_path {
        write_json("--report", &path, &done.report)?;
        println!("report: {}", path.display());
    }
    Ok(())
}

/// The committed trained checkpoint a bare `midmoe run` drives the world with.
pub const DEFAULT_CHECKPOINT: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/checkpoints/sim-lift/moe/policy.safetensors"
);

/// A bare `midmoe run` (no world, bus, camera, model, weights or config named, no
/// `--sim-bus`) is the main job: *lift* in the world on the first evaluation seed, in
/// lockstep, with the committed checkpoint and its int8 ranges, the run seeded like the
/// world (as `midmoe eval --world` seeds its episodes).
fn with_world_default(mut args: RunArgs) -> RunArgs {
    let named = args.world.is_some()
        || !args.bus.is_empty()
        || args.camera.is_some()
        || args.model.is_some()
        || args.weights.is_some()
        || args.config.is_some()
        || args.sim_bus;
    if named {
        return args;
    }
    let seed = midmoe_world::task::Task::eval_seed(0);
    args.world = Some(format!("lift:{seed}"));
    args.lockstep = true;
    let weights = PathBuf::from(DEFAULT_CHECKPOINT);
    if args.calibration.is_none() {
        args.calibration = Some(weights.with_extension("calibration.json"));
    }
    args.weights = Some(weights);
    args.run_seed.get_or_insert(seed);
    args
}

/// One line per simulated bus.
fn sim_summary(s: &SimStats) -> String {
    format!(
        "simulated bus: {} requests, {} replies, {} dropped, {} corrupted, {} late",
        s.requests, s.replies, s.dropped, s.corrupted, s.late
    )
}

/// Reads `--config FILE`.
fn read_run_file(path: Option<&Path>) -> Result<RunFile, CliError> {
    let Some(p) = path else {
        return Ok(RunFile::default());
    };
    let text = std::fs::read_to_string(p)
        .map_err(|e| CliError::Argument(format!("--config {}: {e}", p.display())))?;
    toml::from_str(&text).map_err(|e| CliError::Argument(format!("--config {}: {e}", p.display())))
}

/// The `[run]` table with the flags given on the command line applied over it.
fn system_config(args: &RunArgs, file: Option<SystemConfig>) -> Result<SystemConfig, CliError> {
    let mut sys = file.unwrap_or_default();
    if let Some(v) = args.duration {
        sys.duration_s = v;
    }
    if let Some(v) = args.rate {
        sys.rate_hz = v;
    }
    if let Some(b) = &args.blend {
        sys.blend = b.parse::<Blend>().map_err(arg_err)?;
    }
    if let Some(v) = args.perturb {
        sys.perturb_sigma = v;
    }
    if let Some(v) = args.expert_hz {
        sys.expert_hz = v;
    }
    if let Some(s) = &args.expert_schedule {
        sys.expert_schedule = s
            .parse()
            .map_err(|e| CliError::Argument(format!("--expert-schedule {e}")))?;
    }
    if let Some(v) = args.max_staleness_ms {
        sys.staleness.max_age_ms = v;
    }
    if let Some(s) = &args.on_stale {
        sys.staleness.on_stale = match s.as_str() {
            "mask" => OnStale::Mask,
            "wait" => OnStale::Wait,
            _ => {
                return Err(CliError::Argument(format!(
                    "--on-stale {s:?}: expected mask or wait"
                )));
            }
        };
    }
    if args.keep_torque {
        sys.torque_off_at_exit = false;
    }
    if args.no_realtime {
        sys.fifo_priority = None;
        sys.mlockall = false;
    }
    if let Some(s) = &args.stall_expert {
        let (j, t) = s
            .split_once('@')
            .and_then(|(j, t)| Some((j.parse::<usize>().ok()?, t.parse::<f64>().ok()?)))
            .ok_or_else(|| {
                CliError::Argument(format!("--stall-expert {s:?}: expected J@SECONDS"))
            })?;
        sys.stall_expert = Some((j, t));
    }
    if let Some(v) = args.nan_after {
        sys.nan_after_s = Some(v);
    }
    if let Some(v) = args.run_seed {
        sys.seed = v;
    }
    Ok(sys)
}

/// The whole run (`midmoe run` and `midmoe bench --system`): everything but printing the
/// report and writing it; also where `--report` asked the JSON to go.
pub(super) fn run_report(args: RunArgs) -> Result<(FinishedRun, Option<PathBuf>), CliError> {
    let args = with_world_default(args);
    let file = read_run_file(args.config.as_deref())?;
    let system = system_config(&args, file.run)?;
    let model = args.model.clone().or(file.model);
    let weights = args.weights.clone().or(file.weights);
    let calibration_file = args.calibration.clone().or(file.calibration);
    let backend = match (args.backend, &file.backend) {
        (Some(b), _) => b,
        (None, Some(s)) => Backend::from_word(s)?,
        (None, None) => Backend::Auto,
    };
    let report_path = args.report.clone().or(file.report);
    let world_spec = match args.world.as_ref().or(file.world.as_ref()) {
        Some(s) => Some(super::world::WorldSpec::parse(s)?),
        None => None,
    };
    let loaded = super::load_model(model.as_deref(), weights.as_deref())?;
    let camera_size = match args.camera_size.as_ref().or(file.camera_size.as_ref()) {
        Some(s) => parse_camera_size(s).map_err(arg_err)?,
        // Rendered at the size the policy takes: nothing to resize, nothing wasted.
        None if world_spec.is_some() => (loaded.config.cameras.height, loaded.config.cameras.width),
        None => (480, 640),
    };
    let arm = match args.arm.as_ref().or(file.arm.as_ref()) {
        Some(p) => ArmDescription::from_path(p).map_err(CliError::Arm)?,
        None => ArmDescription::aloha_follower(),
    };
    let camera_word = args.camera.clone().or(file.camera);
    let bus_words = match (&args.bus[..], file.bus) {
        ([], Some(b)) => b,
        ([], None) => vec!["sim".to_owned(), "sim".to_owned()],
        (b, _) => b.to_vec(),
    };
    // The world brings its own buses and cameras: naming others as well is a mistake.
    let world = match &world_spec {
        Some(spec) => {
            if !args.bus.is_empty() || camera_word.is_some() {
                return Err(CliError::Argument(
                    "--world brings its own buses and cameras: drop --bus and --camera".into(),
                ));
            }
            Some(spec.start_in_process(&arm, camera_size, args.lockstep)?)
        }
        None if args.lockstep => {
            return Err(CliError::Argument(
                "--lockstep needs --world (or a lockstep `midmoe world` behind --camera world:SOCKET, which is joined without it)".into(),
            ));
        }
        None => None,
    };
    let (bus_words, camera) = match &world {
        Some(w) => (
            w.bus_paths()
                .iter()
                .map(|p| format!("world:{}", p.display()))
                .collect(),
            CameraSource::World(w.socket().to_owned()),
        ),
        None => (
            bus_words,
            match camera_word {
                Some(s) => s.parse::<CameraSource>().map_err(arg_err)?,
                None => CameraSource::Synthetic,
            },
        ),
    };
    let buses = bus_words
        .iter()
        .map(|s| s.parse::<BusSpec>().map_err(CliError::Bus))
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(p) = &report_path
        && let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        return Err(CliError::Argument(format!(
            "--report {}: directory {} does not exist",
            p.display(),
            dir.display()
        )));
    }
    let launch_cfg = LaunchConfig {
        system,
        buses,
        arm,
        sim: SimOptions {
            faults: args.faults.rates()?,
            seed: args.faults.seed,
        },
        silence_after_s: args.silence_after,
        allow_untrained: args.allow_untrained || file.allow_untrained.unwrap_or(false),
        record: false,
        // A world's run ends with its episode.
        stop: world
            .as_ref()
            .map(midmoe_world::server::World::finished_flag),
    };
    let origin = match &weights {
        Some(path) if loaded.provenance.policy_trained() => WeightsOrigin::Checkpoint(path.clone()),
        // A stage-1 export: trained experts in an untrained policy.
        Some(path) => WeightsOrigin::Untrained(path.clone()),
        None => WeightsOrigin::Seeded,
    };
    // Before any device is opened.
    launch_cfg.check_weights(&origin)?;

    // A lockstep world sets the run's clock: every thread on it, the world stepped at each
    // advance.
    let lockstep = match &camera {
        CameraSource::World(socket) => {
            runtime::observe::world::lockstep_clock(socket).map_err(|e| {
                CliError::Argument(format!(
                    "--camera world:{}: {e}: {}",
                    socket.display(),
                    e.source
                ))
            })?
        }
        _ => None,
    };
    let mut launch_cfg = launch_cfg;
    if lockstep.is_some() {
        let sys = &mut launch_cfg.system;
        sys.emulated_latency.get_or_insert_with(Default::default);
        // The warm-up's choice is a wall-clock measurement: not in a run that must repeat.
        if sys.expert_schedule == runtime::system::policy_thread::ExpertSchedule::Auto {
            sys.expert_schedule = runtime::system::policy_thread::ExpertSchedule::Threads;
        }
    }
    let (cfg, ws) = (loaded.config, loaded.weights);
    let sys = &launch_cfg.system;
    let clock: Arc<dyn Clock> = match &lockstep {
        Some(c) => Arc::new(c.clone()),
        None => Arc::new(MonotonicClock),
    };
    let start = clock.now_ns();
    let mut cameras = open_cameras(&camera, camera_size, sys.seed, start)?;
    let file = match &calibration_file {
        Some(path) => Some(CalibrationFile::load(path, &cfg.name).map_err(CliError::Calibration)?),
        None => None,
    };
    // int8 plans without a file: input ranges calibrated on frames from the same cameras
    // at start-up.
    let calibration = match &file {
        Some(file) => Calibration::File(file),
        None => Calibration::Cameras { start_ns: start },
    };
    let kernels = args.kernels.begin(
        &cfg,
        if lockstep.is_some() {
            "fixed"
        } else {
            "measure"
        },
    )?;
    let (policy, placement) = build_policy(
        &cfg,
        &ws,
        calibration,
        &mut cameras,
        sys.seed,
        backend.pref(),
    )?;
    println!(
        "model {} ({} experts, {} cameras {}x{}), backend {placement}, {} arms, {} s at {} Hz, blend {:?}",
        cfg.name,
        cfg.experts.len(),
        cameras.len(),
        cameras[0].height(),
        cameras[0].width(),
        launch_cfg.buses.len(),
        sys.duration_s,
        sys.rate_hz,
        sys.blend
    );
    println!("{}", kernels.finish()?);
    let mut placed = PlacedPolicy::new(policy, &placement, origin);
    if lockstep.is_some() {
        println!(
            "lockstep: experts on {:?}, emulated latency {:?}",
            launch_cfg.system.expert_schedule, launch_cfg.system.emulated_latency
        );
    } else {
        let warm = rehearse(
            &mut placed.parts,
            &mut cameras,
            &launch_cfg.system,
            clock.now_ns(),
        )?;
        for line in warm.describe() {
            println!("{line}");
        }
        launch_cfg.system.expert_schedule = warm.chosen;
    }
    let done = launch(&launch_cfg, placed, cameras, clock)?;
    if let Some(w) = world {
        for line in super::world::summary_lines(&w.stop().map_err(CliError::World)?) {
            println!("{line}");
        }
    }
    Ok((done, report_path))
}

fn open_cameras(
    source: &CameraSource,
    (h, w): (usize, usize),
    seed: u64,
    start: u64,
) -> Result<Vec<Box<dyn Camera>>, CliError> {
    match source {
        CameraSource::Synthetic => Ok(aloha_synthetic_cameras(h, w, seed)
            .into_iter()
            .map(|c| Box::new(c) as Box<dyn Camera>)
            .collect()),
        CameraSource::Replay(path) => open_replay(path, start),
        CameraSource::World(socket) => Ok(runtime::observe::world::world_cameras(socket, start)
            .map_err(|e| {
                CliError::Argument(format!(
                    "--camera world:{}: {e}: {}",
                    socket.display(),
                    e.source
                ))
            })?
            .into_iter()
            .map(|c| Box::new(c) as Box<dyn Camera>)
            .collect()),
    }
}

#[cfg(feature = "hdf5")]
fn open_replay(path: &Path, start: u64) -> Result<Vec<Box<dyn Camera>>, CliError> {
    use runtime::observe::replay::{Episode, ReplayCamera};
    let ep = Arc::new(
        Episode::open(path)
            .map_err(|e| CliError::Argument(format!("--camera replay:{}: {e}", path.display())))?,
    );
    Ok(ReplayCamera::all(&ep, start)
        .into_iter()
        .map(|c| Box::new(c) as Box<dyn Camera>)
        .collect())
}

#[cfg(not(feature = "hdf5"))]
fn open_replay(path: &Path, _start: u64) -> Result<Vec<Box<dyn Camera>>, CliError> {
    Err(CliError::Argument(format!(
        "--camera replay:{}: this midmoe was built without HDF5 support (build with --features hdf5; needs libhdf5-dev)",
        path.display()
    )))
}
