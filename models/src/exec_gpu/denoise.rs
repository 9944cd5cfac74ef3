//! The whole DDIM loop in one submit: per timestep, copy the running sample into the plan's
//! noisy-actions input, write the timestep embedding into its sinusoid input, run the
//! denoise-step plan, and take the DDIM step in place on the sample — all dispatches of one
//! encoder, so nothing comes back to the host between steps.

use kernels::gpu::GpuError;
use kernels::gpu::ops::{data, ddim};

use super::lower::{Kernel, Locator, Lowered, lower};
use crate::ddim::{DdimError, DdimScheduler, PredictionType, StepOptions};

/// What [`super::GpuExecutor::with_denoise_loop`] needs: the scheduler (timesteps set), the
/// step options, and the plan's tensor names for the loop's three hooks.
#[derive(Debug, Clone, Copy)]
pub struct DenoiseLoop<'a> {
    /// The scheduler, with [`set_timesteps`](DdimScheduler::set_timesteps) already run; the
    /// loop takes its timesteps.
    pub scheduler: &'a DdimScheduler,
    /// The step rule (eta must be 0; thresholding is refused).
    pub options: StepOptions,
    /// Input `[chunk, action]` the sample is copied into before each step.
    pub noisy: &'a str,
    /// Input `[d]` the timestep embedding is written into.
    pub sinusoid: &'a str,
    /// Output the DDIM step reads (same length as `noisy`).
    pub model_output: &'a str,
}

/// Why a denoise loop cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DenoiseLoopError {
    /// The GPU backend failed.
    #[error(transparent)]
    Gpu(#[from] GpuError),
    /// The scheduler rejected its config or timesteps.
    #[error(transparent)]
    Ddim(#[from] DdimError),
    /// A tensor the loop needs is not in the plan.
    #[error("the plan has no {what} tensor named {name}")]
    Missing {
        /// Its role (input or output).
        what: &'static str,
        /// The name looked up.
        name: String,
    },
    /// A tensor or buffer has the wrong number of values.
    #[error("{what} has {got} values, the loop needs {want}")]
    Length {
        /// Which one.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The length the loop needs.
        want: usize,
    },
    /// `eta > 0` was asked for; holds that eta.
    #[error("the device loop supports deterministic DDIM (eta = 0) only, got eta = {0}")]
    Stochastic(f32),
    /// Dynamic thresholding was asked for.
    #[error("the device loop does not implement dynamic thresholding")]
    Thresholding,
}

/// Word offsets of the loop's own region (before the arena).
#[derive(Debug, Clone, Copy)]
pub(super) struct LoopRegion {
    pub freqs: u32,
    pub sample: u32,
    pub n: u32,
}

/// The loop's plan hooks, resolved and checked.
pub(super) struct LoopHooks {
    pub noisy: crate::plan::TensorId,
    pub sinusoid: crate::plan::TensorId,
    pub model_output: crate::plan::TensorId,
    pub n: usize,
    pub half: usize,
}

impl DenoiseLoop<'_> {
    pub(super) fn hooks(&self, plan: &crate::plan::Plan) -> Result<LoopHooks, DenoiseLoopError> {
        let missing = |what, name: &str| DenoiseLoopError::Missing {
            what,
            name: name.to_owned(),
        };
        let noisy = plan
            .input(self.noisy)
            .ok_or_else(|| missing("input", self.noisy))?;
        let sinusoid = plan
            .input(self.sinusoid)
            .ok_or_else(|| missing("input", self.sinusoid))?;
        let model_output = plan
            .output(self.model_output)
            .ok_or_else(|| missing("output", self.model_output))?;
        let n = plan.tensor(noisy).len();
        let got = plan.tensor(model_output).len();
        if got != n {
            return Err(DenoiseLoopError::Length {
                what: "the model output",
                got,
                want: n,
            });
        }
        if self.options.eta != 0.0 {
            return Err(DenoiseLoopError::Stochastic(self.options.eta));
        }
        if self.scheduler.config().thresholding {
            return Err(DenoiseLoopError::Thresholding);
        }
        if self.scheduler.num_inference_steps().is_none() {
            return Err(DdimError::TimestepsNotSet.into());
        }
        Ok(LoopHooks {
            noisy,
            sinusoid,
            model_output,
            n,
            half: plan.tensor(sinusoid).len() / 2,
        })
    }

    /// Every step's dispatches, in order (`op` = the plan op, or `plan.ops.len()` for the
    /// loop's own copy, embedding and step kernels).
    pub(super) fn lower(
        &self,
        hooks: &LoopHooks,
        region: LoopRegion,
        at: &Locator,
        out: &mut Vec<Lowered>,
    ) -> Result<(), DenoiseLoopError> {
        let s = self.scheduler;
        let config = s.config();
        let own = at.plan.ops.len();
        let prediction = match config.prediction_type {
            PredictionType::Epsilon => ddim::DdimPrediction::Epsilon,
            PredictionType::Sample => ddim::DdimPrediction::Sample,
            PredictionType::VPrediction => ddim::DdimPrediction::VPrediction,
        };
        let sin_dim = at.plan.tensor(hooks.sinusoid).len() as u32;
        for &t in s.timesteps() {
            let copy = data::CopyParams {
                n: region.n,
                x_off: region.sample,
                y_off: at.off(hooks.noisy),
                _pad: 0,
            };
            out.push(Lowered::new(
                own,
                data::WGSL,
                data::ENTRY_COPY,
                &copy,
                data::dispatch_copy(&copy),
            ));
            let emb =
                ddim::EmbeddingParams::new(sin_dim, t as f32, region.freqs, at.off(hooks.sinusoid));
            out.push(Lowered::new(
                own,
                ddim::WGSL,
                ddim::ENTRY_EMBEDDING,
                &emb,
                ddim::dispatch_embedding(&emb),
            ));
            for (i, op) in at.plan.ops.iter().enumerate() {
                lower(i, op, at, out)?;
            }
            let step = ddim::DdimStep {
                alpha_prod_t: s.alpha_prod(t)?,
                alpha_prod_t_prev: s.alpha_prod_prev(s.prev_timestep(t)?)?,
                eta: self.options.eta,
                prediction,
                clip_range: config
                    .clip_sample
                    .then_some(config.clip_sample_range as f32),
                use_clipped_model_output: self.options.use_clipped_model_output,
            };
            let p = ddim::DdimStepParams::new(
                &step,
                region.n,
                region.sample,
                at.off(hooks.model_output),
                region.sample,
                None,
            );
            out.push(Lowered::new(
                own,
                ddim::WGSL,
                ddim::ENTRY_STEP,
                &p,
                ddim::dispatch_step(&p),
            ));
        }
        Ok(())
    }
}

impl Lowered {
    pub(super) fn new<P: kernels::gpu::bytemuck::Pod>(
        op: usize,
        wgsl: &'static str,
        entry: &'static str,
        params: &P,
        groups: [u32; 3],
    ) -> Self {
        Self {
            op,
            kernel: Kernel { wgsl, entry },
            params: kernels::gpu::bytemuck::bytes_of(params).to_vec(),
            groups,
        }
    }
}
