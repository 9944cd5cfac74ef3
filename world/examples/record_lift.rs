//! Records the scripted *lift* on seeds 0..N as ALOHA HDF5 episodes and prints how long a
//! recorded step takes:
//! `cargo run --release -p midmoe-world --features hdf5 --example record_lift -- OUT_DIR [N [H W]]`.
use std::path::PathBuf;

use firmware_bridge::arm::ArmDescription;
use midmoe_world::physics::{Physics, choose_python};
use midmoe_world::plant::ArmPlant;
use midmoe_world::record::record_demo;
use midmoe_world::scripted::joint_limits;
use midmoe_world::task::Task;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = PathBuf::from(args.first().ok_or("usage: record_lift OUT_DIR [N [H W]]")?);
    let arg = |i: usize, default: usize| -> Result<usize, Box<dyn std::error::Error>> {
        Ok(args
            .get(i)
            .map(|s| s.parse())
            .transpose()?
            .unwrap_or(default))
    };
    let (n, h, w) = (arg(1, 1)?, arg(2, 120)?, arg(3, 160)?);
    let arm = ArmDescription::aloha_follower();
    let plants = [ArmPlant::new(&arm, 0)?, ArmPlant::new(&arm, 8)?];
    let mut physics = Physics::spawn(&choose_python(None))?;
    let limits = joint_limits(&arm)?;
    for seed in 0..n as u64 {
        let path = out.join(format!("episode_{seed}.hdf5"));
        let s = record_demo(
            &mut physics,
            &plants,
            Task::Lift,
            seed,
            limits,
            (h, w),
            &path,
            None,
        )?;
        let per_step = s.record_seconds / s.recorded_steps.max(1) as f64;
        let size = std::fs::metadata(&path).map_or(0, |m| m.len());
        println!(
            "seed {seed}: success {} steps {} physics pass {:.2} s, recording {:.2} s \
             ({:.1} ms/step at {h}x{w}, 4 cameras), {:.1} MB",
            s.success,
            s.recorded_steps,
            s.rollout_seconds,
            s.record_seconds,
            per_step * 1e3,
            size as f64 / 1e6
        );
    }
    Ok(())
}
