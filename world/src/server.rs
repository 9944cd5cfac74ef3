//! The world process: physics (the [`Physics`] child), the two arms' buses on
//! pseudo-terminals, and one Unix socket for cameras and the lockstep clock.
//!
//! - **Buses.** firmware_bridge's simulator, one per arm, with the arm description's servos
//!   (IDs, models, shadows, control table) and MuJoCo's joints as their plant
//!   ([`plant`](crate::plant)). Each bus answers on its own thread from the last simulated
//!   state, so it meets its wall-clock timeouts while the world renders.
//! - **Socket** (docs/world.md, "Socket protocol"): [`wire`](crate::wire) messages, JSON
//!   requests `{"op": …}`: `hello`, `frames` (a header, then the four frames in one
//!   message), `advance {to_ns}` (lockstep only: the clock channel) and `end_episode`.
//!   Any number of clients; one that disconnects leaves the world running.
//! - **Clock.** Real time: physics steps on wall time, one 20 ms control step at a time.
//!   Lockstep: physics steps only when a client advances the clock; before stepping, the
//!   world waits until both buses have served every byte sent to them, so a command sent
//!   before the advance acts at the same simulated instant every run.
//! - **Episodes.** Each ends on success, on its time limit or on `end_episode`; the world
//!   writes its [`EpisodeRecord`], resets to the start pose with the next seed, and goes on
//!   until the episodes asked for are done.

use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use firmware_bridge::arm::ArmDescription;
use firmware_bridge::sim::{FaultRates, PtySim, SimConfig, SimControl, serve_pty};
use serde::{Deserialize, Serialize};

use crate::WorldError;
use crate::cameras::{SceneCamera, scene_cameras};
use crate::episode::{EPISODE_FORMAT, EpisodeEnd, EpisodeRecord};
use crate::physics::{ACTUATORS, CONTROL_PERIOD_NS, Physics, PhysicsState, STEPS_PER_CONTROL};
use crate::plant::{ArmPlant, PER_ARM};
use crate::task::Task;
use crate::wire::{read_message, write_message};

/// Physics step, ns (gym-aloha's `opt.timestep`).
pub const PHYSICS_STEP_NS: u64 = CONTROL_PERIOD_NS / STEPS_PER_CONTROL as u64;
/// How long a lockstep advance waits for a bus to drain before giving up on it.
const DRAIN_TIMEOUT: Duration = Duration::from_millis(200);
/// Real time: at most this many control steps are caught up at once; beyond, time slips.
const MAX_CATCH_UP: u32 = 5;

/// How the world's time moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClockMode {
    /// Physics steps on wall time (hardware in the loop).
    RealTime,
    /// Physics steps only when a client advances the clock (deterministic).
    Lockstep,
}

impl FromStr for ClockMode {
    type Err = WorldError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "real-time" => Ok(Self::RealTime),
            "lockstep" => Ok(Self::Lockstep),
            _ => Err(WorldError::Protocol(format!(
                "clock {s:?}: expected real-time or lockstep"
            ))),
        }
    }
}

/// Everything the world needs.
#[derive(Debug, Clone)]
pub struct WorldConfig {
    /// The task.
    pub task: Task,
    /// The first episode's seed; each next episode takes the next one.
    pub seed: u64,
    /// Episodes to run before stopping (`None`: until stopped).
    pub episodes: Option<u32>,
    /// The interpreter for the physics child.
    pub python: PathBuf,
    /// Rendered frame size (height, width).
    pub camera_size: (usize, usize),
    /// Real time or lockstep.
    pub clock: ClockMode,
    /// Both arms' description (the ALOHA follower).
    pub arm: ArmDescription,
    /// The rig simulated: its cameras (each naming the scene camera rendered under its
    /// name) and its episode time limits (`aloha-sim`, gym-aloha's scene).
    pub rig: midmoe_rig::Rig,
    /// Symlinks to the left and right buses' ptys, if wanted.
    pub bus_links: [Option<PathBuf>; 2],
    /// The socket's path (replaced if a stale socket is there).
    pub socket: PathBuf,
    /// Where episode records go (`None`: not written).
    pub records: Option<PathBuf>,
    /// Wire faults on both buses.
    pub faults: FaultRates,
    /// Seed of the fault injector.
    pub fault_seed: u64,
    /// Return Delay Time (9) of every servo, 2 µs units.
    pub return_delay: u8,
    /// Lockstep: keep the first frame set rendered at or after every this many ns of each
    /// episode, handed back in its [`EpisodeSummary::snapshots`] (`None`: none kept).
    pub snapshot_every_ns: Option<u64>,
}

impl WorldConfig {
    /// One episode of `task` from `seed` for a client in this process: no links, no
    /// faults, no records, on a socket of its own in the temporary directory.
    pub fn one_episode(
        task: Task,
        seed: u64,
        arm: &ArmDescription,
        camera_size: (usize, usize),
        clock: ClockMode,
    ) -> Self {
        static NEXT: AtomicU64 = AtomicU64::new(0);
        let socket = std::env::temp_dir().join(format!(
            "midmoe-world-{}-{}.sock",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::Relaxed)
        ));
        Self {
            task,
            seed,
            episodes: Some(1),
            python: crate::physics::choose_python(None),
            camera_size,
            clock,
            arm: arm.clone(),
            rig: midmoe_rig::Rig::aloha_sim().clone(),
            bus_links: [None, None],
            socket,
            records: None,
            faults: FaultRates::NONE,
            fault_seed: seed,
            return_delay: 0,
            snapshot_every_ns: None,
        }
    }
}

/// What `hello` answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// The task.
    pub task: Task,
    /// The current episode's seed.
    pub seed: u64,
    /// The clock mode.
    pub clock: ClockMode,
    /// World time, ns (starts at 0; frames and advances use it).
    pub time_ns: u64,
    /// Frame height and width.
    pub height: usize,
    /// Frame width.
    pub width: usize,
    /// ALOHA camera names, in the order frames come.
    pub cameras: Vec<String>,
    /// The left and right buses' devices.
    pub buses: Vec<PathBuf>,
    /// mujoco, gym-aloha, the assets' hash.
    pub versions: crate::physics::Versions,
}

/// One camera of a frame set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameCamera {
    /// ALOHA name (`cam_high`, …).
    pub name: String,
    /// The scene's camera.
    pub scene: String,
    /// Vertical field of view, degrees.
    pub fovy_deg: f64,
    /// Position in the world, m.
    pub pos: [f64; 3],
    /// Orientation (row-major; camera axes as columns; the camera looks along −z).
    pub xmat: [f64; 9],
}

/// The header of a frame set (the frames follow in the next message).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FramesHeader {
    /// World time of the state rendered, ns.
    pub time_ns: u64,
    /// Frame set number, from 0.
    pub seq: u64,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// The cameras, in the order their frames follow (HWC RGB, one after another).
    pub cameras: Vec<FrameCamera>,
    /// Bytes of the frames message.
    pub bytes: usize,
}

/// What an advance (or a real-time step) leaves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Advanced {
    /// World time now, ns.
    pub time_ns: u64,
    /// The current episode's seed.
    pub seed: u64,
    /// Episodes finished so far.
    pub episodes_done: u32,
    /// The world has finished its episodes.
    pub finished: bool,
}

/// One finished episode, for the summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Its seed.
    pub seed: u64,
    /// Whether it succeeded.
    pub success: bool,
    /// Its highest reward.
    pub max_reward: u32,
    /// How it ended.
    pub end: EpisodeEnd,
    /// Its record, if written.
    pub record: Option<PathBuf>,
    /// FNV-1a over the bits of its commanded and measured trajectories: two episodes with
    /// the same digest moved the same, to the bit.
    pub digest: u64,
    /// Control periods it lasted.
    pub steps: u32,
    /// The frame sets kept ([`WorldConfig::snapshot_every_ns`]), in time order.
    #[serde(skip)]
    pub snapshots: Vec<FrameSnapshot>,
}

/// A frame set kept for a person to look at later.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSnapshot {
    /// Its header (time, size, the cameras' poses).
    pub header: FramesHeader,
    /// The four frames, HWC RGB, in the header's camera order.
    pub pixels: Vec<u8>,
}

/// What the world did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldSummary {
    /// Every finished episode.
    pub episodes: Vec<EpisodeSummary>,
    /// Simulated seconds.
    pub sim_s: f64,
    /// Wall seconds.
    pub wall_s: f64,
    /// Real time: control steps dropped because the world fell behind.
    pub slipped_steps: u64,
    /// Frame sets rendered.
    pub frame_sets: u64,
    /// Mean wall time of one rendered frame set, s.
    pub mean_render_s: f64,
}

enum Request {
    Hello(Sender<Hello>),
    Frames(Sender<Result<(FramesHeader, Vec<u8>), String>>),
    Advance {
        to_ns: u64,
        reply: Sender<Result<Advanced, String>>,
    },
    EndEpisode(Sender<Result<Advanced, String>>),
}

/// A running world.
#[derive(Debug)]
pub struct World {
    stop: Arc<AtomicBool>,
    sim: Option<JoinHandle<Result<WorldSummary, WorldError>>>,
    listener: Option<JoinHandle<()>>,
    renderer: Option<JoinHandle<()>>,
    buses: Vec<Arc<PtySim>>,
    socket: PathBuf,
    bus_paths: Vec<PathBuf>,
    hello: Hello,
    done: Arc<AtomicBool>,
}

impl World {
    /// Starts the physics child, resets to the first episode, serves both buses and the
    /// socket. Returns once everything answers.
    pub fn start(cfg: WorldConfig) -> Result<Self, WorldError> {
        if let Some(dir) = &cfg.records
            && !dir.is_dir()
        {
            return Err(WorldError::File {
                what: format!("episode records directory {}", dir.display()),
                source: std::io::Error::other(if dir.exists() {
                    "not a directory (each episode's record is written into it)"
                } else {
                    "no such directory (each episode's record is written into it)"
                }),
            });
        }
        // The rig before any child starts: what it renders, how long an episode may last.
        let cameras: Arc<[SceneCamera]> = scene_cameras(&cfg.rig)?.into();
        let time_limit_steps = cfg
            .task
            .time_limit_steps_in(&cfg.rig)
            .map_err(|e| WorldError::Rig(e.to_string()))?;
        let plants = [
            ArmPlant::new(&cfg.arm, 0)?,
            ArmPlant::new(&cfg.arm, PER_ARM)?,
        ];
        let mut physics = Physics::spawn(&cfg.python)?;
        let (state, _) = physics.reset(cfg.task, cfg.seed)?;
        let mut buses = Vec::new();
        for link in &cfg.bus_links {
            let mut sim = SimConfig::from_arm(&cfg.arm);
            sim.external_plant = true;
            sim.return_delay = Some(cfg.return_delay);
            sim.faults = cfg.faults;
            sim.seed = cfg.fault_seed;
            buses.push(Arc::new(serve_pty(sim, link.as_deref())?));
        }
        let bus_paths: Vec<PathBuf> = buses
            .iter()
            .map(|b| b.link().unwrap_or(b.client_path()).to_owned())
            .collect();
        let listener = bind(&cfg.socket)?;
        let hello = Hello {
            task: cfg.task,
            seed: cfg.seed,
            clock: cfg.clock,
            time_ns: 0,
            height: cfg.camera_size.0,
            width: cfg.camera_size.1,
            cameras: cameras.iter().map(|c| c.name.clone()).collect(),
            buses: bus_paths.clone(),
            versions: physics.versions().clone(),
        };
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = mpsc::channel();
        let mut sim = Sim::new(
            cfg.clone(),
            physics,
            plants,
            buses.clone(),
            state,
            hello.clone(),
            SimRig {
                cameras: Arc::clone(&cameras),
                time_limit_steps,
            },
        );
        let renderer = match cfg.clock {
            ClockMode::RealTime => {
                let (jobs, handle) =
                    spawn_renderer(&cfg, Arc::clone(&cameras), Arc::clone(&sim.render_ns))?;
                sim.renderer = Some(jobs);
                Some(handle)
            }
            ClockMode::Lockstep => None,
        };
        sim.publish();
        let done = Arc::clone(&sim.done);
        let sim_stop = Arc::clone(&stop);
        let sim = std::thread::Builder::new()
            .name("midmoe-world".into())
            .spawn(move || sim.run(&rx, &sim_stop))
            .map_err(WorldError::Io)?;
        let accept_stop = Arc::clone(&stop);
        let listener = std::thread::Builder::new()
            .name("midmoe-world-accept".into())
            .spawn(move || accept(&listener, &tx, &accept_stop))
            .map_err(WorldError::Io)?;
        Ok(Self {
            stop,
            sim: Some(sim),
            listener: Some(listener),
            renderer,
            buses,
            socket: cfg.socket,
            bus_paths,
            hello,
            done,
        })
    }

    /// The left and right buses' devices (the links where asked for).
    pub fn bus_paths(&self) -> &[PathBuf] {
        &self.bus_paths
    }

    /// The socket's path.
    pub fn socket(&self) -> &Path {
        &self.socket
    }

    /// What a client's `hello` gets at the start.
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// The buses' run-time controls (faults, silence, hardware errors), left then right.
    pub fn bus_controls(&self) -> Vec<SimControl> {
        self.buses.iter().map(|b| b.control().clone()).collect()
    }

    /// Set when the world's last episode ends — in lockstep before the advance that ended
    /// it returns, so a run that stops on it (`runtime::launch::LaunchConfig::stop`) stops
    /// on the same tick every time.
    pub fn finished_flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.done)
    }

    /// Whether the world has finished (its episodes are done, or it failed).
    pub fn is_finished(&self) -> bool {
        self.sim.as_ref().is_none_or(JoinHandle::is_finished)
    }

    /// Stops the world (an episode in progress ends as `stopped`) and returns its summary.
    pub fn stop(mut self) -> Result<WorldSummary, WorldError> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<WorldSummary, WorldError> {
        self.stop.store(true, Ordering::SeqCst);
        // Wake the accept loop.
        let _ = UnixStream::connect(&self.socket);
        let result = match self.sim.take() {
            Some(h) => h
                .join()
                .unwrap_or_else(|_| Err(WorldError::Protocol("the world thread panicked".into()))),
            None => Err(WorldError::Protocol("the world was already stopped".into())),
        };
        // The world thread has ended and dropped the renderer's jobs: it ends too.
        if let Some(h) = self.renderer.take() {
            let _ = h.join();
        }
        if let Some(h) = self.listener.take() {
            let _ = h.join();
        }
        let _ = std::fs::remove_file(&self.socket);
        self.buses.clear();
        result
    }
}

impl Drop for World {
    fn drop(&mut self) {
        if self.sim.is_some() {
            let _ = self.shutdown();
        }
    }
}

/// Binds the socket, replacing a stale one (a socket file nobody listens on); anything
/// else at the path is refused.
fn bind(path: &Path) -> Result<UnixListener, WorldError> {
    use std::os::unix::fs::FileTypeExt;
    if let Ok(meta) = std::fs::symlink_metadata(path) {
        let stale = meta.file_type().is_socket() && UnixStream::connect(path).is_err();
        if !stale {
            return Err(WorldError::File {
                what: format!("{} exists (another world, or not a socket)", path.display()),
                source: std::io::ErrorKind::AlreadyExists.into(),
            });
        }
        let _ = std::fs::remove_file(path);
    }
    UnixListener::bind(path).map_err(|source| WorldError::File {
        what: format!("cannot listen on {}", path.display()),
        source,
    })
}

fn accept(listener: &UnixListener, tx: &Sender<Request>, stop: &AtomicBool) {
    for stream in listener.incoming() {
        if stop.load(Ordering::SeqCst) {
            break;
        }
        let Ok(stream) = stream else { continue };
        let tx = tx.clone();
        let _ = std::thread::Builder::new()
            .name("midmoe-world-client".into())
            .spawn(move || serve_client(stream, &tx));
    }
}

#[derive(Deserialize)]
struct ClientRequest {
    op: String,
    #[serde(default)]
    to_ns: Option<u64>,
}

/// Serves one client until it disconnects (or the world stops).
fn serve_client(mut stream: UnixStream, tx: &Sender<Request>) {
    let mut buf = Vec::new();
    while let Ok(true) = read_message(&mut stream, &mut buf) {
        let reply: Result<(Vec<u8>, Option<Vec<u8>>), String> =
            match serde_json::from_slice::<ClientRequest>(&buf) {
                Err(e) => Err(format!("bad request: {e}")),
                Ok(req) => handle(&req, tx),
            };
        let (head, blob) = match reply {
            Ok(r) => r,
            Err(e) => (
                serde_json::to_vec(&serde_json::json!({ "error": e })).unwrap_or_default(),
                None,
            ),
        };
        let sent = write_message(&mut stream, &head)
            .and_then(|()| blob.map_or(Ok(()), |b| write_message(&mut stream, &b)));
        if sent.is_err() {
            break;
        }
    }
}

type Reply = Result<(Vec<u8>, Option<Vec<u8>>), String>;

fn handle(req: &ClientRequest, tx: &Sender<Request>) -> Reply {
    let gone = || "the world has stopped".to_owned();
    match req.op.as_str() {
        "hello" => {
            let (r, rx) = mpsc::channel();
            tx.send(Request::Hello(r)).map_err(|_| gone())?;
            let h = rx.recv().map_err(|_| gone())?;
            Ok((json(&h), None))
        }
        "frames" => {
            let (r, rx) = mpsc::channel();
            tx.send(Request::Frames(r)).map_err(|_| gone())?;
            let (h, pixels) = rx.recv().map_err(|_| gone())??;
            Ok((json(&h), Some(pixels)))
        }
        "advance" => {
            let to_ns = req.to_ns.ok_or("advance needs to_ns")?;
            let (r, rx) = mpsc::channel();
            tx.send(Request::Advance { to_ns, reply: r })
                .map_err(|_| gone())?;
            Ok((json(&rx.recv().map_err(|_| gone())??), None))
        }
        "end_episode" => {
            let (r, rx) = mpsc::channel();
            tx.send(Request::EndEpisode(r)).map_err(|_| gone())?;
            Ok((json(&rx.recv().map_err(|_| gone())??), None))
        }
        other => Err(format!(
            "unknown op {other:?}: expected hello, frames, advance or end_episode"
        )),
    }
}

/// A reply's JSON (every reply type serialises infallibly).
fn json<T: Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec(v).unwrap_or_default()
}

/// The current episode's bookkeeping.
struct Episode {
    seed: u64,
    initial_objects: std::collections::BTreeMap<String, [f64; 7]>,
    steps: u32,
    max_reward: u32,
    commanded: Vec<[f64; 14]>,
    measured: Vec<[f64; 14]>,
    reward: Vec<u32>,
}

impl Episode {
    fn new(seed: u64, state: &PhysicsState) -> Self {
        Self {
            seed,
            initial_objects: state.objects.clone(),
            steps: 0,
            max_reward: state.reward,
            commanded: Vec::new(),
            measured: Vec::new(),
            reward: Vec::new(),
        }
    }
}

/// The world thread's state.
struct Sim {
    cfg: WorldConfig,
    physics: Physics,
    plants: [ArmPlant; 2],
    buses: Vec<Arc<PtySim>>,
    state: PhysicsState,
    ctrl: [f64; ACTUATORS],
    on: [bool; ACTUATORS],
    /// World time, ns; never reset.
    time_ns: u64,
    /// Physics steps taken in the current control period.
    substeps: u32,
    episode: Episode,
    summaries: Vec<EpisodeSummary>,
    finished: bool,
    pixels: Vec<u8>,
    frame_seq: u64,
    render_s: f64,
    /// Real time: the render-only child's jobs (frames never stop physics there).
    renderer: Option<Sender<RenderJob>>,
    /// Its rendering time so far, ns.
    render_ns: Arc<AtomicU64>,
    slipped: u64,
    hello: Hello,
    /// The rig's cameras, rendered in this order.
    cameras: Arc<[SceneCamera]>,
    /// The rig's time limit for the task, control ticks.
    time_limit_steps: u32,
    /// The current episode's kept frame sets, and when the next is due (world time).
    snapshots: Vec<FrameSnapshot>,
    next_snapshot_ns: u64,
    /// Set once the episodes are done: [`World::finished_flag`].
    done: Arc<AtomicBool>,
}

/// What the simulation takes from the rig.
struct SimRig {
    cameras: Arc<[SceneCamera]>,
    time_limit_steps: u32,
}

impl Sim {
    fn new(
        cfg: WorldConfig,
        physics: Physics,
        plants: [ArmPlant; 2],
        buses: Vec<Arc<PtySim>>,
        state: PhysicsState,
        hello: Hello,
        rig: SimRig,
    ) -> Self {
        let mut ctrl = [0.0; ACTUATORS];
        ctrl.copy_from_slice(&state.qpos[..ACTUATORS]);
        let episode = Episode::new(cfg.seed, &state);
        Self {
            cfg,
            physics,
            plants,
            buses,
            state,
            ctrl,
            on: [false; ACTUATORS],
            time_ns: 0,
            substeps: 0,
            episode,
            summaries: Vec::new(),
            finished: false,
            pixels: Vec::new(),
            frame_seq: 0,
            render_s: 0.0,
            renderer: None,
            render_ns: Arc::new(AtomicU64::new(0)),
            slipped: 0,
            hello,
            cameras: rig.cameras,
            time_limit_steps: rig.time_limit_steps,
            snapshots: Vec::new(),
            next_snapshot_ns: 0,
            done: Arc::new(AtomicBool::new(false)),
        }
    }

    fn run(
        mut self,
        rx: &Receiver<Request>,
        stop: &AtomicBool,
    ) -> Result<WorldSummary, WorldError> {
        let wall = Instant::now();
        let period = Duration::from_nanos(CONTROL_PERIOD_NS);
        let mut next = wall + period;
        while !stop.load(Ordering::SeqCst) && !self.finished {
            let timeout = match self.cfg.clock {
                ClockMode::RealTime => next.saturating_duration_since(Instant::now()),
                ClockMode::Lockstep => Duration::from_millis(50),
            };
            match rx.recv_timeout(timeout) {
                Ok(req) => self.serve(req)?,
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            if self.cfg.clock == ClockMode::RealTime {
                let mut caught = 0;
                while Instant::now() >= next && !self.finished {
                    if caught == MAX_CATCH_UP {
                        let behind = Instant::now().duration_since(next);
                        let skip = behind.as_nanos() / period.as_nanos() + 1;
                        self.slipped += skip as u64;
                        next += period * skip as u32;
                        break;
                    }
                    self.advance_to(self.time_ns + CONTROL_PERIOD_NS)?;
                    next += period;
                    caught += 1;
                }
            }
        }
        if !self.finished {
            self.end_episode(EpisodeEnd::Stopped)?;
        }
        let frame_sets = self.frame_seq;
        Ok(WorldSummary {
            episodes: self.summaries,
            sim_s: self.time_ns as f64 * 1e-9,
            wall_s: wall.elapsed().as_secs_f64(),
            slipped_steps: self.slipped,
            frame_sets,
            mean_render_s: if frame_sets == 0 {
                0.0
            } else {
                (self.render_s + self.render_ns.load(Ordering::Relaxed) as f64 * 1e-9)
                    / frame_sets as f64
            },
        })
    }

    /// Answers one request; only physics failures end the world.
    fn serve(&mut self, req: Request) -> Result<(), WorldError> {
        match req {
            Request::Hello(reply) => {
                let mut h = self.hello.clone();
                h.time_ns = self.time_ns;
                h.seed = self.episode.seed;
                let _ = reply.send(h);
            }
            Request::Frames(reply) if self.renderer.is_some() => {
                let seq = self.frame_seq;
                self.frame_seq += 1;
                let job = RenderJob {
                    time_ns: self.time_ns,
                    qpos_all: self.state.qpos_all.clone(),
                    seq,
                    reply,
                };
                if let Some(Err(mpsc::SendError(job))) = self.renderer.as_ref().map(|r| r.send(job))
                {
                    let _ = job
                        .reply
                        .send(Err("the world's renderer has stopped".into()));
                }
            }
            Request::Frames(reply) => {
                let result = self.render();
                let answer = match &result {
                    Ok(r) => Ok(r.clone()),
                    Err(e) => Err(e.to_string()),
                };
                let _ = reply.send(answer);
                result?;
            }
            Request::Advance { to_ns, reply } => {
                if self.cfg.clock != ClockMode::Lockstep {
                    let _ = reply.send(Err("advance: this world runs in real time".into()));
                    return Ok(());
                }
                self.drain_buses();
                let result = self.advance_to(to_ns);
                let _ = reply.send(match &result {
                    Ok(()) => Ok(self.advanced()),
                    Err(e) => Err(e.to_string()),
                });
                result?;
            }
            Request::EndEpisode(reply) => {
                let result = self.end_episode(EpisodeEnd::SafetyStop);
                let _ = reply.send(match &result {
                    Ok(()) => Ok(self.advanced()),
                    Err(e) => Err(e.to_string()),
                });
                result?;
            }
        }
        Ok(())
    }

    fn advanced(&self) -> Advanced {
        Advanced {
            time_ns: self.time_ns,
            seed: self.episode.seed,
            episodes_done: self.summaries.len() as u32,
            finished: self.finished,
        }
    }

    fn drain_buses(&self) {
        for bus in &self.buses {
            // A bus that does not drain in time (a client mid-packet) is stepped anyway;
            // determinism then rests on the client.
            let _ = bus.wait_drained(DRAIN_TIMEOUT);
        }
    }

    /// Steps physics to `to_ns` (whole physics steps), with the buses' current targets,
    /// closing control periods (and episodes) on the way.
    fn advance_to(&mut self, to_ns: u64) -> Result<(), WorldError> {
        self.read_targets();
        while !self.finished && self.time_ns + PHYSICS_STEP_NS <= to_ns {
            let left_in_period = STEPS_PER_CONTROL - self.substeps;
            let wanted = ((to_ns - self.time_ns) / PHYSICS_STEP_NS) as u32;
            let n = left_in_period.min(wanted);
            self.state = self.physics.step(&self.ctrl, &self.on, n)?;
            self.time_ns += u64::from(n) * PHYSICS_STEP_NS;
            self.substeps += n;
            self.publish();
            if self.substeps == STEPS_PER_CONTROL {
                self.substeps = 0;
                self.close_period()?;
            }
        }
        Ok(())
    }

    fn read_targets(&mut self) {
        for (plant, bus) in self.plants.iter().zip(&self.buses) {
            bus.control()
                .with_bus(|b| plant.targets(b, &mut self.ctrl, &mut self.on));
        }
    }

    fn publish(&self) {
        for (plant, bus) in self.plants.iter().zip(&self.buses) {
            bus.control().with_bus(|b| plant.publish(b, &self.state));
        }
    }

    fn joint_vector(&self, values: &[f64]) -> [f64; 14] {
        let mut v = [0.0; 14];
        v[..7].copy_from_slice(&self.plants[0].measured(values));
        v[7..].copy_from_slice(&self.plants[1].measured(values));
        v
    }

    /// One control period is done: record it, judge the episode.
    fn close_period(&mut self) -> Result<(), WorldError> {
        let measured = self.joint_vector(&self.state.qpos);
        let mut commanded = self.joint_vector(&self.ctrl);
        for (i, c) in commanded.iter_mut().enumerate() {
            let arm = i / 7;
            let actuator = arm * PER_ARM + (i % 7);
            if !self.on[actuator] {
                *c = measured[i];
            }
        }
        let ep = &mut self.episode;
        ep.commanded.push(commanded);
        ep.measured.push(measured);
        ep.reward.push(self.state.reward);
        ep.max_reward = ep.max_reward.max(self.state.reward);
        ep.steps += 1;
        if ep.max_reward >= self.cfg.task.success_reward() {
            self.end_episode(EpisodeEnd::Success)?;
        } else if ep.steps >= self.time_limit_steps {
            self.end_episode(EpisodeEnd::TimeLimit)?;
        }
        Ok(())
    }

    fn end_episode(&mut self, end: EpisodeEnd) -> Result<(), WorldError> {
        let ep = &mut self.episode;
        let record = EpisodeRecord {
            format: EPISODE_FORMAT.to_owned(),
            task: self.cfg.task,
            seed: ep.seed,
            versions: self.physics.versions().clone(),
            initial_objects: std::mem::take(&mut ep.initial_objects),
            success: ep.max_reward >= self.cfg.task.success_reward(),
            max_reward: ep.max_reward,
            success_reward: self.cfg.task.success_reward(),
            end,
            dt: CONTROL_PERIOD_NS as f64 * 1e-9,
            commanded: std::mem::take(&mut ep.commanded),
            measured: std::mem::take(&mut ep.measured),
            reward: std::mem::take(&mut ep.reward),
        };
        let path = match &self.cfg.records {
            Some(dir) => Some(record.write_into(dir)?),
            None => None,
        };
        self.summaries.push(EpisodeSummary {
            seed: record.seed,
            success: record.success,
            max_reward: record.max_reward,
            end,
            record: path,
            digest: record.trajectory_digest(),
            steps: ep.steps,
            snapshots: std::mem::take(&mut self.snapshots),
        });
        self.next_snapshot_ns = self.time_ns;
        let done = self
            .cfg
            .episodes
            .is_some_and(|n| self.summaries.len() as u32 >= n);
        if done || end == EpisodeEnd::Stopped {
            self.finished = true;
            self.done.store(true, Ordering::Release);
            return Ok(());
        }
        let seed = record.seed + 1;
        let (state, _) = self.physics.reset(self.cfg.task, seed)?;
        self.episode = Episode::new(seed, &state);
        self.state = state;
        self.substeps = 0;
        self.ctrl.copy_from_slice(&self.state.qpos[..ACTUATORS]);
        self.publish();
        Ok(())
    }

    fn render(&mut self) -> Result<(FramesHeader, Vec<u8>), WorldError> {
        let seq = self.frame_seq;
        self.frame_seq += 1;
        let (frames, took) = render_set(
            &mut self.physics,
            &self.cameras,
            self.cfg.camera_size,
            self.time_ns,
            seq,
            &mut self.pixels,
        )?;
        self.render_s += took;
        if let Some(every) = self.cfg.snapshot_every_ns
            && self.time_ns >= self.next_snapshot_ns
        {
            self.snapshots.push(FrameSnapshot {
                header: frames.0.clone(),
                pixels: frames.1.clone(),
            });
            self.next_snapshot_ns = self.time_ns + every.max(1);
        }
        Ok(frames)
    }
}

/// Renders the four cameras from `physics`'s state: the frame set and how long it took, s.
fn render_set(
    physics: &mut Physics,
    scene_cameras: &[SceneCamera],
    (h, w): (usize, usize),
    time_ns: u64,
    seq: u64,
    pixels: &mut Vec<u8>,
) -> Result<((FramesHeader, Vec<u8>), f64), WorldError> {
    let t = Instant::now();
    let scene: Vec<&str> = scene_cameras.iter().map(|c| c.scene.as_str()).collect();
    let rendered = physics.render(h, w, &scene, pixels)?;
    let took = t.elapsed().as_secs_f64();
    let cameras = rendered
        .cameras
        .into_iter()
        .zip(scene_cameras)
        .map(|(pose, camera)| FrameCamera {
            name: camera.name.clone(),
            scene: pose.name,
            fovy_deg: pose.fovy_deg,
            pos: pose.pos,
            xmat: pose.xmat,
        })
        .collect();
    let header = FramesHeader {
        time_ns,
        seq,
        height: h,
        width: w,
        cameras,
        bytes: pixels.len(),
    };
    Ok(((header, pixels.clone()), took))
}

/// One frame set for the render-only child: the scene to show and who waits for it.
struct RenderJob {
    time_ns: u64,
    qpos_all: Vec<f64>,
    seq: u64,
    reply: Sender<Result<(FramesHeader, Vec<u8>), String>>,
}

/// Real time: a second physics child that only renders, mirroring the stepping one's state
/// for each frame set, so that rendering never stops physics. Its thread ends when the
/// world drops the job sender.
fn spawn_renderer(
    cfg: &WorldConfig,
    cameras: Arc<[SceneCamera]>,
    render_ns: Arc<AtomicU64>,
) -> Result<(Sender<RenderJob>, JoinHandle<()>), WorldError> {
    let mut physics = Physics::spawn(&cfg.python)?;
    physics.reset(cfg.task, cfg.seed)?;
    let size = cfg.camera_size;
    let (tx, rx) = mpsc::channel::<RenderJob>();
    let handle = std::thread::Builder::new()
        .name("midmoe-world-render".into())
        .spawn(move || {
            let mut pixels = Vec::new();
            for job in rx {
                let result = physics
                    .show(&job.qpos_all, job.time_ns as f64 * 1e-9)
                    .and_then(|()| {
                        render_set(
                            &mut physics,
                            &cameras,
                            size,
                            job.time_ns,
                            job.seq,
                            &mut pixels,
                        )
                    });
                let answer = result.map(|(frames, took)| {
                    render_ns.fetch_add((took * 1e9) as u64, Ordering::Relaxed);
                    frames
                });
                let _ = job.reply.send(answer.map_err(|e| e.to_string()));
            }
        })
        .map_err(WorldError::Io)?;
    Ok((tx, handle))
}
