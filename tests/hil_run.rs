//! Hardware-in-the-loop: the whole system — synthetic cameras, the `tiny` experts and
//! policy on their threads, the 50 Hz control loop, the safety layer, one bus thread per
//! arm — against two simulated ALOHA follower arms over pseudo-terminals: 500 ticks, or
//! until the event a test waits for.
//!
//! Every byte the host writes to a bus passes through [`WireCheck`], which decodes the
//! Goal Position sync writes itself (`support/wire.rs`) and checks them against the joint
//! limits and the per-tick bound: an independent check of the safety layer at the wire. It
//! also decodes the positions the servos report back, since a resume after a stop is
//! bounded from where the arm was measured, not from the last goal.
//!
//! Nothing here depends on how fast the machine is: each run is a fixed number of ticks
//! (late ones skipped and counted) or ends on an event with a deadline only a hang
//! reaches, and what is asserted is counted against what the run itself reports it did,
//! never against a number of writes or chunks per second.
//!
//! The allocation counter is process-wide (every thread that opted in, in any run), so the
//! runs take turns ([`RUNS`]): each report's `allocations_after_start` is its own run's,
//! and every test asserts it is 0 — through failed reads, stops, holds and stalls too.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use firmware_bridge::arm::{ArmDescription, Joint};
use firmware_bridge::driver::{Driver, DriverConfig, ServoState, SyncReadMode};
use firmware_bridge::protocol::{Parser, decode, fast_blocks};
use firmware_bridge::sim::{FaultRates, PtySim, SimConfig, SimControl, SimStats, serve_pty};
use firmware_bridge::transport::serial::SerialTransport;
use firmware_bridge::transport::{Transport, TransportError};
use models::config::ModelConfig;
use models::policy::{Policy, policy_spec};
use models::weights::WeightSet;
use runtime::clock::{Clock, MonotonicClock};
use runtime::observe::Camera;
use runtime::observe::synthetic::aloha_synthetic_cameras;
use runtime::system::bus::ArmBus;
use runtime::system::{ReadyArm, RunLabels, SystemConfig, run_system};
use runtime::telemetry::RunReport;

#[path = "support/wire.rs"]
mod wire;

// Counts the run's own threads only (see midmoe_alloc_count): libtest and the
// simulators in this process do not count.
#[global_allocator]
static ALLOC: midmoe_alloc_count::CountingAllocator = midmoe_alloc_count::CountingAllocator;

/// What the wire saw: every Goal Position written, checked as it goes.
#[derive(Default)]
struct WireLog {
    /// Per servo ID: the last goal written, pulses.
    last: HashMap<u8, i32>,
    violations: Vec<String>,
    /// Goal Position sync writes, bring-up's first one included.
    writes: u64,
    /// Goal writes with a step beyond the per-tick bound from the last goal but within it
    /// of a position the servo reported since (the safety layer resuming after a stop);
    /// the run's first write after bring-up is not counted (it starts from a measurement).
    resumes: u64,
    /// Goal writes after `silent_since` (set by the test when the bus goes silent), until
    /// `spoke_again` (set when it answers again).
    writes_while_silent: u64,
    /// Requests of any kind written meanwhile.
    requests_while_silent: u64,
    silent_since: Option<Instant>,
    spoke_again: bool,
    /// Goal writes after `spoke_again`.
    writes_after_silence: u64,
    /// When the control loop's first goal write went out (bring-up's is earlier).
    first_control_write: Option<Instant>,
    /// Fast Sync Read replies in which every servo read reported a valid state.
    states_read: u64,
}

/// Positions one servo reported since its last goal write (the most recent `REPORTS`).
const REPORTS: usize = 16;

#[derive(Clone, Copy, Default)]
struct Reported {
    pulses: [i32; REPORTS],
    len: usize,
    next: usize,
}

impl Reported {
    fn push(&mut self, pulses: i32) {
        self.pulses[self.next] = pulses;
        self.next = (self.next + 1) % REPORTS;
        self.len = (self.len + 1).min(REPORTS);
    }
    fn iter(&self) -> impl Iterator<Item = i32> + '_ {
        self.pulses[..self.len].iter().copied()
    }
}

struct WireCheck {
    inner: SerialTransport,
    arm: ArmDescription,
    max_step_rad: f64,
    gripper_max_step: f64,
    /// The servos the state reads ask for.
    read_ids: Vec<u8>,
    /// The replies, as the host reads them.
    replies: Box<Parser<1024>>,
    /// Per servo ID.
    reported: Box<[Reported; 256]>,
    log: Arc<Mutex<WireLog>>,
}

impl WireCheck {
    fn check(&mut self, bytes: &[u8]) {
        let mut scratch = [0u8; 1024];
        let Ok((packet, _)) = decode(bytes, &mut scratch) else {
            return;
        };
        let log = Arc::clone(&self.log);
        let mut log = log.lock().unwrap();
        let silent = log.silent_since.is_some() && !log.spoke_again;
        if silent {
            log.requests_while_silent += 1;
        }
        let (mut beyond, mut unexplained) = (false, false);
        let goal_write = wire::each_goal(packet.instruction, packet.params, |id, pulses| {
            match self.check_goal(&mut log, id, pulses) {
                Step::Within => {}
                Step::FromReported => beyond = true,
                Step::Beyond => unexplained = true,
            }
            self.reported[usize::from(id)] = Reported::default();
        });
        if goal_write {
            // Bring-up's write is the first; the run's first write starts from a measurement.
            if beyond && !unexplained && log.writes >= 2 {
                log.resumes += 1;
            }
            log.writes += 1;
            if log.writes == 2 {
                log.first_control_write = Some(Instant::now());
            }
            if silent {
                log.writes_while_silent += 1;
            } else if log.spoke_again {
                log.writes_after_silence += 1;
            }
        }
    }

    fn check_goal(&self, log: &mut WireLog, id: u8, pulses: i32) -> Step {
        if let Some(violation) = wire::limit_violation(&self.arm, id, pulses) {
            log.violations.push(violation);
        }
        let Some(joint) = self.arm.joints().iter().find(|j| j.id == id) else {
            return Step::Within;
        };
        let (bound, (lo, hi)) = self.bound(joint);
        let Some(prev) = log.last.insert(id, pulses) else {
            return Step::Within;
        };
        let step = f64::from((pulses - prev).abs());
        if step <= bound {
            return Step::Within;
        }
        // After a stop (`max_failed_reads` failed reads in a row) the safety layer resumes
        // from the measured position, clamped into the limits: the step is bounded from a
        // position the servo reported after the last goal, and only then may it be larger.
        let from_reported = self.reported[usize::from(id)]
            .iter()
            .any(|p| f64::from((pulses - p.clamp(lo, hi)).abs()) <= bound);
        if from_reported {
            Step::FromReported
        } else {
            log.violations.push(format!(
                "{}: step {prev} → {pulses} exceeds {bound:.1} pulses from the last goal and from every position reported since",
                joint.name
            ));
            Step::Beyond
        }
    }

    /// The per-tick bound in pulses (+1 for rounding), and the goal range of the safety
    /// layer's limits in pulses.
    fn bound(&self, joint: &Joint) -> (f64, (i32, i32)) {
        match &joint.gripper {
            Some(_) => {
                let (closed, open) = (
                    joint.gripper_goal_pulses(0.0).unwrap(),
                    joint.gripper_goal_pulses(1.0).unwrap(),
                );
                let full = f64::from((open - closed).abs());
                (
                    full * self.gripper_max_step + 1.0,
                    (closed.min(open), closed.max(open)),
                )
            }
            None => (
                self.max_step_rad * 4096.0 / std::f64::consts::TAU + 1.0,
                joint.goal_pulse_range().unwrap(),
            ),
        }
    }

    /// Records the positions of every Fast Sync Read reply the host reads.
    fn observe_replies(&mut self, mut bytes: &[u8]) {
        loop {
            let (used, event) = self.replies.feed(bytes);
            bytes = &bytes[used..];
            match event {
                Some(Ok(packet)) => {
                    let ids = &self.read_ids;
                    let asked = |id: u8| ids.contains(&id).then_some(ServoState::LENGTH as u16);
                    if let Ok(blocks) = fast_blocks(&packet, asked) {
                        let mut valid = 0;
                        for block in blocks.map_while(Result::ok) {
                            // Error bits other than the alert flag void the values.
                            if block.error.0 & 0x7F == 0
                                && let Some(state) = ServoState::decode(block.id, block.data, false)
                            {
                                self.reported[usize::from(block.id)].push(state.position_raw);
                                valid += 1;
                            }
                        }
                        if valid == self.read_ids.len() {
                            self.log.lock().unwrap().states_read += 1;
                        }
                    }
                }
                Some(Err(_)) => {}
                None if bytes.is_empty() => break,
                None => {}
            }
        }
    }
}

/// How a goal moved from the last one written to its servo.
enum Step {
    Within,
    /// Beyond the bound from the last goal, within it from a reported position.
    FromReported,
    Beyond,
}

impl Transport for WireCheck {
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.check(bytes);
        // A new request: what is left of an earlier reply is not this one's.
        self.replies.reset();
        self.inner.write_all(bytes)
    }
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        let n = self.inner.read(buf, timeout)?;
        self.observe_replies(&buf[..n]);
        Ok(n)
    }
    fn clear_input(&mut self) -> Result<(), TransportError> {
        self.replies.reset();
        self.inner.clear_input()
    }
    fn baud(&self) -> u32 {
        self.inner.baud()
    }
}

struct Run {
    report: RunReport,
    logs: Vec<Arc<Mutex<WireLog>>>,
    /// Per arm: what its simulator served, dropped and damaged.
    sims: Vec<SimStats>,
}

/// What the side thread of a run gets: the simulators' controls, the wire logs, and the
/// run's stop flag.
type During = Box<dyn FnOnce(Vec<SimControl>, Vec<Arc<Mutex<WireLog>>>, Arc<AtomicBool>) + Send>;

/// Held for the whole of a run: the allocation counter counts every opted-in thread of the
/// process, so a run starting (its threads allocate as they set up) inside another's
/// measured window would add to that one's `allocations_after_start`.
static RUNS: Mutex<()> = Mutex::new(());

/// Runs `tiny` for `cfg.duration_s` (or until `during` sets the stop flag) against two
/// simulated arms; `during` runs on a side thread while it runs. One run at a time.
fn run_tiny(cfg: SystemConfig, faults: FaultRates, during: During) -> Run {
    let _one_at_a_time = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let model = ModelConfig::load("tiny").unwrap();
    let ws = WeightSet::deterministic(&policy_spec(&model).unwrap());
    let policy = Policy::new(&model, &ws, &[], cfg.seed).unwrap();
    let arm = ArmDescription::aloha_follower();
    let mut sims: Vec<PtySim> = Vec::new();
    let mut arms = Vec::new();
    let mut logs = Vec::new();
    for i in 0..2u64 {
        let mut sc = SimConfig::from_arm(&arm);
        sc.return_delay = Some(0);
        sc.faults = faults;
        sc.seed = 11 + i;
        let sim = serve_pty(sc, None).unwrap();
        // As `midmoe run` does: the stand-in for hardware answers on time (where permitted).
        let _ = sim.set_realtime(78);
        let inner = SerialTransport::open(sim.client_path(), arm.baud_rate()).unwrap();
        // Sized up front: the check runs on the bus thread, whose allocations the run counts.
        let log = Arc::new(Mutex::new(WireLog {
            last: HashMap::with_capacity(64),
            violations: Vec::with_capacity(64),
            ..WireLog::default()
        }));
        let t = WireCheck {
            inner,
            arm: arm.clone(),
            max_step_rad: f64::from(cfg.max_step_deg).to_radians(),
            gripper_max_step: f64::from(cfg.gripper_max_step),
            read_ids: arm.read_ids(),
            replies: Box::new(Parser::new()),
            reported: Box::new([Reported::default(); 256]),
            log: Arc::clone(&log),
        };
        let driver = Driver::new(
            Box::new(t) as Box<dyn Transport>,
            DriverConfig {
                // CI shares two cores between several of these runs and the simulators.
                host_latency: Duration::from_millis(8),
                ..DriverConfig::default()
            },
        )
        .unwrap();
        let (bus, initial) =
            ArmBus::bring_up(driver, arm.clone(), SyncReadMode::Fast, true).unwrap();
        arms.push(ReadyArm {
            name: ["left", "right"][i as usize].to_owned(),
            bus,
            initial,
        });
        logs.push(log);
        sims.push(sim);
    }
    let cameras: Vec<Box<dyn Camera>> = aloha_synthetic_cameras(96, 128, cfg.seed)
        .into_iter()
        .map(|c| Box::new(c) as Box<dyn Camera>)
        .collect();
    let controls = sims.iter().map(|s| s.control().clone()).collect();
    let side_logs = logs.clone();
    let stop = Arc::new(AtomicBool::new(false));
    let side_stop = Arc::clone(&stop);
    let side = std::thread::spawn(move || during(controls, side_logs, side_stop));
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
    let report = run_system(
        &cfg,
        policy.into_parts(),
        cameras,
        arms,
        clock,
        stop,
        RunLabels {
            model: "tiny".into(),
            backend: "cpu".into(),
        },
    )
    .unwrap();
    side.join().unwrap();
    let sims = sims.into_iter().map(|s| s.stop().unwrap()).collect();
    Run { report, logs, sims }
}

/// A side thread that does nothing.
fn idle() -> During {
    Box::new(|_, _, _| {})
}

fn base_config() -> SystemConfig {
    SystemConfig {
        duration_s: 10.0,
        expert_hz: 20.0,
        camera_hz: 25.0,
        // mlockall is process-wide: five runs share this test process (rt_mlockall.rs
        // tests it on its own).
        mlockall: false,
        ..SystemConfig::default()
    }
}

/// A run that the side thread ends on an event.
fn until_stopped() -> SystemConfig {
    SystemConfig {
        // Ended by the side thread; this only bounds a hang.
        duration_s: HANG.as_secs_f64() + 60.0,
        ..base_config()
    }
}

/// No goal outside the limits or beyond the per-tick bound at the wire; the steps that
/// were bounded from a reported position instead of the last goal are no more than the
/// ticks the safety layer spent stopped on failed reads (each resume follows such a stop),
/// so a run without a stop must keep every step within the bound of the last goal. Each
/// arm's goal writes at the wire are the ones the run reports: bring-up's first, then one
/// per written tick (the last command may end the run untaken). And after warm-up no
/// thread of the run allocated (cameras, experts, policy, control, bus and this tap).
fn assert_clean(run: &Run) {
    let stops = run
        .report
        .safety_by_kind
        .get("reads_failed")
        .copied()
        .unwrap_or(0);
    let mut resumes = 0;
    for (a, log) in run.logs.iter().enumerate() {
        let log = log.lock().unwrap();
        assert!(
            log.violations.is_empty(),
            "arm {a}: {} wire violations, first: {:?}",
            log.violations.len(),
            log.violations.first()
        );
        resumes += log.resumes;
        let reported = run.report.arms[a].writes;
        assert!(
            (reported..=reported + 1).contains(&log.writes),
            "arm {a}: {} goal writes at the wire, {reported} reported",
            log.writes
        );
    }
    assert!(
        resumes <= stops,
        "{resumes} resumes from a measurement, {stops} ticks stopped on failed reads"
    );
    // Last: a violation found above allocated its message on a bus thread.
    assert_eq!(
        run.report.allocations_after_start,
        Some(0),
        "allocations after warm-up"
    );
}

/// Goal writes the control loop sent to arm `log` (bring-up's write excluded).
fn control_writes(log: &Mutex<WireLog>) -> u64 {
    log.lock().unwrap().writes.saturating_sub(1)
}

/// Waits until `done` holds, for at most `HANG` (the bound only a hang reaches).
fn wait_for(done: impl Fn() -> bool) -> bool {
    let deadline = Instant::now() + HANG;
    while !done() {
        if Instant::now() > deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    true
}

/// How long a run that ends on an event may take: only a hang gets there.
const HANG: Duration = Duration::from_secs(300);

/// The whole system for 500 ticks (however late: a late tick is skipped and counted).
/// What it wrote is counted against the run's own report, not against a rate.
#[test]
fn five_hundred_ticks_every_goal_within_limits() {
    let run = run_tiny(base_config(), FaultRates::default(), idle());
    let r = &run.report;
    println!("{}", r.table());
    assert_eq!(r.ticks, 500, "{r:?}");
    let most = run.logs.iter().map(|l| control_writes(l)).max().unwrap();
    for (a, log) in run.logs.iter().enumerate() {
        assert!(control_writes(log) > 0, "arm {a} was never commanded");
    }
    // A goal is written only from a fresh chunk, which covers at most its 10 ticks.
    assert!(
        r.chunks * 10 >= most,
        "{most} writes from {} chunks",
        r.chunks
    );
    assert!(r.policy_ms.p50 > 0.0 && r.ddim_step_ms.p50 > 0.0);
    assert_eq!(r.experts.len(), 2);
    for (name, e) in &r.experts {
        assert!(e.runs > 0, "expert {name} never ran");
    }
    // (No assertion on bus errors: on a loaded 2-core machine a reply can miss its
    // timeout even on a fault-free simulated bus; the retry recovers it and it is counted.)
    assert_clean(&run);
}

#[test]
fn two_percent_bus_faults_keep_running_and_are_reported() {
    let faults = FaultRates {
        drop: 0.02,
        ..FaultRates::default()
    };
    let run = run_tiny(base_config(), faults, idle());
    let r = &run.report;
    println!("{}", r.table());
    // A fixed number of ticks, however late: a late one is skipped and counted.
    assert_eq!(r.ticks, 500);
    // Every dropped reply is reported on its arm (a timeout, whether the driver's retry
    // recovered it or the read failed for that tick), and the run went on commanding.
    for (a, (arm, sim)) in r.arms.iter().zip(&run.sims).enumerate() {
        assert!(sim.dropped > 0, "arm {a}: the simulator dropped nothing");
        assert!(
            arm.bus_errors >= sim.dropped && arm.writes > 0,
            "arm {a}: {arm:?}, {} replies dropped",
            sim.dropped
        );
    }
    assert_eq!(
        r.bus_errors,
        r.arms.iter().map(|a| a.bus_errors).sum::<u64>()
    );
    assert_clean(&run);
}

#[test]
fn a_stalled_expert_is_masked_and_reported() {
    let cfg = SystemConfig {
        stall_expert: Some((1, 3.0)),
        ..base_config()
    };
    let max_age = cfg.staleness.max_age_ms;
    let run = run_tiny(cfg, FaultRates::default(), idle());
    let r = &run.report;
    println!("{}", r.table());
    let (stalled, healthy): (Vec<_>, Vec<_>) =
        r.experts.iter().partition(|(n, _)| n.starts_with("1:"));
    let stalled = stalled[0].1;
    // Masked on policy cycles after the stall: the policy went on without it.
    assert!(stalled.masked > 0, "{stalled:?}");
    assert!(stalled.staleness_ms.max > max_age, "{stalled:?}");
    assert!(
        healthy.iter().all(|(_, e)| e.masked < stalled.masked),
        "{healthy:?}"
    );
    assert_clean(&run);
}

/// From `nan_after` on, every chunk has NaN in the left arm's first joint (every step of
/// it): the left arm is held (nothing written), the right arm goes on. Waits for that to
/// have happened — chunks made after `nan_after` played on 20 ticks of the right arm while
/// the left arm's state was read 20 times — however long the machine takes to get there.
#[test]
fn a_policy_producing_nan_is_held() {
    let nan_after = Duration::from_secs(4);
    let cfg = SystemConfig {
        nan_after_s: Some(nan_after.as_secs_f64()),
        ..until_stopped()
    };
    // A chunk made before `nan_after` plays for at most its own ticks after it.
    let chunk = ModelConfig::load("tiny").unwrap().action.chunk;
    let reach = Duration::from_secs_f64(chunk as f64 / cfg.rate_hz);
    // For a goal write that leaves its tick late on a busy machine.
    let slack = Duration::from_secs(2);
    let marks = Arc::new(Mutex::new(Vec::new()));
    let side_marks = Arc::clone(&marks);
    let run = run_tiny(
        cfg,
        FaultRates::default(),
        Box::new(move |_, logs, stop| {
            let commanded = || {
                logs.iter()
                    .all(|l| l.lock().unwrap().first_control_write.is_some())
            };
            if wait_for(commanded) {
                // The NaN starts `nan_after` past the run's start, which is before its first
                // goal write: from `mark` on, a goal comes only from a NaN chunk.
                let first = logs
                    .iter()
                    .filter_map(|l| l.lock().unwrap().first_control_write)
                    .min()
                    .unwrap();
                let mark = first + nan_after + reach + slack;
                std::thread::sleep(mark.saturating_duration_since(Instant::now()));
                let at_mark: Vec<(u64, u64)> = logs
                    .iter()
                    .map(|l| {
                        let l = l.lock().unwrap();
                        (l.writes, l.states_read)
                    })
                    .collect();
                *side_marks.lock().unwrap() = at_mark.clone();
                wait_for(|| {
                    let (left, right) = (logs[0].lock().unwrap(), logs[1].lock().unwrap());
                    right.writes >= at_mark[1].0 + 20 && left.states_read >= at_mark[0].1 + 20
                });
            }
            stop.store(true, Ordering::Relaxed);
        }),
    );
    let r = &run.report;
    println!("{}", r.table());
    let marks = marks.lock().unwrap();
    assert_eq!(marks.len(), 2, "the arms were never commanded");
    let (left, right) = (run.logs[0].lock().unwrap(), run.logs[1].lock().unwrap());
    assert!(
        right.writes >= marks[1].0 + 20 && left.states_read >= marks[0].1 + 20,
        "the run ended before NaN chunks played: right arm {} writes, left arm {} reads since",
        right.writes - marks[1].0,
        left.states_read - marks[0].1
    );
    // NaN is never written: the left arm holds.
    assert_eq!(
        left.writes, marks[0].0,
        "goal writes to the left arm from NaN chunks"
    );
    drop((left, right));
    let non_finite: u64 = r
        .safety_by_kind
        .iter()
        .filter(|(k, _)| k.to_lowercase().contains("finite"))
        .map(|(_, n)| *n)
        .sum();
    assert!(non_finite > 0, "{:?}", r.safety_by_kind);
    assert_clean(&run);
}

/// The bus goes silent while the arms are commanded: at most `max_failed_reads` + 1 goal
/// writes follow, then none while it stays silent (20 cycles). Then it answers again and the
/// arms are commanded again, resuming from their measured positions (checked at the wire).
#[test]
fn a_silent_bus_stops_commanding_within_the_bound_and_resumes() {
    let mut cfg = until_stopped();
    // Without state the policy starves, and the watchdog's torque-off (latched) would come
    // after a silence as long as a loaded machine makes 20 cycles: it holds instead, so the
    // arms can resume.
    cfg.safety.torque_off_after_ns = 0;
    let bound = u64::from(cfg.safety.max_failed_reads);
    // A bus cycle sends at most a write, a read and its retry.
    let cycles_requests = 3;
    let run = run_tiny(
        cfg,
        FaultRates::default(),
        Box::new(move |controls, logs, stop| {
            // Silent while the arms are being commanded, however long that takes to start.
            wait_for(|| logs.iter().all(|l| control_writes(l) >= 50));
            for (c, log) in controls.iter().zip(&logs) {
                log.lock().unwrap().silent_since = Some(Instant::now());
                c.set_silent(true);
            }
            // Then 20 bus cycles, well past the `bound` failed reads that stop the arm.
            wait_for(|| {
                logs.iter()
                    .all(|l| l.lock().unwrap().requests_while_silent >= 20 * cycles_requests)
            });
            for (c, log) in controls.iter().zip(&logs) {
                log.lock().unwrap().spoke_again = true;
                c.set_silent(false);
            }
            wait_for(|| {
                logs.iter()
                    .all(|l| l.lock().unwrap().writes_after_silence >= 20)
            });
            stop.store(true, Ordering::Relaxed);
        }),
    );
    let r = &run.report;
    println!("{}", r.table());
    for (a, log) in run.logs.iter().enumerate() {
        let log = log.lock().unwrap();
        assert!(
            log.spoke_again && log.requests_while_silent >= 20 * cycles_requests,
            "arm {a}: the run ended before the bus was silent for 20 cycles"
        );
        // One write may be in flight as the bus goes silent; then at most `bound` more
        // while the failed reads accumulate, then none.
        assert!(
            log.writes_while_silent <= bound + 1,
            "arm {a}: {} goal writes after the bus went silent",
            log.writes_while_silent
        );
        assert!(
            r.arms[a].failed_reads >= bound,
            "arm {a} was never stopped: {:?}",
            r.arms[a]
        );
        assert!(
            log.writes_after_silence >= 20,
            "arm {a}: {} goal writes since the bus answered again",
            log.writes_after_silence
        );
    }
    assert!(
        r.safety_by_kind.get("reads_failed").copied().unwrap_or(0) > 0,
        "{:?}",
        r.safety_by_kind
    );
    // The resumes are within the per-tick bound of a reported position.
    assert_clean(&run);
}
