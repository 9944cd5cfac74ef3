//! Convolutions without im2col (AVX-512, and AVX2+FMA): ResNet's conv1 (7×7/2), layer1/layer2 3×3 convs
//! and layer2's stride-2 3×3, where packing the larger im2col panels cost as much as a third
//! of the multiply-adds. (Not the 1×1 strided downsamples: they read a quarter of the input,
//! and the packed path's gather took 0.4× the time of copying all of it into phase planes.)
//!
//! The input is copied into a zero-padded buffer (per half, in its scratch: only the rows
//! that half's panels read, as it claims them; shared, half of it would be read from the
//! other core's cache), split into
//! `stride²` phase planes `xpad[in_c][py][px][ph][pw]` (padded row `y` → plane row
//! `y / stride` of phase `y % stride`, columns likewise; one plane of `(h + 2p) × (w + 2p)`
//! at stride 1). On the plane width `pw`, output position `j' = oy·pw + ox` of depth index
//! `(ic, ky, kx)` reads `xpad[offs[(ic, ky, kx)] + j']`: every depth row of a 48-column
//! panel is 48 contiguous floats at a per-depth offset (a table on the stack), so an 8×48
//! micro-kernel (24 accumulators: more FMAs per load than the packed path's 8×32, measured
//! 10–14 % faster on layer1/2) reads B straight from `xpad` (the taps of a channel share
//! cache lines). Columns `ox ≥ out_w` of the grid are computed and dropped
//! (`(kw − 1) / stride` of every `pw`; used only where that is ≤ 10 %).
//!
//! On AVX2 (16 ymm registers) the same 8×48 tile is six 4×16 sub-tiles per depth block,
//! over the same phase planes and offset table.

use std::arch::x86_64::*;

use super::Conv2dShape;
use crate::cpu::Activation;
use crate::cpu::parallel::{TwoEnded, rows_to_fill};
use crate::cpu::sgemm::{Epilogue, Isa};

const MR: usize = 8;
const NR: usize = 48;
/// Depth indices the stack offset table holds (512 channels × 3×3).
const MAX_DEPTH: usize = 4608;
/// Floats past the planes the last panel may read (zeroed): its 48 columns plus the
/// largest in-row tap offset, `(kw − 1) / stride` ≤ NR.
const SLACK: usize = 2 * NR;
/// Depth block of the AVX2 kernel: its six 4×16 passes over a block find the block's B
/// rows and A in L1.
const AVX2_KC: usize = 128;

/// Phase-plane rows and columns: `ceil((h + 2p) / stride)`, `ceil((w + 2p) / stride)`.
const fn plane_dims(s: &Conv2dShape) -> (usize, usize) {
    (
        (s.in_h + 2 * s.pad).div_ceil(s.stride),
        (s.in_w + 2 * s.pad).div_ceil(s.stride),
    )
}

/// Whether [`run_half`] has a kernel for `isa` on this CPU (a CPUID test): AVX-512F, or
/// AVX2 and FMA.
pub fn runs_on(isa: Isa) -> bool {
    matches!(isa, Isa::Avx512 | Isa::Avx2) && isa.supported()
}

/// Whether [`run_half`] handles this shape (the ISA is checked by the caller).
pub const fn applies(s: &Conv2dShape) -> bool {
    if s.stride == 0 || s.stride > 2 || s.out_h() == 0 || s.out_w() == 0 {
        return false;
    }
    let (_, pw) = plane_dims(s);
    // A 1×1 strided conv reads a quarter of the input: copying all of it into phase planes
    // costs more than the packed path's gather.
    let pointwise_strided = s.kh == 1 && s.kw == 1 && s.stride > 1;
    !pointwise_strided
        && s.depth() <= MAX_DEPTH
        && s.kw <= NR
        && (pw - s.out_w()) * 10 <= pw
        && s.out_h() * pw >= 4 * NR
}

/// Scratch floats one half needs (the padded phase planes + slack).
pub const fn scratch_half(s: &Conv2dShape) -> usize {
    let (ph, pw) = plane_dims(s);
    s.in_c * s.stride * s.stride * ph * pw + SLACK
}

/// 8×48 tile over the full depth, B row `p` at `b + offs[p]`; writes `c` (8×48, stride 48).
///
/// # Safety
/// AVX-512F; `a[i]` readable for `k`, `b + offs[p] .. + 48` readable for every p < k.
#[target_feature(enable = "avx512f")]
unsafe fn kernel_avx512(
    k: usize,
    a: &[*const f32; MR],
    b: *const f32,
    offs: &[u32],
    c: &mut [f32; MR * NR],
) {
    // SAFETY: within the ranges the caller guarantees.
    unsafe {
        let mut acc = [[_mm512_setzero_ps(); 3]; MR];
        for (p, &off) in offs.iter().enumerate().take(k) {
            let bp = b.add(off as usize);
            let b0 = _mm512_loadu_ps(bp);
            let b1 = _mm512_loadu_ps(bp.add(16));
            let b2 = _mm512_loadu_ps(bp.add(32));
            for i in 0..MR {
                let av = _mm512_set1_ps(*a[i].add(p));
                acc[i][0] = _mm512_fmadd_ps(av, b0, acc[i][0]);
                acc[i][1] = _mm512_fmadd_ps(av, b1, acc[i][1]);
                acc[i][2] = _mm512_fmadd_ps(av, b2, acc[i][2]);
            }
        }
        for (i, r) in acc.iter().enumerate() {
            _mm512_storeu_ps(c.as_mut_ptr().add(i * NR), r[0]);
            _mm512_storeu_ps(c.as_mut_ptr().add(i * NR + 16), r[1]);
            _mm512_storeu_ps(c.as_mut_ptr().add(i * NR + 32), r[2]);
        }
    }
}

/// 48-column panels of the output grid.
const fn panels(s: &Conv2dShape) -> usize {
    (s.out_h() * plane_dims(s).1).div_ceil(NR)
}

/// Output-channel parts each panel is split into: two where panels are too few to share
/// evenly (layer2's 3×3 s2 at 120×160 has 7: one core had 4, the other 3 and waited).
const fn parts(s: &Conv2dShape) -> usize {
    if panels(s) < 16 && s.out_c > MR { 2 } else { 1 }
}

/// The work items [`run_half`] claims: every panel's [`parts`].
pub const fn items(s: &Conv2dShape) -> usize {
    panels(s) * parts(s)
}

/// 8×48 tile over the full depth on AVX2: 4×16 sub-tiles (8 accumulators) per depth block
/// of [`avx2_kc`], B row `p` at `b + offs[p]`; writes `c` (8×48, stride 48). (4×24 sub-tiles
/// fill all 16 ymm registers and LLVM spilled accumulators in the loop.)
///
/// # Safety
/// AVX2 and FMA; `a[i]` readable for `k`, `b + offs[p] .. + 48` readable for every p < k.
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel_avx2(
    k: usize,
    a: &[*const f32; MR],
    b: *const f32,
    offs: &[u32],
    c: &mut [f32; MR * NR],
) {
    let kc = avx2_kc();
    for k0 in (0..k).step_by(kc) {
        let k1 = (k0 + kc).min(k);
        for c0 in [0, 16, 32] {
            for r0 in [0, 4] {
                // SAFETY: depth k0 .. k1 ≤ k of A rows r0 .. r0 + 4; columns c0 .. c0 + 16 ≤
                // 48 of B and of c's rows r0 .. r0 + 4.
                unsafe {
                    let ah: [*const f32; 4] = std::array::from_fn(|i| a[r0 + i].add(k0));
                    let cp = c.as_mut_ptr().add(r0 * NR + c0);
                    kernel_4x16(&ah, b.add(c0), &offs[k0..k1], cp, k0 != 0);
                }
            }
        }
    }
}

/// Depth block of the AVX2 direct kernel (`MIDMOE_DIRECT_KC`, for tuning).
fn avx2_kc() -> usize {
    use std::sync::OnceLock;
    static KC: OnceLock<usize> = OnceLock::new();
    *KC.get_or_init(|| {
        std::env::var("MIDMOE_DIRECT_KC")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|&v| v > 0)
            .unwrap_or(AVX2_KC)
    })
}

/// 4×16 over depth `offs.len()`: B row `p` at `b + offs[p]`; writes (`accumulate`: adds to)
/// `c + i·NR .. + 16`.
///
/// # Safety
/// AVX2 and FMA; `a[i]` readable for `offs.len()`, `b + offs[p] .. + 16` for every p;
/// `c + i·NR .. + 16` writable for i < 4.
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel_4x16(
    a: &[*const f32; 4],
    b: *const f32,
    offs: &[u32],
    c: *mut f32,
    accumulate: bool,
) {
    // SAFETY: within the ranges the caller guarantees.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); 2]; 4];
        if accumulate {
            for (i, r) in acc.iter_mut().enumerate() {
                for (q, v) in r.iter_mut().enumerate() {
                    *v = _mm256_loadu_ps(c.add(i * NR + 8 * q));
                }
            }
        }
        for (p, &off) in offs.iter().enumerate() {
            let bp = b.add(off as usize);
            let b0 = _mm256_loadu_ps(bp);
            let b1 = _mm256_loadu_ps(bp.add(8));
            for i in 0..4 {
                let av = _mm256_broadcast_ss(&*a[i].add(p));
                acc[i][0] = _mm256_fmadd_ps(av, b0, acc[i][0]);
                acc[i][1] = _mm256_fmadd_ps(av, b1, acc[i][1]);
            }
        }
        for (i, r) in acc.iter().enumerate() {
            for (q, &v) in r.iter().enumerate() {
                _mm256_storeu_ps(c.add(i * NR + 8 * q), v);
            }
        }
    }
}

/// Half `h` of a direct conv on `isa`'s kernel: pads `x` into `xpad`, then claims work
/// items (a panel's part of the output channels) from its end of `work` (made for
/// [`items`]`(s)`). Does nothing unless [`runs_on`]`(isa)` (checked here too).
///
/// # Safety
/// [`applies`]`(s)`; `x`, `w`, `y` and the epilogue slices as long as the shape needs;
/// `xpad` ≥ [`scratch_half`] floats, this half's own; `y` is written only in the panels
/// this call claims.
#[allow(clippy::too_many_arguments)]
pub unsafe fn run_half(
    isa: Isa,
    s: &Conv2dShape,
    x: &[f32],
    w: *const f32,
    y: *mut f32,
    epi: &Epilogue<'_>,
    xpad: &mut [f32],
    h: usize,
    work: &TwoEnded,
) {
    if !runs_on(isa) {
        return;
    }
    // SAFETY: the ISA was detected just above; the rest is the caller's contract.
    unsafe {
        if isa == Isa::Avx512 {
            run_half_avx512(s, x, w, y, epi, xpad, h, work)
        } else {
            run_half_avx2(s, x, w, y, epi, xpad, h, work)
        }
    }
}

/// [`run_half`] on AVX-512.
///
/// # Safety
/// AVX-512F; see [`run_half`].
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
unsafe fn run_half_avx512(
    s: &Conv2dShape,
    x: &[f32],
    w: *const f32,
    y: *mut f32,
    epi: &Epilogue<'_>,
    xpad: &mut [f32],
    h: usize,
    work: &TwoEnded,
) {
    // SAFETY: forwarded contract.
    unsafe { run_half_body::<true>(s, x, w, y, epi, xpad, h, work) }
}

/// [`run_half`] on AVX2 and FMA.
///
/// # Safety
/// AVX2 and FMA; see [`run_half`].
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_half_avx2(
    s: &Conv2dShape,
    x: &[f32],
    w: *const f32,
    y: *mut f32,
    epi: &Epilogue<'_>,
    xpad: &mut [f32],
    h: usize,
    work: &TwoEnded,
) {
    // SAFETY: forwarded contract.
    unsafe { run_half_body::<false>(s, x, w, y, epi, xpad, h, work) }
}

/// The body of [`run_half`], inlined into each ISA's wrapper (so the fill and the epilogue
/// compile for its features): AVX-512 kernels where `AVX512`, else AVX2 ones.
///
/// # Safety
/// AVX-512F where `AVX512`, else AVX2 and FMA; see [`run_half`].
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn run_half_body<const AVX512: bool>(
    s: &Conv2dShape,
    x: &[f32],
    w: *const f32,
    y: *mut f32,
    epi: &Epilogue<'_>,
    xpad: &mut [f32],
    h: usize,
    work: &TwoEnded,
) {
    let st = s.stride;
    let (ph, pw) = plane_dims(s);
    let (m, k, ow) = (s.out_c, s.depth(), s.out_w());
    let n = s.out_h() * ow;
    let grid = s.out_h() * pw;
    if work.done() {
        return;
    }
    // Zero-padded phase planes, filled per claimed panel: only the padded rows this half's
    // panels read (its panels are contiguous, from its end of `work`). Filled up front, the
    // whole copy had been paid by both halves.
    let plane = ph * pw;
    let total = s.in_c * st * st * plane;
    xpad[total..total + SLACK].fill(0.0);
    let mut filled = 0..0;
    let mut offs = [0u32; MAX_DEPTH];
    let mut d = 0;
    for ic in 0..s.in_c {
        for ky in 0..s.kh {
            for kx in 0..s.kw {
                let phase = (ic * st + ky % st) * st + kx % st;
                offs[d] = (phase * plane + (ky / st) * pw + kx / st) as u32;
                d += 1;
            }
        }
    }
    let mut tile = [0.0f32; MR * NR];
    let (parts, m_tiles) = (parts(s), m.div_ceil(MR));
    while let Some(item) = work.claim(h) {
        let (p, part) = (item / parts, item % parts);
        let j0 = p * NR;
        // Padded rows grid rows oy0 ..= oy1 read: st·oy0 .. st·oy1 + kh. (Dropped columns
        // at a row's end may read past it, into rows not filled here: their lanes are never
        // stored.)
        let (oy0, oy1) = (j0 / pw, ((j0 + NR).min(grid) - 1) / pw);
        let need = st * oy0..(st * oy1 + s.kh).min(ph * st);
        for rows in rows_to_fill(&mut filled, need) {
            fill_rows(s, x, xpad, rows);
        }
        // Valid lanes of each 16-column vector and the output index of the first one,
        // once per panel: dropped columns sit at grid row ends, so a vector's valid lanes
        // land on consecutive outputs (compress-stored below).
        let mut masks = [0u16; NR / 16];
        let mut first = [0usize; NR / 16];
        let (mut oy, mut ox) = (j0 / pw, j0 % pw);
        for q in 0..NR.min(grid - j0) {
            if ox < ow {
                if masks[q / 16] == 0 {
                    first[q / 16] = oy * ow + ox;
                }
                masks[q / 16] |= 1 << (q % 16);
            }
            ox += 1;
            if ox == pw {
                (oy, ox) = (oy + 1, 0);
            }
        }
        let tiles = m_tiles * part / parts..m_tiles * (part + 1) / parts;
        for m0 in tiles.map(|t| t * MR) {
            // SAFETY: rows clamped to m − 1; B reads end before the planes + SLACK (the
            // largest offset plus the last panel's 48 columns, see SLACK).
            let a: [*const f32; MR] =
                std::array::from_fn(|i| unsafe { w.add((m0 + i).min(m - 1) * k) });
            unsafe {
                if AVX512 {
                    kernel_avx512(k, &a, xpad.as_ptr().add(j0), &offs[..k], &mut tile)
                } else {
                    kernel_avx2(k, &a, xpad.as_ptr().add(j0), &offs[..k], &mut tile)
                }
            };
            for r in 0..MR.min(m - m0) {
                let row = m0 + r;
                let bias = epi.bias.and_then(|b| b.get(row)).copied().unwrap_or(0.0);
                for (v, (&mask, &at)) in masks.iter().zip(&first).enumerate() {
                    let src = &tile[r * NR + v * 16..r * NR + v * 16 + 16];
                    // SAFETY: the enabled lanes are outputs row·n + at + rank < m·n of this
                    // half's panel; the residual has m·n elements (checked by conv2d).
                    unsafe {
                        let (dst, at) = (y.add(row * n + at), row * n + at);
                        if AVX512 {
                            store_row_avx512(src, mask, bias, epi, dst, at)
                        } else {
                            store_row_avx2(src, mask, bias, epi, dst, at)
                        }
                    };
                }
            }
        }
    }
}

/// Padded rows `ys` of every channel into their phase planes: each plane row (one per
/// column phase) zeroed, then the input row's values de-interleaved by column phase.
fn fill_rows(s: &Conv2dShape, x: &[f32], xpad: &mut [f32], ys: std::ops::Range<usize>) {
    let st = s.stride;
    let (ph, pw) = plane_dims(s);
    let plane = ph * pw;
    for ic in 0..s.in_c {
        for yp in ys.clone() {
            let row0 = (ic * st + yp % st) * st * plane + (yp / st) * pw;
            for px in 0..st {
                xpad[row0 + px * plane..][..pw].fill(0.0);
            }
            let iy = yp.wrapping_sub(s.pad);
            if iy >= s.in_h {
                continue;
            }
            let src = &x[(ic * s.in_h + iy) * s.in_w..][..s.in_w];
            if st == 2 {
                // Both column phases at once from pairs of input columns (vectorises; the
                // strided loop below does not). Column ix goes to phase (ix + pad) % 2,
                // plane column (ix + pad) / 2.
                let (even_ix, odd_ix) = (s.pad % 2, (s.pad + 1) % 2);
                let (a_at, b_at) = (
                    row0 + even_ix * plane + s.pad / 2,
                    row0 + odd_ix * plane + s.pad.div_ceil(2),
                );
                let pairs = s.in_w / 2;
                {
                    let (lo, hi) = xpad.split_at_mut(a_at.max(b_at));
                    let (a, b) = if a_at < b_at {
                        (&mut lo[a_at..a_at + pairs], &mut hi[..pairs])
                    } else {
                        (&mut hi[..pairs], &mut lo[b_at..b_at + pairs])
                    };
                    for ((da, db), pair) in a.iter_mut().zip(b.iter_mut()).zip(src.chunks_exact(2))
                    {
                        *da = pair[0];
                        *db = pair[1];
                    }
                }
                if s.in_w % 2 == 1 {
                    xpad[a_at + pairs] = src[s.in_w - 1];
                }
                continue;
            }
            for px in 0..st {
                // Input columns of phase px: ix + pad ≡ px (mod stride).
                let first = (px + st - s.pad % st) % st;
                if first >= s.in_w {
                    continue;
                }
                let at = row0 + px * plane + (first + s.pad) / st;
                let row = &mut xpad[at..at + (s.in_w - first).div_ceil(st)];
                for (d, &v) in row.iter_mut().zip(src[first..].iter().step_by(st)) {
                    *d = v;
                }
            }
        }
    }
}

/// `act(tile + bias + residual)` for the lanes `mask` enables, stored to consecutive outputs
/// from `dst` (output index `at`).
///
/// # Safety
/// AVX-512F; `dst .. dst + popcount(mask)` writable, this half's; the residual (if any)
/// holds `at + popcount(mask)` elements.
#[target_feature(enable = "avx512f")]
unsafe fn store_row_avx512(
    src: &[f32],
    mask: u16,
    bias: f32,
    epi: &Epilogue<'_>,
    dst: *mut f32,
    at: usize,
) {
    if mask == 0 {
        return;
    }
    if !matches!(epi.act, Activation::None | Activation::Relu) {
        let mut o = 0;
        for (l, &t) in src.iter().enumerate() {
            if mask & (1 << l) != 0 {
                let mut v = t + bias;
                if let Some(res) = epi.residual.and_then(|res| res.get(at + o)) {
                    v += res;
                }
                // SAFETY: o < popcount(mask), see the contract.
                unsafe { *dst.add(o) = epi.act.apply(v) };
                o += 1;
            }
        }
        return;
    }
    // SAFETY: src holds 16 lanes; masked lanes are in bounds by the contract.
    unsafe {
        let mut f = _mm512_add_ps(_mm512_loadu_ps(src.as_ptr()), _mm512_set1_ps(bias));
        if let Some(res) = epi.residual {
            f = _mm512_add_ps(f, expand_load(mask, res.as_ptr().add(at)));
        }
        if epi.act == Activation::Relu {
            f = _mm512_max_ps(f, _mm512_setzero_ps());
        }
        if mask == u16::MAX {
            _mm512_storeu_ps(dst, f);
        } else {
            compress_store(dst, mask, f);
        }
    }
}

/// [`store_row_avx512`] on AVX2: a full mask with ReLU or no activation on two ymm
/// vectors, the rest (a row end in the vector, GELU) lane by lane.
///
/// # Safety
/// AVX2 and FMA; `dst .. dst + popcount(mask)` writable, this half's; the residual (if any)
/// holds `at + popcount(mask)` elements.
#[target_feature(enable = "avx2,fma")]
unsafe fn store_row_avx2(
    src: &[f32],
    mask: u16,
    bias: f32,
    epi: &Epilogue<'_>,
    dst: *mut f32,
    at: usize,
) {
    if mask == u16::MAX && matches!(epi.act, Activation::None | Activation::Relu) {
        // SAFETY: src holds 16 lanes; dst and the residual 16 from dst / at (contract).
        unsafe {
            let bv = _mm256_set1_ps(bias);
            for q in [0, 8] {
                let mut f = _mm256_add_ps(_mm256_loadu_ps(src.as_ptr().add(q)), bv);
                if let Some(res) = epi.residual {
                    f = _mm256_add_ps(f, _mm256_loadu_ps(res.as_ptr().add(at + q)));
                }
                if epi.act == Activation::Relu {
                    f = _mm256_max_ps(f, _mm256_setzero_ps());
                }
                _mm256_storeu_ps(dst.add(q), f);
            }
        }
        return;
    }
    let mut o = 0;
    for (l, &t) in src.iter().enumerate() {
        if mask & (1 << l) != 0 {
            let mut v = t + bias;
            if let Some(res) = epi.residual.and_then(|res| res.get(at + o)) {
                v += res;
            }
            // SAFETY: o < popcount(mask), see the contract.
            unsafe { *dst.add(o) = epi.act.apply(v) };
            o += 1;
        }
    }
}

/// The `popcount(mask)` floats at `src` into the lanes `mask` enables (zero elsewhere):
/// a contiguous masked load and an in-register expand (the memory forms are slow).
///
/// # Safety
/// AVX-512F; `src .. src + popcount(mask)` readable.
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn expand_load(mask: u16, src: *const f32) -> __m512 {
    let dense = ((1u32 << mask.count_ones()) - 1) as u16;
    // SAFETY: only the first popcount(mask) lanes are read.
    unsafe { _mm512_maskz_expand_ps(mask, _mm512_maskz_loadu_ps(dense, src)) }
}

/// The lanes of `v` that `mask` enables, stored to consecutive floats from `dst`.
///
/// # Safety
/// AVX-512F; `dst .. dst + popcount(mask)` writable.
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn compress_store(dst: *mut f32, mask: u16, v: __m512) {
    let dense = ((1u32 << mask.count_ones()) - 1) as u16;
    // SAFETY: only the first popcount(mask) lanes are written.
    unsafe { _mm512_mask_storeu_ps(dst, dense, _mm512_maskz_compress_ps(mask, v)) }
}
