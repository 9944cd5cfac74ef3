//! Chunk execution against hand-computed expectations: the timing convention (step `i` is
//! the target for `obs + (i+1)·step`), interpolation, late chunks, starvation, the three
//! blends, refused input — and that the control tick (`push`, `sample`, `ArmSafety::step`)
//! allocates nothing, counted by a global allocator armed for the test's own thread only.

use runtime::chunk::{Blend, ChunkError, ChunkPlayer, Playback, PlayerConfig};
use runtime::safety::{ArmRead, ArmSafety, Command, SafetyConfig, aloha_limits};

// Counts only the threads that opt in (midmoe_alloc_count), so other test threads do not.
#[global_allocator]
static GLOBAL: midmoe_alloc_count::CountingAllocator = midmoe_alloc_count::CountingAllocator;

/// Allocations made by `f` on this thread.
fn allocations_in(f: impl FnOnce()) -> usize {
    midmoe_alloc_count::allocations_in(f) as usize
}

const STEP: u64 = 20_000_000;
const T0: u64 = 1_000_000_000;
const LEN: usize = 10;

fn player(dim: usize, blend: Blend, max_chunks: usize) -> ChunkPlayer {
    ChunkPlayer::new(PlayerConfig {
        dim,
        chunk_len: LEN,
        step_ns: STEP,
        blend,
        max_chunks,
    })
    .unwrap()
}

/// A chunk whose every value is `value`.
fn constant(dim: usize, value: f32) -> Vec<f32> {
    vec![value; LEN * dim]
}

/// Two values per step: step `i` is `[10·i, −i]`.
fn ramp() -> Vec<f32> {
    (0..LEN)
        .flat_map(|i| [10.0 * i as f32, -(i as f32)])
        .collect()
}

fn sampled(p: &mut ChunkPlayer, now: u64) -> Option<Vec<f32>> {
    let mut out = vec![f32::NAN; p.config().dim];
    match p.sample(now, &mut out) {
        Playback::Fresh { .. } => Some(out),
        Playback::Starved => None,
    }
}

#[test]
fn between_two_steps_the_target_is_interpolated() {
    let mut p = player(2, Blend::None, 4);
    p.push(7, T0, &ramp()).unwrap();
    // t0 + 3.5 steps lies between step 2 (t0 + 3 steps) and step 3 (t0 + 4 steps).
    let mut out = [0.0; 2];
    let playback = p.sample(T0 + 3 * STEP + STEP / 2, &mut out);
    assert_eq!(out, [25.0, -2.5]);
    assert_eq!(
        playback,
        Playback::Fresh {
            chunk_seq: 7,
            age_ns: 3 * STEP + STEP / 2
        }
    );
    // On a step time: that step exactly. Step 0 is one step after the observation.
    assert_eq!(sampled(&mut p, T0 + 3 * STEP), Some(vec![20.0, -2.0]));
    assert_eq!(sampled(&mut p, T0 + STEP), Some(vec![0.0, 0.0]));
    // Between the observation and step 0: step 0.
    assert_eq!(sampled(&mut p, T0 + STEP / 4), Some(vec![0.0, 0.0]));
    assert_eq!(
        sampled(&mut p, T0 + LEN as u64 * STEP),
        Some(vec![90.0, -9.0])
    );
}

#[test]
fn a_control_rate_other_than_the_step_rate_follows_the_chunk_in_time() {
    let mut p = player(2, Blend::None, 4);
    p.push(0, T0, &ramp()).unwrap();
    // 30 Hz control against 50 Hz steps: the ramp is linear, so interpolation is exact in time.
    let period = 33_333_333;
    let mut now = T0 + STEP;
    let mut samples = 0;
    while now <= T0 + LEN as u64 * STEP {
        let out = sampled(&mut p, now).unwrap();
        let steps_after_step0 = (now - T0 - STEP) as f64 / STEP as f64;
        assert!(
            (f64::from(out[0]) - 10.0 * steps_after_step0).abs() < 1e-3,
            "{now}"
        );
        assert!(
            (f64::from(out[1]) + steps_after_step0).abs() < 1e-4,
            "{now}"
        );
        now += period;
        samples += 1;
    }
    assert_eq!(samples, 6);
}

#[test]
fn a_late_chunk_skips_the_steps_that_passed_during_inference() {
    let mut p = player(2, Blend::None, 4);
    // Inference took 4.3 steps: the chunk arrives after steps 0..=3 were due.
    let k = 4;
    p.push(0, T0, &ramp()).unwrap();
    let mut played = Vec::new();
    let mut now = T0 + k * STEP + STEP * 3 / 10;
    // The control loop ticks on its own phase (0.3 steps off the chunk's).
    while let Some(out) = sampled(&mut p, now) {
        played.push(out[0]);
        now += STEP;
    }
    // Values between step 3 and step 9 only, rising; nothing of steps 0..=2 (values < 30).
    assert_eq!(played, vec![33.0, 43.0, 53.0, 63.0, 73.0, 83.0]);
}

#[test]
fn after_the_last_step_the_player_is_starved_and_leaves_out_untouched() {
    let mut p = player(2, Blend::Ensemble { m: 0.01 }, LEN);
    let mut out = [123.0, 456.0];
    assert_eq!(p.sample(T0, &mut out), Playback::Starved);
    p.push(0, T0, &ramp()).unwrap();
    assert_eq!(p.sample(T0 - 1, &mut out), Playback::Starved);
    assert_eq!(out, [123.0, 456.0]);
    assert!(matches!(
        p.sample(T0 + LEN as u64 * STEP, &mut out),
        Playback::Fresh { .. }
    ));
    let mut out = [123.0, 456.0];
    assert_eq!(
        p.sample(T0 + LEN as u64 * STEP + 1, &mut out),
        Playback::Starved
    );
    assert_eq!(out, [123.0, 456.0]);
    assert_eq!(p.last_fresh_ns(), Some(T0 + LEN as u64 * STEP));
    // An output of the wrong length is never written either.
    let mut short = [5.0];
    assert_eq!(p.sample(T0 + STEP, &mut short), Playback::Starved);
    assert_eq!(short, [5.0]);
}

#[test]
fn ensembling_weights_older_predictions_more() {
    let m = 0.5f32;
    let mut p = player(1, Blend::Ensemble { m }, LEN);
    for (seq, value) in [(1u64, 1.0f32), (2, 2.0), (3, 4.0)] {
        p.push(seq, T0 + (seq - 1) * STEP, &constant(1, value))
            .unwrap();
    }
    let w = |i: f32| (-m * i).exp();
    // All three cover t0 + 3 steps: i = 0 is the oldest (value 1).
    let expected = (1.0 * w(0.0) + 2.0 * w(1.0) + 4.0 * w(2.0)) / (w(0.0) + w(1.0) + w(2.0));
    let mut out = [0.0];
    assert_eq!(
        p.sample(T0 + 3 * STEP, &mut out),
        Playback::Fresh {
            chunk_seq: 3,
            age_ns: STEP
        }
    );
    assert!((out[0] - expected).abs() < 1e-6, "{} vs {expected}", out[0]);
    // At t0 + 10.5 steps the first chunk has ended: the second is now the oldest (i = 0).
    let expected = (2.0 * w(0.0) + 4.0 * w(1.0)) / (w(0.0) + w(1.0));
    p.sample(T0 + 10 * STEP + STEP / 2, &mut out);
    assert!((out[0] - expected).abs() < 1e-6, "{} vs {expected}", out[0]);
}

#[test]
fn the_default_ensemble_keeps_chunk_len_chunks() {
    // One chunk per step, as ACT queries: at any time up to chunk_len chunks cover it.
    let mut p = player(1, Blend::default(), LEN);
    for seq in 0..LEN as u64 {
        p.push(seq, T0 + seq * STEP, &constant(1, seq as f32))
            .unwrap();
    }
    let mut out = [0.0];
    p.sample(T0 + LEN as u64 * STEP, &mut out);
    // Chunks 0..=9 all cover t0 + 10 steps; the mean of 0..=9 weighted towards the older.
    let weights: Vec<f32> = (0..LEN).map(|i| (-0.01 * i as f32).exp()).collect();
    let expected: f32 = weights
        .iter()
        .enumerate()
        .map(|(i, w)| i as f32 * w)
        .sum::<f32>()
        / weights.iter().sum::<f32>();
    assert!((out[0] - expected).abs() < 1e-5, "{} vs {expected}", out[0]);
    assert!(out[0] < 4.5);
}

#[test]
fn without_blending_the_newest_covering_chunk_wins() {
    let mut p = player(1, Blend::None, 2);
    p.push(1, T0, &constant(1, 1.0)).unwrap();
    p.push(2, T0 + STEP, &constant(1, 2.0)).unwrap();
    assert_eq!(sampled(&mut p, T0 + 2 * STEP), Some(vec![2.0]));
    // Before the newer chunk's observation only the older one covers.
    assert_eq!(sampled(&mut p, T0 + STEP / 2), Some(vec![1.0]));
    // A third push drops the oldest (max_chunks = 2).
    p.push(3, T0 + 2 * STEP, &constant(1, 3.0)).unwrap();
    assert_eq!(sampled(&mut p, T0 + STEP / 2), None);
    p.reset();
    assert_eq!(sampled(&mut p, T0 + 3 * STEP), None);
    assert_eq!(p.last_fresh_ns(), None);
}

#[test]
fn cross_fade_goes_monotonically_from_old_to_new_in_exactly_ticks_samples() {
    let ticks = 5;
    let mut p = player(1, Blend::CrossFade { ticks }, 4);
    p.push(1, T0, &constant(1, 0.0)).unwrap();
    assert_eq!(sampled(&mut p, T0 + STEP), Some(vec![0.0]));
    p.push(2, T0 + STEP, &constant(1, 1.0)).unwrap();
    let fade: Vec<f32> = (0..ticks as u64 + 2)
        .map(|k| sampled(&mut p, T0 + (2 + k) * STEP).unwrap()[0])
        .collect();
    // Samples 1..=ticks go 0.2, 0.4, …, 1.0; the new chunk alone from the ticks-th on.
    let before_end = ticks as usize - 1;
    assert!(
        fade[..=before_end].windows(2).all(|w| w[0] < w[1]),
        "{fade:?}"
    );
    assert!(
        fade[..before_end].iter().all(|&v| v > 0.0 && v < 1.0),
        "{fade:?}"
    );
    assert_eq!(&fade[before_end..], &[1.0, 1.0, 1.0], "{fade:?}");
    assert!((fade[0] - 0.2).abs() < 1e-6, "{fade:?}");
}

#[test]
fn cross_fade_jumps_when_the_old_chunk_no_longer_covers_now() {
    let mut p = player(1, Blend::CrossFade { ticks: 5 }, 4);
    p.push(1, T0, &constant(1, 0.0)).unwrap();
    assert_eq!(sampled(&mut p, T0 + STEP), Some(vec![0.0]));
    // The next chunk arrives after the first ran out.
    p.push(2, T0 + 9 * STEP, &constant(1, 1.0)).unwrap();
    assert_eq!(sampled(&mut p, T0 + 10 * STEP + 1), Some(vec![1.0]));
    // A fade that starts with the old chunk covering ends at once when it runs out.
    p.push(3, T0 + 10 * STEP, &constant(1, 3.0)).unwrap();
    let first = sampled(&mut p, T0 + 18 * STEP).unwrap()[0];
    assert!(first > 1.0 && first < 3.0, "{first}");
    assert_eq!(sampled(&mut p, T0 + 19 * STEP + 1), Some(vec![3.0]));
}

#[test]
fn cross_fade_of_zero_ticks_switches_at_once() {
    let mut p = player(1, Blend::CrossFade { ticks: 0 }, 4);
    p.push(1, T0, &constant(1, 0.0)).unwrap();
    assert_eq!(sampled(&mut p, T0 + STEP), Some(vec![0.0]));
    p.push(2, T0 + STEP, &constant(1, 1.0)).unwrap();
    assert_eq!(sampled(&mut p, T0 + 2 * STEP), Some(vec![1.0]));
}

#[test]
fn refused_chunks_and_configs_are_typed_errors() {
    let mut p = player(2, Blend::None, 4);
    assert_eq!(
        p.push(0, T0, &[0.0; 19]),
        Err(ChunkError::WrongLength {
            expected: 20,
            got: 19
        })
    );
    p.push(0, T0, &ramp()).unwrap();
    assert_eq!(
        p.push(1, T0 - 1, &ramp()),
        Err(ChunkError::OutOfOrder {
            newest_ns: T0,
            got_ns: T0 - 1
        })
    );
    // Non-finite actions are kept (the safety layer refuses them downstream).
    let mut nan = ramp();
    nan[3] = f32::NAN;
    p.push(2, T0 + STEP, &nan).unwrap();
    assert!(sampled(&mut p, T0 + 3 * STEP).unwrap()[1].is_nan());

    let cfg = PlayerConfig {
        dim: 14,
        chunk_len: LEN,
        step_ns: STEP,
        blend: Blend::Ensemble { m: 0.01 },
        max_chunks: LEN - 1,
    };
    assert_eq!(
        ChunkPlayer::new(cfg).err(),
        Some(ChunkError::TooFewChunksForEnsemble {
            chunk_len: LEN,
            max_chunks: LEN - 1
        })
    );
    let zero_step = PlayerConfig {
        step_ns: 0,
        max_chunks: LEN,
        ..cfg
    };
    assert_eq!(
        ChunkPlayer::new(zero_step).err(),
        Some(ChunkError::ZeroSize)
    );
    let nan_m = PlayerConfig {
        blend: Blend::Ensemble { m: f32::NAN },
        max_chunks: LEN,
        ..cfg
    };
    assert_eq!(
        ChunkPlayer::new(nan_m).err(),
        Some(ChunkError::BadEnsembleDecay)
    );
    let huge = PlayerConfig {
        dim: usize::MAX / 4,
        max_chunks: LEN,
        ..cfg
    };
    assert!(matches!(
        ChunkPlayer::new(huge),
        Err(ChunkError::TooLarge { .. })
    ));
}

#[test]
fn the_control_tick_allocates_nothing() {
    let arm = firmware_bridge::arm::ArmDescription::aloha_follower();
    let limits = aloha_limits(&arm, 5f32.to_radians(), 0.1).unwrap();
    let joints = limits.len();
    let dim = 2 * joints;
    // The counter sees an allocation on this thread.
    assert!(allocations_in(|| drop(std::hint::black_box(vec![1u8; 8]))) > 0);
    for blend in [
        Blend::None,
        Blend::Ensemble { m: 0.01 },
        Blend::CrossFade { ticks: 5 },
    ] {
        let mut p = player(dim, blend, LEN);
        let mut arms = [
            ArmSafety::new(&limits, SafetyConfig::default()).unwrap(),
            ArmSafety::new(&limits, SafetyConfig::default()).unwrap(),
        ];
        let chunk: Vec<f32> = (0..LEN * dim).map(|k| (k % 7) as f32 * 0.1).collect();
        let measured = vec![0.2f32; joints];
        let mut out = vec![0.0f32; dim];
        let (mut writes, mut holds, mut torque_offs) = (0, 0, 0);
        let allocations = allocations_in(|| {
            for tick in 0..500u64 {
                let now = T0 + tick * STEP;
                // A new chunk every 3 ticks, observed 2 ticks ago; a gap at ticks 200..260
                // (starved, then the watchdog holds and turns torque off until tick 300).
                if tick % 3 == 0 && !(200..260).contains(&tick) {
                    p.push(tick, now - 2 * STEP, &chunk).unwrap();
                }
                let fresh = matches!(p.sample(now, &mut out), Playback::Fresh { .. });
                for (a, safety) in arms.iter_mut().enumerate() {
                    let target = fresh.then(|| &out[a * joints..(a + 1) * joints]);
                    let read = if tick % 50 == 7 {
                        ArmRead::Failed
                    } else {
                        ArmRead::Ok(&measured)
                    };
                    match safety.step(now, read, target, p.last_fresh_ns()) {
                        Command::Write(_) => writes += 1,
                        Command::Hold => holds += 1,
                        Command::TorqueOff => torque_offs += 1,
                    }
                    if tick == 300 {
                        safety.reset_torque_off();
                    }
                }
            }
        });
        assert_eq!(allocations, 0, "{blend:?}");
        // The loop did command the arms and did hold (the check is not vacuous).
        assert!(
            writes > 500 && holds > 20,
            "{blend:?}: {writes} writes, {holds} holds"
        );
    }
}

mod properties {
    //! Over random chunk shapes, blends, push and sample times: `Starved` exactly when no kept
    //! chunk covers the time, `Fresh` names the newest covering chunk, every output is a
    //! convex blend of what the covering chunks hold, and `Blend::None` equals the
    //! interpolation computed here independently (in f64).

    use proptest::prelude::*;

    use super::*;

    #[derive(Debug, Clone)]
    enum Event {
        /// A chunk observed `latency_ns` before now (never before the previous one).
        Push { latency_ns: u64, values: Vec<f32> },
        /// Time moves on by `dt_ns`, then a sample.
        Sample { dt_ns: u64 },
    }

    fn blend() -> impl Strategy<Value = Blend> {
        prop_oneof![
            Just(Blend::None),
            (-0.5f32..0.5).prop_map(|m| Blend::Ensemble { m }),
            (0u32..8).prop_map(|ticks| Blend::CrossFade { ticks }),
        ]
    }

    fn case() -> impl Strategy<Value = (PlayerConfig, Vec<Event>)> {
        (1usize..4, 1usize..12, 1u64..50_000_000, blend(), 0usize..4).prop_flat_map(
            |(dim, chunk_len, step_ns, blend, extra)| {
                let cfg = PlayerConfig {
                    dim,
                    chunk_len,
                    step_ns,
                    blend,
                    max_chunks: chunk_len + extra,
                };
                let push = (
                    0..3 * step_ns,
                    prop::collection::vec(-10.0f32..10.0, chunk_len * dim),
                )
                    .prop_map(|(latency_ns, values)| Event::Push { latency_ns, values });
                let sample = (0..2 * step_ns).prop_map(|dt_ns| Event::Sample { dt_ns });
                let events = prop::collection::vec(prop_oneof![1 => push, 3 => sample], 50..150);
                (Just(cfg), events)
            },
        )
    }

    struct Pushed {
        seq: u64,
        obs_ns: u64,
        values: Vec<f32>,
    }

    /// The chunk at `now` by the module's convention, in f64.
    fn interpolated(cfg: &PlayerConfig, c: &Pushed, now: u64, j: usize) -> f64 {
        let value = |i: usize| f64::from(c.values[i * cfg.dim + j]);
        let steps = (now as f64 - c.obs_ns as f64) / cfg.step_ns as f64 - 1.0;
        if steps <= 0.0 {
            return value(0);
        }
        let i = (steps.floor() as usize).min(cfg.chunk_len - 1);
        if i + 1 >= cfg.chunk_len {
            return value(i);
        }
        value(i) + (value(i + 1) - value(i)) * (steps - i as f64)
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

        #[test]
        fn playback_matches_the_model((cfg, events) in case()) {
            let mut p = ChunkPlayer::new(cfg).unwrap();
            let mut kept: Vec<Pushed> = Vec::new();
            let mut now = 1_000_000_000u64;
            let mut out = vec![0.0f32; cfg.dim];
            for (seq, event) in events.iter().enumerate() {
                match event {
                    Event::Push { latency_ns, values } => {
                        let newest = kept.last().map_or(0, |c| c.obs_ns);
                        let obs_ns = now.saturating_sub(*latency_ns).max(newest);
                        p.push(seq as u64, obs_ns, values).unwrap();
                        kept.push(Pushed { seq: seq as u64, obs_ns, values: values.clone() });
                        if kept.len() > cfg.max_chunks {
                            kept.remove(0);
                        }
                    }
                    Event::Sample { dt_ns } => {
                        now += dt_ns;
                        let end = |c: &Pushed| c.obs_ns + cfg.step_ns * cfg.chunk_len as u64;
                        let covering: Vec<&Pushed> =
                            kept.iter().filter(|c| c.obs_ns <= now && now <= end(c)).collect();
                        let playback = p.sample(now, &mut out);
                        let Some(newest) = covering.last() else {
                            prop_assert_eq!(playback, Playback::Starved);
                            continue;
                        };
                        prop_assert_eq!(
                            playback,
                            Playback::Fresh { chunk_seq: newest.seq, age_ns: now - newest.obs_ns }
                        );
                        for (j, &got) in out.iter().enumerate() {
                            let at: Vec<f64> =
                                covering.iter().map(|c| interpolated(&cfg, c, now, j)).collect();
                            let low = at.iter().copied().fold(f64::INFINITY, f64::min);
                            let high = at.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                            let got = f64::from(got);
                            prop_assert!(got >= low - 1e-4 && got <= high + 1e-4, "{} not in [{}, {}]", got, low, high);
                            if cfg.blend == Blend::None {
                                let want = interpolated(&cfg, newest, now, j);
                                prop_assert!((got - want).abs() < 1e-4, "{} vs {}", got, want);
                            }
                        }
                    }
                }
            }
        }
    }
}
