//! int8 for the expert ResNets, as a pass over a finished f32 plan: calibrate the input range
//! of every selected convolution on sample inputs, then replace those `Conv2d` ops by
//! `Conv2dInt8` with per-output-channel symmetric int8 weights and a per-tensor 7-bit input
//! quantisation (see `kernels::cpu::conv::int8` for why 7 bits).

use std::sync::Arc;

use kernels::cpu::conv::int8::{self, ActivationQuant, QuantizedWeights};

use crate::exec_cpu::{CpuExecutor, ExecError};
use crate::plan::{Op, Plan, TensorDesc};

/// Observed input range of each op (`None` for ops that are not convolutions).
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Per op: the (min, max) of its input over the samples.
    pub ranges: Vec<Option<(f32, f32)>>,
    /// Samples the ranges were measured over.
    pub samples: usize,
}

/// Runs `plan` on every sample (a list of `(input name, values)`) and records the min/max
/// of every convolution's input.
pub fn calibrate(
    plan: &Arc<Plan>,
    samples: &[Vec<(String, Vec<f32>)>],
) -> Result<Calibration, ExecError> {
    let mut ranges: Vec<Option<(f32, f32)>> = vec![None; plan.ops.len()];
    let mut ex = CpuExecutor::new(Arc::clone(plan));
    for sample in samples {
        for (name, values) in sample {
            ex.set_input(name, values)?;
        }
        ex.run_observed(|i, op, ex| {
            if let Op::Conv2d { x, .. } = op {
                let (lo, hi) = ex
                    .tensor(*x)
                    .iter()
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                        (lo.min(v), hi.max(v))
                    });
                let r = ranges[i].get_or_insert((lo, hi));
                *r = (r.0.min(lo), r.1.max(hi));
            }
        });
    }
    Ok(Calibration {
        ranges,
        samples: samples.len(),
    })
}

/// Why a plan could not be quantised.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum QuantError {
    #[error("calibration has {got} ops, the plan {want}")]
    Mismatch { got: usize, want: usize },
    #[error("no calibration samples")]
    NoSamples,
}

/// The plan with every `Conv2d` whose weight `select` accepts replaced by `Conv2dInt8`.
pub fn quantize(
    plan: &Plan,
    cal: &Calibration,
    select: impl Fn(&TensorDesc) -> bool,
) -> Result<Plan, QuantError> {
    if cal.ranges.len() != plan.ops.len() {
        return Err(QuantError::Mismatch {
            got: cal.ranges.len(),
            want: plan.ops.len(),
        });
    }
    if cal.samples == 0 {
        return Err(QuantError::NoSamples);
    }
    let mut out = plan.clone();
    for (op, range) in out.ops.iter_mut().zip(&cal.ranges) {
        let Op::Conv2d {
            x,
            w,
            b,
            residual,
            y,
            shape,
            act,
        } = *op
        else {
            continue;
        };
        let (Some((lo, hi)), desc) = (*range, plan.tensor(w)) else {
            continue;
        };
        if !select(desc) {
            continue;
        }
        let crate::plan::Storage::Weight { offset } = desc.storage else {
            continue;
        };
        let weights = &plan.weights[offset..offset + desc.len()];
        let q = QuantizedWeights::quantize(weights, shape.out_c, shape.in_c * shape.kh * shape.kw);
        out.scratch_u8_len = out
            .scratch_u8_len
            .max(int8::scratch_len(&shape, q.k_padded));
        out.quantized.push(q);
        *op = Op::Conv2dInt8 {
            x,
            weights: out.quantized.len() - 1,
            input_quant: ActivationQuant::from_range(lo, hi),
            b,
            residual,
            y,
            shape,
            act,
        };
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::PlanBuilder;
    use kernels::cpu::Activation;
    use kernels::cpu::conv::Conv2dShape;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    #[test]
    fn quantized_plan_tracks_the_f32_plan() {
        let mut seed = 1;
        let s1 = Conv2dShape {
            in_c: 3,
            in_h: 16,
            in_w: 16,
            out_c: 16,
            kh: 3,
            kw: 3,
            stride: 1,
            pad: 1,
        };
        let s2 = Conv2dShape {
            in_c: 16,
            in_h: 16,
            in_w: 16,
            out_c: 16,
            kh: 3,
            kw: 3,
            stride: 2,
            pad: 1,
        };
        let mut b = PlanBuilder::new();
        let x = b.input("x", &[3, 16, 16]);
        let w1: Vec<f32> = (0..s1.weight_len()).map(|_| lcg(&mut seed) * 0.3).collect();
        let w2: Vec<f32> = (0..s2.weight_len()).map(|_| lcg(&mut seed) * 0.1).collect();
        let w1 = b
            .weight("experts.0.trunk.conv1.weight", &[16, 3, 3, 3], &w1)
            .unwrap();
        let w2 = b
            .weight("experts.0.trunk.conv2.weight", &[16, 16, 3, 3], &w2)
            .unwrap();
        let h = b.tensor("h", &[16, 16, 16]);
        b.push(Op::Conv2d {
            x,
            w: w1,
            b: None,
            residual: None,
            y: h,
            shape: s1,
            act: Activation::Relu,
        })
        .unwrap();
        let y = b.tensor("y", &[16, 8, 8]);
        b.push(Op::Conv2d {
            x: h,
            w: w2,
            b: None,
            residual: None,
            y,
            shape: s2,
            act: Activation::None,
        })
        .unwrap();
        b.output("y", y);
        let plan = Arc::new(b.finish());
        let sample = |seed: &mut u64| {
            vec![(
                "x".to_owned(),
                (0..768).map(|_| lcg(seed)).collect::<Vec<f32>>(),
            )]
        };
        let cal = calibrate(&plan, &[sample(&mut seed), sample(&mut seed)]).unwrap();
        let q = Arc::new(quantize(&plan, &cal, |t| t.name.starts_with("experts.")).unwrap());
        assert_eq!(
            q.ops
                .iter()
                .filter(|op| matches!(op, Op::Conv2dInt8 { .. }))
                .count(),
            2
        );
        assert!(q.weight_bytes() < plan.weight_bytes());

        let held_out = sample(&mut seed);
        let run = |p: &Arc<Plan>| {
            let mut ex = CpuExecutor::new(Arc::clone(p));
            ex.set_input("x", &held_out[0].1).unwrap();
            ex.run();
            ex.output("y").unwrap().to_vec()
        };
        let (f, i) = (run(&plan), run(&q));
        let dot: f32 = f.iter().zip(&i).map(|(a, b)| a * b).sum();
        let cos = dot
            / (f.iter().map(|a| a * a).sum::<f32>().sqrt()
                * i.iter().map(|a| a * a).sum::<f32>().sqrt());
        assert!(cos > 0.999, "cosine {cos}");
    }
}
