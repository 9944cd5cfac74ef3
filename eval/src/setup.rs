//! What every mode starts from: the validated options of one model, and the seeds of its
//! noise streams.

use std::path::PathBuf;

use kernels::gpu::BackendPref;
use models::config::ModelConfig;
use models::geometry::RigConfig;
use models::weights::WeightSet;

/// The validated options of one model, both modes share.
pub(crate) struct EvalSetup {
    pub cfg: ModelConfig,
    pub weights: WeightSet,
    /// Where `weights` came from.
    pub weights_origin: runtime::launch::WeightsOrigin,
    pub rig: RigConfig,
    pub sigma: f32,
    pub realisations: usize,
    pub seed: u64,
    pub horizon_stride: usize,
    pub lambda_depth: f32,
    pub label: String,
    pub plots: Option<PathBuf>,
    pub plot_frames: usize,
    pub backend: BackendPref,
    /// Closed loop: the experts' rate, Hz (0: every camera frame).
    pub expert_hz: f64,
}

/// A label as a directory name: letters, digits, `-`, `_` and `.`; anything else `_`.
pub(crate) fn sanitise(label: &str) -> String {
    let s: String = label
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() || s.chars().all(|c| c == '.') {
        "model".to_owned()
    } else {
        s
    }
}

/// The seed of noise stream `stream` of realisation `r` (0 = unperturbed): independent
/// streams from one user seed (SplitMix64's finaliser over the three).
pub(crate) fn stream_seed(seed: u64, r: usize, stream: usize) -> u64 {
    let mut z = seed
        ^ (r as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (stream as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
