//! The denoising loop's own kernels, so a whole DDIM loop stays on the device:
//! - [`ENTRY_EMBEDDING`]: the policy's sinusoidal timestep embedding
//!   (`models::transformer::timestep_sinusoid`): `out[i] = sin(t·fᵢ)`,
//!   `out[half + i] = cos(t·fᵢ)`, `fᵢ = exp(−ln 10⁴ · i / half)`. The frequencies are a
//!   constant table the host writes once ([`timestep_frequencies`]) so `t·fᵢ` is the
//!   CPU's product bit for bit; sin/cos are the shader's own (range-reduced, ~1 ulp).
//! - [`ENTRY_STEP`]: diffusers' DDIM step (`models::ddim::DdimScheduler::step`) per
//!   element, for every prediction type, clipping and `use_clipped_model_output`; the
//!   scalars (√ᾱ_t, √(1−ᾱ_t), √ᾱ_prev, the direction coefficient, σ_t) are derived on the
//!   host in [`DdimStepParams::new`] with the scheduler's f32 operations.

/// The shader (both entry points).
pub const WGSL: &str = include_str!("../../wgsl/ddim.wgsl");
/// Entry point of the timestep embedding ([`EmbeddingParams`]).
pub const ENTRY_EMBEDDING: &str = "timestep_embedding";
/// Entry point of the DDIM step ([`DdimStepParams`]).
pub const ENTRY_STEP: &str = "ddim_step";
/// Workgroup size of both entry points (`WG`).
pub const WORKGROUP: u32 = 64;

/// `fᵢ = exp(−ln 10⁴ · i / half)` for `i < out.len()` (`half = out.len()`), exactly as
/// `timestep_sinusoid` computes them.
pub fn timestep_frequencies(out: &mut [f32]) {
    let half = out.len();
    let ln = -(10000.0f64.ln() as f32);
    for (i, f) in out.iter_mut().enumerate() {
        *f = (ln * i as f32 / half as f32).exp();
    }
}

/// Uniform params of [`ENTRY_EMBEDDING`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct EmbeddingParams {
    /// Frequencies; the embedding is `2·half` values (an odd dimension's last is unwritten).
    pub half: u32,
    /// `half` f32 from [`timestep_frequencies`].
    pub freq_off: u32,
    /// Word offset of the embedding `[2·half]`: sines, then cosines.
    pub out_off: u32,
    /// The timestep.
    pub t: f32,
}

impl EmbeddingParams {
    /// Embedding of dimension `dim` (half = dim / 2) of timestep `t`.
    pub fn new(dim: u32, t: f32, freq_off: u32, out_off: u32) -> Self {
        Self {
            half: dim / 2,
            freq_off,
            out_off,
            t,
        }
    }

    /// The uniform's bytes.
    pub fn bytes(&self) -> &[u8] {
        bytemuck::bytes_of(self)
    }
}

/// One invocation per frequency.
pub fn dispatch_embedding(p: &EmbeddingParams) -> [u32; 3] {
    [p.half.div_ceil(WORKGROUP), 1, 1]
}

/// What the model predicts (diffusers' `prediction_type`; the shader's code).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum DdimPrediction {
    /// The noise ε (`"epsilon"`).
    Epsilon = 0,
    /// The clean sample x₀ (`"sample"`).
    Sample = 1,
    /// The velocity v (`"v_prediction"`).
    VPrediction = 2,
}

/// One step's inputs as the scheduler knows them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DdimStep {
    /// ᾱ_t: the cumulative product of the alphas at the current timestep.
    pub alpha_prod_t: f32,
    /// `final_alpha_cumprod` when the previous timestep is negative.
    pub alpha_prod_t_prev: f32,
    /// 0 is deterministic DDIM; > 0 needs a noise operand.
    pub eta: f32,
    /// What the model output is.
    pub prediction: DdimPrediction,
    /// `Some(range)` when the config clips x₀ to ±range.
    pub clip_range: Option<f32>,
    /// Recompute ε from the clipped x₀ (diffusers' `use_clipped_model_output`).
    pub use_clipped_model_output: bool,
}

/// Uniform params of [`ENTRY_STEP`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct DdimStepParams {
    /// Elements of the sample.
    pub n: u32,
    /// Word offset of the current sample x_t.
    pub sample_off: u32,
    /// Word offset of the model output.
    pub model_off: u32,
    /// May equal `sample_off` (in place).
    pub out_off: u32,
    /// Word offset of the variance noise (unused when `has_noise` is 0).
    pub noise_off: u32,
    /// [`DdimPrediction`] as u32.
    pub prediction: u32,
    /// 1: clip x₀ to ±`clip_range`.
    pub clip: u32,
    /// 1: recompute ε from the clipped x₀.
    pub use_clipped_model_output: u32,
    /// 1: add `std_dev_t` · noise.
    pub has_noise: u32,
    /// Clip bound (used when `clip` is 1).
    pub clip_range: f32,
    /// √ᾱ_t.
    pub sqrt_a: f32,
    /// √(1 − ᾱ_t).
    pub sqrt_b: f32,
    /// √ᾱ_prev.
    pub sqrt_a_prev: f32,
    /// √(1 − ᾱ_prev − σ_t²): the coefficient of ε in the direction to x_t.
    pub dir_coeff: f32,
    /// σ_t = η · √variance.
    pub std_dev_t: f32,
    /// Pads the uniform to 16-byte multiples; zero.
    pub _pad: u32,
}

impl DdimStepParams {
    /// Params of one step over `n` elements. `noise_off` is the variance noise, added
    /// (times σ_t) only when `eta > 0`, as the scheduler ignores it at eta = 0; with
    /// `eta > 0` and no noise the step omits the noise term (the scheduler rejects that
    /// call; validate it where the loop is planned).
    pub fn new(
        step: &DdimStep,
        n: u32,
        sample_off: u32,
        model_off: u32,
        out_off: u32,
        noise_off: Option<u32>,
    ) -> Self {
        // The scheduler's scalar derivation, operation for operation.
        let (a, a_prev) = (step.alpha_prod_t, step.alpha_prod_t_prev);
        let beta_prod_t = 1.0 - a;
        let beta_prod_t_prev = 1.0 - a_prev;
        let variance = (beta_prod_t_prev / beta_prod_t) * (1.0 - a / a_prev);
        let std_dev_t = step.eta * variance.sqrt();
        let dir_coeff = (1.0 - a_prev - std_dev_t * std_dev_t).sqrt();
        let has_noise = step.eta > 0.0 && noise_off.is_some();
        Self {
            n,
            sample_off,
            model_off,
            out_off,
            noise_off: noise_off.unwrap_or(0),
            prediction: step.prediction as u32,
            clip: u32::from(step.clip_range.is_some()),
            use_clipped_model_output: u32::from(step.use_clipped_model_output),
            has_noise: u32::from(has_noise),
            clip_range: step.clip_range.unwrap_or(0.0),
            sqrt_a: a.sqrt(),
            sqrt_b: beta_prod_t.sqrt(),
            sqrt_a_prev: a_prev.sqrt(),
            dir_coeff,
            std_dev_t,
            _pad: 0,
        }
    }

    /// The uniform's bytes.
    pub fn bytes(&self) -> &[u8] {
        bytemuck::bytes_of(self)
    }
}

/// One invocation per element (2-D beyond 65 535 workgroups).
pub fn dispatch_step(p: &DdimStepParams) -> [u32; 3] {
    super::linear::dispatch_elementwise(p.n)
}

#[cfg(test)]
mod tests {
    use super::super::linear::check::*;
    use super::*;

    #[test]
    fn shader_validates_and_mirrors_params() {
        let m = validate("ddim.wgsl", WGSL);
        assert_mirrors::<EmbeddingParams>(&m, "EmbeddingParams");
        assert_mirrors::<DdimStepParams>(&m, "DdimStepParams");
        assert_entry(&m, ENTRY_EMBEDDING, [WORKGROUP, 1, 1]);
        assert_entry(&m, ENTRY_STEP, [WORKGROUP, 1, 1]);
    }

    #[test]
    fn frequencies_fall_from_one_to_a_ten_thousandth() {
        let mut f = [0.0f32; 64];
        timestep_frequencies(&mut f);
        assert_eq!(f[0], 1.0);
        assert!(f.windows(2).all(|w| w[1] < w[0]));
        // f_half would be 1e-4; the last is one step above it.
        let last = (-(10000f32.ln()) * 63.0 / 64.0).exp();
        assert!((f[63] - last).abs() <= 1e-6 * last, "{}", f[63]);
    }

    #[test]
    fn step_scalars_follow_the_scheduler() {
        let s = DdimStep {
            alpha_prod_t: 0.25,
            alpha_prod_t_prev: 0.64,
            eta: 0.0,
            prediction: DdimPrediction::VPrediction,
            clip_range: Some(1.0),
            use_clipped_model_output: false,
        };
        let p = DdimStepParams::new(&s, 8, 0, 8, 16, Some(24));
        assert_eq!(
            (p.sqrt_a, p.sqrt_b, p.sqrt_a_prev),
            (0.5, 0.75f32.sqrt(), 0.8)
        );
        assert_eq!(
            (p.std_dev_t, p.has_noise, p.prediction, p.clip),
            (0.0, 0, 2, 1)
        );
        assert!((p.dir_coeff - 0.6).abs() < 1e-6);
        let noisy = DdimStepParams::new(&DdimStep { eta: 1.0, ..s }, 8, 0, 8, 16, Some(24));
        // σ² = (0.36 / 0.75)(1 − 0.25 / 0.64); direction √(1 − ᾱ_prev − σ²).
        let var = (0.36f32 / 0.75) * (1.0 - 0.25 / 0.64);
        assert!((noisy.std_dev_t - var.sqrt()).abs() < 1e-6);
        assert!((noisy.dir_coeff - (0.36 - var).sqrt()).abs() < 1e-6);
        assert_eq!((noisy.has_noise, noisy.noise_off), (1, 24));
    }
}
