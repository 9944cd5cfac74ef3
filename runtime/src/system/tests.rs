//! A thread that cannot start ends the run with an error naming it, and the threads
//! already started stop: the run never hangs, whichever thread fails.

use std::sync::atomic::AtomicBool;
use std::sync::mpsc;
use std::time::Duration;

use firmware_bridge::arm::ArmDescription;
use kernels::gpu::BackendPref;
use models::config::ModelConfig;
use models::policy::policy_spec;
use models::weights::WeightSet;

use super::*;
use crate::clock::MonotonicClock;
use crate::launch::arms::{BusSpec, SimOptions, bring_up_arms};
use crate::launch::policy::{Calibration, build_policy};
use crate::observe::aloha_synthetic_cameras;

/// How long a run that should end at once may take before it counts as hung: far beyond
/// bring-up and start-up on a loaded machine, far below the run's 60 s duration.
const HANG: Duration = Duration::from_secs(40);

/// The tiny policy's parts and its synthetic cameras.
fn tiny() -> (PolicyParts, Vec<Box<dyn Camera>>) {
    let cfg = ModelConfig::load("tiny").unwrap();
    let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
    let mut cameras: Vec<Box<dyn Camera>> = aloha_synthetic_cameras(48, 64, 1)
        .into_iter()
        .map(|c| Box::new(c) as Box<dyn Camera>)
        .collect();
    let calibration = Calibration::Cameras { start_ns: 0 };
    let tuning = models::tuning::KernelTuning::fixed();
    let (policy, _) = build_policy(
        &cfg,
        &ws,
        calibration,
        &mut cameras,
        1,
        BackendPref::Cpu,
        &tuning,
    )
    .unwrap();
    (policy.into_parts(), cameras)
}

/// Two simulated ALOHA followers, up (torque off at exit as `torque_off_at_exit` says).
fn two_sim_arms(torque_off_at_exit: bool) -> crate::launch::arms::Arms {
    bring_up_arms(
        &[BusSpec::Sim, BusSpec::Sim],
        &ArmDescription::aloha_follower(),
        &SimOptions::default(),
        torque_off_at_exit,
        None,
    )
    .unwrap()
}

/// Two simulated ALOHA followers, up, and the tiny run's labels.
fn sim_arms() -> (crate::launch::arms::Arms, RunLabels) {
    let arms = two_sim_arms(true);
    let labels = RunLabels {
        model: "tiny".into(),
        backend: "cpu".into(),
    };
    (arms, labels)
}

/// Runs the tiny system for 60 s with the start of `thread` failing; its result.
fn run_failing(thread: &'static str) -> Result<(RunReport, Option<Recording>), SystemError> {
    let (parts, cameras) = tiny();
    let sys = SystemConfig {
        duration_s: 60.0,
        fifo_priority: None,
        mlockall: false,
        ..SystemConfig::default()
    };
    let (arms, labels) = sim_arms();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let stop = AtomicBool::new(false);
        let r = run_wired(
            &sys,
            parts,
            cameras,
            arms.ready,
            &MonotonicClock,
            &stop,
            &labels,
            false,
            Some(thread),
        );
        let _ = tx.send(r);
    });
    let result = rx
        .recv_timeout(HANG)
        .unwrap_or_else(|_| panic!("the run hung after the {thread} thread failed to start"));
    for sim in arms.sims {
        sim.stop().unwrap();
    }
    result
}

#[test]
fn a_thread_that_cannot_start_ends_the_run_without_hanging() {
    for thread in [
        "bus-0",
        "bus-1",
        "cameras",
        "expert",
        "policy",
        "bare-loop",
        "control",
    ] {
        match run_failing(thread) {
            Err(SystemError::Spawn { thread: named, .. }) => assert_eq!(named, thread),
            Err(e) => panic!("{thread}: expected a spawn error, got {e}"),
            Ok(_) => panic!("{thread}: the run succeeded with a thread that did not start"),
        }
    }
}

/// The inline schedule: the policy thread runs every expert in turn; no expert thread
/// starts (an expert spawn that would fail never happens), and each expert reports its
/// runs and staleness as a threaded one does.
#[test]
fn inline_experts_run_in_the_policy_thread() {
    let (parts, cameras) = tiny();
    let experts = parts.experts.len();
    assert!(experts >= 2, "tiny has experts to schedule");
    let sys = SystemConfig {
        duration_s: 3.0,
        fifo_priority: None,
        mlockall: false,
        expert_schedule: policy_thread::ExpertSchedule::Inline,
        ..SystemConfig::default()
    };
    let (arms, labels) = sim_arms();
    let stop = AtomicBool::new(false);
    let (report, _) = run_wired(
        &sys,
        parts,
        cameras,
        arms.ready,
        &MonotonicClock,
        &stop,
        &labels,
        false,
        Some("expert"),
    )
    .expect("no expert thread is spawned inline");
    for sim in arms.sims {
        sim.stop().unwrap();
    }
    assert!(report.chunks > 0);
    assert!(report.chunks <= report.chunks_published);
    assert_eq!(report.experts.len(), experts);
    for (name, e) in &report.experts {
        assert!(e.runs > 0, "{name} never ran");
        // One expert per policy cycle, in turn: counted against the policy's own cycles
        // (the control loop adopts only the latest of two chunks landing between ticks).
        assert!(
            e.runs <= report.chunks_published / experts as u64 + 2,
            "{name}: {} runs",
            e.runs
        );
    }
}

#[test]
fn inline_refuses_the_probe_and_fault_injection() {
    for sys in [
        SystemConfig {
            perturb_sigma: 0.1,
            ..SystemConfig::default()
        },
        SystemConfig {
            stall_expert: Some((0, 1.0)),
            ..SystemConfig::default()
        },
    ] {
        let sys = SystemConfig {
            expert_schedule: policy_thread::ExpertSchedule::Inline,
            ..sys
        };
        assert!(matches!(check(&sys), Err(SystemError::Config(m)) if m.contains("inline")));
    }
}

/// The warm-up rehearsal measures every schedule on the tiny policy and chooses one.
#[test]
fn the_rehearsal_measures_and_chooses() {
    let (mut parts, mut cameras) = tiny();
    let sys = SystemConfig::default();
    let w = crate::launch::warmup::rehearse(&mut parts, &mut cameras, &sys, 0).unwrap();
    assert!(w.policy_alone_ns > 0 && w.policy_beside_threads_ns > 0 && w.inline_cycle_ns > 0);
    assert_eq!(w.expert_alone_ns.len(), parts.experts.len());
    assert!(w.expert_alone_ns.iter().all(|&t| t > 0));
    assert_eq!(w.camera_period_ns, 20_000_000);
    assert_eq!(
        w.horizon_ns,
        (parts.cfg.action.chunk as u64) * 20_000_000,
        "chunk × the control period"
    );
    assert_ne!(w.chosen, policy_thread::ExpertSchedule::Auto);
    let forced = SystemConfig {
        expert_schedule: policy_thread::ExpertSchedule::Threads,
        ..sys
    };
    let w = crate::launch::warmup::rehearse(&mut parts, &mut cameras, &forced, 0).unwrap();
    assert_eq!(w.chosen, policy_thread::ExpertSchedule::Threads);
}

/// Every way out after torque-on turns torque off: arms brought up and then dropped
/// without a run (a run refused after bring-up, an error return) go limp — even with
/// `torque_off_at_exit` off, which only a run that ended may honour.
#[test]
fn arms_dropped_before_their_run_ended_turn_torque_off() {
    for torque_off_at_exit in [true, false] {
        let arms = two_sim_arms(torque_off_at_exit);
        let torque = |arms: &crate::launch::arms::Arms| -> Vec<bool> {
            arms.sims
                .iter()
                .flat_map(|s| {
                    s.control().with_bus(|b| {
                        b.servos()
                            .iter()
                            .map(|s| s.torque_enabled())
                            .collect::<Vec<_>>()
                    })
                })
                .collect()
        };
        // The simulator serves in order, the Torque Enable write is never answered: wait
        // for it to land.
        let wait = |arms: &crate::launch::arms::Arms, on: bool| {
            let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
            while torque(arms).iter().any(|t| *t != on) {
                assert!(
                    std::time::Instant::now() < deadline,
                    "torque_off_at_exit {torque_off_at_exit}: torque never became {on}"
                );
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
        };
        wait(&arms, true);
        let crate::launch::arms::Arms { ready, sims } = arms;
        drop(ready);
        let arms = crate::launch::arms::Arms {
            ready: Vec::new(),
            sims,
        };
        wait(&arms, false);
    }
}
