//! Model configs (serde, TOML): the built-in `tiny`, `compact` and `paper`, or a user's file.
//! Every config is validated on load; a bad one is a typed error naming the field.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::ddim::DdimConfig;

/// ResNet block type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BlockKind {
    /// Two 3×3 convs (ResNet-18/34), expansion 1.
    Basic,
    /// 1×1, 3×3, 1×1 (ResNet-50), expansion 4.
    Bottleneck,
}

impl BlockKind {
    /// Output channels of a block per channel of its 3×3 conv: 1 (basic) or 4 (bottleneck).
    pub const fn expansion(self) -> usize {
        match self {
            Self::Basic => 1,
            Self::Bottleneck => 4,
        }
    }
}

/// A torchvision-compatible ResNet trunk (`base_width` 64 = torchvision).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrunkConfig {
    /// Basic (ResNet-18/34) or bottleneck (ResNet-50) blocks.
    pub block: BlockKind,
    /// Blocks in layer1..layer4 (`[2, 2, 2, 2]` = ResNet-18, `[3, 4, 6, 3]` = ResNet-34/50).
    pub layers: [usize; 4],
    /// Channels of layer1's 3×3 convs; each later layer doubles it.
    pub base_width: usize,
}

impl TrunkConfig {
    /// Channels of the layer4 feature map.
    pub const fn out_channels(&self) -> usize {
        self.base_width * 8 * self.block.expansion()
    }
    /// The feature map's height and width for an input of `h × w` (stride 32, with
    /// PyTorch's floor rounding at every stride-2 step).
    pub const fn feature_hw(h: usize, w: usize) -> (usize, usize) {
        let mut hw = (h, w);
        let mut i = 0;
        while i < 5 {
            // conv1 (k7 s2 p3), maxpool (k3 s2 p1), layer2..4 (k3 s2 p1): all (x - 1) / 2 + 1.
            hw = (hw.0.div_ceil(2), hw.1.div_ceil(2));
            i += 1;
        }
        hw
    }
}

/// Which mid-level representation an expert predicts (ARCHITECTURE.md's table).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RepresentationKind {
    /// Axis-aligned 2-D box, 4 values.
    Bbox2d,
    /// 3-D box: center, size (m), yaw (rad), 7 values.
    Bbox3d,
    /// Grasp: centroid, approach offset (m), orientation quaternion, 10 values.
    Grasp,
    /// [`KEYPOINTS`] image points.
    Keypoints,
    /// 2-D trajectory trace of [`TRACE_POINTS`] image points.
    Trace2d,
    /// Trace with the end effector's orientation at each point.
    TracePose,
    /// Trace with the depth (m) of each point.
    TraceDepth,
    /// Direction logits (left, right, up, down).
    Language,
}

/// Points of a trajectory trace (the seed: 10 points, one every 10 timesteps).
pub const TRACE_POINTS: usize = 10;
/// Keypoints of the keypoint representation.
pub const KEYPOINTS: usize = 8;

impl RepresentationKind {
    /// Every kind, in the order of ARCHITECTURE.md's table.
    pub const ALL: [Self; 8] = [
        Self::Bbox2d,
        Self::Bbox3d,
        Self::Grasp,
        Self::Keypoints,
        Self::Trace2d,
        Self::TracePose,
        Self::TraceDepth,
        Self::Language,
    ];

    /// Length of the raw head output.
    pub const fn out_dim(self) -> usize {
        match self {
            Self::Bbox2d => 4,
            Self::Bbox3d => 7,
            Self::Grasp => 10,
            Self::Keypoints => 2 * KEYPOINTS,
            Self::Trace2d => 2 * TRACE_POINTS,
            Self::TracePose => 6 * TRACE_POINTS,
            Self::TraceDepth => 3 * TRACE_POINTS,
            Self::Language => 4,
        }
    }

    /// The snake_case name used in configs, weights and reports (`"trace_pose"`).
    pub const fn name(self) -> &'static str {
        match self {
            Self::Bbox2d => "bbox2d",
            Self::Bbox3d => "bbox3d",
            Self::Grasp => "grasp",
            Self::Keypoints => "keypoints",
            Self::Trace2d => "trace2d",
            Self::TracePose => "trace_pose",
            Self::TraceDepth => "trace_depth",
            Self::Language => "language",
        }
    }
}

fn default_mean() -> [f32; 3] {
    [0.485, 0.456, 0.406]
}
fn default_std() -> [f32; 3] {
    [0.229, 0.224, 0.225]
}

/// The cameras and how frames are preprocessed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// In order: cam_high (overhead), cam_low, cam_left_wrist, cam_right_wrist.
    pub count: usize,
    /// Frames of any size are resized to this.
    pub height: usize,
    /// Width the frames are resized to, pixels.
    pub width: usize,
    /// Per-channel (R, G, B) mean subtracted after scaling to [0, 1] (ImageNet by default).
    #[serde(default = "default_mean")]
    pub mean: [f32; 3],
    /// Per-channel (R, G, B) standard deviation divided by after the mean (ImageNet by default).
    #[serde(default = "default_std")]
    pub std: [f32; 3],
    /// Run the camera trunks with int8 weights and activations, calibrated like the
    /// experts on the frames the policy is given at load.
    #[serde(default)]
    pub int8_trunks: bool,
}

/// One mid-level expert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertConfig {
    /// The representation its head predicts.
    pub kind: RepresentationKind,
    /// Index of the camera it looks at.
    pub camera: usize,
    /// Input height the camera frame is resized to, pixels.
    pub height: usize,
    /// Input width the camera frame is resized to, pixels.
    pub width: usize,
    /// Its own trunk (not the camera trunks').
    pub trunk: TrunkConfig,
    /// Run the trunk with int8 weights and activations.
    #[serde(default)]
    pub int8: bool,
}

/// The observation encoder and the denoising decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerConfig {
    /// Token width d.
    pub d_model: usize,
    /// Attention heads; must divide `d_model`.
    pub heads: usize,
    /// Hidden width of every feed-forward block.
    pub ffn: usize,
    /// Pre-LN encoder layers.
    pub encoder_layers: usize,
    /// Pre-LN decoder (denoiser) layers.
    pub decoder_layers: usize,
}

/// How expert embeddings reach the decoder (ARCHITECTURE.md "Expert fusion").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fusion {
    /// The seed's attention-based mid-level gating.
    Moe,
    /// M = [memory; expert tokens].
    Concat,
    /// Expert tokens appended to the encoder input; M = memory.
    Early,
}

/// The action chunk the policy predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionConfig {
    /// Joint values per action (ALOHA: 2 × (6 joints + gripper) = 14).
    pub dim: usize,
    /// Actions per chunk.
    pub chunk: usize,
}

/// The denoising loop: how many DDIM steps, and the scheduler (diffusers' argument names).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffusionConfig {
    /// DDIM steps per action chunk.
    pub inference_steps: usize,
    /// The noise schedule and the step rule.
    pub scheduler: DdimConfig,
}

impl DiffusionConfig {
    /// Timesteps the schedule was trained with (`num_train_timesteps`).
    pub fn train_steps(&self) -> usize {
        self.scheduler.num_train_timesteps
    }
}

/// A whole policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Config name, e.g. `tiny`; calibration and weight files record it.
    pub name: String,
    /// How expert embeddings reach the decoder.
    pub fusion: Fusion,
    /// The cameras and their preprocessing.
    pub cameras: CameraConfig,
    /// The trunk every camera runs.
    pub trunk: TrunkConfig,
    /// The mid-level experts, in embedding order (none: the plain diffusion policy).
    #[serde(default)]
    pub experts: Vec<ExpertConfig>,
    /// Encoder and decoder sizes.
    pub transformer: TransformerConfig,
    /// Action dimension and chunk length.
    pub action: ActionConfig,
    /// The denoising schedule.
    pub diffusion: DiffusionConfig,
}

/// Why a config was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// No built-in model has this name.
    #[error("unknown built-in model {0:?} (built in: tiny, compact, paper, sim)")]
    UnknownModel(String),
    /// The config file cannot be read.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The TOML does not parse or does not have the config's shape.
    #[error("malformed config")]
    Toml(#[from] toml::de::Error),
    /// A value is out of range or inconsistent with another.
    #[error("invalid config: {field}: {reason}")]
    Invalid {
        /// The field, e.g. `transformer.heads`.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
}

/// The model run when none is named: the embedded default of a compact robot computer.
pub const DEFAULT_MODEL: &str = "compact";

const TINY: &str = include_str!("../configs/tiny.toml");
const COMPACT: &str = include_str!("../configs/compact.toml");
const PAPER: &str = include_str!("../configs/paper.toml");
const SIM: &str = include_str!("../configs/sim.toml");

impl ModelConfig {
    /// The same model with every part in f32: no int8 trunks, no int8 experts (the
    /// deployment choice the weights do not depend on).
    pub fn in_f32(mut self) -> Self {
        self.cameras.int8_trunks = false;
        for e in &mut self.experts {
            e.int8 = false;
        }
        self
    }

    /// A built-in config by name, or a TOML file when `name_or_path` is a path.
    pub fn load(name_or_path: &str) -> Result<Self, ConfigError> {
        match name_or_path {
            "tiny" => Self::from_toml_str(TINY),
            "compact" => Self::from_toml_str(COMPACT),
            "paper" => Self::from_toml_str(PAPER),
            "sim" => Self::from_toml_str(SIM),
            other if Path::new(other).exists() => Self::from_path(Path::new(other)),
            other => Err(ConfigError::UnknownModel(other.to_owned())),
        }
    }

    /// Reads and validates a TOML file.
    ///
    /// # Errors
    /// Io when the file cannot be read, Toml when it does not parse, Invalid as
    /// [`ModelConfig::validate`].
    pub fn from_path(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text)
    }

    /// Parses and validates TOML text.
    ///
    /// # Errors
    /// Toml when it does not parse, Invalid as [`ModelConfig::validate`].
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(text)?;
        config.validate()?;
        Ok(config)
    }

    /// Tokens per camera after the trunk.
    pub fn tokens_per_camera(&self) -> usize {
        let (h, w) = TrunkConfig::feature_hw(self.cameras.height, self.cameras.width);
        h * w
    }

    /// Checks the sizes fit together (heads divide d_model, d_model even, positive sizes, every
    /// expert's camera exists, inputs large enough for the trunks…).
    ///
    /// # Errors
    /// Invalid, naming the first bad field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field, reason: String| Err(ConfigError::Invalid { field, reason });
        let t = &self.transformer;
        if t.d_model == 0 || t.heads == 0 || !t.d_model.is_multiple_of(t.heads) {
            return bad(
                "transformer.heads",
                format!(
                    "d_model {} does not split into {} heads",
                    t.d_model, t.heads
                ),
            );
        }
        if !t.d_model.is_multiple_of(2) {
            return bad(
                "transformer.d_model",
                format!(
                    "{} is odd; the sinusoidal embedding needs it even",
                    t.d_model
                ),
            );
        }
        if t.ffn == 0 || t.encoder_layers == 0 || t.decoder_layers == 0 {
            return bad(
                "transformer",
                "ffn and layer counts must be positive".into(),
            );
        }
        if self.cameras.count == 0 {
            return bad("cameras.count", "at least one camera".into());
        }
        check_input("cameras", self.cameras.height, self.cameras.width)?;
        check_trunk("trunk", &self.trunk)?;
        // No experts is allowed: the plain diffusion-policy baseline.
        for e in &self.experts {
            if e.camera >= self.cameras.count {
                return bad(
                    "experts.camera",
                    format!("camera {} of {}", e.camera, self.cameras.count),
                );
            }
            check_input("experts", e.height, e.width)?;
            check_trunk("experts.trunk", &e.trunk)?;
        }
        if self.action.dim == 0 || self.action.chunk == 0 {
            return bad("action", "dim and chunk must be positive".into());
        }
        let d = &self.diffusion;
        if d.inference_steps == 0 || d.inference_steps > d.train_steps() {
            return bad(
                "diffusion.inference_steps",
                format!("{} must be in 1..={}", d.inference_steps, d.train_steps()),
            );
        }
        if let Err(e) = d.scheduler.validate() {
            return bad("diffusion.scheduler", e.to_string());
        }
        if self.cameras.std.iter().any(|s| *s <= 0.0 || !s.is_finite()) {
            return bad("cameras.std", "every std must be positive".into());
        }
        Ok(())
    }
}

fn check_input(field: &'static str, h: usize, w: usize) -> Result<(), ConfigError> {
    if h < 32 || w < 32 {
        return Err(ConfigError::Invalid {
            field,
            reason: format!("{h}×{w} is smaller than the trunk's stride of 32"),
        });
    }
    Ok(())
}

fn check_trunk(field: &'static str, t: &TrunkConfig) -> Result<(), ConfigError> {
    if t.base_width == 0 || t.layers.contains(&0) {
        return Err(ConfigError::Invalid {
            field,
            reason: "base_width and every layer count must be positive".into(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::with_sources;

    #[test]
    fn builtins_load_and_match_the_issue() {
        let tiny = ModelConfig::load("tiny").unwrap();
        assert_eq!(tiny.tokens_per_camera(), 4);
        assert_eq!(tiny.trunk.out_channels(), 32);
        let compact = ModelConfig::load("compact").unwrap();
        assert_eq!(compact.experts.len(), 4);
        assert!(compact.experts.iter().all(|e| e.int8 && e.camera == 0));
        assert_eq!(compact.tokens_per_camera(), 4 * 5);
        let paper = ModelConfig::load("paper").unwrap();
        assert_eq!(paper.trunk.out_channels(), 2048);
        assert_eq!(paper.tokens_per_camera(), 15 * 20);
        assert_eq!(paper.transformer.encoder_layers, 12);
        let sim = ModelConfig::load("sim").unwrap();
        assert_eq!((sim.cameras.height, sim.cameras.width), (96, 128));
        assert_eq!(sim.tokens_per_camera(), 3 * 4);
    }

    #[test]
    fn bad_configs_are_named() {
        let tiny = include_str!("../configs/tiny.toml");
        let err = ModelConfig::from_toml_str(&tiny.replace("heads = 4", "heads = 5")).unwrap_err();
        assert!(
            matches!(
                err,
                ConfigError::Invalid {
                    field: "transformer.heads",
                    ..
                }
            ),
            "{err}"
        );
        let err =
            ModelConfig::from_toml_str(&tiny.replace("camera = 0", "camera = 9")).unwrap_err();
        assert!(
            matches!(
                err,
                ConfigError::Invalid {
                    field: "experts.camera",
                    ..
                }
            ),
            "{err}"
        );
        let err = ModelConfig::from_toml_str("name = [").unwrap_err();
        assert!(matches!(err, ConfigError::Toml(_)));
        let err =
            ModelConfig::from_toml_str(&tiny.replace("kind = \"bbox2d\"", "kind = \"bbox9\""))
                .unwrap_err();
        let text = with_sources(&err);
        assert!(text.contains("bbox9"), "{text}");
        assert!(matches!(
            ModelConfig::load("huge"),
            Err(ConfigError::UnknownModel(_))
        ));
    }
}
