//! Shared by the world's tests: the Python that runs the physics child, and a world to
//! test against.

#![allow(dead_code)]

use std::path::PathBuf;

use firmware_bridge::arm::ArmDescription;
use firmware_bridge::sim::FaultRates;
use midmoe_world::physics::choose_python;
use midmoe_world::server::{ClockMode, WorldConfig};
use midmoe_world::task::Task;

/// The world's Python, if it has mujoco, gym-aloha and dm-control. scripts/test.sh sets
/// `MIDMOE_REQUIRE_WORLD=1` once it has installed them: from then on a missing world is a
/// failure, never a skip.
pub fn world_python() -> Option<PathBuf> {
    let python = choose_python(None);
    if midmoe_world::physics::has_world_packages(&python) {
        return Some(python);
    }
    assert!(
        std::env::var_os("MIDMOE_REQUIRE_WORLD").is_none(),
        "MIDMOE_REQUIRE_WORLD is set but {} lacks mujoco, gym_aloha or dm_control",
        python.display()
    );
    eprintln!(
        "SKIPPED: {} lacks mujoco/gym-aloha/dm-control (set MIDMOE_WORLD_PYTHON; scripts/world-venv.sh makes one)",
        python.display()
    );
    None
}

/// A fresh directory under the target dir.
pub fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("world-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// A lift world at 48×64 whose records go to `dir`.
pub fn config(python: PathBuf, clock: ClockMode, dir: &std::path::Path, seed: u64) -> WorldConfig {
    WorldConfig {
        task: Task::Lift,
        seed,
        episodes: None,
        python,
        camera_size: (48, 64),
        clock,
        arm: ArmDescription::aloha_follower(),
        rig: midmoe_rig::Rig::aloha_sim().clone(),
        bus_links: [None, None],
        socket: dir.join("world.sock"),
        records: Some(dir.to_owned()),
        faults: FaultRates::NONE,
        fault_seed: 0,
        return_delay: 0,
        snapshot_every_ns: None,
    }
}
