//! What a trained checkpoint says about itself: the trainer (`python/midmoe_train`) writes
//! the model config it trained and what it was trained on into the safetensors metadata.
//!
//! | key | value |
//! |---|---|
//! | `midmoe.config` | the model config's TOML text, as [`ModelConfig::from_toml_str`] reads it |
//! | `midmoe.trained` | JSON: `stage`, `variant`, `policy_trained`, `dataset`, `steps`, … |
//!
//! A checkpoint with a config runs only that config ([`Provenance::check_config`]); one
//! whose `policy_trained` is false (stage 1's export: trained experts in an untrained
//! policy) counts as untrained weights. Files without the keys (the goldens, a converted
//! torchvision trunk) carry no claim either way.

use std::path::Path;

use crate::config::{ConfigError, DEFAULT_MODEL, ModelConfig};
use crate::weights::{WeightError, WeightSet};

/// The metadata key of the embedded model config.
pub const CONFIG_KEY: &str = "midmoe.config";
/// The metadata key of the training record.
pub const TRAINED_KEY: &str = "midmoe.trained";

/// Why a model and its checkpoint cannot be loaded.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The asked-for config cannot be loaded.
    #[error("model")]
    Model(#[source] ConfigError),
    /// The checkpoint cannot be read.
    #[error("weights")]
    Weights(#[source] WeightError),
    /// The config's tensors cannot be listed (for the seeded weights).
    #[error("model {0}: its tensors")]
    Spec(String, #[source] crate::transformer::BuildError),
    /// A checkpoint's claims do not fit (the path, then why).
    #[error("{}", .0.display())]
    Claims(std::path::PathBuf, #[source] Box<CheckpointError>),
    /// The embedded config does not parse or is invalid.
    #[error("its embedded model config (`{CONFIG_KEY}`)")]
    Config(#[source] ConfigError),
    /// The training record is not JSON.
    #[error("its training record (`{TRAINED_KEY}`) is not JSON: {0}")]
    Trained(String),
    /// It was trained for another config than the one asked for.
    #[error(
        "it was trained for model {trained:?}, which differs from {asked:?} in {field}; leave \
         --model out to run the config it carries"
    )]
    ConfigMismatch {
        /// The embedded config's name.
        trained: String,
        /// The asked-for config's name.
        asked: String,
        /// The first top-level section that differs.
        field: &'static str,
    },
}

/// A model config with its weights and what they claim.
#[derive(Debug)]
pub struct Loaded {
    /// The config to run: `--model`, else the checkpoint's own, else [`DEFAULT_MODEL`].
    pub config: ModelConfig,
    /// The checkpoint's tensors, or the deterministic seeded weights.
    pub weights: WeightSet,
    /// What the checkpoint says about itself (nothing for seeded weights).
    pub provenance: Provenance,
}

/// Loads `weights` (a checkpoint; `None`: the deterministic seeded weights) for `model` (a
/// built-in name or a TOML path; `None`: the checkpoint's embedded config, else
/// [`DEFAULT_MODEL`]), refusing a checkpoint trained for another model.
///
/// # Errors
/// Model, Weights or Spec when a part cannot be loaded; Claims when the checkpoint's
/// metadata is bad or names another model.
pub fn load(model: Option<&str>, weights: Option<&Path>) -> Result<Loaded, CheckpointError> {
    let Some(path) = weights else {
        let config =
            ModelConfig::load(model.unwrap_or(DEFAULT_MODEL)).map_err(CheckpointError::Model)?;
        let spec = crate::policy::policy_spec(&config)
            .map_err(|e| CheckpointError::Spec(config.name.clone(), e))?;
        return Ok(Loaded {
            weights: WeightSet::deterministic(&spec),
            config,
            provenance: Provenance::default(),
        });
    };
    let ws = WeightSet::load(path).map_err(CheckpointError::Weights)?;
    let claims = |e| CheckpointError::Claims(path.to_owned(), Box::new(e));
    let provenance = Provenance::of(&ws).map_err(claims)?;
    let config = match (model, &provenance.config) {
        (Some(m), _) => {
            let config = ModelConfig::load(m).map_err(CheckpointError::Model)?;
            provenance.check_config(&config).map_err(claims)?;
            config
        }
        (None, Some(embedded)) => embedded.clone(),
        (None, None) => ModelConfig::load(DEFAULT_MODEL).map_err(CheckpointError::Model)?,
    };
    Ok(Loaded {
        config,
        weights: ws,
        provenance,
    })
}

/// A checkpoint's claims about itself.
#[derive(Debug, Clone, Default)]
pub struct Provenance {
    /// The config it was trained for.
    pub config: Option<ModelConfig>,
    /// The training record, as written.
    pub trained: Option<serde_json::Value>,
}

impl Provenance {
    /// Reads the two keys of `ws`'s metadata.
    ///
    /// # Errors
    /// Config when the embedded config is bad, Trained when the record is not JSON.
    pub fn of(ws: &WeightSet) -> Result<Self, CheckpointError> {
        let config = ws
            .metadata(CONFIG_KEY)
            .map(ModelConfig::from_toml_str)
            .transpose()
            .map_err(CheckpointError::Config)?;
        let trained = ws
            .metadata(TRAINED_KEY)
            .map(serde_json::from_str::<serde_json::Value>)
            .transpose()
            .map_err(|e| CheckpointError::Trained(e.to_string()))?;
        Ok(Self { config, trained })
    }

    /// False only when the record says the policy itself was not trained.
    pub fn policy_trained(&self) -> bool {
        self.trained
            .as_ref()
            .and_then(|t| t.get("policy_trained"))
            .and_then(serde_json::Value::as_bool)
            .unwrap_or(true)
    }

    /// One line for the user: variant, stage, steps and the dataset's tasks and size.
    pub fn summary(&self) -> Option<String> {
        let t = self.trained.as_ref()?;
        let s = |k: &str| t.get(k).map(|v| v.to_string().trim_matches('"').to_owned());
        let ds = t.get("dataset");
        let tasks = ds
            .and_then(|d| d.get("tasks"))
            .map(|v| v.to_string())
            .unwrap_or_default();
        let episodes = ds
            .and_then(|d| d.get("train_episodes"))
            .and_then(|v| v.as_array())
            .map_or(0, Vec::len);
        Some(format!(
            "trained: stage {}, {}, {} steps, on {episodes} episodes of {tasks}",
            s("stage").unwrap_or_default(),
            s("variant").unwrap_or_default(),
            s("steps").unwrap_or_default(),
        ))
    }

    /// Refuses `asked` when the checkpoint carries another model. What is chosen at
    /// deployment may differ: the name, the int8 flags and the number of DDIM steps.
    ///
    /// # Errors
    /// ConfigMismatch naming the first differing section.
    pub fn check_config(&self, asked: &ModelConfig) -> Result<(), CheckpointError> {
        let Some(trained) = &self.config else {
            return Ok(());
        };
        let (trained, asked) = (&as_trained(trained), &as_trained(asked));
        let field = if trained.cameras != asked.cameras {
            "cameras"
        } else if trained.trunk != asked.trunk {
            "trunk"
        } else if trained.experts != asked.experts {
            "experts"
        } else if trained.fusion != asked.fusion {
            "fusion"
        } else if trained.transformer != asked.transformer {
            "transformer"
        } else if trained.action != asked.action {
            "action"
        } else if trained.diffusion.scheduler != asked.diffusion.scheduler {
            "diffusion"
        } else {
            // Only the name may differ: the same model.
            return Ok(());
        };
        Err(CheckpointError::ConfigMismatch {
            trained: trained.name.clone(),
            asked: asked.name.clone(),
            field,
        })
    }
}

/// `cfg` without its deployment choices (int8 flags), for comparison.
fn as_trained(cfg: &ModelConfig) -> ModelConfig {
    cfg.clone().in_f32()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_checkpoint_runs_only_the_config_it_carries() {
        let tiny = ModelConfig::load("tiny").unwrap();
        let p = Provenance {
            config: Some(tiny.clone()),
            trained: Some(serde_json::json!({"policy_trained": false})),
        };
        p.check_config(&tiny).unwrap();
        let mut deployed = tiny.clone();
        deployed.experts[0].int8 = true;
        deployed.diffusion.inference_steps = 2;
        p.check_config(&deployed).unwrap();
        let mut other = tiny.clone();
        other.action.chunk += 1;
        let err = p.check_config(&other).unwrap_err();
        assert!(
            matches!(
                err,
                CheckpointError::ConfigMismatch {
                    field: "action",
                    ..
                }
            ),
            "{err}"
        );
        assert!(!p.policy_trained());
        assert!(Provenance::default().policy_trained());
        Provenance::default().check_config(&other).unwrap();
    }
}
