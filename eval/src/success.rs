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
use runtime::safety::{ALOHA_GRIPPER_MAX_STEP, ALOHA_MAX_STEP_RAD, aloha_limits};
use runtime::success::SuccessCriteria;
use runtime::system::record::Recording;
use runtime::telemetry::RunReport;

use super::closed_loop::ClosedLoopOptions;
use super::report::RunOutcome;
use super::{EvalError, EvalSetup};

/// The task-success predicate for one run.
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
    let arms = setup.rig.bimanual();
    let criteria = SuccessCriteria {
        limits: &limits,
        arms: &arms,
        radius_m: opts.success_radius_m,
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
