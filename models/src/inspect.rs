//! What `midmoe inspect` reports of a model: parameters per module and, per plan, the FLOPs,
//! arena bytes and weight bytes of one inference.

use std::collections::BTreeMap;

use crate::config::ModelConfig;
use crate::modules::{ModulePlanError, module_plan};
use crate::weights::{TensorSpec, WeightSet};

/// Parameters per module of a weight spec: `cameras.{i}.trunk`, `experts.{j}`,
/// `embeddings` (every `*_embed`) and otherwise the tensor name's first part.
pub fn parameters_per_module(spec: &[TensorSpec]) -> BTreeMap<String, usize> {
    let mut params: BTreeMap<String, usize> = BTreeMap::new();
    for t in spec {
        let n: usize = t.shape.iter().product();
        let parts: Vec<&str> = t.name.split('.').collect();
        let module = match parts.as_slice() {
            ["cameras", i, "trunk", ..] => format!("cameras.{i}.trunk"),
            ["experts", j, ..] => format!("experts.{j}"),
            [first, ..] if first.ends_with("_embed") => "embeddings".to_owned(),
            [first, ..] => (*first).to_owned(),
            [] => continue,
        };
        *params.entry(module).or_default() += n;
    }
    params
}

/// One plan's cost in an inference.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanCost {
    /// The module's name (`expert{j}`, `observation`, `denoise_step`).
    pub name: String,
    /// Runs per inference (the DDIM steps for `denoise_step`).
    pub runs: usize,
    /// FLOPs of one run (2 per multiply-accumulate).
    pub flops: f64,
    /// Bytes of the plan's activation arena.
    pub arena_bytes: usize,
    /// Bytes of the plan's weights.
    pub weight_bytes: usize,
}

/// The cost of every plan of one inference, in order: each expert, the observation, the
/// denoise step (run once per DDIM step).
pub fn plan_costs(cfg: &ModelConfig, ws: &WeightSet) -> Result<Vec<PlanCost>, ModulePlanError> {
    let mut rows: Vec<(String, usize)> = (0..cfg.experts.len())
        .map(|j| (format!("expert{j}"), 1))
        .collect();
    rows.push(("observation".to_owned(), 1));
    rows.push(("denoise_step".to_owned(), cfg.diffusion.inference_steps));
    rows.into_iter()
        .map(|(name, runs)| {
            let plan = module_plan(cfg, ws, &name)?;
            Ok(PlanCost {
                flops: 2.0 * plan.macs() as f64,
                arena_bytes: plan.arena_bytes(),
                weight_bytes: plan.weight_bytes(),
                name,
                runs,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::policy_spec;

    /// The PyTorch reference's state dict of the tiny model holds 186 414 values (56 of them the normalisation statistics).
    #[test]
    fn the_tiny_models_parameters_and_plans() {
        let cfg = ModelConfig::load("tiny").unwrap();
        let spec = policy_spec(&cfg).unwrap();
        let params = parameters_per_module(&spec);
        assert_eq!(params.values().sum::<usize>(), 186_414);
        assert!(params.contains_key("experts.0"), "{params:?}");
        let ws = WeightSet::deterministic(&spec);
        let costs = plan_costs(&cfg, &ws).unwrap();
        let names: Vec<&str> = costs.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["expert0", "expert1", "observation", "denoise_step"]);
        assert_eq!(costs[3].runs, cfg.diffusion.inference_steps);
        assert!(costs.iter().all(|c| c.flops > 0.0 && c.arena_bytes > 0));
    }
}
