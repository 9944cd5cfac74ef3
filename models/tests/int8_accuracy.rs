//! int8 experts against f32 on held-out images: the compact expert (ResNet-18, 120×160) with
//! deterministic weights, calibrated on 4 images, compared on 3 others — the embedding's
//! cosine (goal ≥ 0.999) and the decoded box / trace points in pixels at 640×480 (goal ≤ 1 px).
//! Asserted tighter, with margin over what is measured (the same on AVX-512, AVX2 and the
//! portable kernels): embedding cosine ≥ 0.9999 (worst 0.999988), points ≤ 0.5 px (worst
//! 0.16–0.20 px), camera tokens and M ≥ 0.9995 (worst 0.99989).

use std::sync::Arc;

use kernels::cpu::image::{ResizeShape, resize_normalize};
use models::config::{ModelConfig, RepresentationKind};
use models::exec_cpu::CpuExecutor;
use models::expert::{expert_plan, expert_spec};
use models::quant::{calibrate, quantize};
use models::representation::Representation;
use models::weights::{WeightSet, deterministic_u8};

/// A smooth synthetic camera frame (gradients and a bright square), like a scene rather than
/// noise, so that calibration ranges mean something.
fn frame(i: usize, h: usize, w: usize) -> Vec<u8> {
    let noise = deterministic_u8(&format!("int8.frame.{i}"), h * w * 3);
    let (cy, cx) = ((h / 4 + i * 37) % h, (w / 3 + i * 53) % w);
    let mut out = vec![0u8; h * w * 3];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let inside = y.abs_diff(cy) < h / 8 && x.abs_diff(cx) < w / 8;
                let base = ((x * 255 / w + y * 128 / h + c * 60 + i * 30) % 256) as u8;
                let v = if inside { 230 } else { base };
                let idx = (y * w + x) * 3 + c;
                out[idx] = v.saturating_add(noise[idx] / 16);
            }
        }
    }
    out
}

fn points(rep: &Representation) -> Vec<(f32, f32)> {
    match rep {
        Representation::BoundingBox2D(b) => vec![(b.min.x, b.min.y), (b.max.x, b.max.y)],
        Representation::Trace2D(t) => t.points.iter().map(|p| (p.x, p.y)).collect(),
        _ => Vec::new(),
    }
}

#[test]
fn int8_expert_tracks_f32_on_held_out_images() {
    let cfg = ModelConfig::load("compact").unwrap();
    let d = cfg.transformer.d_model;
    let (h, w) = (480, 640);
    let mut worst_cos = 1.0f32;
    let mut worst_px = 0.0f32;
    for (j, e) in cfg.experts.iter().enumerate().filter(|(_, e)| {
        matches!(
            e.kind,
            RepresentationKind::Bbox2d | RepresentationKind::Trace2d
        )
    }) {
        let prefix = format!("experts.{j}.");
        let ws = WeightSet::deterministic(&expert_spec(e, d, &prefix));
        let plan = expert_plan(e, d, &ws, &prefix).unwrap();
        let shape = ResizeShape {
            src_h: h,
            src_w: w,
            dst_h: e.height,
            dst_w: e.width,
        };
        let image = |i: usize| {
            let mut x = vec![0f32; 3 * e.height * e.width];
            resize_normalize(
                &shape,
                &frame(i, h, w),
                cfg.cameras.mean,
                cfg.cameras.std,
                &mut x,
            );
            vec![("image".to_owned(), x)]
        };
        let cal = calibrate(&plan, &(0..4).map(image).collect::<Vec<_>>()).unwrap();
        let q = Arc::new(quantize(&plan, &cal, |_| true).unwrap());
        let (mut f32_ex, mut int8_ex) = (CpuExecutor::new(Arc::clone(&plan)), CpuExecutor::new(q));
        for i in 10..13 {
            let input = image(i);
            for ex in [&mut f32_ex, &mut int8_ex] {
                ex.set_input("image", &input[0].1).unwrap();
                ex.run();
            }
            let (a, b) = (
                f32_ex.output("embed").unwrap(),
                int8_ex.output("embed").unwrap(),
            );
            let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
            let cos = dot / (norm(a) * norm(b)).max(1e-12);
            worst_cos = worst_cos.min(cos);
            let decode = |ex: &CpuExecutor| {
                Representation::decode(e.kind, ex.output("head").unwrap(), w as f32, h as f32)
                    .unwrap()
            };
            let (pf, pi) = (points(&decode(&f32_ex)), points(&decode(&int8_ex)));
            for ((x0, y0), (x1, y1)) in pf.iter().zip(&pi) {
                worst_px = worst_px.max((x0 - x1).abs().max((y0 - y1).abs()));
            }
        }
    }
    eprintln!(
        "int8 vs f32 on held-out images: worst embedding cosine {worst_cos:.6}, worst point error {worst_px:.3} px"
    );
    assert!(worst_cos >= 0.9999, "embedding cosine {worst_cos}");
    assert!(worst_px <= 0.5, "point error {worst_px} px");
}

/// int8 camera trunks (`int8_trunks`) against f32: the same policy, calibrated on 4 frame
/// sets, compared on 2 held-out ones through the observation — every camera's tokens and the
/// fused memory M.
#[test]
fn int8_camera_trunks_track_f32_on_held_out_frames() {
    use models::policy::{Frame, Policy, plans::io, policy_spec};
    let f32_cfg = ModelConfig::load("compact").unwrap();
    let mut cfg = f32_cfg.clone();
    // Only the camera trunks differ: experts f32 in both, so the comparison isolates them.
    for e in &mut cfg.experts {
        e.int8 = false;
    }
    let mut f32_cfg = cfg.clone();
    cfg.cameras.int8_trunks = true;
    f32_cfg.cameras.int8_trunks = false;
    let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
    let (h, w) = (240, 320);
    let sets: Vec<Vec<Vec<u8>>> = (0..6)
        .map(|s| (0..4).map(|c| frame(10 * s + c, h, w)).collect())
        .collect();
    fn views(set: &[Vec<u8>], h: usize, w: usize) -> Vec<Frame<'_>> {
        set.iter()
            .map(|d| Frame {
                data: d,
                height: h,
                width: w,
            })
            .collect()
    }
    let calibration: Vec<Vec<Frame<'_>>> = sets[..4].iter().map(|s| views(s, h, w)).collect();
    let mut q = Policy::new(&cfg, &ws, &calibration, 1).unwrap();
    let mut f = Policy::new(&f32_cfg, &ws, &[], 1).unwrap();
    let qpos = vec![0.1f32; cfg.action.dim];
    let mut worst = 1.0f32;
    for set in &sets[4..] {
        let frames = views(set, h, w);
        q.observe(&frames, &qpos).unwrap();
        f.observe(&frames, &qpos).unwrap();
        let mut names: Vec<String> = (0..4).map(|i| format!("camera{i}.tokens")).collect();
        names.push(io::M.to_owned());
        for name in &names {
            let a = q.head().observation().output(name).unwrap();
            let b = f.head().observation().output(name).unwrap();
            let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            let na: f32 = a.iter().map(|x| x * x).sum::<f32>().sqrt();
            let nb: f32 = b.iter().map(|x| x * x).sum::<f32>().sqrt();
            worst = worst.min(dot / (na * nb));
        }
    }
    println!("int8 camera trunks vs f32 on held-out frames: worst cosine {worst:.6}");
    assert!(worst >= 0.9995, "cosine {worst}");
}
