//! Subcommands and their arguments.

mod bus_cycle;
mod dataset;
mod demos;
mod eval;
mod kernel_choice;
mod model_cmds;
mod output;
mod rig;
mod run;
mod scan;
mod schedule;
mod servo_sim;
mod world;

use std::path::PathBuf;

use clap::{Args, Subcommand, ValueEnum};
use firmware_bridge::arm::{ArmDescription, ArmError};
use firmware_bridge::driver::{DriverError, SyncReadMode};
use firmware_bridge::sim::{FaultRates, SimError};
use firmware_bridge::transport::TransportError;

/// midmoe: Mid-Level MoE robot policy runtime for ALOHA-style arms.
#[derive(Debug, clap::Parser)]
#[command(version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The main job: the whole policy (cameras, experts, policy, control loop, safety) driving
    /// two arms — simulated on pseudo-terminals by default — at 50 Hz; prints the report.
    Run(Box<run::RunArgs>),
    /// The bus layer alone: sync-write + state-read cycles against the simulated arm (or a
    /// real bus with --port), printing cycle statistics.
    BusCycle(bus_cycle::BusCycleArgs),
    /// Serve a simulated servo bus on a pseudo-terminal, for any Dynamixel client.
    ServoSim(servo_sim::ServoSimArgs),
    /// The simulated ALOHA world (MuJoCo, gym-aloha's scenes): two servo buses on
    /// pseudo-terminals and four rendered cameras on a socket; episodes judged by the task.
    World(world::WorldArgs),
    /// Scripted demonstrations in the world, recorded as ALOHA HDF5 episodes with what
    /// relabelling needs (camera models, object poses and boxes, contacts; needs --features
    /// hdf5).
    Demos(demos::DemosArgs),
    /// Ping every servo on a bus and list what answers.
    Scan(scan::ScanArgs),
    /// The rig description (arms, joints, servos, bases, cameras, control rate, step bound,
    /// episode limits) as this binary reads it, as JSON.
    Rig(rig::RigArgs),
    /// The DDIM timesteps and alphas_cumprod the runtime will use.
    Schedule(schedule::ScheduleArgs),
    /// Parameters per module, FLOPs per inference and arena bytes of a model.
    Inspect(model_cmds::InspectArgs),
    /// Run one module (an expert, the observation, a denoise step, the policy) on .npy inputs.
    Forward(model_cmds::ForwardArgs),
    /// Per-module latency of a model on a backend.
    Bench(model_cmds::BenchArgs),
    /// Calibrate the int8 experts on sample frames and measure them against f32.
    Quantize(model_cmds::QuantizeArgs),
    /// Stage-1 labels from recorded episodes: trajectory traces (2D, pose-aware,
    /// depth-aware) of both arms in every camera, as .npy (needs --features hdf5).
    Relabel(dataset::RelabelArgs),
    /// Self-consistency weights and per-expert adherence for every frame of a dataset of
    /// HDF5 episodes, as .npy + summary.json + a histogram (needs --features hdf5).
    Weights(dataset::WeightsArgs),
    /// The seed's sensitivity table: SS per expert and RI(σ) for one or more models, from
    /// seeded episodes in the simulated world (--world TASK: P = success rate), closed loop
    /// on the simulated bus, or offline over recorded episodes (--dataset).
    Eval(Box<eval::EvalArgs>),
}

/// Which backend runs the models (`--backend`, and `backend` in `run --config`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Backend {
    /// wgpu on a real GPU (discrete or integrated), the CPU otherwise.
    Auto,
    // No doc comment: clap would print it in every --help (pinned by tests/cli_surface.rs).
    Cpu,
    /// wgpu on any adapter, CPU adapters (lavapipe) included.
    Wgpu,
}

impl Backend {
    /// The kernels' backend preference.
    pub(crate) fn pref(self) -> kernels::gpu::BackendPref {
        match self {
            Backend::Auto => kernels::gpu::BackendPref::Auto,
            Backend::Cpu => kernels::gpu::BackendPref::Cpu,
            Backend::Wgpu => kernels::gpu::BackendPref::Wgpu,
        }
    }

    /// The backend a word names, as `--backend` parses it.
    pub(crate) fn from_word(s: &str) -> Result<Self, CliError> {
        <Self as ValueEnum>::from_str(s, false)
            .map_err(|_| CliError::Argument(format!("backend {s:?}: expected auto, cpu or wgpu")))
    }
}

/// Which arm layout, shared by the subcommands.
#[derive(Debug, Clone, Args)]
struct ArmArgs {
    /// Arm description TOML (default: the built-in ALOHA follower, ViperX-300 6DOF).
    #[arg(long, value_name = "FILE")]
    arm: Option<PathBuf>,
}

impl ArmArgs {
    fn load(&self) -> Result<ArmDescription, CliError> {
        match &self.arm {
            Some(path) => ArmDescription::from_path(path).map_err(CliError::Arm),
            None => Ok(ArmDescription::aloha_follower()),
        }
    }

    /// `--arm FILE`, else the arm `rig` describes.
    fn load_on(&self, rig: &midmoe_rig::Rig) -> Result<ArmDescription, CliError> {
        match &self.arm {
            Some(path) => ArmDescription::from_path(path).map_err(CliError::Arm),
            None => Ok(ArmDescription::from_rig(rig)?),
        }
    }
}

/// When a `--duration-s` that long from now ends (`None`: never); refused unless ≥ 0 and
/// within what the clock can count.
fn deadline_after(duration_s: Option<f64>) -> Result<Option<std::time::Instant>, CliError> {
    match duration_s {
        Some(s) if s.is_finite() && s >= 0.0 => std::time::Duration::try_from_secs_f64(s)
            .ok()
            .and_then(|d| std::time::Instant::now().checked_add(d))
            .map(Some)
            .ok_or_else(|| {
                CliError::Argument(format!(
                    "--duration-s {s}: too long for the clock (leave it out to run until Ctrl-C)"
                ))
            }),
        Some(s) => Err(CliError::Argument(format!(
            "--duration-s must be ≥ 0, got {s}"
        ))),
        None => Ok(None),
    }
}

/// The longest `--late-by-ms` a simulated late reply may take: later than any read timeout
/// it is a lost reply, which `--drop-rate` injects.
const MAX_LATE_BY_MS: f64 = 60_000.0;

/// Fault injection for the simulator.
#[derive(Debug, Clone, Args)]
struct FaultArgs {
    #[command(flatten)]
    rates: FaultRateArgs,
    /// Seed of the fault injector (same seed and requests, same faults).
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

impl FaultArgs {
    fn rates(&self) -> Result<FaultRates, CliError> {
        self.rates.rates()
    }
}

/// The simulator's wire fault rates.
#[derive(Debug, Clone, Args)]
struct FaultRateArgs {
    /// Probability that a reply is dropped.
    #[arg(long, default_value_t = 0.0)]
    drop_rate: f64,
    /// Probability that a reply has a corrupted byte.
    #[arg(long, default_value_t = 0.0)]
    corrupt_rate: f64,
    /// Probability that a reply arrives late.
    #[arg(long, default_value_t = 0.0)]
    late_rate: f64,
    /// How late a late reply is, ms.
    #[arg(long, default_value_t = 20.0)]
    late_by_ms: f64,
}

impl FaultRateArgs {
    fn rates(&self) -> Result<FaultRates, CliError> {
        if !(self.late_by_ms.is_finite() && (0.0..=MAX_LATE_BY_MS).contains(&self.late_by_ms)) {
            return Err(CliError::Argument(format!(
                "--late-by-ms must be within 0–{MAX_LATE_BY_MS} (a later reply is a lost one: --drop-rate), got {}",
                self.late_by_ms
            )));
        }
        let rates = FaultRates {
            drop: self.drop_rate,
            corrupt: self.corrupt_rate,
            late: self.late_rate,
            late_by: std::time::Duration::from_secs_f64(self.late_by_ms * 1e-3),
        };
        rates
            .validate()
            .map_err(|e| CliError::Argument(e.to_string()))?;
        Ok(rates)
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ReadMode {
    /// Fast Sync Read: one reply packet for all servos.
    Fast,
    /// Sync Read: one reply per servo.
    Plain,
}

impl From<ReadMode> for SyncReadMode {
    fn from(m: ReadMode) -> Self {
        match m {
            ReadMode::Fast => SyncReadMode::Fast,
            ReadMode::Plain => SyncReadMode::Plain,
        }
    }
}

/// Return delay in µs → the servo's register units (2 µs), refusing what it cannot hold.
fn return_delay_units(us: u32) -> Result<u8, CliError> {
    if !us.is_multiple_of(2) || us > 508 {
        return Err(CliError::Argument(format!(
            "--return-delay-us must be an even number of µs from 0 to 508, got {us}"
        )));
    }
    Ok((us / 2) as u8)
}

/// Everything a subcommand can fail with. Each variant says what failed; its cause is the
/// error's `source()`, which `main` prints as `caused by:` lines.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// A bad argument or option; the text names it.
    #[error("{0}")]
    Argument(String),
    /// The arm description.
    #[error("arm description")]
    Arm(#[from] ArmError),
    #[error("rig description")]
    Rig(#[from] midmoe_rig::RigError),
    /// The simulated servo bus.
    #[error("simulator")]
    Sim(#[from] SimError),
    /// The simulated world.
    #[error("world")]
    World(#[from] midmoe_world::WorldError),
    /// A bus device.
    #[error("bus")]
    Transport(#[from] TransportError),
    /// The servo driver.
    #[error("driver")]
    Driver(#[from] DriverError),
    /// A checkpoint.
    #[error("weights")]
    Weights(#[from] models::weights::WeightError),
    /// The model's parameter list.
    #[error("model parameters")]
    Spec(#[from] models::transformer::BuildError),
    /// The model's config.
    #[error("model")]
    Model(#[from] models::config::ConfigError),
    /// A model with its checkpoint.
    #[error("checkpoint")]
    Checkpoint(#[from] models::checkpoint::CheckpointError),
    /// Building or running the policy.
    #[error("policy")]
    Policy(#[from] models::policy::PolicyError),
    /// `midmoe bus-cycle`.
    #[error("bus cycle")]
    BusCycle(#[from] runtime::bus_cycle::BusCycleError),
    /// `midmoe eval`.
    #[error("eval")]
    Eval(#[from] midmoe_eval::EvalError),
    /// A kernel tuning file.
    #[error(transparent)]
    Tuning(#[from] models::tuning::TuningFileError),
    /// An int8 calibration file.
    #[error("calibration file")]
    Calibration(#[from] models::calibration::CalibrationFileError),
    /// `midmoe relabel` / `midmoe weights`.
    #[error(transparent)]
    Dataset(#[from] midmoe_dataset::DatasetError),
    /// Placing the policy on its backend.
    #[error("policy")]
    Placement(#[from] models::policy::placement::PlacementError<models::policy::PolicyError>),
    /// A run of the whole system.
    #[error(transparent)]
    Launch(#[from] runtime::launch::LaunchError),
    /// Starting or running a session of the whole system.
    #[error(transparent)]
    Session(#[from] runtime::session::SessionError),
    /// A `--bus` spec.
    #[error("--bus")]
    Bus(#[source] runtime::launch::arms::BadBusSpec),
    /// A named module of the model.
    #[error(transparent)]
    Module(#[from] models::modules::ModulePlanError),
    /// Measuring an int8 expert.
    #[error("int8 expert")]
    Int8(#[from] models::quant::Int8MeasureError),
    /// Opening the wgpu device.
    #[error("wgpu")]
    Gpu(#[from] kernels::gpu::GpuError),
    /// `midmoe bench`.
    #[error("bench")]
    Bench(#[from] models::bench::BenchError),
    /// Writing an output file.
    #[error("{flag} {}", path.display())]
    Write {
        /// The flag that named the file.
        flag: &'static str,
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: output::WriteError,
    },
}

/// A built-in model or config TOML (`None`: the checkpoint's own, else the default), with
/// the checkpoint at `weights` or, without one, the deterministic seeded weights; a
/// checkpoint trained for another model is refused.
fn load_model(
    model: Option<&str>,
    weights: Option<&std::path::Path>,
) -> Result<models::checkpoint::Loaded, CliError> {
    let loaded = models::checkpoint::load(model, weights)?;
    if let Some(line) = loaded.provenance.summary() {
        eprintln!("{line}");
    }
    Ok(loaded)
}

pub fn dispatch(cli: Cli) -> Result<(), CliError> {
    // A misspelt tier would otherwise cap every kernel to portable in silence.
    kernels::cpu::isa::IsaCap::from_env().map_err(|e| CliError::Argument(e.to_string()))?;
    match cli.command {
        Command::Run(args) => run::run(*args),
        Command::BusCycle(args) => bus_cycle::run(args),
        Command::ServoSim(args) => servo_sim::run(args),
        Command::World(args) => world::run(args),
        Command::Demos(args) => demos::run(args),
        Command::Scan(args) => scan::run(args),
        Command::Rig(args) => rig::run(args),
        Command::Schedule(args) => schedule::run(args),
        Command::Inspect(args) => model_cmds::inspect(args),
        Command::Forward(args) => model_cmds::forward(args),
        Command::Bench(args) => model_cmds::bench(args),
        Command::Quantize(args) => model_cmds::quantize(args),
        Command::Relabel(args) => dataset::relabel(args),
        Command::Weights(args) => dataset::weights(args),
        Command::Eval(args) => eval::run(*args),
    }
}
