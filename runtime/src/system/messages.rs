//! What the threads hand each other through triple buffers. Every payload is allocated once
//! (its vectors sized at start-up) and then overwritten in place: a publish never allocates.
//! Times are on the injected clock, nanoseconds.

use firmware_bridge::arm::MAX_JOINTS;

/// All cameras' latest frames (camera thread → policy thread).
#[derive(Debug, Clone)]
pub struct FrameSet {
    pub seq: u64,
    /// Capture time: the observation time of everything computed from these frames.
    pub time_ns: u64,
    pub height: usize,
    pub width: usize,
    /// One `height × width × 3` RGB buffer per camera.
    pub frames: Vec<Vec<u8>>,
}

impl FrameSet {
    pub fn new(cameras: usize, height: usize, width: usize) -> Self {
        Self {
            seq: 0,
            time_ns: 0,
            height,
            width,
            frames: vec![vec![0; height * width * 3]; cameras],
        }
    }
}

/// One camera's latest frame (camera thread → an expert thread).
#[derive(Debug, Clone)]
pub struct CameraFrame {
    pub seq: u64,
    pub time_ns: u64,
    pub height: usize,
    pub width: usize,
    pub data: Vec<u8>,
}

impl CameraFrame {
    pub fn new(height: usize, width: usize) -> Self {
        Self {
            seq: 0,
            time_ns: 0,
            height,
            width,
            data: vec![0; height * width * 3],
        }
    }
}

/// An expert's latest output (expert thread → policy thread). `seq == 0`: none yet.
#[derive(Debug, Clone)]
pub struct ExpertOutput {
    pub seq: u64,
    /// Capture time of the frame it was computed from.
    pub obs_time_ns: u64,
    /// The representation head's output (normalised image coordinates; see
    /// `models::representation`).
    pub head: Vec<f32>,
    /// The embedding the policy consumes.
    pub embed: Vec<f32>,
}

impl ExpertOutput {
    pub fn new(head: usize, embed: usize) -> Self {
        Self {
            seq: 0,
            obs_time_ns: 0,
            head: vec![0.0; head],
            embed: vec![0.0; embed],
        }
    }
}

/// The policy's latest action chunk (policy thread → control thread). `seq == 0`: none yet.
#[derive(Debug, Clone)]
pub struct ChunkMsg {
    pub seq: u64,
    /// Observation time of the frames and joint state it was computed from.
    pub obs_time_ns: u64,
    /// `[chunk, action]`, row-major.
    pub actions: Vec<f32>,
}

impl ChunkMsg {
    pub fn new(len: usize) -> Self {
        Self {
            seq: 0,
            obs_time_ns: 0,
            actions: vec![0.0; len],
        }
    }
}

/// The joint state the policy conditions on (control thread → policy thread).
#[derive(Debug, Clone, Copy)]
pub struct JointStateMsg {
    pub seq: u64,
    pub time_ns: u64,
    /// Every arm's joints read completely this tick. The policy never conditions on a
    /// made-up position: it waits for a complete state.
    pub complete: bool,
    pub qpos: [f32; 2 * MAX_JOINTS],
    pub len: usize,
}

impl JointStateMsg {
    pub const fn new() -> Self {
        Self {
            seq: 0,
            time_ns: 0,
            complete: false,
            qpos: [0.0; 2 * MAX_JOINTS],
            len: 0,
        }
    }
}

impl Default for JointStateMsg {
    fn default() -> Self {
        Self::new()
    }
}

/// What one arm's last bus cycle read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadStatus {
    /// Nothing read yet.
    None,
    Ok,
    /// At least one servo did not answer (or answered garbage): the values are not used.
    Failed,
    /// A servo reported a hardware error (alert bit).
    Alert,
}

/// One arm's state after a bus cycle (bus thread → control thread).
#[derive(Debug, Clone, Copy)]
pub struct ArmStateMsg {
    pub seq: u64,
    pub time_ns: u64,
    pub status: ReadStatus,
    /// Joint values in action units (radians; the gripper normalised), valid when `Ok`.
    pub positions: [f32; MAX_JOINTS],
    pub joints: usize,
    /// Bus errors so far (failed servo reads, failed writes, refused goals).
    pub bus_errors: u64,
    /// Write + read time of the last cycle.
    pub cycle_ns: u64,
    /// `seq` of the command that cycle executed: the control loop sends no new command
    /// while the bus has not taken the last one, so no goal is ever skipped on the wire.
    pub cmd_seq: u64,
}

impl ArmStateMsg {
    pub const fn new(joints: usize) -> Self {
        Self {
            seq: 0,
            time_ns: 0,
            status: ReadStatus::None,
            positions: [0.0; MAX_JOINTS],
            joints,
            bus_errors: 0,
            cycle_ns: 0,
            cmd_seq: 0,
        }
    }
}

/// What the control thread tells one arm's bus thread to do this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ArmCommandKind {
    /// Write these goals, then read the state.
    Write,
    /// Write nothing (the servos keep their last goal), read the state.
    Hold,
    /// Torque off (once), then keep reading.
    TorqueOff,
}

#[derive(Debug, Clone, Copy)]
pub struct ArmCommandMsg {
    pub seq: u64,
    pub kind: ArmCommandKind,
    pub goals: [f32; MAX_JOINTS],
    pub joints: usize,
}

impl ArmCommandMsg {
    pub const fn new(joints: usize) -> Self {
        Self {
            seq: 0,
            kind: ArmCommandKind::Hold,
            goals: [0.0; MAX_JOINTS],
            joints,
        }
    }
}
