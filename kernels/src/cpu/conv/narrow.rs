//! Convolutions with very few output positions (≤ 24: ResNet's layer4 at 120×160 has 4×5),
//! AVX-512 or AVX2+FMA, with output channels as the vector dimension.
//!
//! Such a conv is weight-bandwidth bound: a 512→512 3×3 streams 9.4 MB of weights for 20
//! positions. [`super::gemm::conv2d`] puts positions in the lanes (20 of 32 used) and reads
//! its weights as stored, eight rows at a time; here every lane is an output channel, and
//! the weights are repacked once, at load, in the exact order the kernel reads them
//! (`[chunk of 64 output channels][depth block][16 channels][depth][16]`), so each half's
//! weight stream is one sequential read with a software prefetch ahead of it. Per depth
//! index the micro-kernel loads one weight vector and broadcasts the im2col value of each
//! position: `P` accumulators, `P` FMAs per load. The im2col matrix (`[depth][positions]`,
//! built once per call) is blocked by depth so its slice stays in L1 across a chunk's four
//! channel blocks.
//!
//! Measured on one thread (same run, this machine's noisy host): the 512→512 3×3 of layer4
//! takes ≈ 0.6–1.0 ms against ≈ 1.3 ms on the generic path.
//!
//! AVX2+FMA keeps the same packing (one packing, whatever the CPU): a 16-channel block is
//! read as two 8-lane halves, so each broadcast feeds two FMAs. 16 ymm registers hold at most
//! 6 positions' accumulator pairs (12, plus the two weight halves and the broadcast: the
//! spill-free size), so [`avx2_dispatch`] runs the positions in groups of ≤ 6 over depth
//! sub-blocks of [`AVX2_KD`]: the group after the first re-reads the sub-block's weights from
//! L1, and only the first prefetches.

use std::arch::x86_64::*;
use std::sync::atomic::{AtomicUsize, Ordering};

use super::{Conv2dShape, single_threaded};
use crate::cpu::Activation;
use crate::cpu::parallel::{self, SharedMut};
use crate::cpu::sgemm::Isa;

/// Most output positions (one accumulator each, plus the weight vector: 25 of 32 registers).
const MAX_POSITIONS: usize = 24;
/// Depth block: its im2col slice (`KC × positions`, ≤ 24 KiB) stays in L1 across a chunk.
const KC: usize = 256;
/// Channel blocks (of 16) per chunk: the unit the two halves claim.
const CHUNK: usize = 4;
/// Floats ahead of the weight being read that the kernel prefetches (4 KiB).
const PREFETCH: usize = 1024;
/// AVX2: depth sub-block whose weights (4 KiB) and im2col rows (≤ 6 KiB) the position
/// groups share in L1; it is also the prefetch distance (`PREFETCH / 16`).
const AVX2_KD: usize = PREFETCH / 16;
/// AVX2: most positions per group (12 accumulators).
const AVX2_Q: usize = 6;

/// A conv with ≤ 24 output positions and its weights repacked for [`NarrowConv::run`].
#[derive(Debug, Clone)]
pub struct NarrowConv {
    shape: Conv2dShape,
    /// See the module docs; output channels zero-padded to a multiple of 16.
    packed: Vec<f32>,
    /// The kernels [`run`](Self::run) uses: AVX-512 or AVX2 (checked by
    /// [`runs_on`](Self::runs_on) in `new`), the best this CPU has.
    isa: Isa,
}

impl NarrowConv {
    /// Whether the shape is one this runs well: ≤ 24 output positions, at least 64 output
    /// channels and a depth of at least 64 (smaller convs are not bandwidth bound).
    pub const fn applies(s: &Conv2dShape) -> bool {
        let n = s.out_h() * s.out_w();
        n > 0 && n <= MAX_POSITIONS && s.out_c >= 64 && s.depth() >= 64
    }

    /// Whether the executor should use it: it [`applies`](Self::applies) and the CPU has
    /// AVX-512 or AVX2+FMA (`MIDMOE_NARROW=0` turns it off, for comparisons). AVX2: an AMD
    /// EPYC with AVX2+FMA and no AVX-512, against `gemm::conv2d` in the same run (`conv_speed
    /// -- forms`), 2 threads / 1 thread: 512×4×5 → 512 3×3 599 / 1230 µs vs 1079 / 1983,
    /// 256×8×10 → 512 3×3 s2 303 / 592 µs vs 537 / 968, 256×8×10 → 512 1×1 s2 36 / 71 µs vs
    /// 62 / 113, and the smallest it applies to, 64×4×5 → 64 3×3, 30 / 32 µs vs 44 / 57.
    pub fn preferred(s: &Conv2dShape) -> bool {
        use std::sync::OnceLock;
        static OFF: OnceLock<bool> = OnceLock::new();
        let off = *OFF.get_or_init(|| std::env::var("MIDMOE_NARROW").is_ok_and(|v| v == "0"));
        !off && Self::runs_on(Isa::detect()) && Self::applies(s)
    }

    /// Whether this form has kernels for `isa` on this CPU (AVX-512 or AVX2+FMA, a CPUID
    /// test).
    pub fn runs_on(isa: Isa) -> bool {
        matches!(isa, Isa::Avx512 | Isa::Avx2) && isa.supported()
    }

    /// Repacks `w` (`[out_c, in_c, kh, kw]`) for the best kernels this CPU has; `None` if
    /// the shape does not [`apply`](Self::applies), the CPU has neither AVX-512 nor AVX2+FMA,
    /// or `w` is too short.
    pub fn new(s: &Conv2dShape, w: &[f32]) -> Option<Self> {
        Self::with_isa(Isa::detect(), s, w)
    }

    /// [`new`](Self::new) for `isa`'s kernels (`None` unless [`runs_on`](Self::runs_on)).
    fn with_isa(isa: Isa, s: &Conv2dShape, w: &[f32]) -> Option<Self> {
        if !Self::applies(s) || !Self::runs_on(isa) || w.len() < s.weight_len() {
            return None;
        }
        let (k, oc_n) = (s.depth(), s.out_c);
        let blocks = oc_n.div_ceil(16);
        let mut packed = vec![0.0; blocks * 16 * k];
        let mut at = 0;
        for ch in (0..blocks).step_by(CHUNK) {
            let in_chunk = CHUNK.min(blocks - ch);
            for k0 in (0..k).step_by(KC) {
                let kc = KC.min(k - k0);
                for ob in ch..ch + in_chunk {
                    for d in k0..k0 + kc {
                        for lane in 0..16 {
                            let oc = ob * 16 + lane;
                            if oc < oc_n {
                                packed[at] = w[oc * k + d];
                            }
                            at += 1;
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

    /// The convolution these weights were packed for.
    pub fn shape(&self) -> &Conv2dShape {
        &self.shape
    }

    /// Bytes of the repacked weights.
    pub fn weight_bytes(&self) -> usize {
        self.packed.len() * 4
    }

    /// Scratch floats [`run`](Self::run) needs: the im2col matrix and the accumulators.
    pub fn scratch_len(&self) -> usize {
        let p = positions(&self.shape);
        self.shape.depth() * p + self.shape.out_c.div_ceil(16) * 16 * p
    }

    /// y = act(conv(x, w) + b + residual). Slices shorter than the shape needs leave `y`
    /// untouched (a checked plan never passes them).
    #[allow(clippy::too_many_arguments)]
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
        let ok = x.len() >= s.input_len()
            && y.len() >= s.output_len()
            && scratch.len() >= self.scratch_len()
            && b.is_none_or(|b| b.len() >= s.out_c)
            && residual.is_none_or(|r| r.len() >= s.output_len());
        if !ok {
            return;
        }
        let (k, p, n) = (s.depth(), positions(s), s.out_h() * s.out_w());
        let (col, acc) = scratch.split_at_mut(k * p);
        let blocks = s.out_c.div_ceil(16);
        let chunks = blocks.div_ceil(CHUNK);
        let parallel = !single_threaded() && chunks >= 2;
        if parallel && s.in_c >= 2 {
            // Each half builds the rows of half the input channels: built by the caller
            // alone, the matrix kept the helper waiting for a sixth of the conv's time.
            let mid = s.in_c / 2;
            let (lo, hi) = col.split_at_mut(mid * s.kh * s.kw * p);
            parallel::join(
                || im2col_transposed(s, x, p, 0..mid, lo),
                || im2col_transposed(s, x, p, mid..s.in_c, hi),
            );
        } else {
            im2col_transposed(s, x, p, 0..s.in_c, col);
        }
        let next = AtomicUsize::new(0);
        let acc_ptr = SharedMut(acc.as_mut_ptr());
        let y_ptr = SharedMut(y.as_mut_ptr());
        let col = &*col;
        let half = |_: usize| loop {
            let ch = next.fetch_add(1, Ordering::Relaxed);
            if ch >= chunks {
                break;
            }
            let ob0 = ch * CHUNK;
            let in_chunk = CHUNK.min(blocks - ob0);
            let mut w = self.packed[ob0 * 16 * k..].as_ptr();
            for k0 in (0..k).step_by(KC) {
                let kc = KC.min(k - k0);
                for ob in ob0..ob0 + in_chunk {
                    // SAFETY: self.isa runs here (checked in `new`); `w` walks this chunk's
                    // packed weights in order (kc × 16 per block); col rows k0 .. k0 + kc
                    // hold p floats each; accumulator block ob (p × 16) is this chunk's.
                    unsafe {
                        let c = acc_ptr.ptr().add(ob * 16 * p);
                        let col = col[k0 * p..].as_ptr();
                        kernel_dispatch(self.isa, p, kc, col, w, c, k0 == 0);
                        w = w.add(kc * 16);
                    }
                }
            }
            for ob in ob0..ob0 + in_chunk {
                // SAFETY: this chunk's accumulators and its channels' outputs, no one else's.
                unsafe {
                    let c = std::slice::from_raw_parts(acc_ptr.ptr().add(ob * 16 * p), 16 * p);
                    store(s, ob, n, c, b, residual, act, y_ptr.ptr());
                }
            }
        };
        if parallel {
            parallel::join(|| half(0), || half(1));
        } else {
            half(0);
        }
    }
}

/// Positions rounded up to the kernel's multiple of 4 (the extra im2col columns are zero).
const fn positions(s: &Conv2dShape) -> usize {
    (s.out_h() * s.out_w()).div_ceil(4) * 4
}

/// `col[d][q]` for the depth indices `d = (ic, ky, kx)` of the channels `ics` (rows from
/// `ics.start`'s first): the input value output position `q` reads (zero in padding and for
/// `q ≥ out_h · out_w`).
fn im2col_transposed(
    s: &Conv2dShape,
    x: &[f32],
    p: usize,
    ics: std::ops::Range<usize>,
    col: &mut [f32],
) {
    let (oh, ow) = (s.out_h(), s.out_w());
    let mut rows = col.chunks_exact_mut(p);
    for ic in ics {
        let plane = &x[ic * s.in_h * s.in_w..(ic + 1) * s.in_h * s.in_w];
        for ky in 0..s.kh {
            for kx in 0..s.kw {
                let Some(row) = rows.next() else { return };
                row.fill(0.0);
                // Output columns whose input column is inside the image: [ox_lo, ox_hi).
                let ox_lo = s.pad.saturating_sub(kx).div_ceil(s.stride).min(ow);
                let ox_hi = if s.in_w + s.pad > kx {
                    ((s.in_w + s.pad - kx - 1) / s.stride + 1).min(ow)
                } else {
                    0
                };
                for oy in 0..oh {
                    let iy = (oy * s.stride + ky).wrapping_sub(s.pad);
                    if iy >= s.in_h || ox_hi <= ox_lo {
                        continue;
                    }
                    let src = &plane[iy * s.in_w..(iy + 1) * s.in_w];
                    let ix0 = ox_lo * s.stride + kx - s.pad;
                    let dst = &mut row[oy * ow + ox_lo..oy * ow + ox_hi];
                    for (d, &v) in dst.iter_mut().zip(src[ix0..].iter().step_by(s.stride)) {
                        *d = v;
                    }
                }
            }
        }
    }
}

/// Block `ob`'s accumulators (`c[q][lane]`) with the epilogue, into `y[oc][q]`.
///
/// # Safety
/// `y` holds `out_c · n` floats; channels `16·ob ..` are this caller's.
#[allow(clippy::too_many_arguments)]
unsafe fn store(
    s: &Conv2dShape,
    ob: usize,
    n: usize,
    c: &[f32],
    b: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Activation,
    y: *mut f32,
) {
    for lane in 0..16.min(s.out_c - ob * 16) {
        let oc = ob * 16 + lane;
        let bias = b.map_or(0.0, |b| b[oc]);
        for q in 0..n {
            let mut v = c[q * 16 + lane] + bias;
            if let Some(r) = residual {
                v += r[oc * n + q];
            }
            // SAFETY: oc · n + q < out_c · n; this caller's channel (see contract).
            unsafe { *y.add(oc * n + q) = act.apply(v) };
        }
    }
}

/// [`kernel`] (AVX-512) or [`avx2_dispatch`] (AVX2) for `p` positions (a multiple of 4,
/// ≤ [`MAX_POSITIONS`]).
///
/// # Safety
/// `isa` is [`Isa::Avx512`] or [`Isa::Avx2`] and this CPU has it; otherwise see [`kernel`].
pub(super) unsafe fn kernel_dispatch(
    isa: Isa,
    p: usize,
    kc: usize,
    col: *const f32,
    w: *const f32,
    c: *mut f32,
    first: bool,
) {
    if isa == Isa::Avx2 {
        // SAFETY: forwarded contract (AVX2 and FMA present).
        return unsafe { avx2_dispatch(p, kc, col, w, c, first) };
    }
    // SAFETY: forwarded contract (AVX-512F present).
    unsafe {
        match p {
            4 => kernel::<4>(kc, col, w, c, first),
            8 => kernel::<8>(kc, col, w, c, first),
            12 => kernel::<12>(kc, col, w, c, first),
            16 => kernel::<16>(kc, col, w, c, first),
            20 => kernel::<20>(kc, col, w, c, first),
            _ => kernel::<24>(kc, col, w, c, first),
        }
    }
}

/// `c[q][·] (+)= Σ_d col[d·P + q] · w[d·16 ..]` for `d < kc`: `P` accumulators of 16 output
/// channels; `first` overwrites `c`.
///
/// # Safety
/// AVX-512F; `col` holds `kc · P`, `w` holds `kc · 16` floats, `c` holds `P · 16`.
#[target_feature(enable = "avx512f")]
unsafe fn kernel<const P: usize>(
    kc: usize,
    col: *const f32,
    w: *const f32,
    c: *mut f32,
    first: bool,
) {
    // SAFETY: within the ranges the caller guarantees (the prefetch may point past them; a
    // prefetch never faults).
    unsafe {
        let mut acc = [_mm512_setzero_ps(); P];
        if !first {
            for (q, a) in acc.iter_mut().enumerate() {
                *a = _mm512_loadu_ps(c.add(16 * q));
            }
        }
        for d in 0..kc {
            _mm_prefetch::<_MM_HINT_T0>(w.wrapping_add(16 * d + PREFETCH).cast());
            let wv = _mm512_loadu_ps(w.add(16 * d));
            let cp = col.add(P * d);
            for (q, a) in acc.iter_mut().enumerate() {
                *a = _mm512_fmadd_ps(_mm512_set1_ps(*cp.add(q)), wv, *a);
            }
        }
        for (q, a) in acc.iter().enumerate() {
            _mm512_storeu_ps(c.add(16 * q), *a);
        }
    }
}

/// [`kernel`] on AVX2+FMA: for each depth sub-block of [`AVX2_KD`], the `p` positions in
/// groups of ≤ [`AVX2_Q`] ([`kernel_avx2`]), sizes as even as they go (20: 5 + 5 + 5 + 5).
///
/// # Safety
/// AVX2 and FMA; otherwise [`kernel`]'s contract for `P = p`.
#[target_feature(enable = "avx2,fma")]
unsafe fn avx2_dispatch(
    p: usize,
    kc: usize,
    col: *const f32,
    w: *const f32,
    c: *mut f32,
    first: bool,
) {
    let groups = p.div_ceil(AVX2_Q);
    for d0 in (0..kc).step_by(AVX2_KD) {
        let kd = AVX2_KD.min(kc - d0);
        let first = first && d0 == 0;
        let mut q0 = 0;
        for g in 0..groups {
            let q = (p - q0) / (groups - g);
            // SAFETY: rows d0 .. d0 + kd of col (p floats each, columns q0 .. q0 + q < p),
            // their weights (16 floats per row), accumulators q0 .. q0 + q of c (16 each).
            unsafe {
                let (col, w, c) = (col.add(d0 * p + q0), w.add(d0 * 16), c.add(16 * q0));
                macro_rules! go {
                    ($($n:literal)*) => {
                        match (q, g == 0) {
                            $(($n, true) => kernel_avx2::<$n, true>(kd, col, p, w, c, first),
                              ($n, false) => kernel_avx2::<$n, false>(kd, col, p, w, c, first),)*
                            _ => {}
                        }
                    };
                }
                go!(1 2 3 4 5 6);
            }
            q0 += q;
        }
    }
}

/// `c[q][·] (+)= Σ_d col[d·ld + q] · w[d·16 ..]` for `d < kd`, `q < Q`: two 8-lane halves of
/// 16 output channels per position; `first` overwrites `c`; `PF` prefetches the weights
/// [`PREFETCH`] floats ahead.
///
/// # Safety
/// AVX2 and FMA; `col` rows `d < kd` hold `Q` floats at `d · ld`, `w` holds `kd · 16`
/// floats, `c` holds `Q · 16`.
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel_avx2<const Q: usize, const PF: bool>(
    kd: usize,
    col: *const f32,
    ld: usize,
    w: *const f32,
    c: *mut f32,
    first: bool,
) {
    // SAFETY: within the ranges the caller guarantees (the prefetch may point past them; a
    // prefetch never faults).
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); 2]; Q];
        if !first {
            for (q, a) in acc.iter_mut().enumerate() {
                a[0] = _mm256_loadu_ps(c.add(16 * q));
                a[1] = _mm256_loadu_ps(c.add(16 * q + 8));
            }
        }
        for d in 0..kd {
            if PF {
                _mm_prefetch::<_MM_HINT_T0>(w.wrapping_add(16 * d + PREFETCH).cast());
            }
            let w0 = _mm256_loadu_ps(w.add(16 * d));
            let w1 = _mm256_loadu_ps(w.add(16 * d + 8));
            let cp = col.add(ld * d);
            for (q, a) in acc.iter_mut().enumerate() {
                let v = _mm256_broadcast_ss(&*cp.add(q));
                a[0] = _mm256_fmadd_ps(v, w0, a[0]);
                a[1] = _mm256_fmadd_ps(v, w1, a[1]);
            }
        }
        for (q, a) in acc.iter().enumerate() {
            _mm256_storeu_ps(c.add(16 * q), a[0]);
            _mm256_storeu_ps(c.add(16 * q + 8), a[1]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::conv::testing::{assert_matches_reference, values};
    use proptest::prelude::*;

    /// Checks `s` on every ISA the form runs on here (none: the executor never builds one
    /// either, and `new` refuses).
    fn check(s: Conv2dShape, bias: bool, res: bool, act: Activation, seed: u64) {
        assert!(NarrowConv::applies(&s), "{s:?}");
        let w = values(s.weight_len(), seed + 1);
        if !NarrowConv::runs_on(Isa::detect()) {
            assert!(NarrowConv::new(&s, &w).is_none());
            assert!(!NarrowConv::preferred(&s));
            return;
        }
        assert_eq!(NarrowConv::new(&s, &w).map(|f| f.isa), Some(Isa::detect()));
        for isa in [Isa::Avx512, Isa::Avx2] {
            let Some(form) = NarrowConv::with_isa(isa, &s, &w) else {
                assert!(!NarrowConv::runs_on(isa));
                continue;
            };
            // NaN-filled scratch: no stale read.
            let mut scratch = vec![f32::NAN; form.scratch_len()];
            assert_matches_reference(&s, bias, res, act, seed, 1e-5, 1e-6, |x, _, b, r, y| {
                form.run(x, b, r, act, y, &mut scratch)
            });
        }
    }

    fn sh(
        in_c: usize,
        h: usize,
        w: usize,
        out_c: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Conv2dShape {
        Conv2dShape {
            in_c,
            in_h: h,
            in_w: w,
            out_c,
            kh: k,
            kw: k,
            stride,
            pad,
        }
    }

    #[test]
    fn layer4_shapes_match_the_reference() {
        // layer4 at 120×160 (channels scaled down): 3×3 s1, 3×3 s2, 1×1 s2 downsample.
        check(sh(128, 4, 5, 128, 3, 1, 1), true, true, Activation::Relu, 1);
        check(
            sh(64, 8, 10, 128, 3, 2, 1),
            true,
            false,
            Activation::Relu,
            2,
        );
        check(
            sh(64, 8, 10, 128, 1, 2, 0),
            true,
            false,
            Activation::None,
            3,
        );
    }

    #[test]
    fn resnet18_shapes_at_120x160_match_the_reference() {
        // Every conv of ResNet-18 at 120×160 with ≤ 24 positions: layer4's.
        for (i, s) in [
            sh(512, 4, 5, 512, 3, 1, 1),
            sh(256, 8, 10, 512, 3, 2, 1),
            sh(256, 8, 10, 512, 1, 2, 0),
        ]
        .into_iter()
        .enumerate()
        {
            assert!(NarrowConv::applies(&s));
            check(s, true, i == 0, Activation::Relu, 10 + i as u64);
        }
    }

    #[test]
    fn ragged_shapes_match_the_reference() {
        // Depth past one block and not a multiple of it, channels not a multiple of 16 or
        // of a chunk, every position count class, GELU.
        check(sh(40, 4, 5, 100, 3, 1, 1), true, true, Activation::Gelu, 4);
        check(sh(30, 1, 1, 70, 3, 1, 1), false, false, Activation::None, 5);
        check(sh(9, 6, 4, 65, 3, 1, 1), true, false, Activation::Relu, 6);
        check(sh(17, 3, 7, 64, 3, 1, 1), false, true, Activation::Relu, 7);
        // Depth past several AVX2 sub-blocks and not a multiple of one; 24 positions.
        check(sh(23, 4, 6, 72, 3, 1, 1), true, false, Activation::None, 8);
        check(sh(8, 2, 3, 64, 3, 1, 1), false, false, Activation::Relu, 9);
    }

    #[test]
    fn only_few_positions_apply() {
        assert!(NarrowConv::applies(&sh(512, 4, 5, 512, 3, 1, 1)));
        assert!(NarrowConv::applies(&sh(256, 8, 10, 512, 3, 2, 1)));
        // layer3 at 120×160: 80 positions.
        assert!(!NarrowConv::applies(&sh(256, 8, 10, 256, 3, 1, 1)));
        assert!(!NarrowConv::applies(&sh(512, 4, 5, 32, 3, 1, 1)));
        let s = sh(64, 4, 5, 64, 3, 1, 1);
        assert!(NarrowConv::new(&s, &vec![0.0; s.weight_len() - 1]).is_none());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        #[test]
        fn matches_the_reference(
            in_c in 8usize..40, in_h in 1usize..9, in_w in 1usize..9, out_c in 64usize..100,
            k in prop::sample::select(vec![1usize, 3]), stride in 1usize..3, pad in 0usize..2,
            bias: bool, res: bool, relu: bool, seed in 0u64..1000,
        ) {
            let s = Conv2dShape { in_c, in_h, in_w, out_c, kh: k, kw: k, stride, pad };
            prop_assume!(NarrowConv::applies(&s));
            let act = if relu { Activation::Relu } else { Activation::None };
            check(s, bias, res, act, seed);
        }
    }
}
