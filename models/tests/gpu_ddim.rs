//! The DDIM loop's device kernels against the CPU: `kernels::gpu::ops::ddim`'s step equals
//! `DdimScheduler::step` (every prediction type, clipping on and off, the clipped-output
//! variant, eta > 0 with noise) and its timestep embedding equals
//! `transformer::timestep_sinusoid`. On lavapipe in CI; skipped loudly without an adapter.

use kernels::gpu::ops::ddim::{
    DdimPrediction, DdimStep, DdimStepParams, ENTRY_EMBEDDING, ENTRY_STEP, EmbeddingParams, WGSL,
    dispatch_embedding, dispatch_step, timestep_frequencies,
};
use kernels::gpu::testing::{self, random};
use kernels::gpu::{GpuContext, f32_words, words_f32};
use models::ddim::{DdimConfig, DdimScheduler, PredictionType, StepOptions};
use models::transformer::timestep_sinusoid;

const SENTINEL: u32 = 0x7FC0_BEEF;

/// `|got − want| ≤ tol · max(|want|∞, 1)` everywhere.
fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}");
    let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tol * scale, "{what} [{i}]: {g} vs {w}");
    }
}

fn prediction(p: PredictionType) -> DdimPrediction {
    match p {
        PredictionType::Epsilon => DdimPrediction::Epsilon,
        PredictionType::Sample => DdimPrediction::Sample,
        PredictionType::VPrediction => DdimPrediction::VPrediction,
    }
}

/// Every step of a 10-step schedule on the device, each compared with the CPU step.
fn check_schedule(ctx: &GpuContext, config: DdimConfig, options: StepOptions, what: &str) {
    let mut s = DdimScheduler::new(config).unwrap();
    s.set_timesteps(10).unwrap();
    let n = 37; // not a multiple of the workgroup
    for (k, &t) in s.timesteps().iter().enumerate() {
        let seed = 100 * k as u32;
        let sample: Vec<f32> = random(n, seed).iter().map(|v| 2.0 * v).collect();
        let model = random(n, seed + 1);
        let noise = random(n, seed + 2);
        let mut want = vec![0.0; n];
        s.step(&model, t, &sample, options, Some(&noise), &mut want)
            .unwrap();

        let c = s.config();
        let step = DdimStep {
            alpha_prod_t: s.alpha_prod(t).unwrap(),
            alpha_prod_t_prev: s.alpha_prod_prev(s.prev_timestep(t).unwrap()).unwrap(),
            eta: options.eta,
            prediction: prediction(c.prediction_type),
            clip_range: c.clip_sample.then_some(c.clip_sample_range as f32),
            use_clipped_model_output: options.use_clipped_model_output,
        };
        // [sentinel | sample | model | noise | out | sentinel]
        let (s_off, m_off, z_off, y_off) = (1, 1 + n, 1 + 2 * n, 1 + 3 * n);
        let mut mem = vec![SENTINEL];
        for part in [&sample, &model, &noise] {
            mem.extend(f32_words(part));
        }
        mem.extend(std::iter::repeat_n(SENTINEL, n + 5));
        let before = mem.clone();
        let off = |o: usize| o as u32;
        let p = DdimStepParams::new(
            &step,
            n as u32,
            off(s_off),
            off(m_off),
            off(y_off),
            Some(off(z_off)),
        );
        testing::run_once(
            ctx,
            WGSL,
            ENTRY_STEP,
            p.bytes(),
            &mut mem,
            dispatch_step(&p),
        )
        .unwrap();
        let got = words_f32(&mem[y_off..y_off + n]);
        assert_close(&got, &want, 1e-5, &format!("{what} t {t}"));
        assert_eq!(mem[..y_off], before[..y_off], "{what}: inputs untouched");
        assert_eq!(
            mem[y_off + n..],
            before[y_off + n..],
            "{what}: past the output"
        );

        // In place (out = sample), as a device loop runs it.
        let p = DdimStepParams {
            out_off: off(s_off),
            ..p
        };
        let mut mem = before.clone();
        testing::run_once(
            ctx,
            WGSL,
            ENTRY_STEP,
            p.bytes(),
            &mut mem,
            dispatch_step(&p),
        )
        .unwrap();
        assert_close(&words_f32(&mem[s_off..s_off + n]), &want, 1e-5, "in place");
    }
}

#[test]
fn ddim_step_equals_the_scheduler_for_every_prediction_type() {
    let Some(ctx) = testing::shared() else { return };
    let det = StepOptions::default();
    for pt in [
        PredictionType::Epsilon,
        PredictionType::Sample,
        PredictionType::VPrediction,
    ] {
        for clip_sample in [true, false] {
            let config = DdimConfig {
                prediction_type: pt,
                clip_sample,
                ..DdimConfig::diffusion_policy(100)
            };
            check_schedule(ctx, config, det, &format!("{pt:?} clip {clip_sample}"));
        }
    }
}

#[test]
fn ddim_step_variants_equal_the_scheduler() {
    let Some(ctx) = testing::shared() else { return };
    let clipped = StepOptions {
        use_clipped_model_output: true,
        ..StepOptions::default()
    };
    let noisy = StepOptions {
        eta: 0.7,
        ..StepOptions::default()
    };
    let linear = DdimConfig {
        set_alpha_to_one: false,
        clip_sample_range: 0.5,
        ..DdimConfig::default()
    };
    check_schedule(ctx, linear.clone(), clipped, "linear, clipped output");
    check_schedule(ctx, DdimConfig::diffusion_policy(100), noisy, "eta 0.7");
    check_schedule(ctx, linear, noisy, "linear, eta 0.7");
}

#[test]
fn timestep_embedding_equals_timestep_sinusoid() {
    let Some(ctx) = testing::shared() else { return };
    for dim in [2usize, 16, 17, 256] {
        let half = dim / 2;
        let mut freqs = vec![0.0; half];
        timestep_frequencies(&mut freqs);
        for t in [0.0f32, 1.0, 37.0, 99.0, 999.0] {
            let mut want = vec![0.0; dim];
            timestep_sinusoid(t, &mut want);
            // [sentinel | freqs | out (dim) | sentinel]
            let mut mem = vec![SENTINEL];
            mem.extend(f32_words(&freqs));
            let out_off = mem.len();
            mem.extend(std::iter::repeat_n(SENTINEL, dim + 4));
            let before = mem.clone();
            let p = EmbeddingParams::new(dim as u32, t, 1, out_off as u32);
            let groups = dispatch_embedding(&p);
            testing::run_once(ctx, WGSL, ENTRY_EMBEDDING, p.bytes(), &mut mem, groups).unwrap();
            let written = out_off + 2 * half;
            let got = words_f32(&mem[out_off..written]);
            assert_close(&got, &want[..2 * half], 1e-5, &format!("dim {dim} t {t}"));
            // An odd dimension's last value is left alone, as timestep_sinusoid does.
            assert_eq!(mem[..out_off], before[..out_off]);
            assert_eq!(mem[written..], before[written..]);
        }
    }
}

/// A toy denoiser (linear + GELU with the timestep embedding as its bias, then linear)
/// inside a 10-step DDIM loop: the whole loop as 40 launches over one buffer, the host
/// passing it on untouched between launches (every per-step scalar is in the precomputed
/// params), equals `DdimLoop` on the CPU with the same model. (One submit for the loop is
/// the executor's part; here each launch is a `run_once`.)
#[test]
fn whole_denoising_loop_needs_no_host_work_between_launches() {
    use kernels::cpu::{Activation, linear::linear};
    use kernels::gpu::ops::linear as lin;
    use models::ddim::DdimLoop;
    let Some(ctx) = testing::shared() else { return };
    let (rows, d) = (5usize, 6usize);
    let n = rows * d;
    let mut s = DdimScheduler::new(DdimConfig::diffusion_policy(100)).unwrap();
    s.set_timesteps(10).unwrap();
    let w1 = random(d * d, 1);
    let (w2, b2) = (random(d * d, 3), random(d, 4));
    let x0 = random(n, 5);
    let mut freqs = vec![0.0; d / 2];
    timestep_frequencies(&mut freqs);

    let mut want = x0.clone();
    let (mut emb, mut g) = (vec![0.0; d], vec![0.0; n]);
    DdimLoop::new(n)
        .run(&s, &mut want, StepOptions::default(), None, |x, t, out| {
            timestep_sinusoid(t as f32, &mut emb);
            linear(rows, d, d, x, &w1, Some(&emb), Activation::Gelu, &mut g);
            linear(rows, d, d, &g, &w2, Some(&b2), Activation::None, out);
            Ok::<(), std::convert::Infallible>(())
        })
        .unwrap();

    // Weights, then the arena: x, emb, g, eps.
    let mut mem = Vec::new();
    let mut place = |v: &[f32]| {
        let off = mem.len() as u32;
        mem.extend(f32_words(v));
        off
    };
    let (f_off, w1_off, w2_off, b2_off) = (place(&freqs), place(&w1), place(&w2), place(&b2));
    let x_off = place(&x0);
    let (emb_off, g_off, eps_off) = (place(&[0.0; 6]), place(&[0.0; 30]), place(&[0.0; 30]));
    let (r, dd, nn) = (rows as u32, d as u32, n as u32);
    let variant = lin::LinearVariant::for_adapter(ctx.is_real_gpu());
    let mut launches = 0;
    for &t in s.timesteps() {
        let e = EmbeddingParams::new(dd, t as f32, f_off, emb_off);
        let groups = dispatch_embedding(&e);
        testing::run_once(ctx, WGSL, ENTRY_EMBEDDING, e.bytes(), &mut mem, groups).unwrap();
        let gelu = Activation::Gelu;
        let l1 = lin::LinearParams::new(r, dd, dd, x_off, w1_off, Some(emb_off), gelu, g_off);
        let none = Activation::None;
        let l2 = lin::LinearParams::new(r, dd, dd, g_off, w2_off, Some(b2_off), none, eps_off);
        for l in [l1, l2] {
            let (entry, groups) = (variant.entry(), variant.dispatch(&l));
            testing::run_once(ctx, lin::WGSL, entry, l.bytes(), &mut mem, groups).unwrap();
        }
        let step = DdimStep {
            alpha_prod_t: s.alpha_prod(t).unwrap(),
            alpha_prod_t_prev: s.alpha_prod_prev(s.prev_timestep(t).unwrap()).unwrap(),
            eta: 0.0,
            prediction: DdimPrediction::Epsilon,
            clip_range: Some(s.config().clip_sample_range as f32),
            use_clipped_model_output: false,
        };
        let p = DdimStepParams::new(&step, nn, x_off, eps_off, x_off, None);
        testing::run_once(
            ctx,
            WGSL,
            ENTRY_STEP,
            p.bytes(),
            &mut mem,
            dispatch_step(&p),
        )
        .unwrap();
        launches += 4;
    }
    assert_eq!(launches, 40);
    let x = x_off as usize;
    assert_close(&words_f32(&mem[x..x + n]), &want, 1e-4, "denoised sample");
    let moved = want.iter().zip(&x0).any(|(a, b)| (a - b).abs() > 1e-2);
    assert!(moved, "the loop changed the sample");
}
