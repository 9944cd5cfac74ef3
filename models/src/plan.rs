//! Execution plans: a model compiled once at load into a list of ops over tensor ids, with
//! every activation given an offset in one arena from the tensors' lifetimes. The CPU
//! backend ([`crate::exec_cpu`]) and, later, the WGSL backend run the same plan.

use kernels::arena::{self, ArenaLayout, Lifetime};
use kernels::cpu::Activation;
use kernels::cpu::conv::Conv2dShape;
use kernels::cpu::conv::int8::{ActivationQuant, QuantizedWeights};

/// A tensor of a plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TensorId(pub u32);

/// One of a plan's inputs, found by name once ([`Plan::find_input`]) so that setting it on
/// every run is an index, not a search by name: its position in [`Plan::inputs`]. It
/// addresses the same input in every plan with the same inputs (a plan moved to another
/// backend, or int8-quantised by [`crate::quant::quantize`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct InputId(usize);

impl InputId {
    /// The position in [`Plan::inputs`].
    pub fn index(self) -> usize {
        self.0
    }
}

/// Where a tensor lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// Read-only, uploaded once (`Plan::weights`).
    Weight {
        /// Index of its first element in `Plan::weights`.
        offset: usize,
    },
    /// In the arena, at an offset chosen by the planner.
    Activation,
}

/// A tensor's name, shape and storage.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorDesc {
    /// Name for errors, reports and lookups (weights keep their checkpoint names).
    pub name: String,
    /// Dimensions, outermost first; the data is row-major f32.
    pub shape: Vec<usize>,
    /// Weight or arena activation.
    pub storage: Storage,
}

impl TensorDesc {
    /// Elements (the product of the shape).
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One operation. Outputs never alias inputs (the planner keeps both alive across the op).
#[derive(Debug, Clone, PartialEq)]
pub enum Op {
    /// y = act(conv(x, w) + b + residual); NCHW, weights `[out_c, in_c, kh, kw]`.
    Conv2d {
        /// Input `[in_c, h, w]`.
        x: TensorId,
        /// Weights `[out_c, in_c, kh, kw]`.
        w: TensorId,
        /// Bias `[out_c]`.
        b: Option<TensorId>,
        /// Added before the activation (a ResNet shortcut), shaped like the output.
        residual: Option<TensorId>,
        /// Output `[out_c, oh, ow]`.
        y: TensorId,
        /// Input size, channels, kernel, stride and padding.
        shape: Conv2dShape,
        /// Activation applied last.
        act: Activation,
    },
    /// Max pooling over square windows, per channel (`[c, h, w]` → `[c, oh, ow]`).
    MaxPool2d {
        /// Input `[c, h, w]`.
        x: TensorId,
        /// Output `[c, oh, ow]`, PyTorch floor rounding.
        y: TensorId,
        /// Channels.
        c: usize,
        /// Input height.
        h: usize,
        /// Input width.
        w: usize,
        /// Square window side.
        k: usize,
        /// Window step in both directions.
        stride: usize,
        /// Padding on every side.
        pad: usize,
    },
    /// `[c, hw]` → `[c]`.
    GlobalAvgPool {
        /// Input `[c, hw]`.
        x: TensorId,
        /// Output `[c]`: each channel's mean.
        y: TensorId,
        /// Channels.
        c: usize,
        /// Positions per channel (h·w).
        hw: usize,
    },
    /// y = act(x Wᵀ + b), x `[rows, inp]`, w `[out, inp]`.
    Linear {
        /// Input `[rows, inp]`.
        x: TensorId,
        /// Weights `[out, inp]` (PyTorch layout).
        w: TensorId,
        /// Bias `[out]`.
        b: Option<TensorId>,
        /// Output `[rows, out]`.
        y: TensorId,
        /// Rows (tokens) of the input.
        rows: usize,
        /// Input features.
        inp: usize,
        /// Output features.
        out: usize,
        /// Activation applied last.
        act: Activation,
    },
    /// y = (x − mean) / √(var + eps) · gamma + beta, per row of `[rows, d]`.
    LayerNorm {
        /// Input `[rows, d]`, normalised per row.
        x: TensorId,
        /// Scale `[d]`.
        gamma: TensorId,
        /// Shift `[d]`.
        beta: TensorId,
        /// Output `[rows, d]`.
        y: TensorId,
        /// Rows (tokens).
        rows: usize,
        /// Features per row.
        d: usize,
        /// Added to the variance (PyTorch: 1e-5).
        eps: f32,
    },
    /// Multi-head attention core on projected q `[lq, d]`, k and v `[lk, d]`.
    Attention {
        /// Queries `[lq, d]`.
        q: TensorId,
        /// Keys `[lk, d]`.
        k: TensorId,
        /// Values `[lk, d]`.
        v: TensorId,
        /// Output `[lq, d]`, heads concatenated (before the output projection).
        y: TensorId,
        /// Query tokens.
        lq: usize,
        /// Key/value tokens.
        lk: usize,
        /// Features, all heads together.
        d: usize,
        /// Heads; each gets `d / heads` features.
        heads: usize,
    },
    /// y = a + b (same length).
    Add {
        /// First operand.
        a: TensorId,
        /// Second operand, same length.
        b: TensorId,
        /// Sum, same length.
        y: TensorId,
    },
    /// y[r, :] = x[r, :] + row, x `[rows, d]`, row `[d]`.
    AddRow {
        /// Input `[rows, d]`.
        x: TensorId,
        /// Row `[d]` added to every row.
        row: TensorId,
        /// Output `[rows, d]`.
        y: TensorId,
        /// Row length.
        d: usize,
    },
    /// y = the parts one after another (row concatenation of `[rows_i, d]` tensors).
    Concat {
        /// The tensors joined, in order.
        parts: Vec<TensorId>,
        /// Output: every part's elements one after another.
        y: TensorId,
    },
    /// y = x[start .. start + y.len()] (e.g. one token row, a slice of an embedding table).
    Slice {
        /// Input.
        x: TensorId,
        /// Output; its length is the slice's.
        y: TensorId,
        /// First element taken.
        start: usize,
    },
    /// y `[cols, rows]` = xᵀ, x `[rows, cols]` (a `[C, h·w]` feature map → `[h·w, C]` tokens).
    Transpose {
        /// Input `[rows, cols]`.
        x: TensorId,
        /// Output `[cols, rows]`.
        y: TensorId,
        /// Rows of the input.
        rows: usize,
        /// Columns of the input.
        cols: usize,
    },
    /// [`Op::Conv2d`] with int8 weights (`Plan::quantized[weights]`) and the input quantised
    /// to 7 bits with `input_quant` (made by [`crate::quant`]).
    Conv2dInt8 {
        /// f32 input `[in_c, h, w]`, quantised on the fly.
        x: TensorId,
        /// Index into `Plan::quantized`.
        weights: usize,
        /// Scale and zero point of the input's 7-bit quantisation.
        input_quant: ActivationQuant,
        /// f32 bias `[out_c]`.
        b: Option<TensorId>,
        /// Added before the activation (a ResNet shortcut), shaped like the output.
        residual: Option<TensorId>,
        /// f32 output `[out_c, oh, ow]`.
        y: TensorId,
        /// Input size, channels, kernel, stride and padding.
        shape: Conv2dShape,
        /// Activation applied last.
        act: Activation,
    },
}

impl Op {
    /// Tensors read, in order.
    pub fn inputs(&self) -> Vec<TensorId> {
        match self {
            Op::Conv2d {
                x, w, b, residual, ..
            } => {
                let mut v = vec![*x, *w];
                v.extend(b.iter().chain(residual.iter()).copied());
                v
            }
            Op::Conv2dInt8 { x, b, residual, .. } => {
                let mut v = vec![*x];
                v.extend(b.iter().chain(residual.iter()).copied());
                v
            }
            Op::MaxPool2d { x, .. }
            | Op::GlobalAvgPool { x, .. }
            | Op::Slice { x, .. }
            | Op::Transpose { x, .. } => vec![*x],
            Op::Linear { x, w, b, .. } => {
                let mut v = vec![*x, *w];
                v.extend(b.iter().copied());
                v
            }
            Op::LayerNorm { x, gamma, beta, .. } => vec![*x, *gamma, *beta],
            Op::Attention { q, k, v, .. } => vec![*q, *k, *v],
            Op::Add { a, b, .. } => vec![*a, *b],
            Op::AddRow { x, row, .. } => vec![*x, *row],
            Op::Concat { parts, .. } => parts.clone(),
        }
    }

    /// The tensor written.
    pub fn output(&self) -> TensorId {
        match self {
            Op::Conv2d { y, .. }
            | Op::Conv2dInt8 { y, .. }
            | Op::MaxPool2d { y, .. }
            | Op::GlobalAvgPool { y, .. }
            | Op::Linear { y, .. }
            | Op::LayerNorm { y, .. }
            | Op::Attention { y, .. }
            | Op::Add { y, .. }
            | Op::AddRow { y, .. }
            | Op::Concat { y, .. }
            | Op::Slice { y, .. }
            | Op::Transpose { y, .. } => *y,
        }
    }

    /// Scratch elements the CPU kernel needs.
    pub fn scratch_len(&self) -> usize {
        match self {
            Op::Conv2d { shape, .. } => shape.scratch_len(),
            Op::Attention { lq, lk, .. } => kernels::cpu::attention::scratch_len(*lq, *lk),
            _ => 0,
        }
    }

    /// Multiply-adds (for FLOP reports: FLOPs = 2 × MACs).
    pub fn macs(&self) -> usize {
        match self {
            Op::Conv2d { shape, .. } | Op::Conv2dInt8 { shape, .. } => shape.macs(),
            Op::Linear { rows, inp, out, .. } => rows * inp * out,
            Op::Attention { lq, lk, d, .. } => 2 * lq * lk * d,
            _ => 0,
        }
    }

    /// Lengths the op needs of each input and of its output, given the tensors' lengths.
    fn check(&self, len: &dyn Fn(TensorId) -> usize) -> Result<(), String> {
        let expect = |id: TensorId, want: usize, what: &str| {
            let got = len(id);
            if got == want {
                Ok(())
            } else {
                Err(format!("{what} has {got} elements, the op needs {want}"))
            }
        };
        match self {
            Op::Conv2d {
                x,
                w,
                b,
                residual,
                y,
                shape,
                ..
            } => {
                expect(*x, shape.input_len(), "conv input")?;
                expect(*w, shape.weight_len(), "conv weight")?;
                if let Some(b) = b {
                    expect(*b, shape.out_c, "conv bias")?;
                }
                if let Some(r) = residual {
                    expect(*r, shape.output_len(), "conv residual")?;
                }
                expect(*y, shape.output_len(), "conv output")
            }
            Op::MaxPool2d {
                x,
                y,
                c,
                h,
                w,
                k,
                stride,
                pad,
            } => {
                expect(*x, c * h * w, "max-pool input")?;
                if *k == 0 || *stride == 0 || h + 2 * pad < *k || w + 2 * pad < *k {
                    return Err("max-pool window does not fit".into());
                }
                let oh = (h + 2 * pad - k) / stride + 1;
                let ow = (w + 2 * pad - k) / stride + 1;
                expect(*y, c * oh * ow, "max-pool output")
            }
            Op::GlobalAvgPool { x, y, c, hw } => {
                expect(*x, c * hw, "pool input")?;
                expect(*y, *c, "pool output")
            }
            Op::Linear {
                x,
                w,
                b,
                y,
                rows,
                inp,
                out,
                ..
            } => {
                expect(*x, rows * inp, "linear input")?;
                expect(*w, out * inp, "linear weight")?;
                if let Some(b) = b {
                    expect(*b, *out, "linear bias")?;
                }
                expect(*y, rows * out, "linear output")
            }
            Op::LayerNorm {
                x,
                gamma,
                beta,
                y,
                rows,
                d,
                ..
            } => {
                expect(*x, rows * d, "layernorm input")?;
                expect(*gamma, *d, "layernorm weight")?;
                expect(*beta, *d, "layernorm bias")?;
                expect(*y, rows * d, "layernorm output")
            }
            Op::Attention {
                q,
                k,
                v,
                y,
                lq,
                lk,
                d,
                heads,
            } => {
                if *heads == 0 || !d.is_multiple_of(*heads) {
                    return Err(format!("{d} features do not split into {heads} heads"));
                }
                expect(*q, lq * d, "attention q")?;
                expect(*k, lk * d, "attention k")?;
                expect(*v, lk * d, "attention v")?;
                expect(*y, lq * d, "attention output")
            }
            Op::Add { a, b, y } => {
                expect(*b, len(*a), "add operand")?;
                expect(*y, len(*a), "add output")
            }
            Op::AddRow { x, row, y, d } => {
                expect(*row, *d, "broadcast row")?;
                if *d == 0 || !len(*x).is_multiple_of(*d) {
                    return Err(format!("{} elements are not rows of {d}", len(*x)));
                }
                expect(*y, len(*x), "add-row output")
            }
            Op::Concat { parts, y } => {
                let total = parts.iter().map(|&p| len(p)).sum();
                expect(*y, total, "concat output")
            }
            Op::Transpose { x, y, rows, cols } => {
                expect(*x, rows * cols, "transpose input")?;
                expect(*y, rows * cols, "transpose output")
            }
            Op::Conv2dInt8 {
                x,
                b,
                residual,
                y,
                shape,
                ..
            } => {
                expect(*x, shape.input_len(), "int8 conv input")?;
                if let Some(b) = b {
                    expect(*b, shape.out_c, "int8 conv bias")?;
                }
                if let Some(r) = residual {
                    expect(*r, shape.output_len(), "int8 conv residual")?;
                }
                expect(*y, shape.output_len(), "int8 conv output")
            }
            Op::Slice { x, y, start } => {
                if start + len(*y) > len(*x) {
                    return Err(format!(
                        "slice {start}+{} past {} elements",
                        len(*y),
                        len(*x)
                    ));
                }
                Ok(())
            }
        }
    }
}

/// Why a plan could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlanError {
    /// An op's operand shapes do not fit it.
    #[error("op {index} ({op}): {reason}")]
    Shape {
        /// The op's index in the plan.
        index: usize,
        /// The op.
        op: String,
        /// What does not fit.
        reason: String,
    },
    /// An op writes a weight or an input.
    #[error("op {index} writes {name}, which is a weight or an input")]
    WritesReadOnly {
        /// The op's index in the plan.
        index: usize,
        /// The tensor written.
        name: String,
    },
    /// An op writes a tensor it also reads (ops are not in place).
    #[error("op {index} writes {name}, which it also reads")]
    InPlace {
        /// The op's index in the plan.
        index: usize,
        /// The tensor both read and written.
        name: String,
    },
    /// An op reads a tensor no earlier op writes.
    #[error("op {index} reads {name} before anything writes it")]
    ReadBeforeWrite {
        /// The op's index in the plan.
        index: usize,
        /// The tensor read.
        name: String,
    },
    /// A weight's value count does not match its shape.
    #[error("weight {name}: {got} values for shape {shape:?}")]
    WeightLength {
        /// The weight's name.
        name: String,
        /// Its declared shape.
        shape: Vec<usize>,
        /// The values given.
        got: usize,
    },
    /// No tensor of this name.
    #[error("no tensor named {0}")]
    Unknown(String),
}

/// A compiled plan: tensors, ops, the read-only weights and the arena layout.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Every tensor, indexed by [`TensorId`].
    pub tensors: Vec<TensorDesc>,
    /// The ops, in execution order.
    pub ops: Vec<Op>,
    /// Named inputs, set before each run.
    pub inputs: Vec<(String, TensorId)>,
    /// Named outputs, read after a run.
    pub outputs: Vec<(String, TensorId)>,
    /// All f32 weights back to back ([`Storage::Weight`] offsets index it).
    pub weights: Vec<f32>,
    /// Arena offset of each tensor (weights: unused, 0).
    pub offsets: Vec<usize>,
    /// Arena elements.
    pub arena_len: usize,
    /// Scratch elements (the largest any op needs).
    pub scratch_len: usize,
    /// int8 weights of [`Op::Conv2dInt8`] ops.
    pub quantized: Vec<QuantizedWeights>,
    /// Byte scratch of the int8 ops (their quantised im2col matrix).
    pub scratch_u8_len: usize,
}

impl Plan {
    /// The description of tensor `id`.
    ///
    /// # Panics
    /// When `id` is out of range (an id of another plan).
    pub fn tensor(&self, id: TensorId) -> &TensorDesc {
        &self.tensors[id.0 as usize]
    }
    /// The tensor of the input named `name`.
    pub fn input(&self, name: &str) -> Option<TensorId> {
        let id = self.find_input(name)?;
        self.input_at(id).map(|(_, tensor)| tensor)
    }
    /// The input named `name`, to resolve once and set by id on every run.
    pub fn find_input(&self, name: &str) -> Option<InputId> {
        self.inputs.iter().position(|(n, _)| n == name).map(InputId)
    }
    /// The name and tensor of input `id` (`None`: an id of a plan with other inputs).
    pub fn input_at(&self, id: InputId) -> Option<(&str, TensorId)> {
        self.inputs
            .get(id.0)
            .map(|(name, tensor)| (name.as_str(), *tensor))
    }
    /// The tensor of the output named `name`.
    pub fn output(&self, name: &str) -> Option<TensorId> {
        self.outputs
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, id)| *id)
    }
    /// Bytes of the arena + scratch.
    pub fn arena_bytes(&self) -> usize {
        (self.arena_len + self.scratch_len) * 4 + self.scratch_u8_len
    }
    /// Bytes of the weights the ops read (f32 weights replaced by int8 ones not counted).
    pub fn weight_bytes(&self) -> usize {
        // One pass over the ops marks the weights still read; the rest were replaced.
        let mut read = vec![false; self.tensors.len()];
        for op in &self.ops {
            for id in op.inputs() {
                read[id.0 as usize] = true;
            }
        }
        let replaced: usize = self
            .tensors
            .iter()
            .zip(&read)
            .filter(|(t, r)| matches!(t.storage, Storage::Weight { .. }) && !**r)
            .map(|(t, _)| t.len() * 4)
            .sum();
        let int8: usize = self
            .quantized
            .iter()
            .map(|q| q.data.len() + q.scales.len() * 8)
            .sum();
        self.weights.len() * 4 - replaced + int8
    }
    /// Multiply-adds of one run (FLOPs = 2 × MACs).
    pub fn macs(&self) -> usize {
        self.ops.iter().map(Op::macs).sum()
    }
}

/// Builds a [`Plan`]; shapes are checked as ops are added.
#[derive(Debug, Default)]
pub struct PlanBuilder {
    tensors: Vec<TensorDesc>,
    ops: Vec<Op>,
    inputs: Vec<(String, TensorId)>,
    outputs: Vec<(String, TensorId)>,
    weights: Vec<f32>,
    written: Vec<bool>,
}

impl PlanBuilder {
    /// An empty plan.
    pub fn new() -> Self {
        Self::default()
    }

    fn add(&mut self, name: &str, shape: &[usize], storage: Storage) -> TensorId {
        let id = TensorId(self.tensors.len() as u32);
        self.tensors.push(TensorDesc {
            name: name.to_owned(),
            shape: shape.to_vec(),
            storage,
        });
        self.written.push(!matches!(storage, Storage::Activation));
        id
    }

    /// An input the caller fills before each run.
    pub fn input(&mut self, name: &str, shape: &[usize]) -> TensorId {
        let id = self.add(name, shape, Storage::Activation);
        self.written[id.0 as usize] = true;
        self.inputs.push((name.to_owned(), id));
        id
    }

    /// A read-only weight.
    pub fn weight(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[f32],
    ) -> Result<TensorId, PlanError> {
        let want: usize = shape.iter().product();
        if data.len() != want {
            return Err(PlanError::WeightLength {
                name: name.to_owned(),
                shape: shape.to_vec(),
                got: data.len(),
            });
        }
        let offset = self.weights.len();
        self.weights.extend_from_slice(data);
        Ok(self.add(name, shape, Storage::Weight { offset }))
    }

    /// An intermediate (or output) tensor, written by a later op.
    pub fn tensor(&mut self, name: &str, shape: &[usize]) -> TensorId {
        self.add(name, shape, Storage::Activation)
    }

    /// The shape of tensor `id`.
    pub fn shape(&self, id: TensorId) -> &[usize] {
        &self.tensors[id.0 as usize].shape
    }

    /// Appends an op after checking its shapes.
    pub fn push(&mut self, op: Op) -> Result<TensorId, PlanError> {
        let index = self.ops.len();
        let op_name = format!("{op:?}")
            .split([' ', '{'])
            .next()
            .unwrap_or("op")
            .to_owned();
        let lens: Vec<usize> = self.tensors.iter().map(TensorDesc::len).collect();
        op.check(&|id| lens.get(id.0 as usize).copied().unwrap_or(0))
            .map_err(|reason| PlanError::Shape {
                index,
                op: op_name,
                reason,
            })?;
        let y = op.output();
        let name = |id: TensorId| self.tensors[id.0 as usize].name.clone();
        let read_only = !matches!(self.tensors[y.0 as usize].storage, Storage::Activation)
            || self.inputs.iter().any(|(_, i)| *i == y);
        if read_only {
            return Err(PlanError::WritesReadOnly {
                index,
                name: name(y),
            });
        }
        for x in op.inputs() {
            if x == y {
                return Err(PlanError::InPlace {
                    index,
                    name: name(y),
                });
            }
            if !self.written[x.0 as usize] {
                return Err(PlanError::ReadBeforeWrite {
                    index,
                    name: name(x),
                });
            }
        }
        self.written[y.0 as usize] = true;
        self.ops.push(op);
        Ok(y)
    }

    /// Marks a tensor as an output (kept alive to the end, readable after a run).
    pub fn output(&mut self, name: &str, id: TensorId) {
        self.outputs.push((name.to_owned(), id));
    }

    /// Plans the arena.
    pub fn finish(self) -> Plan {
        let n_ops = self.ops.len();
        let mut first = vec![usize::MAX; self.tensors.len()];
        let mut last = vec![0usize; self.tensors.len()];
        for (_, id) in &self.inputs {
            first[id.0 as usize] = 0;
        }
        for (i, op) in self.ops.iter().enumerate() {
            let y = op.output().0 as usize;
            first[y] = first[y].min(i);
            last[y] = last[y].max(i);
            for x in op.inputs() {
                last[x.0 as usize] = last[x.0 as usize].max(i);
            }
        }
        // Inputs and outputs live across the whole plan: outputs are read after a run, and an
        // input set once may be read by many runs (the cached K/V of every DDIM step).
        for (_, id) in self.inputs.iter().chain(&self.outputs) {
            last[id.0 as usize] = n_ops;
        }
        let activations: Vec<usize> = (0..self.tensors.len())
            .filter(|&i| {
                matches!(self.tensors[i].storage, Storage::Activation) && first[i] != usize::MAX
            })
            .collect();
        let lifetimes: Vec<Lifetime> = activations
            .iter()
            .map(|&i| Lifetime {
                len: self.tensors[i].len(),
                first: first[i],
                last: last[i].max(first[i]),
            })
            .collect();
        let ArenaLayout {
            offsets: placed,
            len,
        } = arena::plan(&lifetimes);
        let mut offsets = vec![0usize; self.tensors.len()];
        for (&i, off) in activations.iter().zip(placed) {
            offsets[i] = off;
        }
        let scratch_len = self.ops.iter().map(Op::scratch_len).max().unwrap_or(0);
        Plan {
            tensors: self.tensors,
            ops: self.ops,
            inputs: self.inputs,
            outputs: self.outputs,
            weights: self.weights,
            offsets,
            arena_len: len,
            scratch_len,
            quantized: Vec::new(),
            scratch_u8_len: 0,
        }
    }
}
