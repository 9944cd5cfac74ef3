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

/// Runs the tiny system for 60 s with the start of `thread` failing; its result.
fn run_failing(thread: &'static str) -> Result<(RunReport, Option<Recording>), SystemError> {
    let cfg = ModelConfig::load("tiny").unwrap();
    let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
    let mut cameras: Vec<Box<dyn Camera>> = aloha_synthetic_cameras(48, 64, 1)
        .into_iter()
        .map(|c| Box::new(c) as Box<dyn Camera>)
        .collect();
    let calibration = Calibration::Cameras { start_ns: 0 };
    let (policy, _) =
        build_policy(&cfg, &ws, calibration, &mut cameras, 1, BackendPref::Cpu).unwrap();
    let sys = SystemConfig {
        duration_s: 60.0,
        fifo_priority: None,
        mlockall: false,
        ..SystemConfig::default()
    };
    let arms = bring_up_arms(
        &[BusSpec::Sim, BusSpec::Sim],
        &ArmDescription::aloha_follower(),
        &SimOptions::default(),
        true,
        None,
    )
    .unwrap();
    let labels = RunLabels {
        model: "tiny".into(),
        backend: "cpu".into(),
    };
    let (tx, rx) = mpsc::channel();
    let parts = policy.into_parts();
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
