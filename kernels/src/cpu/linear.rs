//! Linear layers: `y[r, o] = act(Σᵢ x[r, i] · w[o, i] + b[o])`, weights `[out, in]`.
//!
//! The fast path is a register-blocked AVX2+FMA *dot-product* kernel: both `x` rows and `w`
//! rows are contiguous in `i`, so a 3-row × 4-output tile keeps 12 accumulators of 8 lanes
//! over `i` and reduces them once at the end. It reads the weights exactly as PyTorch stores
//! them — no packing, hence no scratch and no allocation (the `gemm` crate allocates 1–4
//! buffers per call, measured with a counting allocator, and is slower at 10 rows).
//! Depth is blocked by `KC` and outputs by `NB` so one weight panel stays in L2 while
//! the rows stream past it; large calls split the outputs (or rows) over the kernel helper thread
//! (`parallel::join`: the caller takes one half, the helper the other).

use super::{Activation, parallel, vmath};

/// Multiply-adds below which a call stays on one thread (the pool's hand-off costs a few µs).
const PAR_MIN_MACS: usize = 1 << 18;

/// The reference: one dot product per output, scalar. Panic-free on short slices.
pub fn reference_linear(
    rows: usize,
    inp: usize,
    out: usize,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
) {
    for r in 0..rows {
        let xr = x.get(r * inp..(r + 1) * inp).unwrap_or(&[]);
        for o in 0..out {
            let wr = w.get(o * inp..(o + 1) * inp).unwrap_or(&[]);
            let dot: f32 = xr.iter().zip(wr).map(|(a, b)| a * b).sum();
            let bias = b.and_then(|b| b.get(o)).copied().unwrap_or(0.0);
            if let Some(slot) = y.get_mut(r * out + o) {
                *slot = act.apply(dot + bias);
            }
        }
    }
}

/// y = act(x Wᵀ + b): `x [rows, inp]`, `w [out, inp]`, `b [out]`, `y [rows, out]`.
pub fn linear(
    rows: usize,
    inp: usize,
    out: usize,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
) {
    let fits = |len: usize, a: usize, b: usize| a.checked_mul(b).is_some_and(|n| len >= n);
    let shapes_ok = fits(x.len(), rows, inp)
        && fits(w.len(), out, inp)
        && fits(y.len(), rows, out)
        && b.is_none_or(|b| b.len() >= out);
    #[cfg(target_arch = "x86_64")]
    if shapes_ok && inp > 0 && vmath::avx2_fma() {
        let bias = b.map(|b| &b[..out]);
        let macs = rows * inp * out;
        let job = Job {
            rows,
            inp,
            out,
            x: x.as_ptr(),
            w: w.as_ptr(),
            b: bias,
            act,
            y: y.as_mut_ptr(),
        };
        let split = |tid: usize, n: usize| job.run_part(tid, n);
        if macs >= PAR_MIN_MACS && vmath::split_work() {
            parallel::join(|| split(0, 2), || split(1, 2));
        } else {
            split(0, 1);
        }
        return;
    }
    reference_linear(rows, inp, out, x, w, b, act, y);
}

/// Depth block: a 3-row `x` block (6 KiB) stays in L1 across a whole weight panel.
const KC: usize = 512;
/// Outputs per weight panel: `NB × KC` f32 = 256 KiB, half an L2.
const NB: usize = 128;
/// Tile: rows × outputs per micro-kernel call.
const MR: usize = 3;
const NR: usize = 4;

/// One call's operands, shared by the threads of the pool.
struct Job<'a> {
    rows: usize,
    inp: usize,
    out: usize,
    x: *const f32,
    w: *const f32,
    b: Option<&'a [f32]>,
    act: Activation,
    y: *mut f32,
}

// SAFETY: the pointers come from slices the caller keeps borrowed for the whole call; the
// threads only read `x`/`w` and write disjoint parts of `y` (see `run_part`).
unsafe impl Sync for Job<'_> {}

impl Job<'_> {
    /// Part `tid` of `n`: a contiguous range of outputs (multiples of `NR`), or of rows
    /// when there are too few outputs to go round.
    fn run_part(&self, tid: usize, n: usize) {
        let (r, o) = if self.out >= 4 * NR * n || self.rows < MR * n {
            ((0, self.rows), share(self.out, NR, tid, n))
        } else {
            (share(self.rows, MR, tid, n), (0, self.out))
        };
        if r.0 < r.1 && o.0 < o.1 {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: AVX2+FMA was checked by `linear`; the ranges are in bounds and every
            // part writes a disjoint rectangle of `y`.
            unsafe {
                self.block(r, o)
            };
        }
    }

    /// Computes `y[r0..r1, o0..o1]`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block(&self, (r0, r1): (usize, usize), (o0, o1): (usize, usize)) {
        let (inp, out) = (self.inp, self.out);
        let mut k0 = 0;
        while k0 < inp {
            let kc = KC.min(inp - k0);
            let first = k0 == 0;
            let mut ob = o0;
            while ob < o1 {
                let obe = (ob + NB).min(o1);
                let mut r = r0;
                while r < r1 {
                    let mr = MR.min(r1 - r);
                    let mut o = ob;
                    while o < obe {
                        let nr = NR.min(obe - o);
                        // SAFETY: rows r..r+mr and outputs o..o+nr lie inside x, w (checked
                        // lengths), and depth k0..k0+kc inside each row.
                        let s = unsafe {
                            dot_tile(
                                mr,
                                nr,
                                kc,
                                self.x.add(r * inp + k0),
                                inp,
                                self.w.add(o * inp + k0),
                                inp,
                            )
                        };
                        for (i, si) in s.iter().enumerate().take(mr) {
                            for (j, &sij) in si.iter().enumerate().take(nr) {
                                // SAFETY: (r + i, o + j) is inside this part's rectangle.
                                let slot = unsafe { &mut *self.y.add((r + i) * out + o + j) };
                                *slot = if first {
                                    sij + self.b.map_or(0.0, |b| b[o + j])
                                } else {
                                    *slot + sij
                                };
                            }
                        }
                        o += nr;
                    }
                    r += mr;
                }
                ob = obe;
            }
            k0 += kc;
        }
        if self.act == Activation::None {
            return;
        }
        for r in r0..r1 {
            // SAFETY: row r, outputs o0..o1 of this part's rectangle.
            let row = unsafe { std::slice::from_raw_parts_mut(self.y.add(r * out + o0), o1 - o0) };
            match self.act {
                // SAFETY: AVX2+FMA checked by `linear`.
                Activation::Gelu => unsafe { vmath::gelu_slice(row) },
                _ => row.iter_mut().for_each(|v| *v = self.act.apply(*v)),
            }
        }
    }
}

/// Part `tid` of `n` of `0..len`, in multiples of `unit` (the last part takes the rest).
fn share(len: usize, unit: usize, tid: usize, n: usize) -> (usize, usize) {
    let units = len.div_ceil(unit);
    let per = units.div_ceil(n.max(1));
    (
        (tid * per * unit).min(len),
        ((tid + 1) * per * unit).min(len),
    )
}

/// Dot products of `mr ≤ 3` rows of `x` (row stride `ldx`) with `nr ≤ 4` rows of `w` (row
/// stride `ldw`) over `k` elements: `s[i][j] = Σ x[i, :k] · w[j, :k]`. Also the score tile of
/// the attention kernel (`x` = queries, `w` = keys).
///
/// # Safety
/// AVX2+FMA; `x`/`w` readable for those rows and `k` elements each.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn dot_tile(
    mr: usize,
    nr: usize,
    k: usize,
    x: *const f32,
    ldx: usize,
    w: *const f32,
    ldw: usize,
) -> [[f32; 4]; 3] {
    // SAFETY (all arms): forwarded from the caller.
    unsafe {
        match (mr, nr) {
            (3, 4) => tile::<3, 4>(k, x, ldx, w, ldw),
            (3, 3) => tile::<3, 3>(k, x, ldx, w, ldw),
            (3, 2) => tile::<3, 2>(k, x, ldx, w, ldw),
            (3, _) => tile::<3, 1>(k, x, ldx, w, ldw),
            (2, 4) => tile::<2, 4>(k, x, ldx, w, ldw),
            (2, 3) => tile::<2, 3>(k, x, ldx, w, ldw),
            (2, 2) => tile::<2, 2>(k, x, ldx, w, ldw),
            (2, _) => tile::<2, 1>(k, x, ldx, w, ldw),
            (_, 4) => tile::<1, 4>(k, x, ldx, w, ldw),
            (_, 3) => tile::<1, 3>(k, x, ldx, w, ldw),
            (_, 2) => tile::<1, 2>(k, x, ldx, w, ldw),
            _ => tile::<1, 1>(k, x, ldx, w, ldw),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::needless_range_loop)] // i, j index two arrays at once
unsafe fn tile<const M: usize, const N: usize>(
    k: usize,
    x: *const f32,
    ldx: usize,
    w: *const f32,
    ldw: usize,
) -> [[f32; 4]; 3] {
    use std::arch::x86_64::*;
    let mut acc = [[_mm256_setzero_ps(); N]; M];
    let mut c = 0;
    // SAFETY: every load is at c..c+8 ≤ k of a row the caller vouches for.
    unsafe {
        while c + 8 <= k {
            let mut xv = [_mm256_setzero_ps(); M];
            for (i, v) in xv.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(x.add(i * ldx + c));
            }
            for j in 0..N {
                let wv = _mm256_loadu_ps(w.add(j * ldw + c));
                for i in 0..M {
                    acc[i][j] = _mm256_fmadd_ps(xv[i], wv, acc[i][j]);
                }
            }
            c += 8;
        }
        if c < k {
            // Masked lanes are neither read nor faulted on.
            let m = vmath::tail_mask(k - c);
            let mut xv = [_mm256_setzero_ps(); M];
            for (i, v) in xv.iter_mut().enumerate() {
                *v = _mm256_maskload_ps(x.add(i * ldx + c), m);
            }
            for j in 0..N {
                let wv = _mm256_maskload_ps(w.add(j * ldw + c), m);
                for i in 0..M {
                    acc[i][j] = _mm256_fmadd_ps(xv[i], wv, acc[i][j]);
                }
            }
        }
    }
    let mut s = [[0.0f32; 4]; 3];
    for i in 0..M {
        if N == 4 {
            let v = vmath::hsum4(acc[i][0], acc[i][1], acc[i][2], acc[i][3]);
            // SAFETY: s[i] has 4 floats.
            unsafe { _mm_storeu_ps(s[i].as_mut_ptr(), v) };
        } else {
            for j in 0..N {
                s[i][j] = vmath::hsum(acc[i][j]);
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let h = (i as u32 ^ seed)
                    .wrapping_mul(2_654_435_761)
                    .rotate_left(13);
                (h % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    fn check(rows: usize, inp: usize, out: usize, bias: bool, act: Activation) {
        let x = values(rows * inp, 1);
        let w = values(out * inp, 2);
        let b = values(out, 3);
        let b = bias.then_some(&b[..]);
        let mut want = vec![0.0; rows * out];
        let mut got = vec![f32::NAN; rows * out];
        reference_linear(rows, inp, out, &x, &w, b, act, &mut want);
        linear(rows, inp, out, &x, &w, b, act, &mut got);
        let scale = want.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        for (i, (g, e)) in got.iter().zip(&want).enumerate() {
            assert!(
                (g - e).abs() <= 1e-4 * scale,
                "{rows}x{inp}x{out} [{i}]: {g} vs {e}"
            );
        }
    }

    #[test]
    fn model_shapes_match_reference() {
        for (r, i, o) in [
            (10, 256, 256),
            (10, 14, 256),
            (1, 256, 1024),
            (81, 256, 1024),
            (85, 1024, 256),
            (10, 256, 14),
            (300, 600, 70),
            (7, 1100, 9),
        ] {
            check(r, i, o, true, Activation::Gelu);
            check(r, i, o, false, Activation::None);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn ragged_shapes_match_reference(rows in 1usize..40, inp in 1usize..70, out in 1usize..40,
                                         bias: bool, act in 0u8..3) {
            let act = [Activation::None, Activation::Relu, Activation::Gelu][act as usize];
            check(rows, inp, out, bias, act);
        }
    }

    #[test]
    fn short_slices_do_not_panic() {
        let mut y = [0.0; 4];
        linear(
            2,
            3,
            2,
            &[1.0; 5],
            &[1.0; 6],
            None,
            Activation::None,
            &mut y,
        );
        linear(
            2,
            3,
            2,
            &[1.0; 6],
            &[1.0; 6],
            Some(&[1.0]),
            Activation::None,
            &mut y,
        );
    }
}
