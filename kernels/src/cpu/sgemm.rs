//! The f32 GEMM core behind the convolutions: `C[m, n] (+)= A[m, k] · B[k, n]` with
//!
//! - A row-major with any row stride (`lda`) and **not packed**: the micro-kernel broadcasts
//!   one A element per row per k, so it reads `MR` rows of A sequentially — the conv weights
//!   `[out_c, in_c·kh·kw]` are used exactly as stored, nothing is re-packed per call;
//! - B **packed in panels** of `nr` columns, each panel `[k][nr]` contiguous (the conv's
//!   im2col writes this layout directly, zero-padded past `n`);
//! - C row-major with row stride `ldc`.
//!
//! Micro-kernels: AVX-512F 8×32 (with 8×16 for a short last panel) where the CPU
//! has it, AVX2+FMA 6×16, and a portable 4×16 fallback (auto-vectorised). [`Isa::detect`]
//! picks the ISA (a cached CPUID test); panels are [`Isa::panel_nr`] wide. Nothing here allocates: edge tiles go
//! through a stack buffer.

use super::Activation;

/// Depth block: a `KC × nr` B slice (32 KiB at nr = 32) stays in L1/L2 while A rows stream.
pub const KC: usize = 256;
/// The widest panel any kernel uses (scratch is sized for it).
pub const NR_MAX: usize = 32;
const MR_MAX: usize = 8;

/// Which micro-kernel runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F: 8×32 (and 8×16) micro-kernels.
    Avx512,
    /// AVX2 + FMA: 6×16 micro-kernel.
    Avx2,
    /// Plain Rust, 4×16, any CPU.
    Portable,
}

impl Isa {
    /// The best kernel this CPU runs ([`crate::cpu::isa::caps`]: `MIDMOE_ISA` caps it).
    pub fn detect() -> Self {
        let caps = crate::cpu::isa::caps();
        if caps.avx512 {
            Isa::Avx512
        } else if caps.avx2_fma {
            Isa::Avx2
        } else {
            Isa::Portable
        }
    }
    /// Whether this CPU (as capped) runs the kernel.
    pub fn runs_here(self) -> bool {
        let caps = crate::cpu::isa::caps();
        match self {
            Isa::Avx512 => caps.avx512,
            Isa::Avx2 => caps.avx2_fma,
            Isa::Portable => true,
        }
    }
    /// Whether this CPU has the instructions `self`'s kernels use (a CPUID test that ignores
    /// `MIDMOE_ISA`, so a caller naming an ISA explicitly still gets only what runs here).
    pub fn supported(self) -> bool {
        let cpu = crate::cpu::isa::Caps::cpu();
        match self {
            Isa::Portable => true,
            Isa::Avx512 => cpu.avx512,
            Isa::Avx2 => cpu.avx2_fma,
        }
    }
    /// `self` if the CPU [`supports`](Self::supported) it, else the best ISA below it that
    /// it does (AVX-512 → AVX2 → portable).
    pub fn or_below(self) -> Isa {
        match self {
            Isa::Avx512 if Isa::Avx512.supported() => Isa::Avx512,
            Isa::Avx512 | Isa::Avx2 if Isa::Avx2.supported() => Isa::Avx2,
            _ => Isa::Portable,
        }
    }
    /// Rows of C per micro-kernel call.
    pub const fn mr(self) -> usize {
        match self {
            Isa::Avx512 => 8,
            Isa::Avx2 => 6,
            Isa::Portable => 4,
        }
    }
    /// Columns of C per micro-kernel call = packed panel width (of all panels but the
    /// last, see [`Isa::tail_nr`]).
    pub const fn nr(self) -> usize {
        match self {
            Isa::Avx512 => 32,
            Isa::Avx2 | Isa::Portable => 16,
        }
    }
    /// Width of the last panel of `n` columns: AVX-512 has an 8×16 kernel so a remainder
    /// of 1..=16 columns (e.g. the 8×10 = 80 positions of layer3 at 120×160) does not pay
    /// for 32. (Measured on L1-resident data: 8×32 154 GFLOP/s, 8×16 121, a zmm+ymm 8×24
    /// 97 — so 17..=31 columns stay a 32-wide panel.)
    pub const fn tail_nr(self, n: usize) -> usize {
        let rem = n % self.nr();
        match self {
            Isa::Avx512 if rem != 0 && rem <= 16 => 16,
            _ => self.nr(),
        }
    }
    /// Panels of `n` columns: (count, width of panel `p`) — every panel is `nr()` wide
    /// (starting at `p · nr()`) except the last, `tail_nr(n)` wide.
    pub const fn panels(self, n: usize) -> usize {
        n.div_ceil(self.nr())
    }
    /// Width of panel `p` of `n` columns: `nr()`, or `tail_nr(n)` for the last.
    pub const fn panel_nr(self, n: usize, p: usize) -> usize {
        if p + 1 == self.panels(n) {
            self.tail_nr(n)
        } else {
            self.nr()
        }
    }
}

/// What to do with each C element after the last depth block: `act(c + bias[row] +
/// residual[row, col])`.
#[derive(Clone, Copy)]
pub struct Epilogue<'a> {
    /// Per row of C (`[m]`).
    pub bias: Option<&'a [f32]>,
    /// Same layout as C (row stride `ldc`).
    pub residual: Option<&'a [f32]>,
    /// Applied last, after bias and residual.
    pub act: Activation,
}

/// C tile `[m0 .. m0 + mr) × [j0, j0 + nr)` over depth `[k0, k1)`, for the `nr`-wide panel
/// starting at column `j0` (`bp` = that panel's packed data, full depth; `nr` is
/// [`Isa::panel_nr`]). The first depth block overwrites C, later ones accumulate; the
/// epilogue runs when `k1 == k`.
///
/// # Safety
/// `a` holds `m × lda` elements with `lda ≥ k`; `bp` holds `k × nr`; `c` holds
/// `m × ldc` with `ldc ≥ n`; `m0 < m`, `j0 < n`, `k0 < k1 ≤ k`; no other thread writes the
/// tile.
#[allow(clippy::too_many_arguments)]
pub unsafe fn tile(
    isa: Isa,
    nr: usize,
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    lda: usize,
    bp: *const f32,
    c: *mut f32,
    ldc: usize,
    m0: usize,
    j0: usize,
    k0: usize,
    k1: usize,
    epi: &Epilogue<'_>,
) {
    let mr = isa.mr();
    let rows = mr.min(m - m0);
    let cols = nr.min(n - j0);
    let mut arows = [std::ptr::null::<f32>(); MR_MAX];
    for (i, p) in arows.iter_mut().enumerate().take(mr) {
        // Rows past m repeat the last one; their results are discarded.
        // SAFETY: row (m0 + i).min(m - 1) < m and k0 < k ≤ lda.
        *p = unsafe { a.add((m0 + i).min(m - 1) * lda + k0) };
    }
    // SAFETY: k0 < k, panel holds k × nr.
    let b = unsafe { bp.add(k0 * nr) };
    let kc = k1 - k0;
    let accumulate = k0 != 0;
    let full = rows == mr && cols == nr;
    // SAFETY: (m0, j0) is inside C.
    let ctile = unsafe { c.add(m0 * ldc + j0) };
    // SAFETY: arows point at kc readable elements each, b at kc × nr, the C pointer at an
    // mr × nr tile of its stride (C's own full tile, or `local`); the ISA was detected.
    let run = |cp: *mut f32, cld: usize| unsafe {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 if nr == 16 => x86::kernel_8x16(kc, &arows, b, cp, cld, accumulate),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => x86::kernel_8x32(kc, &arows, b, cp, cld, accumulate),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => x86::kernel_6x16(kc, &arows, b, cp, cld, accumulate),
            _ => portable_4x16(kc, &arows, b, cp, cld, accumulate),
        }
    };
    if full {
        run(ctile, ldc);
    } else {
        // Edge tile: through a stack buffer (only the valid part of C is read or written).
        let mut local = [0.0f32; MR_MAX * NR_MAX];
        for r in 0..rows {
            for q in 0..cols {
                if accumulate {
                    // SAFETY: r < rows, q < cols: inside C.
                    local[r * nr + q] = unsafe { *ctile.add(r * ldc + q) };
                }
            }
        }
        run(local.as_mut_ptr(), nr);
        for r in 0..rows {
            for q in 0..cols {
                // SAFETY: as above.
                unsafe { *ctile.add(r * ldc + q) = local[r * nr + q] };
            }
        }
    }
    if k1 == k {
        for r in 0..rows {
            let row = m0 + r;
            let bias = epi.bias.and_then(|b| b.get(row)).copied().unwrap_or(0.0);
            // SAFETY: the tile's row segment is inside C and only this thread touches it.
            let out = unsafe { std::slice::from_raw_parts_mut(ctile.add(r * ldc), cols) };
            let res = epi
                .residual
                .and_then(|res| res.get(row * ldc + j0..row * ldc + j0 + cols));
            match res {
                Some(res) => {
                    for (o, &rv) in out.iter_mut().zip(res) {
                        *o = epi.act.apply(*o + bias + rv);
                    }
                }
                None => {
                    for o in out.iter_mut() {
                        *o = epi.act.apply(*o + bias);
                    }
                }
            }
        }
    }
}

/// Portable 4×16 kernel (the compiler vectorises the 16-wide rows).
///
/// # Safety
/// As [`tile`]'s kernels: `a[i]` readable for `kc`, `b` for `kc × 16`, `c` a 4×16 tile.
unsafe fn portable_4x16(
    kc: usize,
    a: &[*const f32; MR_MAX],
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    let mut acc = [[0.0f32; 16]; 4];
    for p in 0..kc {
        // SAFETY: p < kc.
        let brow: &[f32; 16] = unsafe { &*(b.add(p * 16) as *const [f32; 16]) };
        for (i, row) in acc.iter_mut().enumerate() {
            // SAFETY: p < kc.
            let av = unsafe { *a[i].add(p) };
            for (s, &bv) in row.iter_mut().zip(brow) {
                *s += av * bv;
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        for (q, &v) in row.iter().enumerate() {
            // SAFETY: inside the 4×16 tile.
            unsafe {
                let d = c.add(i * ldc + q);
                *d = if accumulate { *d + v } else { v };
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::MR_MAX;
    use std::arch::x86_64::*;

    /// AVX2+FMA 6×16: 12 accumulators, 2 B vectors, 1 broadcast (15 of 16 ymm registers).
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; `a[0..6]` readable for `kc`, `b` for `kc × 16`, `c` a 6×16
    /// tile of stride `ldc`.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn kernel_6x16(
        kc: usize,
        a: &[*const f32; MR_MAX],
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        // SAFETY: pointer arithmetic stays within the ranges the caller guarantees.
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); 2]; 6];
            let (a0, a1, a2, a3, a4, a5) = (a[0], a[1], a[2], a[3], a[4], a[5]);
            for p in 0..kc {
                let b0 = _mm256_loadu_ps(b.add(p * 16));
                let b1 = _mm256_loadu_ps(b.add(p * 16 + 8));
                macro_rules! row {
                    ($i:expr, $ap:expr) => {
                        let av = _mm256_broadcast_ss(&*$ap.add(p));
                        acc[$i][0] = _mm256_fmadd_ps(av, b0, acc[$i][0]);
                        acc[$i][1] = _mm256_fmadd_ps(av, b1, acc[$i][1]);
                    };
                }
                row!(0, a0);
                row!(1, a1);
                row!(2, a2);
                row!(3, a3);
                row!(4, a4);
                row!(5, a5);
            }
            for (i, r) in acc.iter().enumerate() {
                let d = c.add(i * ldc);
                let (mut v0, mut v1) = (r[0], r[1]);
                if accumulate {
                    v0 = _mm256_add_ps(v0, _mm256_loadu_ps(d));
                    v1 = _mm256_add_ps(v1, _mm256_loadu_ps(d.add(8)));
                }
                _mm256_storeu_ps(d, v0);
                _mm256_storeu_ps(d.add(8), v1);
            }
        }
    }

    /// AVX-512F 8×16 (a short last panel): 8 accumulators.
    ///
    /// # Safety
    /// The CPU has AVX-512F; `a[0..8]` readable for `kc`, `b` for `kc × 16`, `c` an 8×16
    /// tile of stride `ldc`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn kernel_8x16(
        kc: usize,
        a: &[*const f32; MR_MAX],
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        // SAFETY: pointer arithmetic stays within the ranges the caller guarantees.
        unsafe {
            let mut acc = [_mm512_setzero_ps(); 8];
            for p in 0..kc {
                let b0 = _mm512_loadu_ps(b.add(p * 16));
                for i in 0..8 {
                    acc[i] = _mm512_fmadd_ps(_mm512_set1_ps(*a[i].add(p)), b0, acc[i]);
                }
            }
            for (i, &v) in acc.iter().enumerate() {
                let d = c.add(i * ldc);
                let v = if accumulate {
                    _mm512_add_ps(v, _mm512_loadu_ps(d))
                } else {
                    v
                };
                _mm512_storeu_ps(d, v);
            }
        }
    }

    /// AVX-512F 8×32: 16 accumulators, 2 B vectors, 1 broadcast.
    ///
    /// # Safety
    /// The CPU has AVX-512F; `a[0..8]` readable for `kc`, `b` for `kc × 32`, `c` an 8×32
    /// tile of stride `ldc`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn kernel_8x32(
        kc: usize,
        a: &[*const f32; MR_MAX],
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        // SAFETY: pointer arithmetic stays within the ranges the caller guarantees.
        unsafe {
            let mut acc = [[_mm512_setzero_ps(); 2]; 8];
            for p in 0..kc {
                let b0 = _mm512_loadu_ps(b.add(p * 32));
                let b1 = _mm512_loadu_ps(b.add(p * 32 + 16));
                for i in 0..8 {
                    let av = _mm512_set1_ps(*a[i].add(p));
                    acc[i][0] = _mm512_fmadd_ps(av, b0, acc[i][0]);
                    acc[i][1] = _mm512_fmadd_ps(av, b1, acc[i][1]);
                }
            }
            for (i, r) in acc.iter().enumerate() {
                let d = c.add(i * ldc);
                let (mut v0, mut v1) = (r[0], r[1]);
                if accumulate {
                    v0 = _mm512_add_ps(v0, _mm512_loadu_ps(d));
                    v1 = _mm512_add_ps(v1, _mm512_loadu_ps(d.add(16)));
                }
                _mm512_storeu_ps(d, v0);
                _mm512_storeu_ps(d.add(16), v1);
            }
        }
    }
}
