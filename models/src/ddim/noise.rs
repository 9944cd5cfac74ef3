//! Reproducible Gaussian noise for the initial sample and for eta > 0 steps.
//!
//! This is NOT torch's generator: the same seed gives different numbers than
//! `torch.Generator().manual_seed(seed)`. Parity with diffusers for eta > 0 is tested by
//! passing diffusers' recorded noise in explicitly (its `variance_noise` argument), not by
//! matching RNGs.

/// Where a sampling loop gets its Gaussian noise: [`GaussianNoise`], or any closure that
/// fills a buffer (e.g. replaying recorded noise in tests).
pub trait NoiseSource {
    /// Fills `out` with independent N(0, 1) values.
    fn fill(&mut self, out: &mut [f32]);
}

impl<F: FnMut(&mut [f32])> NoiseSource for F {
    fn fill(&mut self, out: &mut [f32]) {
        self(out)
    }
}

/// SplitMix64 bits turned into N(0, 1) by Box–Muller: small, seedable, and fast enough for a
/// 140-value action chunk. The bits are the same everywhere; `ln` and `sin_cos` come from
/// the platform's libm, so another OS may differ in the last bit of a value.
#[derive(Debug, Clone)]
pub struct GaussianNoise {
    state: u64,
    /// Box–Muller makes values in pairs; the second waits here.
    spare: Option<f64>,
}

impl GaussianNoise {
    /// A stream seeded with `seed`; the same seed gives the same values.
    pub fn new(seed: u64) -> Self {
        Self {
            state: seed,
            spare: None,
        }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1]: never 0, so `ln` is finite.
    fn next_open01(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// One N(0, 1) value.
    pub fn next_gaussian(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        let r = (-2.0 * self.next_open01().ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * self.next_open01()).sin_cos();
        self.spare = Some(r * s);
        r * c
    }
}

impl NoiseSource for GaussianNoise {
    fn fill(&mut self, out: &mut [f32]) {
        out.iter_mut()
            .for_each(|x| *x = self.next_gaussian() as f32);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_numbers() {
        let (mut a, mut b) = (GaussianNoise::new(7), GaussianNoise::new(7));
        let (mut x, mut y) = ([0.0_f32; 33], [0.0_f32; 33]);
        a.fill(&mut x);
        b.fill(&mut y);
        assert_eq!(x, y);
        GaussianNoise::new(8).fill(&mut y);
        assert_ne!(x, y);
    }

    #[test]
    fn roughly_standard_normal() {
        let mut g = GaussianNoise::new(42);
        let n = 200_000;
        let v: Vec<f64> = (0..n).map(|_| g.next_gaussian()).collect();
        let mean = v.iter().sum::<f64>() / n as f64;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
        assert!(v.iter().all(|x| x.is_finite()));
    }
}
