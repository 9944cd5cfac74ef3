//! The default f32 form, for every shape: a GEMM
//! `y[out_c, oh·ow] = W[out_c, in_c·kh·kw] · col[in_c·kh·kw, oh·ow]`, with the bias, a
//! residual add and the activation fused into the micro-kernel's epilogue.
//!
//! The weights are read as stored (the micro-kernel broadcasts them, see
//! [`crate::cpu::sgemm`]); `col` (im2col) is written straight into the micro-kernel's
//! packed-panel layout in the caller's scratch, so nothing is allocated per call. Two halves
//! on [`crate::cpu::parallel::join`], sharing work dynamically (a shared machine descheduling
//! one thread must not stall the other):
//! - many output positions: each half takes the next panel, packs it into its own scratch
//!   slot (it stays in L1/L2) and runs every output channel over it;
//! - few positions ([`Conv2dShape::is_narrow`], the deep layers: 4×5 at 120×160): each half
//!   packs the small im2col matrix and the halves take chunks of output channels;
//! - stride 1 or 2 with AVX-512 or AVX2 on enough positions (conv1, layer1, layer2): no
//!   im2col at all, see `direct`.
//!
//! [`reference_conv2d`] is the naive loop nest this form is tested against, and what it
//! falls back to on slices shorter than the shape.

use std::sync::atomic::{AtomicUsize, Ordering};

use super::reference::reference_conv2d;
use super::{Conv2dShape, PARALLEL_MACS, single_threaded};
use crate::cpu::Activation;
use crate::cpu::parallel::{self, SharedMut};
use crate::cpu::sgemm::{self, Epilogue, Isa, KC, NR_MAX};

/// y = act(conv(x, w) + b + residual).
///
/// Slices shorter than the shape needs (which a checked plan never passes) take the
/// bounds-checked [`reference_conv2d`] instead of the fast path: never a panic.
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    s: &Conv2dShape,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
    scratch: &mut [f32],
) {
    conv2d_with(true, s, x, w, b, residual, act, y, scratch);
}

/// Whether [`conv2d`] runs `s` as the direct (no-im2col) form on this CPU: wherever its
/// kernel runs. It beats the packed path on AVX-512 and, on an AMD EPYC with AVX2+FMA and
/// no AVX-512, 2 threads, best of 15 rounds (conv_speed forms): conv1 3×120×160 → 64 k7 s2
/// 980 µs vs 1479, 64×30×40 → 64 k3 s1 679 vs 821, 64×30×40 → 128 k3 s2 385 vs 422,
/// 128×15×20 → 128 k3 s1 684 vs 765. The executor times both where it measures.
pub fn direct_runs(s: &Conv2dShape) -> bool {
    let isa = Isa::detect();
    isa != Isa::Portable && direct_runs_on(isa, s)
}

/// [`conv2d`], with the direct form where it [runs](direct_runs) (`direct: true`) or never
/// (`false`: always im2col into packed panels).
pub fn conv2d_with(
    direct: bool,
    s: &Conv2dShape,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
    scratch: &mut [f32],
) {
    if direct {
        conv2d_direct(Isa::detect(), s, x, w, b, residual, act, y, scratch);
    } else {
        conv2d_on(None, s, x, w, b, residual, act, y, scratch);
    }
}

/// Whether the no-im2col direct kernel of `isa` runs `s` on this CPU
/// (a CPUID test; AVX-512F or AVX2+FMA, and a shape the direct form takes).
pub fn direct_runs_on(isa: Isa, s: &Conv2dShape) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        !s.is_narrow() && super::direct::runs_on(isa) && super::direct::applies(s)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (isa, s);
        false
    }
}

/// [`conv2d`] with the no-im2col direct conv on `isa`'s kernel wherever
/// [`direct_runs_on`]`(isa, s)` (`conv2d` takes it with the best ISA the CPU has), for a
/// selector to time against the other forms; elsewhere it is `conv2d`'s packed path.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_direct(
    isa: Isa,
    s: &Conv2dShape,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
    scratch: &mut [f32],
) {
    let direct = direct_runs_on(isa, s).then_some(isa);
    conv2d_on(direct, s, x, w, b, residual, act, y, scratch);
}

/// [`conv2d`], with the direct conv on `direct`'s kernel where it applies (`None`: the
/// packed path only).
#[allow(clippy::too_many_arguments)]
fn conv2d_on(
    direct_isa: Option<Isa>,
    s: &Conv2dShape,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
    scratch: &mut [f32],
) {
    let (m, n, k) = (s.out_c, s.out_h() * s.out_w(), s.depth());
    if m == 0 || n == 0 || k == 0 {
        return reference_conv2d(s, x, w, b, residual, act, y, scratch);
    }
    let sizes_ok = x.len() >= s.input_len()
        && w.len() >= s.weight_len()
        && y.len() >= s.output_len()
        && scratch.len() >= s.scratch_len()
        && b.is_none_or(|b| b.len() >= m)
        && residual.is_none_or(|r| r.len() >= s.output_len());
    if !sizes_ok {
        return reference_conv2d(s, x, w, b, residual, act, y, scratch);
    }
    let isa = Isa::detect();
    #[cfg(not(target_arch = "x86_64"))]
    let _ = direct_isa;
    let (mr, nr) = (isa.mr(), isa.nr());
    let n_panels = isa.panels(n);
    let narrow = s.is_narrow();
    let epi = Epilogue {
        bias: b,
        residual,
        act,
    };
    let next = AtomicUsize::new(0);
    // Wide convs: panels from both ends (see TwoEnded: neighbouring panels' outputs share
    // cache lines).
    let panels = parallel::TwoEnded::new(n_panels);
    #[cfg(target_arch = "x86_64")]
    let direct = parallel::TwoEnded::new(super::direct::items(s));
    let col = SharedMut(scratch.as_mut_ptr());
    let out = SharedMut(y.as_mut_ptr());
    let wp = SharedMut(w.as_ptr().cast_mut());
    // Panels (wide) or channel chunks (narrow) are claimed through `next`, so the two
    // halves never write the same tile or scratch, and a half that runs late (descheduled,
    // or run inline after the other when the helper is busy) just finds less work.
    let chunk = mr * 4;
    let half = |h: usize| {
        // SAFETY (all pointer uses below): in bounds by `sizes_ok` and `scratch_len` (wide:
        // 2 slots of k·nr ≤ k·n rounded up; narrow: 2 regions of k·n_panels·nr); each tile
        // is written by the half that claimed it, each scratch part only by half `h`.
        let tile = |panel: *const f32, m0: usize, p: usize, k0: usize| {
            let k1 = (k0 + KC).min(k);
            let pnr = isa.panel_nr(n, p);
            unsafe {
                sgemm::tile(
                    isa,
                    pnr,
                    m,
                    n,
                    k,
                    wp.ptr(),
                    k,
                    panel,
                    out.ptr(),
                    n,
                    m0,
                    p * nr,
                    k0,
                    k1,
                    &epi,
                )
            };
        };
        #[cfg(target_arch = "x86_64")]
        if let Some(disa) = direct_isa.filter(|&i| direct_runs_on(i, s)) {
            let len = super::direct::scratch_half(s);
            let xpad = unsafe { std::slice::from_raw_parts_mut(col.ptr().add(h * len), len) };
            // SAFETY: the ISA detected and the shape qualifying (direct_runs_on), slices
            // sized by `sizes_ok`.
            unsafe {
                super::direct::run_half(disa, s, x, wp.ptr(), out.ptr(), &epi, xpad, h, &direct)
            };
            return;
        }
        if !narrow {
            let slot = unsafe { std::slice::from_raw_parts_mut(col.ptr().add(h * k * nr), k * nr) };
            while let Some(p) = panels.claim(h) {
                pack_panel(s, x, p * nr, isa.panel_nr(n, p), slot);
                for k0 in (0..k).step_by(KC) {
                    for m0 in (0..m).step_by(mr) {
                        tile(slot.as_ptr(), m0, p, k0);
                    }
                }
            }
        } else {
            if next.load(Ordering::Relaxed) * chunk >= m {
                return;
            }
            // Each half packs the (small) whole im2col matrix into its own region: no
            // barrier, which a fork/join that may run the halves one after the other forbids.
            let region = k * n_panels * nr;
            for p in 0..n_panels {
                let panel = unsafe {
                    std::slice::from_raw_parts_mut(col.ptr().add(h * region + p * k * nr), k * nr)
                };
                pack_panel(s, x, p * nr, isa.panel_nr(n, p), panel);
            }
            let packed = unsafe { col.ptr().add(h * region) };
            loop {
                let c0 = next.fetch_add(1, Ordering::Relaxed) * chunk;
                if c0 >= m {
                    break;
                }
                for k0 in (0..k).step_by(KC) {
                    for m0 in (c0..(c0 + chunk).min(m)).step_by(mr) {
                        for p in 0..n_panels {
                            tile(unsafe { packed.add(p * k * nr) }, m0, p, k0);
                        }
                    }
                }
            }
        }
    };
    if s.macs() < PARALLEL_MACS || single_threaded() {
        half(0);
    } else {
        parallel::join(|| half(0), || half(1));
    }
}

/// Writes the im2col columns `[j0, j0 + nr)` (output positions, row-major) of every depth
/// index as one packed panel `dst[depth][nr]`, zero past the last column and in padding.
fn pack_panel(s: &Conv2dShape, x: &[f32], j0: usize, nr: usize, dst: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if Isa::detect() == Isa::Avx512
        && (16..=32).contains(&nr)
        && s.kh <= 16
        && s.kw <= 16
        && s.input_len() < i32::MAX as usize / 2
    {
        // SAFETY: the CPU has AVX-512F; x holds input_len (checked by conv2d), dst holds
        // depth × nr.
        return unsafe { x86::pack_panel_gather(s, x, j0, nr, dst) };
    }
    pack_panel_scalar(s, x, j0, nr, dst);
}

fn pack_panel_scalar(s: &Conv2dShape, x: &[f32], j0: usize, nr: usize, dst: &mut [f32]) {
    let ow = s.out_w();
    let n = s.out_h() * ow;
    let jend = (j0 + nr).min(n);
    // Runs of columns in one output row: (offset in panel, oy, first ox, length).
    let mut segs = [(0usize, 0usize, 0usize, 0usize); NR_MAX];
    let mut nseg = 0;
    let mut j = j0;
    while j < jend {
        let (oy, ox0) = (j / ow, j % ow);
        let len = (ow - ox0).min(jend - j);
        segs[nseg] = (j - j0, oy, ox0, len);
        nseg += 1;
        j += len;
    }
    let valid = jend - j0;
    let plane_len = s.in_h * s.in_w;
    let mut rows = dst.chunks_exact_mut(nr);
    for ic in 0..s.in_c {
        let plane = &x[ic * plane_len..(ic + 1) * plane_len];
        for ky in 0..s.kh {
            for kx in 0..s.kw {
                let Some(out) = rows.next() else { return };
                // Output columns whose input column is inside the image: [ox_lo, ox_hi).
                let ox_lo = if s.pad > kx {
                    (s.pad - kx).div_ceil(s.stride)
                } else {
                    0
                };
                let ox_hi = if s.in_w + s.pad > kx {
                    (s.in_w - 1 + s.pad - kx) / s.stride + 1
                } else {
                    0
                };
                for &(off, oy, ox0, len) in &segs[..nseg] {
                    let seg = &mut out[off..off + len];
                    let iy = oy * s.stride + ky;
                    if iy < s.pad || iy - s.pad >= s.in_h {
                        seg.fill(0.0);
                        continue;
                    }
                    let src = &plane[(iy - s.pad) * s.in_w..(iy - s.pad + 1) * s.in_w];
                    let t_lo = ox_lo.saturating_sub(ox0).min(len);
                    let t_hi = ox_hi.saturating_sub(ox0).min(len).max(t_lo);
                    seg[..t_lo].fill(0.0);
                    seg[t_hi..].fill(0.0);
                    if t_hi > t_lo {
                        // First input column: (ox0 + t_lo)·stride + kx − pad ≥ 0 by ox_lo.
                        let ix0 = (ox0 + t_lo) * s.stride + kx - s.pad;
                        let dst = &mut seg[t_lo..t_hi];
                        if s.stride == 1 {
                            dst.copy_from_slice(&src[ix0..ix0 + dst.len()]);
                        } else {
                            for (t, d) in dst.iter_mut().enumerate() {
                                *d = src[ix0 + t * s.stride];
                            }
                        }
                    }
                }
                out[valid..].fill(0.0);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Conv2dShape;
    use std::arch::x86_64::*;

    /// [`super::pack_panel`] for 16..=32-column panels with AVX-512 masked gathers: per
    /// panel, one bit mask per kernel row and column says which taps are inside the image,
    /// so each depth row is two gathers (masked-off lanes read nothing, write 0).
    ///
    /// # Safety
    /// AVX-512F; `x.len() ≥ s.input_len()` < 2³⁰; `dst.len() ≥ depth · nr`; kh, kw ≤ 16;
    /// 16 ≤ nr ≤ 32.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn pack_panel_gather(
        s: &Conv2dShape,
        x: &[f32],
        j0: usize,
        nr: usize,
        dst: &mut [f32],
    ) {
        let ow = s.out_w();
        let n = s.out_h() * ow;
        let (h, w) = (s.in_h as isize, s.in_w as isize);
        let mut base = [0i32; 32];
        let mut rowmask = [0u32; 16];
        let mut colmask = [0u32; 16];
        for (c, b) in base.iter_mut().enumerate().take(nr) {
            let j = j0 + c;
            if j >= n {
                continue;
            }
            let iy0 = ((j / ow) * s.stride) as isize - s.pad as isize;
            let ix0 = ((j % ow) * s.stride) as isize - s.pad as isize;
            *b = (iy0 * w + ix0) as i32;
            for (ky, m) in rowmask.iter_mut().enumerate().take(s.kh) {
                if (0..h).contains(&(iy0 + ky as isize)) {
                    *m |= 1 << c;
                }
            }
            for (kx, m) in colmask.iter_mut().enumerate().take(s.kw) {
                if (0..w).contains(&(ix0 + kx as isize)) {
                    *m |= 1 << c;
                }
            }
        }
        // SAFETY: every gathered lane is enabled only when its (iy, ix) is inside the image,
        // so its index ic·h·w + iy·w + ix < input_len ≤ x.len(); stores stay in dst's
        // depth × 32 (one row per depth index).
        unsafe {
            let b_lo = _mm512_loadu_si512(base.as_ptr().cast());
            let b_hi = _mm512_loadu_si512(base.as_ptr().add(16).cast());
            let zero = _mm512_setzero_ps();
            let mut out = dst.as_mut_ptr();
            let plane = (s.in_h * s.in_w) as i32;
            let hi_store = ((1u32 << (nr - 16)) - 1) as u16;
            for ic in 0..s.in_c as i32 {
                for (ky, &rm) in rowmask.iter().enumerate().take(s.kh) {
                    for (kx, &cm) in colmask.iter().enumerate().take(s.kw) {
                        let m = rm & cm;
                        let off = _mm512_set1_epi32(ic * plane + (ky * s.in_w + kx) as i32);
                        let lo = _mm512_mask_i32gather_ps::<4>(
                            zero,
                            m as u16,
                            _mm512_add_epi32(b_lo, off),
                            x.as_ptr(),
                        );
                        let hi = _mm512_mask_i32gather_ps::<4>(
                            zero,
                            (m >> 16) as u16,
                            _mm512_add_epi32(b_hi, off),
                            x.as_ptr(),
                        );
                        _mm512_storeu_ps(out, lo);
                        _mm512_mask_storeu_ps(out.add(16), hi_store, hi);
                        out = out.add(nr);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::conv::testing::assert_matches_reference;
    use proptest::prelude::*;

    fn check(s: Conv2dShape, bias: bool, res: bool, act: Activation, seed: u64) {
        // Poison the scratch too: the fast path must overwrite everything it reads.
        let mut scratch = vec![f32::NAN; s.scratch_len()];
        assert_matches_reference(&s, bias, res, act, seed, 1e-4, 1e-3, |x, w, b, r, y| {
            conv2d(&s, x, w, b, r, act, y, &mut scratch)
        });
        // The direct form on every ISA this CPU has a kernel for (elsewhere it is conv2d).
        for isa in [Isa::Avx512, Isa::Avx2, Isa::Portable] {
            let mut scratch = vec![f32::NAN; s.scratch_len()];
            assert_matches_reference(&s, bias, res, act, seed, 1e-4, 1e-3, |x, w, b, r, y| {
                conv2d_direct(isa, &s, x, w, b, r, act, y, &mut scratch)
            });
        }
    }

    #[test]
    fn resnet_shapes_match_reference() {
        let sh = |in_c, in_h, in_w, out_c, k, stride, pad| Conv2dShape {
            in_c,
            in_h,
            in_w,
            out_c,
            kh: k,
            kw: k,
            stride,
            pad,
        };
        check(sh(3, 40, 52, 16, 7, 2, 3), true, false, Activation::Relu, 1);
        check(sh(16, 15, 13, 16, 3, 1, 1), true, true, Activation::Relu, 2);
        check(
            sh(16, 15, 13, 32, 1, 2, 0),
            true,
            false,
            Activation::None,
            3,
        );
        check(sh(64, 4, 5, 72, 3, 1, 1), true, true, Activation::Relu, 4);
        check(sh(300, 3, 3, 9, 3, 1, 1), false, false, Activation::Gelu, 5);
        // Stride-1 direct path (AVX-512): ragged channels, residual, 3×3, 1×1 and 5×5.
        check(sh(16, 20, 24, 21, 3, 1, 1), true, true, Activation::Relu, 6);
        check(
            sh(20, 16, 17, 13, 1, 1, 0),
            true,
            false,
            Activation::None,
            7,
        );
        check(sh(5, 17, 40, 9, 5, 1, 2), false, true, Activation::Relu, 8);
        // Stride-2 direct path (phase planes): conv1-like 7×7 and ragged 3×3; the 1×1 s2
        // downsample takes the packed path.
        check(sh(3, 60, 80, 16, 7, 2, 3), true, false, Activation::Relu, 9);
        check(sh(5, 30, 41, 13, 3, 2, 1), true, true, Activation::Relu, 10);
        // Even padding (the phases swap) with an odd width, and no padding.
        check(sh(4, 40, 45, 8, 5, 2, 2), true, true, Activation::Relu, 13);
        check(sh(3, 41, 60, 8, 3, 2, 0), true, false, Activation::None, 14);
        check(sh(7, 30, 40, 9, 1, 2, 0), true, false, Activation::None, 11);
        check(
            sh(16, 20, 24, 21, 3, 1, 1),
            true,
            true,
            Activation::Gelu,
            12,
        );
    }

    #[test]
    fn resnet_shapes_at_full_size_match_reference() {
        // The direct-conv shapes of ResNet-18 at 120×160: conv1, layer1, layer2's 3×3 s2
        // and 3×3 s1.
        let sh = |in_c, in_h, in_w, out_c, k, stride, pad| Conv2dShape {
            in_c,
            in_h,
            in_w,
            out_c,
            kh: k,
            kw: k,
            stride,
            pad,
        };
        check(
            sh(3, 120, 160, 64, 7, 2, 3),
            true,
            false,
            Activation::Relu,
            21,
        );
        check(
            sh(64, 30, 40, 64, 3, 1, 1),
            true,
            true,
            Activation::Relu,
            22,
        );
        check(
            sh(64, 30, 40, 128, 3, 2, 1),
            true,
            false,
            Activation::Relu,
            23,
        );
        check(
            sh(128, 15, 20, 128, 3, 1, 1),
            true,
            true,
            Activation::Relu,
            24,
        );
    }

    #[test]
    fn short_slices_take_the_reference_path() {
        let s = Conv2dShape {
            in_c: 2,
            in_h: 5,
            in_w: 5,
            out_c: 3,
            kh: 3,
            kw: 3,
            stride: 1,
            pad: 1,
        };
        let mut y = vec![0.0; s.output_len()];
        conv2d(
            &s,
            &[1.0; 3],
            &[1.0; 5],
            None,
            None,
            Activation::None,
            &mut y,
            &mut [],
        );
        let bad = Conv2dShape { stride: 0, ..s };
        assert_eq!(bad.output_len(), 0);
        conv2d(
            &bad,
            &[],
            &[],
            None,
            None,
            Activation::None,
            &mut [],
            &mut [],
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn fast_matches_reference(
            in_c in 1usize..20, in_h in 1usize..19, in_w in 1usize..23, out_c in 1usize..41,
            k in prop::sample::select(vec![1usize, 3, 7]), stride in 1usize..3, pad in 0usize..4,
            bias: bool, res: bool, relu: bool, seed in 0u64..1000,
        ) {
            let s = Conv2dShape { in_c, in_h, in_w, out_c, kh: k, kw: k, stride, pad };
            prop_assume!(s.out_h() > 0 && s.out_w() > 0);
            let act = if relu { Activation::Relu } else { Activation::None };
            check(s, bias, res, act, seed);
        }
    }
}
