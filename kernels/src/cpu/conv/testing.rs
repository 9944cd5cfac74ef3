//! Test support shared by the convolution forms: deterministic data and the check of a form
//! against [`super::reference::reference_conv2d`] on NaN-poisoned outputs.

use super::Conv2dShape;
use super::reference::reference_conv2d;
use crate::cpu::Activation;

/// Deterministic pseudo-random values in [-1, 1).
pub(crate) fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut z = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            z ^= z << 13;
            z ^= z >> 7;
            z ^= z << 17;
            ((z >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Runs `run(x, w, b, residual, y)` on seeded data and asserts every output within
/// `tol · scale` of the reference (scale: the largest |output|, at least `floor`). `y`
/// starts as NaN, so an output the form does not write fails.
#[allow(clippy::too_many_arguments)]
pub(crate) fn assert_matches_reference(
    s: &Conv2dShape,
    bias: bool,
    res: bool,
    act: Activation,
    seed: u64,
    tol: f32,
    floor: f32,
    run: impl FnOnce(&[f32], &[f32], Option<&[f32]>, Option<&[f32]>, &mut [f32]),
) {
    let x = values(s.input_len(), seed);
    let w = values(s.weight_len(), seed + 1);
    let b = values(s.out_c, seed + 2);
    let r = values(s.output_len(), seed + 3);
    let (b, r) = (bias.then_some(&b[..]), res.then_some(&r[..]));
    let mut want = vec![0.0; s.output_len()];
    reference_conv2d(s, &x, &w, b, r, act, &mut want, &mut []);
    let mut got = vec![f32::NAN; s.output_len()];
    run(&x, &w, b, r, &mut got);
    let scale = want.iter().fold(floor, |m, v| m.max(v.abs()));
    for (i, (g, e)) in got.iter().zip(&want).enumerate() {
        assert!(
            (g - e).abs() <= tol * scale,
            "{s:?} at {i}: {g} vs {e} (scale {scale})"
        );
    }
}
