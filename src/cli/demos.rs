//! `midmoe demos`: scripted demonstrations of a task in the world, physics-checked, the
//! successful ones recorded as ALOHA HDF5 episodes (`world::record`).

use std::path::PathBuf;

use clap::Args;
use midmoe_world::task::Task;

use super::CliError;

#[derive(Debug, Args)]
pub struct DemosArgs {
    /// The task: lift, transfer_cube or insertion (each has a scripted policy).
    #[arg(long, default_value = "lift")]
    task: String,
    /// Successful demonstrations to record.
    #[arg(long, default_value_t = 50)]
    count: usize,
    /// The first seed tried; seeds go up from there (demonstration seeds only, below the
    /// evaluation seeds).
    #[arg(long, default_value_t = 0)]
    first_seed: u64,
    /// The directory the episodes go to (`episode_<seed>.hdf5`); must exist.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Frame size, HEIGHTxWIDTH (the training resolution) [default: 120x160].
    #[arg(long, value_name = "HxW")]
    camera_size: Option<String>,
    /// Python with mujoco, gym-aloha and dm-control (as `midmoe world --python`).
    #[arg(long, value_name = "PATH")]
    python: Option<PathBuf>,
}

pub fn run(args: DemosArgs) -> Result<(), CliError> {
    let task = args
        .task
        .parse::<Task>()
        .map_err(|e| CliError::Argument(format!("--task: {e}")))?;
    let size = match &args.camera_size {
        Some(s) => {
            runtime::observe::parse_camera_size(s).map_err(|e| CliError::Argument(e.to_string()))?
        }
        None => super::world::DEFAULT_CAMERA_SIZE,
    };
    if !args.out.is_dir() {
        return Err(CliError::Argument(format!(
            "--out {}: no such directory",
            args.out.display()
        )));
    }
    let last = args.first_seed.saturating_add(2 * args.count as u64);
    if Task::is_eval_seed(args.first_seed) || Task::is_eval_seed(last) {
        return Err(CliError::Argument(format!(
            "seeds {}..{last} reach the evaluation seeds (from {}): demonstrations never use them",
            args.first_seed,
            Task::eval_seed(0)
        )));
    }
    record(task, &args, size, last)
}

#[cfg(feature = "hdf5")]
fn record(task: Task, args: &DemosArgs, size: (usize, usize), last: u64) -> Result<(), CliError> {
    use firmware_bridge::arm::ArmDescription;
    use midmoe_world::physics::{Physics, choose_python};
    use midmoe_world::plant::ArmPlant;
    use midmoe_world::record::record_demo;
    use midmoe_world::scripted::joint_limits;

    let arm = ArmDescription::aloha_follower();
    let plants = [ArmPlant::new(&arm, 0)?, ArmPlant::new(&arm, 8)?];
    let limits = joint_limits(&arm)?;
    let mut physics = Physics::spawn(&choose_python(args.python.as_deref()))?;
    let (mut kept, mut tried) = (0, 0);
    for seed in args.first_seed..last {
        if kept == args.count {
            break;
        }
        let path = args.out.join(format!("episode_{seed}.hdf5"));
        let s = record_demo(&mut physics, &plants, task, seed, limits, size, &path, None)?;
        tried += 1;
        match &s.path {
            Some(p) => {
                kept += 1;
                println!(
                    "seed {seed}: kept ({} steps, max reward {}) {}",
                    s.recorded_steps,
                    s.max_reward,
                    p.display()
                );
            }
            None => println!(
                "seed {seed}: failed (max reward {}), not kept",
                s.max_reward
            ),
        }
    }
    println!(
        "{kept} of {tried} demonstrations kept at {}x{}",
        size.0, size.1
    );
    if kept < args.count {
        return Err(CliError::Argument(format!(
            "only {kept} of {} demonstrations succeeded in seeds {}..{last}",
            args.count, args.first_seed
        )));
    }
    Ok(())
}

#[cfg(not(feature = "hdf5"))]
fn record(_: Task, _: &DemosArgs, _: (usize, usize), _: u64) -> Result<(), CliError> {
    Err(CliError::Argument(
        "demos: this midmoe was built without HDF5 support (build with --features hdf5; needs libhdf5-dev)".into(),
    ))
}
