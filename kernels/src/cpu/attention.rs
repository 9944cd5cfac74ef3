//! Multi-head scaled dot-product attention on projected Q, K, V:
//! `q [lq, d]`, `k, v [lk, d]`, `heads` heads of `d / heads`; output `[lq, d]` (before the
//! output projection). No masks.
//!
//! The fast path is flash-attention style: for a block of `QB` queries of one head it
//! walks the keys in blocks of `KB`, keeps a running max and sum per query (online
//! softmax) and accumulates `P·V` straight into the output rows — no `[lq × lk]` score
//! matrix, so it needs no scratch at all. Blocks of (head, queries) are split in two
//! (`parallel::join`).

use super::norm::reference_softmax_rows;
use super::{parallel, vmath};

/// Scratch elements [`attention`] needs: none (the reference needs `lq·lk`; see
/// [`reference_scratch_len`]).
pub const fn scratch_len(_lq: usize, _lk: usize) -> usize {
    0
}

/// Scratch elements [`reference_attention`] needs.
pub const fn reference_scratch_len(lq: usize, lk: usize) -> usize {
    lq * lk
}

/// Queries per block (one per row of the score tile).
const QB: usize = 3;
/// Keys per block (the score tile lives on the stack: `QB × KB` f32).
const KB: usize = 128;
/// Multiply-adds below which a call stays on one thread.
const PAR_MIN_MACS: usize = 1 << 17;

/// The reference: scores, softmax, weighted sum, per head. Needs
/// [`reference_scratch_len`] scratch; does nothing with less.
pub fn reference_attention(
    lq: usize,
    lk: usize,
    d: usize,
    heads: usize,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    y: &mut [f32],
    scratch: &mut [f32],
) {
    let dh = d / heads.max(1);
    let scale = 1.0 / (dh as f32).sqrt();
    let Some(scores) = scratch.get_mut(..lq * lk) else {
        return;
    };
    for h in 0..heads {
        for i in 0..lq {
            for j in 0..lk {
                let mut dot = 0.0;
                for c in 0..dh {
                    dot += q.get(i * d + h * dh + c).copied().unwrap_or(0.0)
                        * k.get(j * d + h * dh + c).copied().unwrap_or(0.0);
                }
                scores[i * lk + j] = dot * scale;
            }
        }
        reference_softmax_rows(lq, lk, scores);
        for i in 0..lq {
            for c in 0..dh {
                let mut acc = 0.0;
                for j in 0..lk {
                    acc += scores[i * lk + j] * v.get(j * d + h * dh + c).copied().unwrap_or(0.0);
                }
                if let Some(slot) = y.get_mut(i * d + h * dh + c) {
                    *slot = acc;
                }
            }
        }
    }
}

/// softmax(Q_h K_hᵀ / √dh) V_h for every head, into `y [lq, d]`. `scratch` is unused
/// (kept for the signature the executor calls with): both paths need none.
pub fn attention(
    lq: usize,
    lk: usize,
    d: usize,
    heads: usize,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    y: &mut [f32],
    scratch: &mut [f32],
) {
    let ok = heads > 0
        && d.is_multiple_of(heads)
        && lk > 0
        && lq
            .checked_mul(d)
            .is_some_and(|n| q.len() >= n && y.len() >= n)
        && lk
            .checked_mul(d)
            .is_some_and(|n| k.len() >= n && v.len() >= n);
    #[cfg(target_arch = "x86_64")]
    if ok && vmath::avx2_fma() {
        let job = Job {
            lq,
            lk,
            d,
            dh: d / heads,
            heads,
            q: q.as_ptr(),
            k: k.as_ptr(),
            v: v.as_ptr(),
            y: y.as_mut_ptr(),
        };
        let part = |tid: usize, n: usize| job.run_part(tid, n);
        if 2 * lq * lk * d >= PAR_MIN_MACS && vmath::split_work() {
            parallel::join(|| part(0, 2), || part(1, 2));
        } else {
            part(0, 1);
        }
        return;
    }
    let _ = (ok, scratch);
    portable_attention(lq, lk, d, heads, q, k, v, y);
}

/// The scratch-free scalar fallback (no AVX2): per query, one pass for the max score and
/// one that accumulates `exp(s − max) · v` into the output row.
fn portable_attention(
    lq: usize,
    lk: usize,
    d: usize,
    heads: usize,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    y: &mut [f32],
) {
    let dh = d / heads.max(1);
    let scale = 1.0 / (dh as f32).sqrt();
    fn row(t: &[f32], r: usize, h: usize, d: usize, dh: usize) -> &[f32] {
        t.get(r * d + h * dh..r * d + (h + 1) * dh).unwrap_or(&[])
    }
    for h in 0..heads {
        for i in 0..lq {
            let qi = row(q, i, h, d, dh);
            let dot = |j: usize| {
                qi.iter()
                    .zip(row(k, j, h, d, dh))
                    .map(|(a, b)| a * b)
                    .sum::<f32>()
                    * scale
            };
            let m = (0..lk).map(dot).fold(f32::NEG_INFINITY, f32::max);
            let Some(yi) = y.get_mut(i * d + h * dh..i * d + (h + 1) * dh) else {
                continue;
            };
            yi.fill(0.0);
            let mut l = 0.0;
            for j in 0..lk {
                let p = (dot(j) - m).exp();
                l += p;
                for (a, b) in yi.iter_mut().zip(row(v, j, h, d, dh)) {
                    *a += p * b;
                }
            }
            yi.iter_mut().for_each(|a| *a /= l);
        }
    }
}

struct Job {
    lq: usize,
    lk: usize,
    d: usize,
    dh: usize,
    heads: usize,
    q: *const f32,
    k: *const f32,
    v: *const f32,
    y: *mut f32,
}

// SAFETY: the pointers come from slices borrowed for the whole call; threads read q, k, v
// and write disjoint (query block, head) rectangles of y.
unsafe impl Sync for Job {}

impl Job {
    fn run_part(&self, tid: usize, n: usize) {
        let qblocks = self.lq.div_ceil(QB);
        let tasks = self.heads * qblocks;
        let per = tasks.div_ceil(n.max(1));
        for t in (tid * per)..((tid + 1) * per).min(tasks) {
            let (h, qb) = (t / qblocks, t % qblocks);
            let i0 = qb * QB;
            #[cfg(target_arch = "x86_64")]
            // SAFETY: AVX2+FMA checked by `attention`; (i0.., h) is this task's own block.
            unsafe {
                self.block(h, i0, QB.min(self.lq - i0))
            };
        }
    }

    /// Queries `i0..i0+nq` of head `h`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::needless_range_loop)] // i, j index several arrays at once
    unsafe fn block(&self, h: usize, i0: usize, nq: usize) {
        use std::arch::x86_64::*;
        use vmath::{exp, hmax, tail_mask};
        let (d, dh) = (self.d, self.dh);
        let scale = 1.0 / (dh as f32).sqrt();
        let col = h * dh;
        let mut m = [f32::NEG_INFINITY; QB];
        let mut l = [0.0f32; QB];
        let mut p = [[0.0f32; KB]; QB];
        // SAFETY (all pointer arithmetic below): rows i0..i0+nq < lq of q/y, key rows
        // j < lk of k/v, columns col..col+dh < d; masked lanes are never touched.
        unsafe {
            for i in 0..nq {
                std::ptr::write_bytes(self.y.add((i0 + i) * d + col), 0, dh);
            }
            let mut j0 = 0;
            while j0 < self.lk {
                let nk = KB.min(self.lk - j0);
                // Scores of the block: 3 queries × 4 keys per dot tile.
                let mut j = 0;
                while j < nk {
                    let nr = 4.min(nk - j);
                    let s = super::linear::dot_tile(
                        nq,
                        nr,
                        dh,
                        self.q.add(i0 * d + col),
                        d,
                        self.k.add((j0 + j) * d + col),
                        d,
                    );
                    for i in 0..nq {
                        for c in 0..nr {
                            p[i][j + c] = s[i][c] * scale;
                        }
                    }
                    j += nr;
                }
                // Online softmax: rescale what was accumulated to the new running max.
                for i in 0..nq {
                    let row = &mut p[i][..nk];
                    let mut mx = _mm256_set1_ps(f32::NEG_INFINITY);
                    for c in row.chunks(8) {
                        let v = _mm256_maskload_ps(c.as_ptr(), tail_mask(c.len()));
                        let keep = _mm256_castsi256_ps(tail_mask(c.len()));
                        mx = _mm256_max_ps(mx, _mm256_blendv_ps(mx, v, keep));
                    }
                    let m_new = m[i].max(hmax(mx));
                    let corr = (m[i] - m_new).exp();
                    let mv = _mm256_set1_ps(m_new);
                    let mut sum = _mm256_setzero_ps();
                    for c in row.chunks_mut(8) {
                        let mask = tail_mask(c.len());
                        let e = exp(_mm256_sub_ps(_mm256_maskload_ps(c.as_ptr(), mask), mv));
                        let e = _mm256_and_ps(e, _mm256_castsi256_ps(mask));
                        sum = _mm256_add_ps(sum, e);
                        _mm256_maskstore_ps(c.as_mut_ptr(), mask, e);
                    }
                    l[i] = l[i] * corr + vmath::hsum(sum);
                    m[i] = m_new;
                    if corr != 1.0 {
                        let yr = self.y.add((i0 + i) * d + col);
                        scale_row(yr, dh, corr);
                    }
                }
                // acc[i] += Σ_j p[i][j] · v_j, 8 columns at a time.
                let mut c = 0;
                while c < dh {
                    let mask = tail_mask(dh - c);
                    let mut acc = [_mm256_setzero_ps(); QB];
                    for (i, a) in acc.iter_mut().enumerate().take(nq) {
                        *a = _mm256_maskload_ps(self.y.add((i0 + i) * d + col + c), mask);
                    }
                    for jj in 0..nk {
                        let vv = _mm256_maskload_ps(self.v.add((j0 + jj) * d + col + c), mask);
                        for (i, a) in acc.iter_mut().enumerate().take(nq) {
                            *a = _mm256_fmadd_ps(_mm256_set1_ps(p[i][jj]), vv, *a);
                        }
                    }
                    for (i, a) in acc.iter().enumerate().take(nq) {
                        _mm256_maskstore_ps(self.y.add((i0 + i) * d + col + c), mask, *a);
                    }
                    c += 8;
                }
                j0 += nk;
            }
            for (i, &li) in l.iter().enumerate().take(nq) {
                scale_row(self.y.add((i0 + i) * d + col), dh, 1.0 / li);
            }
        }
    }
}

/// `row[..n] *= s`.
///
/// # Safety
/// AVX2; `row` writable for `n` elements.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn scale_row(row: *mut f32, n: usize, s: f32) {
    use std::arch::x86_64::*;
    let sv = _mm256_set1_ps(s);
    let mut c = 0;
    while c < n {
        let mask = vmath::tail_mask(n - c);
        // SAFETY: lanes c..min(c+8, n) only.
        unsafe {
            let v = _mm256_maskload_ps(row.add(c), mask);
            _mm256_maskstore_ps(row.add(c), mask, _mm256_mul_ps(v, sv));
        }
        c += 8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn check(lq: usize, lk: usize, d: usize, heads: usize, spread: f32) {
        let make = |n: usize, s: u32| -> Vec<f32> {
            (0..n)
                .map(|i| {
                    let h = (i as u32 ^ s).wrapping_mul(2_654_435_761).rotate_left(11);
                    ((h % 2001) as f32 / 1000.0 - 1.0) * spread
                })
                .collect()
        };
        let (q, k, v) = (make(lq * d, 1), make(lk * d, 2), make(lk * d, 3));
        let mut want = vec![0.0; lq * d];
        let mut scratch = vec![0.0; reference_scratch_len(lq, lk)];
        reference_attention(lq, lk, d, heads, &q, &k, &v, &mut want, &mut scratch);
        let mut got = vec![f32::NAN; lq * d];
        attention(lq, lk, d, heads, &q, &k, &v, &mut got, &mut []);
        let scale = want.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-4 * scale,
                "{lq}x{lk} d{d} h{heads} [{i}]: {g} vs {w}"
            );
        }
    }

    #[test]
    fn model_shapes_match_reference() {
        check(10, 10, 256, 8, 1.0);
        check(10, 85, 256, 8, 1.0);
        check(81, 81, 256, 8, 3.0);
        check(17, 19, 32, 4, 1.0);
        // More keys than one block, peaked scores: exercises the running-max rescale.
        check(5, 300, 64, 1, 4.0);
        check(130, 260, 768, 12, 0.5);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn ragged_shapes_match_reference(lq in 1usize..12, lk in 1usize..300, dh in 1usize..20, heads in 1usize..4) {
            check(lq, lk, dh * heads, heads, 2.0);
        }
    }
}
