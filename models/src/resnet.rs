//! A torchvision-compatible ResNet trunk (ARCHITECTURE.md "ResNet trunk") built into a
//! [`PlanBuilder`]: conv1 7×7/2 → (bn1 folded) ReLU → maxpool 3×3/2 → layer1..4.
//!
//! Every BatchNorm is folded into the conv before it at build time (eps 1e-5, in f64:
//! `w' = w·γ/√(σ²+ε)`, `b' = β − μ·γ/√(σ²+ε)`), so a block is two (basic) or three
//! (bottleneck) `Op::Conv2d`s whose last one fuses the residual add and the ReLU; the
//! downsample conv (1×1, stride) runs first and feeds that residual. Names are torchvision's
//! (`conv1.weight`, `layer2.0.downsample.1.running_var`, …) behind an optional prefix
//! (`experts.0.trunk.`, `cameras.1.trunk.`, or `""` for a torchvision checkpoint).

use kernels::cpu::Activation;
use kernels::cpu::conv::Conv2dShape;

use crate::config::{BlockKind, TrunkConfig};
use crate::plan::{Op, PlanBuilder, PlanError, TensorId};
use crate::weights::{TensorSpec, WeightError, WeightSet};

/// BatchNorm's epsilon (PyTorch's default, which torchvision uses).
pub const BN_EPS: f64 = 1e-5;

/// Why a model could not be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// A weight could not be loaded.
    #[error(transparent)]
    Weights(#[from] WeightError),
    /// The plan could not be built.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// The model description is invalid; holds why.
    #[error("invalid model: {0}")]
    Invalid(String),
}

/// The trunk's output: the layer4 feature map `[channels, h, w]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrunkOutput {
    /// The feature map tensor, `[channels, h, w]`.
    pub feature: TensorId,
    /// Channels (8·base_width, or 32·base_width for bottleneck blocks).
    pub channels: usize,
    /// Height, input height / 32 rounded up.
    pub h: usize,
    /// Width, input width / 32 rounded up.
    pub w: usize,
}

/// One conv (+ its BatchNorm) of the trunk, by torchvision name.
struct ConvBn {
    conv: String,
    bn: String,
    in_c: usize,
    out_c: usize,
    k: usize,
}

/// Block `b` of layer `l` (1-based): (in_c, planes, stride, has_downsample).
fn blocks(cfg: &TrunkConfig) -> Vec<(usize, usize, usize, usize, usize, bool)> {
    let exp = cfg.block.expansion();
    let mut inplanes = cfg.base_width;
    let mut out = Vec::new();
    for (li, &n) in cfg.layers.iter().enumerate() {
        let planes = cfg.base_width << li;
        let stride = if li == 0 { 1 } else { 2 };
        for b in 0..n {
            let s = if b == 0 { stride } else { 1 };
            let ds = b == 0 && (s != 1 || inplanes != planes * exp);
            out.push((li + 1, b, inplanes, planes, s, ds));
            inplanes = planes * exp;
        }
    }
    out
}

/// The convs of one block, in execution order of the main path, then the downsample.
fn block_convs(
    kind: BlockKind,
    p: &str,
    in_c: usize,
    planes: usize,
    ds: bool,
) -> (Vec<ConvBn>, Option<ConvBn>) {
    let cb = |conv: String, bn: String, in_c, out_c, k| ConvBn {
        conv,
        bn,
        in_c,
        out_c,
        k,
    };
    let main = match kind {
        BlockKind::Basic => vec![
            cb(format!("{p}conv1"), format!("{p}bn1"), in_c, planes, 3),
            cb(format!("{p}conv2"), format!("{p}bn2"), planes, planes, 3),
        ],
        BlockKind::Bottleneck => vec![
            cb(format!("{p}conv1"), format!("{p}bn1"), in_c, planes, 1),
            cb(format!("{p}conv2"), format!("{p}bn2"), planes, planes, 3),
            cb(
                format!("{p}conv3"),
                format!("{p}bn3"),
                planes,
                planes * 4,
                1,
            ),
        ],
    };
    let out_c = planes * kind.expansion();
    let down = ds.then(|| {
        cb(
            format!("{p}downsample.0"),
            format!("{p}downsample.1"),
            in_c,
            out_c,
            1,
        )
    });
    (main, down)
}

fn all_convs(cfg: &TrunkConfig, prefix: &str) -> Vec<ConvBn> {
    let mut v = vec![ConvBn {
        conv: format!("{prefix}conv1"),
        bn: format!("{prefix}bn1"),
        in_c: 3,
        out_c: cfg.base_width,
        k: 7,
    }];
    for (l, b, in_c, planes, _, ds) in blocks(cfg) {
        let (main, down) = block_convs(
            cfg.block,
            &format!("{prefix}layer{l}.{b}."),
            in_c,
            planes,
            ds,
        );
        v.extend(main);
        v.extend(down);
    }
    v
}

/// Every state-dict entry of the trunk (torchvision order is not kept; names and shapes
/// are), BatchNorm statistics and `num_batches_tracked` included.
pub fn trunk_spec(cfg: &TrunkConfig, prefix: &str) -> Vec<TensorSpec> {
    let mut spec = Vec::new();
    for c in all_convs(cfg, prefix) {
        spec.push(TensorSpec::new(
            format!("{}.weight", c.conv),
            &[c.out_c, c.in_c, c.k, c.k],
        ));
        for stat in ["weight", "bias", "running_mean", "running_var"] {
            spec.push(TensorSpec::new(format!("{}.{stat}", c.bn), &[c.out_c]));
        }
        spec.push(TensorSpec::new(
            format!("{}.num_batches_tracked", c.bn),
            &[],
        ));
    }
    spec
}

/// Folds BatchNorm `bn` into conv `conv`: (weights `[out_c, in_c, k, k]`, bias `[out_c]`).
fn folded(ws: &WeightSet, c: &ConvBn) -> Result<(Vec<f32>, Vec<f32>), WeightError> {
    let w = ws.take(&format!("{}.weight", c.conv), &[c.out_c, c.in_c, c.k, c.k])?;
    let stat = |s: &str| ws.take(&format!("{}.{s}", c.bn), &[c.out_c]);
    let (gamma, beta, mean, var) = (
        stat("weight")?,
        stat("bias")?,
        stat("running_mean")?,
        stat("running_var")?,
    );
    let per_out = c.in_c * c.k * c.k;
    let mut wf = Vec::with_capacity(w.len());
    let mut bf = Vec::with_capacity(c.out_c);
    for o in 0..c.out_c {
        let var = f64::from(var[o]);
        if var + BN_EPS <= 0.0 {
            return Err(WeightError::NonFinite {
                name: format!("{}.running_var", c.bn),
                index: o,
                value: var as f32,
            });
        }
        let scale = f64::from(gamma[o]) / (var + BN_EPS).sqrt();
        wf.extend(
            w[o * per_out..(o + 1) * per_out]
                .iter()
                .map(|&v| (f64::from(v) * scale) as f32),
        );
        bf.push((f64::from(beta[o]) - f64::from(mean[o]) * scale) as f32);
    }
    Ok((wf, bf))
}

/// Adds `conv (+ folded bn)` reading `x [in_c, h, w]`; returns the output and its h, w.
#[allow(clippy::too_many_arguments)]
fn conv_bn(
    b: &mut PlanBuilder,
    ws: &WeightSet,
    c: &ConvBn,
    x: TensorId,
    (h, w): (usize, usize),
    stride: usize,
    residual: Option<TensorId>,
    act: Activation,
) -> Result<(TensorId, (usize, usize)), BuildError> {
    let (wf, bf) = folded(ws, c)?;
    let shape = Conv2dShape {
        in_c: c.in_c,
        in_h: h,
        in_w: w,
        out_c: c.out_c,
        kh: c.k,
        kw: c.k,
        stride,
        pad: c.k / 2,
    };
    let (oh, ow) = (shape.out_h(), shape.out_w());
    if oh == 0 || ow == 0 {
        return Err(BuildError::Invalid(format!(
            "{}: a {h}×{w} input is too small for its {}×{} window",
            c.conv, c.k, c.k
        )));
    }
    let wt = b.weight(
        &format!("{}.weight(folded)", c.conv),
        &[c.out_c, c.in_c, c.k, c.k],
        &wf,
    )?;
    let bt = b.weight(&format!("{}.bias(folded)", c.bn), &[c.out_c], &bf)?;
    let y = b.tensor(&c.conv, &[c.out_c, oh, ow]);
    b.push(Op::Conv2d {
        x,
        w: wt,
        b: Some(bt),
        residual,
        y,
        shape,
        act,
    })?;
    Ok((y, (oh, ow)))
}

/// Builds the trunk on `input` (`[3, h, w]`, preprocessed) with weights `prefix*`.
pub fn build_trunk(
    b: &mut PlanBuilder,
    cfg: &TrunkConfig,
    ws: &WeightSet,
    prefix: &str,
    input: TensorId,
    h: usize,
    w: usize,
) -> Result<TrunkOutput, BuildError> {
    if cfg.base_width == 0 || cfg.layers.contains(&0) {
        return Err(BuildError::Invalid(format!(
            "trunk {prefix}: base_width and every layer's block count must be ≥ 1"
        )));
    }
    let stem = ConvBn {
        conv: format!("{prefix}conv1"),
        bn: format!("{prefix}bn1"),
        in_c: 3,
        out_c: cfg.base_width,
        k: 7,
    };
    let (x, (h, w)) = conv_bn(b, ws, &stem, input, (h, w), 2, None, Activation::Relu)?;
    // Max-pool 3×3/2 pad 1 (needs at least 2 rows/cols with pad 1).
    let (ph, pw) = ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1);
    let pooled = b.tensor(&format!("{prefix}maxpool"), &[cfg.base_width, ph, pw]);
    b.push(Op::MaxPool2d {
        x,
        y: pooled,
        c: cfg.base_width,
        h,
        w,
        k: 3,
        stride: 2,
        pad: 1,
    })?;
    let (mut x, mut hw) = (pooled, (ph, pw));
    let mut channels = cfg.base_width;
    for (l, bi, in_c, planes, stride, ds) in blocks(cfg) {
        let p = format!("{prefix}layer{l}.{bi}.");
        let (main, down) = block_convs(cfg.block, &p, in_c, planes, ds);
        let identity = match &down {
            Some(d) => conv_bn(b, ws, d, x, hw, stride, None, Activation::None)?.0,
            None => x,
        };
        let mut y = x;
        let mut yhw = hw;
        let last = main.len() - 1;
        for (i, c) in main.iter().enumerate() {
            // torchvision v1.5: the stride sits on the 3×3 conv (conv1 basic, conv2 bottleneck).
            let s = if c.k == 3 && (i == 0 || cfg.block == BlockKind::Bottleneck) {
                stride
            } else {
                1
            };
            let residual = (i == last).then_some(identity);
            (y, yhw) = conv_bn(b, ws, c, y, yhw, s, residual, Activation::Relu)?;
        }
        (x, hw) = (y, yhw);
        channels = planes * cfg.block.expansion();
    }
    Ok(TrunkOutput {
        feature: x,
        channels,
        h: hw.0,
        w: hw.1,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resnet18_spec_has_torchvisions_names() {
        let cfg = TrunkConfig {
            block: BlockKind::Basic,
            layers: [2, 2, 2, 2],
            base_width: 64,
        };
        let spec = trunk_spec(&cfg, "");
        // torchvision resnet18 has 122 entries; 120 without fc.weight / fc.bias.
        assert_eq!(spec.len(), 120);
        let find = |n: &str| spec.iter().find(|t| t.name == n).map(|t| t.shape.clone());
        assert_eq!(
            find("layer2.0.downsample.0.weight"),
            Some(vec![128, 64, 1, 1])
        );
        assert_eq!(find("layer4.1.conv2.weight"), Some(vec![512, 512, 3, 3]));
        assert_eq!(find("layer1.0.downsample.0.weight"), None);
        let r50 = TrunkConfig {
            block: BlockKind::Bottleneck,
            layers: [3, 4, 6, 3],
            base_width: 64,
        };
        let spec = trunk_spec(&r50, "");
        let find = |n: &str| spec.iter().find(|t| t.name == n).map(|t| t.shape.clone());
        assert_eq!(
            find("layer1.0.downsample.0.weight"),
            Some(vec![256, 64, 1, 1])
        );
        assert_eq!(find("layer3.5.conv3.weight"), Some(vec![1024, 256, 1, 1]));
        // torchvision resnet50: 320 state-dict entries, 318 without fc.
        assert_eq!(spec.len(), 318);
    }
}
