//! Per-kernel GPU timing of plans on the WGSL backend, with wgpu's shader runtime checks on
//! (the default) and off (`ShaderChecks::TrustedKernels`), on whatever adapter exists.
//!
//! `cargo run -p models --release --example gpu_timing [-- ROUNDS]`
//!
//! Prints, per plan and mode: wall time of `run()` (median of ROUNDS, host included) and
//! the GPU time of `run_timed()` summed over ops (median), and the slowest ops.

use std::sync::Arc;
use std::time::Instant;

use kernels::cpu::Activation;
use kernels::cpu::conv::Conv2dShape;
use kernels::gpu::{GpuContext, ShaderChecks};
use models::config::ModelConfig;
use models::exec_gpu::GpuExecutor;
use models::plan::{Op, Plan, PlanBuilder};
use models::policy::plans::{self, Cameras, Dims};
use models::weights::{WeightSet, deterministic_tensor};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// A 3×3 conv 32→32 on 64×64 and a 256×256×256 linear: enough work to time on lavapipe.
fn synthetic() -> Plan {
    let s = Conv2dShape {
        in_c: 32,
        in_h: 64,
        in_w: 64,
        out_c: 32,
        kh: 3,
        kw: 3,
        stride: 1,
        pad: 1,
    };
    let mut b = PlanBuilder::new();
    let x = b.input("image", &[32, 64, 64]);
    let w = b
        .weight(
            "w",
            &[32, 32, 3, 3],
            &deterministic_tensor("w", &[32, 32, 3, 3]),
        )
        .unwrap();
    let y = b.tensor("y", &[32, 64, 64]);
    b.push(Op::Conv2d {
        x,
        w,
        b: None,
        residual: None,
        y,
        shape: s,
        act: Activation::Relu,
    })
    .unwrap();
    let t = b.input("tokens", &[256, 256]);
    let wl = b
        .weight("wl", &[256, 256], &deterministic_tensor("wl", &[256, 256]))
        .unwrap();
    let o = b.tensor("o", &[256, 256]);
    b.push(Op::Linear {
        x: t,
        w: wl,
        b: None,
        y: o,
        rows: 256,
        inp: 256,
        out: 256,
        act: Activation::None,
    })
    .unwrap();
    b.output("y", y);
    b.output("o", o);
    b.finish()
}

fn main() {
    let rounds: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(9);
    let ctx = match GpuContext::new() {
        Ok(ctx) => Arc::new(ctx),
        Err(e) => {
            eprintln!("SKIPPED: {e}");
            return;
        }
    };
    println!(
        "adapter: {} ({:?}, {:?}), timestamps: {}",
        ctx.info.name,
        ctx.info.device_type,
        ctx.info.backend,
        ctx.features
            .contains(kernels::gpu::wgpu::Features::TIMESTAMP_QUERY)
    );
    let cfg = ModelConfig::load("tiny").unwrap();
    let ws = WeightSet::deterministic(&models::policy::policy_spec(&cfg).unwrap());
    let dims = Dims::of(&cfg);
    let named: Vec<(&str, Arc<Plan>)> = vec![
        (
            "tiny observation",
            Arc::new(
                plans::observation(&dims, &ws, Cameras::Trunks { cfg: &cfg, ws: &ws }).unwrap(),
            ),
        ),
        (
            "tiny denoise step",
            Arc::new(plans::denoise(&dims, &ws, true).unwrap()),
        ),
        ("conv 32x64x64 + linear 256^3", Arc::new(synthetic())),
    ];
    for (name, plan) in &named {
        for checks in [ShaderChecks::Checked, ShaderChecks::TrustedKernels] {
            let mut ex =
                GpuExecutor::with_checks(Arc::clone(&ctx), Arc::clone(plan), checks).unwrap();
            for (input, id) in &plan.inputs {
                ex.set_input(input, &deterministic_tensor(input, &plan.tensor(*id).shape))
                    .unwrap();
            }
            ex.run().unwrap(); // warm-up (pipeline JIT on lavapipe)
            let wall: Vec<f64> = (0..rounds)
                .map(|_| {
                    let t = Instant::now();
                    ex.run().unwrap();
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            let mut per_op = Vec::new();
            let gpu: Vec<f64> = (0..rounds)
                .map(|_| match ex.run_timed() {
                    Ok(ops) => {
                        let total = ops.iter().map(|&(_, ns)| ns).sum::<u64>() as f64 / 1e6;
                        per_op = ops;
                        total
                    }
                    Err(_) => f64::NAN,
                })
                .collect();
            per_op.sort_by_key(|&(_, ns)| std::cmp::Reverse(ns));
            let top: Vec<String> = per_op
                .iter()
                .take(3)
                .map(|&(i, ns)| format!("op {i} {:.3} ms", ns as f64 / 1e6))
                .collect();
            println!(
                "{name:30} {checks:?}: run() {:.3} ms wall, GPU {:.3} ms over {} dispatches; slowest: {}",
                median(wall),
                median(gpu),
                ex.dispatch_count(),
                top.join(", ")
            );
        }
    }
}
