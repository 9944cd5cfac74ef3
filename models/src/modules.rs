//! A model's modules by name, as `midmoe inspect`, `forward` and `bench` address them:
//! `expert{j}`, `observation` (trunks → encoder → fusion → K/V) and `denoise_step`; and an
//! expert's input from a camera frame.

use std::sync::Arc;

use kernels::cpu::image::{ResizeShape, resize_normalize};

use crate::config::{ExpertConfig, ModelConfig};
use crate::expert::expert_plan;
use crate::frame::Frame;
use crate::plan::Plan;
use crate::policy::plans::{self, Cameras, Dims};
use crate::weights::WeightSet;

/// Why a named module has no plan.
#[derive(Debug, thiserror::Error)]
pub enum ModulePlanError {
    /// `expert{j}` past the model's experts.
    #[error("{module}: the model has {experts} experts")]
    NoSuchExpert {
        /// The name asked for.
        module: String,
        /// The experts the model has.
        experts: usize,
    },
    /// Not a module's name.
    #[error("unknown module {0:?} (expert0.., observation, denoise_step, policy)")]
    Unknown(String),
    /// An expert's plan could not be built from the weights.
    #[error("building {module}")]
    Expert {
        /// The module.
        module: String,
        /// Why.
        #[source]
        source: crate::resnet::BuildError,
    },
    /// The observation or denoise-step plan could not be built from the weights.
    #[error("building {module}")]
    Transformer {
        /// The module.
        module: String,
        /// Why.
        #[source]
        source: crate::transformer::BuildError,
    },
}

/// A named module's plan: `expert{j}` (input `image`), `observation` (trunks → encoder →
/// fusion → K/V) or `denoise_step` (one step on the cached K/V).
pub fn module_plan(
    cfg: &ModelConfig,
    ws: &WeightSet,
    module: &str,
) -> Result<Arc<Plan>, ModulePlanError> {
    let dims = Dims::of(cfg);
    if let Some(j) = module
        .strip_prefix("expert")
        .and_then(|j| j.parse::<usize>().ok())
    {
        let e = cfg
            .experts
            .get(j)
            .ok_or_else(|| ModulePlanError::NoSuchExpert {
                module: module.to_owned(),
                experts: cfg.experts.len(),
            })?;
        return expert_plan(e, cfg.transformer.d_model, ws, &format!("experts.{j}.")).map_err(
            |source| ModulePlanError::Expert {
                module: module.to_owned(),
                source,
            },
        );
    }
    let transformer = |source| ModulePlanError::Transformer {
        module: module.to_owned(),
        source,
    };
    match module {
        "observation" => plans::observation(&dims, ws, Cameras::Trunks { cfg, ws })
            .map(Arc::new)
            .map_err(transformer),
        "denoise_step" => plans::denoise(&dims, ws, true)
            .map(Arc::new)
            .map_err(transformer),
        other => Err(ModulePlanError::Unknown(other.to_owned())),
    }
}

/// An expert's input `image` `[3, height, width]` from its camera's frame (one per camera):
/// resized and normalised as the policy does it.
pub fn expert_image(cfg: &ModelConfig, expert: &ExpertConfig, frames: &[Frame<'_>]) -> Vec<f32> {
    let frame = &frames[expert.camera];
    let mut image = vec![0f32; 3 * expert.height * expert.width];
    let shape = ResizeShape {
        src_h: frame.height,
        src_w: frame.width,
        dst_h: expert.height,
        dst_w: expert.width,
    };
    resize_normalize(
        &shape,
        frame.data,
        cfg.cameras.mean,
        cfg.cameras.std,
        &mut image,
    );
    image
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::policy_spec;

    #[test]
    fn modules_are_found_by_name_and_others_refused() {
        let cfg = ModelConfig::load("tiny").unwrap();
        let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
        for m in ["expert0", "observation", "denoise_step"] {
            assert!(!module_plan(&cfg, &ws, m).unwrap().ops.is_empty(), "{m}");
        }
        let e = module_plan(&cfg, &ws, "expert7").unwrap_err();
        assert!(e.to_string().contains("2 experts"), "{e}");
        assert!(matches!(
            module_plan(&cfg, &ws, "nope"),
            Err(ModulePlanError::Unknown(_))
        ));
    }
}
