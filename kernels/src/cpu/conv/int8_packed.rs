//! int8 convolution on weights packed once ([`PackedInt8Conv::new`], at executor
//! construction), without im2col: the fast path behind [`super::int8`]'s reference.
//!
//! The numbers are the reference's (per-channel int8 weights, 7-bit activations, exact i32
//! sums, the same float epilogue), so every kernel here is bit-identical to
//! [`super::int8::conv2d_int8`]; only the layouts differ:
//!
//! - **Input**, quantised once per call into the scratch: channels in groups of 4 bytes
//!   (`vpdpbusd` sums 4 adjacent u8 × i8 products into one i32 lane), zero-padded with the
//!   zero point, and split into `stride²` phase planes `[group][py][px][ph][pw][4]` so that
//!   every tap of a strided conv reads *contiguous* pixels too.
//! - **Weights**, `[out_c][group][ky][kx][4]` i8, so one 32-bit broadcast is the 4 channels
//!   of one tap.
//! - **Output positions** run over the phase-plane grid `oy · pw + ox`: tap `t` of grid
//!   position `j` reads word `offs[t] + j` (a table built once), so a micro-kernel tile's B
//!   rows are plain vector loads. Grid columns `ox ≥ out_w` (`(kw − 1) / stride` per row)
//!   are computed and dropped; the AVX-512 epilogue compress-stores the valid lanes, which
//!   land on consecutive output indices even across grid rows.
//!
//! Micro-kernels: AVX-512 VNNI 8 channels × 32 (or 16) positions; AVX2 4 × 16
//! (`vpmaddubsw` + `vpmaddwd`, no saturation with 7-bit activations); portable 4 × 16.

use super::int8::{ActivationQuant, QuantizedWeights};
use super::{Conv2dShape, PARALLEL_MACS, single_threaded};
use crate::cpu::Activation;
use crate::cpu::parallel::{self, SharedMut, TwoEnded};

/// Input channels per depth group (one i32 lane of `vpdpbusd`).
const GROUP: usize = 4;
const MR_MAX: usize = 8;
const NR_MAX: usize = 32;

/// Which int8 micro-kernel runs. All are bit-identical (exact i32 sums of the same
/// products); they differ only in speed, which the executor measures to choose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Int8Kernel {
    /// AVX-512 VNNI (`vpdpbusd` on zmm) 8 × 32.
    Vnni512,
    /// AVX-VNNI (VEX `vpdpbusd` on ymm) 4 × 16.
    AvxVnni,
    /// AVX2 4 × 16: `vpmaddubsw` + `vpmaddwd`.
    Avx2,
    /// Portable 4 × 16 (the compiler vectorises it).
    Portable,
}

impl Int8Kernel {
    /// Every kernel, fastest first where the CPU has it (the order [`detect`](Self::detect)
    /// falls back along).
    pub const ALL: [Int8Kernel; 4] = [
        Int8Kernel::Vnni512,
        Int8Kernel::AvxVnni,
        Int8Kernel::Avx2,
        Int8Kernel::Portable,
    ];

    /// The best kernel this CPU runs, by the order of [`ALL`](Self::ALL) (for callers that do
    /// not measure; [`crate::cpu::isa::caps`] applies `MIDMOE_ISA`).
    pub fn detect() -> Self {
        Self::ALL
            .into_iter()
            .find(|k| k.runs_here())
            .unwrap_or(Int8Kernel::Portable)
    }

    /// Every kernel this CPU can run, best first (the tests compare them all; the
    /// executor times them).
    pub fn available() -> Vec<Self> {
        Self::ALL.into_iter().filter(|k| k.runs_here()).collect()
    }

    /// Whether this CPU (as capped by `MIDMOE_ISA`) has the kernel's instructions.
    pub fn runs_here(self) -> bool {
        let caps = crate::cpu::isa::caps();
        match self {
            Int8Kernel::Vnni512 => caps.avx512_vnni,
            Int8Kernel::AvxVnni => caps.avx_vnni,
            Int8Kernel::Avx2 => caps.avx2_fma,
            Int8Kernel::Portable => true,
        }
    }

    /// Its name in reports and tuning files.
    pub const fn name(self) -> &'static str {
        match self {
            Int8Kernel::Vnni512 => "int8-vnni512",
            Int8Kernel::AvxVnni => "int8-avxvnni",
            Int8Kernel::Avx2 => "int8-avx2",
            Int8Kernel::Portable => "int8-portable",
        }
    }

    const fn mr(self) -> usize {
        match self {
            Int8Kernel::Vnni512 => 8,
            _ => 4,
        }
    }

    const fn nr(self) -> usize {
        match self {
            Int8Kernel::Vnni512 => 32,
            _ => 16,
        }
    }
}

/// Why weights could not be packed for a convolution.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Int8PackError {
    /// The weights were quantised for another shape.
    #[error(
        "weights for {got_out_c} channels × depth {got_k}, the conv needs {want_out_c} × {want_k}"
    )]
    Shape {
        /// Output channels of the weights given.
        got_out_c: usize,
        /// Reduction depth of the weights given.
        got_k: usize,
        /// Output channels the conv needs.
        want_out_c: usize,
        /// Reduction depth the conv needs.
        want_k: usize,
    },
    /// The conv's window does not fit its input, or its stride is 0: no output.
    #[error("the conv's window does not fit its input (or stride 0)")]
    Empty,
    /// The conv's padded input is too large for 32-bit offsets.
    #[error("the conv's padded input is too large for 32-bit offsets")]
    TooLarge,
}

/// One int8 convolution's weights in the micro-kernels' layout, with its geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedInt8Conv {
    shape: Conv2dShape,
    /// `[out_c][taps · 4]`, tap `t = (group · kh + ky) · kw + kx`.
    data: Vec<i8>,
    scales: Vec<f32>,
    row_sums: Vec<i32>,
    /// Per tap: its word offset in the phase-split input (see the module doc).
    offs: Vec<u32>,
    /// Phase-plane rows and columns.
    ph: usize,
    pw: usize,
    /// Bytes of the quantised, phase-split input (and slack the last tile may read).
    input_bytes: usize,
}

impl PackedInt8Conv {
    /// Packs `w` (made for `shape` by [`QuantizedWeights::quantize`]).
    pub fn new(shape: &Conv2dShape, w: &QuantizedWeights) -> Result<Self, Int8PackError> {
        let s = *shape;
        if w.out_c != s.out_c || w.k != s.depth() || w.data.len() < s.out_c * w.k_padded {
            return Err(Int8PackError::Shape {
                got_out_c: w.out_c,
                got_k: w.k,
                want_out_c: s.out_c,
                want_k: s.depth(),
            });
        }
        if s.output_len() == 0 || s.in_c == 0 {
            return Err(Int8PackError::Empty);
        }
        let groups = s.in_c.div_ceil(GROUP);
        let taps = groups * s.kh * s.kw;
        let (hp, wp) = (s.in_h + 2 * s.pad, s.in_w + 2 * s.pad);
        let (ph, pw) = (hp.div_ceil(s.stride), wp.div_ceil(s.stride));
        let plane = ph * pw;
        let mut data = vec![0i8; s.out_c * taps * GROUP];
        let mut offs = Vec::with_capacity(taps);
        for g in 0..groups {
            for ky in 0..s.kh {
                for kx in 0..s.kw {
                    let phase = ((g * s.stride + ky % s.stride) * s.stride) + kx % s.stride;
                    offs.push(phase * plane + (ky / s.stride) * pw + kx / s.stride);
                }
            }
        }
        for oc in 0..s.out_c {
            let src = &w.data[oc * w.k_padded..oc * w.k_padded + w.k];
            let dst = &mut data[oc * taps * GROUP..(oc + 1) * taps * GROUP];
            for ic in 0..s.in_c {
                for ky in 0..s.kh {
                    for kx in 0..s.kw {
                        let t = ((ic / GROUP) * s.kh + ky) * s.kw + kx;
                        dst[t * GROUP + ic % GROUP] = src[(ic * s.kh + ky) * s.kw + kx];
                    }
                }
            }
        }
        let grid = s.out_h() * pw;
        let grid_end = grid.div_ceil(NR_MAX) * NR_MAX;
        let words = groups * s.stride * s.stride * plane;
        let max_off = offs.iter().copied().max().unwrap_or(0);
        let input_bytes = (words.max(max_off + grid_end)) * GROUP;
        if input_bytes >= u32::MAX as usize {
            return Err(Int8PackError::TooLarge);
        }
        Ok(Self {
            shape: s,
            data,
            scales: w.scales.clone(),
            row_sums: w.row_sums.clone(),
            offs: offs.into_iter().map(|o| o as u32).collect(),
            ph,
            pw,
            input_bytes,
        })
    }

    /// The convolution these weights were packed for.
    pub fn shape(&self) -> &Conv2dShape {
        &self.shape
    }

    /// Scratch bytes [`conv2d_int8_packed`] needs.
    pub fn scratch_len(&self) -> usize {
        self.input_bytes
    }

    /// Bytes of the packed weights.
    pub fn weight_bytes(&self) -> usize {
        self.data.len() + self.scales.len() * 8
    }

    fn groups(&self) -> usize {
        self.shape.in_c.div_ceil(GROUP)
    }
}

/// y = act(conv(x, w) + b + residual), bit-identical to [`super::int8::conv2d_int8`] with
/// the weights `w` was packed from. Short slices (never from a checked plan) do nothing.
pub fn conv2d_int8_packed(
    w: &PackedInt8Conv,
    x: &[f32],
    aq: ActivationQuant,
    b: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
    scratch: &mut [u8],
) {
    conv2d_int8_packed_with(Int8Kernel::detect(), w, x, aq, b, residual, act, y, scratch);
}

/// [`conv2d_int8_packed`] on a given kernel (one of [`Int8Kernel::available`]).
pub fn conv2d_int8_packed_with(
    kernel: Int8Kernel,
    w: &PackedInt8Conv,
    x: &[f32],
    aq: ActivationQuant,
    b: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
    scratch: &mut [u8],
) {
    let s = &w.shape;
    let sizes_ok = x.len() >= s.input_len()
        && y.len() >= s.output_len()
        && scratch.len() >= w.input_bytes
        && b.is_none_or(|b| b.len() >= s.out_c)
        && residual.is_none_or(|r| r.len() >= s.output_len());
    if !sizes_ok || !kernel.runs_here() {
        return;
    }
    let xq = &mut scratch[..w.input_bytes];
    let parallel = s.macs() >= PARALLEL_MACS && !single_threaded();
    let groups = w.groups();
    let group_bytes = s.stride * s.stride * w.ph * w.pw * GROUP;
    // The slack past the planes is read only for dropped grid columns: keep it defined.
    xq[groups * group_bytes..].fill(0);
    let (lo, hi) = xq[..groups * group_bytes].split_at_mut(groups / 2 * group_bytes);
    if parallel && groups > 1 {
        parallel::join(
            || quantize_groups(kernel, w, x, aq, 0, lo),
            || quantize_groups(kernel, w, x, aq, groups / 2, hi),
        );
    } else {
        quantize_groups(kernel, w, x, aq, 0, lo);
        quantize_groups(kernel, w, x, aq, groups / 2, hi);
    }
    let xq = &*xq;
    let (mr, nr) = (kernel.mr(), kernel.nr());
    let grid = s.out_h() * w.pw;
    let panels = grid.div_ceil(nr);
    // Enough work items for two threads to balance: split channels when positions are few.
    let chunks = 16usize.div_ceil(panels).min(s.out_c.div_ceil(mr)).max(1);
    let chunk = s.out_c.div_ceil(chunks).div_ceil(mr) * mr;
    let chunks = s.out_c.div_ceil(chunk);
    let items = panels * chunks;
    // From both ends (see TwoEnded): neighbouring panels' outputs share cache lines.
    let work = TwoEnded::new(items);
    let out = SharedMut(y.as_mut_ptr());
    let epi = Epi {
        aq,
        bias: b,
        residual,
        act,
    };
    let half = |h: usize| {
        while let Some(item) = work.claim(h) {
            let (p, c) = (item / chunks, item % chunks);
            let j0 = p * nr;
            let pnr = if kernel == Int8Kernel::Vnni512 && grid - j0 <= 16 {
                16
            } else {
                nr
            };
            let map = PanelMap::new(w, j0, pnr);
            let m1 = ((c + 1) * chunk).min(s.out_c);
            for m0 in (c * chunk..m1).step_by(mr) {
                // SAFETY: items are claimed once, so this tile's outputs are written only here;
                // `out` holds output_len (checked above).
                unsafe { tile(kernel, w, xq, &map, m0, &epi, out) };
            }
        }
    };
    if parallel {
        parallel::join(|| half(0), || half(1));
    } else {
        half(0);
    }
}

struct Epi<'a> {
    aq: ActivationQuant,
    bias: Option<&'a [f32]>,
    residual: Option<&'a [f32]>,
    act: Activation,
}

/// Quantises the channel groups from `g0` (as many as `dst` holds) into their phase planes;
/// the reference's rounding (`((x / s + zp).clamp(0, 127) + 0.5)` truncated).
fn quantize_groups(
    kernel: Int8Kernel,
    w: &PackedInt8Conv,
    x: &[f32],
    aq: ActivationQuant,
    g0: usize,
    dst: &mut [u8],
) {
    let wide = kernel == Int8Kernel::Vnni512;
    let narrow = matches!(kernel, Int8Kernel::AvxVnni | Int8Kernel::Avx2);
    let s = &w.shape;
    let st = s.stride;
    let inv = 1.0 / aq.scale;
    let zp = f32::from(aq.zero_point);
    let plane_bytes = w.ph * w.pw * GROUP;
    let group_bytes = st * st * plane_bytes;
    dst.fill(aq.zero_point);
    let q = |v: f32| ((v * inv + zp).clamp(0.0, 127.0) + 0.5) as u8;
    let plane_len = s.in_h * s.in_w;
    for (gi, planes) in dst.chunks_exact_mut(group_bytes).enumerate() {
        let g = g0 + gi;
        let chans = (s.in_c - g * GROUP).min(GROUP);
        for iy in 0..s.in_h {
            let yp = iy + s.pad;
            let (py, ry) = (yp % st, yp / st);
            #[cfg(target_arch = "x86_64")]
            if (wide || narrow) && st == 1 && chans == GROUP {
                let src: [&[f32]; GROUP] = std::array::from_fn(|c| {
                    &x[(g * GROUP + c) * plane_len + iy * s.in_w..][..s.in_w]
                });
                let at = (ry * w.pw + s.pad) * GROUP;
                let row = &mut planes[at..at + s.in_w * GROUP];
                if wide {
                    // SAFETY: AVX-512F (the VNNI kernel runs); 4 rows of in_w, in_w words out.
                    unsafe { x86::quantize_row4(src, inv, zp, row) };
                } else {
                    // SAFETY: AVX2 (the AVX2 or AVX-VNNI kernel runs); as above.
                    unsafe { x86::quantize_row4_avx2(src, inv, zp, row) };
                }
                continue;
            }
            let src: [&[f32]; GROUP] = std::array::from_fn(|c| {
                let c = (g * GROUP + c).min(s.in_c - 1);
                &x[c * plane_len + iy * s.in_w..][..s.in_w]
            });
            for px in 0..st {
                // Input columns of phase px: ix + pad ≡ px (mod stride).
                let first = (px + st - s.pad % st) % st;
                if first >= s.in_w {
                    continue;
                }
                let plane = &mut planes[(py * st + px) * plane_bytes..][..plane_bytes];
                let col0 = (first + s.pad) / st;
                let row = &mut plane[(ry * w.pw + col0) * GROUP..];
                let cols = (s.in_w - first).div_ceil(st);
                // One 4-byte word per pixel (channels past in_c keep the zero point).
                for (t, d) in row.chunks_exact_mut(GROUP).take(cols).enumerate() {
                    let ix = first + t * st;
                    for (c, row) in src.iter().enumerate().take(chans) {
                        d[c] = q(row[ix]);
                    }
                }
            }
        }
    }
}

/// One tile: channels `[m0, m0 + mr)` × grid positions `[j0, j0 + nr)`, epilogue included.
///
/// # Safety
/// `kernel` is available; `xq` holds `w.input_bytes`; `out` holds the conv's output and no
/// other thread writes this tile's outputs.
unsafe fn tile(
    kernel: Int8Kernel,
    w: &PackedInt8Conv,
    xq: &[u8],
    map: &PanelMap,
    m0: usize,
    epi: &Epi<'_>,
    out: SharedMut,
) {
    let (j0, nr) = (map.j0, map.nr);
    let s = &w.shape;
    let m = s.out_c;
    let kq = w.offs.len() * GROUP;
    let rows = kernel.mr().min(m - m0);
    let a: [*const i8; MR_MAX] =
        std::array::from_fn(|i| w.data[(m0 + i).min(m - 1) * kq..].as_ptr());
    let mut acc = [0i32; MR_MAX * NR_MAX];
    // SAFETY: b + 4·(offs[t] + j0 + nr) ≤ input_bytes (the slack, see `new`); a rows hold kq.
    let b = unsafe { xq.as_ptr().add(j0 * GROUP) };
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::Vnni512 => unsafe {
            if nr == 16 {
                x86::micro_vnni::<1>(&w.offs, b, &a, &mut acc);
            } else {
                x86::micro_vnni::<2>(&w.offs, b, &a, &mut acc);
            }
        },
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::AvxVnni => unsafe { x86::micro_avx_vnni(&w.offs, b, &a, &mut acc) },
        #[cfg(target_arch = "x86_64")]
        Int8Kernel::Avx2 => unsafe { x86::micro_avx2(&w.offs, b, &a, &mut acc) },
        _ => unsafe { micro_portable(&w.offs, b, &a, &mut acc) },
    }
    #[cfg(target_arch = "x86_64")]
    if kernel == Int8Kernel::Vnni512 && matches!(epi.act, Activation::None | Activation::Relu) {
        // SAFETY: AVX-512F present (VNNI implies it); as this function's contract.
        return unsafe { x86::epilogue_avx512(w, &acc, map, m0, rows, epi, out.ptr()) };
    }
    #[cfg(target_arch = "x86_64")]
    if matches!(kernel, Int8Kernel::AvxVnni | Int8Kernel::Avx2)
        && matches!(epi.act, Activation::None | Activation::Relu)
    {
        // SAFETY: AVX2 present (both kernels need it); as this function's contract.
        return unsafe { x86::epilogue_avx2(w, &acc, map, m0, rows, epi, out.ptr()) };
    }
    // SAFETY: as this function's contract.
    unsafe { epilogue_scalar(w, &acc, map, m0, rows, epi, out.ptr()) };
}

/// Portable 4 × 16: `acc[i · 32 + q]` = Σ_t Σ_c b[t][q][c] · a[i][t][c].
///
/// # Safety
/// `a[i]` readable for `4 · offs.len()`, `b + 4 · (offs[t] + 16)` readable for every t.
unsafe fn micro_portable(
    offs: &[u32],
    b: *const u8,
    a: &[*const i8; MR_MAX],
    acc: &mut [i32; MR_MAX * NR_MAX],
) {
    for (t, &off) in offs.iter().enumerate() {
        // SAFETY: as the contract.
        let bt = unsafe { std::slice::from_raw_parts(b.add(off as usize * GROUP), 16 * GROUP) };
        for i in 0..4 {
            // SAFETY: as the contract.
            let at = unsafe { std::slice::from_raw_parts(a[i].add(t * GROUP), GROUP) };
            for q in 0..16 {
                let bq = &bt[q * GROUP..q * GROUP + GROUP];
                acc[i * NR_MAX + q] += (0..GROUP)
                    .map(|c| i32::from(bq[c]) * i32::from(at[c]))
                    .sum::<i32>();
            }
        }
    }
}

/// Where a panel's grid positions land in the output, worked out once per panel (not per
/// tile: integer division per lane cost as much as the multiply-adds of a small layer).
struct PanelMap {
    j0: usize,
    nr: usize,
    /// Per lane: its output index, or `usize::MAX` for a dropped grid column.
    out: [usize; NR_MAX],
    /// Per 16 lanes: the valid lanes and the output index of the first one.
    masks: [u16; 2],
    first: [usize; 2],
}

impl PanelMap {
    fn new(w: &PackedInt8Conv, j0: usize, nr: usize) -> Self {
        let (oh, ow) = (w.shape.out_h(), w.shape.out_w());
        let mut map = Self {
            j0,
            nr,
            out: [usize::MAX; NR_MAX],
            masks: [0; 2],
            first: [0; 2],
        };
        let (mut oy, mut ox) = (j0 / w.pw, j0 % w.pw);
        for q in 0..nr {
            if oy < oh && ox < ow {
                let o = oy * ow + ox;
                map.out[q] = o;
                if map.masks[q / 16] == 0 {
                    map.first[q / 16] = o;
                }
                map.masks[q / 16] |= 1 << (q % 16);
            }
            ox += 1;
            if ox == w.pw {
                (oy, ox) = (oy + 1, 0);
            }
        }
        map
    }
}

/// The reference's epilogue, element by element.
///
/// # Safety
/// `out` holds the conv's output; this tile's outputs are this thread's.
unsafe fn epilogue_scalar(
    w: &PackedInt8Conv,
    acc: &[i32; MR_MAX * NR_MAX],
    map: &PanelMap,
    m0: usize,
    rows: usize,
    epi: &Epi<'_>,
    out: *mut f32,
) {
    let n = w.shape.out_h() * w.shape.out_w();
    for r in 0..rows {
        let c = m0 + r;
        let correction = i32::from(epi.aq.zero_point) * w.row_sums[c];
        let scale = epi.aq.scale * w.scales[c];
        let bias = epi.bias.and_then(|b| b.get(c)).copied().unwrap_or(0.0);
        for (q, &o) in map.out.iter().enumerate().take(map.nr) {
            if o == usize::MAX {
                continue;
            }
            let mut v = (acc[r * NR_MAX + q] - correction) as f32 * scale + bias;
            if let Some(res) = epi.residual.and_then(|res| res.get(c * n + o)) {
                v += res;
            }
            // SAFETY: c · n + o < output_len; see the contract.
            unsafe { *out.add(c * n + o) = epi.act.apply(v) };
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Epi, GROUP, MR_MAX, NR_MAX, PackedInt8Conv, PanelMap};
    use crate::cpu::Activation;
    use crate::cpu::conv::direct::{compress_store, expand_load};
    use std::arch::x86_64::*;

    /// AVX-512 VNNI 8 × (16·V): 8·V accumulators; per tap V B loads, 8 broadcasts.
    ///
    /// # Safety
    /// AVX-512F/BW/VNNI; `a[i]` readable for `4 · offs.len()`; `b + 4 · (offs[t] + 16·V)`
    /// readable for every t.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn micro_vnni<const V: usize>(
        offs: &[u32],
        b: *const u8,
        a: &[*const i8; MR_MAX],
        acc: &mut [i32; MR_MAX * NR_MAX],
    ) {
        // SAFETY: within the ranges the caller guarantees.
        unsafe {
            let mut s = [[_mm512_setzero_si512(); V]; MR_MAX];
            for (t, &off) in offs.iter().enumerate() {
                let bp = b.add(off as usize * GROUP);
                let bv: [__m512i; V] =
                    std::array::from_fn(|v| _mm512_loadu_si512(bp.add(v * 64).cast()));
                for i in 0..MR_MAX {
                    let av = _mm512_set1_epi32(a[i].add(t * GROUP).cast::<i32>().read_unaligned());
                    for v in 0..V {
                        s[i][v] = _mm512_dpbusd_epi32(s[i][v], bv[v], av);
                    }
                }
            }
            for (i, r) in s.iter().enumerate() {
                for (v, &x) in r.iter().enumerate() {
                    _mm512_storeu_si512(acc.as_mut_ptr().add(i * NR_MAX + v * 16).cast(), x);
                }
            }
        }
    }

    /// 4 channel rows → `dst` words (channel c in byte c), the reference's rounding 16
    /// pixels at a time (mul, add, clamp, +0.5, truncate: no FMA, so bit-identical).
    ///
    /// # Safety
    /// AVX-512F; every `src` row as long as `dst.len() / 4`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn quantize_row4(src: [&[f32]; GROUP], inv: f32, zp: f32, dst: &mut [u8]) {
        let len = dst.len() / GROUP;
        let (vinv, vzp) = (_mm512_set1_ps(inv), _mm512_set1_ps(zp));
        let (lo, hi, half) = (
            _mm512_setzero_ps(),
            _mm512_set1_ps(127.0),
            _mm512_set1_ps(0.5),
        );
        let mut i = 0;
        // SAFETY: i + 16 ≤ len ≤ every row's length; dst holds 4·len bytes.
        unsafe {
            while i + 16 <= len {
                let mut word = _mm512_setzero_si512();
                for (c, row) in src.iter().enumerate() {
                    let v = _mm512_loadu_ps(row.as_ptr().add(i));
                    let t = _mm512_add_ps(_mm512_mul_ps(v, vinv), vzp);
                    let t = _mm512_add_ps(_mm512_min_ps(_mm512_max_ps(t, lo), hi), half);
                    let q = _mm512_cvttps_epi32(t);
                    let q = _mm512_sllv_epi32(q, _mm512_set1_epi32(8 * c as i32));
                    word = _mm512_or_si512(word, q);
                }
                _mm512_storeu_si512(dst.as_mut_ptr().add(i * GROUP).cast(), word);
                i += 16;
            }
        }
        for p in i..len {
            for (c, row) in src.iter().enumerate() {
                dst[p * GROUP + c] = ((row[p] * inv + zp).clamp(0.0, 127.0) + 0.5) as u8;
            }
        }
    }

    /// [`quantize_row4`] on AVX2, 8 pixels at a time (the same operations, so the same bytes).
    ///
    /// # Safety
    /// AVX2; every `src` row as long as `dst.len() / 4`.
    #[target_feature(enable = "avx2")]
    pub unsafe fn quantize_row4_avx2(src: [&[f32]; GROUP], inv: f32, zp: f32, dst: &mut [u8]) {
        let len = dst.len() / GROUP;
        let (vinv, vzp) = (_mm256_set1_ps(inv), _mm256_set1_ps(zp));
        let (lo, hi, half) = (
            _mm256_setzero_ps(),
            _mm256_set1_ps(127.0),
            _mm256_set1_ps(0.5),
        );
        let mut i = 0;
        // SAFETY: i + 8 ≤ len ≤ every row's length; dst holds 4·len bytes.
        unsafe {
            while i + 8 <= len {
                let mut word = _mm256_setzero_si256();
                for (c, row) in src.iter().enumerate() {
                    let v = _mm256_loadu_ps(row.as_ptr().add(i));
                    let t = _mm256_add_ps(_mm256_mul_ps(v, vinv), vzp);
                    let t = _mm256_add_ps(_mm256_min_ps(_mm256_max_ps(t, lo), hi), half);
                    let q = _mm256_cvttps_epi32(t);
                    let q = _mm256_sllv_epi32(q, _mm256_set1_epi32(8 * c as i32));
                    word = _mm256_or_si256(word, q);
                }
                _mm256_storeu_si256(dst.as_mut_ptr().add(i * GROUP).cast(), word);
                i += 8;
            }
        }
        for p in i..len {
            for (c, row) in src.iter().enumerate() {
                dst[p * GROUP + c] = ((row[p] * inv + zp).clamp(0.0, 127.0) + 0.5) as u8;
            }
        }
    }

    /// The reference's epilogue on AVX2, 8 lanes at a time for the 16-lane tiles: a group
    /// of 8 valid lanes maps to 8 consecutive outputs (dropped grid columns sit at row
    /// ends), so it is one load of the residual and one store; a group with a dropped
    /// column goes lane by lane.
    ///
    /// # Safety
    /// AVX2; `out` holds the conv's output; this tile's outputs are this thread's.
    #[target_feature(enable = "avx2")]
    pub unsafe fn epilogue_avx2(
        w: &PackedInt8Conv,
        acc: &[i32; MR_MAX * NR_MAX],
        map: &PanelMap,
        m0: usize,
        rows: usize,
        epi: &Epi<'_>,
        out: *mut f32,
    ) {
        let n = w.shape.out_h() * w.shape.out_w();
        let relu = epi.act == Activation::Relu;
        let groups = map.nr.min(16) / 8;
        // SAFETY: a full group's outputs are c·n + first .. + 8 < output_len, each lane of a
        // partial group is bounds-checked by the map (and the residual has output_len
        // elements, checked by the caller).
        unsafe {
            for r in 0..rows {
                let c = m0 + r;
                let corr_s = i32::from(epi.aq.zero_point) * w.row_sums[c];
                let scale_s = epi.aq.scale * w.scales[c];
                let bias_s = epi.bias.and_then(|b| b.get(c)).copied().unwrap_or(0.0);
                let (corr, scale, bias) = (
                    _mm256_set1_epi32(corr_s),
                    _mm256_set1_ps(scale_s),
                    _mm256_set1_ps(bias_s),
                );
                for g in 0..groups {
                    let bits = (map.masks[0] >> (8 * g)) & 0xff;
                    if bits == 0 {
                        continue;
                    }
                    let lane0 = r * NR_MAX + g * 8;
                    if bits != 0xff {
                        for q in g * 8..g * 8 + 8 {
                            let o = map.out[q];
                            if o == usize::MAX {
                                continue;
                            }
                            let mut v = (acc[r * NR_MAX + q] - corr_s) as f32 * scale_s + bias_s;
                            if let Some(res) = epi.residual {
                                v += *res.get_unchecked(c * n + o);
                            }
                            *out.add(c * n + o) = epi.act.apply(v);
                        }
                        continue;
                    }
                    let a = _mm256_loadu_si256(acc.as_ptr().add(lane0).cast());
                    let f = _mm256_cvtepi32_ps(_mm256_sub_epi32(a, corr));
                    let mut f = _mm256_add_ps(_mm256_mul_ps(f, scale), bias);
                    let at = c * n + map.out[g * 8];
                    if let Some(res) = epi.residual {
                        f = _mm256_add_ps(f, _mm256_loadu_ps(res.as_ptr().add(at)));
                    }
                    if relu {
                        f = _mm256_max_ps(f, _mm256_setzero_ps());
                    }
                    _mm256_storeu_ps(out.add(at), f);
                }
            }
        }
    }

    /// AVX2 4 × 16: `vpmaddubsw` (u8 × i8 pairs → i16, exact for 7-bit activations) then
    /// `vpmaddwd` by 1 (pairs → i32): the same sums as `vpdpbusd`.
    ///
    /// # Safety
    /// AVX2; as [`micro_vnni`] with V = 1 and 4 rows.
    #[target_feature(enable = "avx2")]
    pub unsafe fn micro_avx2(
        offs: &[u32],
        b: *const u8,
        a: &[*const i8; MR_MAX],
        acc: &mut [i32; MR_MAX * NR_MAX],
    ) {
        // SAFETY: within the ranges the caller guarantees.
        unsafe {
            let ones = _mm256_set1_epi16(1);
            let mut s = [[_mm256_setzero_si256(); 2]; 4];
            for (t, &off) in offs.iter().enumerate() {
                let bp = b.add(off as usize * GROUP);
                let b0 = _mm256_loadu_si256(bp.cast());
                let b1 = _mm256_loadu_si256(bp.add(32).cast());
                for i in 0..4 {
                    let av = _mm256_set1_epi32(a[i].add(t * GROUP).cast::<i32>().read_unaligned());
                    let p0 = _mm256_madd_epi16(_mm256_maddubs_epi16(b0, av), ones);
                    let p1 = _mm256_madd_epi16(_mm256_maddubs_epi16(b1, av), ones);
                    s[i][0] = _mm256_add_epi32(s[i][0], p0);
                    s[i][1] = _mm256_add_epi32(s[i][1], p1);
                }
            }
            for (i, r) in s.iter().enumerate() {
                let d = acc.as_mut_ptr().add(i * NR_MAX);
                _mm256_storeu_si256(d.cast(), r[0]);
                _mm256_storeu_si256(d.add(8).cast(), r[1]);
            }
        }
    }

    /// [`micro_avx2`] with one VEX `vpdpbusd` per 8 lanes instead of the two-step sum.
    ///
    /// # Safety
    /// AVX-VNNI; as [`micro_avx2`].
    #[target_feature(enable = "avx2,avxvnni")]
    pub unsafe fn micro_avx_vnni(
        offs: &[u32],
        b: *const u8,
        a: &[*const i8; MR_MAX],
        acc: &mut [i32; MR_MAX * NR_MAX],
    ) {
        // SAFETY: within the ranges the caller guarantees.
        unsafe {
            let mut s = [[_mm256_setzero_si256(); 2]; 4];
            for (t, &off) in offs.iter().enumerate() {
                let bp = b.add(off as usize * GROUP);
                let b0 = _mm256_loadu_si256(bp.cast());
                let b1 = _mm256_loadu_si256(bp.add(32).cast());
                for i in 0..4 {
                    let av = _mm256_set1_epi32(a[i].add(t * GROUP).cast::<i32>().read_unaligned());
                    s[i][0] = _mm256_dpbusd_avx_epi32(s[i][0], b0, av);
                    s[i][1] = _mm256_dpbusd_avx_epi32(s[i][1], b1, av);
                }
            }
            for (i, r) in s.iter().enumerate() {
                let d = acc.as_mut_ptr().add(i * NR_MAX);
                _mm256_storeu_si256(d.cast(), r[0]);
                _mm256_storeu_si256(d.add(8).cast(), r[1]);
            }
        }
    }

    /// The reference's epilogue (`(acc − zp·Σw) as f32 · scale + bias (+ residual)`, ReLU)
    /// 16 lanes at a time: the valid lanes of a vector map to consecutive output indices
    /// (dropped columns sit at grid row ends), so residuals are expand-loaded and results
    /// compress-stored.
    ///
    /// # Safety
    /// AVX-512F; `out` holds the conv's output; this tile's outputs are this thread's.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn epilogue_avx512(
        w: &PackedInt8Conv,
        acc: &[i32; MR_MAX * NR_MAX],
        map: &PanelMap,
        m0: usize,
        rows: usize,
        epi: &Epi<'_>,
        out: *mut f32,
    ) {
        let n = w.shape.out_h() * w.shape.out_w();
        let vecs = map.nr / 16;
        let (masks, first) = (map.masks, map.first);
        let relu = epi.act == Activation::Relu;
        // SAFETY: lanes enabled by a mask are outputs of this tile: index c·n + first + rank
        // < output_len (and the residual has output_len elements, checked by the caller).
        unsafe {
            for r in 0..rows {
                let c = m0 + r;
                let corr = _mm512_set1_epi32(i32::from(epi.aq.zero_point) * w.row_sums[c]);
                let scale = _mm512_set1_ps(epi.aq.scale * w.scales[c]);
                let bias = _mm512_set1_ps(epi.bias.and_then(|b| b.get(c)).copied().unwrap_or(0.0));
                for v in 0..vecs {
                    let m = masks[v];
                    if m == 0 {
                        continue;
                    }
                    let a = _mm512_loadu_si512(acc.as_ptr().add(r * NR_MAX + v * 16).cast());
                    let f = _mm512_cvtepi32_ps(_mm512_sub_epi32(a, corr));
                    let mut f = _mm512_add_ps(_mm512_mul_ps(f, scale), bias);
                    let at = c * n + first[v];
                    if let Some(res) = epi.residual {
                        f = _mm512_add_ps(f, expand_load(m, res.as_ptr().add(at)));
                    }
                    if relu {
                        f = _mm512_max_ps(f, _mm512_setzero_ps());
                    }
                    if m == u16::MAX {
                        _mm512_storeu_ps(out.add(at), f);
                    } else {
                        compress_store(out.add(at), m, f);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::conv::int8::{QuantizedWeights, conv2d_int8, scratch_len};
    use crate::cpu::conv::testing::values;
    use proptest::prelude::*;

    /// Every available kernel equals the reference int8 conv bit for bit.
    fn check(s: Conv2dShape, bias: bool, res: bool, act: Activation, seed: u64) {
        let x = values(s.input_len(), seed);
        let wf = values(s.weight_len(), seed + 1);
        let b = values(s.out_c, seed + 2);
        let r = values(s.output_len(), seed + 3);
        let (b, r) = (bias.then_some(&b[..]), res.then_some(&r[..]));
        let qw = QuantizedWeights::quantize(&wf, s.out_c, s.depth());
        let aq = ActivationQuant::from_range(-0.8, 1.0);
        let mut want = vec![0.0; s.output_len()];
        let mut scratch = vec![0u8; scratch_len(&s, qw.k_padded)];
        conv2d_int8(&s, &x, &qw, aq, b, r, act, &mut want, &mut scratch);
        let packed = PackedInt8Conv::new(&s, &qw).unwrap();
        for kernel in Int8Kernel::available() {
            let mut got = vec![f32::NAN; s.output_len()];
            // Poisoned scratch: everything read must be written first.
            let mut scratch = vec![0xA5u8; packed.scratch_len()];
            conv2d_int8_packed_with(kernel, &packed, &x, aq, b, r, act, &mut got, &mut scratch);
            for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                assert_eq!(
                    g.to_bits(),
                    e.to_bits(),
                    "{kernel:?} {s:?} at {i}: {g} vs {e}"
                );
            }
        }
    }

    fn sh(
        in_c: usize,
        in_h: usize,
        in_w: usize,
        out_c: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Conv2dShape {
        Conv2dShape {
            in_c,
            in_h,
            in_w,
            out_c,
            kh: k,
            kw: k,
            stride,
            pad,
        }
    }

    #[test]
    fn resnet_shapes_match_the_reference_bit_for_bit() {
        check(sh(3, 40, 52, 16, 7, 2, 3), true, false, Activation::Relu, 1);
        check(sh(16, 15, 13, 24, 3, 1, 1), true, true, Activation::Relu, 2);
        check(
            sh(16, 15, 13, 32, 1, 2, 0),
            true,
            false,
            Activation::None,
            3,
        );
        check(sh(64, 4, 5, 72, 3, 1, 1), true, true, Activation::Relu, 4);
        check(sh(30, 8, 10, 20, 3, 2, 1), false, true, Activation::Gelu, 5);
        // Rows of ≥ 16 pixels with whole channel groups: the vector quantiser and full tiles.
        check(sh(8, 6, 37, 12, 3, 1, 1), true, true, Activation::Relu, 6);
        check(sh(12, 9, 33, 16, 1, 1, 0), true, false, Activation::None, 7);
    }

    #[test]
    fn bad_weights_are_refused() {
        let s = sh(5, 6, 6, 4, 3, 1, 1);
        let qw = QuantizedWeights::quantize(&values(4 * 5 * 9, 1), 4, 5 * 9);
        assert!(PackedInt8Conv::new(&s, &qw).is_ok());
        let other = Conv2dShape { out_c: 5, ..s };
        assert!(matches!(
            PackedInt8Conv::new(&other, &qw),
            Err(Int8PackError::Shape { .. })
        ));
        let tiny = Conv2dShape {
            in_h: 1,
            in_w: 1,
            pad: 0,
            ..s
        };
        assert_eq!(PackedInt8Conv::new(&tiny, &qw), Err(Int8PackError::Empty));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(40))]
        #[test]
        fn ragged_shapes_match_the_reference(
            in_c in 1usize..13, in_h in 1usize..14, in_w in 1usize..19, out_c in 1usize..21,
            k in prop::sample::select(vec![1usize, 3, 5, 7]), stride in 1usize..4, pad in 0usize..4,
            bias: bool, res: bool, relu: bool, seed in 0u64..1000,
        ) {
            let s = sh(in_c, in_h, in_w, out_c, k, stride, pad);
            prop_assume!(s.out_h() > 0 && s.out_w() > 0);
            let act = if relu { Activation::Relu } else { Activation::None };
            check(s, bias, res, act, seed);
        }
    }
}
