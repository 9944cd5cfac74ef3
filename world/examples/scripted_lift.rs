//! Plays the scripted *lift* on seeds 0..N, physics only, and prints each outcome.
use firmware_bridge::arm::ArmDescription;
use midmoe_world::physics::{Physics, choose_python};
use midmoe_world::plant::ArmPlant;
use midmoe_world::scripted::{joint_limits, rollout};
use midmoe_world::task::Task;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let n: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let arm = ArmDescription::aloha_follower();
    let plants = [ArmPlant::new(&arm, 0)?, ArmPlant::new(&arm, 8)?];
    let mut physics = Physics::spawn(&choose_python(None))?;
    let limits = joint_limits(&arm)?;
    for seed in 0..n {
        let mut z_max: f64 = 0.0;
        let r = rollout(&mut physics, &plants, Task::Lift, seed, limits, |_, s| {
            z_max = z_max.max(s.objects.values().next().map_or(0.0, |p| p[2]));
        })?;
        println!(
            "seed {seed}: max reward {} success {} steps {} cube z max {z_max:.3}",
            r.max_reward, r.success, r.steps
        );
    }
    Ok(())
}
