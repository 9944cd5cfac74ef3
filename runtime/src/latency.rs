//! Latency statistics with storage fixed at construction: recording never allocates, so it
//! can sit on a hot path.

/// Percentiles of recorded samples, in the unit they were recorded in.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Summary {
    /// Samples recorded (kept or not).
    pub count: u64,
    /// Median of the kept samples (nearest rank).
    pub p50: f64,
    /// 99th percentile of the kept samples.
    pub p99: f64,
    /// 99.9th percentile of the kept samples.
    pub p999: f64,
    /// Largest sample recorded (kept or not).
    pub max: f64,
    /// Mean of all samples recorded.
    pub mean: f64,
}

/// Keeps up to `capacity` samples (the first ones; later ones only update count and max),
/// reservoir-free so the numbers are exact for runs that fit.
#[derive(Debug, Clone)]
pub struct LatencyRecorder {
    samples: Vec<u64>,
    count: u64,
    max: u64,
    sum: u128,
}

impl LatencyRecorder {
    /// A recorder keeping up to `capacity` samples; the only allocation it makes.
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            samples: Vec::with_capacity(capacity),
            count: 0,
            max: 0,
            sum: 0,
        }
    }

    /// Records one sample; never allocates.
    pub fn record(&mut self, value: u64) {
        if self.samples.len() < self.samples.capacity() {
            self.samples.push(value);
        }
        self.count += 1;
        self.max = self.max.max(value);
        self.sum += u128::from(value);
    }

    /// The kept samples, in recording order.
    pub fn samples(&self) -> &[u64] {
        &self.samples
    }

    /// Samples recorded, including those past the capacity.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Percentiles (nearest rank) over the kept samples, scaled by `scale` (e.g. 1e-3 for
    /// ns → µs). Sorts a copy: call it at report time, not on the hot path.
    pub fn summary(&self, scale: f64) -> Summary {
        if self.count == 0 {
            return Summary::default();
        }
        let mut sorted = self.samples.clone();
        sorted.sort_unstable();
        let rank = |q: f64| -> f64 {
            let n = sorted.len();
            let i = ((q * n as f64).ceil() as usize).clamp(1, n) - 1;
            sorted.get(i).copied().unwrap_or(0) as f64 * scale
        };
        Summary {
            count: self.count,
            p50: rank(0.50),
            p99: rank(0.99),
            p999: rank(0.999),
            max: self.max as f64 * scale,
            mean: (self.sum as f64 / self.count as f64) * scale,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_by_nearest_rank() {
        let mut r = LatencyRecorder::with_capacity(1000);
        for v in 1..=1000 {
            r.record(v);
        }
        let s = r.summary(1.0);
        assert_eq!((s.p50, s.p99, s.p999, s.max), (500.0, 990.0, 999.0, 1000.0));
        assert_eq!(s.mean, 500.5);
    }

    #[test]
    fn over_capacity_keeps_count_and_max() {
        let mut r = LatencyRecorder::with_capacity(2);
        for v in [5, 1, 9] {
            r.record(v);
        }
        let s = r.summary(1.0);
        assert_eq!((s.count, s.max, s.p50), (3, 9.0, 1.0));
    }

    #[test]
    fn empty_is_zero() {
        assert_eq!(
            LatencyRecorder::with_capacity(4).summary(1.0),
            Summary::default()
        );
    }
}
