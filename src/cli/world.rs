//! `midmoe world`: the simulated ALOHA world on its own (its buses and camera socket for
//! any client), and the in-process world of `midmoe run --world`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Args;
use firmware_bridge::arm::ArmDescription;
use midmoe_world::physics::choose_python;
use midmoe_world::server::{ClockMode, World, WorldConfig, WorldSummary};
use midmoe_world::task::Task;
use runtime::launch::signal;
use runtime::observe::parse_camera_size;

use super::rig::RigChoice;
use super::{ArmArgs, CliError, FaultRateArgs};

/// Rendered frame size when none is given: rendering, not resolution, is the cost.
pub const DEFAULT_CAMERA_SIZE: (usize, usize) = (120, 160);

#[derive(Debug, Args)]
pub struct WorldArgs {
    /// lift, transfer_cube or insertion.
    #[arg(long, default_value = "lift")]
    task: String,
    /// The first episode's seed (each next episode takes the next one); also seeds the
    /// buses' faults.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Episodes to run, then stop [default: until Ctrl-C].
    #[arg(long)]
    episodes: Option<u32>,
    /// real-time (physics on wall time) or lockstep (physics only when a client advances
    /// the clock).
    #[arg(long, default_value = "real-time")]
    clock: String,
    /// Rendered frame size, HEIGHTxWIDTH [default: 120x160].
    #[arg(long, value_name = "HxW")]
    camera_size: Option<String>,
    /// The socket for cameras and the clock [default: /tmp/midmoe-world.sock].
    #[arg(long, value_name = "PATH")]
    socket: Option<PathBuf>,
    /// Symlink to the left arm's bus.
    #[arg(long, value_name = "PATH")]
    link_left: Option<PathBuf>,
    /// Symlink to the right arm's bus.
    #[arg(long, value_name = "PATH")]
    link_right: Option<PathBuf>,
    /// Write each episode's JSON record into this directory.
    #[arg(long, value_name = "DIR")]
    records: Option<PathBuf>,
    /// Python with mujoco, gym-aloha and dm-control [default: $MIDMOE_WORLD_PYTHON, else
    /// target/world-venv/bin/python, else python3].
    #[arg(long, value_name = "PATH")]
    python: Option<PathBuf>,
    /// Stop after this many seconds of wall time.
    #[arg(long)]
    duration_s: Option<f64>,
    #[command(flatten)]
    rig: RigChoice,
    #[command(flatten)]
    arm: ArmArgs,
    #[command(flatten)]
    faults: FaultRateArgs,
}

/// `--world TASK[:SEED]` of `midmoe run`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WorldSpec {
    task: Task,
    seed: u64,
}

impl WorldSpec {
    pub fn parse(s: &str) -> Result<Self, CliError> {
        let (task, seed) = match s.split_once(':') {
            Some((t, n)) => (
                t,
                n.parse::<u64>().map_err(|_| {
                    CliError::Argument(format!("--world {s:?}: the seed must be a number"))
                })?,
            ),
            None => (s, 0),
        };
        let task = task
            .parse::<Task>()
            .map_err(|e| CliError::Argument(format!("--world: {e}")))?;
        Ok(Self { task, seed })
    }

    /// The config of a world of one episode in this process, on a socket of its own: real
    /// time, or on the run's lockstep clock.
    pub fn config(
        &self,
        arm: &ArmDescription,
        camera_size: (usize, usize),
        lockstep: bool,
    ) -> WorldConfig {
        WorldConfig::one_episode(
            self.task,
            self.seed,
            arm,
            camera_size,
            if lockstep {
                ClockMode::Lockstep
            } else {
                ClockMode::RealTime
            },
        )
    }
}

/// One line per episode, then the world's timing.
pub fn summary_lines(s: &WorldSummary) -> Vec<String> {
    let mut lines: Vec<String> = s
        .episodes
        .iter()
        .map(|e| {
            format!(
                "episode seed {}: {} (max reward {}, {:?}, trajectory {:016x}){}",
                e.seed,
                if e.success { "success" } else { "failure" },
                e.max_reward,
                e.end,
                e.digest,
                e.record
                    .as_ref()
                    .map_or(String::new(), |p| format!(", record {}", p.display()))
            )
        })
        .collect();
    lines.push(format!(
        "world: {:.2} s simulated in {:.2} s ({:.2}× real time), {} frame sets at {:.0} ms each, {} control steps slipped",
        s.sim_s,
        s.wall_s,
        if s.wall_s > 0.0 { s.sim_s / s.wall_s } else { 0.0 },
        s.frame_sets,
        s.mean_render_s * 1e3,
        s.slipped_steps
    ));
    lines
}

pub fn run(args: WorldArgs) -> Result<(), CliError> {
    let task = args
        .task
        .parse::<Task>()
        .map_err(|e| CliError::Argument(format!("--task: {e}")))?;
    let clock = args.clock.parse::<ClockMode>().map_err(|_| {
        CliError::Argument(format!(
            "--clock {:?}: expected real-time or lockstep",
            args.clock
        ))
    })?;
    let camera_size = match &args.camera_size {
        Some(s) => parse_camera_size(s).map_err(|e| CliError::Argument(e.to_string()))?,
        None => DEFAULT_CAMERA_SIZE,
    };
    // Checked now, counted once the world is up (starting its children takes seconds).
    super::deadline_after(args.duration_s)?;
    if args.episodes == Some(0) {
        return Err(CliError::Argument(
            "--episodes 0: a world runs at least one episode (leave it out to run until Ctrl-C)"
                .into(),
        ));
    }

    let (rig, _) = args.rig.load()?;
    let arm = args.arm.load_on(&rig)?;
    let cfg = WorldConfig {
        task,
        seed: args.seed,
        episodes: args.episodes,
        python: choose_python(args.python.as_deref()),
        camera_size,
        clock,
        arm,
        rig,
        bus_links: [args.link_left, args.link_right],
        socket: args
            .socket
            .unwrap_or_else(|| std::env::temp_dir().join("midmoe-world.sock")),
        records: args.records,
        faults: args.faults.rates()?,
        fault_seed: args.seed,
        return_delay: 0,
        snapshot_every_ns: None,
    };
    let rig_line = cfg.rig.describe();
    signal::install();
    let world = World::start(cfg)?;
    let until = super::deadline_after(args.duration_s)?;
    let hello = world.hello();
    println!("left bus: {}", world.bus_paths()[0].display());
    println!("right bus: {}", world.bus_paths()[1].display());
    println!("cameras: world:{}", world.socket().display());
    eprintln!(
        "{} seed {}, {:?} clock, {}x{} frames, {}; mujoco {}, gym-aloha {}, assets {}; Ctrl-C stops",
        hello.task,
        hello.seed,
        hello.clock,
        hello.height,
        hello.width,
        rig_line,
        hello.versions.mujoco,
        hello.versions.gym_aloha,
        &hello.versions.assets_sha256[..12.min(hello.versions.assets_sha256.len())]
    );
    while !signal::stop_requested()
        && !world.is_finished()
        && until.is_none_or(|t| Instant::now() < t)
    {
        std::thread::sleep(Duration::from_millis(50));
    }
    for line in summary_lines(&world.stop()?) {
        println!("{line}");
    }
    Ok(())
}
