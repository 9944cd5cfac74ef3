//! The scheduler: tables from the config, timesteps from `set_timesteps`, and `step`.

use super::{DdimConfig, DdimError, PredictionType, betas, timesteps};

/// Per-call options of [`DdimScheduler::step`] (diffusers' `eta` and
/// `use_clipped_model_output`). The default is deterministic DDIM.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepOptions {
    /// 0 is DDIM (deterministic), 1 is DDPM-like. Must be finite and >= 0; above 1 the
    /// direction term's square root can go negative and give NaN, as in diffusers.
    pub eta: f32,
    /// Re-derive ε from the clipped x₀ (Glide) instead of keeping the model's.
    pub use_clipped_model_output: bool,
}

/// The scalars one step used; handy for logging and tests. Costs nothing to return.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// The timestep t the step denoised from.
    pub timestep: i64,
    /// `timestep - T // K` (diffusers' rule, not the next entry of `timesteps`).
    pub prev_timestep: i64,
    /// ᾱ at `timestep`.
    pub alpha_prod_t: f32,
    /// `final_alpha_cumprod` when `prev_timestep < 0`.
    pub alpha_prod_t_prev: f32,
    /// σ_t = eta · √variance.
    pub std_dev_t: f32,
}

/// diffusers' `DDIMScheduler`: build it from a config, call [`set_timesteps`], then
/// [`step`] once per entry of [`timesteps`].
///
/// [`set_timesteps`]: Self::set_timesteps
/// [`step`]: Self::step
/// [`timesteps`]: Self::timesteps
#[derive(Debug, Clone)]
pub struct DdimScheduler {
    config: DdimConfig,
    betas: Vec<f32>,
    alphas_cumprod: Vec<f32>,
    final_alpha_cumprod: f32,
    timesteps: Vec<i64>,
    num_inference_steps: Option<usize>,
}

impl DdimScheduler {
    /// Validates `config` and computes betas and `alphas_cumprod` as diffusers' `__init__`.
    pub fn new(config: DdimConfig) -> Result<Self, DdimError> {
        config.validate()?;
        let betas = betas::betas(&config)?;
        let alphas_cumprod = betas::alphas_cumprod(&betas);
        let final_alpha_cumprod = if config.set_alpha_to_one {
            1.0
        } else {
            alphas_cumprod[0]
        };
        // Like diffusers before set_timesteps: every train step, descending; not steppable.
        let timesteps = (0..config.num_train_timesteps as i64).rev().collect();
        Ok(Self {
            config,
            betas,
            alphas_cumprod,
            final_alpha_cumprod,
            timesteps,
            num_inference_steps: None,
        })
    }

    /// The config the scheduler was built from.
    pub fn config(&self) -> &DdimConfig {
        &self.config
    }

    /// β for every train timestep, f32 as diffusers holds it.
    pub fn betas(&self) -> &[f32] {
        &self.betas
    }

    /// ᾱ for every train timestep, f32 as diffusers holds it.
    pub fn alphas_cumprod(&self) -> &[f32] {
        &self.alphas_cumprod
    }

    /// ᾱ used when the previous timestep is negative (1 or `alphas_cumprod[0]`).
    pub fn final_alpha_cumprod(&self) -> f32 {
        self.final_alpha_cumprod
    }

    /// The inference timesteps, descending, once [`set_timesteps`](Self::set_timesteps)
    /// has run; before that all train timesteps, as in diffusers.
    pub fn timesteps(&self) -> &[i64] {
        &self.timesteps
    }

    /// K, once [`set_timesteps`](Self::set_timesteps) has run; `None` before.
    pub fn num_inference_steps(&self) -> Option<usize> {
        self.num_inference_steps
    }

    /// Sets K inference steps and returns the timesteps (see [`timesteps::timesteps`] for
    /// the cases rejected where diffusers would index outside the table).
    pub fn set_timesteps(&mut self, num_inference_steps: usize) -> Result<&[i64], DdimError> {
        let c = &self.config;
        self.timesteps = timesteps::timesteps(
            c.timestep_spacing,
            c.num_train_timesteps,
            num_inference_steps,
            c.steps_offset,
        )?;
        self.num_inference_steps = Some(num_inference_steps);
        Ok(&self.timesteps)
    }

    /// `t - T // K`, the previous timestep `step` uses.
    pub fn prev_timestep(&self, timestep: i64) -> Result<i64, DdimError> {
        let k = self.num_inference_steps.ok_or(DdimError::TimestepsNotSet)?;
        timestep
            .checked_sub((self.config.num_train_timesteps / k) as i64)
            .ok_or(DdimError::TimestepOutOfRange {
                timestep,
                num_train_timesteps: self.config.num_train_timesteps,
            })
    }

    /// `alphas_cumprod[t]`, rejecting t outside the table.
    pub fn alpha_prod(&self, timestep: i64) -> Result<f32, DdimError> {
        usize::try_from(timestep)
            .ok()
            .and_then(|i| self.alphas_cumprod.get(i).copied())
            .ok_or(DdimError::TimestepOutOfRange {
                timestep,
                num_train_timesteps: self.config.num_train_timesteps,
            })
    }

    /// The previous ᾱ: `alphas_cumprod[prev]`, or `final_alpha_cumprod` when `prev < 0`.
    pub fn alpha_prod_prev(&self, prev_timestep: i64) -> Result<f32, DdimError> {
        if prev_timestep < 0 {
            Ok(self.final_alpha_cumprod)
        } else {
            self.alpha_prod(prev_timestep)
        }
    }

    /// One DDIM step from `sample` at `timestep` to `prev_sample`, as diffusers' `step`:
    /// the same f32 operations in the same order, element by element, with no allocation.
    ///
    /// `noise` is diffusers' `variance_noise`: required when `options.eta > 0`, ignored
    /// otherwise. All slices must have the same length.
    pub fn step(
        &self,
        model_output: &[f32],
        timestep: i64,
        sample: &[f32],
        options: StepOptions,
        noise: Option<&[f32]>,
        prev_sample: &mut [f32],
    ) -> Result<StepInfo, DdimError> {
        let n = sample.len();
        check_len("model_output", n, model_output.len())?;
        check_len("prev_sample", n, prev_sample.len())?;
        let eta = options.eta;
        if !(eta.is_finite() && eta >= 0.0) {
            return Err(DdimError::InvalidEta(eta));
        }
        let noise = if eta > 0.0 {
            let z = noise.ok_or(DdimError::NoiseRequired)?;
            check_len("noise", n, z.len())?;
            Some(z)
        } else {
            None
        };

        let prev_timestep = self.prev_timestep(timestep)?;
        let alpha_prod_t = self.alpha_prod(timestep)?;
        let alpha_prod_t_prev = self.alpha_prod_prev(prev_timestep)?;
        let beta_prod_t = 1.0 - alpha_prod_t;
        let beta_prod_t_prev = 1.0 - alpha_prod_t_prev;
        // torch turns `x ** 0.5` into sqrt and `x ** 2` into x * x. (Its sqrt is MKL's,
        // off by 1 ulp now and then; ours is correctly rounded.)
        let sqrt_a = alpha_prod_t.sqrt();
        let sqrt_b = beta_prod_t.sqrt();
        let variance = (beta_prod_t_prev / beta_prod_t) * (1.0 - alpha_prod_t / alpha_prod_t_prev);
        let std_dev_t = eta * variance.sqrt();
        let dir_coeff = (1.0 - alpha_prod_t_prev - std_dev_t * std_dev_t).sqrt();
        let sqrt_a_prev = alpha_prod_t_prev.sqrt();
        let clip = self
            .config
            .clip_sample
            .then_some(self.config.clip_sample_range as f32);
        let prediction = self.config.prediction_type;

        for i in 0..n {
            let (s, m) = (sample[i], model_output[i]);
            let (x0, eps) = match prediction {
                PredictionType::Epsilon => ((s - sqrt_b * m) / sqrt_a, m),
                PredictionType::Sample => (m, (s - sqrt_a * m) / sqrt_b),
                PredictionType::VPrediction => (sqrt_a * s - sqrt_b * m, sqrt_a * m + sqrt_b * s),
            };
            // validate() made the range a non-negative number, so clamp cannot panic.
            let x0 = match clip {
                Some(r) => x0.clamp(-r, r),
                None => x0,
            };
            let eps = if options.use_clipped_model_output {
                (s - sqrt_a * x0) / sqrt_b
            } else {
                eps
            };
            let mut prev = sqrt_a_prev * x0 + dir_coeff * eps;
            if let Some(z) = noise {
                prev += std_dev_t * z[i];
            }
            prev_sample[i] = prev;
        }
        Ok(StepInfo {
            timestep,
            prev_timestep,
            alpha_prod_t,
            alpha_prod_t_prev,
            std_dev_t,
        })
    }

    /// Forward diffusion, as diffusers' `add_noise`:
    /// `out = √ᾱ_t · original + √(1 − ᾱ_t) · noise`, with one timestep per batch row
    /// (`original` is `timesteps.len()` equal rows). Needs no `set_timesteps`.
    pub fn add_noise(
        &self,
        original: &[f32],
        noise: &[f32],
        timesteps: &[i64],
        out: &mut [f32],
    ) -> Result<(), DdimError> {
        let n = original.len();
        check_len("noise", n, noise.len())?;
        check_len("add_noise output", n, out.len())?;
        if timesteps.is_empty() || !n.is_multiple_of(timesteps.len()) {
            return Err(DdimError::BatchMismatch {
                len: n,
                rows: timesteps.len(),
            });
        }
        let row = n / timesteps.len();
        for (b, &t) in timesteps.iter().enumerate() {
            let a = self.alpha_prod(t)?;
            let (sa, sb) = (a.sqrt(), (1.0 - a).sqrt());
            let span = b * row..(b + 1) * row;
            for ((o, &x), &z) in out[span.clone()]
                .iter_mut()
                .zip(&original[span.clone()])
                .zip(&noise[span])
            {
                *o = sa * x + sb * z;
            }
        }
        Ok(())
    }
}

fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), DdimError> {
    if expected == got {
        Ok(())
    } else {
        Err(DdimError::LengthMismatch {
            what,
            expected,
            got,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ddim::{
        BetaSchedule, DdimLoop, GaussianNoise, LoopError, NoiseSource, TimestepSpacing,
    };

    fn dp() -> DdimScheduler {
        let mut s = DdimScheduler::new(DdimConfig::diffusion_policy(100)).unwrap();
        s.set_timesteps(10).unwrap();
        s
    }

    #[test]
    fn config_errors() {
        let bad = |c: DdimConfig| DdimScheduler::new(c).unwrap_err();
        let d = DdimConfig::default;
        assert_eq!(
            bad(DdimConfig {
                num_train_timesteps: 0,
                ..d()
            }),
            DdimError::NoTrainTimesteps
        );
        assert!(matches!(
            bad(DdimConfig {
                num_train_timesteps: usize::MAX,
                ..d()
            }),
            DdimError::TooManyTrainTimesteps { .. }
        ));
        assert_eq!(
            bad(DdimConfig {
                thresholding: true,
                ..d()
            }),
            DdimError::Unsupported("thresholding")
        );
        assert_eq!(
            bad(DdimConfig {
                rescale_betas_zero_snr: true,
                ..d()
            }),
            DdimError::Unsupported("rescale_betas_zero_snr")
        );
        assert_eq!(
            bad(DdimConfig {
                clip_sample_range: -1.0,
                ..d()
            }),
            DdimError::InvalidClipRange(-1.0)
        );
        assert!(matches!(
            bad(DdimConfig {
                clip_sample_range: f64::NAN,
                ..d()
            }),
            DdimError::InvalidClipRange(_)
        ));
        // An unused range is not checked, as in diffusers.
        assert!(
            DdimScheduler::new(DdimConfig {
                clip_sample: false,
                clip_sample_range: f64::NAN,
                ..d()
            })
            .is_ok()
        );
        assert_eq!(
            bad(DdimConfig {
                num_train_timesteps: 4,
                trained_betas: Some(vec![0.1; 3]),
                ..d()
            }),
            DdimError::TrainedBetasLength {
                expected: 4,
                got: 3
            }
        );
    }

    #[test]
    fn set_timesteps_errors() {
        let mut s = DdimScheduler::new(DdimConfig::diffusion_policy(100)).unwrap();
        assert_eq!(s.set_timesteps(0), Err(DdimError::NoInferenceSteps));
        assert_eq!(
            s.set_timesteps(101),
            Err(DdimError::TooManyInferenceSteps {
                num_inference_steps: 101,
                num_train_timesteps: 100
            })
        );
        // A failed call leaves the scheduler unset.
        assert_eq!(s.num_inference_steps(), None);
        assert_eq!(s.set_timesteps(100).unwrap().len(), 100);
    }

    #[test]
    fn step_errors() {
        let x = [0.1_f32; 4];
        let mut out = [0.0_f32; 4];
        let det = StepOptions::default();
        let unset = DdimScheduler::new(DdimConfig::default()).unwrap();
        assert_eq!(
            unset.step(&x, 999, &x, det, None, &mut out),
            Err(DdimError::TimestepsNotSet)
        );
        let s = dp();
        for t in [-1, 100, i64::MIN, i64::MAX] {
            assert!(
                matches!(
                    s.step(&x, t, &x, det, None, &mut out),
                    Err(DdimError::TimestepOutOfRange { .. })
                ),
                "t = {t}"
            );
        }
        assert_eq!(
            s.step(&x[..3], 90, &x, det, None, &mut out),
            Err(DdimError::LengthMismatch {
                what: "model_output",
                expected: 4,
                got: 3
            })
        );
        assert_eq!(
            s.step(&x, 90, &x, det, None, &mut out[..2]),
            Err(DdimError::LengthMismatch {
                what: "prev_sample",
                expected: 4,
                got: 2
            })
        );
        for eta in [-0.1, f32::NAN, f32::INFINITY] {
            let o = StepOptions { eta, ..det };
            assert!(matches!(
                s.step(&x, 90, &x, o, None, &mut out),
                Err(DdimError::InvalidEta(_))
            ));
        }
        let noisy = StepOptions { eta: 0.5, ..det };
        assert_eq!(
            s.step(&x, 90, &x, noisy, None, &mut out),
            Err(DdimError::NoiseRequired)
        );
        assert!(matches!(
            s.step(&x, 90, &x, noisy, Some(&x[..1]), &mut out),
            Err(DdimError::LengthMismatch { what: "noise", .. })
        ));
        // eta = 0 ignores noise, as diffusers does.
        let mut a = [0.0; 4];
        s.step(&x, 90, &x, det, None, &mut a).unwrap();
        s.step(&x, 90, &x, det, Some(&[9.0; 4]), &mut out).unwrap();
        assert_eq!(a, out);
    }

    #[test]
    fn last_step_uses_final_alpha_cumprod() {
        let x = [0.3_f32; 2];
        let mut out = [0.0_f32; 2];
        let info = dp()
            .step(&x, 0, &x, StepOptions::default(), None, &mut out)
            .unwrap();
        assert_eq!((info.prev_timestep, info.alpha_prod_t_prev), (-10, 1.0));
        let mut s = DdimScheduler::new(DdimConfig {
            set_alpha_to_one: false,
            ..DdimConfig::diffusion_policy(100)
        })
        .unwrap();
        s.set_timesteps(10).unwrap();
        let info = s
            .step(&x, 0, &x, StepOptions::default(), None, &mut out)
            .unwrap();
        assert_eq!(info.alpha_prod_t_prev, s.alphas_cumprod()[0]);
        // prev = t - T // K even where the next listed timestep differs (linspace).
        let mut s = DdimScheduler::new(DdimConfig {
            num_train_timesteps: 50,
            timestep_spacing: TimestepSpacing::Linspace,
            beta_schedule: BetaSchedule::Linear,
            ..DdimConfig::default()
        })
        .unwrap();
        assert_eq!(s.set_timesteps(10).unwrap()[..3], [49, 44, 38]);
        assert_eq!(s.prev_timestep(44), Ok(39));
    }

    #[test]
    fn add_noise_errors() {
        let s = dp();
        let x = [0.5_f32; 6];
        let mut out = [0.0_f32; 6];
        assert_eq!(
            s.add_noise(&x, &x, &[1, 2, 3, 4], &mut out),
            Err(DdimError::BatchMismatch { len: 6, rows: 4 })
        );
        assert_eq!(
            s.add_noise(&x, &x, &[], &mut out),
            Err(DdimError::BatchMismatch { len: 6, rows: 0 })
        );
        assert!(matches!(
            s.add_noise(&x, &x, &[5, 100], &mut out),
            Err(DdimError::TimestepOutOfRange { timestep: 100, .. })
        ));
        s.add_noise(&x, &x, &[0, 99], &mut out).unwrap();
    }

    #[derive(Debug, thiserror::Error, PartialEq)]
    #[error("model broke")]
    struct ModelBroke;

    #[test]
    fn loop_errors_and_determinism() {
        let s = dp();
        let det = StepOptions::default();
        let zero = |_: &[f32], _: i64, out: &mut [f32]| {
            out.fill(0.0);
            Ok::<(), ModelBroke>(())
        };
        let mut l = DdimLoop::new(4);
        let mut x = [0.2_f32; 4];
        assert!(matches!(
            l.run(&s, &mut x[..3], det, None, zero),
            Err(LoopError::Ddim(DdimError::LengthMismatch { .. }))
        ));
        // Not set up: fails before calling the model.
        let unset = DdimScheduler::new(DdimConfig::default()).unwrap();
        let mut calls = 0;
        let counting = |_: &[f32], _: i64, _: &mut [f32]| {
            calls += 1;
            Ok::<(), ModelBroke>(())
        };
        assert!(matches!(
            l.run(&unset, &mut x, det, None, counting),
            Err(LoopError::Ddim(DdimError::TimestepsNotSet))
        ));
        assert_eq!(calls, 0);
        let noisy = StepOptions { eta: 1.0, ..det };
        assert!(matches!(
            l.run(&s, &mut x, noisy, None, zero),
            Err(LoopError::Ddim(DdimError::NoiseRequired))
        ));
        let failing = |_: &[f32], t: i64, _: &mut [f32]| {
            if t == 50 { Err(ModelBroke) } else { Ok(()) }
        };
        match l.run(&s, &mut x, det, None, failing) {
            Err(LoopError::Model { timestep, source }) => {
                assert_eq!((timestep, source), (50, ModelBroke))
            }
            other => panic!("{other:?}"),
        }
        // A seeded eta > 0 run is reproducible.
        let run = |seed| {
            let mut g = GaussianNoise::new(seed);
            let mut x = [0.0_f32; 4];
            g.fill(&mut x);
            DdimLoop::new(4)
                .run(
                    &s,
                    &mut x,
                    noisy,
                    Some(&mut g),
                    |x: &[f32], _, out: &mut [f32]| {
                        out.copy_from_slice(x);
                        Ok::<(), ModelBroke>(())
                    },
                )
                .unwrap();
            x
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3), run(4));
        assert!(run(3).iter().all(|v| v.is_finite()));
    }
}
