//! The `compact` policy's modules as the run time runs them (criterion; the same-run sgemm
//! peer and the work figures are in `benches/policy.rs`):
//!
//! - each expert, int8 (calibrated on the bench's own frames, as `midmoe run` calibrates
//!   at start-up): preprocessing of its 480×640 camera frame to 3×120×160 + the ResNet-18
//!   + heads, exactly what an expert thread does per run;
//! - the observation plan: 4 int8 camera trunks + the encoder + fusion + the per-layer K/V
//!   of M, from preprocessed images and the experts' embeddings;
//! - one denoise step on the cached K/V, and the 10-step DDIM loop;
//! - the whole policy inference (preprocessing, experts, observation, DDIM) from 4 frames.
//!
//! `cargo bench --bench policy_modules` (`MIDMOE_THREADS=1` keeps the kernels on one
//! thread; `-- expert` or `-- policy` picks a group).

use std::hint::black_box;
use std::time::Duration;

use criterion::{
    BenchmarkGroup, Criterion, criterion_group, criterion_main, measurement::WallTime,
};
use models::config::ModelConfig;
use models::policy::{Frame, Policy, policy_spec, preprocess_camera};
use models::weights::{WeightSet, deterministic_tensor, deterministic_u8};

const FRAME_H: usize = 480;
const FRAME_W: usize = 640;

fn group<'a>(c: &'a mut Criterion, name: &str, seconds: u64) -> BenchmarkGroup<'a, WallTime> {
    let mut g = c.benchmark_group(name);
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(seconds));
    g
}

fn modules(c: &mut Criterion) {
    let cfg = ModelConfig::load("compact").expect("built-in config");
    let ws = WeightSet::deterministic(&policy_spec(&cfg).expect("spec"));
    let data: Vec<Vec<u8>> = (0..cfg.cameras.count)
        .map(|i| deterministic_u8(&format!("bench.camera.{i}"), FRAME_H * FRAME_W * 3))
        .collect();
    let frames: Vec<Frame<'_>> = data
        .iter()
        .map(|d| Frame {
            data: d,
            height: FRAME_H,
            width: FRAME_W,
        })
        .collect();
    let qpos = vec![0f32; cfg.action.dim];
    let mut actions = vec![0f32; cfg.action.chunk * cfg.action.dim];
    let mut policy =
        Policy::new(&cfg, &ws, std::slice::from_ref(&frames), 0).expect("compact policy");

    let mut g = group(c, "policy", 8);
    g.bench_function(
        "whole_infer_4_cameras_480x640_4_int8_experts_10_ddim_steps",
        |b| {
            b.iter(|| {
                policy.infer(&frames, &qpos, &mut actions).expect("infer");
                black_box(&actions);
            })
        },
    );
    g.finish();

    let mut parts = policy.into_parts();
    let mut g = group(c, "expert", 3);
    for (j, (runner, e)) in parts.experts.iter_mut().zip(&cfg.experts).enumerate() {
        let frame = frames[runner.camera()];
        let precision = if e.int8 { "int8" } else { "f32" };
        let id = format!(
            "expert{j}_{}_{precision}_{}x{}_from_480x640",
            e.kind.name(),
            e.height,
            e.width
        );
        g.bench_function(id, |b| {
            b.iter(|| {
                runner.run(&frame).expect("expert");
                black_box(runner.embed());
            })
        });
    }
    g.finish();

    let (h, w) = (cfg.cameras.height, cfg.cameras.width);
    let images: Vec<Vec<f32>> = frames
        .iter()
        .map(|f| {
            let mut x = vec![0f32; 3 * h * w];
            preprocess_camera(f, &cfg, &mut x).expect("preprocess");
            x
        })
        .collect();
    let image_refs: Vec<&[f32]> = images.iter().map(Vec::as_slice).collect();
    let embed_refs: Vec<&[f32]> = parts.experts.iter().map(|e| e.embed()).collect();
    let head = &mut parts.head;
    let noise = deterministic_tensor("bench.noise", &[cfg.action.chunk, cfg.action.dim]);
    let mut eps = vec![0f32; noise.len()];
    let steps = head.scheduler().timesteps().len();
    let mut g = group(c, "policy_head", 3);
    let trunks = if cfg.cameras.int8_trunks {
        "int8"
    } else {
        "f32"
    };
    g.bench_function(
        format!(
            "observation_{}_{trunks}_trunks_{h}x{w}_encoder_fusion_kv",
            cfg.cameras.count
        ),
        |b| {
            b.iter(|| {
                head.observe(&image_refs, &embed_refs, &qpos)
                    .expect("observe")
            })
        },
    );
    let t = head.scheduler().timesteps()[0];
    g.bench_function(
        format!(
            "denoise_step_cached_kv_chunk{}x{}",
            cfg.action.chunk, cfg.action.dim
        ),
        |b| {
            b.iter(|| {
                head.denoise_step(&noise, t, &mut eps).expect("step");
                black_box(&eps);
            })
        },
    );
    g.bench_function(format!("ddim_loop_{steps}_steps_cached_kv"), |b| {
        b.iter(|| {
            actions.copy_from_slice(&noise);
            head.sample(&mut actions).expect("ddim");
            black_box(&actions);
        })
    });
    g.finish();
}

criterion_group!(benches, modules);
criterion_main!(benches);
