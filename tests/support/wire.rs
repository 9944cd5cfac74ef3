//! The wire as the tests check it: Goal Position sync writes decoded from a packet's
//! instruction and parameters, and each goal checked against the arm's joint limits.
//! Shared by the test that wraps the host's transport (`hil_run.rs`) and the tests that
//! read the simulator's record of what reached it (`cli.rs`). Neither function allocates
//! unless a goal is out of limits (the wrapped transport runs on a bus thread whose
//! allocations the run counts).

use firmware_bridge::arm::ArmDescription;
use firmware_bridge::control_table::{GOAL_POSITION, TORQUE_ENABLE};
use firmware_bridge::protocol::{Command, Instruction};

/// Calls `each(servo ID, data)` for every servo of a sync write to `address`; false (and no
/// call) for any other packet.
fn each_sync_write(
    instruction: u8,
    params: &[u8],
    address: u16,
    mut each: impl FnMut(u8, &[u8]),
) -> bool {
    if instruction != Instruction::SyncWrite as u8 {
        return false;
    }
    let Ok(Command::SyncWrite { address: at, data }) = Command::decode(instruction, params) else {
        return false;
    };
    if at != address {
        return false;
    }
    for (id, value) in data.iter() {
        each(id, value);
    }
    true
}

/// Calls `each(servo ID, goal in pulses)` for every goal of a Goal Position sync write;
/// false (and no call) for any other packet.
pub fn each_goal(instruction: u8, params: &[u8], mut each: impl FnMut(u8, i32)) -> bool {
    each_sync_write(instruction, params, GOAL_POSITION.address, |id, value| {
        let bytes: [u8; 4] = value.try_into().expect("Goal Position is 4 bytes");
        each(id, i32::from_le_bytes(bytes));
    })
}

/// Calls `each(servo ID, on)` for every servo of a Torque Enable sync write; false (and no
/// call) for any other packet.
#[allow(dead_code)] // Not every test file that shares this module reads torque.
pub fn each_torque_enable(instruction: u8, params: &[u8], mut each: impl FnMut(u8, bool)) -> bool {
    each_sync_write(instruction, params, TORQUE_ENABLE.address, |id, value| {
        each(id, value.first().is_some_and(|v| *v != 0));
    })
}

/// What is wrong with goal `pulses` for servo `id` of `arm`: a servo that drives no joint,
/// or a goal outside the joint's limits. `None` when it is fine.
pub fn limit_violation(arm: &ArmDescription, id: u8, pulses: i32) -> Option<String> {
    let Some(joint) = arm.joints().iter().find(|j| j.id == id) else {
        return Some(format!("goal for unknown servo {id}"));
    };
    let (lo, hi) = joint.goal_pulse_range().expect("the arm's joint limits");
    (!(lo..=hi).contains(&pulses))
        .then(|| format!("{}: goal {pulses} outside [{lo}, {hi}]", joint.name))
}
