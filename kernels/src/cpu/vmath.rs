//! AVX2+FMA vector math shared by the fast linear, norm and attention kernels: `exp`, exact
//! GELU (erf), horizontal sums and tail masks. Every function here is `unsafe` only because
//! it needs the `avx2`/`fma` target features: callers check [`avx2_fma`] once.

/// Whether the AVX2+FMA kernels may run ([`super::isa::caps`]: CPUID capped by
/// `MIDMOE_ISA`; `portable` turns them off, to compare against the reference kernels).
pub fn avx2_fma() -> bool {
    super::isa::caps().avx2_fma
}

/// Whether the linear and attention kernels may split work with the helper thread
/// (`MIDMOE_THREADS=1` keeps them on the calling thread, as it does the convolutions: for
/// 1-thread comparisons).
pub fn split_work() -> bool {
    use std::sync::OnceLock;
    static SPLIT: OnceLock<bool> = OnceLock::new();
    *SPLIT.get_or_init(|| !std::env::var("MIDMOE_THREADS").is_ok_and(|v| v.trim() == "1"))
}

#[cfg(target_arch = "x86_64")]
pub use x86::*;

// The only safety condition of these `target_feature` functions is the CPU support that
// `avx2_fma` checks, stated once here rather than on each.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::missing_safety_doc)]
mod x86 {
    use std::arch::x86_64::*;

    /// `MASK_TABLE[8 - n..16 - n]` has `n` leading all-ones lanes: the mask for a tail of `n`.
    static MASK_TABLE: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];

    /// A load/store mask whose first `n` (0..=8) lanes are set.
    #[inline(always)]
    pub fn tail_mask(n: usize) -> __m256i {
        let n = n.min(8);
        // SAFETY: 8 - n ∈ 0..=8, so the 8 lanes read lie inside the 16-element table.
        unsafe { _mm256_loadu_si256(MASK_TABLE.as_ptr().add(8 - n).cast()) }
    }

    /// Sum of the 8 lanes.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    /// The four lane sums of `a, b, c, d` as one 4-vector (the 4-output epilogue of a
    /// dot-product tile).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn hsum4(a: __m256, b: __m256, c: __m256, d: __m256) -> __m128 {
        let ab = _mm256_hadd_ps(a, b);
        let cd = _mm256_hadd_ps(c, d);
        let abcd = _mm256_hadd_ps(ab, cd);
        _mm_add_ps(_mm256_castps256_ps128(abcd), _mm256_extractf128_ps(abcd, 1))
    }

    /// Maximum of the 8 lanes.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn hmax(v: __m256) -> f32 {
        let s = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_max_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    /// eˣ, Cephes' `expf` (range reduction by ln 2 in two parts, degree-5 polynomial):
    /// relative error ≈ 2e-7 on [-87, 88]; below -87 it returns ≈ 1e-38 instead of 0, which
    /// no softmax or GELU here can tell apart.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn exp(x: __m256) -> __m256 {
        let x = _mm256_min_ps(
            _mm256_max_ps(x, _mm256_set1_ps(-87.0)),
            _mm256_set1_ps(88.0),
        );
        let fx = _mm256_round_ps(
            _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E)),
            _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC,
        );
        let r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(0.693_359_4), x);
        let r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(-2.121_944_4e-4), r);
        let mut p = _mm256_set1_ps(1.987_569_1e-4);
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.398_199_9e-3));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(8.333_452e-3));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(4.166_579_6e-2));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.666_666_5e-1));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(0.5));
        let y = _mm256_fmadd_ps(
            p,
            _mm256_mul_ps(r, r),
            _mm256_add_ps(r, _mm256_set1_ps(1.0)),
        );
        // 2^fx by building the exponent field (fx ∈ [-126, 128] after the clamp... 128 only
        // at x = 88, where 2^127 · y overflows like expf does).
        let e = _mm256_slli_epi32(
            _mm256_add_epi32(_mm256_cvtps_epi32(fx), _mm256_set1_epi32(127)),
            23,
        );
        _mm256_mul_ps(y, _mm256_castsi256_ps(e))
    }

    /// Exact GELU x·Φ(x) with the same erfc fit as the scalar kernel
    /// ([`crate::cpu::elementwise::erf`]), evaluated in f32: |error| < 5e-7·max(1, |x|).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn gelu(x: __m256) -> __m256 {
        let sign = _mm256_set1_ps(-0.0);
        let z = _mm256_mul_ps(
            _mm256_andnot_ps(sign, x),
            _mm256_set1_ps(std::f32::consts::FRAC_1_SQRT_2),
        );
        let one = _mm256_set1_ps(1.0);
        let t = _mm256_div_ps(one, _mm256_fmadd_ps(_mm256_set1_ps(0.5), z, one));
        let mut p = _mm256_set1_ps(0.170_872_77);
        // The scalar kernel's coefficients, as written there.
        #[allow(clippy::excessive_precision)]
        let coefs: [f32; 9] = [
            -0.822_152_23,
            1.488_515_87,
            -1.135_203_98,
            0.278_868_07,
            -0.186_288_06,
            0.096_784_18,
            0.374_091_96,
            1.000_023_68,
            -1.265_512_23,
        ];
        for c in coefs {
            p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(c));
        }
        let arg = _mm256_fnmadd_ps(z, z, p);
        let erfc = _mm256_mul_ps(t, exp(arg));
        // erf(|x|/√2) = 1 − erfc; 1 + erf(x/√2) = 2 − erfc for x ≥ 0, erfc for x < 0.
        let pos = _mm256_sub_ps(_mm256_set1_ps(2.0), erfc);
        let is_neg = _mm256_cmp_ps(x, _mm256_setzero_ps(), _CMP_LT_OQ);
        let one_plus_erf = _mm256_blendv_ps(pos, erfc, is_neg);
        _mm256_mul_ps(_mm256_mul_ps(_mm256_set1_ps(0.5), x), one_plus_erf)
    }

    /// Applies GELU to `v` in place.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn gelu_slice(v: &mut [f32]) {
        let mut chunks = v.chunks_exact_mut(8);
        for c in &mut chunks {
            // SAFETY: `c` has exactly 8 elements.
            unsafe { _mm256_storeu_ps(c.as_mut_ptr(), gelu(_mm256_loadu_ps(c.as_ptr()))) };
        }
        let rest = chunks.into_remainder();
        let m = tail_mask(rest.len());
        // SAFETY: the mask covers only the `rest.len()` elements that exist.
        unsafe {
            let g = gelu(_mm256_maskload_ps(rest.as_ptr(), m));
            _mm256_maskstore_ps(rest.as_mut_ptr(), m, g);
        }
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use crate::cpu::elementwise;
    use std::arch::x86_64::*;

    fn lanes(f: impl Fn(__m256) -> __m256, xs: [f32; 8]) -> [f32; 8] {
        let mut out = [0.0; 8];
        // SAFETY: only called when avx2_fma() holds; out and xs have 8 lanes.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), f(_mm256_loadu_ps(xs.as_ptr()))) };
        out
    }

    #[test]
    fn exp_and_gelu_match_scalar() {
        if !avx2_fma() {
            return;
        }
        let mut x = -30.0f32;
        while x < 30.0 {
            let xs = std::array::from_fn(|i| x + i as f32 * 0.001);
            // SAFETY: AVX2+FMA checked above.
            let e = lanes(|v| unsafe { exp(v) }, xs);
            let g = lanes(|v| unsafe { gelu(v) }, xs);
            for i in 0..8 {
                let want = xs[i].exp();
                assert!((e[i] - want).abs() <= 3e-7 * want, "exp({})", xs[i]);
                let want = elementwise::gelu(xs[i]);
                assert!(
                    (g[i] - want).abs() <= 5e-7 * xs[i].abs().max(1.0),
                    "gelu({}) = {} want {want}",
                    xs[i],
                    g[i]
                );
            }
            x += 0.0371;
        }
        let tiny = lanes(|v| unsafe { exp(v) }, [-100.0; 8]);
        assert!(tiny.iter().all(|&v| (0.0..1e-37).contains(&v)));
    }
}
