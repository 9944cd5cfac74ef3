//! `DdimLoop`: the K-step denoising loop around a model closure, with its buffers
//! allocated once.

use thiserror::Error;

use super::{DdimError, DdimScheduler, NoiseSource, StepOptions};

/// A failed loop: the scheduler rejected something, or the model closure failed.
#[derive(Debug, Error)]
pub enum LoopError<E> {
    /// The scheduler rejected a config, buffer or step.
    #[error(transparent)]
    Ddim(#[from] DdimError),
    /// The model closure failed.
    #[error("the denoiser failed at timestep {timestep}")]
    Model {
        /// The timestep being denoised.
        timestep: i64,
        /// The closure's error.
        #[source]
        source: E,
    },
}

/// Runs every timestep of a scheduler: model → step → next sample. Holds the model output,
/// the next sample and the step noise, sized once, so a loop allocates nothing.
#[derive(Debug, Clone)]
pub struct DdimLoop {
    model_output: Vec<f32>,
    next: Vec<f32>,
    noise: Vec<f32>,
}

impl DdimLoop {
    /// Buffers for samples of `len` values (e.g. 10 × 14 = 140 for one action chunk).
    pub fn new(len: usize) -> Self {
        Self {
            model_output: vec![0.0; len],
            next: vec![0.0; len],
            noise: vec![0.0; len],
        }
    }

    /// Values per sample the buffers hold.
    pub fn len(&self) -> usize {
        self.next.len()
    }

    /// Whether the buffers hold no values.
    pub fn is_empty(&self) -> bool {
        self.next.is_empty()
    }

    /// Denoises `sample` in place over `scheduler.timesteps()`.
    ///
    /// `model(sample, timestep, output)` writes the denoiser's prediction into `output`.
    /// `noise` supplies the step noise and is required when `options.eta > 0` (draw the
    /// initial sample from it too, before calling, for a fully seeded run).
    pub fn run<E, M>(
        &mut self,
        scheduler: &DdimScheduler,
        sample: &mut [f32],
        options: StepOptions,
        mut noise: Option<&mut dyn NoiseSource>,
        mut model: M,
    ) -> Result<(), LoopError<E>>
    where
        M: FnMut(&[f32], i64, &mut [f32]) -> Result<(), E>,
    {
        if sample.len() != self.len() {
            return Err(DdimError::LengthMismatch {
                what: "sample",
                expected: self.len(),
                got: sample.len(),
            }
            .into());
        }
        // Fail before the first (expensive) model call, not after it.
        if scheduler.num_inference_steps().is_none() {
            return Err(DdimError::TimestepsNotSet.into());
        }
        let stochastic = options.eta > 0.0;
        if stochastic && noise.is_none() {
            return Err(DdimError::NoiseRequired.into());
        }
        for &t in scheduler.timesteps() {
            model(sample, t, &mut self.model_output).map_err(|source| LoopError::Model {
                timestep: t,
                source,
            })?;
            let z = match noise.as_deref_mut() {
                Some(src) if stochastic => {
                    src.fill(&mut self.noise);
                    Some(self.noise.as_slice())
                }
                _ => None,
            };
            scheduler.step(&self.model_output, t, sample, options, z, &mut self.next)?;
            sample.copy_from_slice(&self.next);
        }
        Ok(())
    }
}
