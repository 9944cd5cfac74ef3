//! What the runtime will use for a config and step count, for `midmoe schedule --json`.

use serde::Serialize;

use super::{DdimConfig, DdimError, DdimScheduler};

/// The schedule for one config and K: each step's timestep, the previous timestep `step`
/// will use (`t - T // K`, negative meaning `final_alpha_cumprod`), and both ᾱ values.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ScheduleReport {
    /// The scheduler config the report is for.
    pub config: DdimConfig,
    /// K, the number of inference steps.
    pub num_inference_steps: usize,
    /// `T // K`, the stride of the prev-timestep rule.
    pub step_ratio: usize,
    /// ᾱ used when the previous timestep is negative.
    pub final_alpha_cumprod: f32,
    /// Each step's timestep, descending.
    pub timesteps: Vec<i64>,
    /// Each step's previous timestep (`t - step_ratio`); negative at the last step.
    pub prev_timesteps: Vec<i64>,
    /// ᾱ at each step's timestep.
    pub alphas_cumprod: Vec<f32>,
    /// ᾱ at each step's previous timestep (`final_alpha_cumprod` where it is negative).
    pub alphas_cumprod_prev: Vec<f32>,
}

/// Builds the scheduler for `config`, sets K steps and reports the result; errors are the
/// same ones the runtime would hit.
pub fn schedule_report(
    config: &DdimConfig,
    num_inference_steps: usize,
) -> Result<ScheduleReport, DdimError> {
    let mut s = DdimScheduler::new(config.clone())?;
    let timesteps = s.set_timesteps(num_inference_steps)?.to_vec();
    let mut report = ScheduleReport {
        config: config.clone(),
        num_inference_steps,
        step_ratio: config.num_train_timesteps / num_inference_steps,
        final_alpha_cumprod: s.final_alpha_cumprod(),
        prev_timesteps: Vec::with_capacity(timesteps.len()),
        alphas_cumprod: Vec::with_capacity(timesteps.len()),
        alphas_cumprod_prev: Vec::with_capacity(timesteps.len()),
        timesteps: Vec::new(),
    };
    for &t in &timesteps {
        let prev = s.prev_timestep(t)?;
        report.prev_timesteps.push(prev);
        report.alphas_cumprod.push(s.alpha_prod(t)?);
        report.alphas_cumprod_prev.push(s.alpha_prod_prev(prev)?);
    }
    report.timesteps = timesteps;
    Ok(report)
}
