//! The tasks can be done and can fail: the scripted demonstration succeeds, an idle policy
//! does not (physics only, no rendering).

mod support;

use firmware_bridge::arm::ArmDescription;
use midmoe_world::physics::{ACTUATORS, Physics, STEPS_PER_CONTROL};
use midmoe_world::plant::ArmPlant;
use midmoe_world::scripted::{joint_limits, rollout};
use midmoe_world::task::Task;

#[test]
fn scripted_lift_succeeds_on_at_least_19_of_20_seeds_and_idling_fails() {
    let Some(python) = support::world_python() else {
        return;
    };
    let arm = ArmDescription::aloha_follower();
    let plants = [
        ArmPlant::new(&arm, 0).unwrap(),
        ArmPlant::new(&arm, 8).unwrap(),
    ];
    let limits = joint_limits(&arm).unwrap();
    let mut physics = Physics::spawn(&python).expect("physics");
    let successes = (0..20)
        .filter(|&seed| {
            rollout(&mut physics, &plants, Task::Lift, seed, limits, |_, _| {})
                .expect("rollout")
                .success
        })
        .count();
    assert!(
        successes >= 19,
        "scripted lift succeeded on {successes} of 20 seeds"
    );

    // Holding the start pose for the whole time limit never lifts the cube.
    for seed in [0, 1, 2] {
        let (state, _) = physics.reset(Task::Lift, seed).unwrap();
        let mut ctrl = [0.0; ACTUATORS];
        ctrl.copy_from_slice(&state.qpos[..ACTUATORS]);
        let mut max_reward = 0;
        for _ in 0..Task::Lift.time_limit_steps() {
            let s = physics
                .step(&ctrl, &[true; ACTUATORS], STEPS_PER_CONTROL)
                .unwrap();
            max_reward = max_reward.max(s.reward);
        }
        assert!(
            max_reward < Task::Lift.success_reward(),
            "idle lifted on seed {seed}"
        );
    }
}

#[test]
fn scripted_transfer_cube_and_insertion_are_not_claimed() {
    let Some(python) = support::world_python() else {
        return;
    };
    let arm = ArmDescription::aloha_follower();
    let plants = [
        ArmPlant::new(&arm, 0).unwrap(),
        ArmPlant::new(&arm, 8).unwrap(),
    ];
    let limits = joint_limits(&arm).unwrap();
    let mut physics = Physics::spawn(&python).expect("physics");
    for task in [Task::TransferCube, Task::Insertion] {
        let e = rollout(&mut physics, &plants, task, 0, limits, |_, _| {}).unwrap_err();
        assert!(e.to_string().contains("lift only"), "{e}");
    }
}
