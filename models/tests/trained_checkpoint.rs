//! The committed trained checkpoints (checkpoints/sim-lift, docs/training.md) from the
//! Rust side: they load with their own config and statistics, midmoe's de-normalised
//! actions equal PyTorch's on held-out recorded frames, and the int8 experts stay close to
//! f32 on those frames.

use std::path::{Path, PathBuf};

use models::checkpoint::{self, Loaded};
use models::config::ModelConfig;
use models::frame::frame_views;
use models::npy::NpyArray;
use models::policy::{Frame, Policy};
use models::quant::measure_int8_expert;

fn dir(variant: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../checkpoints/sim-lift")
        .join(variant)
}

fn load(variant: &str) -> Loaded {
    checkpoint::load(None, Some(&dir(variant).join("policy.safetensors")))
        .unwrap_or_else(|e| panic!("{variant}: {e}"))
}

fn npy(path: &Path) -> NpyArray {
    NpyArray::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Observations from `[cameras, H, W, 3]` or `[K, cameras, H, W, 3]` uint8 arrays.
fn frame_sets(a: &NpyArray) -> Vec<Vec<(Vec<u8>, usize, usize)>> {
    let s = &a.shape;
    let (h, w) = (s[s.len() - 3], s[s.len() - 2]);
    let cams = s[s.len() - 4];
    a.to_u8()
        .unwrap()
        .chunks_exact(cams * h * w * 3)
        .map(|set| {
            set.chunks_exact(h * w * 3)
                .map(|f| (f.to_vec(), h, w))
                .collect()
        })
        .collect()
}

/// The config with every plan in f32 (int8 is a deployment choice the checkpoint allows).
fn all_f32(cfg: &ModelConfig) -> ModelConfig {
    let mut c = cfg.clone();
    c.cameras.int8_trunks = false;
    for e in &mut c.experts {
        e.int8 = false;
    }
    c
}

/// A checkpoint loads with its own config and trained statistics, and refuses another model.
fn loads_with_its_config_and_statistics(variant: &str, experts: usize) {
    let l = load(variant);
    assert_eq!(l.config.experts.len(), experts, "{variant}");
    assert!(l.provenance.policy_trained(), "{variant}");
    let summary = l.provenance.summary().unwrap();
    assert!(summary.contains("lift"), "{variant}: {summary}");
    let policy = Policy::new(&all_f32(&l.config), &l.weights, &[], 0).unwrap();
    let n = policy.head().normalization();
    assert!(!n.is_identity(), "{variant}: trained statistics");
    // The left arm holds still in every lift demonstration: the scale floor.
    assert!(
        n.action.scale()[..6].iter().all(|s| *s == 1e-2),
        "{variant}"
    );
    let err = checkpoint::load(
        Some("compact"),
        Some(&dir(variant).join("policy.safetensors")),
    )
    .unwrap_err();
    let text = format!("{err}: {}", std::error::Error::source(&err).unwrap());
    assert!(text.contains("trained for model"), "{text}");
}

#[test]
fn the_moe_checkpoint_loads_with_its_config_and_statistics() {
    loads_with_its_config_and_statistics("moe", 4);
}

#[test]
fn the_no_experts_checkpoint_loads_with_its_config_and_statistics() {
    loads_with_its_config_and_statistics("no-experts", 0);
}

#[test]
fn denormalised_actions_equal_pytorch_on_held_out_recorded_frames() {
    let l = load("moe");
    let cfg = all_f32(&l.config);
    let mut policy = Policy::new(&cfg, &l.weights, &[], 0).unwrap();
    let par = dir("moe").join("parity");
    let sets = frame_sets(&npy(&par.join("frames.npy")));
    let qpos = npy(&par.join("qpos.npy")).to_f32().unwrap();
    let noise = npy(&par.join("noise.npy")).to_f32().unwrap();
    let want = npy(&par.join("actions.npy")).to_f32().unwrap();
    let (q, n) = (qpos.len() / sets.len(), noise.len() / sets.len());
    let mut worst = 0f32;
    for (k, set) in sets.iter().enumerate() {
        policy
            .observe(&frame_views(set), &qpos[k * q..(k + 1) * q])
            .unwrap();
        let mut actions = noise[k * n..(k + 1) * n].to_vec();
        policy.sample(&mut actions).unwrap();
        for (a, b) in actions.iter().zip(&want[k * n..(k + 1) * n]) {
            worst = worst.max((a - b).abs());
        }
    }
    eprintln!("worst |midmoe - PyTorch| = {worst}");
    assert!(worst <= 1e-4, "worst |midmoe - PyTorch| = {worst} rad");
    // Not a trivial agreement: the chunks move the right arm (joint units, de-normalised).
    let spread = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(spread > 0.5, "{spread}");
}

/// The bounds docs/training.md quotes for `midmoe quantize` on the committed frames (8
/// training frames to calibrate, 3 held-out to measure): per expert, the worst embedding
/// cosine and the worst decoded value's error — pixels of a 96×128 frame for the box and
/// the traces' points, metres for the grasp (and a trace point's depth, when larger).
const INT8_BOUNDS: [(&str, f32, f32); 4] = [
    ("bbox2d", 0.9999, 0.3),
    ("grasp", 0.9999, 0.01),
    ("trace2d", 0.9998, 0.4),
    ("trace_depth", 0.9996, 1.0),
];

#[test]
fn int8_experts_stay_close_to_f32_on_held_out_recorded_frames() {
    let l = load("moe");
    let cal = dir("moe").join("calibration");
    let read = |prefix: &str| -> Vec<Vec<(Vec<u8>, usize, usize)>> {
        let mut names: Vec<PathBuf> = std::fs::read_dir(&cal)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| {
                p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with(prefix))
            })
            .collect();
        names.sort();
        names.iter().flat_map(|p| frame_sets(&npy(p))).collect()
    };
    let (train, held) = (read("train_"), read("held_"));
    assert_eq!((train.len(), held.len()), (8, 3));
    let train_v: Vec<Vec<Frame<'_>>> = train.iter().map(|s| frame_views(s)).collect();
    let held_v: Vec<Vec<Frame<'_>>> = held.iter().map(|s| frame_views(s)).collect();
    for (j, e) in l.config.experts.iter().enumerate() {
        let (kind, min_cosine, max_error) = INT8_BOUNDS[j];
        assert_eq!(e.kind.name(), kind);
        let m = measure_int8_expert(&l.config, &l.weights, j, &train_v, &held_v).unwrap();
        assert!(m.convs > 0);
        assert!(
            m.worst_cosine >= min_cosine && m.worst_error <= max_error,
            "{kind}: cosine {} error {}",
            m.worst_cosine,
            m.worst_error
        );
    }
}

/// On wgpu (lavapipe in CI) the trained policy gives the CPU's de-normalised actions: the
/// statistics apply on the device path too.
#[cfg(feature = "gpu")]
#[test]
fn the_trained_policy_on_wgpu_equals_the_cpu() {
    let Some(ctx) = kernels::gpu::testing::shared_arc() else {
        return;
    };
    let l = load("moe");
    let cfg = all_f32(&l.config);
    let mut cpu = Policy::new(&cfg, &l.weights, &[], 0).unwrap();
    let mut gpu = Policy::new(&cfg, &l.weights, &[], 0)
        .unwrap()
        .to_gpu(ctx)
        .unwrap();
    let par = dir("moe").join("parity");
    let sets = frame_sets(&npy(&par.join("frames.npy")));
    let qpos = npy(&par.join("qpos.npy")).to_f32().unwrap();
    let noise = npy(&par.join("noise.npy")).to_f32().unwrap();
    let (q, n) = (qpos.len() / sets.len(), noise.len() / sets.len());
    let set = &sets[1];
    let (mut a, mut b) = (noise[n..2 * n].to_vec(), noise[n..2 * n].to_vec());
    for (p, out) in [(&mut cpu, &mut a), (&mut gpu, &mut b)] {
        p.observe(&frame_views(set), &qpos[q..2 * q]).unwrap();
        p.sample(out).unwrap();
    }
    let worst = a
        .iter()
        .zip(&b)
        .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    assert!(worst <= 1e-3, "worst |wgpu - cpu| = {worst} rad");
}
