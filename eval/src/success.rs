//! The closed-loop task success of one run: `runtime::success`'s predicate (no protective
//! safety action, joints within limits, end effectors within `--success-radius` metres of
//! their start) turned into the report's [`RunOutcome`].
//!
//! `TaskSuccessPerformance` over one episode per run makes P 1 for a success and its floor
//! `models::metrics::SUCCESS_FLOOR` (1e-3) for a failure, so RI stays defined when P_0
//! fails (it is then 1 when every realisation fails too, 1000 when one succeeds): read it
//! with the per-run outcomes the JSON carries. The seeded (untrained) weights flail and
//! fail the radius clause — the predicate is for trained checkpoints (`--weights`).

use firmware_bridge::arm::ArmDescription;
use runtime::success::SuccessCriteria;
use runtime::system::SystemConfig;
use runtime::system::record::Recording;
use runtime::telemetry::RunReport;

use super::error::EvalError;
use super::report::RunOutcome;
use super::setup::EvalSetup;

/// The task-success predicate for one run: the end effectors within `radius_m` of their
/// start.
#[allow(clippy::too_many_arguments)]
pub(crate) fn judge(
    run: usize,
    seed: u64,
    sigma: f32,
    report: &RunReport,
    rec: &Recording,
    arm: &ArmDescription,
    setup: &EvalSetup,
    radius_m: f64,
) -> Result<RunOutcome, EvalError> {
    // The step bound the runs command within (the rig's, through the run's defaults).
    let limits = SystemConfig::default()
        .arm_limits(arm)
        .map_err(|e| EvalError::Model(format!("arm limits: {e}")))?;
    let arms = setup.rig.bimanual();
    let criteria = SuccessCriteria {
        limits: &limits,
        arms: &arms,
        radius_m,
    };
    let verdict = runtime::success::judge(report, &rec.ticks, &criteria)?;
    Ok(RunOutcome {
        run,
        seed,
        sigma,
        success: verdict.success(),
        failures: verdict.failures.iter().map(ToString::to_string).collect(),
        ticks: rec.ticks.len(),
        end_effector_drift_m: verdict.end_effector_drift_m,
        safety_interventions: report.safety_interventions,
    })
}

/// The 95% Wilson score interval of a success rate of `successes` in `n` trials (z = 1.96);
/// `[0, 1]` for no trials.
pub fn wilson_interval(successes: usize, n: usize) -> [f64; 2] {
    const Z: f64 = 1.959_963_984_540_054;
    if n == 0 {
        return [0.0, 1.0];
    }
    let (k, n) = (successes.min(n) as f64, n as f64);
    let p = k / n;
    let z2 = Z * Z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

#[cfg(test)]
mod tests {
    use super::wilson_interval;

    #[test]
    fn wilson_intervals_match_the_textbook_values() {
        // statsmodels' proportion_confint(k, n, method="wilson").
        let close =
            |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-4;
        assert!(
            close(wilson_interval(40, 50), [0.669_6, 0.887_6]),
            "{:?}",
            wilson_interval(40, 50)
        );
        assert!(
            close(wilson_interval(0, 10), [0.0, 0.277_5]),
            "{:?}",
            wilson_interval(0, 10)
        );
        assert!(
            close(wilson_interval(10, 10), [0.722_5, 1.0]),
            "{:?}",
            wilson_interval(10, 10)
        );
        assert_eq!(wilson_interval(0, 0), [0.0, 1.0]);
    }
}
