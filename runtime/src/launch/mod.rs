//! The system launcher: what `midmoe run`, `midmoe bench --system` and the closed-loop
//! `midmoe eval` share. Given the merged configuration ([`LaunchConfig`]), a placed policy
//! and the cameras, [`launch`] refuses untrained weights on hardware, brings up one arm per
//! bus spec ([`arms`]), watches for Ctrl-C and the injected bus silence, runs the threads
//! ([`crate::system`]) and hands back the report, the record and the simulators' figures.

pub mod arms;
pub mod policy;
pub mod signal;
pub mod warmup;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread;
use std::time::{Duration, Instant};

use firmware_bridge::arm::ArmDescription;
use firmware_bridge::driver::DriverError;
use firmware_bridge::sim::{SimControl, SimError, SimStats};
use firmware_bridge::transport::TransportError;
use models::policy::placement::PlacementError;
use models::policy::{PolicyError, PolicyParts};

use crate::clock::Clock;
use crate::observe::Camera;
use crate::system::bus::BusSetupError;
use crate::system::record::Recording;
use crate::system::{RunLabels, SystemConfig, SystemError, run_system_recorded};
use crate::telemetry::RunReport;
pub use arms::{BusSpec, SimOptions};

/// Where the policy's weights came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WeightsOrigin {
    /// A checkpoint file.
    Checkpoint(std::path::PathBuf),
    /// Deterministic seeded weights: untrained, never for real hardware (unless allowed).
    Seeded,
    /// A checkpoint whose policy was not trained (it says so: stage 1's export), treated
    /// as [`Seeded`](Self::Seeded).
    Untrained(std::path::PathBuf),
}

impl WeightsOrigin {
    /// Seeded weights or an untrained checkpoint.
    pub fn is_untrained(&self) -> bool {
        !matches!(self, Self::Checkpoint(_))
    }
}

/// Everything about a run that is not the policy or the cameras.
#[derive(Debug, Clone)]
pub struct LaunchConfig {
    /// The run-time options (rate, duration, blend, safety, staleness, faults, rt).
    pub system: SystemConfig,
    /// One per arm, left then right.
    pub buses: Vec<BusSpec>,
    /// Every arm's description.
    pub arm: ArmDescription,
    /// The simulated buses' faults and seed.
    pub sim: SimOptions,
    /// Fault injection: the simulated buses go silent this many seconds after the start.
    pub silence_after_s: Option<f64>,
    /// Seeded weights may drive hardware buses (`--allow-untrained`).
    pub allow_untrained: bool,
    /// Record every tick's measured joints and every expert output.
    pub record: bool,
    /// Ends the run early when set (the world's episode is over): the run's stop flag,
    /// shared with whoever sets it. `None`: the run ends at its duration or on Ctrl-C.
    pub stop: Option<Arc<AtomicBool>>,
}

impl LaunchConfig {
    /// Refuses seeded weights on a serial or CAN bus unless allowed — before any device
    /// is opened. Simulated buses take any weights.
    pub fn check_weights(&self, weights: &WeightsOrigin) -> Result<(), LaunchError> {
        if weights.is_untrained()
            && !self.allow_untrained
            && let Some(bus) = self.buses.iter().find(|b| b.is_hardware())
        {
            return Err(LaunchError::Untrained(bus.clone()));
        }
        Ok(())
    }
}

/// A policy on its backend, with the names the report carries.
pub struct PlacedPolicy {
    /// The plans and state the threads take.
    pub parts: PolicyParts,
    /// The model's and the backend's names.
    pub labels: RunLabels,
    /// Where the weights came from.
    pub weights: WeightsOrigin,
}

/// What a finished run hands back.
pub struct FinishedRun {
    /// The run report.
    pub report: RunReport,
    /// With [`LaunchConfig::record`]: every tick's joints and every expert output.
    pub recording: Option<Recording>,
    /// Each simulated bus's request and fault counts, in bus order.
    pub sims: Vec<SimStats>,
    /// Ctrl-C (or SIGTERM) ended the run before its duration.
    pub interrupted: bool,
}

/// Why a run could not start or finish.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// Seeded weights on a hardware bus without `--allow-untrained`.
    #[error(
        "refusing to drive real arms (a {} bus) without trained weights: the policy would run on seeded random weights (or a checkpoint that says its policy is untrained) and move the arms at random; give --weights FILE of a trained policy, or --allow-untrained (allow_untrained = true in --config) to run it anyway",
        .0.kind()
    )]
    Untrained(BusSpec),
    /// A `world:` bus that is not a pseudo-terminal.
    #[error("--bus world:{}: not a pseudo-terminal (a world bus is one of the ptys `midmoe world` prints); a real device is `serial:`", .0.display())]
    NotAWorldBus(std::path::PathBuf),
    /// A simulated bus could not be served.
    #[error("simulated bus")]
    Sim(#[source] SimError),
    /// A simulated bus failed while it stopped.
    #[error("simulated bus")]
    SimServer(#[source] firmware_bridge::sim::ServerError),
    /// A bus device could not be opened.
    #[error("bus {bus}")]
    Transport {
        /// The device or interface.
        bus: String,
        /// Why.
        #[source]
        source: TransportError,
    },
    /// The driver refused its configuration.
    #[error("arm {arm}: driver")]
    Driver {
        /// Which arm.
        arm: String,
        /// Why.
        #[source]
        source: DriverError,
    },
    /// An arm did not come up (after the retries a lost reply gets).
    #[error("arm {arm}")]
    BringUp {
        /// Which arm.
        arm: String,
        /// The last attempt's error.
        #[source]
        source: BusSetupError,
    },
    /// This build cannot open such a bus.
    #[error("{0}")]
    Unsupported(String),
    /// A camera failed while frames for the int8 calibration were taken.
    #[error("camera {camera}")]
    Camera {
        /// Which camera.
        camera: String,
        /// Why.
        #[source]
        source: crate::observe::CameraError,
    },
    /// The policy or an expert failed in the warm-up rehearsal.
    #[error("warm-up rehearsal")]
    Warmup(#[source] PolicyError),
    /// The policy could not be built or placed.
    #[error("policy")]
    Policy(#[source] PlacementError<PolicyError>),
    /// The system could not run.
    #[error("run")]
    System(#[from] SystemError),
}

/// Brings up the arms, runs the system with the watcher beside it, stops the simulators.
pub fn launch(
    cfg: &LaunchConfig,
    policy: PlacedPolicy,
    cameras: Vec<Box<dyn Camera>>,
    clock: Arc<dyn Clock>,
) -> Result<FinishedRun, LaunchError> {
    cfg.check_weights(&policy.weights)?;
    cfg.system.validate()?;
    // Everything the run would refuse, refused before any arm is torqued.
    let names: Vec<String> = (0..cfg.buses.len())
        .map(|i| arms::arm_name(i, cfg.buses.len()))
        .collect();
    let described: Vec<(&str, &ArmDescription)> =
        names.iter().map(|n| (n.as_str(), &cfg.arm)).collect();
    crate::system::preflight(&cfg.system, &policy.parts.cfg, &cameras, &described)?;
    let sys = &cfg.system;
    signal::install();
    let stop = cfg.stop.clone().unwrap_or_default();
    // Started before any arm is brought up: a watcher that cannot start leaves no arm on.
    let watcher = Watcher::start(Arc::clone(&stop), cfg.silence_after_s)?;
    let arms = arms::bring_up_arms(
        &cfg.buses,
        &cfg.arm,
        &cfg.sim,
        sys.torque_off_at_exit,
        sys.fifo_priority,
    )?;
    watcher.silence_from_now(arms.sims.iter().map(|s| s.control().clone()).collect());
    let result = run_system_recorded(
        sys,
        policy.parts,
        cameras,
        arms.ready,
        clock,
        stop,
        policy.labels,
        cfg.record,
    );
    let interrupted = watcher.finish();
    let mut sims = Vec::with_capacity(arms.sims.len());
    for sim in arms.sims {
        sims.push(sim.stop().map_err(LaunchError::SimServer)?);
    }
    let (report, recording) = result?;
    Ok(FinishedRun {
        report,
        recording,
        sims,
        interrupted,
    })
}

/// Turns Ctrl-C into the run's stop flag (a signal handler can only set an atomic) and
/// silences the simulated buses `--silence-after` seconds after they are handed over.
struct Watcher {
    done: Arc<AtomicBool>,
    sims: Arc<OnceLock<(Instant, Vec<SimControl>)>>,
    handle: Option<thread::JoinHandle<bool>>,
}

/// How often the watcher looks.
const WATCH_PERIOD: Duration = Duration::from_millis(5);

impl Watcher {
    fn start(stop: Arc<AtomicBool>, silence_after_s: Option<f64>) -> Result<Self, SystemError> {
        let done = Arc::new(AtomicBool::new(false));
        let sims: Arc<OnceLock<(Instant, Vec<SimControl>)>> = Arc::new(OnceLock::new());
        let (watching, buses) = (Arc::clone(&done), Arc::clone(&sims));
        let handle = thread::Builder::new()
            .name("stop-watcher".into())
            .spawn(move || {
                let mut silenced = false;
                let mut interrupted = false;
                while !watching.load(Ordering::Acquire) {
                    if signal::stop_requested() {
                        interrupted = true;
                        stop.store(true, Ordering::Release);
                    }
                    if let (Some(s), Some((t0, controls))) = (silence_after_s, buses.get())
                        && !silenced
                        && t0.elapsed().as_secs_f64() >= s
                    {
                        controls.iter().for_each(|c| c.set_silent(true));
                        silenced = true;
                    }
                    thread::sleep(WATCH_PERIOD);
                }
                interrupted || signal::stop_requested()
            })
            .map_err(|source| SystemError::Spawn {
                thread: "stop-watcher".into(),
                source,
            })?;
        Ok(Self {
            done,
            sims,
            handle: Some(handle),
        })
    }

    /// Hands over the simulated buses; `--silence-after` counts from now.
    fn silence_from_now(&self, controls: Vec<SimControl>) {
        let _ = self.sims.set((Instant::now(), controls));
    }

    /// Stops the watcher; whether a signal asked the run to stop.
    fn finish(mut self) -> bool {
        self.done.store(true, Ordering::Release);
        self.handle
            .take()
            .is_some_and(|h| h.join().unwrap_or(false))
    }
}

impl Drop for Watcher {
    fn drop(&mut self) {
        // An early return (an arm that did not come up) still ends the thread.
        self.done.store(true, Ordering::Release);
    }
}
