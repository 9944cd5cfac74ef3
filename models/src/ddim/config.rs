//! The scheduler's configuration, with diffusers' field names and defaults so a diffusers
//! `scheduler_config.json` deserializes as is (unknown keys such as `_class_name` are ignored).

use serde::{Deserialize, Serialize};

use super::DdimError;

/// How betas are laid over the train timesteps (diffusers' `beta_schedule`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum BetaSchedule {
    /// `torch.linspace(beta_start, beta_end, T)` in float32.
    #[default]
    #[serde(rename = "linear")]
    Linear,
    /// `torch.linspace(sqrt(beta_start), sqrt(beta_end), T) ** 2` in float32.
    #[serde(rename = "scaled_linear")]
    ScaledLinear,
    /// Glide's cosine schedule: `betas_for_alpha_bar(T)`, max_beta 0.999.
    #[serde(rename = "squaredcos_cap_v2")]
    SquaredcosCapV2,
}

/// How the inference timesteps are spread (diffusers' `timestep_spacing`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum TimestepSpacing {
    /// `arange(K) * (T // K)`, reversed, plus `steps_offset`.
    #[default]
    #[serde(rename = "leading")]
    Leading,
    /// `round(arange(T, 0, -T / K)) - 1`.
    #[serde(rename = "trailing")]
    Trailing,
    /// `round(linspace(0, T - 1, K))`, reversed.
    #[serde(rename = "linspace")]
    Linspace,
}

/// What the denoiser predicts (diffusers' `prediction_type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum PredictionType {
    /// The noise ε.
    #[default]
    #[serde(rename = "epsilon")]
    Epsilon,
    /// The clean sample x₀.
    #[serde(rename = "sample")]
    Sample,
    /// v = √ᾱ·ε − √(1−ᾱ)·x₀ (Imagen Video §2.4).
    #[serde(rename = "v_prediction")]
    VPrediction,
}

/// diffusers' `DDIMScheduler` constructor arguments. Defaults are diffusers' defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DdimConfig {
    /// T, the number of diffusion steps the model was trained with.
    pub num_train_timesteps: usize,
    /// β at the first train timestep (linear schedules; unused by the cosine one).
    pub beta_start: f64,
    /// β at the last train timestep (linear schedules; unused by the cosine one).
    pub beta_end: f64,
    /// How betas go from `beta_start` to `beta_end`.
    pub beta_schedule: BetaSchedule,
    /// Betas given directly; overrides `beta_schedule` (cast to f32 as torch does).
    pub trained_betas: Option<Vec<f64>>,
    /// Clamp the predicted x₀ to ±`clip_sample_range`.
    pub clip_sample: bool,
    /// At the last step (prev t < 0) use ᾱ = 1 rather than `alphas_cumprod[0]`.
    pub set_alpha_to_one: bool,
    /// Added to "leading" timesteps only (diffusers ignores it for the other spacings).
    pub steps_offset: usize,
    /// What the denoiser outputs: ε, x₀ or v.
    pub prediction_type: PredictionType,
    /// Dynamic thresholding: not supported, `true` is rejected.
    pub thresholding: bool,
    /// Only used by thresholding; kept so a diffusers config round-trips.
    pub dynamic_thresholding_ratio: f64,
    /// Bound of `clip_sample`'s clamp.
    pub clip_sample_range: f64,
    /// Only used by thresholding; kept so a diffusers config round-trips.
    pub sample_max_value: f64,
    /// How the K inference timesteps are picked from the T train timesteps.
    pub timestep_spacing: TimestepSpacing,
    /// Zero-terminal-SNR rescaling: not supported, `true` is rejected.
    pub rescale_betas_zero_snr: bool,
}

impl Default for DdimConfig {
    fn default() -> Self {
        Self {
            num_train_timesteps: 1000,
            beta_start: 0.0001,
            beta_end: 0.02,
            beta_schedule: BetaSchedule::Linear,
            trained_betas: None,
            clip_sample: true,
            set_alpha_to_one: true,
            steps_offset: 0,
            prediction_type: PredictionType::Epsilon,
            thresholding: false,
            dynamic_thresholding_ratio: 0.995,
            clip_sample_range: 1.0,
            sample_max_value: 1.0,
            timestep_spacing: TimestepSpacing::Leading,
            rescale_betas_zero_snr: false,
        }
    }
}

impl DdimConfig {
    /// The largest `num_train_timesteps` accepted: torch converts indices to f32 in its
    /// linspace, exact only up to 2^24, and it bounds the tables' memory.
    pub const MAX_TRAIN_TIMESTEPS: usize = 1 << 24;

    /// Diffusion Policy's noise scheduler (as LeRobot builds it): squaredcos_cap_v2, epsilon,
    /// clip_sample, set_alpha_to_one, steps_offset 0, and diffusers' default "leading" spacing.
    pub fn diffusion_policy(num_train_timesteps: usize) -> Self {
        Self {
            num_train_timesteps,
            beta_schedule: BetaSchedule::SquaredcosCapV2,
            ..Self::default()
        }
    }

    /// Rejects what the scheduler cannot run; called by `DdimScheduler::new`.
    pub fn validate(&self) -> Result<(), DdimError> {
        if self.num_train_timesteps == 0 {
            return Err(DdimError::NoTrainTimesteps);
        }
        if self.num_train_timesteps > Self::MAX_TRAIN_TIMESTEPS {
            return Err(DdimError::TooManyTrainTimesteps {
                num_train_timesteps: self.num_train_timesteps,
                max: Self::MAX_TRAIN_TIMESTEPS,
            });
        }
        if self.thresholding {
            return Err(DdimError::Unsupported("thresholding"));
        }
        if self.rescale_betas_zero_snr {
            return Err(DdimError::Unsupported("rescale_betas_zero_snr"));
        }
        // Checked only when used, as diffusers does; a NaN or negative range would make
        // the clamp bounds cross.
        if self.clip_sample {
            let r = self.clip_sample_range as f32;
            if r.is_nan() || r < 0.0 {
                return Err(DdimError::InvalidClipRange(self.clip_sample_range));
            }
        }
        if let Some(b) = &self.trained_betas
            && b.len() != self.num_train_timesteps
        {
            return Err(DdimError::TrainedBetasLength {
                expected: self.num_train_timesteps,
                got: b.len(),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serde_names_and_defaults() {
        let c = DdimConfig::default();
        assert_eq!(c.num_train_timesteps, 1000);
        assert!(c.clip_sample && c.set_alpha_to_one);
        assert_eq!(c.timestep_spacing, TimestepSpacing::Leading);
        let dp = DdimConfig::diffusion_policy(100);
        assert_eq!(dp.beta_schedule, BetaSchedule::SquaredcosCapV2);
        assert_eq!(dp.prediction_type, PredictionType::Epsilon);
        assert_eq!(dp.steps_offset, 0);
    }

    #[test]
    fn parses_a_diffusers_scheduler_config() {
        // As diffusers' save_config writes it (Diffusion Policy-style values).
        let json = r#"{
            "_class_name": "DDIMScheduler", "_diffusers_version": "0.43.0",
            "beta_end": 0.02, "beta_schedule": "squaredcos_cap_v2", "beta_start": 0.0001,
            "clip_sample": true, "clip_sample_range": 1.0, "dynamic_thresholding_ratio": 0.995,
            "num_train_timesteps": 100, "prediction_type": "epsilon",
            "rescale_betas_zero_snr": false, "sample_max_value": 1.0, "set_alpha_to_one": true,
            "steps_offset": 0, "thresholding": false, "timestep_spacing": "leading",
            "trained_betas": null
        }"#;
        let c: DdimConfig = serde_json::from_str(json).unwrap();
        assert_eq!(c, DdimConfig::diffusion_policy(100));
        let back = serde_json::to_value(&c).unwrap();
        assert_eq!(back["prediction_type"], "epsilon");
        assert_eq!(back["timestep_spacing"], "leading");
        // Unknown names are errors, not silent defaults.
        for bad in [
            r#"{"beta_schedule": "sigmoid"}"#,
            r#"{"timestep_spacing": "karras"}"#,
            r#"{"prediction_type": "flow"}"#,
        ] {
            assert!(serde_json::from_str::<DdimConfig>(bad).is_err(), "{bad}");
        }
        let v: DdimConfig = serde_json::from_str(r#"{"prediction_type": "v_prediction"}"#).unwrap();
        assert_eq!(v.prediction_type, PredictionType::VPrediction);
    }
}
