//! Transformer building blocks appended to a [`PlanBuilder`]: linear, LayerNorm, multi-head
//! attention (with or without precomputed K/V), the FFN, the pre-LN encoder and decoder
//! layers — parameter names exactly as `models/ARCHITECTURE.md` (the PyTorch state dict).
//!
//! Weights come from a [`WeightSource`] by name and shape; each block copies the tensors
//! it uses into the plan being built (so every weight lives in exactly one plan).

use std::borrow::Cow;
use std::cell::RefCell;

use kernels::cpu::Activation;

use crate::plan::{Op, PlanBuilder, PlanError, TensorId};
use crate::weights::{TensorSpec, WeightSet};

/// LayerNorm epsilon of every norm in the policy.
pub const LN_EPS: f32 = 1e-5;

/// Where the weights of a plan come from: a loaded checkpoint or a deterministic init.
pub trait WeightSource {
    /// The f32 values of tensor `name`, which must have `shape` (row-major).
    fn get(&self, name: &str, shape: &[usize]) -> Result<Cow<'_, [f32]>, WeightError>;
}

/// A weight a [`WeightSource`] could not give.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("weight {name}: {reason}")]
pub struct WeightError {
    /// The weight's name.
    pub name: String,
    /// Why it could not be given.
    pub reason: String,
}

/// Why a plan could not be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// A weight could not be given.
    #[error(transparent)]
    Weight(#[from] WeightError),
    /// The plan could not be built.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// A trunk or expert (the ResNet builders' error, weights included).
    #[error(transparent)]
    Model(#[from] crate::resnet::BuildError),
}

/// A loaded checkpoint (or deterministic set): names and shapes are validated by `take`.
impl WeightSource for WeightSet {
    fn get(&self, name: &str, shape: &[usize]) -> Result<Cow<'_, [f32]>, WeightError> {
        self.take(name, shape)
            .map(Cow::Borrowed)
            .map_err(|e| WeightError {
                name: name.to_owned(),
                reason: e.to_string(),
            })
    }
}

/// Records the name and shape of every weight asked for (and answers zeros): the spec of
/// the tensors a set of plans needs, e.g. for [`WeightSet::deterministic`].
#[derive(Debug, Default)]
pub struct Recorder(RefCell<Vec<TensorSpec>>);

impl Recorder {
    /// Every weight asked for so far, in order, with its shape.
    pub fn into_spec(self) -> Vec<TensorSpec> {
        self.0.into_inner()
    }
}

impl WeightSource for Recorder {
    fn get(&self, name: &str, shape: &[usize]) -> Result<Cow<'_, [f32]>, WeightError> {
        self.0.borrow_mut().push(TensorSpec::new(name, shape));
        Ok(Cow::Owned(vec![0.0; shape.iter().product()]))
    }
}

/// A source of zeros of any requested shape: plans for MAC counts and arena sizes. The
/// normalisation scales are ones (the identity), so a head built on it runs.
#[derive(Debug, Clone, Copy, Default)]
pub struct ZeroWeights;

impl WeightSource for ZeroWeights {
    fn get(&self, name: &str, shape: &[usize]) -> Result<Cow<'_, [f32]>, WeightError> {
        let is_scale = name.starts_with("normalization.") && name.ends_with(".scale");
        let v = if is_scale { 1.0 } else { 0.0 };
        Ok(Cow::Owned(vec![v; shape.iter().product()]))
    }
}

/// A plan under construction plus the weights it draws from.
pub struct Net<'w> {
    /// The plan so far; finish it with [`PlanBuilder::finish`] (or add inputs and outputs to it).
    pub b: PlanBuilder,
    w: &'w dyn WeightSource,
}

impl<'w> Net<'w> {
    /// An empty plan whose weights come from `w`.
    pub fn new(w: &'w dyn WeightSource) -> Self {
        Self {
            b: PlanBuilder::new(),
            w,
        }
    }

    /// Weight `name` of `shape`, copied into the plan.
    pub fn weight(&mut self, name: &str, shape: &[usize]) -> Result<TensorId, BuildError> {
        let data = self.w.get(name, shape)?;
        Ok(self.b.weight(name, shape, &data)?)
    }

    /// A weight computed on the host at build time (e.g. two embeddings summed).
    pub fn derived(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[f32],
    ) -> Result<TensorId, BuildError> {
        Ok(self.b.weight(name, shape, data)?)
    }

    /// The raw values of weight `name` (for host-side folding).
    pub fn values(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, BuildError> {
        Ok(self.w.get(name, shape)?.into_owned())
    }

    fn op(
        &mut self,
        name: &str,
        shape: &[usize],
        make: impl FnOnce(TensorId) -> Op,
    ) -> Result<TensorId, BuildError> {
        let y = self.b.tensor(name, shape);
        Ok(self.b.push(make(y))?)
    }

    /// `prefix.{weight,bias}`: Linear(inp → out) on `x [rows, inp]`, activation fused.
    pub fn linear(
        &mut self,
        prefix: &str,
        x: TensorId,
        rows: usize,
        inp: usize,
        out: usize,
        act: Activation,
    ) -> Result<TensorId, BuildError> {
        let w = self.weight(&format!("{prefix}.weight"), &[out, inp])?;
        let b = self.weight(&format!("{prefix}.bias"), &[out])?;
        self.op(&format!("{prefix}:out"), &[rows, out], |y| Op::Linear {
            x,
            w,
            b: Some(b),
            y,
            rows,
            inp,
            out,
            act,
        })
    }

    /// `prefix.{weight,bias}`: LayerNorm over `d` of `x [rows, d]`.
    pub fn layer_norm(
        &mut self,
        prefix: &str,
        x: TensorId,
        rows: usize,
        d: usize,
    ) -> Result<TensorId, BuildError> {
        let gamma = self.weight(&format!("{prefix}.weight"), &[d])?;
        let beta = self.weight(&format!("{prefix}.bias"), &[d])?;
        self.op(&format!("{prefix}:out"), &[rows, d], |y| Op::LayerNorm {
            x,
            gamma,
            beta,
            y,
            rows,
            d,
            eps: LN_EPS,
        })
    }

    /// `a + b` elementwise (same length), named `name`, shaped like `a`.
    pub fn add(&mut self, name: &str, a: TensorId, b: TensorId) -> Result<TensorId, BuildError> {
        let shape = self.b.shape(a).to_vec();
        self.op(name, &shape, |y| Op::Add { a, b, y })
    }

    /// `x + row` with `row [d]` added to every row of `x [rows, d]`.
    pub fn add_row(
        &mut self,
        name: &str,
        x: TensorId,
        row: TensorId,
        d: usize,
    ) -> Result<TensorId, BuildError> {
        let shape = self.b.shape(x).to_vec();
        self.op(name, &shape, |y| Op::AddRow { x, row, y, d })
    }

    /// Row concatenation of `[rows_i, d]` parts.
    pub fn concat(
        &mut self,
        name: &str,
        parts: &[TensorId],
        d: usize,
    ) -> Result<TensorId, BuildError> {
        let rows: usize = parts
            .iter()
            .map(|&p| self.b.shape(p).iter().product::<usize>() / d.max(1))
            .sum();
        self.op(name, &[rows, d], |y| Op::Concat {
            parts: parts.to_vec(),
            y,
        })
    }

    /// `x [rows, cols]` transposed to `[cols, rows]`.
    pub fn transpose(
        &mut self,
        name: &str,
        x: TensorId,
        rows: usize,
        cols: usize,
    ) -> Result<TensorId, BuildError> {
        self.op(name, &[cols, rows], |y| Op::Transpose { x, y, rows, cols })
    }

    /// `prefix.{q,k,v,out}_proj` attention of `xq [lq, d]` over keys/values projected from
    /// `xkv [lk, d]`.
    #[allow(clippy::too_many_arguments)] // the attention's shape, spelled out
    pub fn attention(
        &mut self,
        prefix: &str,
        xq: TensorId,
        lq: usize,
        xkv: TensorId,
        lk: usize,
        d: usize,
        heads: usize,
    ) -> Result<TensorId, BuildError> {
        let (k, v) = self.kv_proj(prefix, xkv, lk, d)?;
        self.attention_cached(prefix, xq, lq, k, v, lk, d, heads)
    }

    /// The K and V projections of `x [l, d]` for attention `prefix` (what the observation
    /// plan computes once for every decoder layer's cross-attention).
    pub fn kv_proj(
        &mut self,
        prefix: &str,
        x: TensorId,
        l: usize,
        d: usize,
    ) -> Result<(TensorId, TensorId), BuildError> {
        let k = self.linear(&format!("{prefix}.k_proj"), x, l, d, d, Activation::None)?;
        let v = self.linear(&format!("{prefix}.v_proj"), x, l, d, d, Activation::None)?;
        Ok((k, v))
    }

    /// Attention `prefix` of `xq [lq, d]` on already projected `k, v [lk, d]`.
    #[allow(clippy::too_many_arguments)] // the attention's shape, spelled out
    pub fn attention_cached(
        &mut self,
        prefix: &str,
        xq: TensorId,
        lq: usize,
        k: TensorId,
        v: TensorId,
        lk: usize,
        d: usize,
        heads: usize,
    ) -> Result<TensorId, BuildError> {
        let q = self.linear(&format!("{prefix}.q_proj"), xq, lq, d, d, Activation::None)?;
        let o = self.op(&format!("{prefix}:heads"), &[lq, d], |y| Op::Attention {
            q,
            k,
            v,
            y,
            lq,
            lk,
            d,
            heads,
        })?;
        self.linear(&format!("{prefix}.out_proj"), o, lq, d, d, Activation::None)
    }

    /// `prefix.fc2(GELU(prefix.fc1(x)))`.
    pub fn mlp(
        &mut self,
        prefix: &str,
        x: TensorId,
        rows: usize,
        inp: usize,
        hidden: usize,
        out: usize,
    ) -> Result<TensorId, BuildError> {
        let h = self.linear(
            &format!("{prefix}.fc1"),
            x,
            rows,
            inp,
            hidden,
            Activation::Gelu,
        )?;
        self.linear(
            &format!("{prefix}.fc2"),
            h,
            rows,
            hidden,
            out,
            Activation::None,
        )
    }

    /// x + self_attn(norm(x)), names `{prefix}.{norm}` and `{prefix}.self_attn`.
    pub fn self_attn_block(
        &mut self,
        prefix: &str,
        norm: &str,
        x: TensorId,
        rows: usize,
        d: usize,
        heads: usize,
    ) -> Result<TensorId, BuildError> {
        let h = self.layer_norm(&format!("{prefix}.{norm}"), x, rows, d)?;
        let a = self.attention(&format!("{prefix}.self_attn"), h, rows, h, rows, d, heads)?;
        self.add(&format!("{prefix}:sa_res"), x, a)
    }

    /// x + ffn(norm(x)), names `{prefix}.{norm}` and `{prefix}.ffn`.
    pub fn ffn_block(
        &mut self,
        prefix: &str,
        norm: &str,
        x: TensorId,
        rows: usize,
        d: usize,
        ffn: usize,
    ) -> Result<TensorId, BuildError> {
        let h = self.layer_norm(&format!("{prefix}.{norm}"), x, rows, d)?;
        let f = self.mlp(&format!("{prefix}.ffn"), h, rows, d, ffn, d)?;
        self.add(&format!("{prefix}:ffn_res"), x, f)
    }

    /// The pre-LN encoder: `encoder.layers.{l}`, then `encoder.norm`.
    pub fn encoder(
        &mut self,
        x: TensorId,
        rows: usize,
        d: usize,
        heads: usize,
        ffn: usize,
        layers: usize,
    ) -> Result<TensorId, BuildError> {
        let mut x = x;
        for l in 0..layers {
            let p = format!("encoder.layers.{l}");
            x = self.self_attn_block(&p, "norm1", x, rows, d, heads)?;
            x = self.ffn_block(&p, "norm2", x, rows, d, ffn)?;
        }
        self.layer_norm("encoder.norm", x, rows, d)
    }

    /// Decoder layer `l` with its cross-attention K/V given (`[lk, d]` each).
    #[allow(clippy::too_many_arguments)] // the layer's shape, spelled out
    pub fn decoder_layer(
        &mut self,
        l: usize,
        x: TensorId,
        rows: usize,
        k: TensorId,
        v: TensorId,
        lk: usize,
        d: usize,
        heads: usize,
        ffn: usize,
    ) -> Result<TensorId, BuildError> {
        let p = format!("decoder.layers.{l}");
        let x = self.self_attn_block(&p, "norm1", x, rows, d, heads)?;
        let h = self.layer_norm(&format!("{p}.norm2"), x, rows, d)?;
        let c = self.attention_cached(&format!("{p}.cross_attn"), h, rows, k, v, lk, d, heads)?;
        let x = self.add(&format!("{p}:ca_res"), x, c)?;
        self.ffn_block(&p, "norm3", x, rows, d, ffn)
    }
}

/// The decoder's sinusoidal timestep embedding into `out [d]` (d even), in f32 as the
/// reference computes it: concat(sin(t·fᵢ), cos(t·fᵢ)), fᵢ = exp(−ln(10000)·i/(d/2)).
pub fn timestep_sinusoid(t: f32, out: &mut [f32]) {
    let half = out.len() / 2;
    let ln = -(10000.0f64.ln() as f32);
    for i in 0..half {
        let f = (ln * i as f32 / half as f32).exp();
        let a = t * f;
        out[i] = a.sin();
        out[half + i] = a.cos();
    }
}
