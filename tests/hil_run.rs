//! Hardware-in-the-loop: the whole system — synthetic cameras, the `tiny` experts and
//! policy on their threads, the 50 Hz control loop, the safety layer, one bus thread per
//! arm — against two simulated ALOHA follower arms over pseudo-terminals, for 10 s each.
//!
//! Every byte the host writes to a bus passes through [`WireCheck`], which decodes the
//! Goal Position sync writes itself (`support/wire.rs`) and checks them against the joint
//! limits and the per-tick bound: an independent check of the safety layer at the wire.

use std::collections::HashMap;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use firmware_bridge::arm::ArmDescription;
use firmware_bridge::driver::{Driver, DriverConfig, SyncReadMode};
use firmware_bridge::protocol::decode;
use firmware_bridge::sim::{FaultRates, PtySim, SimConfig, SimControl, serve_pty};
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
    /// Per servo ID: the last goal written, pulses, and when.
    last: HashMap<u8, (i32, Instant)>,
    violations: Vec<String>,
    writes: u64,
    /// Goal writes after `silent_since` (set by the test when the bus goes silent).
    writes_while_silent: u64,
    silent_since: Option<Instant>,
}

struct WireCheck {
    inner: SerialTransport,
    arm: ArmDescription,
    max_step_rad: f64,
    gripper_max_step: f64,
    resume_gap: Duration,
    log: Arc<Mutex<WireLog>>,
}

impl WireCheck {
    fn check(&self, bytes: &[u8]) {
        let mut scratch = [0u8; 1024];
        let Ok((packet, _)) = decode(bytes, &mut scratch) else {
            return;
        };
        let mut log = self.log.lock().unwrap();
        let goal_write = wire::each_goal(packet.instruction, packet.params, |id, pulses| {
            self.check_goal(&mut log, id, pulses);
        });
        if goal_write {
            log.writes += 1;
            if log.silent_since.is_some() {
                log.writes_while_silent += 1;
            }
        }
    }

    fn check_goal(&self, log: &mut WireLog, id: u8, pulses: i32) {
        if let Some(violation) = wire::limit_violation(&self.arm, id, pulses) {
            log.violations.push(violation);
        }
        let Some(joint) = self.arm.joints().iter().find(|j| j.id == id) else {
            return;
        };
        // The per-tick bound in pulses (+1 for rounding).
        let bound = match &joint.gripper {
            Some(_) => {
                let full = (joint.gripper_goal_pulses(1.0).unwrap()
                    - joint.gripper_goal_pulses(0.0).unwrap())
                .abs() as f64;
                full * self.gripper_max_step + 1.0
            }
            None => self.max_step_rad * 4096.0 / std::f64::consts::TAU + 1.0,
        };
        let now = Instant::now();
        if let Some((prev, at)) = log.last.insert(id, (pulses, now)) {
            let step = f64::from((pulses - prev).abs());
            // After a stop (reads failed `max_failed_reads` times, so no write for
            // longer than that many ticks) the safety layer resumes from the measured
            // position, not from the last goal: only then may a step be larger.
            let resumed = now.duration_since(at) > self.resume_gap;
            if step > bound && !resumed {
                log.violations.push(format!(
                    "{}: step {prev} → {pulses} exceeds {bound:.1} pulses",
                    joint.name
                ));
            }
        }
    }
}

impl Transport for WireCheck {
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.check(bytes);
        self.inner.write_all(bytes)
    }
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        self.inner.read(buf, timeout)
    }
    fn clear_input(&mut self) -> Result<(), TransportError> {
        self.inner.clear_input()
    }
    fn baud(&self) -> u32 {
        self.inner.baud()
    }
}

struct Run {
    report: RunReport,
    logs: Vec<Arc<Mutex<WireLog>>>,
}

/// Runs `tiny` for `cfg.duration_s` against two simulated arms; `during` gets the
/// simulators' controls and the wire logs on a side thread while it runs.
fn run_tiny(
    cfg: SystemConfig,
    faults: FaultRates,
    during: impl FnOnce(Vec<SimControl>, Vec<Arc<Mutex<WireLog>>>) + Send + 'static,
) -> Run {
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
            resume_gap: Duration::from_secs_f64(
                f64::from(cfg.safety.max_failed_reads + 1) / cfg.rate_hz,
            ),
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
    let side = std::thread::spawn(move || during(controls, side_logs));
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
    let report = run_system(
        &cfg,
        policy.into_parts(),
        cameras,
        arms,
        clock,
        Arc::new(AtomicBool::new(false)),
        RunLabels {
            model: "tiny".into(),
            backend: "cpu".into(),
        },
    )
    .unwrap();
    side.join().unwrap();
    for s in sims {
        s.stop().unwrap();
    }
    Run { report, logs }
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

fn assert_wire_clean(run: &Run) {
    for (a, log) in run.logs.iter().enumerate() {
        let log = log.lock().unwrap();
        assert!(
            log.violations.is_empty(),
            "arm {a}: {} wire violations, first: {:?}",
            log.violations.len(),
            log.violations.first()
        );
    }
}

#[test]
fn ten_seconds_at_50_hz_every_goal_within_limits() {
    let run = run_tiny(base_config(), FaultRates::default(), |_, _| {});
    let r = &run.report;
    println!("{}", r.table());
    // The loop ran every tick it owed: 10 s × 50 Hz, a late tick skipped and counted.
    assert_eq!(r.ticks, 500, "{r:?}");
    assert!(
        r.chunks >= 10,
        "the policy kept producing chunks: {}",
        r.chunks
    );
    assert!(r.policy_ms.p50 > 0.0 && r.ddim_step_ms.p50 > 0.0);
    assert_eq!(r.experts.len(), 2);
    for (name, e) in &r.experts {
        assert!(e.runs > 10, "expert {name} ran {} times", e.runs);
    }
    for (a, log) in run.logs.iter().enumerate() {
        let writes = log.lock().unwrap().writes;
        // Goals went out on (nearly) every tick once the first chunk arrived.
        assert!(writes > 300, "arm {a}: {writes} goal writes");
    }
    assert_wire_clean(&run);
    // (No assertion on bus errors: on a loaded 2-core machine a reply can miss its
    // timeout even on a fault-free simulated bus; the retry recovers it and it is counted.)
    // After warm-up no thread of the run allocated (cameras, experts, policy, control, bus).
    assert_eq!(r.allocations_after_start, Some(0));
}

#[test]
fn two_percent_bus_faults_keep_running_and_are_reported() {
    let faults = FaultRates {
        drop: 0.02,
        ..FaultRates::default()
    };
    let run = run_tiny(base_config(), faults, |_, _| {});
    let r = &run.report;
    println!("{}", r.table());
    assert_eq!(r.ticks, 500);
    // ~2% of ~1000 replies per arm dropped: each is reported, whether the driver's retry
    // recovered it or the read failed for that tick.
    assert!(
        r.arms.iter().all(|a| a.bus_errors >= 5 && a.writes > 300),
        "{:?}",
        r.arms
    );
    assert_eq!(
        r.bus_errors,
        r.arms.iter().map(|a| a.bus_errors).sum::<u64>()
    );
    assert_wire_clean(&run);
}

#[test]
fn a_stalled_expert_is_masked_and_reported() {
    let cfg = SystemConfig {
        stall_expert: Some((1, 3.0)),
        ..base_config()
    };
    let max_age = cfg.staleness.max_age_ms;
    let run = run_tiny(cfg, FaultRates::default(), |_, _| {});
    let r = &run.report;
    println!("{}", r.table());
    let (stalled, healthy): (Vec<_>, Vec<_>) =
        r.experts.iter().partition(|(n, _)| n.starts_with("1:"));
    let stalled = stalled[0].1;
    assert!(stalled.masked > 0, "{stalled:?}");
    assert!(stalled.staleness_ms.max > max_age, "{stalled:?}");
    assert!(
        healthy.iter().all(|(_, e)| e.masked < stalled.masked),
        "{healthy:?}"
    );
    // The policy went on without it.
    assert!(r.chunks >= 10);
    assert_wire_clean(&run);
}

#[test]
fn a_policy_producing_nan_is_held() {
    let cfg = SystemConfig {
        nan_after_s: Some(4.0),
        ..base_config()
    };
    let run = run_tiny(cfg, FaultRates::default(), |_, _| {});
    let r = &run.report;
    println!("{}", r.table());
    let non_finite: u64 = r
        .safety_by_kind
        .iter()
        .filter(|(k, _)| k.to_lowercase().contains("finite"))
        .map(|(_, n)| *n)
        .sum();
    assert!(non_finite > 0, "{:?}", r.safety_by_kind);
    assert_wire_clean(&run);
}

#[test]
fn a_silent_bus_stops_commanding_within_the_bound() {
    let cfg = base_config();
    let bound = u64::from(cfg.safety.max_failed_reads);
    let run = run_tiny(cfg, FaultRates::default(), |controls, logs| {
        std::thread::sleep(Duration::from_secs(5));
        for (c, log) in controls.iter().zip(&logs) {
            log.lock().unwrap().silent_since = Some(Instant::now());
            c.set_silent(true);
        }
    });
    let r = &run.report;
    println!("{}", r.table());
    for (a, log) in run.logs.iter().enumerate() {
        let log = log.lock().unwrap();
        // One write may be in flight as the bus goes silent; then at most `bound` more
        // while the failed reads accumulate, then none.
        assert!(
            log.writes_while_silent <= bound + 1,
            "arm {a}: {} goal writes after the bus went silent",
            log.writes_while_silent
        );
    }
    assert!(
        r.arms
            .iter()
            .all(|a| a.final_mode.contains("Stopped") || a.final_mode.contains("TorqueOff")),
        "{:?}",
        r.arms
    );
    assert_wire_clean(&run);
}
