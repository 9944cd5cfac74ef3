//! The policy's transformer half against the PyTorch reference (models/tests/golden/tiny,
//! written by scripts/golden/make_goldens.py): tokens, encoder memory, fusion, M, one
//! denoiser output and the whole 5-step DDIM loop, for every fusion variant with goldens.
//! Inputs are the reference's own trunk feature maps and expert embeddings, so this checks
//! everything after the ResNets. Tolerance: max |Δ| ≤ 1e-4 · max |golden|.

use std::path::{Path, PathBuf};

use midmoe_alloc_count::{CountingAllocator, allocations_in};
use models::config::{Fusion, ModelConfig};
use models::npy::NpyArray;
use models::policy::{Frame, Policy, PolicyHead, plans::io};
use models::weights::WeightSet;

// Counts only the threads that opt in (tests run in parallel; only the no-allocation test
// counts its own thread).
#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/tiny")
}

fn golden(name: &str) -> Vec<f32> {
    NpyArray::read(&golden_dir().join(format!("{name}.npy")))
        .and_then(|a| a.to_f32())
        .unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// The committed reference weights, through the models' own safetensors loader.
fn weights() -> WeightSet {
    WeightSet::load(&golden_dir().join("weights.safetensors")).expect("golden weights")
}

fn assert_close(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
    let err = got
        .iter()
        .zip(want)
        .fold(0.0f32, |m, (g, w)| m.max((g - w).abs()));
    assert!(
        err <= 1e-4 * scale,
        "{what}: max |Δ| {err:e} vs scale {scale}"
    );
}

fn head(fusion: Fusion, w: &WeightSet) -> PolicyHead {
    let mut cfg = ModelConfig::load("tiny").unwrap();
    cfg.fusion = fusion;
    let mut head = PolicyHead::new(&cfg, w).unwrap();
    let feats: Vec<Vec<f32>> = (0..4).map(|i| golden(&format!("cam{i}_feature"))).collect();
    let embeds: Vec<Vec<f32>> = (0..2)
        .map(|j| golden(&format!("expert{j}_embed")))
        .collect();
    let f: Vec<&[f32]> = feats.iter().map(Vec::as_slice).collect();
    let e: Vec<&[f32]> = embeds.iter().map(Vec::as_slice).collect();
    head.observe(&f, &e, &golden("input_qpos")).unwrap();
    head
}

#[test]
fn moe_observation_decoder_and_ddim_match_pytorch() {
    let w = weights();
    let mut head = head(Fusion::Moe, &w);
    let obs = head.observation();
    assert_close(
        "proprio token",
        obs.output("proprio_token").unwrap(),
        &golden("proprio_token"),
    );
    for i in 0..4 {
        let name = format!("camera{i}.tokens");
        assert_close(
            &name,
            obs.output(&name).unwrap(),
            &golden(&format!("cam{i}_tokens")),
        );
    }
    assert_close(
        "expert tokens",
        obs.output("expert_tokens").unwrap(),
        &golden("expert_tokens"),
    );
    assert_close(
        "encoder input",
        obs.output("encoder_input").unwrap(),
        &golden("encoder_input"),
    );
    assert_close("memory", obs.output(io::MEMORY).unwrap(), &golden("memory"));
    assert_close(
        "fusion z",
        obs.output("fusion_z").unwrap(),
        &golden("fusion_z"),
    );
    assert_close(
        "fusion f",
        obs.output("fusion_f").unwrap(),
        &golden("fusion_f"),
    );
    assert_close("M", obs.output(io::M).unwrap(), &golden("M"));

    let noisy = golden("input_noisy_actions");
    let mut out = vec![0.0; noisy.len()];
    head.denoise_step(&noisy, 37, &mut out).unwrap();
    assert_close(
        "temb",
        head.denoiser().output("temb").unwrap(),
        &golden("decoder_temb"),
    );
    assert_close("decoder output", &out, &golden("decoder_out"));

    let timesteps: Vec<i64> = NpyArray::read(&golden_dir().join("ddim_timesteps.npy"))
        .unwrap()
        .to_i64()
        .unwrap();
    assert_eq!(head.scheduler().timesteps(), &timesteps[..]);
    let mut sample = noisy.clone();
    head.sample(&mut sample).unwrap();
    assert_close("final actions", &sample, &golden("ddim_final_actions"));
}

#[test]
fn concat_and_early_fusion_match_pytorch() {
    let w = weights();
    let noisy = golden("input_noisy_actions");
    for (fusion, tag) in [(Fusion::Concat, "concat"), (Fusion::Early, "early")] {
        let mut head = head(fusion, &w);
        if fusion == Fusion::Early {
            let x = head.observation().output("encoder_input").unwrap();
            assert_close("early encoder input", x, &golden("early_encoder_input"));
        }
        assert_close(
            &format!("{tag} M"),
            head.observation().output(io::M).unwrap(),
            &golden(&format!("{tag}_M")),
        );
        let mut out = vec![0.0; noisy.len()];
        head.denoise_step(&noisy, 37, &mut out).unwrap();
        assert_close(
            &format!("{tag} decoder output"),
            &out,
            &golden(&format!("{tag}_decoder_out")),
        );
    }
}

#[test]
fn sinusoid_matches_pytorch() {
    let mut s = vec![0.0; 32];
    models::transformer::timestep_sinusoid(37.0, &mut s);
    assert_close("sinusoid", &s, &golden("decoder_sinusoid"));
}

/// Each DDIM step's model output and sample, replaying the reference's own trajectory.
#[test]
fn every_ddim_step_matches_pytorch() {
    let w = weights();
    let mut head = head(Fusion::Moe, &w);
    let (outs, samples) = (golden("ddim_model_outputs"), golden("ddim_samples"));
    assert_close(
        "alphas_cumprod",
        head.scheduler().alphas_cumprod(),
        &golden("ddim_alphas_cumprod"),
    );
    let mut x = golden("input_noisy_actions");
    let n = x.len();
    for (i, t) in head
        .scheduler()
        .timesteps()
        .to_vec()
        .into_iter()
        .enumerate()
    {
        let mut eps = vec![0.0; n];
        head.denoise_step(&x, t, &mut eps).unwrap();
        assert_close(
            &format!("model output, step {i}"),
            &eps,
            &outs[i * n..(i + 1) * n],
        );
        let mut next = vec![0.0; n];
        head.scheduler()
            .step(&eps, t, &x, Default::default(), None, &mut next)
            .unwrap();
        assert_close(
            &format!("sample, step {i}"),
            &next,
            &samples[i * n..(i + 1) * n],
        );
        x = next;
    }
}

/// After construction, observing and sampling allocate nothing.
#[test]
fn observation_and_sampling_allocate_nothing() {
    let w = weights();
    let mut head = head(Fusion::Moe, &w);
    let feats: Vec<Vec<f32>> = (0..4).map(|i| golden(&format!("cam{i}_feature"))).collect();
    let embeds: Vec<Vec<f32>> = (0..2)
        .map(|j| golden(&format!("expert{j}_embed")))
        .collect();
    let f: Vec<&[f32]> = feats.iter().map(Vec::as_slice).collect();
    let e: Vec<&[f32]> = embeds.iter().map(Vec::as_slice).collect();
    let qpos = golden("input_qpos");
    let noisy = golden("input_noisy_actions");
    let mut sample = noisy.clone();
    let mut out = vec![0.0; noisy.len()];
    // `compact` too: its shapes take the kernels' two-thread paths.
    let compact = ModelConfig::load("compact").unwrap();
    let mut big = PolicyHead::new(&compact, &models::transformer::ZeroWeights).unwrap();
    let d = *big.dims();
    let big_f = vec![0.5; d.channels * d.tokens_per_camera];
    let big_e = vec![0.1; d.d];
    let (bf, be) = (vec![&big_f[..]; d.cameras], vec![&big_e[..]; d.experts]);
    let mut big_x = vec![0.2; d.chunk * d.action];
    let cfg = ModelConfig::load("tiny").unwrap();
    let ws = WeightSet::load(&golden_dir().join("weights.safetensors")).unwrap();
    let mut policy = Policy::new(&cfg, &ws, &[], 7).unwrap();
    let bytes = frames();
    let frames: Vec<Frame<'_>> = bytes
        .iter()
        .map(|b| Frame {
            data: b,
            height: 48,
            width: 64,
        })
        .collect();
    let mut actions = vec![0.0; noisy.len()];
    let allocations = allocations_in(|| {
        for _ in 0..3 {
            policy.infer(&frames, &qpos, &mut actions).unwrap();
            head.observe(&f, &e, &qpos).unwrap();
            head.denoise_step(&noisy, 37, &mut out).unwrap();
            sample.copy_from_slice(&noisy);
            head.sample(&mut sample).unwrap();
            big.observe(&bf, &be, &qpos).unwrap();
            big.sample(&mut big_x).unwrap();
        }
    });
    assert_eq!(allocations, 0);
    assert_close("final actions", &sample, &golden("ddim_final_actions"));
}

fn frames() -> Vec<Vec<u8>> {
    (0..4)
        .map(|i| {
            let a = NpyArray::read(&golden_dir().join(format!("input_camera{i}.npy"))).unwrap();
            assert_eq!(a.shape, [48, 64, 3]);
            a.to_u8().unwrap().to_vec()
        })
        .collect()
}

/// Frames (uint8 HWC) + qpos through preprocessing, the trunks, the experts, the encoder,
/// the fusion and the DDIM loop, with the committed weights loaded by `WeightSet`.
#[test]
fn whole_policy_from_frames_matches_pytorch() {
    let cfg = ModelConfig::load("tiny").unwrap();
    let ws = WeightSet::load(&golden_dir().join("weights.safetensors")).unwrap();
    let mut policy = Policy::new(&cfg, &ws, &[], 7).unwrap();
    let bytes = frames();
    let frames: Vec<Frame<'_>> = bytes
        .iter()
        .map(|b| Frame {
            data: b,
            height: 48,
            width: 64,
        })
        .collect();
    policy.observe(&frames, &golden("input_qpos")).unwrap();
    for j in 0..2 {
        let e = policy.expert(j).unwrap();
        assert_close(
            &format!("expert {j} embed"),
            e.output("embed").unwrap(),
            &golden(&format!("expert{j}_embed")),
        );
    }
    let obs = policy.head().observation();
    for i in 0..4 {
        let name = format!("camera{i}.tokens");
        assert_close(
            &name,
            obs.output(&name).unwrap(),
            &golden(&format!("cam{i}_tokens")),
        );
    }
    assert_close("memory", obs.output(io::MEMORY).unwrap(), &golden("memory"));
    assert_close("M", obs.output(io::M).unwrap(), &golden("M"));
    let mut actions = golden("input_noisy_actions");
    policy.sample(&mut actions).unwrap();
    assert_close("final actions", &actions, &golden("ddim_final_actions"));

    // Bad input is an error, not a panic.
    let short = Frame {
        data: &bytes[0][..100],
        height: 48,
        width: 64,
    };
    assert!(
        policy
            .observe(
                &[short, frames[1], frames[2], frames[3]],
                &golden("input_qpos")
            )
            .is_err()
    );
    assert!(policy.observe(&frames[..3], &golden("input_qpos")).is_err());
    let mut wrong = vec![0.0; 3];
    assert!(policy.sample(&mut wrong).is_err());
}

/// The deterministic init of every tensor the policy's plans ask for equals the reference's
/// committed weights (names, shapes and the formula are shared).
#[test]
fn deterministic_weights_equal_the_reference_checkpoint() {
    let cfg = ModelConfig::load("tiny").unwrap();
    let spec = models::policy::policy_spec(&cfg).unwrap();
    let det = WeightSet::deterministic(&spec);
    let file = WeightSet::load(&golden_dir().join("weights.safetensors")).unwrap();
    file.check(&spec).unwrap();
    for t in spec
        .iter()
        .filter(|t| !t.name.ends_with("num_batches_tracked"))
    {
        let (a, b) = (
            det.take(&t.name, &t.shape).unwrap(),
            file.take(&t.name, &t.shape).unwrap(),
        );
        assert_close(&t.name, a, b);
    }
}

/// The policy taken apart as the run time's threads run it (each expert on its own, the head
/// with the staged observation and the observed DDIM loop) gives the reference's actions,
/// and the stage callbacks see the trunks and the encoder in turn.
#[test]
fn policy_parts_match_pytorch() {
    use models::policy::{ObservationStage, preprocess_camera};
    let cfg = ModelConfig::load("tiny").unwrap();
    let ws = WeightSet::load(&golden_dir().join("weights.safetensors")).unwrap();
    let mut parts = Policy::new(&cfg, &ws, &[], 7).unwrap().into_parts();
    let bytes = frames();
    let frames: Vec<Frame<'_>> = bytes
        .iter()
        .map(|b| Frame {
            data: b,
            height: 48,
            width: 64,
        })
        .collect();
    let mut embeds = Vec::new();
    for (j, e) in parts.experts.iter_mut().enumerate() {
        e.run(&frames[e.camera()]).unwrap();
        assert_close(
            &format!("expert {j} embed"),
            e.embed(),
            &golden(&format!("expert{j}_embed")),
        );
        assert_eq!(e.head_output().len(), cfg.experts[j].kind.out_dim());
        embeds.push(e.embed().to_vec());
    }
    let mut images = vec![vec![0.0; 3 * cfg.cameras.height * cfg.cameras.width]; 4];
    for (f, img) in frames.iter().zip(&mut images) {
        preprocess_camera(f, &cfg, img).unwrap();
    }
    let head = &mut parts.head;
    for (i, img) in images.iter().enumerate() {
        head.set_observation_input(&io::camera_image(i), img)
            .unwrap();
    }
    for (j, e) in embeds.iter().enumerate() {
        head.set_observation_input(&io::expert_embed(j), e).unwrap();
    }
    head.set_observation_input(io::QPOS, &golden("input_qpos"))
        .unwrap();
    let mut stages = Vec::new();
    head.run_observation_staged(|s| stages.push(s)).unwrap();
    assert_eq!(stages.last(), Some(&ObservationStage::Done));
    // Each camera's trunk, then its token projection: trunk/encoder alternate per camera.
    let trunks = stages
        .iter()
        .filter(|s| **s == ObservationStage::Trunks)
        .count();
    assert_eq!(trunks, 4, "{stages:?}");
    let mut actions = golden("input_noisy_actions");
    let mut steps = Vec::new();
    head.sample_observed(&mut actions, |k| steps.push(k))
        .unwrap();
    assert_eq!(
        steps,
        (0..cfg.diffusion.inference_steps).collect::<Vec<_>>()
    );
    assert_close("final actions", &actions, &golden("ddim_final_actions"));
}
