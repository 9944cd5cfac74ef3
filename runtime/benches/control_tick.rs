//! The per-tick cost of chunk playback and the safety layer at the ALOHA shape (14 values,
//! chunks of 10, one chunk kept per step for ensembling): `ChunkPlayer::sample` in each blend
//! mode, and `ArmSafety::step` for one 7-joint arm with a target that is clamped and
//! rate-limited. Both are a tiny part of a 20 ms period; this shows how tiny.
//!
//! On the shared 2-core dev VM (release, criterion medians, 1 s warm-up, 3 s measurement):
//! sample/none 19 ns, sample/ensemble (10 chunks) 0.30 µs, sample/crossfade 20 ns,
//! safety_step 71 ns.
//!
//! Run: `cargo bench -p runtime --bench control_tick`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use firmware_bridge::arm::ArmDescription;
use runtime::chunk::{Blend, ChunkPlayer, PlayerConfig};
use runtime::safety::{ArmRead, ArmSafety, SafetyConfig};
use runtime::system::SystemConfig;

const STEP: u64 = 20_000_000;
const DIM: usize = 14;
const LEN: usize = 10;

fn sample(c: &mut Criterion) {
    let chunk: Vec<f32> = (0..LEN * DIM).map(|k| (k % 13) as f32 * 0.05).collect();
    for (name, blend) in [
        ("none", Blend::None),
        ("ensemble", Blend::Ensemble { m: 0.01 }),
        ("crossfade", Blend::CrossFade { ticks: 5 }),
    ] {
        let mut p = ChunkPlayer::new(PlayerConfig {
            dim: DIM,
            chunk_len: LEN,
            step_ns: STEP,
            blend,
            max_chunks: LEN,
        })
        .unwrap();
        // A chunk observed at every step: all ten cover the sampled time.
        for seq in 0..LEN as u64 {
            p.push(seq, seq * STEP, &chunk).unwrap();
        }
        let mut out = [0.0f32; DIM];
        let now = LEN as u64 * STEP - STEP / 3;
        c.bench_function(&format!("sample/{name}"), |b| {
            b.iter(|| black_box(p.sample(black_box(now), &mut out)))
        });
    }
}

fn step(c: &mut Criterion) {
    let limits = SystemConfig::default()
        .arm_limits(&ArmDescription::aloha_follower())
        .unwrap();
    let mut arm = ArmSafety::new(&limits, SafetyConfig::default()).unwrap();
    let measured = [0.0f32; 7];
    let far = [9.0f32, -9.0, 9.0, -9.0, 9.0, -9.0, 9.0];
    let mut now = 0u64;
    c.bench_function("safety_step", |b| {
        b.iter(|| {
            now += STEP;
            let command = arm.step(now, ArmRead::Ok(&measured), Some(&far), Some(now));
            black_box(matches!(command, runtime::safety::Command::Write(_)))
        })
    });
}

criterion_group!(benches, sample, step);
criterion_main!(benches);
