use super::*;

const STEP: u64 = 10;

fn player(chunk_len: usize, blend: Blend, max_chunks: usize) -> ChunkPlayer {
    ChunkPlayer::new(PlayerConfig {
        dim: 1,
        chunk_len,
        step_ns: STEP,
        blend,
        max_chunks,
    })
    .unwrap()
}

fn at(p: &mut ChunkPlayer, now: u64) -> Option<f32> {
    let mut out = [f32::NAN];
    matches!(p.sample(now, &mut out), Playback::Fresh { .. }).then_some(out[0])
}

#[test]
fn the_ring_keeps_the_newest_chunks_in_age_order() {
    let mut p = player(2, Blend::None, 3);
    for seq in 0..5u64 {
        p.push(seq, seq * 100, &[seq as f32; 2]).unwrap();
    }
    let kept: Vec<u64> = (0..p.len).map(|k| p.meta[p.slot_by_age(k)].seq).collect();
    assert_eq!(kept, vec![2, 3, 4]);
    assert_eq!(at(&mut p, 200), Some(2.0));
    assert_eq!(at(&mut p, 100), None);
}

#[test]
fn an_infinite_neighbour_does_not_spoil_an_exact_step() {
    let mut p = player(3, Blend::None, 1);
    p.push(0, 0, &[1.0, f32::INFINITY, 2.0]).unwrap();
    assert_eq!(at(&mut p, STEP), Some(1.0));
    assert_eq!(at(&mut p, 3 * STEP), Some(2.0));
    assert_eq!(at(&mut p, STEP + 1), Some(f32::INFINITY));
}

#[test]
fn times_near_the_end_of_u64_saturate_instead_of_overflowing() {
    let mut p = player(3, Blend::Ensemble { m: 0.01 }, 3);
    p.push(0, u64::MAX - 5, &[1.0, 2.0, 3.0]).unwrap();
    assert_eq!(at(&mut p, u64::MAX), Some(1.0));
    assert_eq!(at(&mut p, u64::MAX - 6), None);
}

#[test]
fn a_takeover_during_a_fade_fades_from_the_chunk_that_was_fading_in() {
    let mut p = player(10, Blend::CrossFade { ticks: 4 }, 4);
    p.push(1, 0, &[0.0; 10]).unwrap();
    assert_eq!(at(&mut p, STEP), Some(0.0));
    p.push(2, STEP, &[4.0; 10]).unwrap();
    assert_eq!(at(&mut p, 2 * STEP), Some(1.0));
    // Chunk 3 takes over from chunk 2 (value 4), not from chunk 1.
    p.push(3, 2 * STEP, &[8.0; 10]).unwrap();
    assert_eq!(at(&mut p, 3 * STEP), Some(5.0));
    assert_eq!(at(&mut p, 4 * STEP), Some(6.0));
    assert_eq!(at(&mut p, 5 * STEP), Some(7.0));
    assert_eq!(at(&mut p, 6 * STEP), Some(8.0));
}

#[test]
fn a_repeated_seq_is_still_a_new_chunk() {
    let mut p = player(10, Blend::CrossFade { ticks: 2 }, 4);
    p.push(5, 0, &[0.0; 10]).unwrap();
    assert_eq!(at(&mut p, STEP), Some(0.0));
    p.push(5, STEP, &[2.0; 10]).unwrap();
    assert_eq!(at(&mut p, 2 * STEP), Some(1.0));
    assert_eq!(at(&mut p, 3 * STEP), Some(2.0));
}
