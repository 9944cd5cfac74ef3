//! The closed-loop task-success predicate on the simulated bus (no objects to move there,
//! so the task is "behave"): a run succeeds when
//! 1. the safety layer never had to protect the arms — no non-finite target, no watchdog
//!    hold or torque-off, no failed-read stop, no hardware alert, every arm still `Active`
//!    at the end (clamping and rate-limiting shape commands and are allowed);
//! 2. every measured joint of every complete tick stayed within its joint limits (tolerance
//!    [`LIMIT_TOLERANCE`] for the servo model's overshoot);
//! 3. each arm's end effector ends within `--success-radius` metres of where it started
//!    (the start pose is the target: a policy that flails ends elsewhere).
//!
//! `TaskSuccessPerformance` over one episode per run makes P 1 for a success and its floor
//! `models::metrics::SUCCESS_FLOOR` (1e-3) for a failure, so RI stays defined when P_0
//! fails (it is then 1 when every realisation fails too, 1000 when one succeeds): read it
//! with the per-run outcomes the JSON carries. The seeded (untrained) weights flail and
//! fail clause 3 — the predicate is for trained checkpoints (`--weights`).

use std::collections::BTreeMap;

use firmware_bridge::arm::ArmDescription;
use models::geometry::{ArmSide, Bimanual};
use runtime::safety::{ALOHA_GRIPPER_MAX_STEP, ALOHA_MAX_STEP_RAD, JointLimit, aloha_limits};
use runtime::system::record::{Recording, TickRecorder};
use runtime::telemetry::RunReport;

use super::closed_loop::ClosedLoopOptions;
use super::report::RunOutcome;
use super::{EvalError, EvalSetup};

/// Default task-success radius: 10 cm of end-effector drift from the start pose.
pub const DEFAULT_SUCCESS_RADIUS_M: f64 = 0.10;
/// Measured joints may pass a limit by this much (radians, or normalised gripper units).
pub const LIMIT_TOLERANCE: f32 = 0.02;
/// Interventions that mean the safety layer had to protect the arms.
const PROTECTIVE: [&str; 5] = [
    "non_finite",
    "watchdog_hold",
    "watchdog_torque_off",
    "reads_failed",
    "hardware_alert",
];

/// The task-success predicate (module docs) for one run.
#[allow(clippy::too_many_arguments)]
pub(crate) fn judge(
    run: usize,
    seed: u64,
    sigma: f32,
    report: &RunReport,
    rec: &Recording,
    arm: &ArmDescription,
    setup: &EvalSetup,
    opts: &ClosedLoopOptions,
) -> Result<RunOutcome, EvalError> {
    let limits = aloha_limits(arm, ALOHA_MAX_STEP_RAD, ALOHA_GRIPPER_MAX_STEP)
        .map_err(|e| EvalError::Model(format!("arm limits: {e}")))?;
    let final_modes: Vec<(String, String)> = report
        .arms
        .iter()
        .map(|a| (a.name.clone(), a.final_mode.clone()))
        .collect();
    let (failures, drift) = predicate(
        &report.safety_by_kind,
        &final_modes,
        &rec.ticks,
        &limits,
        &setup.rig.bimanual(),
        opts.success_radius_m,
    )?;
    Ok(RunOutcome {
        run,
        seed,
        sigma,
        success: failures.is_empty(),
        failures,
        ticks: rec.ticks.len(),
        end_effector_drift_m: drift,
        safety_interventions: report.safety_interventions,
    })
}

/// Why the predicate failed (empty: success), and each arm's end-effector drift, metres.
/// `limits`: one arm's joints (every arm has the same).
pub(crate) fn predicate(
    safety_by_kind: &BTreeMap<String, u64>,
    final_modes: &[(String, String)],
    ticks: &TickRecorder,
    limits: &[JointLimit],
    bimanual: &Bimanual,
    radius_m: f64,
) -> Result<(Vec<String>, Vec<f64>), EvalError> {
    let mut failures = Vec::new();
    for kind in PROTECTIVE {
        if let Some(&n) = safety_by_kind.get(kind)
            && n > 0
        {
            failures.push(format!("safety {kind} ×{n}"));
        }
    }
    for (name, mode) in final_modes {
        if mode != "Active" {
            failures.push(format!("arm {name} ended {mode}"));
        }
    }
    let n = limits.len().max(1);
    let complete: Vec<usize> = (0..ticks.len()).filter(|&k| ticks.complete(k)).collect();
    let mut outside = 0u64;
    for &k in &complete {
        for (j, &q) in ticks.qpos(k).iter().enumerate() {
            let inside = limits
                .get(j % n)
                .is_some_and(|l| q >= l.min - LIMIT_TOLERANCE && q <= l.max + LIMIT_TOLERANCE);
            if !inside {
                outside += 1;
            }
        }
    }
    if outside > 0 {
        failures.push(format!(
            "{outside} measured joint values outside their limits"
        ));
    }
    let mut drift = Vec::new();
    match (complete.first(), complete.last()) {
        (Some(&first), Some(&last)) => {
            for side in [ArmSide::Left, ArmSide::Right] {
                let a = bimanual.end_effector(ticks.qpos(first), side)?;
                let b = bimanual.end_effector(ticks.qpos(last), side)?;
                let d = (b.translation.vector - a.translation.vector).norm();
                drift.push(d);
                if d > radius_m {
                    failures.push(format!(
                        "{side:?} end effector ended {d:.3} m from its start (radius {radius_m} m)"
                    ));
                }
            }
        }
        _ => failures.push("no complete joint read".into()),
    }
    Ok((failures, drift))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Vec<JointLimit> {
        aloha_limits(&ArmDescription::aloha_follower(), 0.1, 0.1).unwrap()
    }

    /// Ticks from `start` to `end` (14 values each), linearly.
    fn ticks(start: [f32; 14], end: [f32; 14], n: usize) -> TickRecorder {
        let mut r = TickRecorder::new(14, n);
        for k in 0..n {
            let s = k as f32 / (n - 1) as f32;
            let q: Vec<f32> = (0..14)
                .map(|j| start[j] + s * (end[j] - start[j]))
                .collect();
            r.record(k as u64, true, &q);
        }
        r
    }

    fn active() -> Vec<(String, String)> {
        vec![
            ("left".into(), "Active".into()),
            ("right".into(), "Active".into()),
        ]
    }

    #[test]
    fn holding_still_succeeds_and_drifting_or_protecting_fails() {
        let rig = Bimanual::aloha();
        let mut pose = [0.0f32; 14];
        pose[6] = 0.5;
        pose[13] = 0.5;
        let still = ticks(pose, pose, 20);
        let none = BTreeMap::new();
        let (f, drift) = predicate(&none, &active(), &still, &limits(), &rig, 0.01).unwrap();
        assert!(f.is_empty(), "{f:?}");
        assert_eq!(drift, vec![0.0, 0.0]);

        // The left waist turns 0.5 rad: its end effector (≈0.54 m out) moves ≈0.27 m.
        let mut turned = pose;
        turned[0] = 0.5;
        let moved = ticks(pose, turned, 20);
        let (f, drift) = predicate(&none, &active(), &moved, &limits(), &rig, 0.1).unwrap();
        assert_eq!(f.len(), 1, "{f:?}");
        assert!(f[0].contains("Left"), "{f:?}");
        assert!(drift[0] > 0.2 && drift[0] < 0.3, "{drift:?}");
        assert_eq!(drift[1], 0.0);

        // A joint past its limit.
        let mut wild = pose;
        wild[1] = 10.0;
        let (f, _) = predicate(
            &none,
            &active(),
            &ticks(pose, wild, 3),
            &limits(),
            &rig,
            100.0,
        )
        .unwrap();
        assert!(
            f.iter().any(|s| s.contains("outside their limits")),
            "{f:?}"
        );

        // A protective intervention, and an arm that ended latched off.
        let mut safety = BTreeMap::new();
        safety.insert("watchdog_hold".to_owned(), 2);
        safety.insert("rate_limited".to_owned(), 50);
        let modes = vec![
            ("left".into(), "TorqueOff".into()),
            ("right".into(), "Active".into()),
        ];
        let (f, _) = predicate(&safety, &modes, &still, &limits(), &rig, 0.01).unwrap();
        assert_eq!(f.len(), 2, "{f:?}");
        assert!(
            f[0].contains("watchdog_hold ×2") && f[1].contains("TorqueOff"),
            "{f:?}"
        );

        // Nothing read completely: a failure, not a success by default.
        let mut empty = TickRecorder::new(14, 4);
        empty.record(0, false, &pose);
        let (f, drift) = predicate(&none, &active(), &empty, &limits(), &rig, 1.0).unwrap();
        assert_eq!(f, vec!["no complete joint read".to_owned()]);
        assert!(drift.is_empty());
    }
}
