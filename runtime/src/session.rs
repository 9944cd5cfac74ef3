//! A run, declared once: [`RunSpec`] (where the arms and cameras are, the clock, the policy
//! and its int8 ranges, the kernel policy, the run-time options) → [`Session::start`]
//! (everything up to the first tick: the world, the clock, the cameras, the kernel choices,
//! the policy on its backend, the warm-up rehearsal) → [`Session::run`] (the arms brought
//! up, the threads run, the world stopped) → [`SessionEnd`].
//!
//! `midmoe run`, `midmoe bench --system` and both closed-loop evaluations call this and
//! nothing below it, so a rule about a run lives here once: a lockstep world puts every
//! thread on its clock, takes the emulated latencies, runs the experts on their own threads
//! (the warm-up's choice is a wall-clock measurement) and fixes the kernels (unless the
//! spec names a selection or a tuning file); a real-time run measures both.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use firmware_bridge::arm::ArmDescription;
use kernels::gpu::BackendPref;
use midmoe_world::server::{World, WorldConfig, WorldSummary};
use models::calibration::CalibrationFile;
use models::config::ModelConfig;
use models::tuning::{KernelPolicy, KernelSession, Selection, TuningFileError};
use models::weights::WeightSet;

use crate::clock::{Clock, MonotonicClock};
use crate::launch::policy::{Calibration, build_policy};
use crate::launch::warmup::rehearse;
use crate::launch::{
    BusSpec, FinishedRun, LaunchConfig, LaunchError, PlacedPolicy, SimOptions, WeightsOrigin,
    launch,
};
use crate::lockstep::LockstepClock;
use crate::observe::synthetic::aloha_synthetic_cameras;
use crate::observe::world::{WorldCameraError, lockstep_clock, world_cameras};
use crate::observe::{Camera, CameraError, CameraSource};
use crate::system::SystemConfig;
use crate::system::policy_thread::ExpertSchedule;

/// Where the arms and the cameras of a run are.
#[derive(Debug, Clone)]
pub enum Rig {
    /// A simulated world started in this process (its two buses and four cameras), stopped
    /// when the run ends; its clock mode is the run's.
    World(Box<WorldConfig>),
    /// Buses and cameras named one by one; a lockstep `midmoe world` behind a `world:`
    /// camera source is joined on its clock.
    Devices {
        /// One per arm, left then right.
        buses: Vec<BusSpec>,
        /// Where the frames come from.
        cameras: CameraSource,
        /// Synthetic cameras' frame size (height, width).
        camera_size: (usize, usize),
    },
}

/// The policy a run drives the arms with (the weights are read while the session starts,
/// never kept).
pub struct PolicySource<'w> {
    /// The model.
    pub cfg: ModelConfig,
    /// Its weights.
    pub weights: &'w WeightSet,
    /// Where they came from (seeded weights never drive hardware unless allowed).
    pub origin: WeightsOrigin,
}

/// Everything a run is, declared once.
pub struct RunSpec<'w> {
    /// Where the arms and cameras are.
    pub rig: Rig,
    /// The robot description the run is on (a rig file: `aloha-sim`, `aloha-bench` or a
    /// path); an in-process world simulates this rig (its cameras and time limits).
    pub robot: midmoe_rig::Rig,
    /// Every arm's description.
    pub arm: ArmDescription,
    /// The run-time options (rate, duration, blend, safety, staleness, faults, rt).
    pub system: SystemConfig,
    /// The policy.
    pub policy: PolicySource<'w>,
    /// int8 input ranges from a file (`None`: calibrated at start-up on the run's own
    /// cameras).
    pub calibration: Option<CalibrationFile>,
    /// Which backend the experts and the policy run on.
    pub backend: BackendPref,
    /// How the CPU convolutions pick their form (no selection: fixed in lockstep, measured
    /// otherwise).
    pub kernels: KernelPolicy,
    /// The simulated buses' faults and seed.
    pub sim: SimOptions,
    /// Fault injection: the simulated buses go silent this many seconds after the start.
    pub silence_after_s: Option<f64>,
    /// Seeded weights may drive hardware buses.
    pub allow_untrained: bool,
    /// Record every tick's measured joints, every expert output and every chunk.
    pub record: bool,
}

impl<'w> RunSpec<'w> {
    /// A spec with the defaults of everything but where the run happens and what drives
    /// it: the `aloha-sim` rig, the built-in ALOHA follower arm, [`SystemConfig::default`],
    /// the CPU, kernels by the run's clock, int8 ranges calibrated at start-up, nothing
    /// recorded.
    pub fn new(rig: Rig, policy: PolicySource<'w>) -> Self {
        Self {
            rig,
            robot: midmoe_rig::Rig::aloha_sim().clone(),
            arm: ArmDescription::aloha_follower(),
            system: SystemConfig::default(),
            policy,
            calibration: None,
            backend: BackendPref::Cpu,
            kernels: KernelPolicy::default(),
            sim: SimOptions::default(),
            silence_after_s: None,
            allow_untrained: false,
            record: false,
        }
    }
}

/// Why a run could not start or finish.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The world could not start or stop.
    #[error("world")]
    World(#[source] midmoe_world::WorldError),
    /// The world's camera socket could not be joined.
    #[error("cameras")]
    WorldCameras(#[source] WorldCameraError),
    /// A replay source in a build without HDF5 support, or an unreadable episode.
    #[error("--camera replay:{path}: {why}")]
    Replay {
        /// The episode file.
        path: PathBuf,
        /// Why.
        why: String,
    },
    /// A camera failed.
    #[error("camera")]
    Camera(#[source] CameraError),
    /// The tuning file could not be read or written.
    #[error("kernel choices")]
    Kernels(#[source] TuningFileError),
    /// The run could not be launched or failed.
    #[error(transparent)]
    Launch(#[from] LaunchError),
}

/// A run brought up to its first tick: world started, clock chosen, cameras open, policy
/// built and placed, schedule chosen. Nothing is torqued yet.
pub struct Session {
    launch: LaunchConfig,
    placed: PlacedPolicy,
    cameras: Vec<Box<dyn Camera>>,
    clock: Arc<dyn Clock>,
    lockstep: bool,
    world: Option<World>,
    placement: String,
    notes: Vec<String>,
}

/// What a finished session hands back.
pub struct SessionEnd {
    /// The run: report, record, simulators' figures, whether a signal ended it.
    pub run: FinishedRun,
    /// The in-process world's summary (its episodes, timing).
    pub world: Option<WorldSummary>,
}

impl Session {
    /// Everything before the arms come up, in order: refuse untrained weights on hardware
    /// and a configuration that cannot run (before any device is opened), start the world,
    /// join its clock, open the cameras, begin the kernel choices, build and place the
    /// policy, rehearse it (real time only).
    pub fn start(spec: RunSpec<'_>) -> Result<Self, SessionError> {
        let RunSpec {
            rig,
            robot,
            arm,
            mut system,
            policy,
            calibration,
            backend,
            kernels,
            sim,
            silence_after_s,
            allow_untrained,
            record,
        } = spec;
        let mut notes = vec![robot.describe()];
        let (world_cfg, devices) = match rig {
            Rig::World(mut cfg) => {
                // The world simulates the run's rig.
                cfg.rig = robot;
                (Some(cfg), None)
            }
            Rig::Devices {
                buses,
                cameras,
                camera_size,
            } => (None, Some((buses, cameras, camera_size))),
        };
        // Before any device is opened: the named buses against the weights, the options.
        let mut launch_cfg = LaunchConfig {
            system: system.clone(),
            buses: devices.as_ref().map(|d| d.0.clone()).unwrap_or_default(),
            arm,
            sim,
            silence_after_s,
            allow_untrained,
            record,
            stop: None,
        };
        launch_cfg.check_weights(&policy.origin)?;
        system.validate().map_err(LaunchError::from)?;

        let world = match world_cfg {
            Some(cfg) => {
                let world = World::start(*cfg).map_err(SessionError::World)?;
                notes.push(world_line(&world));
                Some(world)
            }
            None => None,
        };
        let (camera, camera_size) = match (&world, devices) {
            (Some(w), _) => {
                launch_cfg.buses = w
                    .bus_paths()
                    .iter()
                    .map(|p| BusSpec::World(p.clone()))
                    .collect();
                // A world's run ends with its episode.
                launch_cfg.stop = Some(w.finished_flag());
                let hello = w.hello();
                (
                    CameraSource::World(w.socket().to_owned()),
                    (hello.height, hello.width),
                )
            }
            (None, Some((_, cameras, size))) => (cameras, size),
            (None, None) => unreachable!("a rig is a world or devices"),
        };

        // A lockstep world sets the run's clock: every thread on it, the world stepped at
        // each advance.
        let lockstep = match &camera {
            CameraSource::World(socket) => {
                lockstep_clock(socket).map_err(SessionError::WorldCameras)?
            }
            _ => None,
        };
        if lockstep.is_some() {
            system.emulated_latency.get_or_insert_with(Default::default);
            // The warm-up's choice is a wall-clock measurement: not in a run that must repeat.
            if system.expert_schedule == ExpertSchedule::Auto {
                system.expert_schedule = ExpertSchedule::Threads;
            }
        }
        let clock: Arc<dyn Clock> = match &lockstep {
            Some(c) => Arc::new(LockstepClock::clone(c)),
            None => Arc::new(MonotonicClock),
        };
        let start = clock.now_ns();
        let mut cameras = open_cameras(&camera, camera_size, system.seed, start)?;
        // int8 plans without a file: input ranges calibrated on frames from the same
        // cameras at start-up.
        let int8_ranges = match &calibration {
            Some(file) => Calibration::File(file),
            None => Calibration::Cameras { start_ns: start },
        };
        let PolicySource {
            cfg,
            weights,
            origin,
        } = policy;
        // Kernels timed on this CPU change numbers: not in a run that must repeat.
        let default_selection = if lockstep.is_some() {
            Selection::Fixed
        } else {
            Selection::Measure
        };
        let kernel_session = kernels
            .begin(&format!("{cfg:?}"), default_selection)
            .map_err(SessionError::Kernels)?;
        let (built, placement) = build_policy(
            &cfg,
            weights,
            int8_ranges,
            &mut cameras,
            system.seed,
            backend,
            kernel_session.tuning(),
        )?;
        notes.push(format!(
            "model {} ({} experts, {} cameras {}x{}), backend {placement}, {} arms, {} s at {} Hz, blend {:?}",
            cfg.name,
            cfg.experts.len(),
            cameras.len(),
            cameras[0].height(),
            cameras[0].width(),
            launch_cfg.buses.len(),
            system.duration_s,
            system.rate_hz,
            system.blend
        ));
        notes.push(kernel_line(&kernel_session)?);
        if origin.is_untrained() {
            notes.push(
                "warning: untrained weights (seeded, or a checkpoint whose policy was not trained): the arms move at random; --weights CHECKPOINT runs a trained policy"
                    .to_owned(),
            );
        }
        let mut placed = PlacedPolicy::new(built, &placement, origin);
        if lockstep.is_some() {
            let lat = system.emulated_latency.unwrap_or_default();
            notes.push(format!(
                "lockstep: experts on {:?}, emulated latency camera {} ms, expert {} ms, policy {} ms",
                system.expert_schedule, lat.camera_ms, lat.expert_ms, lat.policy_ms
            ));
        } else {
            let warm = rehearse(&mut placed.parts, &mut cameras, &system, clock.now_ns())?;
            notes.extend(warm.describe());
            system.expert_schedule = warm.chosen;
        }
        launch_cfg.system = system;
        Ok(Self {
            launch: launch_cfg,
            placed,
            cameras,
            clock,
            lockstep: lockstep.is_some(),
            world,
            placement: placement.to_string(),
            notes,
        })
    }

    /// What the start-up chose, a line each (the world, the model and backend, the kernel
    /// choices, the schedule and the warm-up's verdict), for the caller to print.
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    /// The run-time options as the run will use them (after the clock's rules).
    pub fn system(&self) -> &SystemConfig {
        &self.launch.system
    }

    /// Where the experts and the policy run, and why (`cpu (auto: …)`).
    pub fn placement(&self) -> &str {
        &self.placement
    }

    /// Whether the run is on a lockstep world's clock.
    pub fn is_lockstep(&self) -> bool {
        self.lockstep
    }

    /// The in-process world's camera socket, if the rig is a world.
    pub fn world_socket(&self) -> Option<&Path> {
        self.world.as_ref().map(World::socket)
    }

    /// Brings the arms up, runs the threads until the duration, the world's episode or a
    /// signal ends the run, stops the simulators and the world.
    pub fn run(self) -> Result<SessionEnd, SessionError> {
        let Self {
            launch: launch_cfg,
            placed,
            cameras,
            clock,
            world,
            ..
        } = self;
        let run = launch(&launch_cfg, placed, cameras, clock);
        // The world stops whatever the run's outcome; the run's error comes first.
        let world = world.map(World::stop);
        let run = run?;
        let world = world.transpose().map_err(SessionError::World)?;
        Ok(SessionEnd { run, world })
    }
}

/// `world: lift seed 3 (mujoco …, gym-aloha …), buses A and B`.
fn world_line(world: &World) -> String {
    let hello = world.hello();
    format!(
        "world: {} seed {} (mujoco {}, gym-aloha {}), buses {} and {}",
        hello.task,
        hello.seed,
        hello.versions.mujoco,
        hello.versions.gym_aloha,
        world.bus_paths()[0].display(),
        world.bus_paths()[1].display()
    )
}

fn kernel_line(kernels: &KernelSession) -> Result<String, SessionError> {
    kernels.finish().map_err(SessionError::Kernels)
}

/// The cameras of `source`, their clocks starting at `start` (camera time).
pub fn open_cameras(
    source: &CameraSource,
    (h, w): (usize, usize),
    seed: u64,
    start: u64,
) -> Result<Vec<Box<dyn Camera>>, SessionError> {
    match source {
        CameraSource::Synthetic => Ok(aloha_synthetic_cameras(h, w, seed)
            .into_iter()
            .map(|c| Box::new(c) as Box<dyn Camera>)
            .collect()),
        CameraSource::Replay(path) => open_replay(path, start),
        CameraSource::World(socket) => Ok(world_cameras(socket, start)
            .map_err(SessionError::WorldCameras)?
            .into_iter()
            .map(|c| Box::new(c) as Box<dyn Camera>)
            .collect()),
    }
}

#[cfg(feature = "hdf5")]
fn open_replay(path: &Path, start: u64) -> Result<Vec<Box<dyn Camera>>, SessionError> {
    use crate::observe::replay::{Episode, ReplayCamera};
    let ep = Arc::new(Episode::open(path).map_err(|e| SessionError::Replay {
        path: path.to_owned(),
        why: e.to_string(),
    })?);
    Ok(ReplayCamera::all(&ep, start)
        .into_iter()
        .map(|c| Box::new(c) as Box<dyn Camera>)
        .collect())
}

#[cfg(not(feature = "hdf5"))]
fn open_replay(path: &Path, _start: u64) -> Result<Vec<Box<dyn Camera>>, SessionError> {
    Err(SessionError::Replay {
        path: path.to_owned(),
        why: "this midmoe was built without HDF5 support (build with --features hdf5; needs libhdf5-dev)".into(),
    })
}
