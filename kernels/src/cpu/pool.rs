//! Pooling over NCHW feature maps.

use super::parallel::{self, SharedMut};

/// Max pooling `k×k`, stride, zero-free padding (padded cells never win), like PyTorch.
/// ResNet's stem pool (3×3, stride 2, padding 1) runs in AVX-512 registers where the CPU
/// has it, its output rows split in two halves ([`parallel::join`]); otherwise channels are
/// split in two, windows are clamped to the image (no per-tap bounds tests) and the max is
/// separable (rows, then columns). Short slices, a window that does not fit, rows wider
/// than 2048 or padding over 8 take [`reference_max_pool2d`].
pub fn max_pool2d(
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
    x: &[f32],
    y: &mut [f32],
) {
    if k == 0 || stride == 0 || h + 2 * pad < k || w + 2 * pad < k || pad >= k {
        return reference_max_pool2d(c, h, w, k, stride, pad, x, y);
    }
    let oh = (h + 2 * pad - k) / stride + 1;
    let ow = (w + 2 * pad - k) / stride + 1;
    if x.len() < c * h * w || y.len() < c * oh * ow || w > MAX_W || pad > MAX_PAD {
        return reference_max_pool2d(c, h, w, k, stride, pad, x, y);
    }
    // Window of output o along an axis of length `len`: [lo, hi), never empty (pad < k).
    let window = |o: usize, len: usize| {
        let start = o * stride;
        let lo = start.saturating_sub(pad);
        let hi = (start + k - pad).min(len);
        (lo, hi)
    };
    let two_threads = c * oh * ow * k * k >= 1 << 16 && !super::conv::single_threaded();
    #[cfg(target_arch = "x86_64")]
    if k == 3 && stride == 2 && pad == 1 && super::sgemm::Isa::detect() == super::sgemm::Isa::Avx512
    {
        // Split by output rows, not channels: the stem conv before (and layer1's Winograd
        // after) split the image the same way (top half on one core), so each core pools
        // what it wrote and writes what it will read.
        let out = SharedMut(y.as_mut_ptr());
        let rows = |r: std::ops::Range<usize>| {
            for ch in 0..c {
                let plane = &x[ch * h * w..(ch + 1) * h * w];
                // SAFETY: AVX-512F detected; plane holds h·w and y c·oh·ow (checked above);
                // the halves' row ranges are disjoint.
                unsafe {
                    let dst = out.ptr().add(ch * oh * ow);
                    x86::max_pool_3x3_s2_p1(h, w, plane, dst, r.clone());
                }
            }
        };
        if two_threads {
            parallel::join(|| rows(0..oh / 2), || rows(oh / 2..oh));
        } else {
            rows(0..oh);
        }
        return;
    }
    let (y_lo, y_hi) = y[..c * oh * ow].split_at_mut(c / 2 * oh * ow);
    let channels = |c0: usize, out: &mut [f32]| {
        // Separable: the max over the window's rows (elementwise, vectorised) into a stack
        // row, then over the window's columns of that row.
        // The stack row is padded with −∞ (`pad` cells each side), so every window is
        // `k` cells from `ox · stride`.
        let mut rowmax = [f32::NEG_INFINITY; MAX_W + 2 * MAX_PAD];
        let (mut even, mut odd) = (
            [0.0f32; MAX_W / 2 + MAX_PAD + 1],
            [0.0f32; MAX_W / 2 + MAX_PAD + 1],
        );
        for (i, dst) in out.chunks_exact_mut(oh * ow).enumerate() {
            let ch = c0 + i;
            let plane = &x[ch * h * w..(ch + 1) * h * w];
            for oy in 0..oh {
                let (y0, y1) = window(oy, h);
                let acc = &mut rowmax[pad..pad + w];
                acc.copy_from_slice(&plane[y0 * w..(y0 + 1) * w]);
                for row in plane[(y0 + 1) * w..y1 * w].chunks_exact(w) {
                    for (a, &v) in acc.iter_mut().zip(row) {
                        *a = a.max(v);
                    }
                }
                let padded = &rowmax[..w + 2 * pad];
                let dst = &mut dst[oy * ow..(oy + 1) * ow];
                if k == 3 && stride == 2 {
                    // ResNet's stem pool: out[o] = max(p[2o], p[2o + 1], p[2o + 2]), on
                    // de-interleaved even/odd cells so both loops vectorise.
                    let n = padded.len() / 2;
                    for ((e, o), pair) in even
                        .iter_mut()
                        .zip(odd.iter_mut())
                        .zip(padded.chunks_exact(2))
                    {
                        *e = pair[0];
                        *o = pair[1];
                    }
                    even[n] = padded.get(2 * n).copied().unwrap_or(f32::NEG_INFINITY);
                    for (o, d) in dst.iter_mut().enumerate() {
                        *d = even[o].max(odd[o]).max(even[o + 1]);
                    }
                } else {
                    for (o, d) in dst.iter_mut().enumerate() {
                        let win = &padded[o * stride..o * stride + k];
                        *d = win.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    }
                }
            }
        }
    };
    if two_threads {
        parallel::join(|| channels(0, y_lo), || channels(c / 2, y_hi));
    } else {
        channels(0, y_lo);
        channels(c / 2, y_hi);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// ResNet's stem pool (3×3, stride 2, padding 1) of one `h × w` plane, in registers:
    /// per 16 outputs, the column max of 32 input columns over the window's rows, split
    /// into even and odd columns (out[o] = max(v[2o − 1], v[2o], v[2o + 1]), where v[2o − 1]
    /// is the odd vector shifted by one lane, its first lane the previous group's last).
    /// Masked loads read nothing past a row (the lanes take −∞). Writes output rows `rows`
    /// only. On the stem's 64×60×80: 41 µs against the separable path's 133 on one thread,
    /// 22–28 against 70 on two.
    ///
    /// # Safety
    /// AVX-512F; `plane` holds `h · w` floats and `out` `oh · ow`; h, w ≥ 1; no one else
    /// writes these rows.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn max_pool_3x3_s2_p1(
        h: usize,
        w: usize,
        plane: &[f32],
        out: *mut f32,
        rows: std::ops::Range<usize>,
    ) {
        let (oh, ow) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
        let ninf = _mm512_set1_ps(f32::NEG_INFINITY);
        let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
        let cols = |from: usize| -> u16 {
            let n = w.saturating_sub(from).min(16);
            ((1u32 << n) - 1) as u16
        };
        for oy in rows.start..rows.end.min(oh) {
            let (r0, r1) = ((2 * oy).saturating_sub(1), (2 * oy + 1).min(h - 1));
            let mut carry = ninf;
            for g in 0..ow.div_ceil(16) {
                let c0 = 32 * g;
                let (m0, m1) = (cols(c0), cols(c0 + 16));
                let (mut v0, mut v1) = (ninf, ninf);
                for r in r0..=r1 {
                    // SAFETY: masked lanes are columns < w of row r < h.
                    unsafe {
                        let row = plane.as_ptr().add(r * w);
                        if m0 != 0 {
                            v0 = _mm512_max_ps(v0, _mm512_mask_loadu_ps(ninf, m0, row.add(c0)));
                        }
                        if m1 != 0 {
                            v1 =
                                _mm512_max_ps(v1, _mm512_mask_loadu_ps(ninf, m1, row.add(c0 + 16)));
                        }
                    }
                }
                let e = _mm512_permutex2var_ps(v0, even, v1);
                let o = _mm512_permutex2var_ps(v0, odd, v1);
                // [carry[15], o[0..15]]: v[2o − 1] for this group's outputs.
                let before = _mm512_castsi512_ps(_mm512_alignr_epi32::<15>(
                    _mm512_castps_si512(o),
                    _mm512_castps_si512(carry),
                ));
                let m = _mm512_max_ps(_mm512_max_ps(e, o), before);
                let n = (ow - 16 * g).min(16);
                // SAFETY: outputs oy·ow + 16g .. + n < oh·ow.
                unsafe {
                    _mm512_mask_storeu_ps(out.add(oy * ow + 16 * g), ((1u32 << n) - 1) as u16, m)
                };
                carry = o;
            }
        }
    }
}

/// Widest input row the fast path takes (a stack buffer); wider ones take the reference.
const MAX_W: usize = 2048;
/// Widest padding the fast path takes (the stack row's −∞ border).
const MAX_PAD: usize = 8;

/// The naive, bounds-checked max pool: the oracle of [`max_pool2d`].
pub fn reference_max_pool2d(
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
    x: &[f32],
    y: &mut [f32],
) {
    let oh = (h + 2 * pad - k) / stride + 1;
    let ow = (w + 2 * pad - k) / stride + 1;
    for ch in 0..c {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut m = f32::NEG_INFINITY;
                for ky in 0..k {
                    let iy = (oy * stride + ky) as isize - pad as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    for kx in 0..k {
                        let ix = (ox * stride + kx) as isize - pad as isize;
                        if ix < 0 || ix >= w as isize {
                            continue;
                        }
                        let v = x
                            .get((ch * h + iy as usize) * w + ix as usize)
                            .copied()
                            .unwrap_or(f32::NEG_INFINITY);
                        m = m.max(v);
                    }
                }
                if let Some(slot) = y.get_mut((ch * oh + oy) * ow + ox) {
                    *slot = m;
                }
            }
        }
    }
}

/// Mean over each channel's `hw` values: `[c, hw]` → `[c]`.
pub fn global_avg_pool(c: usize, hw: usize, x: &[f32], y: &mut [f32]) {
    for (ch, slot) in y.iter_mut().enumerate().take(c) {
        let plane = x.get(ch * hw..(ch + 1) * hw).unwrap_or(&[]);
        *slot = plane.iter().sum::<f32>() / hw.max(1) as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// `max_pool2d` (into NaN-filled output) and the reference on seeded integer-valued
    /// data: (fast, reference).
    fn fast_and_reference(
        c: usize,
        h: usize,
        w: usize,
        k: usize,
        stride: usize,
        pad: usize,
        seed: u32,
    ) -> (Vec<f32>, Vec<f32>) {
        let x: Vec<f32> = (0..c * h * w)
            .map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 1000) as f32 - 500.0)
            .collect();
        let oh = (h + 2 * pad - k) / stride + 1;
        let ow = (w + 2 * pad - k) / stride + 1;
        let mut want = vec![0.0; c * oh * ow];
        let mut got = vec![f32::NAN; c * oh * ow];
        reference_max_pool2d(c, h, w, k, stride, pad, &x, &mut want);
        max_pool2d(c, h, w, k, stride, pad, &x, &mut got);
        (got, want)
    }

    /// Shapes large enough for two threads (the proptests' are not): the stem's, and odd
    /// sizes whose row split is uneven.
    #[test]
    fn two_thread_max_pool_matches_reference() {
        for (c, h, w) in [(64, 60, 80), (17, 61, 45), (9, 33, 130)] {
            let (got, want) = fast_and_reference(c, h, w, 3, 2, 1, 0);
            assert_eq!(got, want, "{c}x{h}x{w}");
        }
    }

    proptest! {
        #[test]
        fn fast_max_pool_matches_reference(
            c in 1usize..6, h in 1usize..20, w in 1usize..20, k in 1usize..4,
            stride in 1usize..3, pad in 0usize..2, seed in 0u32..1000,
        ) {
            prop_assume!(h + 2 * pad >= k && w + 2 * pad >= k);
            let (got, want) = fast_and_reference(c, h, w, k, stride, pad, seed);
            prop_assert_eq!(got, want);
        }

        /// The stem pool's vector path over several 16-output groups (the test above
        /// stays within one): odd and even sizes, the group boundary's carried lane.
        #[test]
        fn stem_max_pool_matches_reference_on_wide_rows(
            c in 1usize..4, h in 1usize..12, w in 20usize..100, seed in 0u32..1000,
        ) {
            let (got, want) = fast_and_reference(c, h, w, 3, 2, 1, seed);
            prop_assert_eq!(got, want);
        }
    }
}
