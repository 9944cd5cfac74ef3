//! The tasks can be done and can fail: the scripted demonstrations succeed, an idle policy
//! does not (physics only, no rendering).

mod support;

use firmware_bridge::arm::ArmDescription;
use midmoe_world::physics::{ACTUATORS, Physics, STEPS_PER_CONTROL};
use midmoe_world::plant::ArmPlant;
use midmoe_world::scripted::{joint_limits, rollout};
use midmoe_world::task::Task;

/// Scripted rollouts of `task` on seeds 0..20: how many succeed.
fn successes(physics: &mut Physics, task: Task) -> usize {
    let arm = ArmDescription::aloha_follower();
    let plants = [
        ArmPlant::new(&arm, 0).unwrap(),
        ArmPlant::new(&arm, 8).unwrap(),
    ];
    let limits = joint_limits(&arm).unwrap();
    (0..20)
        .filter(|&seed| {
            rollout(physics, &plants, task, seed, limits, |_, _| {})
                .expect("rollout")
                .success
        })
        .count()
}

#[test]
fn every_scripted_task_succeeds_on_at_least_19_of_20_seeds() {
    let Some(python) = support::world_python() else {
        return;
    };
    let mut physics = Physics::spawn(&python).expect("physics");
    for task in Task::ALL {
        let n = successes(&mut physics, task);
        assert!(n >= 19, "scripted {task} succeeded on {n} of 20 seeds");
    }
}

#[test]
fn holding_the_start_pose_fails_every_task() {
    let Some(python) = support::world_python() else {
        return;
    };
    let mut physics = Physics::spawn(&python).expect("physics");
    for task in Task::ALL {
        for seed in [0, 1] {
            let (state, _) = physics.reset(task, seed).unwrap();
            let mut ctrl = [0.0; ACTUATORS];
            ctrl.copy_from_slice(&state.qpos[..ACTUATORS]);
            let mut max_reward = 0;
            for _ in 0..task.time_limit_steps() {
                let s = physics
                    .step(&ctrl, &[true; ACTUATORS], STEPS_PER_CONTROL)
                    .unwrap();
                max_reward = max_reward.max(s.reward);
            }
            assert!(
                max_reward < task.success_reward(),
                "idle {task} reached {max_reward} on seed {seed}"
            );
        }
    }
}
