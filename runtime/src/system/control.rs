//! The control thread: at every tick of an absolute-deadline ticker it takes each arm's
//! latest state, hands the joint state to the policy, plays the latest chunk back for the
//! tick's time, passes each arm's target through its safety layer and publishes the
//! command to that arm's bus thread, which picks it up on its own timer (see
//! [`super::bus::BusSchedule`]: it is never woken). A tick reads and writes only
//! preallocated buffers through wait-free triple buffers: no allocation, no lock, no
//! system call but the clocks.

use std::sync::atomic::{AtomicBool, Ordering};

use firmware_bridge::arm::MAX_JOINTS;

use super::messages::{
    ArmCommandKind, ArmCommandMsg, ArmStateMsg, ChunkMsg, JointStateMsg, ReadStatus,
};
use super::record::TickRecorder;
use crate::chunk::{ChunkPlayer, Playback};
use crate::clock::Clock;
use crate::latency::LatencyRecorder;
use crate::safety::{ArmRead, ArmSafety, Command};
use crate::sync::triple_buffer::{Reader, Writer};
use crate::ticker::{OverrunPolicy, Ticker};

/// One arm as the control thread sees it.
pub struct ArmPort {
    /// What the report calls it (ALOHA: left, right).
    pub name: String,
    /// Index of this arm's first value in an action (ALOHA: 0 and 7).
    pub offset: usize,
    /// The arm's joints: values of the action from `offset` on.
    pub joints: usize,
    /// The arm's latest state, from its bus thread.
    pub state: Reader<ArmStateMsg>,
    /// The arm's commands, to its bus thread.
    pub command: Writer<ArmCommandMsg>,
    /// The arm's safety layer: every target passes through it before it is commanded.
    pub safety: ArmSafety,
    seq: u64,
    /// Ticks that commanded new goals ([`ArmCommandKind::Write`]).
    pub writes: u64,
    /// Ticks whose state was not a fresh, complete read (failed, alert, or older than the
    /// staleness bound).
    pub failed_reads: u64,
    /// Ticks skipped for this arm because its bus thread had not yet taken the last command
    /// (a slow bus cycle): replacing a command not yet written would skip a goal on the wire
    /// and break the per-tick bound there.
    pub bus_behind: u64,
    /// Ticks before the first chunk (the arm held its start pose).
    pub warmup_ticks: u64,
    writes_while_failing: u64,
    /// The most goals written while the arm's reads kept failing (counted from the last
    /// good read): how long the safety layer kept moving a blind arm.
    pub max_writes_while_failing: u64,
}

impl ArmPort {
    /// The arm at `offset` in the action with `joints` joints, wired to its bus thread's
    /// buffers; every count at zero.
    pub fn new(
        name: String,
        offset: usize,
        joints: usize,
        state: Reader<ArmStateMsg>,
        command: Writer<ArmCommandMsg>,
        safety: ArmSafety,
    ) -> Self {
        Self {
            name,
            offset,
            joints,
            state,
            command,
            safety,
            seq: 0,
            writes: 0,
            failed_reads: 0,
            bus_behind: 0,
            warmup_ticks: 0,
            writes_while_failing: 0,
            max_writes_while_failing: 0,
        }
    }
}

/// What the control loop counted.
#[derive(Debug)]
pub struct ControlStats {
    /// Chunks the player took.
    pub chunks: u64,
    /// Ticks after the first chunk with nothing left to play (the safety layer got no
    /// target).
    pub starved: u64,
    /// Per played tick: age of the played chunk's observation, ns.
    pub chunk_age_ns: LatencyRecorder,
}

/// The control thread's state between ticks: the arms, the chunk player and the buffers to
/// and from the policy. Everything is allocated by [`ControlLoop::new`].
pub struct ControlLoop {
    /// The arms, in action order.
    pub arms: Vec<ArmPort>,
    chunks: Reader<ChunkMsg>,
    last_chunk_seq: u64,
    joint_state: Writer<JointStateMsg>,
    joint_seq: u64,
    player: ChunkPlayer,
    target: Vec<f32>,
    last_fresh_ns: Option<u64>,
    /// A state older than this is treated as a failed read (its bus thread is stuck).
    stale_state_ns: u64,
    /// What the loop counted so far.
    pub stats: ControlStats,
    /// Optional per-tick record of the measured joints (`midmoe eval`); None: off.
    recorder: Option<TickRecorder>,
}

impl ControlLoop {
    /// `dim`: values per action (the arms' joints, in arm order). `stale_state_ns`: an arm
    /// state older than this counts as a failed read. `capacity`: samples kept by the
    /// chunk-age recorder.
    pub fn new(
        arms: Vec<ArmPort>,
        chunks: Reader<ChunkMsg>,
        joint_state: Writer<JointStateMsg>,
        player: ChunkPlayer,
        dim: usize,
        stale_state_ns: u64,
        capacity: usize,
    ) -> Self {
        Self {
            arms,
            chunks,
            last_chunk_seq: 0,
            joint_state,
            joint_seq: 0,
            player,
            target: vec![0.0; dim],
            last_fresh_ns: None,
            stale_state_ns,
            stats: ControlStats {
                chunks: 0,
                starved: 0,
                chunk_age_ns: LatencyRecorder::with_capacity(capacity),
            },
            recorder: None,
        }
    }

    /// Records every tick's measured joint positions into `recorder` (preallocated: a
    /// tick still allocates nothing).
    pub fn with_recorder(mut self, recorder: TickRecorder) -> Self {
        self.recorder = Some(recorder);
        self
    }

    /// The tick record, if one was attached.
    pub fn take_recorder(&mut self) -> Option<TickRecorder> {
        self.recorder.take()
    }

    /// One control tick at `now_ns`.
    pub fn tick(&mut self, now_ns: u64) {
        // 1. Each arm's latest state → the joint state the policy conditions on.
        let js = self.joint_state.input();
        js.complete = true;
        js.len = 0;
        for arm in &mut self.arms {
            arm.state.update();
            let s = arm.state.output();
            let fresh = now_ns.saturating_sub(s.time_ns) <= self.stale_state_ns;
            if s.status != ReadStatus::Ok || !fresh {
                js.complete = false;
            }
            let end = (arm.offset + arm.joints).min(js.qpos.len());
            js.qpos[arm.offset..end].copy_from_slice(&s.positions[..end - arm.offset]);
            js.len = js.len.max(end);
        }
        self.joint_seq += 1;
        js.seq = self.joint_seq;
        js.time_ns = now_ns;
        if let Some(r) = &mut self.recorder {
            r.record(now_ns, js.complete, &js.qpos[..js.len]);
        }
        self.joint_state.publish();

        // 2. A new chunk joins the player.
        if self.chunks.update() {
            let c = self.chunks.output();
            if c.seq != 0 && c.seq != self.last_chunk_seq {
                self.last_chunk_seq = c.seq;
                // A chunk of the wrong length is refused by the player; the arms then
                // starve and hold, which the watchdog and the report show.
                if self.player.push(c.seq, c.obs_time_ns, &c.actions).is_ok() {
                    self.stats.chunks += 1;
                }
            }
        }

        // 3. Playback for this tick's time.
        let target = match self.player.sample(now_ns, &mut self.target) {
            Playback::Fresh { age_ns, .. } => {
                self.last_fresh_ns = Some(now_ns);
                self.stats.chunk_age_ns.record(age_ns);
                true
            }
            Playback::Starved => {
                // Starvation before the first chunk is start-up, not a starved chunk.
                if self.stats.chunks > 0 {
                    self.stats.starved += 1;
                }
                false
            }
        };

        // 4. Safety, then one command per arm.
        for arm in &mut self.arms {
            let s = arm.state.output();
            if s.cmd_seq < arm.seq {
                arm.bus_behind += 1;
                continue;
            }
            let fresh = now_ns.saturating_sub(s.time_ns) <= self.stale_state_ns;
            let read = match s.status {
                ReadStatus::Ok if fresh => ArmRead::Ok(&s.positions[..arm.joints]),
                ReadStatus::Alert => ArmRead::Alert,
                _ => ArmRead::Failed,
            };
            let failing = !matches!(read, ArmRead::Ok(_));
            if failing {
                arm.failed_reads += 1;
            }
            let t = target.then(|| &self.target[arm.offset..arm.offset + arm.joints]);
            let out = arm.command.input();
            arm.seq += 1;
            out.seq = arm.seq;
            out.joints = arm.joints;
            if self.stats.chunks == 0 {
                // Warm-up: until the policy's first chunk the arms hold their start pose
                // (torque on, nothing written) and the safety layer's watchdog has not
                // started — a first inference slower than the watchdog is not a failure.
                out.kind = ArmCommandKind::Hold;
                arm.warmup_ticks += 1;
                arm.command.publish();
                continue;
            }
            match arm.safety.step(now_ns, read, t, self.last_fresh_ns) {
                Command::Write(goals) => {
                    let n = goals.len().min(MAX_JOINTS);
                    out.goals[..n].copy_from_slice(&goals[..n]);
                    out.kind = ArmCommandKind::Write;
                    arm.writes += 1;
                    if failing {
                        arm.writes_while_failing += 1;
                        arm.max_writes_while_failing =
                            arm.max_writes_while_failing.max(arm.writes_while_failing);
                    }
                }
                Command::Hold => out.kind = ArmCommandKind::Hold,
                Command::TorqueOff => out.kind = ArmCommandKind::TorqueOff,
            }
            if !failing {
                arm.writes_while_failing = 0;
            }
            arm.command.publish();
        }
    }
}

/// What the control thread's timing was.
#[derive(Debug)]
pub struct ControlTiming {
    /// Ticks run.
    pub ticks: u64,
    /// Deadlines skipped because a tick overran.
    pub missed_ticks: u64,
    /// Per tick: wake-up lateness against the absolute deadline, ns.
    pub jitter_ns: LatencyRecorder,
    /// Per tick: wall time of [`ControlLoop::tick`], ns.
    pub tick_ns: LatencyRecorder,
    /// Per tick: the control thread's CPU time in [`ControlLoop::tick`], ns.
    pub tick_cpu_ns: LatencyRecorder,
}

/// This thread's CPU time, ns.
pub fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the clock always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Runs `ctl` every `period_ns` on absolute deadlines from `epoch_ns` until `ticks` ticks have run or `stop` is
/// set. Overruns are skipped (a late tick never replays the ticks it missed: the robot
/// moves on the current time) and counted.
pub fn run_control<C: Clock + ?Sized>(
    ctl: &mut ControlLoop,
    clock: &C,
    epoch_ns: u64,
    period_ns: u64,
    ticks: u64,
    stop: &AtomicBool,
    capacity: usize,
) -> ControlTiming {
    let mut timing = ControlTiming {
        ticks: 0,
        missed_ticks: 0,
        jitter_ns: LatencyRecorder::with_capacity(capacity),
        tick_ns: LatencyRecorder::with_capacity(capacity),
        tick_cpu_ns: LatencyRecorder::with_capacity(capacity),
    };
    let mut ticker = Ticker::new(epoch_ns, period_ns, OverrunPolicy::SkipMissed);
    while timing.ticks < ticks && !stop.load(Ordering::Relaxed) {
        let tick = ticker.wait(clock);
        timing.missed_ticks += tick.missed;
        timing.jitter_ns.record(tick.late_ns);
        let (began, cpu) = (clock.now_ns(), thread_cpu_ns());
        ctl.tick(tick.deadline_ns);
        timing
            .tick_cpu_ns
            .record(thread_cpu_ns().saturating_sub(cpu));
        timing.tick_ns.record(clock.now_ns().saturating_sub(began));
        timing.ticks += 1;
    }
    timing
}
