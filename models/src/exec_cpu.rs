//! Runs a [`Plan`] on the CPU kernels over one preallocated arena. Everything is allocated
//! in [`CpuExecutor::new`]; [`CpuExecutor::run`] allocates nothing.
//!
//! The plan's ops stay backend-neutral; what only the CPU kernels want (int8 weights in the
//! micro-kernels' layout) is packed here, once, in a cache indexed by op.

use std::sync::Arc;

use kernels::cpu::conv::form::F32Conv;
use kernels::cpu::conv::int8;
use kernels::cpu::conv::int8_packed::{self, Int8Kernel, PackedInt8Conv};
use kernels::cpu::{attention, elementwise, layout, linear, norm, pool};

use crate::plan::{InputId, Op, Plan, Storage, TensorId};
use crate::tuning::KernelTuning;

/// Why a run could not start.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ExecError {
    /// The plan has no input of this name.
    #[error("no input named {0}")]
    UnknownInput(String),
    /// The input id is not one of this plan's (it was resolved on another plan).
    #[error("no input {} in this plan (an id resolved on a plan with other inputs)", .0.index())]
    NoInput(InputId),
    /// An input has the wrong number of values.
    #[error("input {name}: {got} values, the plan needs {want}")]
    InputLength {
        /// The input's name.
        name: String,
        /// The values given.
        got: usize,
        /// The values the plan needs.
        want: usize,
    },
    /// An input holds a NaN or infinity.
    #[error("input {name} holds a non-finite value at {index}")]
    NonFinite {
        /// The input's name.
        name: String,
        /// The index of the first non-finite value.
        index: usize,
    },
}

/// What a conv whose weights are an activation (no form prepared for them) runs.
static GEMM: F32Conv = F32Conv::Gemm { direct: true };

/// A plan bound to its arena.
#[derive(Debug)]
pub struct CpuExecutor {
    plan: Arc<Plan>,
    arena: Vec<f32>,
    scratch: Vec<f32>,
    scratch_u8: Vec<u8>,
    /// Per op: its int8 weights packed for [`int8_packed`] and the micro-kernel chosen for
    /// its shape (`None`: other ops, or weights the packer refused, which then run on the
    /// reference int8 kernel).
    packed_int8: Vec<Option<(PackedInt8Conv, Int8Kernel)>>,
    /// Per op: the f32 conv's form chosen for its shape ([`crate::tuning`]), with any
    /// weights it transformed at load (`None`: every other op).
    f32_convs: Vec<Option<F32Conv>>,
}

impl CpuExecutor {
    /// [`tuned`](Self::tuned) by the built-in rules ([`KernelTuning::fixed`]): nothing
    /// timed, the same forms on every run of this build on this CPU.
    pub fn new(plan: Arc<Plan>) -> Self {
        Self::tuned(plan, &KernelTuning::fixed())
    }

    /// Allocates the arena, chooses each convolution's form as `tuning` says (timed on
    /// this CPU under [`crate::tuning::Selection::Measure`]) and prepares the weights for it
    /// (int8 packing, Winograd transforms); no allocation happens on later runs.
    pub fn tuned(plan: Arc<Plan>, tuning: &KernelTuning) -> Self {
        let arena = vec![0.0; plan.arena_len];
        // The kernels' helper thread starts before anything is timed.
        kernels::cpu::parallel::join(|| {}, || {});
        let f32_convs: Vec<Option<F32Conv>> = plan
            .ops
            .iter()
            .map(|op| match op {
                Op::Conv2d { w, shape, .. } => match plan.tensor(*w).storage {
                    Storage::Weight { offset } => plan.weights.get(offset..).and_then(|w| {
                        let form = tuning.f32_form(shape, w);
                        F32Conv::new(form, shape, w).or_else(|| {
                            F32Conv::new(kernels::cpu::conv::form::ConvForm::Packed, shape, w)
                        })
                    }),
                    Storage::Activation => None,
                },
                _ => None,
            })
            .collect();
        let scratch_len = plan
            .ops
            .iter()
            .zip(&f32_convs)
            .filter_map(|(op, c)| match (op, c) {
                (Op::Conv2d { shape, .. }, Some(c)) => Some(c.scratch_len(shape)),
                _ => None,
            })
            .fold(plan.scratch_len, usize::max);
        let scratch = vec![0.0; scratch_len];
        let packed_int8: Vec<Option<(PackedInt8Conv, Int8Kernel)>> = plan
            .ops
            .iter()
            .map(|op| match op {
                Op::Conv2dInt8 { weights, shape, .. } => {
                    let q = plan.quantized.get(*weights)?;
                    let packed = PackedInt8Conv::new(shape, q).ok()?;
                    Some((packed, tuning.int8_kernel(shape, q)))
                }
                _ => None,
            })
            .collect();
        let packed_scratch = packed_int8.iter().flatten().map(|(p, _)| p.scratch_len());
        let scratch_u8 = vec![0; packed_scratch.fold(plan.scratch_u8_len, usize::max)];
        Self {
            plan,
            arena,
            scratch,
            scratch_u8,
            packed_int8,
            f32_convs,
        }
    }

    /// The plan it runs.
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// The plan, shared (moving it to another backend copies no weights).
    pub fn shared_plan(&self) -> Arc<Plan> {
        Arc::clone(&self.plan)
    }

    /// Copies `data` into the input `name` (found by name on each call: code that sets an
    /// input on every run resolves it once with [`Plan::find_input`] and calls
    /// [`set_input_id`](Self::set_input_id)).
    pub fn set_input(&mut self, name: &str, data: &[f32]) -> Result<(), ExecError> {
        let id = self
            .plan
            .find_input(name)
            .ok_or_else(|| ExecError::UnknownInput(name.to_owned()))?;
        self.set_input_id(id, data)
    }

    /// Copies `data` into input `id`.
    pub fn set_input_id(&mut self, id: InputId, data: &[f32]) -> Result<(), ExecError> {
        let (name, tensor) = self.plan.input_at(id).ok_or(ExecError::NoInput(id))?;
        let want = self.plan.tensor(tensor).len();
        if data.len() != want {
            return Err(ExecError::InputLength {
                name: name.to_owned(),
                got: data.len(),
                want,
            });
        }
        if let Some(index) = data.iter().position(|v| !v.is_finite()) {
            return Err(ExecError::NonFinite {
                name: name.to_owned(),
                index,
            });
        }
        let off = self.plan.offsets[tensor.0 as usize];
        self.arena[off..off + want].copy_from_slice(data);
        Ok(())
    }

    /// A tensor's current values (an output after [`run`](Self::run), or any activation
    /// still alive at the end).
    pub fn tensor(&self, id: TensorId) -> &[f32] {
        let desc = self.plan.tensor(id);
        match desc.storage {
            Storage::Weight { offset } => &self.plan.weights[offset..offset + desc.len()],
            Storage::Activation => {
                let off = self.plan.offsets[id.0 as usize];
                &self.arena[off..off + desc.len()]
            }
        }
    }

    /// The output `name`'s values after a run, in the plan's layout; `None` for an unknown name.
    pub fn output(&self, name: &str) -> Option<&[f32]> {
        self.plan.output(name).map(|id| self.tensor(id))
    }

    /// Runs every op in order.
    pub fn run(&mut self) {
        self.run_observed(|_, _, _| {});
    }

    /// Runs every op, calling `observe(index, op, self)` before each one (calibration reads
    /// the op's inputs there; they are alive at that point).
    pub fn run_observed(&mut self, mut observe: impl FnMut(usize, &Op, &CpuExecutor)) {
        let plan = Arc::clone(&self.plan);
        for (i, op) in plan.ops.iter().enumerate() {
            observe(i, op, self);
            self.run_op(&plan, i, op);
        }
    }

    fn run_op(&mut self, plan: &Plan, index: usize, op: &Op) {
        let arena = self.arena.as_mut_ptr();
        let arena_len = self.arena.len();
        // Read views of inputs and the one write view of the output into the same arena.
        // Sound because the planner keeps every input of an op alive across it, so no input
        // range overlaps the output range (checked by `PlanBuilder::push`: no in-place ops,
        // and live tensors never share arena memory — `kernels::arena` property test).
        let view = |id: TensorId| -> &[f32] {
            let desc = plan.tensor(id);
            match desc.storage {
                Storage::Weight { offset } => &plan.weights[offset..offset + desc.len()],
                Storage::Activation => {
                    let off = plan.offsets[id.0 as usize];
                    assert!(off + desc.len() <= arena_len);
                    // SAFETY: in bounds (asserted); no live &mut overlaps it (see above).
                    unsafe { std::slice::from_raw_parts(arena.add(off), desc.len()) }
                }
            }
        };
        let out = op.output();
        let out_len = plan.tensor(out).len();
        let out_off = plan.offsets[out.0 as usize];
        assert!(out_off + out_len <= arena_len);
        // SAFETY: in bounds (asserted); disjoint from every input view (see above).
        let y = unsafe { std::slice::from_raw_parts_mut(arena.add(out_off), out_len) };
        let scratch = &mut self.scratch[..];
        match *op {
            Op::Conv2d {
                x,
                w,
                b,
                residual,
                shape,
                act,
                ..
            } => self.f32_convs[index].as_ref().unwrap_or(&GEMM).run(
                &shape,
                view(x),
                view(w),
                b.map(view),
                residual.map(view),
                act,
                y,
                scratch,
            ),
            Op::MaxPool2d {
                x,
                c,
                h,
                w,
                k,
                stride,
                pad,
                ..
            } => pool::max_pool2d(c, h, w, k, stride, pad, view(x), y),
            Op::GlobalAvgPool { x, c, hw, .. } => pool::global_avg_pool(c, hw, view(x), y),
            Op::Linear {
                x,
                w,
                b,
                rows,
                inp,
                out,
                act,
                ..
            } => linear::linear(rows, inp, out, view(x), view(w), b.map(view), act, y),
            Op::LayerNorm {
                x,
                gamma,
                beta,
                rows,
                d,
                eps,
                ..
            } => norm::layer_norm(rows, d, eps, view(x), view(gamma), view(beta), y),
            Op::Attention {
                q,
                k,
                v,
                lq,
                lk,
                d,
                heads,
                ..
            } => attention::attention(lq, lk, d, heads, view(q), view(k), view(v), y, scratch),
            Op::Add { a, b, .. } => elementwise::add(view(a), view(b), y),
            Op::AddRow { x, row, d, .. } => elementwise::add_row(d, view(x), view(row), y),
            Op::Concat { ref parts, .. } => {
                let mut at = 0;
                for &p in parts {
                    let src = view(p);
                    y[at..at + src.len()].copy_from_slice(src);
                    at += src.len();
                }
            }
            Op::Slice { x, start, .. } => y.copy_from_slice(&view(x)[start..start + out_len]),
            Op::Transpose { x, rows, cols, .. } => layout::transpose(rows, cols, view(x), y),
            Op::Conv2dInt8 {
                x,
                weights,
                input_quant,
                b,
                residual,
                shape,
                act,
                ..
            } => match &self.packed_int8[index] {
                Some((packed, kernel)) => int8_packed::conv2d_int8_packed_with(
                    *kernel,
                    packed,
                    view(x),
                    input_quant,
                    b.map(view),
                    residual.map(view),
                    act,
                    y,
                    &mut self.scratch_u8,
                ),
                None => int8::conv2d_int8(
                    &shape,
                    view(x),
                    &plan.quantized[weights],
                    input_quant,
                    b.map(view),
                    residual.map(view),
                    act,
                    y,
                    &mut self.scratch_u8,
                ),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::{PlanBuilder, PlanError};
    use kernels::cpu::Activation;

    /// A two-layer MLP with a residual: checks ops, arena reuse and the I/O API.
    #[test]
    fn runs_a_small_plan() {
        let mut b = PlanBuilder::new();
        let x = b.input("x", &[2, 3]);
        let w1 = b
            .weight("w1", &[3, 3], &[1., 0., 0., 0., 1., 0., 0., 0., 1.])
            .unwrap();
        let b1 = b.weight("b1", &[3], &[1., 1., 1.]).unwrap();
        let h = b.tensor("h", &[2, 3]);
        b.push(Op::Linear {
            x,
            w: w1,
            b: Some(b1),
            y: h,
            rows: 2,
            inp: 3,
            out: 3,
            act: Activation::Relu,
        })
        .unwrap();
        let s = b.tensor("s", &[2, 3]);
        b.push(Op::Add { a: h, b: x, y: s }).unwrap();
        b.output("s", s);
        let plan = Arc::new(b.finish());
        let mut ex = CpuExecutor::new(plan);
        ex.set_input("x", &[-2., 0., 1., 3., -1., 2.]).unwrap();
        ex.run();
        assert_eq!(ex.output("s").unwrap(), &[-2., 1., 3., 7., -1., 5.]);
        assert!(matches!(
            ex.set_input("x", &[1.0]),
            Err(ExecError::InputLength { .. })
        ));
        assert!(matches!(
            ex.set_input("x", &[f32::NAN; 6]),
            Err(ExecError::NonFinite { index: 0, .. })
        ));
    }

    #[test]
    fn inputs_resolved_once_are_set_by_id() {
        let mut b = PlanBuilder::new();
        let x = b.input("x", &[2]);
        let z = b.input("z", &[2]);
        let s = b.tensor("s", &[2]);
        b.push(Op::Add { a: x, b: z, y: s }).unwrap();
        b.output("s", s);
        let plan = Arc::new(b.finish());
        assert_eq!(plan.find_input("s"), None, "an output is not an input");
        assert_eq!(plan.find_input("nope"), None);
        let (xi, zi) = (plan.find_input("x").unwrap(), plan.find_input("z").unwrap());
        assert_eq!(plan.input_at(zi), Some(("z", z)));
        assert_eq!(plan.input("x"), Some(x));
        let mut ex = CpuExecutor::new(Arc::clone(&plan));
        ex.set_input_id(xi, &[1., 2.]).unwrap();
        ex.set_input_id(zi, &[10., 20.]).unwrap();
        ex.run();
        assert_eq!(ex.output("s").unwrap(), &[11., 22.]);
        assert_eq!(
            ex.set_input_id(zi, &[1.]),
            Err(ExecError::InputLength {
                name: "z".into(),
                got: 1,
                want: 2
            })
        );
        assert_eq!(
            ex.set_input("nope", &[1., 2.]),
            Err(ExecError::UnknownInput("nope".into()))
        );
        // An id of a plan with more inputs is refused, not written anywhere.
        let mut one = PlanBuilder::new();
        let only = one.input("x", &[2]);
        one.output("x", only);
        let mut small = CpuExecutor::new(Arc::new(one.finish()));
        assert_eq!(
            small.set_input_id(zi, &[1., 2.]),
            Err(ExecError::NoInput(zi))
        );
    }

    #[test]
    fn builder_rejects_bad_shapes_and_in_place_ops() {
        let mut b = PlanBuilder::new();
        let x = b.input("x", &[2, 3]);
        let w = b.weight("w", &[4, 3], &[0.0; 12]).unwrap();
        let y = b.tensor("y", &[2, 5]);
        let err = b.push(Op::Linear {
            x,
            w,
            b: None,
            y,
            rows: 2,
            inp: 3,
            out: 4,
            act: Activation::None,
        });
        assert!(matches!(err, Err(PlanError::Shape { .. })), "{err:?}");
        let err = b.push(Op::Add { a: x, b: x, y: x });
        assert!(
            matches!(err, Err(PlanError::WritesReadOnly { .. })),
            "{err:?}"
        );
        assert!(matches!(
            b.weight("w2", &[2], &[1.0]),
            Err(PlanError::WeightLength { .. })
        ));
    }
}
