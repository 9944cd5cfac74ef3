//! A two-arm ALOHA control loop wired to in-memory fake buses through the same triple
//! buffers the run time's threads use — the shared setup of the control loop's
//! allocation tests and its bench. Each arm starts valid, at the middle of its joint range.

use midmoe_sync::triple_buffer::{Reader, Writer, triple_buffer};

use super::control::{ArmPort, ControlLoop};
use super::messages::{ArmCommandMsg, ArmStateMsg, ChunkMsg, JointStateMsg, ReadStatus};
use crate::chunk::{Blend, ChunkPlayer, PlayerConfig};
use crate::safety::{ArmSafety, JointLimit, SafetyConfig};

/// One fake bus: the commands the loop sends, the state it reads, and that state's value.
pub type FakeBus = (Reader<ArmCommandMsg>, Writer<ArmStateMsg>, ArmStateMsg);

/// The loop and both ends of everything it talks to.
pub struct TwoArmLoop {
    /// The loop under test.
    pub ctl: ControlLoop,
    /// Each arm's fake bus, in arm order.
    pub buses: Vec<FakeBus>,
    /// Where a test publishes chunks, as the policy thread would.
    pub chunks: Writer<ChunkMsg>,
    /// The joint state the loop publishes for the policy.
    pub joints: Reader<JointStateMsg>,
    /// One arm's limits (both arms are the same ALOHA follower).
    pub limits: Vec<JointLimit>,
    /// Joints of one arm.
    pub n: usize,
    /// Joints of both arms.
    pub dim: usize,
    /// Actions per chunk.
    pub chunk_len: usize,
}

/// The loop at `period_ns` with 10-step chunks played with `blend`; recorders hold
/// `capacity` samples. 5° (gripper 0.1) per-tick bound, ALOHA follower limits.
pub fn two_arm_loop(period_ns: u64, blend: Blend, capacity: usize) -> TwoArmLoop {
    let arm = firmware_bridge::arm::ArmDescription::aloha_follower();
    let limits = crate::system::SystemConfig::default()
        .arm_limits(&arm)
        .expect("the built-in arm's limits");
    let n = limits.len();
    let (dim, chunk_len) = (2 * n, 10);
    let mut buses = Vec::new();
    let mut ports = Vec::new();
    for a in 0..2 {
        let mut initial = ArmStateMsg::new(n);
        initial.status = ReadStatus::Ok;
        for (p, l) in initial.positions.iter_mut().zip(&limits) {
            *p = 0.5 * (l.min + l.max);
        }
        let (cmd_tx, cmd_rx) = triple_buffer(&ArmCommandMsg::new(n));
        let (state_tx, state_rx) = triple_buffer(&initial);
        let safety = ArmSafety::new(&limits, SafetyConfig::default()).expect("valid limits");
        ports.push(ArmPort::new(
            format!("arm{a}"),
            a * n,
            n,
            state_rx,
            cmd_tx,
            safety,
        ));
        buses.push((cmd_rx, state_tx, initial));
    }
    let (chunks, chunk_rx) = triple_buffer(&ChunkMsg::new(chunk_len * dim));
    let (joint_tx, joints) = triple_buffer(&JointStateMsg::new());
    let player = ChunkPlayer::new(PlayerConfig {
        dim,
        chunk_len,
        step_ns: period_ns,
        blend,
        max_chunks: chunk_len,
    })
    .expect("a valid player config");
    let ctl = ControlLoop::new(
        ports,
        chunk_rx,
        joint_tx,
        player,
        dim,
        3 * period_ns,
        capacity,
    );
    TwoArmLoop {
        ctl,
        buses,
        chunks,
        joints,
        limits,
        n,
        dim,
        chunk_len,
    }
}
