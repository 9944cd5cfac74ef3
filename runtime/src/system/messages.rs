//! What the threads hand each other through triple buffers. Every payload is allocated once
//! (its vectors sized at start-up) and then overwritten in place: a publish never allocates.
//! Times are on the injected clock, nanoseconds.

use firmware_bridge::arm::MAX_JOINTS;

/// All cameras' latest frames (camera thread → policy thread).
#[derive(Debug, Clone)]
pub struct FrameSet {
    /// Publish counter set by the camera thread, from 1; `0`: no frames yet. The policy
    /// runs once per new value.
    pub seq: u64,
    /// Capture time: the observation time of everything computed from these frames.
    pub time_ns: u64,
    /// Frame height, pixels (every camera shares one size).
    pub height: usize,
    /// Frame width, pixels.
    pub width: usize,
    /// One `height × width × 3` RGB buffer per camera.
    pub frames: Vec<Vec<u8>>,
}

impl FrameSet {
    /// Zeroed frames for `cameras` cameras of `height × width`, `seq` 0 (nothing captured).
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
    /// The camera thread's capture counter (the same value as the [`FrameSet`] it came
    /// with); `0`: nothing captured yet. The expert runs once per new value.
    pub seq: u64,
    /// Capture time (the tick's deadline), ns on the injected clock.
    pub time_ns: u64,
    /// Frame height, pixels.
    pub height: usize,
    /// Frame width, pixels.
    pub width: usize,
    /// The `height × width × 3` RGB bytes.
    pub data: Vec<u8>,
}

impl CameraFrame {
    /// A zeroed `height × width` frame, `seq` 0 (nothing captured).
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
    /// The expert thread's publish counter, from 1.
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
    /// Zeroed outputs of `head` and `embed` values, `seq` 0 (none yet).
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
    /// The policy thread's publish counter, from 1; the control loop takes each new value
    /// once.
    pub seq: u64,
    /// Observation time of the frames and joint state it was computed from.
    pub obs_time_ns: u64,
    /// `[chunk, action]`, row-major.
    pub actions: Vec<f32>,
}

impl ChunkMsg {
    /// A zeroed chunk of `len` values (`chunk × action`), `seq` 0 (none yet).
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
    /// The control thread's tick counter, from 1; `0`: no state yet.
    pub seq: u64,
    /// The control tick it was read at (the tick's deadline), ns on the injected clock.
    pub time_ns: u64,
    /// Every arm's joints read completely this tick. The policy never conditions on a
    /// made-up position: it waits for a complete state.
    pub complete: bool,
    /// Every arm's joints in action order (each arm at its offset): radians, the
    /// grippers normalised. Only the first `len` are meaningful.
    pub qpos: [f32; 2 * MAX_JOINTS],
    /// How many values of `qpos` the arms fill.
    pub len: usize,
}

impl JointStateMsg {
    /// An empty, incomplete state, `seq` 0.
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
    /// Every servo answered; the positions are measurements.
    Ok,
    /// At least one servo did not answer (or answered garbage): the values are not used.
    Failed,
    /// A servo reported a hardware error (alert bit).
    Alert,
}

/// One arm's state after a bus cycle (bus thread → control thread).
#[derive(Debug, Clone, Copy)]
pub struct ArmStateMsg {
    /// The bus thread's cycle counter, from 1 (the start-up read's state carries 0).
    pub seq: u64,
    /// When the cycle began, ns on the injected clock; the control loop treats an older
    /// state than its staleness bound as a failed read.
    pub time_ns: u64,
    /// How the cycle's read went.
    pub status: ReadStatus,
    /// Joint values in action units (radians; the gripper normalised), valid when `Ok`.
    pub positions: [f32; MAX_JOINTS],
    /// How many of `positions` the arm has.
    pub joints: usize,
    /// Bus errors so far (failed servo reads, failed writes, refused goals).
    pub bus_errors: u64,
    /// Write + read time of the last cycle, ns.
    pub cycle_ns: u64,
    /// `seq` of the command that cycle executed: the control loop sends no new command
    /// while the bus has not taken the last one, so no goal is ever skipped on the wire.
    pub cmd_seq: u64,
}

impl ArmStateMsg {
    /// A state of `joints` joints with nothing read yet ([`ReadStatus::None`]).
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

/// One tick's command for one arm (control thread → that arm's bus thread).
#[derive(Debug, Clone, Copy)]
pub struct ArmCommandMsg {
    /// The control thread's per-arm command counter, from 1; the bus thread echoes it back
    /// as [`ArmStateMsg::cmd_seq`].
    pub seq: u64,
    /// Write, hold or torque off.
    pub kind: ArmCommandKind,
    /// Goals in action units (radians; the gripper normalised), already through the safety
    /// layer; used only with [`ArmCommandKind::Write`].
    pub goals: [f32; MAX_JOINTS],
    /// How many of `goals` the arm has.
    pub joints: usize,
}

impl ArmCommandMsg {
    /// A hold command for `joints` joints, `seq` 0.
    pub const fn new(joints: usize) -> Self {
        Self {
            seq: 0,
            kind: ArmCommandKind::Hold,
            goals: [0.0; MAX_JOINTS],
            joints,
        }
    }
}
