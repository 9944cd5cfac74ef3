//! The `compact` policy on the CPU, with a same-run sgemm peer:
//!
//! - the observation plan (tokens → encoder → fusion → per-layer K/V of M), once per
//!   observation;
//! - one denoise step on the cached K/V;
//! - the 10-step DDIM loop;
//! - the whole inference: 4 camera trunks + 4 int8 experts (calibrated on one synthetic
//!   observation) + encoder + 10 DDIM steps, from 480×640 uint8 frames;
//! - the peer: the `gemm` crate's sgemm on 2 threads at a comparable size, so the policy's
//!   rate is reported as a fraction of this machine's sgemm rate measured in the same run.
//!
//! The weights are the contract's deterministic ones (`WeightSet::deterministic`), as in
//! every other bench.
//!
//! Run: `cargo bench --bench policy` (kernels use the caller plus one helper thread;
//! `MIDMOE_THREADS=1` keeps them on one). Prints p50 / min over repeated runs after warm-up;
//! `cargo bench --bench policy -- --test` (or `cargo test --bench policy`) runs each once.

use std::hint::black_box;
use std::time::Instant;

use models::config::ModelConfig;
use models::policy::plans::{self, Dims};
use models::policy::{Frame, Policy, PolicyHead, policy_spec};
use models::transformer::ZeroWeights;
use models::weights::WeightSet;

/// Criterion's convention, which this bench follows so that the suite's bench step
/// (scripts/test.sh) runs it too: `cargo bench` passes `--bench`; `cargo test --benches`
/// does not, and `cargo bench -- --test` asks for test mode. In test mode every timed
/// body runs once and nothing is measured, so a bench that panics fails the run.
fn test_mode() -> bool {
    let args: Vec<String> = std::env::args().skip(1).collect();
    args.iter().any(|a| a == "--test") || !args.iter().any(|a| a == "--bench")
}

struct Stats {
    p50: f64,
    min: f64,
}

/// Times `f` (seconds): `warm` untimed calls, then at least `reps` calls and 1 s. In test
/// mode one untimed call, and no figures.
fn time(test: bool, warm: usize, reps: usize, mut f: impl FnMut()) -> Option<Stats> {
    if test {
        f();
        return None;
    }
    for _ in 0..warm {
        f();
    }
    let mut t = Vec::with_capacity(reps);
    let start = Instant::now();
    while t.len() < reps || start.elapsed().as_secs_f64() < 1.0 {
        let s = Instant::now();
        f();
        t.push(s.elapsed().as_secs_f64());
    }
    t.sort_by(f64::total_cmp);
    Some(Stats {
        p50: t[t.len() / 2],
        min: t[0],
    })
}

fn row(name: &str, s: Option<&Stats>, macs: usize) {
    let Some(s) = s else {
        println!("{name:<34} ran once (test mode): ok");
        return;
    };
    let gflops = 2.0 * macs as f64 / s.p50 / 1e9;
    println!(
        "{name:<34} {:>9.3} ms {:>9.3} ms {:>8.2} GMAC {gflops:>7.1} GFLOP/s",
        s.p50 * 1e3,
        s.min * 1e3,
        macs as f64 / 1e9
    );
}

/// The peer: y = x·Wᵀ through `gemm` on 2 threads (m×k times k×n).
fn sgemm_peer(test: bool, m: usize, k: usize, n: usize) -> (Option<Stats>, usize) {
    let x = vec![0.5f32; m * k];
    let w = vec![0.25f32; n * k];
    let mut y = vec![0.0f32; m * n];
    let s = time(test, 3, 10, || {
        // SAFETY: x is m×k (row stride k), w is n×k read as its transpose k×n, y is m×n;
        // all three are live, distinct allocations of exactly those sizes.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                y.as_mut_ptr(),
                1,
                n as isize,
                false,
                x.as_ptr(),
                1,
                k as isize,
                w.as_ptr(),
                k as isize,
                1,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::Rayon(2),
            );
        }
        black_box(&y);
    });
    (s, m * k * n)
}

fn main() {
    let test = test_mode();
    let cfg = ModelConfig::load("compact").expect("compact config");
    let dims = Dims::of(&cfg);
    // The contract's deterministic weights (models::weights: every kind its init formula,
    // the normalisation the identity), for the head alone and for the whole policy.
    let ws = WeightSet::deterministic(&policy_spec(&cfg).expect("spec"));
    let mut head = PolicyHead::new(&cfg, &ws).expect("policy head");
    let feature = vec![0.3f32; dims.channels * dims.tokens_per_camera];
    let embed = vec![0.1f32; dims.d];
    let feats = vec![&feature[..]; dims.cameras];
    let embeds = vec![&embed[..]; dims.experts];
    let qpos = vec![0.0f32; dims.qpos];
    let noisy = vec![0.5f32; dims.chunk * dims.action];
    let mut out = vec![0.0f32; noisy.len()];
    let obs_macs = head.observation().plan().macs();
    let step_macs = head.denoiser().plan().macs();
    let steps = head.scheduler().timesteps().len();

    println!(
        "compact policy, {} cameras, {} experts, M = {} tokens",
        dims.cameras,
        dims.experts,
        dims.memory_tokens()
    );
    println!(
        "{:<34} {:>12} {:>12} {:>13} {:>15}",
        "module", "p50", "min", "work", "rate (p50)"
    );
    let s_obs = time(test, 3, 20, || {
        head.observe(&feats, &embeds, &qpos).expect("observe")
    });
    row(
        "observation (encoder + fusion + K/V)",
        s_obs.as_ref(),
        obs_macs,
    );
    let s_step = time(test, 5, 50, || {
        head.denoise_step(&noisy, 20, &mut out).expect("step")
    });
    row("denoise step (cached K/V)", s_step.as_ref(), step_macs);
    let mut sample = noisy.clone();
    let s_loop = time(test, 3, 20, || {
        sample.copy_from_slice(&noisy);
        head.sample(&mut sample).expect("ddim");
    });
    row(
        &format!("DDIM loop ({steps} steps)"),
        s_loop.as_ref(),
        steps * step_macs,
    );
    let head_macs = obs_macs + steps * step_macs;
    let s_head = time(test, 3, 20, || {
        head.observe(&feats, &embeds, &qpos).expect("observe");
        sample.copy_from_slice(&noisy);
        head.sample(&mut sample).expect("ddim");
    });
    row("observation + DDIM loop", s_head.as_ref(), head_macs);

    // The whole inference, from 480×640 frames.
    let (fh, fw) = (480, 640);
    let bytes: Vec<Vec<u8>> = (0..dims.cameras)
        .map(|i| {
            (0..fh * fw * 3)
                .map(|p| ((p * 31 + i * 17) % 251) as u8)
                .collect()
        })
        .collect();
    let frames: Vec<Frame<'_>> = bytes
        .iter()
        .map(|b| Frame {
            data: b,
            height: fh,
            width: fw,
        })
        .collect();
    let mut policy = Policy::new(&cfg, &ws, std::slice::from_ref(&frames), 1).expect("policy");
    let expert_macs: usize = (0..dims.experts)
        .map(|j| policy.expert(j).map_or(0, |e| e.plan().macs()))
        .sum();
    let obs_full_macs = policy.head().observation().plan().macs();
    let whole_macs = expert_macs + obs_full_macs + steps * step_macs;
    let mut actions = vec![0.0f32; dims.chunk * dims.action];
    let s_obs_full = time(test, 2, 10, || {
        policy.observe(&frames, &qpos).expect("observe")
    });
    println!(
        "(work: experts {:.2} GMAC, trunks + encoder + fusion + K/V {:.2} GMAC)",
        expert_macs as f64 / 1e9,
        obs_full_macs as f64 / 1e9
    );
    row(
        "observe: experts + trunks + encoder",
        s_obs_full.as_ref(),
        expert_macs + obs_full_macs,
    );
    let s_whole = time(test, 2, 10, || {
        policy.infer(&frames, &qpos, &mut actions).expect("infer")
    });
    row("whole inference", s_whole.as_ref(), whole_macs);

    // Work figures only: plans over zeros.
    let uncached = plans::denoise(&dims, &ZeroWeights, false)
        .expect("uncached plan")
        .macs();
    let kv = plans::kv_only(&dims, &ZeroWeights).expect("kv").macs();
    println!(
        "decoder work per observation: cached {:.3} GMAC vs {} uncached steps {:.3} GMAC",
        (kv + steps * step_macs) as f64 / 1e9,
        cfg.diffusion.train_steps(),
        (cfg.diffusion.train_steps() * uncached) as f64 / 1e9
    );

    // The peer at the encoder FFN's shape scaled up to a few ms: 81·4 rows × 256 × 1024.
    let (s_peer, peer_macs) = sgemm_peer(test, 324, 1024, 1024);
    row("peer: gemm sgemm 2 threads", s_peer.as_ref(), peer_macs);
    if let (Some(peer), Some(head)) = (&s_peer, &s_head) {
        let peer_rate = 2.0 * peer_macs as f64 / peer.p50;
        let head_rate = 2.0 * head_macs as f64 / head.p50;
        println!(
            "observation + DDIM reach {:.0}% of the same-run sgemm rate",
            100.0 * head_rate / peer_rate
        );
    }
}
