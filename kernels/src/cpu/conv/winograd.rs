//! Winograd F(2×2, 3×3) for the 3×3 stride-1 pad-1 convolutions with many output positions
//! (ResNet's layer1 and layer2 at 120×160): each 2×2 output tile of each channel pair takes
//! 16 multiplies instead of 36, so the convolution becomes 16 GEMMs
//! `M[ξ] (out_c × tiles) = U[ξ] (out_c × in_c) · V[ξ] (in_c × tiles)` with 2.25× fewer
//! multiply-adds than the direct conv (Lavin & Gray, "Fast Algorithms for Convolutional
//! Neural Networks", 2016). Deeper layers have too few tiles to fill a GEMM block: layer3's
//! 12–24 tiles take the output-channel-lane form (`winograd_lanes`, AVX-512), layer4's
//! handful `narrow` (Winograd's weights are 16/9 larger, and layer4 is bound by them).
//!
//! - `U[ξ][out_c][in_c] = G g Gᵀ` is made once, at load ([`WinogradConv::new`]).
//! - Each half of [`crate::cpu::parallel::join`] first splits every input channel, zero-padded,
//!   into even/odd column planes (its own copy: no barrier), so the 4×4 patches of 16
//!   consecutive tiles of a tile row are 16 contiguous loads.
//! - Then it claims blocks of 48 tiles (and, where there are fewer than four blocks, half
//!   of the output channels of one): `V[ξ][in_c][48] = Bᵀ d B` for the block goes to its
//!   own scratch (≤ 400 KiB, L2), the 16 GEMM tiles of each 8 output channels to a stack
//!   buffer (24 KiB, L1), and `Y = Aᵀ M A`, the bias, residual and activation straight to
//!   the NCHW output. (A first version transformed every tile into one shared `V` before
//!   the GEMMs: 1.2 MB for layer1, written to memory and read back across cores; blocks
//!   made layer1's conv 22 % faster on two threads and 13 % on one.)
//!
//! Error against the direct conv is a few f32 ulps of the output's scale (the transforms
//! only add, subtract and halve).

use super::{Conv2dShape, single_threaded};
use crate::cpu::Activation;
use crate::cpu::parallel::{self, SharedMut, TwoEnded, rows_to_fill};
use crate::cpu::sgemm::Isa;

/// Transform points per tile (4 × 4).
pub(super) const XI: usize = 16;
/// Output channels per GEMM tile.
const MR: usize = 8;
/// Tiles per GEMM block (three 16-lane vectors); the last block is 16, 32 or 48 wide.
const NB: usize = 48;
/// Fewer tiles than this: the direct conv is as fast (measured on layer3, 20 tiles, it is
/// faster: its weights are 9/16 the size).
const MIN_TILES: usize = 64;

/// A 3×3 stride-1 pad-1 convolution with its weights transformed for Winograd F(2×2, 3×3).
#[derive(Debug, Clone)]
pub struct WinogradConv {
    shape: Conv2dShape,
    /// `U[ξ][out_c][in_c]`.
    u: Vec<f32>,
}

/// Tile grid of a shape: rows, columns, count, padded count (a multiple of 16, full blocks
/// of [`NB`] then the last one rounded up to 16).
#[derive(Debug, Clone, Copy)]
pub(super) struct Grid {
    pub(super) th: usize,
    pub(super) tw: usize,
    pub(super) tiles: usize,
    pub(super) padded: usize,
    blocks: usize,
}

impl Grid {
    pub(super) const fn of(s: &Conv2dShape) -> Self {
        let (th, tw) = (s.out_h().div_ceil(2), s.out_w().div_ceil(2));
        let tiles = th * tw;
        let blocks = tiles.div_ceil(NB);
        let padded = if blocks == 0 {
            0
        } else {
            (blocks - 1) * NB + (tiles - (blocks - 1) * NB).div_ceil(16) * 16
        };
        Self {
            th,
            tw,
            tiles,
            padded,
            blocks,
        }
    }
    /// The grid with V's rows `padded` long (≥ the tile count; for the output-channel-lane
    /// form, which has no GEMM blocks).
    pub(super) const fn with_padded(s: &Conv2dShape, padded: usize) -> Self {
        let g = Self::of(s);
        Self {
            padded,
            blocks: 1,
            ..g
        }
    }
    /// Width of GEMM block `b` (16, 32 or 48).
    const fn block_width(&self, b: usize) -> usize {
        if b + 1 == self.blocks {
            self.padded - b * NB
        } else {
            NB
        }
    }
    /// Row length of one even/odd column plane: the `tw + 1` columns a tile row reads, plus
    /// slack for the 16-lane loads of a short last chunk.
    const fn plane_w(&self) -> usize {
        self.tw + 1 + 16
    }
    /// Padded rows of one channel's planes: `2·th + 2`.
    const fn plane_rows(&self) -> usize {
        2 * self.th + 2
    }
    /// Floats of one channel's padded planes: [`plane_rows`](Self::plane_rows) × 2 phases ×
    /// [`plane_w`](Self::plane_w).
    pub(super) const fn planes_len(&self) -> usize {
        self.plane_rows() * 2 * self.plane_w()
    }
}

impl WinogradConv {
    /// Whether the shape is one this runs (3×3, stride 1, pad 1, at least `MIN_TILES`
    /// tiles), whatever the CPU.
    pub const fn applies(s: &Conv2dShape) -> bool {
        s.kh == 3
            && s.kw == 3
            && s.stride == 1
            && s.pad == 1
            && s.in_c > 0
            && s.out_c > 0
            && s.out_h() > 0
            && Grid::of(s).tiles >= MIN_TILES
    }

    /// Whether the executor should run this shape here: it [`applies`](Self::applies) and
    /// this CPU has the AVX-512 or AVX2 kernels it was measured with (`MIDMOE_WINOGRAD=0`
    /// turns it off, for comparisons). AVX2: an AMD EPYC with AVX2+FMA and no AVX-512, 2
    /// threads, against `gemm::conv2d` (with its AVX2 direct conv): 64×30×40 → 64 424 µs vs
    /// 679, 128×15×20 → 128 471 µs vs 684.
    pub fn preferred(s: &Conv2dShape) -> bool {
        enabled() && matches!(Isa::detect(), Isa::Avx512 | Isa::Avx2) && Self::applies(s)
    }

    /// Whether this form has kernels for `isa` on this CPU (a CPUID test; the portable ones
    /// run everywhere), i.e. [`run_with`](Self::run_with)`(isa, …)` runs `isa`'s kernels.
    pub fn runs_on(isa: Isa) -> bool {
        isa.supported()
    }

    /// Transforms `w` (`[out_c, in_c, 3, 3]`); `None` if the shape does not
    /// [`apply`](Self::applies) or `w` is shorter than it needs.
    pub fn new(s: &Conv2dShape, w: &[f32]) -> Option<Self> {
        if !Self::applies(s) || w.len() < s.weight_len() {
            return None;
        }
        Some(Self {
            shape: *s,
            u: transform_weights(s, w),
        })
    }

    /// The convolution these weights were transformed for.
    pub fn shape(&self) -> &Conv2dShape {
        &self.shape
    }

    /// Bytes of the transformed weights (16/9 of the f32 weights).
    pub fn weight_bytes(&self) -> usize {
        self.u.len() * 4
    }

    /// Scratch floats [`run`](Self::run) needs: per half, every channel's padded planes and
    /// one block's `V`.
    pub fn scratch_len(&self) -> usize {
        2 * self.half_len()
    }

    fn half_len(&self) -> usize {
        let g = Grid::of(&self.shape);
        self.shape.in_c * g.planes_len() + XI * xi_stride(self.shape.in_c, NB)
    }

    /// y = act(conv(x, w) + b + residual), on the kernels this CPU has. Slices shorter than
    /// the shape needs leave `y` untouched (a checked plan never passes them).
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
        self.run_with(Isa::detect(), x, b, residual, act, y, scratch);
    }

    /// [`run`](Self::run) on `isa`'s kernels: AVX-512 or AVX2+FMA where `isa` names it and
    /// the CPU has it (a CPUID test, whatever `isa` says), else the best ISA below it that
    /// the CPU has (see [`Isa::or_below`]); [`Isa::Portable`] runs the portable ones.
    #[allow(clippy::too_many_arguments)]
    pub fn run_with(
        &self,
        isa: Isa,
        x: &[f32],
        b: Option<&[f32]>,
        residual: Option<&[f32]>,
        act: Activation,
        y: &mut [f32],
        scratch: &mut [f32],
    ) {
        let s = &self.shape;
        let g = Grid::of(s);
        let ok = x.len() >= s.input_len()
            && y.len() >= s.output_len()
            && scratch.len() >= self.scratch_len()
            && b.is_none_or(|b| b.len() >= s.out_c)
            && residual.is_none_or(|r| r.len() >= s.output_len());
        if !ok {
            return;
        }
        let simd = Simd::of(isa);
        let scratch_ptr = SharedMut(scratch.as_mut_ptr());
        let y_out = SharedMut(y.as_mut_ptr());
        let oc_blocks = s.out_c.div_ceil(MR);
        // Work items: tile blocks, each also split in two channel ranges when there are
        // too few blocks to share (layer2 at 120×160 has two).
        let parts = if g.blocks >= 4 { 1 } else { 2 };
        let items = g.blocks * parts;
        // From both ends (see TwoEnded): a block's last output rows share lines with the
        // next block's first.
        let work = TwoEnded::new(items);
        let epi = Epi { b, residual, act };
        let half = |h: usize| {
            if work.done() {
                return;
            }
            // SAFETY: half h owns scratch [h·half_len, (h+1)·half_len) (scratch_len holds
            // two): every channel's planes, then one block's V[ξ][c][NB].
            let own = unsafe {
                std::slice::from_raw_parts_mut(
                    scratch_ptr.ptr().add(h * self.half_len()),
                    self.half_len(),
                )
            };
            let (planes, v) = own.split_at_mut(s.in_c * g.planes_len());
            // Padded rows of this half's planes filled so far: only the rows its blocks read
            // (a half's blocks are contiguous, from its end). Filled up front for every row,
            // the planes had been paid by both halves.
            let mut filled = 0..0;
            let mut m = [0.0f32; XI * MR * NB];
            let mut transformed = usize::MAX;
            while let Some(item) = work.claim(h) {
                let (blk, part) = (item / parts, item % parts);
                let t0 = blk * NB;
                let t1 = (t0 + NB).min(g.tiles);
                for rows in rows_to_fill(&mut filled, tile_rows(&g, t0, t1)) {
                    if rows.is_empty() {
                        continue;
                    }
                    for (c, pl) in planes.chunks_exact_mut(g.planes_len()).enumerate() {
                        let plane = &x[c * s.in_h * s.in_w..][..s.in_h * s.in_w];
                        fill_plane_rows(simd, s, &g, plane, pl, rows.clone());
                    }
                }
                if transformed != blk {
                    for (c, pl) in planes.chunks_exact(g.planes_len()).enumerate() {
                        // SAFETY: v holds XI · in_c · NB floats, this half's.
                        unsafe { transform_tiles(simd, s, &g, pl, v.as_mut_ptr(), c, NB, t0, t1) };
                    }
                    transformed = blk;
                }
                let ob_begin = oc_blocks * part / parts;
                let ob_end = oc_blocks * (part + 1) / parts;
                for ob in ob_begin..ob_end {
                    // SAFETY: V of this block complete (above); this item's outputs (its
                    // channel range × its block's tiles) are written by no other item.
                    unsafe {
                        self.block_gemm(simd, g.block_width(blk), v.as_ptr(), ob * MR, &mut m);
                        output_transform(simd, s, &g, &m, blk, ob * MR, &epi, y_out.ptr());
                    }
                }
            }
        };
        if single_threaded() {
            half(0);
        } else {
            parallel::join(|| half(0), || half(1));
        }
    }

    /// `m[ξ][r][l] = Σ_c U[ξ][oc0 + r][c] · V[ξ][c][l]` for `l < width`, V one block's
    /// (`[ξ][in_c][NB]`).
    ///
    /// # Safety
    /// `v` holds `XI · in_c · NB` floats; `oc0 < out_c`; `width` is 16, 32 or 48.
    unsafe fn block_gemm(
        &self,
        simd: Simd,
        width: usize,
        v: *const f32,
        oc0: usize,
        m: &mut [f32; XI * MR * NB],
    ) {
        let (oc_n, ic_n) = (self.shape.out_c, self.shape.in_c);
        for xi in 0..XI {
            // Rows past out_c repeat the last one (computed, never stored).
            let a: [*const f32; MR] = std::array::from_fn(|r| {
                let oc = (oc0 + r).min(oc_n - 1);
                self.u[(xi * oc_n + oc) * ic_n..].as_ptr()
            });
            // SAFETY: ξ's rows of the block's V.
            let bp = unsafe { v.add(xi * xi_stride(ic_n, NB)) };
            let c = &mut m[xi * MR * NB..(xi + 1) * MR * NB];
            #[cfg(target_arch = "x86_64")]
            if simd.0 == Isa::Avx512 {
                // SAFETY: AVX-512F detected (Simd); A rows hold in_c, B rows `width` ≤ NB
                // floats at stride NB for in_c rows.
                unsafe {
                    match width {
                        16 => x86::kernel::<1>(ic_n, &a, bp, NB, c),
                        32 => x86::kernel::<2>(ic_n, &a, bp, NB, c),
                        _ => x86::kernel::<3>(ic_n, &a, bp, NB, c),
                    }
                }
                continue;
            }
            #[cfg(target_arch = "x86_64")]
            if simd.0 == Isa::Avx2 {
                // SAFETY: AVX2 and FMA detected (Simd); as above.
                unsafe { avx2::block_kernel(ic_n, &a, bp, width, c) };
                continue;
            }
            // SAFETY: as above.
            unsafe { kernel_portable(ic_n, &a, bp, NB, width, c) };
        }
    }
}

/// An [`Isa`] this CPU has, made only by [`Simd::of`]: the kernels it selects may run, so
/// the safe dispatchers below can call them on its word.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Simd(Isa);

impl Simd {
    /// `isa`, or the best ISA below it this CPU has ([`Isa::or_below`], a CPUID test).
    pub(super) fn of(isa: Isa) -> Self {
        Self(isa.or_below())
    }
}

/// False when `MIDMOE_WINOGRAD=0` (read once): both Winograd forms off, for comparisons.
pub(super) fn enabled() -> bool {
    use std::sync::OnceLock;
    static OFF: OnceLock<bool> = OnceLock::new();
    !*OFF.get_or_init(|| std::env::var("MIDMOE_WINOGRAD").is_ok_and(|v| v == "0"))
}

/// Floats between the V rows of consecutive ξ: `in_c · ld` and one cache line more. At
/// exactly `in_c · ld` (a multiple of 4 KiB at layer1's 64 × 48 and layer3's 256 × 20),
/// the transform's 16 store streams all fell in one L1 set (and 4K-aliased the loads).
pub(super) const fn xi_stride(in_c: usize, ld: usize) -> usize {
    in_c * ld + 16
}

/// `U[ξ][out_c][in_c] = G g Gᵀ` of 3×3 weights `w` (`[out_c, in_c, 3, 3]`, at least
/// `weight_len` long).
pub(super) fn transform_weights(s: &Conv2dShape, w: &[f32]) -> Vec<f32> {
    let (oc_n, ic_n) = (s.out_c, s.in_c);
    let mut u = vec![0.0; XI * oc_n * ic_n];
    for oc in 0..oc_n {
        for ic in 0..ic_n {
            let g = &w[(oc * ic_n + ic) * 9..][..9];
            // t = G g (4×3), then U = t Gᵀ (4×4); G = [1 0 0; ½ ½ ½; ½ −½ ½; 0 0 1].
            let mut t = [[0.0f32; 3]; 4];
            for j in 0..3 {
                let (g0, g1, g2) = (g[j], g[3 + j], g[6 + j]);
                t[0][j] = g0;
                t[1][j] = 0.5 * (g0 + g1 + g2);
                t[2][j] = 0.5 * (g0 - g1 + g2);
                t[3][j] = g2;
            }
            for (i, r) in t.iter().enumerate() {
                let row = [
                    r[0],
                    0.5 * (r[0] + r[1] + r[2]),
                    0.5 * (r[0] - r[1] + r[2]),
                    r[2],
                ];
                for (j, &v) in row.iter().enumerate() {
                    u[((i * 4 + j) * oc_n + oc) * ic_n + ic] = v;
                }
            }
        }
    }
    u
}

struct Epi<'a> {
    b: Option<&'a [f32]>,
    residual: Option<&'a [f32]>,
    act: Activation,
}

/// Channel `c`'s `V[ξ][c][tiles]` (rows `g.padded` long) from its input plane
/// (`in_h × in_w`), via the padded even/odd column planes in `pl`.
///
/// # Safety
/// `v` holds `XI · in_c · g.padded` floats; no other thread writes channel `c`'s rows.
pub(super) unsafe fn input_transform(
    simd: Simd,
    s: &Conv2dShape,
    g: &Grid,
    plane: &[f32],
    pl: &mut [f32],
    v: *mut f32,
    c: usize,
) {
    fill_planes(simd, s, g, plane, pl);
    // SAFETY: the caller's contract.
    unsafe { transform_tiles(simd, s, g, pl, v, c, g.padded, 0, g.tiles) }
}

/// [`fill_plane_rows`] of every padded row.
fn fill_planes(simd: Simd, s: &Conv2dShape, g: &Grid, plane: &[f32], pl: &mut [f32]) {
    fill_plane_rows(simd, s, g, plane, pl, 0..g.plane_rows());
}

/// [`fill_plane_rows_portable`], on `simd`'s kernels.
fn fill_plane_rows(
    simd: Simd,
    s: &Conv2dShape,
    g: &Grid,
    plane: &[f32],
    pl: &mut [f32],
    rows: std::ops::Range<usize>,
) {
    #[cfg(target_arch = "x86_64")]
    match simd.0 {
        // SAFETY: AVX-512F detected (Simd).
        Isa::Avx512 => return unsafe { x86::fill_plane_rows(s, g, plane, pl, rows) },
        // SAFETY: AVX2 and FMA detected (Simd).
        Isa::Avx2 => return unsafe { avx2::fill_plane_rows(s, g, plane, pl, rows) },
        Isa::Portable => {}
    }
    fill_plane_rows_portable(s, g, plane, pl, rows);
}

/// The padded rows tiles `t0 .. t1` read: tile row `ty` reads rows `2·ty .. 2·ty + 4`.
fn tile_rows(g: &Grid, t0: usize, t1: usize) -> std::ops::Range<usize> {
    if t1 <= t0 {
        return 0..0;
    }
    2 * (t0 / g.tw)..2 * ((t1 - 1) / g.tw) + 4
}

/// `V[ξ][c][t − t0] = Bᵀ d B` of channel `c`'s tiles `t0 .. t1`, from its planes `pl`
/// (made by [`fill_planes`]), into rows of `ld` floats.
///
/// # Safety
/// `v` holds `XI ·` [`xi_stride`]`(in_c, ld)` floats, `t1 − t0 ≤ ld`; no other thread
/// writes channel `c`'s rows.
#[allow(clippy::too_many_arguments)]
unsafe fn transform_tiles(
    simd: Simd,
    s: &Conv2dShape,
    g: &Grid,
    pl: &[f32],
    v: *mut f32,
    c: usize,
    ld: usize,
    t0: usize,
    t1: usize,
) {
    #[cfg(target_arch = "x86_64")]
    match simd.0 {
        // SAFETY: AVX-512F detected (Simd); the rest is the caller's contract.
        Isa::Avx512 => return unsafe { x86::transform_tiles(s, g, pl, v, c, ld, t0, t1) },
        // SAFETY: AVX2 and FMA detected (Simd); the rest is the caller's contract.
        Isa::Avx2 => return unsafe { avx2::transform_tiles(s, g, pl, v, c, ld, t0, t1) },
        Isa::Portable => {}
    }
    // SAFETY: the caller's contract.
    unsafe { transform_tiles_portable(s, g, pl, v, c, ld, t0, t1) }
}

/// Runs of at most 16 tiles of one tile row covering `t0 .. t1`: `(ty, tx0, n)`.
fn tile_runs(g: &Grid, t0: usize, t1: usize) -> impl Iterator<Item = (usize, usize, usize)> {
    let tw = g.tw;
    let rows = if t1 > t0 {
        t0 / tw..(t1 - 1) / tw + 1
    } else {
        0..0
    };
    rows.flat_map(move |ty| {
        let lo = t0.max(ty * tw) - ty * tw;
        let hi = t1.min((ty + 1) * tw) - ty * tw;
        (lo..hi)
            .step_by(16)
            .map(move |tx0| (ty, tx0, (hi - tx0).min(16)))
    })
}

/// Padded rows `rows` of channel plane `plane` (`in_h × in_w`) into `pl`, zero-padded and
/// split by column parity: padded row r (input row r − 1), column q (input column q − 1)
/// lives at `pl[(r·2 + q % 2)·pw + q / 2]`. Every float of those rows is written (rows 0 and
/// past the input, the left border and the columns past the input are zero).
fn fill_plane_rows_portable(
    s: &Conv2dShape,
    g: &Grid,
    plane: &[f32],
    pl: &mut [f32],
    rows: std::ops::Range<usize>,
) {
    let pw = g.plane_w();
    let (w, row_len) = (s.in_w, 2 * pw);
    for r in rows {
        let (even, odd) = pl[r * row_len..(r + 1) * row_len].split_at_mut(pw);
        if r == 0 || r > s.in_h {
            even.fill(0.0);
            odd.fill(0.0);
            continue;
        }
        let src = &plane[(r - 1) * w..r * w];
        // Input column ix is padded column ix + 1: odd plane ix / 2 for even ix, even plane
        // ix / 2 + 1 for odd ix.
        even[0] = 0.0;
        for ((o, e), pair) in odd.iter_mut().zip(&mut even[1..]).zip(src.chunks_exact(2)) {
            *o = pair[0];
            *e = pair[1];
        }
        let half = w / 2;
        if w % 2 == 1 {
            odd[half] = src[w - 1];
            odd[half + 1..].fill(0.0);
        } else {
            odd[half..].fill(0.0);
        }
        even[half + 1..].fill(0.0);
    }
}

/// The portable [`transform_tiles`].
///
/// # Safety
/// See [`transform_tiles`].
#[allow(clippy::too_many_arguments)]
unsafe fn transform_tiles_portable(
    s: &Conv2dShape,
    g: &Grid,
    pl: &[f32],
    v: *mut f32,
    c: usize,
    ld: usize,
    t0: usize,
    t1: usize,
) {
    let pw = g.plane_w();
    let stride_xi = xi_stride(s.in_c, ld);
    for (ty, tx0, n) in tile_runs(g, t0, t1) {
        {
            // d[r][j][l]: patch element (r, j) of tile tx0 + l.
            let mut d = [[[0.0f32; 16]; 4]; 4];
            for (r, dr) in d.iter_mut().enumerate() {
                let base = (2 * ty + r) * 2 * pw;
                let even = &pl[base + tx0..base + tx0 + 17];
                let odd = &pl[base + pw + tx0..base + pw + tx0 + 17];
                dr[0].copy_from_slice(&even[..16]);
                dr[1].copy_from_slice(&odd[..16]);
                dr[2].copy_from_slice(&even[1..17]);
                dr[3].copy_from_slice(&odd[1..17]);
            }
            // e = d B (columns), then V = Bᵀ e (rows); Bᵀ = [1 0 −1 0; 0 1 1 0; 0 −1 1 0; 0 1 0 −1].
            let mut e = [[[0.0f32; 16]; 4]; 4];
            for r in 0..4 {
                for l in 0..16 {
                    let (d0, d1, d2, d3) = (d[r][0][l], d[r][1][l], d[r][2][l], d[r][3][l]);
                    e[r][0][l] = d0 - d2;
                    e[r][1][l] = d1 + d2;
                    e[r][2][l] = d2 - d1;
                    e[r][3][l] = d1 - d3;
                }
            }
            let at = ty * g.tw + tx0 - t0;
            #[allow(clippy::needless_range_loop)] // column j of every row of e
            for j in 0..4 {
                let mut out = [[0.0f32; 16]; 4];
                for l in 0..16 {
                    let (e0, e1, e2, e3) = (e[0][j][l], e[1][j][l], e[2][j][l], e[3][j][l]);
                    out[0][l] = e0 - e2;
                    out[1][l] = e1 + e2;
                    out[2][l] = e2 - e1;
                    out[3][l] = e1 - e3;
                }
                for (i, o) in out.iter().enumerate() {
                    let xi = i * 4 + j;
                    let row = xi * stride_xi + c * ld;
                    // SAFETY: at + n ≤ t1 − t0 ≤ ld; row (ξ, c) is this call's.
                    let dst = unsafe { std::slice::from_raw_parts_mut(v.add(row + at), n) };
                    dst.copy_from_slice(&o[..n]);
                }
            }
        }
    }
}

/// `Y = Aᵀ M A` (Aᵀ = [1 1 1 0; 0 1 −1 −1]) of block `blk`'s tiles for channels
/// `oc0 .. oc0 + 8`, with the epilogue, into the NCHW output.
///
/// # Safety
/// `y` holds `out_c · out_h · out_w` floats; no other thread writes these channels' tiles of
/// this block.
unsafe fn output_transform(
    simd: Simd,
    s: &Conv2dShape,
    g: &Grid,
    m: &[f32; XI * MR * NB],
    blk: usize,
    oc0: usize,
    epi: &Epi<'_>,
    y: *mut f32,
) {
    #[cfg(target_arch = "x86_64")]
    match simd.0 {
        // SAFETY: AVX-512F detected (Simd); the rest is the caller's contract.
        Isa::Avx512 => return unsafe { x86::output_transform(s, g, m, blk, oc0, epi, y) },
        // SAFETY: AVX2 and FMA detected (Simd); the rest is the caller's contract.
        Isa::Avx2 => return unsafe { avx2::output_transform(s, g, m, blk, oc0, epi, y) },
        Isa::Portable => {}
    }
    // SAFETY: the caller's contract.
    unsafe { output_transform_body(s, g, m, blk, oc0, epi, y) }
}

/// The body of [`output_transform`] (inlined into the AVX-512 wrapper, as above).
///
/// # Safety
/// See [`output_transform`].
#[inline(always)]
unsafe fn output_transform_body(
    s: &Conv2dShape,
    g: &Grid,
    m: &[f32; XI * MR * NB],
    blk: usize,
    oc0: usize,
    epi: &Epi<'_>,
    y: *mut f32,
) {
    let (oh, ow) = (s.out_h(), s.out_w());
    let t_begin = blk * NB;
    let valid = (g.tiles - t_begin).min(g.block_width(blk));
    for r in 0..MR.min(s.out_c - oc0) {
        let oc = oc0 + r;
        let bias = epi.b.map_or(0.0, |b| b[oc]);
        let base = oc * oh * ow;
        for l0 in (0..valid).step_by(16) {
            let cnt = (valid - l0).min(16);
            // out[dy][dx][lane] of tiles l0 .. l0 + 16 (l0 + 16 ≤ the block's width).
            let mut out = [[[0.0f32; 16]; 2]; 2];
            let at = |xi: usize| &m[(xi * MR + r) * NB + l0..][..16];
            let mut t = [[[0.0f32; 16]; 2]; 4];
            for (i, ti) in t.iter_mut().enumerate() {
                let (m0, m1, m2, m3) = (at(i * 4), at(i * 4 + 1), at(i * 4 + 2), at(i * 4 + 3));
                for l in 0..16 {
                    ti[0][l] = m0[l] + m1[l] + m2[l];
                    ti[1][l] = m1[l] - m2[l] - m3[l];
                }
            }
            for dx in 0..2 {
                for l in 0..16 {
                    out[0][dx][l] = t[0][dx][l] + t[1][dx][l] + t[2][dx][l];
                    out[1][dx][l] = t[1][dx][l] - t[2][dx][l] - t[3][dx][l];
                }
            }
            // Runs of tiles in one tile row: two output rows of 2·run contiguous columns.
            let mut lane = 0;
            while lane < cnt {
                let tile = t_begin + l0 + lane;
                let (ty, tx) = (tile / g.tw, tile % g.tw);
                let run = (g.tw - tx).min(cnt - lane);
                let ox = 2 * tx;
                let len = (2 * run).min(ow - ox);
                for (dy, o) in out.iter().enumerate() {
                    let oy = 2 * ty + dy;
                    if oy >= oh {
                        break;
                    }
                    let mut row = [0.0f32; 32];
                    for k in 0..run {
                        row[2 * k] = o[0][lane + k];
                        row[2 * k + 1] = o[1][lane + k];
                    }
                    let idx = base + oy * ow + ox;
                    // SAFETY: idx + len ≤ out_c · oh · ow; these outputs are this item's.
                    let dst = unsafe { std::slice::from_raw_parts_mut(y.add(idx), len) };
                    epilogue(
                        dst,
                        &row[..len],
                        bias,
                        epi.residual.map(|res| &res[idx..idx + len]),
                        epi.act,
                    );
                }
                lane += run;
            }
        }
    }
}

/// `dst = act(src + bias + res)`, with the activation and residual matched outside the loop
/// so it vectorises.
#[inline(always)]
fn epilogue(dst: &mut [f32], src: &[f32], bias: f32, res: Option<&[f32]>, act: Activation) {
    match (res, act) {
        (Some(res), Activation::Relu) => {
            for ((d, &v), &r) in dst.iter_mut().zip(src).zip(res) {
                *d = (v + bias + r).max(0.0);
            }
        }
        (None, Activation::Relu) => {
            for (d, &v) in dst.iter_mut().zip(src) {
                *d = (v + bias).max(0.0);
            }
        }
        (Some(res), _) => {
            for ((d, &v), &r) in dst.iter_mut().zip(src).zip(res) {
                *d = act.apply(v + bias + r);
            }
        }
        (None, _) => {
            for (d, &v) in dst.iter_mut().zip(src) {
                *d = act.apply(v + bias);
            }
        }
    }
}

/// Portable GEMM tile: `c[r][l] = Σ_p a[r][p] · b[p·ldb + l]` for `l < width`.
///
/// # Safety
/// `a[r]` readable for `k`; `b + p·ldb .. + width` readable for `p < k`.
unsafe fn kernel_portable(
    k: usize,
    a: &[*const f32; MR],
    b: *const f32,
    ldb: usize,
    width: usize,
    c: &mut [f32],
) {
    for v0 in (0..width).step_by(16) {
        let mut acc = [[0.0f32; 16]; MR];
        for p in 0..k {
            // SAFETY: the caller's contract.
            let row = unsafe { std::slice::from_raw_parts(b.add(p * ldb + v0), 16) };
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let av = unsafe { *a[r].add(p) };
                for (o, &bv) in acc_r.iter_mut().zip(row) {
                    *o += av * bv;
                }
            }
        }
        for (r, acc_r) in acc.iter().enumerate() {
            c[r * NB + v0..r * NB + v0 + 16].copy_from_slice(acc_r);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{Activation, Conv2dShape, Epi, Grid, MR, NB, XI};

    /// [`super::fill_planes_portable`] on AVX-512: 32 input columns → 16 odd-plane and 16 even-plane
    /// columns per two loads and two permutes.
    ///
    /// # Safety
    /// AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn fill_plane_rows(
        s: &Conv2dShape,
        g: &Grid,
        plane: &[f32],
        pl: &mut [f32],
        rows: std::ops::Range<usize>,
    ) {
        let (pw, w) = (g.plane_w(), s.in_w);
        pl[rows.start * 2 * pw..rows.end * 2 * pw].fill(0.0);
        let even_idx = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let odd_idx = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
        let lanes = |n: usize| -> __mmask16 { if n >= 16 { u16::MAX } else { (1u16 << n) - 1 } };
        for iy in rows.start.max(1) - 1..rows.end.min(s.in_h + 1).saturating_sub(1) {
            let src = plane[iy * w..(iy + 1) * w].as_ptr();
            let row = (iy + 1) * 2 * pw;
            for k in (0..w).step_by(32) {
                let rem = w - k;
                // SAFETY: masked loads read only src[k .. w); stores land in this row's two
                // planes: odd[k/2 .. k/2 + 16) and even[k/2 + 1 .. k/2 + 17) with
                // k/2 + 17 ≤ tw + 17 = pw.
                unsafe {
                    let a = _mm512_maskz_loadu_ps(lanes(rem), src.add(k));
                    let b = _mm512_maskz_loadu_ps(lanes(rem.saturating_sub(16)), src.add(k + 16));
                    let dst = pl.as_mut_ptr().add(row);
                    // Input column ix is padded column ix + 1: even ix → odd plane ix / 2,
                    // odd ix → even plane ix / 2 + 1.
                    _mm512_storeu_ps(dst.add(pw + k / 2), _mm512_permutex2var_ps(a, even_idx, b));
                    _mm512_storeu_ps(dst.add(k / 2 + 1), _mm512_permutex2var_ps(a, odd_idx, b));
                }
            }
        }
    }

    /// [`super::output_transform`] on AVX-512 (ReLU or no activation; GELU takes the
    /// portable body): `Aᵀ M A` for 16 tiles in registers, interleaved into output rows by
    /// two permutes, the epilogue on (masked) 16-lane vectors.
    ///
    /// # Safety
    /// AVX-512F; see [`super::output_transform`].
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn output_transform(
        s: &Conv2dShape,
        g: &Grid,
        m: &[f32; XI * MR * NB],
        blk: usize,
        oc0: usize,
        epi: &Epi<'_>,
        y: *mut f32,
    ) {
        if !matches!(epi.act, Activation::None | Activation::Relu) {
            // SAFETY: forwarded contract.
            return unsafe { super::output_transform_body(s, g, m, blk, oc0, epi, y) };
        }
        let relu = epi.act == Activation::Relu;
        let (oh, ow) = (s.out_h(), s.out_w());
        let t_begin = blk * NB;
        let valid = (g.tiles - t_begin).min(g.block_width(blk));
        let lo_idx = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
        let hi_idx =
            _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
        let lanes = |n: usize| -> __mmask16 { if n >= 16 { u16::MAX } else { (1u16 << n) - 1 } };
        for r in 0..MR.min(s.out_c - oc0) {
            let oc = oc0 + r;
            let bias = _mm512_set1_ps(epi.b.map_or(0.0, |b| b[oc]));
            let base = oc * oh * ow;
            for l0 in (0..valid).step_by(16) {
                let cnt = (valid - l0).min(16);
                let mut mv = [_mm512_setzero_ps(); XI];
                for (xi, slot) in mv.iter_mut().enumerate() {
                    // SAFETY: l0 + 16 ≤ the block's width ≤ NB.
                    *slot = unsafe { _mm512_loadu_ps(m.as_ptr().add((xi * MR + r) * NB + l0)) };
                }
                let mut t = [[_mm512_setzero_ps(); 2]; 4];
                for (i, ti) in t.iter_mut().enumerate() {
                    let (m0, m1, m2, m3) = (mv[4 * i], mv[4 * i + 1], mv[4 * i + 2], mv[4 * i + 3]);
                    ti[0] = _mm512_add_ps(_mm512_add_ps(m0, m1), m2);
                    ti[1] = _mm512_sub_ps(_mm512_sub_ps(m1, m2), m3);
                }
                let mut rows = [[0.0f32; 32]; 2];
                for (dy, row) in rows.iter_mut().enumerate() {
                    let (a, b) = if dy == 0 {
                        (
                            _mm512_add_ps(_mm512_add_ps(t[0][0], t[1][0]), t[2][0]),
                            _mm512_add_ps(_mm512_add_ps(t[0][1], t[1][1]), t[2][1]),
                        )
                    } else {
                        (
                            _mm512_sub_ps(_mm512_sub_ps(t[1][0], t[2][0]), t[3][0]),
                            _mm512_sub_ps(_mm512_sub_ps(t[1][1], t[2][1]), t[3][1]),
                        )
                    };
                    // SAFETY: row holds 32 floats.
                    unsafe {
                        _mm512_storeu_ps(row.as_mut_ptr(), _mm512_permutex2var_ps(a, lo_idx, b));
                        _mm512_storeu_ps(
                            row.as_mut_ptr().add(16),
                            _mm512_permutex2var_ps(a, hi_idx, b),
                        );
                    }
                }
                // Runs of tiles in one tile row: two output rows of 2·run contiguous columns.
                let mut lane = 0;
                while lane < cnt {
                    let tile = t_begin + l0 + lane;
                    let (ty, tx) = (tile / g.tw, tile % g.tw);
                    let run = (g.tw - tx).min(cnt - lane);
                    let ox = 2 * tx;
                    let len = (2 * run).min(ow - ox);
                    for (dy, row) in rows.iter().enumerate() {
                        let oy = 2 * ty + dy;
                        if oy >= oh {
                            break;
                        }
                        let idx = base + oy * ow + ox;
                        for c in (0..len).step_by(16) {
                            let k = lanes(len - c);
                            // SAFETY: 2·lane + c + 16 ≤ 32 lanes of row read under mask
                            // k (2·lane + len ≤ 32); idx + len ≤ out_c·oh·ow, outputs that
                            // are this item's; the residual has as many.
                            unsafe {
                                let mut v =
                                    _mm512_maskz_loadu_ps(k, row.as_ptr().add(2 * lane + c));
                                v = _mm512_add_ps(v, bias);
                                if let Some(res) = epi.residual {
                                    v = _mm512_add_ps(
                                        v,
                                        _mm512_maskz_loadu_ps(k, res.as_ptr().add(idx + c)),
                                    );
                                }
                                if relu {
                                    v = _mm512_max_ps(v, _mm512_setzero_ps());
                                }
                                _mm512_mask_storeu_ps(y.add(idx + c), k, v);
                            }
                        }
                    }
                    lane += run;
                }
            }
        }
    }

    /// [`super::transform_tiles`] on AVX-512: per 16 tiles of a tile row, 16 loads from the
    /// planes, `Bᵀ d B` in registers, 16 (masked) stores.
    ///
    /// # Safety
    /// AVX-512F; see [`super::transform_tiles`].
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn transform_tiles(
        s: &Conv2dShape,
        g: &Grid,
        pl: &[f32],
        v: *mut f32,
        c: usize,
        ld: usize,
        t0: usize,
        t1: usize,
    ) {
        let pw = g.plane_w();
        let stride_xi = super::xi_stride(s.in_c, ld);
        let v = unsafe { v.add(c * ld) };
        for (ty, tx0, n) in super::tile_runs(g, t0, t1) {
            {
                let mask: __mmask16 = if n == 16 { u16::MAX } else { (1u16 << n) - 1 };
                // e[r][j]: row r of d B, for 16 tiles.
                let mut e = [[_mm512_setzero_ps(); 4]; 4];
                for (r, er) in e.iter_mut().enumerate() {
                    let at = (2 * ty + r) * 2 * pw + tx0;
                    // SAFETY: at + pw + 17 ≤ planes_len (rows < 2·th + 2, tx0 + 17 ≤ pw).
                    let (d0, d1, d2, d3) = unsafe {
                        let even = pl.as_ptr().add(at);
                        let odd = even.add(pw);
                        (
                            _mm512_loadu_ps(even),
                            _mm512_loadu_ps(odd),
                            _mm512_loadu_ps(even.add(1)),
                            _mm512_loadu_ps(odd.add(1)),
                        )
                    };
                    *er = [
                        _mm512_sub_ps(d0, d2),
                        _mm512_add_ps(d1, d2),
                        _mm512_sub_ps(d2, d1),
                        _mm512_sub_ps(d1, d3),
                    ];
                }
                let at = ty * g.tw + tx0 - t0;
                #[allow(clippy::needless_range_loop)] // column j of every row of e
                for j in 0..4 {
                    let out = [
                        _mm512_sub_ps(e[0][j], e[2][j]),
                        _mm512_add_ps(e[1][j], e[2][j]),
                        _mm512_sub_ps(e[2][j], e[1][j]),
                        _mm512_sub_ps(e[1][j], e[3][j]),
                    ];
                    for (i, &o) in out.iter().enumerate() {
                        // SAFETY: lanes at .. at + n ≤ t1 − t0 ≤ ld of row (ξ, c), this
                        // call's.
                        unsafe {
                            _mm512_mask_storeu_ps(v.add((i * 4 + j) * stride_xi + at), mask, o)
                        };
                    }
                }
            }
        }
    }

    /// 8 × (16·NV) tile over depth `k`: B row `p` at `b + p·ldb`; writes `c[r·NB + l]`.
    ///
    /// # Safety
    /// AVX-512F; `a[r]` readable for `k`; `b + p·ldb .. + 16·NV` readable for `p < k`;
    /// `c` holds `MR · NB`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn kernel<const NV: usize>(
        k: usize,
        a: &[*const f32; MR],
        b: *const f32,
        ldb: usize,
        c: &mut [f32],
    ) {
        assert!(c.len() >= MR * NB);
        // SAFETY: within the ranges the caller guarantees.
        unsafe {
            let mut acc = [[_mm512_setzero_ps(); NV]; MR];
            let mut bp = b;
            for p in 0..k {
                let mut bv = [_mm512_setzero_ps(); NV];
                for (q, slot) in bv.iter_mut().enumerate() {
                    *slot = _mm512_loadu_ps(bp.add(16 * q));
                }
                for r in 0..MR {
                    let av = _mm512_set1_ps(*a[r].add(p));
                    for q in 0..NV {
                        acc[r][q] = _mm512_fmadd_ps(av, bv[q], acc[r][q]);
                    }
                }
                bp = bp.add(ldb);
            }
            for (r, row) in acc.iter().enumerate() {
                for (q, &val) in row.iter().enumerate() {
                    _mm512_storeu_ps(c.as_mut_ptr().add(r * NB + 16 * q), val);
                }
            }
        }
    }
}

/// The AVX2+FMA kernels: the AVX-512 ones' data layout (16-tile runs, 48-tile blocks), each
/// 16 lanes as two 8-lane ymm halves.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{Conv2dShape, Epi, Grid, MR, NB, XI};

    /// Lanes `0 .. n` set (n ≤ 8), for the masked loads and stores.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn lanes(n: usize) -> __m256i {
        _mm256_cmpgt_epi32(
            _mm256_set1_epi32(n as i32),
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
        )
    }

    /// [`super::fill_plane_rows_portable`] on AVX2: 16 input columns → 8 odd-plane and 8
    /// even-plane columns per two loads, two shuffles and two lane permutes.
    ///
    /// # Safety
    /// AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn fill_plane_rows(
        s: &Conv2dShape,
        g: &Grid,
        plane: &[f32],
        pl: &mut [f32],
        rows: std::ops::Range<usize>,
    ) {
        let (pw, w) = (g.plane_w(), s.in_w);
        pl[rows.start * 2 * pw..rows.end * 2 * pw].fill(0.0);
        for iy in rows.start.max(1) - 1..rows.end.min(s.in_h + 1).saturating_sub(1) {
            let src = plane[iy * w..(iy + 1) * w].as_ptr();
            let row = (iy + 1) * 2 * pw;
            for k in (0..w).step_by(16) {
                let rem = w - k;
                // SAFETY: (masked) loads read only src[k .. w); stores land in this row's
                // two planes: odd[k/2 .. k/2 + 8) and even[k/2 + 1 .. k/2 + 9) with
                // k/2 + 9 ≤ tw + 17 = pw.
                unsafe {
                    let a = if rem >= 8 {
                        _mm256_loadu_ps(src.add(k))
                    } else {
                        _mm256_maskload_ps(src.add(k), lanes(rem))
                    };
                    let b = if rem >= 16 {
                        _mm256_loadu_ps(src.add(k + 8))
                    } else if rem > 8 {
                        _mm256_maskload_ps(src.add(k + 8), lanes(rem - 8))
                    } else {
                        _mm256_setzero_ps()
                    };
                    // [a0 a2 b0 b2 | a4 a6 b4 b6] → [a0 a2 a4 a6 b0 b2 b4 b6] (odd likewise).
                    let ev = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
                    let od = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
                    let ev = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(
                        _mm256_castps_pd(ev),
                    ));
                    let od = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(
                        _mm256_castps_pd(od),
                    ));
                    let dst = pl.as_mut_ptr().add(row);
                    // Input column ix is padded column ix + 1: even ix → odd plane ix / 2,
                    // odd ix → even plane ix / 2 + 1.
                    _mm256_storeu_ps(dst.add(pw + k / 2), ev);
                    _mm256_storeu_ps(dst.add(k / 2 + 1), od);
                }
            }
        }
    }

    /// [`super::transform_tiles`] on AVX2: per 8 tiles of a tile row, 16 loads from the
    /// planes, `Bᵀ d B` in registers, 16 (masked) stores.
    ///
    /// # Safety
    /// AVX2 and FMA; see [`super::transform_tiles`].
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn transform_tiles(
        s: &Conv2dShape,
        g: &Grid,
        pl: &[f32],
        v: *mut f32,
        c: usize,
        ld: usize,
        t0: usize,
        t1: usize,
    ) {
        let pw = g.plane_w();
        let stride_xi = super::xi_stride(s.in_c, ld);
        // SAFETY: channel c's rows start c·ld into every ξ's rows.
        let v = unsafe { v.add(c * ld) };
        for (ty, tx0, n) in super::tile_runs(g, t0, t1) {
            for l0 in (0..n).step_by(8) {
                let cnt = (n - l0).min(8);
                let mask = lanes(cnt);
                // e[r][j]: row r of d B, for 8 tiles.
                let mut e = [[_mm256_setzero_ps(); 4]; 4];
                for (r, er) in e.iter_mut().enumerate() {
                    let at = (2 * ty + r) * 2 * pw + tx0 + l0;
                    // SAFETY: at + pw + 9 ≤ planes_len (rows < 2·th + 2, tx0 + l0 + 9 ≤
                    // tx0 + 17 ≤ pw).
                    let (d0, d1, d2, d3) = unsafe {
                        let even = pl.as_ptr().add(at);
                        let odd = even.add(pw);
                        (
                            _mm256_loadu_ps(even),
                            _mm256_loadu_ps(odd),
                            _mm256_loadu_ps(even.add(1)),
                            _mm256_loadu_ps(odd.add(1)),
                        )
                    };
                    *er = [
                        _mm256_sub_ps(d0, d2),
                        _mm256_add_ps(d1, d2),
                        _mm256_sub_ps(d2, d1),
                        _mm256_sub_ps(d1, d3),
                    ];
                }
                let at = ty * g.tw + tx0 + l0 - t0;
                #[allow(clippy::needless_range_loop)] // column j of every row of e
                for j in 0..4 {
                    let out = [
                        _mm256_sub_ps(e[0][j], e[2][j]),
                        _mm256_add_ps(e[1][j], e[2][j]),
                        _mm256_sub_ps(e[2][j], e[1][j]),
                        _mm256_sub_ps(e[1][j], e[3][j]),
                    ];
                    for (i, &o) in out.iter().enumerate() {
                        // SAFETY: lanes at .. at + cnt ≤ t1 − t0 ≤ ld of row (ξ, c), this
                        // call's.
                        unsafe {
                            let dst = v.add((i * 4 + j) * stride_xi + at);
                            if cnt == 8 {
                                _mm256_storeu_ps(dst, o);
                            } else {
                                _mm256_maskstore_ps(dst, mask, o);
                            }
                        }
                    }
                }
            }
        }
    }

    /// [`super::output_transform`] on AVX2: `Aᵀ M A` for 8 tiles in registers, interleaved
    /// into output rows by unpacks and lane permutes, then [`super::epilogue`] (which this
    /// function's features vectorise) on each run of a tile row.
    ///
    /// # Safety
    /// AVX2 and FMA; see [`super::output_transform`].
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn output_transform(
        s: &Conv2dShape,
        g: &Grid,
        m: &[f32; XI * MR * NB],
        blk: usize,
        oc0: usize,
        epi: &Epi<'_>,
        y: *mut f32,
    ) {
        let (oh, ow) = (s.out_h(), s.out_w());
        let t_begin = blk * NB;
        let valid = (g.tiles - t_begin).min(g.block_width(blk));
        for r in 0..MR.min(s.out_c - oc0) {
            let oc = oc0 + r;
            let bias = epi.b.map_or(0.0, |b| b[oc]);
            let base = oc * oh * ow;
            for l0 in (0..valid).step_by(8) {
                let cnt = (valid - l0).min(8);
                // SAFETY: l0 + 8 ≤ the block's width ≤ NB (widths are multiples of 16).
                macro_rules! at {
                    ($xi:expr) => {
                        unsafe { _mm256_loadu_ps(m.as_ptr().add(($xi * MR + r) * NB + l0)) }
                    };
                }
                let mut t = [[_mm256_setzero_ps(); 2]; 4];
                for (i, ti) in t.iter_mut().enumerate() {
                    let (m0, m1) = (at!(4 * i), at!(4 * i + 1));
                    let (m2, m3) = (at!(4 * i + 2), at!(4 * i + 3));
                    ti[0] = _mm256_add_ps(_mm256_add_ps(m0, m1), m2);
                    ti[1] = _mm256_sub_ps(_mm256_sub_ps(m1, m2), m3);
                }
                let mut rows = [[0.0f32; 16]; 2];
                for (dy, row) in rows.iter_mut().enumerate() {
                    let (a, b) = if dy == 0 {
                        (
                            _mm256_add_ps(_mm256_add_ps(t[0][0], t[1][0]), t[2][0]),
                            _mm256_add_ps(_mm256_add_ps(t[0][1], t[1][1]), t[2][1]),
                        )
                    } else {
                        (
                            _mm256_sub_ps(_mm256_sub_ps(t[1][0], t[2][0]), t[3][0]),
                            _mm256_sub_ps(_mm256_sub_ps(t[1][1], t[2][1]), t[3][1]),
                        )
                    };
                    // [a0 b0 a1 b1 | a4 b4 a5 b5], [a2 b2 a3 b3 | a6 b6 a7 b7] → a0 b0 … a7 b7.
                    let lo = _mm256_unpacklo_ps(a, b);
                    let hi = _mm256_unpackhi_ps(a, b);
                    // SAFETY: row holds 16 floats.
                    unsafe {
                        _mm256_storeu_ps(row.as_mut_ptr(), _mm256_permute2f128_ps::<0x20>(lo, hi));
                        _mm256_storeu_ps(
                            row.as_mut_ptr().add(8),
                            _mm256_permute2f128_ps::<0x31>(lo, hi),
                        );
                    }
                }
                // Runs of tiles in one tile row: two output rows of 2·run contiguous columns.
                let mut lane = 0;
                while lane < cnt {
                    let tile = t_begin + l0 + lane;
                    let (ty, tx) = (tile / g.tw, tile % g.tw);
                    let run = (g.tw - tx).min(cnt - lane);
                    let ox = 2 * tx;
                    let len = (2 * run).min(ow - ox);
                    for (dy, row) in rows.iter().enumerate() {
                        let oy = 2 * ty + dy;
                        if oy >= oh {
                            break;
                        }
                        let idx = base + oy * ow + ox;
                        // SAFETY: idx + len ≤ out_c · oh · ow; these outputs are this item's.
                        let dst = unsafe { std::slice::from_raw_parts_mut(y.add(idx), len) };
                        super::epilogue(
                            dst,
                            &row[2 * lane..2 * lane + len],
                            bias,
                            epi.residual.map(|res| &res[idx..idx + len]),
                            epi.act,
                        );
                    }
                    lane += run;
                }
            }
        }
    }

    /// The block GEMM of one ξ: `c[r·NB + l] = Σ_p a[r][p] · b[p·NB + l]` for 8 rows and
    /// `l < width`, as 4 × 16 tiles (8 accumulators). A 4 × 24 tile (12 accumulators, all
    /// 16 ymm registers with its B vectors and broadcast) had LLVM spill an accumulator in
    /// the loop: 1 thread on this AMD EPYC (AVX2, no AVX-512), 64×30×40 → 64 took 1124 µs
    /// with it, 778 µs with 4 × 16; 128×15×20 → 128, 1009 µs and 780 µs.
    ///
    /// # Safety
    /// AVX2 and FMA; `a[r]` readable for `k`; `b + p·NB .. + width` readable for `p < k`;
    /// `width` is 16, 32 or 48; `c` holds `MR · NB`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn block_kernel(
        k: usize,
        a: &[*const f32; MR],
        b: *const f32,
        width: usize,
        c: &mut [f32],
    ) {
        assert!(c.len() >= MR * NB);
        for half in 0..MR / 4 {
            let ah: [*const f32; 4] = std::array::from_fn(|r| a[half * 4 + r]);
            // SAFETY: rows half·4 .. half·4 + 4 of c, columns < width ≤ NB; B columns
            // < width.
            unsafe {
                let ch = c.as_mut_ptr().add(half * 4 * NB);
                for v0 in (0..width).step_by(16) {
                    kernel::<2>(k, &ah, b.add(v0), ch.add(v0));
                }
            }
        }
    }

    /// 4 × (8·NV) tile over depth `k`: B row `p` at `b + p·NB`; writes `c[r·NB + l]`.
    ///
    /// # Safety
    /// AVX2 and FMA; `a[r]` readable for `k`; `b + p·NB .. + 8·NV` readable for `p < k`;
    /// `c + r·NB .. + 8·NV` writable for `r < 4`.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn kernel<const NV: usize>(k: usize, a: &[*const f32; 4], b: *const f32, c: *mut f32) {
        // SAFETY: within the ranges the caller guarantees.
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); NV]; 4];
            let mut bp = b;
            for p in 0..k {
                let mut bv = [_mm256_setzero_ps(); NV];
                for (q, slot) in bv.iter_mut().enumerate() {
                    *slot = _mm256_loadu_ps(bp.add(8 * q));
                }
                for r in 0..4 {
                    let av = _mm256_broadcast_ss(&*a[r].add(p));
                    for q in 0..NV {
                        acc[r][q] = _mm256_fmadd_ps(av, bv[q], acc[r][q]);
                    }
                }
                bp = bp.add(NB);
            }
            for (r, row) in acc.iter().enumerate() {
                for (q, &val) in row.iter().enumerate() {
                    _mm256_storeu_ps(c.add(r * NB + 8 * q), val);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::conv::testing::{assert_matches_reference, values};

    fn check(s: Conv2dShape, bias: bool, res: bool, act: Activation, seed: u64) {
        let wc = WinogradConv::new(&s, &values(s.weight_len(), seed + 1)).expect("applies");
        for isa in [Isa::Avx512, Isa::Avx2, Isa::Portable] {
            if !WinogradConv::runs_on(isa) {
                continue;
            }
            // NaN-filled scratch: no stale read.
            let mut scratch = vec![f32::NAN; wc.scratch_len()];
            assert_matches_reference(&s, bias, res, act, seed, 1e-5, 1e-6, |x, _, b, r, y| {
                wc.run_with(isa, x, b, r, act, y, &mut scratch)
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
    fn resnet_layer_shapes_match_the_direct_conv() {
        // layer1 and layer2 at 120×160 (scaled down in channels to keep the test quick).
        check(sh(16, 30, 40, 24), true, true, Activation::Relu, 1);
        check(sh(24, 15, 20, 16), true, false, Activation::Relu, 2);
    }

    #[test]
    fn resnet_layer_shapes_at_full_size_match_the_direct_conv() {
        // layer1 and layer2 of ResNet-18 at 120×160, every channel (every ISA the CPU has).
        check(sh(64, 30, 40, 64), true, true, Activation::Relu, 7);
        check(sh(128, 15, 20, 128), true, false, Activation::Relu, 8);
    }

    #[test]
    fn ragged_shapes_match_the_direct_conv() {
        // Odd sizes (half tiles at the bottom and right), channels not a multiple of 8,
        // blocks of every width, a row of tiles longer than 16, GELU.
        check(sh(5, 17, 35, 13), true, true, Activation::Gelu, 3);
        check(sh(3, 23, 11, 9), false, false, Activation::None, 4);
        check(sh(1, 16, 16, 1), true, true, Activation::Relu, 5);
        check(sh(7, 31, 66, 17), false, true, Activation::Relu, 6);
    }

    #[test]
    fn only_3x3_stride_1_pad_1_with_enough_tiles_applies() {
        assert!(WinogradConv::applies(&sh(64, 30, 40, 64)));
        assert!(WinogradConv::applies(&sh(128, 15, 20, 128)));
        // layer3 / layer4 at 120×160: 20 and 6 tiles.
        assert!(!WinogradConv::applies(&sh(256, 8, 10, 256)));
        assert!(!WinogradConv::applies(&sh(512, 4, 5, 512)));
        assert!(!WinogradConv::applies(&Conv2dShape {
            stride: 2,
            ..sh(64, 30, 40, 64)
        }));
        assert!(!WinogradConv::applies(&Conv2dShape {
            pad: 0,
            ..sh(64, 30, 40, 64)
        }));
        assert!(!WinogradConv::applies(&Conv2dShape {
            kh: 1,
            kw: 1,
            pad: 0,
            ..sh(64, 30, 40, 64)
        }));
        let s = sh(4, 16, 16, 4);
        assert!(WinogradConv::new(&s, &vec![0.0; s.weight_len() - 1]).is_none());
    }

    #[test]
    fn short_slices_leave_the_output_alone() {
        let s = sh(2, 16, 16, 3);
        let wc = WinogradConv::new(&s, &values(s.weight_len(), 9)).expect("applies");
        let mut y = vec![7.0; s.output_len()];
        let mut scratch = vec![0.0; wc.scratch_len() - 1];
        wc.run(
            &values(s.input_len(), 1),
            None,
            None,
            Activation::None,
            &mut y,
            &mut scratch,
        );
        assert!(y.iter().all(|&v| v == 7.0));
    }
}
