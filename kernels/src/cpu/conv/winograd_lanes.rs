//! Winograd F(2×2, 3×3) with output channels in the lanes, for the 3×3 stride-1 convs with
//! 12–24 tiles (ResNet's layer3 at 120×160: 8×10 outputs, 4×5 tiles), AVX-512 or AVX2+FMA
//! (the same packing; AVX2 reads each 16-channel block as two 8-lane halves, see
//! [`super::narrow`]).
//!
//! [`super::winograd`] puts tiles in the lanes, which needs ≥ 64 tiles to fill its GEMM
//! blocks; with 20 tiles that form re-reads `V` for every 8 output channels and lost to the
//! direct conv in the network. Here each of the 16 GEMMs is
//! `Mᵀ[ξ] (tiles × out_c) = Vᵀ[ξ] (tiles × in_c) · U[ξ] (in_c × out_c)` on
//! [`super::narrow`]'s kernel: per input channel one vector of 16 output channels'
//! `U` and a broadcast of each tile's `V` (20 accumulators, every lane used), 2.25× fewer
//! multiply-adds than the direct conv. `Vᵀ[ξ]` (`in_c × tiles`, 20 KiB at 256 channels)
//! stays in L1 while the 16-channel blocks of `U[ξ]` stream past it in the order they are
//! stored.
//!
//! Three phases, each split across [`crate::cpu::parallel::join`]'s halves: the input transform
//! (per input channel, the tiles-in-lanes code of [`super::winograd`]), the 16 GEMMs (per
//! ξ), and the output transform with the epilogue (per 16 output channels).

use std::arch::x86_64::*;
use std::sync::atomic::{AtomicUsize, Ordering};

use super::narrow::kernel_dispatch;
use super::winograd::{Grid, Simd, XI, input_transform, transform_weights, xi_stride};
use super::{Conv2dShape, single_threaded};
use crate::cpu::Activation;
use crate::cpu::parallel::{self, SharedMut, TwoEnded};
use crate::cpu::sgemm::Isa;

/// Tile counts this form runs: below, the weights (16/9 of the conv's) cost more than the
/// multiply-adds saved; above, the tiles-in-lanes form or the direct conv.
const MIN_TILES: usize = 12;
const MAX_TILES: usize = 24;

/// A 3×3 stride-1 pad-1 conv with 12–24 output tiles and its weights transformed and
/// packed for [`WinogradLanes::run`].
#[derive(Debug, Clone)]
pub struct WinogradLanes {
    shape: Conv2dShape,
    /// `U[ξ][16-channel block][in_c][16]` (output channels zero-padded to 16).
    packed: Vec<f32>,
    /// The kernels [`run`](Self::run) uses: AVX-512 or AVX2 (checked by
    /// [`runs_on`](Self::runs_on) in `new`), the best this CPU has.
    isa: Isa,
}

impl WinogradLanes {
    /// Whether the shape is one this runs (whatever the CPU): 3×3, stride 1, pad 1, 12–24
    /// tiles, at least 64 input and output channels.
    pub const fn applies(s: &Conv2dShape) -> bool {
        let tiles = s.out_h().div_ceil(2) * s.out_w().div_ceil(2);
        s.kh == 3
            && s.kw == 3
            && s.stride == 1
            && s.pad == 1
            && s.in_c >= 64
            && s.out_c >= 64
            && tiles >= MIN_TILES
            && tiles <= MAX_TILES
    }

    /// It [`applies`](Self::applies) and the CPU has AVX-512 or AVX2+FMA
    /// (`MIDMOE_WINOGRAD=0` turns it off with the other Winograd form). AVX2: an AMD EPYC
    /// with AVX2+FMA and no AVX-512, against `gemm::conv2d` in the same run (`conv_speed --
    /// forms`), 2 threads / 1 thread: 256×8×10 → 256 (layer3) 318 / 619 µs vs 785 / 1332,
    /// and the smallest it applies to, 64×8×10 → 64, 38 / 61 µs vs 103 / 132.
    pub fn preferred(s: &Conv2dShape) -> bool {
        super::winograd::enabled() && Self::runs_on(Isa::detect()) && Self::applies(s)
    }

    /// Whether this form has kernels for `isa` on this CPU (AVX-512 or AVX2+FMA, a CPUID
    /// test).
    pub fn runs_on(isa: Isa) -> bool {
        matches!(isa, Isa::Avx512 | Isa::Avx2) && isa.supported()
    }

    /// Transforms and packs `w` for the best kernels this CPU has; `None` if the shape does
    /// not apply, the CPU has neither AVX-512 nor AVX2+FMA, or `w` is too short.
    pub fn new(s: &Conv2dShape, w: &[f32]) -> Option<Self> {
        Self::with_isa(Isa::detect(), s, w)
    }

    /// [`new`](Self::new) for `isa`'s kernels (`None` unless [`runs_on`](Self::runs_on)).
    fn with_isa(isa: Isa, s: &Conv2dShape, w: &[f32]) -> Option<Self> {
        if !Self::applies(s) || !Self::runs_on(isa) || w.len() < s.weight_len() {
            return None;
        }
        let u = transform_weights(s, w);
        let (oc_n, ic_n) = (s.out_c, s.in_c);
        let blocks = oc_n.div_ceil(16);
        let mut packed = vec![0.0; XI * blocks * ic_n * 16];
        for xi in 0..XI {
            for ob in 0..blocks {
                for ic in 0..ic_n {
                    for lane in 0..16 {
                        let oc = ob * 16 + lane;
                        if oc < oc_n {
                            packed[((xi * blocks + ob) * ic_n + ic) * 16 + lane] =
                                u[(xi * oc_n + oc) * ic_n + ic];
                        }
                    }
                }
            }
        }
        Some(Self {
            shape: *s,
            packed,
            isa,
        })
    }

    /// The convolution these weights were transformed for.
    pub fn shape(&self) -> &Conv2dShape {
        &self.shape
    }

    /// Bytes of the transformed weights (16/9 of the f32 weights).
    pub fn weight_bytes(&self) -> usize {
        self.packed.len() * 4
    }

    fn grid(&self) -> Grid {
        let g = Grid::of(&self.shape);
        Grid::with_padded(&self.shape, g.tiles.div_ceil(4) * 4)
    }

    /// Scratch floats [`run`](Self::run) needs: `Vᵀ`, `Mᵀ` and two sets of input planes.
    pub fn scratch_len(&self) -> usize {
        let g = self.grid();
        let blocks = self.shape.out_c.div_ceil(16);
        XI * xi_stride(self.shape.in_c, g.padded)
            + XI * m_xi_stride(blocks, g.padded)
            + 2 * g.planes_len()
    }

    /// y = act(conv(x, w) + b + residual). Slices shorter than the shape needs leave `y`
    /// untouched (a checked plan never passes them).
    pub fn run(
        &self,
        x: &[f32],
        b: Option<&[f32]>,
        residual: Option<&[f32]>,
        act: Activation,
        y: &mut [f32],
        scratch: &mut [f32],
    ) {
        let s = &self.shape;
        let g = self.grid();
        let ok = x.len() >= s.input_len()
            && y.len() >= s.output_len()
            && scratch.len() >= self.scratch_len()
            && b.is_none_or(|b| b.len() >= s.out_c)
            && residual.is_none_or(|r| r.len() >= s.output_len());
        if !ok {
            return;
        }
        let (ic_n, p) = (s.in_c, g.padded);
        let blocks = s.out_c.div_ceil(16);
        let (v, rest) = scratch.split_at_mut(XI * xi_stride(ic_n, p));
        let (m, planes) = rest.split_at_mut(XI * m_xi_stride(blocks, p));
        let (v_ptr, m_ptr, planes_ptr) = (
            SharedMut(v.as_mut_ptr()),
            SharedMut(m.as_mut_ptr()),
            SharedMut(planes.as_mut_ptr()),
        );
        let y_ptr = SharedMut(y.as_mut_ptr());
        let split = |f: &(dyn Fn(usize) + Sync)| {
            if single_threaded() {
                f(0);
            } else {
                parallel::join(|| f(0), || f(1));
            }
        };

        // Phase 1: Vᵀ[ξ][c][tile] for every input channel, claimed from both ends (see
        // TwoEnded: neighbouring channels' rows share cache lines).
        let work = TwoEnded::new(ic_n);
        split(&|h| {
            // SAFETY: half h owns planes [h·len, (h+1)·len) (scratch_len holds two).
            let pl = unsafe {
                std::slice::from_raw_parts_mut(
                    planes_ptr.ptr().add(h * g.planes_len()),
                    g.planes_len(),
                )
            };
            while let Some(c) = work.claim(h) {
                let plane = &x[c * s.in_h * s.in_w..][..s.in_h * s.in_w];
                // SAFETY: channel c's rows of V are written only by the half that claimed c.
                unsafe { input_transform(Simd::of(self.isa), s, &g, plane, pl, v_ptr.ptr(), c) };
            }
        });

        // Phase 2: Mᵀ[ξ][block][tile][16] = Vᵀ[ξ] · U[ξ], per ξ.
        let next = AtomicUsize::new(0);
        split(&|_| {
            loop {
                let xi = next.fetch_add(1, Ordering::Relaxed);
                if xi >= XI {
                    break;
                }
                for ob in 0..blocks {
                    // SAFETY: self.isa runs here (checked in `new`); Vᵀ[ξ] holds in_c × p
                    // floats; U[ξ][ob] in_c × 16; Mᵀ[ξ][ob] p × 16, written only by the
                    // half that claimed ξ.
                    unsafe {
                        let col = v_ptr.ptr().add(xi * xi_stride(ic_n, p));
                        let w = self.packed.as_ptr().add(((xi * blocks + ob) * ic_n) * 16);
                        let c = m_ptr.ptr().add(xi * m_xi_stride(blocks, p) + ob * p * 16);
                        kernel_dispatch(self.isa, p, ic_n, col, w, c, true);
                    }
                }
            }
        });

        // Phase 3: Y = Aᵀ M A per tile, 16 output channels at a time, with the epilogue.
        let next = AtomicUsize::new(0);
        split(&|_| {
            loop {
                let ob = next.fetch_add(1, Ordering::Relaxed);
                if ob >= blocks {
                    break;
                }
                let (m, y) = (m_ptr.ptr(), y_ptr.ptr());
                // SAFETY: self.isa runs here (checked in `new`); Mᵀ complete (phase 2
                // joined); block ob's outputs are written only by the half that claimed it.
                unsafe {
                    if self.isa == Isa::Avx2 {
                        output_block_avx2(s, &g, m, blocks, ob, b, residual, act, y)
                    } else {
                        output_block(s, &g, m, blocks, ob, b, residual, act, y)
                    }
                };
            }
        });
    }
}

/// Floats between the Mᵀ of consecutive ξ: one cache line more than `blocks · p · 16`, which
/// is a multiple of 4 KiB at layer3 (16 · 20 · 16), where the output transform's 16 loads
/// per tile all fell in one L1 set (see [`xi_stride`]).
const fn m_xi_stride(blocks: usize, p: usize) -> usize {
    blocks * p * 16 + 16
}

/// Output channels `16·ob ..` of every tile: `Aᵀ M A` on 16-lane vectors, then each of the
/// tile's (up to) four outputs scattered to its 16 channel planes with the epilogue.
///
/// # Safety
/// AVX-512F; `m` holds `XI · m_xi_stride(blocks, padded)` floats; `y` holds `out_c · out_h ·
/// out_w`, channels `16·ob ..` this caller's.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
unsafe fn output_block(
    s: &Conv2dShape,
    g: &Grid,
    m: *const f32,
    blocks: usize,
    ob: usize,
    b: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Activation,
    y: *mut f32,
) {
    let (oh, ow) = (s.out_h(), s.out_w());
    let plane = oh * ow;
    let lanes = 16.min(s.out_c - ob * 16);
    let mask: __mmask16 = if lanes == 16 {
        u16::MAX
    } else {
        (1u16 << lanes) - 1
    };
    // Channel lane l's plane starts l·plane floats after block ob's first.
    let stride = _mm512_mullo_epi32(
        _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
        _mm512_set1_epi32(plane as i32),
    );
    let base = ob * 16 * plane;
    // SAFETY (all loads and stores below): Mᵀ indices < XI · m_xi_stride; output
    // and residual lanes masked to the block's channels, positions < oh · ow.
    unsafe {
        let bias = match b {
            Some(b) => _mm512_maskz_loadu_ps(mask, b.as_ptr().add(ob * 16)),
            None => _mm512_setzero_ps(),
        };
        for tile in 0..g.tiles {
            let mut mv = [_mm512_setzero_ps(); XI];
            for (xi, v) in mv.iter_mut().enumerate() {
                let at = xi * m_xi_stride(blocks, g.padded) + (ob * g.padded + tile) * 16;
                *v = _mm512_loadu_ps(m.add(at));
            }
            let mut t = [[_mm512_setzero_ps(); 2]; 4];
            for (i, ti) in t.iter_mut().enumerate() {
                let (m0, m1, m2, m3) = (mv[4 * i], mv[4 * i + 1], mv[4 * i + 2], mv[4 * i + 3]);
                ti[0] = _mm512_add_ps(_mm512_add_ps(m0, m1), m2);
                ti[1] = _mm512_sub_ps(_mm512_sub_ps(m1, m2), m3);
            }
            let (oy, ox) = (2 * (tile / g.tw), 2 * (tile % g.tw));
            #[allow(clippy::needless_range_loop)] // column dx of rows 0..4 of t
            for dy in 0..2 {
                if oy + dy >= oh {
                    break;
                }
                for dx in 0..2 {
                    if ox + dx >= ow {
                        break;
                    }
                    let mut v = if dy == 0 {
                        _mm512_add_ps(_mm512_add_ps(t[0][dx], t[1][dx]), t[2][dx])
                    } else {
                        _mm512_sub_ps(_mm512_sub_ps(t[1][dx], t[2][dx]), t[3][dx])
                    };
                    v = _mm512_add_ps(v, bias);
                    let at = base + (oy + dy) * ow + ox + dx;
                    if let Some(r) = residual {
                        let rv = _mm512_mask_i32gather_ps::<4>(
                            _mm512_setzero_ps(),
                            mask,
                            stride,
                            r.as_ptr().add(at),
                        );
                        v = _mm512_add_ps(v, rv);
                    }
                    match act {
                        Activation::None => {}
                        Activation::Relu => v = _mm512_max_ps(v, _mm512_setzero_ps()),
                        Activation::Gelu => {
                            let mut tmp = [0.0f32; 16];
                            _mm512_storeu_ps(tmp.as_mut_ptr(), v);
                            for e in tmp.iter_mut() {
                                *e = act.apply(*e);
                            }
                            v = _mm512_loadu_ps(tmp.as_ptr());
                        }
                    }
                    _mm512_mask_i32scatter_ps::<4>(y.add(at), mask, stride, v);
                }
            }
        }
    }
}

/// [`output_block`] on AVX2+FMA: each 8-channel half of the block through `Aᵀ M A` on
/// 8-lane vectors, the bias added there, then the residual and activation per output as it
/// is stored (no scatter in AVX2).
///
/// # Safety
/// AVX2 and FMA; otherwise [`output_block`]'s contract.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn output_block_avx2(
    s: &Conv2dShape,
    g: &Grid,
    m: *const f32,
    blocks: usize,
    ob: usize,
    b: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Activation,
    y: *mut f32,
) {
    let (oh, ow) = (s.out_h(), s.out_w());
    let plane = oh * ow;
    let left = s.out_c - ob * 16;
    for h in 0..2 {
        let lanes = 8.min(left.saturating_sub(8 * h));
        if lanes == 0 {
            break;
        }
        let oc0 = ob * 16 + 8 * h;
        let mut bias = [0.0f32; 8];
        if let Some(b) = b {
            bias[..lanes].copy_from_slice(&b[oc0..oc0 + lanes]);
        }
        // SAFETY (all loads and stores below): Mᵀ indices < XI · m_xi_stride; outputs and
        // residuals of channels oc0 .. oc0 + lanes (this caller's), positions < oh · ow.
        unsafe {
            let bias = _mm256_loadu_ps(bias.as_ptr());
            for tile in 0..g.tiles {
                let mut t = [[_mm256_setzero_ps(); 2]; 4];
                for (i, ti) in t.iter_mut().enumerate() {
                    let at = |xi: usize| {
                        m.add(xi * m_xi_stride(blocks, g.padded) + (ob * g.padded + tile) * 16)
                            .add(8 * h)
                    };
                    let m0 = _mm256_loadu_ps(at(4 * i));
                    let m1 = _mm256_loadu_ps(at(4 * i + 1));
                    let m2 = _mm256_loadu_ps(at(4 * i + 2));
                    let m3 = _mm256_loadu_ps(at(4 * i + 3));
                    ti[0] = _mm256_add_ps(_mm256_add_ps(m0, m1), m2);
                    ti[1] = _mm256_sub_ps(_mm256_sub_ps(m1, m2), m3);
                }
                let (oy, ox) = (2 * (tile / g.tw), 2 * (tile % g.tw));
                #[allow(clippy::needless_range_loop)] // column dx of rows 0..4 of t
                for dy in 0..2 {
                    if oy + dy >= oh {
                        break;
                    }
                    for dx in 0..2 {
                        if ox + dx >= ow {
                            break;
                        }
                        let v = if dy == 0 {
                            _mm256_add_ps(_mm256_add_ps(t[0][dx], t[1][dx]), t[2][dx])
                        } else {
                            _mm256_sub_ps(_mm256_sub_ps(t[1][dx], t[2][dx]), t[3][dx])
                        };
                        let mut tmp = [0.0f32; 8];
                        _mm256_storeu_ps(tmp.as_mut_ptr(), _mm256_add_ps(v, bias));
                        let q = (oy + dy) * ow + ox + dx;
                        for (l, &e) in tmp[..lanes].iter().enumerate() {
                            let at = (oc0 + l) * plane + q;
                            let e = residual.map_or(e, |r| e + r[at]);
                            *y.add(at) = act.apply(e);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::conv::testing::{assert_matches_reference, values};

    /// Checks `s` on every ISA the form runs on here (none: the executor never builds one
    /// either, and `new` refuses).
    fn check(s: Conv2dShape, bias: bool, res: bool, act: Activation, seed: u64) {
        assert!(WinogradLanes::applies(&s), "{s:?}");
        let w = values(s.weight_len(), seed + 1);
        if !WinogradLanes::runs_on(Isa::detect()) {
            assert!(WinogradLanes::new(&s, &w).is_none());
            assert!(!WinogradLanes::preferred(&s));
            return;
        }
        assert_eq!(
            WinogradLanes::new(&s, &w).map(|f| f.isa),
            Some(Isa::detect())
        );
        for isa in [Isa::Avx512, Isa::Avx2] {
            let Some(form) = WinogradLanes::with_isa(isa, &s, &w) else {
                assert!(!WinogradLanes::runs_on(isa));
                continue;
            };
            // NaN-filled scratch: no stale read.
            let mut scratch = vec![f32::NAN; form.scratch_len()];
            assert_matches_reference(&s, bias, res, act, seed, 1e-5, 1e-6, |x, _, b, r, y| {
                form.run(x, b, r, act, y, &mut scratch)
            });
        }
    }

    fn sh(in_c: usize, h: usize, w: usize, out_c: usize) -> Conv2dShape {
        Conv2dShape {
            in_c,
            in_h: h,
            in_w: w,
            out_c,
            kh: 3,
            kw: 3,
            stride: 1,
            pad: 1,
        }
    }

    #[test]
    fn layer3_shapes_match_the_reference() {
        // layer3 at 120×160 (channels scaled down): 8×10, 20 tiles; residual and ReLU.
        check(sh(64, 8, 10, 96), true, true, Activation::Relu, 1);
        check(sh(80, 8, 10, 64), true, false, Activation::Relu, 2);
    }

    #[test]
    fn resnet18_shapes_at_120x160_match_the_reference() {
        // The only conv of ResNet-18 at 120×160 with 12–24 tiles: layer3's 3×3 s1.
        let s = sh(256, 8, 10, 256);
        assert!(WinogradLanes::applies(&s));
        check(s, true, true, Activation::Relu, 10);
        check(s, true, false, Activation::Relu, 11);
    }

    #[test]
    fn ragged_shapes_match_the_reference() {
        // Odd sizes (half tiles), channels not a multiple of 16, every tile count class
        // from 12 to 24, GELU and no activation.
        check(sh(64, 7, 9, 70), true, true, Activation::Gelu, 3);
        check(sh(65, 6, 8, 64), false, false, Activation::None, 4);
        check(sh(64, 7, 12, 81), true, true, Activation::Relu, 5);
        check(sh(72, 5, 11, 64), false, true, Activation::None, 6);
        check(sh(64, 8, 7, 88), true, false, Activation::Relu, 7);
    }

    #[test]
    fn only_12_to_24_tiles_apply() {
        assert!(WinogradLanes::applies(&sh(256, 8, 10, 256)));
        assert!(!WinogradLanes::applies(&sh(512, 4, 5, 512)));
        assert!(!WinogradLanes::applies(&sh(128, 15, 20, 128)));
        assert!(!WinogradLanes::applies(&sh(32, 8, 10, 256)));
        assert!(!WinogradLanes::applies(&Conv2dShape {
            stride: 2,
            ..sh(256, 8, 10, 256)
        }));
        let s = sh(64, 8, 10, 64);
        assert!(WinogradLanes::new(&s, &vec![0.0; s.weight_len() - 1]).is_none());
    }
}
