//! LayerNorm over the last dimension (PyTorch semantics: biased variance, two-pass mean
//! and variance) and row softmax. The fast paths are AVX2 versions of the same arithmetic.

use super::vmath;

/// The reference LayerNorm, scalar.
pub fn reference_layer_norm(
    rows: usize,
    d: usize,
    eps: f32,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    y: &mut [f32],
) {
    for r in 0..rows {
        let xr = x.get(r * d..(r + 1) * d).unwrap_or(&[]);
        let mean = xr.iter().sum::<f32>() / d as f32;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        if let Some(yr) = y.get_mut(r * d..(r + 1) * d) {
            for (i, slot) in yr.iter_mut().enumerate() {
                let g = gamma.get(i).copied().unwrap_or(1.0);
                let b = beta.get(i).copied().unwrap_or(0.0);
                *slot = (xr.get(i).copied().unwrap_or(0.0) - mean) * inv * g + b;
            }
        }
    }
}

/// LayerNorm of each row of `x [rows, d]` into `y [rows, d]`: `(x − mean) / √(var + eps) · gamma +
/// beta`, `gamma, beta [d]`. AVX2+FMA when the CPU has it and every slice is long enough,
/// [`reference_layer_norm`] otherwise (which tolerates short slices).
pub fn layer_norm(
    rows: usize,
    d: usize,
    eps: f32,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    y: &mut [f32],
) {
    let n = rows.checked_mul(d);
    let ok = n.is_some_and(|n| x.len() >= n && y.len() >= n)
        && gamma.len() >= d
        && beta.len() >= d
        && d > 0;
    #[cfg(target_arch = "x86_64")]
    if ok && vmath::avx2_fma() {
        for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)).take(rows) {
            // SAFETY: AVX2+FMA checked; every slice has `d` elements (checked above).
            unsafe { x86::layer_norm_row(eps, xr, &gamma[..d], &beta[..d], yr) };
        }
        return;
    }
    let _ = ok;
    reference_layer_norm(rows, d, eps, x, gamma, beta, y);
}

/// The reference softmax of each row of `[rows, n]` in place, max-subtracted.
pub fn reference_softmax_rows(rows: usize, n: usize, x: &mut [f32]) {
    for r in 0..rows {
        if let Some(row) = x.get_mut(r * n..(r + 1) * n) {
            let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0.0;
            for v in row.iter_mut() {
                *v = (*v - m).exp();
                sum += *v;
            }
            for v in row.iter_mut() {
                *v /= sum;
            }
        }
    }
}

/// Softmax of each row of `[rows, n]` in place, max-subtracted.
pub fn softmax_rows(rows: usize, n: usize, x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if n > 0 && vmath::avx2_fma() {
        for row in x.chunks_exact_mut(n).take(rows) {
            // SAFETY: AVX2+FMA checked.
            unsafe { x86::softmax_row(row) };
        }
        return;
    }
    reference_softmax_rows(rows, n, x);
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use crate::cpu::vmath::{self, exp, hmax, hsum, tail_mask};
    use std::arch::x86_64::*;

    /// Calls `f(ptr, mask)` for each 8-lane chunk of `0..n` (mask all-ones but for the tail).
    #[inline(always)]
    fn chunks(n: usize, mut f: impl FnMut(usize, __m256i)) {
        let full = tail_mask(8);
        let mut i = 0;
        while i + 8 <= n {
            f(i, full);
            i += 8;
        }
        if i < n {
            f(i, tail_mask(n - i));
        }
    }

    /// # Safety
    /// AVX2+FMA; all slices `x.len()` long.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn layer_norm_row(eps: f32, x: &[f32], g: &[f32], b: &[f32], y: &mut [f32]) {
        let d = x.len();
        let (xp, gp, bp, yp) = (x.as_ptr(), g.as_ptr(), b.as_ptr(), y.as_mut_ptr());
        // SAFETY (every access below): chunk offsets + masked lanes stay below d.
        let mut s = _mm256_setzero_ps();
        chunks(d, |i, m| {
            s = _mm256_add_ps(s, unsafe { _mm256_maskload_ps(xp.add(i), m) })
        });
        let mean = hsum(s) / d as f32;
        let mv = _mm256_set1_ps(mean);
        let mut q = _mm256_setzero_ps();
        chunks(d, |i, m| {
            let v = unsafe { _mm256_maskload_ps(xp.add(i), m) };
            // Masked lanes load 0; keep them out of the variance.
            let c = _mm256_and_ps(_mm256_sub_ps(v, mv), _mm256_castsi256_ps(m));
            q = _mm256_fmadd_ps(c, c, q);
        });
        let inv = _mm256_set1_ps(1.0 / (hsum(q) / d as f32 + eps).sqrt());
        chunks(d, |i, m| unsafe {
            let v = _mm256_sub_ps(_mm256_maskload_ps(xp.add(i), m), mv);
            let r = _mm256_fmadd_ps(
                _mm256_mul_ps(v, inv),
                _mm256_maskload_ps(gp.add(i), m),
                _mm256_maskload_ps(bp.add(i), m),
            );
            _mm256_maskstore_ps(yp.add(i), m, r);
        });
    }

    /// # Safety
    /// AVX2+FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn softmax_row(row: &mut [f32]) {
        let n = row.len();
        let p = row.as_mut_ptr();
        // SAFETY (every access below): chunk offsets + masked lanes stay below n.
        let mut mx = _mm256_set1_ps(f32::NEG_INFINITY);
        chunks(n, |i, m| {
            let v = unsafe { _mm256_maskload_ps(p.add(i), m) };
            let v = _mm256_blendv_ps(mx, v, _mm256_castsi256_ps(m));
            mx = _mm256_max_ps(mx, v);
        });
        let mv = _mm256_set1_ps(hmax(mx));
        let mut s = _mm256_setzero_ps();
        chunks(n, |i, m| unsafe {
            let e = exp(_mm256_sub_ps(_mm256_maskload_ps(p.add(i), m), mv));
            let e = _mm256_and_ps(e, _mm256_castsi256_ps(m));
            s = _mm256_add_ps(s, e);
            _mm256_maskstore_ps(p.add(i), m, e);
        });
        let inv = _mm256_set1_ps(1.0 / vmath::hsum(s));
        chunks(n, |i, m| unsafe {
            _mm256_maskstore_ps(
                p.add(i),
                m,
                _mm256_mul_ps(_mm256_maskload_ps(p.add(i), m), inv),
            );
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(got: &[f32], want: &[f32]) -> bool {
        let scale = want.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        got.iter()
            .zip(want)
            .all(|(g, w)| (g - w).abs() <= 1e-4 * scale)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn layer_norm_matches_reference(rows in 1usize..6, d in 1usize..70, seed in 0u32..1000) {
            let x: Vec<f32> = (0..rows * d).map(|i| ((i as u32 * 7919 + seed) % 997) as f32 / 97.0 - 5.0).collect();
            let g: Vec<f32> = (0..d).map(|i| 1.0 + (i % 5) as f32 * 0.1).collect();
            let b: Vec<f32> = (0..d).map(|i| (i % 3) as f32 * 0.1 - 0.1).collect();
            let mut want = vec![0.0; rows * d];
            let mut got = vec![0.0; rows * d];
            reference_layer_norm(rows, d, 1e-5, &x, &g, &b, &mut want);
            layer_norm(rows, d, 1e-5, &x, &g, &b, &mut got);
            prop_assert!(close(&got, &want), "{got:?} vs {want:?}");
        }

        #[test]
        fn softmax_matches_reference(rows in 1usize..6, n in 1usize..70, seed in 0u32..1000) {
            let x: Vec<f32> = (0..rows * n).map(|i| ((i as u32 * 7919 + seed) % 997) as f32 / 31.0 - 16.0).collect();
            let mut want = x.clone();
            let mut got = x;
            reference_softmax_rows(rows, n, &mut want);
            softmax_rows(rows, n, &mut got);
            prop_assert!(close(&got, &want), "{got:?} vs {want:?}");
        }
    }
}
