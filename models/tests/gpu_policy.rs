//! The whole `tiny` policy on wgpu — experts, observation (camera trunks, encoder, fusion,
//! K/V) and the full DDIM loop in one submit — against the same policy on the CPU, on
//! whatever adapter exists (lavapipe in CI; `MIDMOE_REQUIRE_GPU=1` makes a missing one fail):
//! actions and expert outputs within 1e-3 of their scale, f32 and int8 alike.

use kernels::gpu::testing;
use models::config::ModelConfig;
use models::exec::BackendKind;
use models::policy::{Frame, ObservationStage, Policy, PolicyError, policy_spec};
use models::weights::{WeightSet, deterministic_u8};

const H: usize = 40;
const W: usize = 48;

fn frames(seed: usize, n: usize) -> Vec<Vec<u8>> {
    (0..n)
        .map(|c| deterministic_u8(&format!("gpu_policy.{seed}.{c}"), H * W * 3))
        .collect()
}

fn views(f: &[Vec<u8>]) -> Vec<Frame<'_>> {
    f.iter()
        .map(|d| Frame {
            data: d,
            height: H,
            width: W,
        })
        .collect()
}

fn assert_close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0f32, |m, (g, w)| m.max((g - w).abs()));
    eprintln!("{what}: max error {err:.2e} (scale {scale:.3})");
    assert!(
        err <= 1e-3 * scale,
        "{what}: max error {err} (scale {scale})"
    );
}

fn check(cfg: &ModelConfig, what: &str) {
    let Some(ctx) = testing::shared_arc() else {
        return;
    };
    let ws = WeightSet::deterministic(&policy_spec(cfg).unwrap());
    let cal = frames(0, cfg.cameras.count);
    let cal = [views(&cal)];
    let mut cpu = Policy::new(cfg, &ws, &cal, 3).unwrap();
    let mut gpu = Policy::new(cfg, &ws, &cal, 3).unwrap().to_gpu(ctx).unwrap();
    assert_eq!(cpu.backend(), BackendKind::Cpu);
    assert_eq!(gpu.backend(), BackendKind::Wgpu);
    let qpos: Vec<f32> = (0..cfg.action.dim).map(|i| 0.1 * i as f32 - 0.5).collect();
    let n = cfg.action.chunk * cfg.action.dim;
    for round in 1..3 {
        let f = frames(round, cfg.cameras.count);
        let f = views(&f);
        let (mut a, mut b) = (vec![0f32; n], vec![0f32; n]);
        cpu.infer(&f, &qpos, &mut a).unwrap();
        gpu.infer(&f, &qpos, &mut b).unwrap();
        for j in 0..cfg.experts.len() {
            let (ce, ge) = (cpu.expert(j).unwrap(), gpu.expert(j).unwrap());
            for out in ["embed", "head"] {
                let (c, g) = (ce.output(out).unwrap(), ge.output(out).unwrap());
                assert_close(g, c, &format!("{what} round {round}: expert {j} {out}"));
            }
        }
        assert_close(&b, &a, &format!("{what} round {round}: actions"));
        assert!(b.iter().any(|v| *v != 0.0));
    }
}

#[test]
fn tiny_policy_on_wgpu_equals_the_cpu() {
    check(&ModelConfig::load("tiny").unwrap(), "tiny f32");
}

#[test]
fn tiny_policy_with_int8_experts_and_trunks_on_wgpu_equals_the_cpu() {
    let mut cfg = ModelConfig::load("tiny").unwrap();
    for e in &mut cfg.experts {
        e.int8 = true;
    }
    cfg.cameras.int8_trunks = true;
    check(&cfg, "tiny int8");
}

/// The runtime's view of a device head: the observation is one submit (one `Encoder`
/// stage), the DDIM loop reports once, and what only the CPU can do is a typed error.
#[test]
fn a_device_head_reports_its_stages_and_refuses_cpu_only_calls() {
    let Some(ctx) = testing::shared_arc() else {
        return;
    };
    let cfg = ModelConfig::load("tiny").unwrap();
    let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
    let parts = Policy::new(&cfg, &ws, &[], 1)
        .unwrap()
        .to_gpu(ctx)
        .unwrap()
        .into_parts();
    let mut head = parts.head;
    let mut stages = Vec::new();
    head.run_observation_staged(|s| stages.push(s)).unwrap();
    assert_eq!(stages, [ObservationStage::Encoder, ObservationStage::Done]);
    let mut sample = vec![0.5f32; cfg.action.chunk * cfg.action.dim];
    let mut steps = Vec::new();
    head.sample_observed(&mut sample, |k| steps.push(k))
        .unwrap();
    assert_eq!(steps, [cfg.diffusion.inference_steps - 1]);
    let mut out = vec![0f32; sample.len()];
    let e = head.denoise_step(&sample, 10, &mut out).unwrap_err();
    assert!(matches!(e, PolicyError::OnDevice(_)), "{e}");
    let e = head.quantize_trunks(&[]).unwrap_err();
    assert!(matches!(e, PolicyError::OnDevice(_)), "{e}");
    let mut short = vec![0f32; 3];
    assert!(
        head.sample(&mut short).is_err(),
        "a sample of the wrong length"
    );
}
