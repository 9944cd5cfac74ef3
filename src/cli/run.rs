//! `midmoe run`: the main job — the whole Mid-Level MoE system at a fixed control rate:
//! cameras (synthetic, or an ALOHA HDF5 episode), the int8 experts on their own threads,
//! the policy thread (trunks, encoder once, DDIM on cached K/V), the control thread and one
//! bus per arm (simulated on pseudo-terminals by default). Ends with the report table, and
//! with `--report FILE` the JSON report.

use std::path::{Path, PathBuf};

use clap::Args;
use firmware_bridge::arm::ArmDescription;
use models::calibration::CalibrationFile;
use models::checkpoint::Loaded;
use runtime::chunk::Blend;
use runtime::launch::{BusSpec, SimOptions, WeightsOrigin};
use runtime::observe::{CameraSource, parse_camera_size};
use runtime::session::{PolicySource, Rig, RunSpec, Session, SessionEnd};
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
    /// Arm description TOML for every arm [default: the rig's arm].
    #[arg(long, value_name = "FILE")]
    arm: Option<PathBuf>,
    /// The rig the run is on: aloha-sim (gym-aloha's scene), aloha-bench (the real ALOHA
    /// bench) or a rig file (.toml); its arm, control rate and step bound are the defaults,
    /// a world simulates it [default: aloha-bench on a serial or CAN bus, else aloha-sim].
    #[arg(long, value_name = "NAME|FILE")]
    rig: Option<String>,
    /// Seconds to run [default: 10].
    #[arg(long)]
    duration: Option<f64>,
    /// Control rate, Hz [default: the rig's, 50].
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
    rig: Option<String>,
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
    let (end, report_path) = run_report(args)?;
    let done = end.run;
    print!("{}", done.report.table());
    for stats in &done.sims {
        println!("simulated bus: {stats}");
    }
    if let Some(path) = report_path {
        write_json("--report", &path, &done.report)?;
        println!("report: {}", path.display());
    }
    Ok(())
}

/// The synthetic cameras' frame size (height, width) when none is given: ALOHA's cameras.
pub const SYNTHETIC_CAMERA_SIZE: (usize, usize) = (480, 640);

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

/// Reads `--config FILE`; also the keys its `[run]` table sets.
fn read_run_file(path: Option<&Path>) -> Result<(RunFile, Vec<String>), CliError> {
    let Some(p) = path else {
        return Ok((RunFile::default(), Vec::new()));
    };
    let text = std::fs::read_to_string(p)
        .map_err(|e| CliError::Argument(format!("--config {}: {e}", p.display())))?;
    let file: RunFile = toml::from_str(&text)
        .map_err(|e| CliError::Argument(format!("--config {}: {e}", p.display())))?;
    let set = match toml::from_str::<toml::Table>(&text) {
        Ok(t) => match t.get("run") {
            Some(toml::Value::Table(run)) => run.keys().cloned().collect(),
            _ => Vec::new(),
        },
        Err(e) => return Err(CliError::Argument(format!("--config {}: {e}", p.display()))),
    };
    Ok((file, set))
}

/// The rig of the run: `--rig` (or the file's `rig`), else aloha-bench when a bus is a
/// real one (serial or CAN), else aloha-sim.
fn run_rig(args: &RunArgs, file: &RunFile) -> Result<midmoe_rig::Rig, CliError> {
    if let Some(spec) = args.rig.as_ref().or(file.rig.as_ref()) {
        return Ok(midmoe_rig::Rig::load(spec)?);
    }
    let words = if args.bus.is_empty() {
        file.bus.as_deref().unwrap_or_default()
    } else {
        &args.bus[..]
    };
    let real = words.iter().any(|w| {
        matches!(
            w.parse::<BusSpec>(),
            Ok(BusSpec::Serial(_) | BusSpec::Can { .. })
        )
    });
    Ok(if real {
        midmoe_rig::Rig::aloha_bench()
    } else {
        midmoe_rig::Rig::aloha_sim()
    }
    .clone())
}

/// The `[run]` table (whose keys are `set`) on `rig`'s defaults, with the flags given on
/// the command line applied over it.
fn system_config(
    args: &RunArgs,
    file: Option<SystemConfig>,
    set: &[String],
    rig: &midmoe_rig::Rig,
) -> Result<SystemConfig, CliError> {
    let on_rig = SystemConfig::for_rig(rig);
    let mut sys = match file {
        Some(mut sys) => {
            // What the table leaves out is the rig's, not aloha-sim's.
            let unset = |key: &str| !set.iter().any(|k| k == key);
            if unset("rate_hz") {
                sys.rate_hz = on_rig.rate_hz;
            }
            if unset("max_step_deg") {
                sys.max_step_deg = on_rig.max_step_deg;
            }
            if unset("gripper_max_step") {
                sys.gripper_max_step = on_rig.gripper_max_step;
            }
            sys
        }
        None => on_rig,
    };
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

/// The whole run (`midmoe run` and `midmoe bench --system`): the flags and `--config`
/// merged into one [`RunSpec`], the session started (its start-up lines printed) and run;
/// also where `--report` asked the JSON to go.
pub(super) fn run_report(args: RunArgs) -> Result<(SessionEnd, Option<PathBuf>), CliError> {
    let args = with_world_default(args);
    let (file, set) = read_run_file(args.config.as_deref())?;
    let model = args.model.clone().or_else(|| file.model.clone());
    let weights = args.weights.clone().or_else(|| file.weights.clone());
    let loaded = super::load_model(model.as_deref(), weights.as_deref())?;
    let (spec, report_path) = run_spec(args, file, &set, weights, &loaded)?;
    let session = Session::start(spec)?;
    for line in session.notes() {
        println!("{line}");
    }
    let end = session.run()?;
    if let Some(summary) = &end.world {
        for line in super::world::summary_lines(summary) {
            println!("{line}");
        }
    }
    Ok((end, report_path))
}

/// The run the flags and `--config` declare for the model `loaded` (from `weights`), and
/// where `--report` goes.
fn run_spec<'w>(
    args: RunArgs,
    file: RunFile,
    set: &[String],
    weights: Option<PathBuf>,
    loaded: &'w Loaded,
) -> Result<(RunSpec<'w>, Option<PathBuf>), CliError> {
    let robot = run_rig(&args, &file)?;
    let system = system_config(&args, file.run, set, &robot)?;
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
    let camera_size = match args.camera_size.as_ref().or(file.camera_size.as_ref()) {
        Some(s) => parse_camera_size(s).map_err(arg_err)?,
        // Rendered at the size the policy takes: nothing to resize, nothing wasted.
        None if world_spec.is_some() => (loaded.config.cameras.height, loaded.config.cameras.width),
        None => SYNTHETIC_CAMERA_SIZE,
    };
    let arm = match args.arm.as_ref().or(file.arm.as_ref()) {
        Some(p) => ArmDescription::from_path(p).map_err(CliError::Arm)?,
        None => ArmDescription::from_rig(&robot)?,
    };
    let camera_word = args.camera.clone().or(file.camera);
    let bus_words = match (&args.bus[..], file.bus) {
        ([], Some(b)) => b,
        ([], None) => vec!["sim".to_owned(), "sim".to_owned()],
        (b, _) => b.to_vec(),
    };
    let rig = match &world_spec {
        // The world brings its own buses and cameras: naming others as well is a mistake.
        Some(_) if !args.bus.is_empty() || camera_word.is_some() => {
            return Err(CliError::Argument(
                "--world brings its own buses and cameras: drop --bus and --camera".into(),
            ));
        }
        Some(spec) => Rig::World(Box::new(spec.config(&arm, camera_size, args.lockstep))),
        None if args.lockstep => {
            return Err(CliError::Argument(
                "--lockstep needs --world (or a lockstep `midmoe world` behind --camera world:SOCKET, which is joined without it)".into(),
            ));
        }
        None => Rig::Devices {
            buses: bus_words
                .iter()
                .map(|s| s.parse::<BusSpec>().map_err(CliError::Bus))
                .collect::<Result<Vec<_>, _>>()?,
            cameras: match camera_word {
                Some(s) => s.parse::<CameraSource>().map_err(arg_err)?,
                None => CameraSource::Synthetic,
            },
            camera_size,
        },
    };
    // Before the run, not after it: a directory in the report's place, or none to hold it.
    if let Some(p) = &report_path {
        super::output::check_output("--report", p)?;
    }
    let origin = match &weights {
        Some(path) if loaded.provenance.policy_trained() => WeightsOrigin::Checkpoint(path.clone()),
        // A stage-1 export: trained experts in an untrained policy.
        Some(path) => WeightsOrigin::Untrained(path.clone()),
        None => WeightsOrigin::Seeded,
    };
    let calibration = match &calibration_file {
        Some(path) => {
            Some(CalibrationFile::load(path, &loaded.config.name).map_err(CliError::Calibration)?)
        }
        None => None,
    };
    let spec = RunSpec {
        robot,
        arm,
        system,
        calibration,
        backend: backend.pref(),
        kernels: args.kernels.policy()?,
        sim: SimOptions {
            faults: args.faults.rates()?,
            seed: args.faults.seed,
        },
        silence_after_s: args.silence_after,
        allow_untrained: args.allow_untrained || file.allow_untrained.unwrap_or(false),
        record: false,
        ..RunSpec::new(
            rig,
            PolicySource {
                cfg: loaded.config.clone(),
                weights: &loaded.weights,
                origin,
            },
        )
    };
    Ok((spec, report_path))
}
