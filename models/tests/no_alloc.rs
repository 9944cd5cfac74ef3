//! Nothing allocates after load: a counting global allocator around repeated runs of plans
//! that use every op family (conv, int8 conv, pooling, linear, layernorm, attention,
//! elementwise, concat, slice), on kernels big enough to split over the helper thread.
//!
//! Every thread's allocations count (the kernel helper's too), so this binary has no test
//! harness: libtest's own threads allocate now and then and would make the count noisy.

use std::sync::Arc;

use kernels::cpu::Activation;
use kernels::cpu::conv::Conv2dShape;
use midmoe_alloc_count::{CountingAllocator, all_allocations};
use models::config::ModelConfig;
use models::exec_cpu::CpuExecutor;
use models::expert::{expert_plan, expert_spec};
use models::plan::{Op, PlanBuilder};
use models::quant::{calibrate, quantize};
use models::weights::{WeightSet, deterministic_tensor};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect()
}

fn main() {
    running_plans_allocates_nothing();
    expert_runs_allocate_nothing();
    println!("no_alloc: 2 passed, 0 failed");
}

fn running_plans_allocates_nothing() {
    let conv = Conv2dShape {
        in_c: 8,
        in_h: 32,
        in_w: 32,
        out_c: 32,
        kh: 3,
        kw: 3,
        stride: 2,
        pad: 1,
    };
    let (tokens, d) = (16usize, 32usize);
    let mut b = PlanBuilder::new();
    let x = b.input("image", &[8, 32, 32]);
    let w = b
        .weight(
            "experts.0.conv.weight",
            &[32, 8, 3, 3],
            &values(conv.weight_len(), 1),
        )
        .unwrap();
    let bias = b
        .weight("experts.0.conv.bias", &[32], &values(32, 2))
        .unwrap();
    let f = b.tensor("feature", &[32, 16, 16]);
    b.push(Op::Conv2d {
        x,
        w,
        b: Some(bias),
        residual: None,
        y: f,
        shape: conv,
        act: Activation::Relu,
    })
    .unwrap();
    let p = b.tensor("pooled", &[32, 8, 8]);
    b.push(Op::MaxPool2d {
        x: f,
        y: p,
        c: 32,
        h: 16,
        w: 16,
        k: 3,
        stride: 2,
        pad: 1,
    })
    .unwrap();
    let g = b.tensor("gap", &[32]);
    b.push(Op::GlobalAvgPool {
        x: p,
        y: g,
        c: 32,
        hw: 64,
    })
    .unwrap();
    let t_in = b.input("tokens", &[tokens, d]);
    let gamma = b.weight("ln.weight", &[d], &vec![1.0; d]).unwrap();
    let beta = b.weight("ln.bias", &[d], &vec![0.0; d]).unwrap();
    let n = b.tensor("normed", &[tokens, d]);
    b.push(Op::LayerNorm {
        x: t_in,
        gamma,
        beta,
        y: n,
        rows: tokens,
        d,
        eps: 1e-5,
    })
    .unwrap();
    let wq = b.weight("q.weight", &[d, d], &values(d * d, 3)).unwrap();
    let q = b.tensor("q", &[tokens, d]);
    b.push(Op::Linear {
        x: n,
        w: wq,
        b: None,
        y: q,
        rows: tokens,
        inp: d,
        out: d,
        act: Activation::Gelu,
    })
    .unwrap();
    let a = b.tensor("attn", &[tokens, d]);
    b.push(Op::Attention {
        q,
        k: n,
        v: n,
        y: a,
        lq: tokens,
        lk: tokens,
        d,
        heads: 4,
    })
    .unwrap();
    let r = b.tensor("res", &[tokens, d]);
    b.push(Op::Add { a, b: t_in, y: r }).unwrap();
    let r2 = b.tensor("res2", &[tokens, d]);
    b.push(Op::AddRow {
        x: r,
        row: g,
        y: r2,
        d,
    })
    .unwrap();
    let row = b.tensor("row", &[d]);
    b.push(Op::Slice {
        x: r2,
        y: row,
        start: d,
    })
    .unwrap();
    let out = b.tensor("out", &[d * 2]);
    b.push(Op::Concat {
        parts: vec![row, g],
        y: out,
    })
    .unwrap();
    b.output("out", out);
    let plan = Arc::new(b.finish());
    let inputs = vec![
        ("image".to_owned(), values(8 * 32 * 32, 4)),
        ("tokens".to_owned(), values(tokens * d, 5)),
    ];
    let cal = calibrate(&plan, std::slice::from_ref(&inputs)).unwrap();
    let int8_plan = Arc::new(quantize(&plan, &cal, |t| t.name.starts_with("experts.")).unwrap());

    for plan in [plan, int8_plan] {
        let mut ex = CpuExecutor::new(plan);
        for (name, v) in &inputs {
            ex.set_input(name, v).unwrap();
        }
        ex.run(); // warm-up: the kernel helper thread starts on first use
        let before = all_allocations();
        for _ in 0..50 {
            for (name, v) in &inputs {
                ex.set_input(name, v).unwrap();
            }
            ex.run();
        }
        let after = all_allocations();
        assert_eq!(after - before, 0, "allocations during 50 runs after load");
        // The inputs resolved once, as the policy sets them on every observation.
        let ids: Vec<_> = inputs
            .iter()
            .map(|(name, v)| (ex.plan().find_input(name).unwrap(), v))
            .collect();
        let before = all_allocations();
        for _ in 0..50 {
            for &(id, v) in &ids {
                ex.set_input_id(id, v).unwrap();
            }
            ex.run();
        }
        let after = all_allocations();
        assert_eq!(
            after - before,
            0,
            "allocations during 50 runs, inputs set by id"
        );
        assert!(ex.output("out").unwrap().iter().all(|v| v.is_finite()));
    }

    // The counter counts (a control, so the test can fail).
    let before = all_allocations();
    let v = std::hint::black_box(vec![1u8; 16]);
    assert!(all_allocations() > before && v.len() == 16);
}

/// After load, running each tiny expert (trunk, pooling, heads) allocates nothing.
fn expert_runs_allocate_nothing() {
    let cfg = ModelConfig::load("tiny").unwrap();
    let d = cfg.transformer.d_model;
    for e in &cfg.experts {
        let ws = WeightSet::deterministic(&expert_spec(e, d, ""));
        let plan = expert_plan(e, d, &ws, "").unwrap();
        let image = deterministic_tensor("input", &[3, e.height, e.width]);
        let mut ex = CpuExecutor::new(plan);
        ex.set_input("image", &image).unwrap();
        ex.run(); // warm-up: starts the kernel helper thread, detects the ISA
        // No harness threads here (see the file's doc), so every round must be clean: a
        // one-off allocation (e.g. a lazily built thread handle) is a bug too.
        let rounds: Vec<u64> = (0..3)
            .map(|_| {
                let before = all_allocations();
                for _ in 0..20 {
                    ex.set_input("image", &image).unwrap();
                    ex.run();
                }
                all_allocations() - before
            })
            .collect();
        assert!(
            rounds.iter().all(|&n| n == 0),
            "{:?} expert: allocations per round of 20 runs: {rounds:?}",
            e.kind
        );
    }
}
