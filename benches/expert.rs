//! The compact expert (ResNet-18, base_width 64, 3×120×160, 2 threads): trunk, pool, head
//! and embed on the CPU executor, f32 and int8 (calibrated on two deterministic images).
//! Compare with ONNX Runtime and PyTorch on the same machine:
//! `scripts/bench/expert_vs_ort.sh` (which runs this and `scripts/bench/ort_resnet18.py`).
//!
//! Before criterion, prints the per-stage medians and minima (conv1+maxpool, layer1..4, pool+heads) of
//! `STAGE_RUNS` observed runs as `stage <precision> <name> <median ms> <min ms>` lines, then
//! `wall <precision> <median> <p10> <p90>` of as many whole runs (`MIDMOE_OPS=1` also prints
//! each op's median as `op` lines).
//!
//! `cargo bench --bench expert` (`MIDMOE_ISA=avx512|avxvnni|avx2|portable` caps the kernels,
//! `MIDMOE_KERNELS=fixed|FORM` replaces the measured choice,
//! `MIDMOE_THREADS=1` runs on one thread; `-- f32` or `-- int8` picks one).

use std::sync::Arc;
use std::time::Instant;

use criterion::{Criterion, criterion_group, criterion_main};
use models::config::ModelConfig;
use models::exec_cpu::CpuExecutor;
use models::expert::{expert_plan, expert_spec};
use models::plan::{Op, Plan};
use models::quant::calibrate;
use models::weights::{WeightSet, deterministic_tensor};

const STAGE_RUNS: usize = 100;
const STAGES: [&str; 6] = ["stem", "layer1", "layer2", "layer3", "layer4", "heads"];

/// Stage of op `op`: by the name of the tensor it writes (`conv1`, `maxpool`, `layerN.…`).
fn stage_of(plan: &Plan, op: &Op) -> usize {
    let name = &plan.tensor(op.output()).name;
    (1..=4)
        .find(|l| name.contains(&format!("layer{l}.")))
        .unwrap_or(if name.contains("conv1") || name.contains("maxpool") {
            0
        } else {
            5
        })
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Per-stage medians (ms) of `STAGE_RUNS` runs, timed between the observer's calls.
fn print_stages(label: &str, plan: &Plan, ex: &mut CpuExecutor) {
    let stage: Vec<usize> = plan.ops.iter().map(|op| stage_of(plan, op)).collect();
    let mut runs = vec![[0f64; STAGES.len()]; STAGE_RUNS];
    for run in runs.iter_mut() {
        let mut last: Option<(usize, Instant)> = None;
        ex.run_observed(|i, _, _| {
            let now = Instant::now();
            if let Some((j, t)) = last {
                run[stage[j]] += (now - t).as_secs_f64() * 1e3;
            }
            last = Some((i, now));
        });
        if let Some((j, t)) = last {
            run[stage[j]] += t.elapsed().as_secs_f64() * 1e3;
        }
    }
    // Median, then the minimum: on a shared machine the fastest run is the least disturbed.
    for (s, name) in STAGES.iter().enumerate() {
        let mut v: Vec<f64> = runs.iter().map(|r| r[s]).collect();
        println!("stage {label} {name} {:.3} {:.3}", median(&mut v), v[0]);
    }
    if std::env::var("MIDMOE_OPS").is_ok() {
        let mut per_op = vec![Vec::with_capacity(STAGE_RUNS); plan.ops.len()];
        for _ in 0..STAGE_RUNS {
            let mut last: Option<(usize, Instant)> = None;
            ex.run_observed(|i, _, _| {
                let now = Instant::now();
                if let Some((j, t)) = last {
                    per_op[j].push((now - t).as_secs_f64() * 1e3);
                }
                last = Some((i, now));
            });
            if let Some((j, t)) = last {
                per_op[j].push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        for (op, v) in plan.ops.iter().zip(per_op.iter_mut()) {
            let kind = format!("{op:?}");
            let kind = kind.split([' ', '{']).next().unwrap_or("").to_owned();
            let shape = match op {
                Op::Conv2d { shape, .. } | Op::Conv2dInt8 { shape, .. } => format!(
                    "{}x{}x{}->{} k{} s{}",
                    shape.in_c, shape.in_h, shape.in_w, shape.out_c, shape.kh, shape.stride
                ),
                _ => String::new(),
            };
            println!(
                "op {label} {:<28} {kind:<14} {shape:<26} {:.3}",
                plan.tensor(op.output()).name,
                median(v)
            );
        }
    }
    let mut total: Vec<f64> = runs.iter().map(|r| r.iter().sum()).collect();
    println!(
        "stage {label} total {:.3} {:.3}",
        median(&mut total),
        total[0]
    );
}

/// Median, p10 and p90 (ms) of `STAGE_RUNS` whole runs: the figure `expert_vs_ort.sh`
/// sets beside ONNX Runtime's median (criterion's estimate is a mean, which a shared
/// machine's bursts pull up).
fn print_wall(label: &str, ex: &mut CpuExecutor) {
    let mut v: Vec<f64> = (0..STAGE_RUNS)
        .map(|_| {
            let t = Instant::now();
            ex.run();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((p * v.len() as f64) as usize).min(v.len() - 1)];
    println!("wall {label} {:.3} {:.3} {:.3}", q(0.5), q(0.1), q(0.9));
}

fn expert(c: &mut Criterion) {
    // As `midmoe run` builds it: each conv's form timed on this CPU, int8 only where it
    // pays (`MIDMOE_KERNELS=fixed` or a form's name for the built-in rules or one form).
    let how = std::env::var("MIDMOE_KERNELS").unwrap_or_else(|_| "measure".into());
    let selection =
        models::tuning::Selection::parse(&how).expect("MIDMOE_KERNELS: measure, fixed or a form");
    let tuning = models::tuning::KernelTuning::new(selection);
    let cfg = ModelConfig::load("compact").expect("built-in config");
    let mut e = cfg.experts[0];
    e.int8 = false;
    let d = cfg.transformer.d_model;
    let ws = WeightSet::deterministic(&expert_spec(&e, d, ""));
    let plan = expert_plan(&e, d, &ws, "").expect("plan");
    let image = deterministic_tensor("input", &[3, e.height, e.width]);
    let samples: Vec<Vec<(String, Vec<f32>)>> = (0..2)
        .map(|i| {
            let x = deterministic_tensor(&format!("calibration.{i}"), &[3, e.height, e.width]);
            vec![("image".to_owned(), x)]
        })
        .collect();
    let cal = calibrate(&plan, &samples).expect("calibration");
    let int8_plan =
        Arc::new(models::quant::quantize_tuned(&plan, &cal, |_| true, &tuning).expect("quantise"));
    eprintln!(
        "compact expert: {:.2} GMAC, arena {} KiB, weights {} MiB, isa {:?}, 1 thread {}",
        plan.macs() as f64 / 1e9,
        plan.arena_bytes() / 1024,
        plan.weight_bytes() >> 20,
        kernels::cpu::sgemm::Isa::detect(),
        kernels::cpu::conv::single_threaded(),
    );
    eprintln!(
        "kernels ({how}, ISA {}): {}; int8 plan: {} of {} convs int8",
        kernels::cpu::isa::caps().tier(),
        models::tuning::summary(&tuning.choices()),
        int8_plan
            .ops
            .iter()
            .filter(|op| matches!(op, Op::Conv2dInt8 { .. }))
            .count(),
        plan.ops
            .iter()
            .filter(|op| matches!(op, Op::Conv2d { .. }))
            .count(),
    );
    let mut g = c.benchmark_group("expert");
    g.sample_size(60);
    for (label, p) in [("f32", &plan), ("int8", &int8_plan)] {
        let mut ex = CpuExecutor::tuned(Arc::clone(p), &tuning);
        ex.set_input("image", &image).expect("input");
        ex.run();
        print_stages(label, p, &mut ex);
        print_wall(label, &mut ex);
        g.bench_function(format!("compact_resnet18_{label}_120x160"), |b| {
            b.iter(|| ex.run())
        });
    }
    g.finish();
}

criterion_group!(benches, expert);
criterion_main!(benches);
