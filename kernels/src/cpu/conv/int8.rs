//! int8 convolution for the expert ResNets: per-output-channel symmetric int8 weights,
//! per-tensor asymmetric 7-bit activations, int8 × uint7 → int32 accumulation.
//!
//! Why 7-bit activations: on AVX2 without VNNI the fast path is `vpmaddubsw` (u8 × i8 pairs
//! summed into saturating i16). With activations in 0..=127 and weights in −127..=127 a pair
//! sums to at most 2·127·127 = 32 258 < 32 767, so it never saturates; full 8-bit
//! activations would (2·255·127). The zero point makes signed inputs (the normalised image)
//! representable; after a ReLU it is 0.
//!
//! Layout: weights packed `[out_c, k_padded]` (k = in_c·kh·kw, zero padded to a multiple of
//! 32); the input is quantised and im2col'ed into `[out_h·out_w, k_padded]` (each output
//! pixel's patch contiguous), padding pixels = the zero point (i.e. 0.0).

use super::Conv2dShape;
use crate::cpu::Activation;

/// Elements of k per SIMD step.
pub const K_BLOCK: usize = 32;

/// Symmetric per-output-channel int8 weights of one convolution.
#[derive(Debug, Clone, PartialEq)]
pub struct QuantizedWeights {
    /// `[out_c, k_padded]`, values in −127..=127.
    pub data: Vec<i8>,
    /// Per output channel: real weight = data · scale.
    pub scales: Vec<f32>,
    /// Per output channel: Σₖ data (for the activation zero-point correction).
    pub row_sums: Vec<i32>,
    /// Output channels (rows of `data`).
    pub out_c: usize,
    /// Depth of one row before padding (for a conv, `in_c · kh · kw`).
    pub k: usize,
    /// Row length of `data`: `k` rounded up to a multiple of [`K_BLOCK`], zero-filled.
    pub k_padded: usize,
}

impl QuantizedWeights {
    /// Quantises `w` (`[out_c, k]` row-major, e.g. a folded conv weight).
    pub fn quantize(w: &[f32], out_c: usize, k: usize) -> Self {
        let k_padded = k.div_ceil(K_BLOCK) * K_BLOCK;
        let mut data = vec![0i8; out_c * k_padded];
        let mut scales = vec![0f32; out_c];
        let mut row_sums = vec![0i32; out_c];
        for oc in 0..out_c {
            let row = &w[oc * k..(oc + 1) * k];
            let max = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            let scale = if max > 0.0 { max / 127.0 } else { 1.0 };
            scales[oc] = scale;
            let dst = &mut data[oc * k_padded..oc * k_padded + k];
            let mut sum = 0i32;
            for (d, &v) in dst.iter_mut().zip(row) {
                let q = (v / scale).round().clamp(-127.0, 127.0) as i8;
                *d = q;
                sum += i32::from(q);
            }
            row_sums[oc] = sum;
        }
        Self {
            data,
            scales,
            row_sums,
            out_c,
            k,
            k_padded,
        }
    }
}

/// Per-tensor activation quantisation: q = clamp(round(x / scale) + zero_point, 0, 127).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActivationQuant {
    /// Real value of one quantisation step.
    pub scale: f32,
    /// The quantised value of 0.0.
    pub zero_point: u8,
}

impl ActivationQuant {
    /// Covers `[min, max]` (min ≤ 0 ≤ max is widened to include 0 so that padding is exact).
    pub fn from_range(min: f32, max: f32) -> Self {
        let (min, max) = (min.min(0.0), max.max(0.0));
        let span = (max - min).max(1e-8);
        let scale = span / 127.0;
        let zero_point = (-min / scale).round().clamp(0.0, 127.0) as u8;
        Self { scale, zero_point }
    }

    /// `x` quantised: `clamp(round(x / scale) + zero_point, 0, 127)`.
    #[inline]
    pub fn quantize(&self, x: f32) -> u8 {
        ((x / self.scale).round() + f32::from(self.zero_point)).clamp(0.0, 127.0) as u8
    }
}

/// Scratch bytes [`conv2d_int8`] needs: the quantised input, then its im2col matrix.
pub const fn scratch_len(s: &Conv2dShape, k_padded: usize) -> usize {
    s.input_len() + s.out_h() * s.out_w() * k_padded
}

/// Output pixels per tile: a tile's im2col rows (16 × k_padded bytes) stay in L1 while
/// every output channel's weights stream past them.
const PIXEL_TILE: usize = 16;

/// y = act(conv(x, w) + b + residual) with int8 weights and 7-bit activations.
pub fn conv2d_int8(
    s: &Conv2dShape,
    x: &[f32],
    w: &QuantizedWeights,
    aq: ActivationQuant,
    b: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
    scratch: &mut [u8],
) {
    let (oh, ow) = (s.out_h(), s.out_w());
    let n = oh * ow;
    let kp = w.k_padded;
    let Some((xq, rest)) = scratch.split_at_mut_checked(s.input_len()) else {
        return;
    };
    let Some(cols) = rest.get_mut(..n * kp) else {
        return;
    };
    quantize_input(x, aq, xq);
    im2col_u8(s, xq, aq.zero_point, kp, cols);
    let cols = &*cols;
    let half = (w.out_c / 2) & !3;
    let Some((y_lo, y_hi)) = y.get_mut(..w.out_c * n).map(|y| y.split_at_mut(half * n)) else {
        return;
    };
    // Two threads split the output channels (a robot computer's 2 big cores); the epilogue
    // runs in the same pass while the accumulators are hot.
    let run = |oc0: usize, oc1: usize, out: &mut [f32]| {
        let mut p0 = 0;
        while p0 < n {
            let p1 = (p0 + PIXEL_TILE).min(n);
            let mut oc = oc0;
            while oc < oc1 {
                let rows = (oc1 - oc).min(4);
                let mut p = p0;
                while p < p1 {
                    let px = (p1 - p).min(2);
                    let acc = dot_block(cols, &w.data, kp, p, px, oc, rows);
                    for r in 0..rows {
                        let c = oc + r;
                        let correction = i32::from(aq.zero_point) * w.row_sums[c];
                        let scale = aq.scale * w.scales[c];
                        let bias = b.and_then(|b| b.get(c)).copied().unwrap_or(0.0);
                        for q in 0..px {
                            let mut v = (acc[r * 2 + q] - correction) as f32 * scale + bias;
                            if let Some(res) = residual.and_then(|res| res.get(c * n + p + q)) {
                                v += res;
                            }
                            if let Some(slot) = out.get_mut((c - oc0) * n + p + q) {
                                *slot = act.apply(v);
                            }
                        }
                    }
                    p += px;
                }
                oc += rows;
            }
            p0 = p1;
        }
    };
    if n * w.out_c * kp < 1 << 16 {
        run(0, half, y_lo);
        run(half, w.out_c, y_hi);
    } else {
        crate::cpu::parallel::join(|| run(0, half, y_lo), || run(half, w.out_c, y_hi));
    }
}

/// q = round(x / scale) + zero_point, clamped to 0..=127 (written to vectorise).
fn quantize_input(x: &[f32], aq: ActivationQuant, xq: &mut [u8]) {
    let inv = 1.0 / aq.scale;
    let zp = f32::from(aq.zero_point);
    for (q, &v) in xq.iter_mut().zip(x) {
        *q = ((v * inv + zp).clamp(0.0, 127.0) + 0.5) as u8;
    }
}

/// im2cols the quantised input into `[n, kp]` rows; out-of-image taps get the zero point.
fn im2col_u8(s: &Conv2dShape, xq: &[u8], zero_point: u8, kp: usize, cols: &mut [u8]) {
    let (oh, ow) = (s.out_h(), s.out_w());
    let k = s.in_c * s.kh * s.kw;
    for oy in 0..oh {
        for ox in 0..ow {
            let Some(row) = cols.get_mut((oy * ow + ox) * kp..(oy * ow + ox + 1) * kp) else {
                return;
            };
            let x0 = (ox * s.stride) as isize - s.pad as isize;
            let mut i = 0;
            for ic in 0..s.in_c {
                for ky in 0..s.kh {
                    let iy = (oy * s.stride + ky) as isize - s.pad as isize;
                    let dst = &mut row[i..i + s.kw];
                    if iy < 0 || iy >= s.in_h as isize {
                        dst.fill(zero_point);
                    } else if x0 >= 0 && x0 as usize + s.kw <= s.in_w {
                        // The whole kernel row is inside: one copy.
                        let at = (ic * s.in_h + iy as usize) * s.in_w + x0 as usize;
                        match xq.get(at..at + s.kw) {
                            Some(src) => dst.copy_from_slice(src),
                            None => dst.fill(zero_point),
                        }
                    } else {
                        for (kx, d) in dst.iter_mut().enumerate() {
                            let ix = x0 + kx as isize;
                            *d = if ix >= 0 && (ix as usize) < s.in_w {
                                xq.get((ic * s.in_h + iy as usize) * s.in_w + ix as usize)
                                    .copied()
                                    .unwrap_or(zero_point)
                            } else {
                                zero_point
                            };
                        }
                    }
                    i += s.kw;
                }
            }
            // Padding of k multiplies zero weights; keep it defined.
            row[k..].fill(0);
        }
    }
}

/// Dots of `px` (1–2) im2col rows starting at pixel `p` with `rows` (1–4) weight rows
/// starting at channel `oc`: `acc[r * 2 + q]`.
#[inline]
fn dot_block(
    cols: &[u8],
    wdata: &[i8],
    kp: usize,
    p: usize,
    px: usize,
    oc: usize,
    rows: usize,
) -> [i32; 8] {
    let mut acc = [0i32; 8];
    #[cfg(target_arch = "x86_64")]
    {
        if rows == 4
            && px == 2
            && vnni()
            && let (Some(a), Some(wr)) = (
                cols.get(p * kp..(p + 2) * kp),
                wdata.get(oc * kp..(oc + 4) * kp),
            )
        {
            // SAFETY: AVX-512 VNNI + VL are available; the slices hold 2 and 4 rows of kp bytes.
            unsafe { dot_4x2_vnni(a, wr, kp, &mut acc) };
            return acc;
        }
        if rows == 4
            && px == 2
            && crate::cpu::isa::caps().avx2_fma
            && let (Some(a), Some(wr)) = (
                cols.get(p * kp..(p + 2) * kp),
                wdata.get(oc * kp..(oc + 4) * kp),
            )
        {
            // SAFETY: AVX2 is available; the slices hold 2 and 4 rows of kp bytes.
            unsafe { dot_4x2_avx2(a, wr, kp, &mut acc) };
            return acc;
        }
    }
    for r in 0..rows {
        for q in 0..px {
            let a = cols.get((p + q) * kp..(p + q + 1) * kp).unwrap_or(&[]);
            let b = wdata.get((oc + r) * kp..(oc + r + 1) * kp).unwrap_or(&[]);
            acc[r * 2 + q] = dot_u8_i8(a, b);
        }
    }
    acc
}

/// AVX-512 VNNI (`vpdpbusd`: u8 × i8 → i32 in one instruction) is present. The results are
/// bit-identical to the AVX2 path: neither saturates with 7-bit activations.
#[cfg(target_arch = "x86_64")]
fn vnni() -> bool {
    crate::cpu::isa::caps().avx512_vnni
}

/// [`dot_4x2_avx2`] with `vpdpbusd` on 256-bit registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512vnni,avx512vl,avx512f,avx2")]
unsafe fn dot_4x2_vnni(a: &[u8], w: &[i8], kp: usize, acc: &mut [i32; 8]) {
    use std::arch::x86_64::*;
    let mut s = [_mm256_setzero_si256(); 8];
    let mut i = 0;
    while i + K_BLOCK <= kp {
        // SAFETY: a holds 2·kp bytes and w 4·kp; i + 32 ≤ kp.
        let (a0, a1) = unsafe {
            (
                _mm256_loadu_si256(a.as_ptr().add(i).cast()),
                _mm256_loadu_si256(a.as_ptr().add(kp + i).cast()),
            )
        };
        for r in 0..4 {
            let wr = unsafe { _mm256_loadu_si256(w.as_ptr().add(r * kp + i).cast()) };
            s[r * 2] = _mm256_dpbusd_epi32(s[r * 2], a0, wr);
            s[r * 2 + 1] = _mm256_dpbusd_epi32(s[r * 2 + 1], a1, wr);
        }
        i += K_BLOCK;
    }
    for (slot, v) in acc.iter_mut().zip(s) {
        let lo = _mm256_castsi256_si128(v);
        let hi = _mm256_extracti128_si256(v, 1);
        let t = _mm_add_epi32(lo, hi);
        let t = _mm_add_epi32(t, _mm_shuffle_epi32(t, 0b01_00_11_10));
        let t = _mm_add_epi32(t, _mm_shuffle_epi32(t, 0b10_11_00_01));
        *slot = _mm_cvtsi128_si32(t);
    }
}

/// 4 weight rows × 2 activation rows: 8 accumulators share every load.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_4x2_avx2(a: &[u8], w: &[i8], kp: usize, acc: &mut [i32; 8]) {
    use std::arch::x86_64::*;
    let ones = _mm256_set1_epi16(1);
    let mut s = [_mm256_setzero_si256(); 8];
    let mut i = 0;
    while i + K_BLOCK <= kp {
        // SAFETY: a holds 2·kp bytes and w 4·kp; i + 32 ≤ kp.
        let (a0, a1) = unsafe {
            (
                _mm256_loadu_si256(a.as_ptr().add(i).cast()),
                _mm256_loadu_si256(a.as_ptr().add(kp + i).cast()),
            )
        };
        for r in 0..4 {
            let wr = unsafe { _mm256_loadu_si256(w.as_ptr().add(r * kp + i).cast()) };
            let p0 = _mm256_madd_epi16(_mm256_maddubs_epi16(a0, wr), ones);
            let p1 = _mm256_madd_epi16(_mm256_maddubs_epi16(a1, wr), ones);
            s[r * 2] = _mm256_add_epi32(s[r * 2], p0);
            s[r * 2 + 1] = _mm256_add_epi32(s[r * 2 + 1], p1);
        }
        i += K_BLOCK;
    }
    for (slot, v) in acc.iter_mut().zip(s) {
        let lo = _mm256_castsi256_si128(v);
        let hi = _mm256_extracti128_si256(v, 1);
        let t = _mm_add_epi32(lo, hi);
        let t = _mm_add_epi32(t, _mm_shuffle_epi32(t, 0b01_00_11_10));
        let t = _mm_add_epi32(t, _mm_shuffle_epi32(t, 0b10_11_00_01));
        *slot = _mm_cvtsi128_si32(t);
    }
}

/// `Σ a[i]·b[i]` for u8 `a` (0..=127) and i8 `b`, lengths a multiple of [`K_BLOCK`].
#[inline]
pub fn dot_u8_i8(a: &[u8], b: &[i8]) -> i32 {
    #[cfg(target_arch = "x86_64")]
    {
        if crate::cpu::isa::caps().avx2_fma {
            // SAFETY: AVX2 is available (checked above).
            return unsafe { dot_u8_i8_avx2(a, b) };
        }
    }
    dot_u8_i8_portable(a, b)
}

/// The portable fallback (and the reference).
pub fn dot_u8_i8_portable(a: &[u8], b: &[i8]) -> i32 {
    a.iter()
        .zip(b)
        .map(|(&x, &w)| i32::from(x) * i32::from(w))
        .sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_u8_i8_avx2(a: &[u8], b: &[i8]) -> i32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len()) / K_BLOCK * K_BLOCK;
    let ones = _mm256_set1_epi16(1);
    let mut acc = _mm256_setzero_si256();
    let mut i = 0;
    while i < n {
        // SAFETY: i + 32 ≤ n ≤ both lengths; unaligned loads.
        let va = unsafe { _mm256_loadu_si256(a.as_ptr().add(i).cast()) };
        let vb = unsafe { _mm256_loadu_si256(b.as_ptr().add(i).cast()) };
        // u8 × i8 pairs → i16 (no saturation for 7-bit activations), then pairs → i32.
        let pairs = _mm256_maddubs_epi16(va, vb);
        acc = _mm256_add_epi32(acc, _mm256_madd_epi16(pairs, ones));
        i += K_BLOCK;
    }
    let lo = _mm256_castsi256_si128(acc);
    let hi = _mm256_extracti128_si256(acc, 1);
    let s = _mm_add_epi32(lo, hi);
    let s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0b01_00_11_10));
    let s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0b10_11_00_01));
    let tail: i32 = a[n..]
        .iter()
        .zip(&b[n..])
        .map(|(&x, &w)| i32::from(x) * i32::from(w))
        .sum();
    _mm_cvtsi128_si32(s) + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::conv::gemm::conv2d;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn simd_dot_equals_portable(len in 1usize..8, seed in any::<u64>()) {
            let n = len * K_BLOCK;
            let mut s = seed;
            let mut next = || { s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); (s >> 33) as u32 };
            let a: Vec<u8> = (0..n).map(|_| (next() % 128) as u8).collect();
            let b: Vec<i8> = (0..n).map(|_| ((next() % 255) as i32 - 127) as i8).collect();
            prop_assert_eq!(dot_u8_i8(&a, &b), dot_u8_i8_portable(&a, &b));
        }

        #[test]
        fn int8_conv_tracks_f32(in_c in 1usize..6, out_c in 1usize..9, k in prop_oneof![Just(1usize), Just(3)],
                                stride in 1usize..3, hw in 4usize..11, seed in any::<u64>()) {
            let s = Conv2dShape { in_c, in_h: hw, in_w: hw + 1, out_c, kh: k, kw: k, stride, pad: k / 2 };
            let mut st = seed;
            let mut next = || { st = st.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); ((st >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0 };
            let x: Vec<f32> = (0..s.input_len()).map(|_| next()).collect();
            let w: Vec<f32> = (0..s.weight_len()).map(|_| next()).collect();
            let b: Vec<f32> = (0..out_c).map(|_| next()).collect();
            let mut want = vec![0.0; s.output_len()];
            conv2d(&s, &x, &w, Some(&b), None, Activation::None, &mut want, &mut []);
            let qw = QuantizedWeights::quantize(&w, out_c, in_c * k * k);
            let aq = ActivationQuant::from_range(-1.0, 1.0);
            let mut got = vec![0.0; s.output_len()];
            let mut scratch = vec![0u8; scratch_len(&s, qw.k_padded)];
            conv2d_int8(&s, &x, &qw, aq, Some(&b), None, Activation::None, &mut got, &mut scratch);
            // Error budget: 7-bit activations (step 2/127) and 8-bit weights over k taps.
            let taps = (in_c * k * k) as f32;
            let tol = taps.sqrt() * (2.0 / 127.0) + 1e-3;
            for (g, w) in got.iter().zip(&want) {
                prop_assert!((g - w).abs() <= tol, "{} vs {} (tol {})", g, w, tol);
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn simd_blocks_agree_bit_for_bit() {
        // Every x86-64 CPU this project runs on has AVX2; one without it fails here loudly
        // rather than passing without comparing anything.
        assert!(
            std::is_x86_feature_detected!("avx2"),
            "this test compares the AVX2 blocks: the CPU has no AVX2"
        );
        let kp = 5 * K_BLOCK;
        let mut st = 7u64;
        let mut next = || {
            st = st
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (st >> 33) as u32
        };
        let a: Vec<u8> = (0..2 * kp).map(|_| (next() % 128) as u8).collect();
        let w: Vec<i8> = (0..4 * kp)
            .map(|_| ((next() % 255) as i32 - 127) as i8)
            .collect();
        let mut want = [0i32; 8];
        for r in 0..4 {
            for q in 0..2 {
                want[r * 2 + q] =
                    dot_u8_i8_portable(&a[q * kp..(q + 1) * kp], &w[r * kp..(r + 1) * kp]);
            }
        }
        let mut got = [0i32; 8];
        // SAFETY: AVX2 checked above; the slices hold 2 and 4 rows.
        unsafe { dot_4x2_avx2(&a, &w, kp, &mut got) };
        assert_eq!(got, want);
        if vnni() {
            let mut got = [0i32; 8];
            // SAFETY: VNNI checked by vnni().
            unsafe { dot_4x2_vnni(&a, &w, kp, &mut got) };
            assert_eq!(got, want);
        }
    }

    #[test]
    fn zero_point_makes_padding_exact() {
        let aq = ActivationQuant::from_range(-2.0, 3.0);
        let zp = aq.zero_point;
        assert_eq!(aq.quantize(0.0), zp);
        assert!((f32::from(aq.quantize(3.0) - zp) * aq.scale - 3.0).abs() < aq.scale);
    }
}
