//! `midmoe run`: the main job — the whole Mid-Level MoE system at a fixed control rate:
//! cameras (synthetic, or an ALOHA HDF5 episode), the int8 experts on their own threads,
//! the policy thread (trunks, encoder once, DDIM on cached K/V), the control thread and one
//! bus per arm (simulated on pseudo-terminals by default). Ends with the report table, and
//! with `--report FILE` the JSON report.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::Args;
use firmware_bridge::arm::ArmDescription;
use firmware_bridge::driver::{Driver, DriverConfig, SyncReadMode};
use firmware_bridge::sim::{PtySim, SimConfig, serve_pty};
use firmware_bridge::transport::Transport;
use firmware_bridge::transport::serial::SerialTransport;
use models::calibration::CalibrationFile;
use models::config::ModelConfig;
use models::policy::{Frame, Policy, PolicyError, policy_spec};
use models::weights::WeightSet;
use runtime::chunk::Blend;
use runtime::clock::{Clock, MonotonicClock};
use runtime::observe::Camera;
use runtime::observe::synthetic::aloha_synthetic_cameras;
use runtime::system::bus::ArmBus;
use runtime::system::policy_thread::OnStale;
use runtime::system::{ReadyArm, RunLabels, SystemConfig, run_system};
use serde::Deserialize;

use super::model_cmds::{Backend, place_policy};
use super::{CliError, FaultArgs, signal};

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Built-in model (tiny, compact, paper) or a config TOML [default: compact].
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
    /// Cameras from an ALOHA-layout HDF5 episode instead of synthetic ones (needs the
    /// `hdf5` feature).
    #[arg(long, value_name = "FILE")]
    replay: Option<PathBuf>,
    /// Synthetic camera size, HEIGHTxWIDTH [default: 480x640].
    #[arg(long, value_name = "HxW")]
    camera_size: Option<String>,
    /// Expert rate, Hz (0: as fast as frames come) [default: 5].
    #[arg(long)]
    expert_hz: Option<f64>,
    /// Expert outputs older than this are masked (or waited for), ms [default: 500].
    #[arg(long)]
    max_staleness_ms: Option<f64>,
    /// What to do with a stale expert output: mask or wait.
    #[arg(long)]
    on_stale: Option<String>,
    /// Leave torque on when the run ends.
    #[arg(long)]
    keep_torque: bool,
    /// Drive real arms (`--bus serial:…` or `can:…`) without `--weights`, on the seeded
    /// random weights (refused otherwise).
    #[arg(long)]
    allow_untrained: bool,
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
    replay: Option<PathBuf>,
    camera_size: Option<String>,
    allow_untrained: Option<bool>,
    #[serde(default)]
    run: Option<SystemConfig>,
}

enum BusSpec {
    Sim,
    Serial(PathBuf),
    Can(String, u8),
}

fn parse_bus(s: &str) -> Result<BusSpec, CliError> {
    let bad = || {
        CliError::Argument(format!(
            "--bus {s:?}: expected sim, serial:PATH or can:IFACE[:BUS]"
        ))
    };
    if s == "sim" {
        return Ok(BusSpec::Sim);
    }
    if let Some(p) = s.strip_prefix("serial:") {
        return if p.is_empty() {
            Err(bad())
        } else {
            Ok(BusSpec::Serial(p.into()))
        };
    }
    if let Some(rest) = s.strip_prefix("can:") {
        let (iface, bus) = match rest.split_once(':') {
            Some((i, b)) => (i, b.parse::<u8>().map_err(|_| bad())?),
            None => (rest, 0),
        };
        return if iface.is_empty() {
            Err(bad())
        } else {
            Ok(BusSpec::Can(iface.into(), bus))
        };
    }
    Err(bad())
}

fn parse_size(s: &str) -> Result<(usize, usize), CliError> {
    let bad = || {
        CliError::Argument(format!(
            "camera size {s:?}: expected HEIGHTxWIDTH, e.g. 480x640"
        ))
    };
    let (h, w) = s.split_once('x').ok_or_else(bad)?;
    let (h, w) = (
        h.parse::<usize>().map_err(|_| bad())?,
        w.parse::<usize>().map_err(|_| bad())?,
    );
    if h < 8 || w < 8 || h > 4096 || w > 4096 {
        return Err(bad());
    }
    Ok((h, w))
}

fn arg_err(e: impl std::fmt::Display) -> CliError {
    CliError::Argument(e.to_string())
}

fn backend_of(s: &str) -> Result<Backend, CliError> {
    match s {
        "auto" => Ok(Backend::Auto),
        "cpu" => Ok(Backend::Cpu),
        "wgpu" => Ok(Backend::Wgpu),
        _ => Err(CliError::Argument(format!(
            "backend {s:?}: expected auto, cpu or wgpu"
        ))),
    }
}

pub fn run(args: RunArgs) -> Result<(), CliError> {
    let done = run_report(args)?;
    print!("{}", done.report.table());
    for line in &done.sim_summaries {
        println!("{line}");
    }
    if let Some(path) = done.report_path {
        write_report(&path, &done.report)?;
        println!("report: {}", path.display());
    }
    Ok(())
}

/// What a finished run hands back: the report, one summary line per simulated bus, and
/// where `--report` asked the JSON to go.
pub(super) struct FinishedRun {
    pub report: runtime::telemetry::RunReport,
    pub sim_summaries: Vec<String>,
    pub report_path: Option<PathBuf>,
}

/// The whole run (`midmoe run` and `midmoe bench --system`): everything but printing the
/// report and writing it.
pub(super) fn run_report(args: RunArgs) -> Result<FinishedRun, CliError> {
    let file: RunFile = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| CliError::Argument(format!("--config {}: {e}", p.display())))?;
            toml::from_str(&text)
                .map_err(|e| CliError::Argument(format!("--config {}: {e}", p.display())))?
        }
        None => RunFile::default(),
    };
    let mut sys = file.run.unwrap_or_default();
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
    let model = args
        .model
        .clone()
        .or(file.model)
        .unwrap_or_else(|| "compact".into());
    let weights = args.weights.clone().or(file.weights);
    let calibration_file = args.calibration.clone().or(file.calibration);
    let backend = match (args.backend, &file.backend) {
        (Some(b), _) => b,
        (None, Some(s)) => backend_of(s)?,
        (None, None) => Backend::Auto,
    };
    let report_path = args.report.clone().or(file.report);
    let replay = args.replay.clone().or(file.replay);
    let camera_size = match args.camera_size.as_ref().or(file.camera_size.as_ref()) {
        Some(s) => parse_size(s)?,
        None => (480, 640),
    };
    let buses: Vec<BusSpec> = match (&args.bus[..], file.bus) {
        ([], Some(b)) => b.iter().map(|s| parse_bus(s)).collect::<Result<_, _>>()?,
        ([], None) => vec![BusSpec::Sim, BusSpec::Sim],
        (b, _) => b.iter().map(|s| parse_bus(s)).collect::<Result<_, _>>()?,
    };
    // Seeded random weights would move real arms at random: refused before any device opens.
    let real_arms = buses.iter().any(|b| !matches!(b, BusSpec::Sim));
    if real_arms
        && weights.is_none()
        && !(args.allow_untrained || file.allow_untrained == Some(true))
    {
        return Err(CliError::UntrainedOnHardware);
    }
    let arm = match args.arm.as_ref().or(file.arm.as_ref()) {
        Some(p) => ArmDescription::from_path(p).map_err(CliError::Arm)?,
        None => ArmDescription::aloha_follower(),
    };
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

    let cfg = ModelConfig::load(&model).map_err(CliError::Model)?;
    let ws = match &weights {
        Some(path) => WeightSet::load(path).map_err(|e| CliError::Weights(e.to_string()))?,
        None => {
            let spec = policy_spec(&cfg).map_err(|e| CliError::Weights(e.to_string()))?;
            WeightSet::deterministic(&spec)
        }
    };
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
    let start = clock.now_ns();
    let mut cameras = open_cameras(replay.as_deref(), camera_size, sys.seed, start)?;
    let file = match &calibration_file {
        Some(path) => Some(CalibrationFile::load(path, &cfg.name).map_err(CliError::Calibration)?),
        None => None,
    };
    // int8 plans without a file: input ranges calibrated on frames from the same cameras
    // at start-up.
    let calibration = match file {
        Some(_) => Vec::new(),
        None => calibration_frames(&mut cameras, start)?,
    };
    let build = || {
        let policy = match &file {
            Some(file) => Policy::with_calibration_file(&cfg, &ws, file, sys.seed),
            None => {
                let views: Vec<Vec<Frame<'_>>> = calibration
                    .iter()
                    .map(|set| {
                        set.iter()
                            .map(|(data, h, w)| Frame {
                                data,
                                height: *h,
                                width: *w,
                            })
                            .collect()
                    })
                    .collect();
                Policy::new(&cfg, &ws, &views, sys.seed)
            }
        };
        policy.map_err(|e| match e {
            PolicyError::CalibrationFile(e) => CliError::Calibration(e),
            e => CliError::Weights(e.to_string()),
        })
    };
    let (policy, backend_name, why) = place_policy(backend, build)?;
    println!(
        "model {} ({} experts, {} cameras {}x{}), backend {backend_name} ({why}), {} arms, {} s at {} Hz, blend {:?}",
        cfg.name,
        cfg.experts.len(),
        cameras.len(),
        cameras[0].height(),
        cameras[0].width(),
        buses.len(),
        sys.duration_s,
        sys.rate_hz,
        sys.blend
    );

    let mut sims: Vec<PtySim> = Vec::new();
    let mut arms = Vec::new();
    for (i, spec) in buses.iter().enumerate() {
        let transport: Box<dyn Transport> = match spec {
            BusSpec::Sim => {
                let mut config = SimConfig::from_arm(&arm);
                config.return_delay = Some(0);
                config.faults = args.faults.rates()?;
                config.seed = args.faults.seed.wrapping_add(i as u64);
                let sim = serve_pty(config, None).map_err(CliError::Sim)?;
                // The simulator stands in for servos, which never wait for the host's CPU.
                if let Some(p) = sys.fifo_priority
                    && let Err(errno) = sim.set_realtime(p.saturating_sub(2).max(1))
                {
                    eprintln!(
                        "warning: simulated bus {i}: SCHED_FIFO not permitted (errno {errno}); under load its replies may time out"
                    );
                }
                let t = SerialTransport::open(sim.client_path(), arm.baud_rate())
                    .map_err(CliError::Transport)?;
                sims.push(sim);
                Box::new(t)
            }
            BusSpec::Serial(path) => {
                let t =
                    SerialTransport::open(path, arm.baud_rate()).map_err(CliError::Transport)?;
                if let Some(w) = t.latency_warning() {
                    eprintln!("warning: {w}");
                }
                Box::new(t)
            }
            BusSpec::Can(iface, bus) => open_can(iface, *bus, arm.baud_rate())?,
        };
        let config = DriverConfig {
            return_delay_us: 0,
            ..DriverConfig::default()
        };
        let driver = Driver::new(transport, config).map_err(CliError::Driver)?;
        let (bus, initial) = ArmBus::bring_up(
            driver,
            arm.clone(),
            SyncReadMode::Fast,
            sys.torque_off_at_exit,
        )
        .map_err(|e| CliError::Argument(format!("arm {i}: {e}")))?;
        let name = match (buses.len(), i) {
            (2, 0) => "left".to_owned(),
            (2, 1) => "right".to_owned(),
            _ => format!("arm{i}"),
        };
        arms.push(ReadyArm { name, bus, initial });
    }

    signal::install();
    let stop = Arc::new(AtomicBool::new(false));
    let watcher_stop = Arc::clone(&stop);
    let silence_after = args.silence_after;
    let controls: Vec<_> = sims.iter().map(|s| s.control().clone()).collect();
    let done = Arc::new(AtomicBool::new(false));
    let watcher_done = Arc::clone(&done);
    // Ctrl-C → the stop flag (the signal handler can only set an atomic); and the
    // simulated-bus silence of --silence-after.
    let watcher = std::thread::spawn(move || {
        let t0 = std::time::Instant::now();
        let mut silenced = false;
        while !watcher_done.load(Ordering::Relaxed) {
            if signal::stop_requested() {
                watcher_stop.store(true, Ordering::Release);
            }
            if let Some(s) = silence_after
                && !silenced
                && t0.elapsed().as_secs_f64() >= s
            {
                for c in &controls {
                    c.set_silent(true);
                }
                silenced = true;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
    });
    let labels = RunLabels {
        model: cfg.name.clone(),
        backend: backend_name.to_owned(),
    };
    let result = run_system(
        &sys,
        policy.into_parts(),
        cameras,
        arms,
        clock,
        stop,
        labels,
    );
    done.store(true, Ordering::Relaxed);
    let _ = watcher.join();
    let report = result.map_err(|e| CliError::Argument(format!("run: {e}")))?;
    let mut sim_summaries = Vec::with_capacity(sims.len());
    for sim in sims {
        let stats = sim.stop().map_err(|e| CliError::Sim(e.into()))?;
        sim_summaries.push(format!(
            "simulated bus: {} requests, {} replies, {} dropped, {} corrupted, {} late",
            stats.requests, stats.replies, stats.dropped, stats.corrupted, stats.late
        ));
    }
    Ok(FinishedRun {
        report,
        sim_summaries,
        report_path,
    })
}

/// Writes the report whole or not at all: a temporary file renamed over the target.
fn write_report(path: &Path, report: &runtime::telemetry::RunReport) -> Result<(), CliError> {
    let json = serde_json::to_string_pretty(report).map_err(arg_err)?;
    let tmp = path.with_extension("json.partial");
    std::fs::write(&tmp, json)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| CliError::Argument(format!("--report {}: {e}", path.display())))
}

type CalibrationSet = Vec<(Vec<u8>, usize, usize)>;

/// Four frame sets a quarter second apart from the run's own cameras.
fn calibration_frames(
    cameras: &mut [Box<dyn Camera>],
    start: u64,
) -> Result<Vec<CalibrationSet>, CliError> {
    (0..4u64)
        .map(|k| {
            cameras
                .iter_mut()
                .map(|c| {
                    let mut buf = vec![0; c.height() * c.width() * 3];
                    c.capture(start + k * 250_000_000, &mut buf)
                        .map_err(|e| CliError::Argument(format!("camera {}: {e}", c.name())))?;
                    Ok((buf, c.height(), c.width()))
                })
                .collect()
        })
        .collect()
}

fn open_cameras(
    replay: Option<&Path>,
    (h, w): (usize, usize),
    seed: u64,
    start: u64,
) -> Result<Vec<Box<dyn Camera>>, CliError> {
    match replay {
        None => Ok(aloha_synthetic_cameras(h, w, seed)
            .into_iter()
            .map(|c| Box::new(c) as Box<dyn Camera>)
            .collect()),
        Some(path) => open_replay(path, start),
    }
}

#[cfg(feature = "hdf5")]
fn open_replay(path: &Path, start: u64) -> Result<Vec<Box<dyn Camera>>, CliError> {
    use runtime::observe::replay::{Episode, ReplayCamera};
    let ep = Arc::new(
        Episode::open(path)
            .map_err(|e| CliError::Argument(format!("--replay {}: {e}", path.display())))?,
    );
    Ok(ReplayCamera::all(&ep, start)
        .into_iter()
        .map(|c| Box::new(c) as Box<dyn Camera>)
        .collect())
}

#[cfg(not(feature = "hdf5"))]
fn open_replay(path: &Path, _start: u64) -> Result<Vec<Box<dyn Camera>>, CliError> {
    Err(CliError::Argument(format!(
        "--replay {}: this midmoe was built without HDF5 support (build with --features hdf5; needs libhdf5-dev)",
        path.display()
    )))
}

#[cfg(feature = "socketcan")]
fn open_can(iface: &str, bus: u8, baud: u32) -> Result<Box<dyn Transport>, CliError> {
    use firmware_bridge::can::BusId;
    use firmware_bridge::transport::socketcan::CanBridgeTransport;
    Ok(Box::new(
        CanBridgeTransport::open(iface, BusId::new(bus), baud).map_err(CliError::Transport)?,
    ))
}

#[cfg(not(feature = "socketcan"))]
fn open_can(iface: &str, _bus: u8, _baud: u32) -> Result<Box<dyn Transport>, CliError> {
    Err(CliError::Argument(format!(
        "--bus can:{iface}: this midmoe was built without SocketCAN support (build with --features socketcan)"
    )))
}
