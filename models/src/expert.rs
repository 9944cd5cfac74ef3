//! A mid-level expert (ARCHITECTURE.md "Expert j"): a ResNet trunk on one camera, global
//! average pooling, a representation head and the embedding the policy consumes.
//!
//! Names: `{prefix}trunk.*`, `{prefix}head.{weight,bias}`, `{prefix}embed.{weight,bias}`,
//! with `prefix` = `experts.{j}.` inside a policy or `""` for a standalone checkpoint,
//! whose trunk may also be stored without `trunk.` (torchvision names as they are).

use std::sync::Arc;

use kernels::cpu::Activation;

use crate::config::ExpertConfig;
use crate::plan::{Op, Plan, PlanBuilder, TensorId};
use crate::resnet::{self, BuildError, TrunkOutput};
use crate::weights::{TensorSpec, WeightSet};

/// Tensors of one expert inside a plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExpertTensors {
    /// The trunk's layer4 feature map.
    pub trunk: TrunkOutput,
    /// `[C]`: the global average pool of the feature map.
    pub pooled: TensorId,
    /// `[out_dim(kind)]`: the raw representation (decode with
    /// [`crate::representation::Representation::decode`]).
    pub head: TensorId,
    /// `[d_model]`: the expert embedding Rⱼ.
    pub embed: TensorId,
}

/// The prefix of the trunk's names in `ws`: `{prefix}trunk.`, or `{prefix}` when the file
/// holds the trunk under bare torchvision names.
pub fn trunk_prefix(ws: &WeightSet, prefix: &str) -> String {
    let nested = format!("{prefix}trunk.");
    if !ws.contains(&format!("{nested}conv1.weight"))
        && ws.contains(&format!("{prefix}conv1.weight"))
    {
        prefix.to_owned()
    } else {
        nested
    }
}

/// Every tensor of the expert (trunk names under `{prefix}trunk.`).
pub fn expert_spec(cfg: &ExpertConfig, d_model: usize, prefix: &str) -> Vec<TensorSpec> {
    expert_spec_with_trunk(cfg, d_model, prefix, &format!("{prefix}trunk."))
}

fn expert_spec_with_trunk(
    cfg: &ExpertConfig,
    d_model: usize,
    prefix: &str,
    trunk_prefix: &str,
) -> Vec<TensorSpec> {
    let c = cfg.trunk.out_channels();
    let out = cfg.kind.out_dim();
    let mut spec = resnet::trunk_spec(&cfg.trunk, trunk_prefix);
    spec.push(TensorSpec::new(format!("{prefix}head.weight"), &[out, c]));
    spec.push(TensorSpec::new(format!("{prefix}head.bias"), &[out]));
    spec.push(TensorSpec::new(
        format!("{prefix}embed.weight"),
        &[d_model, c],
    ));
    spec.push(TensorSpec::new(format!("{prefix}embed.bias"), &[d_model]));
    spec
}

fn linear(
    b: &mut PlanBuilder,
    ws: &WeightSet,
    name: &str,
    x: TensorId,
    inp: usize,
    out: usize,
) -> Result<TensorId, BuildError> {
    let w = ws.take(&format!("{name}.weight"), &[out, inp])?;
    let w = b.weight(&format!("{name}.weight"), &[out, inp], w)?;
    let bias = ws.take(&format!("{name}.bias"), &[out])?;
    let bias = b.weight(&format!("{name}.bias"), &[out], bias)?;
    let y = b.tensor(name, &[out]);
    b.push(Op::Linear {
        x,
        w,
        b: Some(bias),
        y,
        rows: 1,
        inp,
        out,
        act: Activation::None,
    })?;
    Ok(y)
}

/// Adds the expert on `input` (`[3, cfg.height, cfg.width]`, preprocessed).
pub fn build_expert(
    b: &mut PlanBuilder,
    cfg: &ExpertConfig,
    d_model: usize,
    ws: &WeightSet,
    prefix: &str,
    input: TensorId,
) -> Result<ExpertTensors, BuildError> {
    let tp = trunk_prefix(ws, prefix);
    let trunk = resnet::build_trunk(b, &cfg.trunk, ws, &tp, input, cfg.height, cfg.width)?;
    let c = trunk.channels;
    let pooled = b.tensor(&format!("{prefix}pooled"), &[c]);
    b.push(Op::GlobalAvgPool {
        x: trunk.feature,
        y: pooled,
        c,
        hw: trunk.h * trunk.w,
    })?;
    let head = linear(
        b,
        ws,
        &format!("{prefix}head"),
        pooled,
        c,
        cfg.kind.out_dim(),
    )?;
    let embed = linear(b, ws, &format!("{prefix}embed"), pooled, c, d_model)?;
    Ok(ExpertTensors {
        trunk,
        pooled,
        head,
        embed,
    })
}

/// A standalone expert plan: input `image` `[3, height, width]` (preprocessed), outputs
/// `feature`, `pooled`, `head`, `embed`. The tensors named `prefix*` are checked first
/// (every missing and extra one listed) and must all be used.
pub fn expert_plan(
    cfg: &ExpertConfig,
    d_model: usize,
    ws: &WeightSet,
    prefix: &str,
) -> Result<Arc<Plan>, BuildError> {
    let spec = expert_spec_with_trunk(cfg, d_model, prefix, &trunk_prefix(ws, prefix));
    ws.check_under(&spec, prefix)?;
    let mut b = PlanBuilder::new();
    let input = b.input("image", &[3, cfg.height, cfg.width]);
    let t = build_expert(&mut b, cfg, d_model, ws, prefix, input)?;
    ws.finish_under(prefix)?;
    b.output("feature", t.trunk.feature);
    b.output("pooled", t.pooled);
    b.output("head", t.head);
    b.output("embed", t.embed);
    Ok(Arc::new(b.finish()))
}
