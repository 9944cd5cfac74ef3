//! int8 for the expert ResNets, as a pass over a finished f32 plan: calibrate the input range
//! of every selected convolution on sample inputs, then replace those `Conv2d` ops by
//! `Conv2dInt8` with per-output-channel symmetric int8 weights and a per-tensor 7-bit input
//! quantisation (see `kernels::cpu::conv::int8` for why 7 bits).

use std::sync::Arc;

use kernels::cpu::conv::int8::{self, ActivationQuant, QuantizedWeights};

use crate::config::ModelConfig;
use crate::exec_cpu::{CpuExecutor, ExecError};
use crate::expert::expert_plan;
use crate::frame::Frame;
use crate::modules::expert_image;
use crate::plan::{Op, Plan, TensorDesc};
use crate::representation::Representation;
use crate::tuning::KernelTuning;
use crate::weights::WeightSet;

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
    /// The calibration is of another plan.
    #[error("calibration has {got} ops, the plan {want}")]
    Mismatch {
        /// Ops the calibration has.
        got: usize,
        /// Ops the plan has.
        want: usize,
    },
    /// The calibration saw no samples.
    #[error("no calibration samples")]
    NoSamples,
}

/// The plan with every `Conv2d` whose weight `select` accepts replaced by `Conv2dInt8`.
pub fn quantize(
    plan: &Plan,
    cal: &Calibration,
    select: impl Fn(&TensorDesc) -> bool,
) -> Result<Plan, QuantError> {
    quantize_tuned(plan, cal, select, &KernelTuning::fixed())
}

/// As [`quantize`], each selected convolution kept f32 where `tuning` finds that int8
/// does not pay on this CPU ([`KernelTuning::int8_pays`]).
pub fn quantize_tuned(
    plan: &Plan,
    cal: &Calibration,
    select: impl Fn(&TensorDesc) -> bool,
    tuning: &KernelTuning,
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
        // Marked int8, but int8 only where it pays on this CPU (always, unless measuring).
        if !tuning.int8_pays(&shape, weights, &q) {
            continue;
        }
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

/// How an int8 expert compares with its f32 plan (`midmoe quantize`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Int8Accuracy {
    /// The int8 convolutions of the quantised plan.
    pub convs: usize,
    /// Weight bytes of the f32 plan.
    pub f32_weight_bytes: usize,
    /// Weight bytes of the int8 plan.
    pub int8_weight_bytes: usize,
    /// The smallest cosine similarity of the two `embed` outputs over the held-out frames.
    pub worst_cosine: f32,
    /// The largest error over every decoded field of the head: pixels for image points (u, v
    /// at the frame size), metres or radians for the rest.
    pub worst_error: f32,
}

/// Why an int8 expert could not be measured.
#[derive(Debug, thiserror::Error)]
pub enum Int8MeasureError {
    /// No expert `j`.
    #[error("the model has no expert {0}")]
    NoSuchExpert(usize),
    /// Its f32 plan could not be built.
    #[error("building the expert's plan")]
    Plan(#[source] crate::resnet::BuildError),
    /// Calibrating or running a plan failed.
    #[error("running the expert")]
    Exec(#[source] ExecError),
    /// The plan could not be quantised.
    #[error("quantising the expert")]
    Quant(#[source] QuantError),
}

/// Expert `j` calibrated to int8 on `calibration` and measured against its f32 plan on
/// `held_out` (each an observation: one frame per camera).
pub fn measure_int8_expert(
    cfg: &ModelConfig,
    ws: &WeightSet,
    j: usize,
    calibration: &[Vec<Frame<'_>>],
    held_out: &[Vec<Frame<'_>>],
) -> Result<Int8Accuracy, Int8MeasureError> {
    let e = cfg
        .experts
        .get(j)
        .ok_or(Int8MeasureError::NoSuchExpert(j))?;
    let plan = expert_plan(e, cfg.transformer.d_model, ws, &format!("experts.{j}."))
        .map_err(Int8MeasureError::Plan)?;
    let prep = |frames: &Vec<Frame<'_>>| vec![("image".to_owned(), expert_image(cfg, e, frames))];
    let samples: Vec<_> = calibration.iter().map(prep).collect();
    let cal = calibrate(&plan, &samples).map_err(Int8MeasureError::Exec)?;
    let q = Arc::new(quantize(&plan, &cal, |_| true).map_err(Int8MeasureError::Quant)?);
    let (mut fe, mut qe) = (
        CpuExecutor::new(Arc::clone(&plan)),
        CpuExecutor::new(Arc::clone(&q)),
    );
    let (mut worst_cosine, mut worst_error) = (1f32, 0f32);
    for frames in held_out {
        let input = prep(frames);
        for ex in [&mut fe, &mut qe] {
            ex.set_input("image", &input[0].1)
                .map_err(Int8MeasureError::Exec)?;
            ex.run();
        }
        let (a, b) = (
            fe.output("embed").unwrap_or(&[]),
            qe.output("embed").unwrap_or(&[]),
        );
        let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
        let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
        worst_cosine = worst_cosine.min(dot / (norm(a) * norm(b)).max(1e-12));
        let frame = &frames[e.camera];
        let decode = |ex: &CpuExecutor| {
            Representation::decode(
                e.kind,
                ex.output("head").unwrap_or(&[]),
                frame.width as f32,
                frame.height as f32,
            )
        };
        if let (Ok(rf), Ok(rq)) = (decode(&fe), decode(&qe)) {
            let mut vf = [0f32; 64];
            let mut vq = [0f32; 64];
            let (nf, nq) = (rf.write_values(&mut vf), rq.write_values(&mut vq));
            for (x, y) in vf[..nf.min(nq)].iter().zip(&vq[..nf.min(nq)]) {
                worst_error = worst_error.max((x - y).abs());
            }
        }
    }
    let convs = q
        .ops
        .iter()
        .filter(|op| matches!(op, Op::Conv2dInt8 { .. }))
        .count();
    Ok(Int8Accuracy {
        convs,
        f32_weight_bytes: plan.weight_bytes(),
        int8_weight_bytes: q.weight_bytes(),
        worst_cosine,
        worst_error,
    })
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

    /// The tiny model's first expert in int8 stays close to f32 on frames it was not
    /// calibrated on, with fewer weight bytes.
    #[test]
    fn an_int8_expert_is_measured_against_f32() {
        let cfg = ModelConfig::load("tiny").unwrap();
        let ws = WeightSet::deterministic(&crate::policy::policy_spec(&cfg).unwrap());
        let data: Vec<Vec<u8>> = (0..3)
            .map(|i| crate::weights::deterministic_u8(&format!("frame.{i}"), 48 * 64 * 3))
            .collect();
        fn set(data: &[u8], cameras: usize) -> Vec<Frame<'_>> {
            (0..cameras)
                .map(|_| Frame {
                    data,
                    height: 48,
                    width: 64,
                })
                .collect()
        }
        let n = cfg.cameras.count;
        let calibration = vec![set(&data[0], n), set(&data[1], n)];
        let held_out = vec![set(&data[2], n)];
        let m = measure_int8_expert(&cfg, &ws, 0, &calibration, &held_out).unwrap();
        assert!(m.convs > 0, "{m:?}");
        assert!(m.int8_weight_bytes < m.f32_weight_bytes, "{m:?}");
        assert!(
            m.worst_cosine > 0.99 && m.worst_cosine <= 1.0 + 1e-6,
            "{m:?}"
        );
        assert!(m.worst_error.is_finite(), "{m:?}");
        assert!(matches!(
            measure_int8_expert(&cfg, &ws, 9, &calibration, &held_out),
            Err(Int8MeasureError::NoSuchExpert(9))
        ));
    }
}
