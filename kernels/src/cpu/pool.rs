//! Pooling over NCHW feature maps.

use super::parallel;

/// Max pooling `k×k`, stride, zero-free padding (padded cells never win), like PyTorch.
/// Channels are split in two halves ([`parallel::join`]); windows are clamped to the image
/// (no per-tap bounds tests) and the max is separable (rows, then columns). Short slices, a
/// window that does not fit, rows wider than 2048 or padding over 8 take
/// [`reference_max_pool2d`].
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
    if c * oh * ow * k * k < 1 << 16 || super::conv::single_threaded() {
        channels(0, y_lo);
        channels(c / 2, y_hi);
    } else {
        parallel::join(|| channels(0, y_lo), || channels(c / 2, y_hi));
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

    proptest! {
        #[test]
        fn fast_max_pool_matches_reference(
            c in 1usize..6, h in 1usize..20, w in 1usize..20, k in 1usize..4,
            stride in 1usize..3, pad in 0usize..2, seed in 0u32..1000,
        ) {
            prop_assume!(h + 2 * pad >= k && w + 2 * pad >= k);
            let x: Vec<f32> = (0..c * h * w)
                .map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 1000) as f32 - 500.0)
                .collect();
            let oh = (h + 2 * pad - k) / stride + 1;
            let ow = (w + 2 * pad - k) / stride + 1;
            let mut want = vec![0.0; c * oh * ow];
            let mut got = vec![f32::NAN; c * oh * ow];
            reference_max_pool2d(c, h, w, k, stride, pad, &x, &mut want);
            max_pool2d(c, h, w, k, stride, pad, &x, &mut got);
            prop_assert_eq!(got, want);
        }
    }
}
