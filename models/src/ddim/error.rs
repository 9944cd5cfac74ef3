//! The one error type of the DDIM module.

use thiserror::Error;

/// Everything that can go wrong building a schedule or taking a step. No DDIM code panics on
/// bad input; it returns one of these.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum DdimError {
    /// The config asks for zero training timesteps.
    #[error("num_train_timesteps must be at least 1")]
    NoTrainTimesteps,
    /// The config asks for more training timesteps than are supported.
    #[error("num_train_timesteps {num_train_timesteps} is over the supported {max}")]
    TooManyTrainTimesteps {
        /// The training timesteps asked for.
        num_train_timesteps: usize,
        /// The most supported.
        max: usize,
    },
    /// Zero inference steps were asked for.
    #[error("num_inference_steps must be at least 1")]
    NoInferenceSteps,
    /// More inference steps than training timesteps were asked for.
    #[error(
        "num_inference_steps {num_inference_steps} cannot be larger than num_train_timesteps {num_train_timesteps}"
    )]
    TooManyInferenceSteps {
        /// The inference steps asked for.
        num_inference_steps: usize,
        /// The training timesteps they must not exceed.
        num_train_timesteps: usize,
    },
    /// The config enables a diffusers feature this implementation lacks (named, e.g.
    /// `"thresholding"`).
    #[error("{0} is not supported by this DDIM implementation")]
    Unsupported(&'static str),
    /// `trained_betas` does not have one value per training timestep.
    #[error("trained_betas has {got} values but num_train_timesteps is {expected}")]
    TrainedBetasLength {
        /// `num_train_timesteps`.
        expected: usize,
        /// The number of betas given.
        got: usize,
    },
    /// A beta is not strictly between 0 and 1.
    #[error("beta[{index}] = {value} is outside (0, 1): alphas_cumprod would be unusable")]
    BetaOutOfRange {
        /// The timestep index of the bad beta.
        index: usize,
        /// Its value.
        value: f32,
    },
    /// `clip_sample_range` is negative or not a number.
    #[error("clip_sample_range must be a non-negative number, got {0}")]
    InvalidClipRange(f64),
    /// Trailing spacing with these step counts yields the wrong number of timesteps (numpy's
    /// float arange overshoots), so diffusers' schedule cannot be matched.
    #[error(
        "trailing spacing with {num_train_timesteps} train / {num_inference_steps} inference steps: \
         numpy's float arange yields {got} timesteps ending in {last} (diffusers would step at alphas_cumprod[-1]); \
         choose another step count"
    )]
    TrailingOvershoot {
        /// The training timesteps.
        num_train_timesteps: usize,
        /// The inference steps asked for.
        num_inference_steps: usize,
        /// How many timesteps the arange produced.
        got: usize,
        /// The last of them (negative when it overshoots past 0).
        last: i64,
    },
    /// A step was asked for at a timestep outside the training range.
    #[error("timestep {timestep} is outside 0..{num_train_timesteps}")]
    TimestepOutOfRange {
        /// The timestep given.
        timestep: i64,
        /// The training timesteps (the exclusive upper bound).
        num_train_timesteps: usize,
    },
    /// `step` was called before `set_timesteps`.
    #[error("set_timesteps must be called before step")]
    TimestepsNotSet,
    /// A buffer passed to a step has the wrong length.
    #[error("{what} has {got} values, expected {expected}")]
    LengthMismatch {
        /// Which buffer.
        what: &'static str,
        /// The length needed.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// A batched buffer's length is not a multiple of the batch's row count.
    #[error("{len} values do not split into {rows} equal batch rows")]
    BatchMismatch {
        /// The buffer's length.
        len: usize,
        /// The number of batch rows.
        rows: usize,
    },
    /// `eta` is negative or not finite.
    #[error("eta must be finite and >= 0, got {0}")]
    InvalidEta(f32),
    /// `eta > 0` was asked for without a variance-noise source.
    #[error("eta > 0 needs variance noise, none was given")]
    NoiseRequired,
}
