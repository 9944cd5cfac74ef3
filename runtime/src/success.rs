//! The closed-loop task-success predicate for a run on the simulated bus (no objects to
//! move there, so the task is "behave"). A run succeeds when
//! 1. the safety layer never had to protect the arms — none of the [`PROTECTIVE`]
//!    interventions (a non-finite target, a watchdog hold or torque-off, a failed-read stop,
//!    a hardware alert) and every arm still [`ArmMode::Active`] at the end (clamping and
//!    rate-limiting shape commands and are allowed);
//! 2. every measured joint of every complete tick stayed within its joint limits (tolerance
//!    [`LIMIT_TOLERANCE`] for the servo model's overshoot);
//! 3. each arm's end effector ends within a radius of where it started (the start pose is
//!    the target: a policy that flails ends elsewhere).
//!
//! It lives here, not in `models::metrics`, because its inputs are the run time's: the
//! safety layer's intervention kinds and arm modes, the recorded ticks and the joint limits.

use std::collections::BTreeMap;

use models::geometry::{ArmSide, Bimanual, GeometryError};

use crate::safety::{ArmMode, Intervention, JointLimit};
use crate::system::record::TickRecorder;
use crate::telemetry::RunReport;

/// The default success radius: 10 cm of end-effector drift from the start pose.
pub const DEFAULT_SUCCESS_RADIUS_M: f64 = 0.10;
/// Measured joints may pass a limit by this much (radians, or normalised gripper units).
pub const LIMIT_TOLERANCE: f32 = 0.02;
/// The interventions that mean the safety layer had to protect the arms.
pub const PROTECTIVE: [Intervention; 5] = [
    Intervention::NonFinite,
    Intervention::WatchdogHold,
    Intervention::WatchdogTorqueOff,
    Intervention::ReadsFailed,
    Intervention::HardwareAlert,
];

/// What a run is judged against.
#[derive(Debug, Clone, Copy)]
pub struct SuccessCriteria<'a> {
    /// One arm's joint limits (every arm has the same), in qpos order.
    pub limits: &'a [JointLimit],
    /// The rig's arms, for the end effectors.
    pub arms: &'a Bimanual,
    /// How far an end effector may end from its start, metres.
    pub radius_m: f64,
}

/// Why a run failed the predicate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Failure {
    /// The safety layer had to protect the arms.
    #[error("safety {kind} ×{count}")]
    Protected {
        /// The intervention.
        kind: Intervention,
        /// Ticks it acted on.
        count: u64,
    },
    /// An arm did not end active.
    #[error("arm {arm} ended {mode}")]
    ArmNotActive {
        /// The arm's name.
        arm: String,
        /// Its final mode as the report names it.
        mode: String,
    },
    /// Measured joint values left their limits.
    #[error("{count} measured joint values outside their limits")]
    OutsideLimits {
        /// How many (over every joint of every complete tick).
        count: u64,
    },
    /// An end effector ended too far from its start.
    #[error("{side:?} end effector ended {drift_m:.3} m from its start (radius {radius_m} m)")]
    Drifted {
        /// The arm.
        side: ArmSide,
        /// Its distance from the start, metres.
        drift_m: f64,
        /// The allowed radius, metres.
        radius_m: f64,
    },
    /// No tick read every joint, so nothing can be judged: a failure, not a success by
    /// default.
    #[error("no complete joint read")]
    NoCompleteRead,
}

/// The predicate's verdict on one run.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    /// Why the run failed; empty: it succeeded.
    pub failures: Vec<Failure>,
    /// Each arm's final end-effector distance from its start (left, right), metres; empty
    /// without a complete read.
    pub end_effector_drift_m: Vec<f64>,
}

impl Verdict {
    /// Whether the run succeeded.
    pub fn success(&self) -> bool {
        self.failures.is_empty()
    }
}

/// The predicate (module docs) for a run from its report and its recorded ticks.
pub fn judge(
    report: &RunReport,
    ticks: &TickRecorder,
    criteria: &SuccessCriteria<'_>,
) -> Result<Verdict, GeometryError> {
    let final_modes: Vec<(&str, &str)> = report
        .arms
        .iter()
        .map(|a| (a.name.as_str(), a.final_mode.as_str()))
        .collect();
    judge_parts(&report.safety_by_kind, &final_modes, ticks, criteria)
}

/// [`judge`] from the report's parts: the intervention counts by name and each arm's
/// (name, final mode).
pub fn judge_parts(
    safety_by_kind: &BTreeMap<String, u64>,
    final_modes: &[(&str, &str)],
    ticks: &TickRecorder,
    criteria: &SuccessCriteria<'_>,
) -> Result<Verdict, GeometryError> {
    let mut failures = Vec::new();
    for kind in PROTECTIVE {
        if let Some(&count) = safety_by_kind.get(kind.name())
            && count > 0
        {
            failures.push(Failure::Protected { kind, count });
        }
    }
    // The report names modes by their Debug form.
    let active = format!("{:?}", ArmMode::Active);
    for &(arm, mode) in final_modes {
        if mode != active {
            failures.push(Failure::ArmNotActive {
                arm: arm.to_owned(),
                mode: mode.to_owned(),
            });
        }
    }
    let n = criteria.limits.len().max(1);
    let complete: Vec<usize> = (0..ticks.len()).filter(|&k| ticks.complete(k)).collect();
    let mut outside = 0u64;
    for &k in &complete {
        for (j, &q) in ticks.qpos(k).iter().enumerate() {
            let inside = criteria
                .limits
                .get(j % n)
                .is_some_and(|l| q >= l.min - LIMIT_TOLERANCE && q <= l.max + LIMIT_TOLERANCE);
            if !inside {
                outside += 1;
            }
        }
    }
    if outside > 0 {
        failures.push(Failure::OutsideLimits { count: outside });
    }
    let mut drift = Vec::new();
    match (complete.first(), complete.last()) {
        (Some(&first), Some(&last)) => {
            for side in ArmSide::BOTH {
                let a = criteria.arms.end_effector(ticks.qpos(first), side)?;
                let b = criteria.arms.end_effector(ticks.qpos(last), side)?;
                let d = (b.translation.vector - a.translation.vector).norm();
                drift.push(d);
                if d > criteria.radius_m {
                    failures.push(Failure::Drifted {
                        side,
                        drift_m: d,
                        radius_m: criteria.radius_m,
                    });
                }
            }
        }
        _ => failures.push(Failure::NoCompleteRead),
    }
    Ok(Verdict {
        failures,
        end_effector_drift_m: drift,
    })
}

#[cfg(test)]
mod tests {
    use firmware_bridge::arm::ArmDescription;

    use super::*;
    use crate::safety::aloha_limits;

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

    const ACTIVE: [(&str, &str); 2] = [("left", "Active"), ("right", "Active")];

    fn texts(v: &Verdict) -> Vec<String> {
        v.failures.iter().map(ToString::to_string).collect()
    }

    #[test]
    fn holding_still_succeeds_and_drifting_or_protecting_fails() {
        let rig = Bimanual::aloha();
        let limits = limits();
        let within = |radius_m| SuccessCriteria {
            limits: &limits,
            arms: &rig,
            radius_m,
        };
        let mut pose = [0.0f32; 14];
        pose[6] = 0.5;
        pose[13] = 0.5;
        let still = ticks(pose, pose, 20);
        let none = BTreeMap::new();
        let v = judge_parts(&none, &ACTIVE, &still, &within(0.01)).unwrap();
        assert!(v.success(), "{v:?}");
        assert_eq!(v.end_effector_drift_m, vec![0.0, 0.0]);

        // The left waist turns 0.5 rad: its end effector (≈0.54 m out) moves ≈0.27 m.
        let mut turned = pose;
        turned[0] = 0.5;
        let moved = ticks(pose, turned, 20);
        let v = judge_parts(&none, &ACTIVE, &moved, &within(0.1)).unwrap();
        let f = texts(&v);
        assert_eq!(f.len(), 1, "{f:?}");
        assert!(f[0].contains("Left"), "{f:?}");
        let drift = &v.end_effector_drift_m;
        assert!(drift[0] > 0.2 && drift[0] < 0.3, "{drift:?}");
        assert_eq!(drift[1], 0.0);

        // A joint past its limit.
        let mut wild = pose;
        wild[1] = 10.0;
        let v = judge_parts(&none, &ACTIVE, &ticks(pose, wild, 3), &within(100.0)).unwrap();
        let f = texts(&v);
        assert!(
            f.iter().any(|s| s.contains("outside their limits")),
            "{f:?}"
        );

        // A protective intervention, and an arm that ended latched off.
        let mut safety = BTreeMap::new();
        safety.insert("watchdog_hold".to_owned(), 2);
        safety.insert("rate_limited".to_owned(), 50);
        let modes = [("left", "TorqueOff"), ("right", "Active")];
        let v = judge_parts(&safety, &modes, &still, &within(0.01)).unwrap();
        let f = texts(&v);
        assert_eq!(f.len(), 2, "{f:?}");
        assert!(
            f[0].contains("watchdog_hold ×2") && f[1].contains("TorqueOff"),
            "{f:?}"
        );

        // Nothing read completely: a failure, not a success by default.
        let mut empty = TickRecorder::new(14, 4);
        empty.record(0, false, &pose);
        let v = judge_parts(&none, &ACTIVE, &empty, &within(1.0)).unwrap();
        assert_eq!(v.failures, vec![Failure::NoCompleteRead]);
        assert_eq!(texts(&v), vec!["no complete joint read".to_owned()]);
        assert!(v.end_effector_drift_m.is_empty());
    }

    #[test]
    fn the_report_is_judged_by_its_parts() {
        let rig = Bimanual::aloha();
        let limits = limits();
        let criteria = SuccessCriteria {
            limits: &limits,
            arms: &rig,
            radius_m: 0.1,
        };
        let mut pose = [0.0f32; 14];
        pose[6] = 0.5;
        pose[13] = 0.5;
        let mut report = RunReport::default();
        report.safety_by_kind.insert("hardware_alert".into(), 1);
        let v = judge(&report, &ticks(pose, pose, 5), &criteria).unwrap();
        assert_eq!(
            v.failures,
            vec![Failure::Protected {
                kind: Intervention::HardwareAlert,
                count: 1
            }]
        );
    }
}
