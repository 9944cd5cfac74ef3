//! Lowering: every plan op as the dispatches (kernel entry point, params, workgroup counts)
//! of `kernels::gpu::ops`, with every operand a word offset into the plan's buffer.

use kernels::gpu::GpuError;
use kernels::gpu::bytemuck;
use kernels::gpu::ops::conv::{self, ConvOperands, int8};
use kernels::gpu::ops::{attention, data, linear, norm, pool};

use super::QuantizedOffsets;
use crate::plan::{Op, Plan, Storage, TensorId};

/// A kernel entry point: its WGSL file and entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Kernel {
    pub wgsl: &'static str,
    pub entry: &'static str,
}

/// One dispatch before it is bound: kernel, params bytes, workgroup counts, and the op it
/// belongs to (for per-kernel timing).
pub(super) struct Lowered {
    pub op: usize,
    pub kernel: Kernel,
    pub params: Vec<u8>,
    pub groups: [u32; 3],
}

/// Word offsets of tensors in `mem`.
pub(super) struct Locator<'a> {
    pub plan: &'a Plan,
    pub arena_word: u64,
    pub quantized: &'a [QuantizedOffsets],
    /// Tiled matmuls on real GPUs, barrier-free register blocks on CPU adapters.
    pub linear: linear::LinearVariant,
}

impl Locator<'_> {
    pub fn word(&self, id: TensorId) -> u64 {
        match self.plan.tensor(id).storage {
            Storage::Weight { offset } => offset as u64,
            Storage::Activation => self.arena_word + self.plan.offsets[id.0 as usize] as u64,
        }
    }
    /// The word offset as the u32 the kernels take (the whole buffer was checked to fit).
    pub fn off(&self, id: TensorId) -> u32 {
        self.word(id) as u32
    }
    pub fn len(&self, id: TensorId) -> u32 {
        self.plan.tensor(id).len() as u32
    }
}

pub(super) fn push<P: bytemuck::Pod>(
    out: &mut Vec<Lowered>,
    op: usize,
    wgsl: &'static str,
    entry: &'static str,
    params: &P,
    groups: [u32; 3],
) {
    out.push(Lowered {
        op,
        kernel: Kernel { wgsl, entry },
        params: bytemuck::bytes_of(params).to_vec(),
        groups,
    });
}

/// An op's dispatches.
pub(super) fn lower(
    i: usize,
    op: &Op,
    at: &Locator,
    out: &mut Vec<Lowered>,
) -> Result<(), GpuError> {
    use data::{
        AddParams, AddRowParams, CopyParams, ENTRY_ADD, ENTRY_ADD_ROW, ENTRY_COPY, ENTRY_TRANSPOSE,
        TransposeParams,
    };
    match *op {
        Op::Add { a, b, y } => {
            let p = AddParams {
                n: at.len(y),
                a_off: at.off(a),
                b_off: at.off(b),
                y_off: at.off(y),
            };
            push(out, i, data::WGSL, ENTRY_ADD, &p, data::dispatch_add(&p));
        }
        Op::AddRow { x, row, y, d } => {
            let p = AddRowParams {
                n: at.len(y),
                d: d as u32,
                x_off: at.off(x),
                row_off: at.off(row),
                y_off: at.off(y),
                _pad: [0; 3],
            };
            push(
                out,
                i,
                data::WGSL,
                ENTRY_ADD_ROW,
                &p,
                data::dispatch_add_row(&p),
            );
        }
        Op::Concat { ref parts, y } => {
            let mut y_off = at.off(y);
            for &part in parts {
                let p = CopyParams {
                    n: at.len(part),
                    x_off: at.off(part),
                    y_off,
                    _pad: 0,
                };
                if p.n > 0 {
                    push(out, i, data::WGSL, ENTRY_COPY, &p, data::dispatch_copy(&p));
                }
                y_off += p.n;
            }
        }
        Op::Slice { x, y, start } => {
            let p = CopyParams {
                n: at.len(y),
                x_off: at.off(x) + start as u32,
                y_off: at.off(y),
                _pad: 0,
            };
            push(out, i, data::WGSL, ENTRY_COPY, &p, data::dispatch_copy(&p));
        }
        Op::Transpose { x, y, rows, cols } => {
            let p = TransposeParams {
                rows: rows as u32,
                cols: cols as u32,
                x_off: at.off(x),
                y_off: at.off(y),
            };
            push(
                out,
                i,
                data::WGSL,
                ENTRY_TRANSPOSE,
                &p,
                data::dispatch_transpose(&p),
            );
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
            let dims = [c as u32, h as u32, w as u32];
            let p = pool::MaxPoolParams::new(
                dims,
                k as u32,
                stride as u32,
                pad as u32,
                at.off(x),
                at.off(y),
            )
            .ok_or_else(|| GpuError::Unsupported {
                op: format!("MaxPool2d k{k} stride {stride} pad {pad} on {h}×{w}"),
            })?;
            push(
                out,
                i,
                pool::WGSL,
                pool::ENTRY_MAX_POOL2D,
                &p,
                pool::dispatch_max_pool2d(&p),
            );
        }
        Op::GlobalAvgPool { x, y, c, hw } => {
            let p = pool::AvgPoolParams {
                c: c as u32,
                hw: hw as u32,
                x_off: at.off(x),
                y_off: at.off(y),
            };
            push(
                out,
                i,
                pool::WGSL,
                pool::ENTRY_GLOBAL_AVG_POOL,
                &p,
                pool::dispatch_global_avg_pool(&p),
            );
        }
        Op::Conv2d {
            x,
            w,
            b,
            residual,
            y,
            ref shape,
            act,
        } => {
            let operands = ConvOperands {
                x: at.word(x) as usize,
                w: at.word(w) as usize,
                bias: b.map(|b| at.word(b) as usize),
                residual: residual.map(|r| at.word(r) as usize),
                y: at.word(y) as usize,
            };
            let p = conv::Conv2dParams::new(shape, &operands, act)?;
            push(out, i, conv::WGSL, "main", &p, conv::dispatch(&p));
        }
        Op::Conv2dInt8 {
            x,
            weights,
            input_quant,
            b,
            residual,
            y,
            ref shape,
            act,
        } => {
            let q = at
                .plan
                .quantized
                .get(weights)
                .ok_or_else(|| GpuError::Unsupported {
                    op: format!("Conv2dInt8 with int8 weight set {weights} (not in the plan)"),
                })?;
            let operands = ConvOperands {
                x: at.word(x) as usize,
                w: at.quantized[weights].data as usize,
                bias: b.map(|b| at.word(b) as usize),
                residual: residual.map(|r| at.word(r) as usize),
                y: at.word(y) as usize,
            };
            let p = int8::Conv2dInt8Params::new(shape, q, input_quant, &operands, act)?;
            push(out, i, int8::WGSL, "main", &p, int8::dispatch(&p));
        }
        Op::Linear {
            x,
            w,
            b,
            y,
            rows,
            inp,
            out: n_out,
            act,
        } => {
            let p = linear::LinearParams::new(
                rows as u32,
                inp as u32,
                n_out as u32,
                at.off(x),
                at.off(w),
                b.map(|b| at.off(b)),
                act,
                at.off(y),
            );
            let variant = at.linear;
            push(
                out,
                i,
                linear::WGSL,
                variant.entry(),
                &p,
                variant.dispatch(&p),
            );
        }
        Op::LayerNorm {
            x,
            gamma,
            beta,
            y,
            rows,
            d,
            eps,
        } => {
            let p = norm::LayerNormParams::new(
                rows as u32,
                d as u32,
                eps,
                at.off(x),
                at.off(gamma),
                at.off(beta),
                at.off(y),
            );
            push(
                out,
                i,
                norm::WGSL,
                norm::ENTRY_LAYER_NORM,
                &p,
                norm::dispatch_layer_norm(&p),
            );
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
            let p = attention::AttentionParams::new(
                lq as u32,
                lk as u32,
                d as u32,
                heads as u32,
                at.off(q),
                at.off(k),
                at.off(v),
                at.off(y),
            );
            push(
                out,
                i,
                attention::WGSL,
                attention::ENTRY,
                &p,
                attention::dispatch(&p),
            );
        }
    }
    Ok(())
}
