//! Optional recording of a run, for measurements made after it (`midmoe eval`'s closed-loop
//! Sensitivity Score, the first chunk the PyTorch peer is compared on): per control tick the
//! measured joint positions, per expert every output it published (the raw head, the
//! frame's capture time, the publish time), and every chunk the policy published.
//!
//! Everything is preallocated when the run starts: a `record` call copies into buffers
//! reserved for the whole run and never allocates, so a recorded run keeps the control
//! loop allocation-free. Samples past the reserved capacity are counted as dropped, never
//! grown into. Off (the default: `None` hooks), nothing is recorded and nothing is paid.

/// The measured joint positions of every control tick.
#[derive(Debug, Clone)]
pub struct TickRecorder {
    dim: usize,
    capacity: usize,
    time_ns: Vec<u64>,
    complete: Vec<bool>,
    qpos: Vec<f32>,
    dropped: u64,
}

impl TickRecorder {
    /// Room for `capacity` ticks of `dim` joint values each.
    pub fn new(dim: usize, capacity: usize) -> Self {
        Self {
            dim,
            capacity,
            time_ns: Vec::with_capacity(capacity),
            complete: Vec::with_capacity(capacity),
            qpos: Vec::with_capacity(capacity * dim),
            dropped: 0,
        }
    }

    /// Records one tick: its time, whether every arm's read was complete and fresh, and the
    /// joint values (the first `dim`; missing ones recorded as NaN, so a short state can
    /// never pass for a position). Never allocates.
    pub fn record(&mut self, time_ns: u64, complete: bool, qpos: &[f32]) {
        if self.time_ns.len() >= self.capacity {
            self.dropped += 1;
            return;
        }
        self.time_ns.push(time_ns);
        self.complete.push(complete && qpos.len() >= self.dim);
        for j in 0..self.dim {
            self.qpos.push(qpos.get(j).copied().unwrap_or(f32::NAN));
        }
    }

    /// Ticks recorded.
    pub fn len(&self) -> usize {
        self.time_ns.len()
    }

    /// Whether no tick was recorded.
    pub fn is_empty(&self) -> bool {
        self.time_ns.is_empty()
    }

    /// Joint values per tick.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Tick `k`'s time on the run's clock, ns.
    pub fn time_ns(&self, k: usize) -> Option<u64> {
        self.time_ns.get(k).copied()
    }

    /// Whether tick `k` read every arm completely (its positions are measurements).
    pub fn complete(&self, k: usize) -> bool {
        self.complete.get(k).copied().unwrap_or(false)
    }

    /// Tick `k`'s joint values (`dim` of them); empty past the end.
    pub fn qpos(&self, k: usize) -> &[f32] {
        self.qpos
            .get(k * self.dim..(k + 1) * self.dim)
            .unwrap_or(&[])
    }

    /// Ticks that found the recorder full.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// The first tick at or after `time_ns` (ticks are recorded in time order).
    pub fn first_at_or_after(&self, time_ns: u64) -> Option<usize> {
        let k = self.time_ns.partition_point(|&t| t < time_ns);
        (k < self.time_ns.len()).then_some(k)
    }
}

/// Every output one expert published.
#[derive(Debug, Clone)]
pub struct ExpertRecorder {
    head_len: usize,
    capacity: usize,
    obs_time_ns: Vec<u64>,
    published_ns: Vec<u64>,
    heads: Vec<f32>,
    dropped: u64,
}

impl ExpertRecorder {
    /// Room for `capacity` outputs of a `head_len`-value head.
    pub fn new(head_len: usize, capacity: usize) -> Self {
        Self {
            head_len,
            capacity,
            obs_time_ns: Vec::with_capacity(capacity),
            published_ns: Vec::with_capacity(capacity),
            heads: Vec::with_capacity(capacity * head_len),
            dropped: 0,
        }
    }

    /// Records one output: the capture time of its frame, when it was published, and the
    /// raw head as published (with the robustness probe's noise, if any). Never allocates.
    pub fn record(&mut self, obs_time_ns: u64, published_ns: u64, head: &[f32]) {
        if self.obs_time_ns.len() >= self.capacity || head.len() != self.head_len {
            self.dropped += 1;
            return;
        }
        self.obs_time_ns.push(obs_time_ns);
        self.published_ns.push(published_ns);
        self.heads.extend_from_slice(head);
    }

    /// Outputs recorded.
    pub fn len(&self) -> usize {
        self.obs_time_ns.len()
    }

    /// Whether no output was recorded.
    pub fn is_empty(&self) -> bool {
        self.obs_time_ns.is_empty()
    }

    /// Values per head output.
    pub fn head_len(&self) -> usize {
        self.head_len
    }

    /// Output `i`'s raw head; empty past the end.
    pub fn head(&self, i: usize) -> &[f32] {
        self.heads
            .get(i * self.head_len..(i + 1) * self.head_len)
            .unwrap_or(&[])
    }

    /// Capture time of the frame output `i` was computed from.
    pub fn obs_time_ns(&self, i: usize) -> Option<u64> {
        self.obs_time_ns.get(i).copied()
    }

    /// When output `i` was published to the policy.
    pub fn published_ns(&self, i: usize) -> Option<u64> {
        self.published_ns.get(i).copied()
    }

    /// Outputs that found the recorder full (or had the wrong length).
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// The latest output published at or before `time_ns` (outputs are recorded in
    /// publish order): what the policy could have seen then.
    pub fn latest_at(&self, time_ns: u64) -> Option<usize> {
        self.published_ns
            .partition_point(|&t| t <= time_ns)
            .checked_sub(1)
    }
}

/// Every chunk the policy published: its actions (de-normalised, row-major `[chunk,
/// dim]`), its observation time, and which experts' embeddings it was computed with
/// masked (too old or missing).
#[derive(Debug, Clone)]
pub struct ChunkRecorder {
    /// The actions, as one output stream.
    pub actions: ExpertRecorder,
    experts: usize,
    masked: Vec<bool>,
}

impl ChunkRecorder {
    /// Room for `capacity` chunks of `len` values with `experts` experts.
    pub fn new(len: usize, experts: usize, capacity: usize) -> Self {
        Self {
            actions: ExpertRecorder::new(len, capacity),
            experts,
            masked: Vec::with_capacity(capacity * experts),
        }
    }

    /// Records one chunk. Never allocates.
    pub fn record(
        &mut self,
        obs_time_ns: u64,
        published_ns: u64,
        actions: &[f32],
        masked: &[bool],
    ) {
        let before = self.actions.len();
        self.actions.record(obs_time_ns, published_ns, actions);
        if self.actions.len() > before {
            for j in 0..self.experts {
                self.masked.push(masked.get(j).copied().unwrap_or(true));
            }
        }
    }

    /// Chunk `i`'s masked experts; empty past the end.
    pub fn masked(&self, i: usize) -> &[bool] {
        self.masked
            .get(i * self.experts..(i + 1) * self.experts)
            .unwrap_or(&[])
    }
}

/// What a recorded run hands back: the ticks, every expert's outputs in the model's
/// expert order, and every chunk.
#[derive(Debug, Clone)]
pub struct Recording {
    /// The control period, ns.
    pub period_ns: u64,
    /// Every control tick's measured joints.
    pub ticks: TickRecorder,
    /// Every expert's published outputs.
    pub experts: Vec<ExpertRecorder>,
    /// Every chunk the policy published.
    pub chunks: Option<ChunkRecorder>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_kept_in_order_and_bounded() {
        let mut r = TickRecorder::new(3, 2);
        r.record(10, true, &[1.0, 2.0, 3.0, 4.0]);
        r.record(20, true, &[5.0]);
        r.record(30, true, &[0.0; 3]);
        assert_eq!(r.len(), 2);
        assert_eq!(r.dropped(), 1);
        assert_eq!(r.qpos(0), &[1.0, 2.0, 3.0]);
        assert!(r.complete(0));
        // A short state is recorded as incomplete, its missing values NaN.
        assert!(!r.complete(1));
        assert_eq!(r.qpos(1)[0], 5.0);
        assert!(r.qpos(1)[1].is_nan());
        assert!(r.qpos(2).is_empty());
        assert_eq!(r.first_at_or_after(0), Some(0));
        assert_eq!(r.first_at_or_after(11), Some(1));
        assert_eq!(r.first_at_or_after(20), Some(1));
        assert_eq!(r.first_at_or_after(21), None);
    }

    #[test]
    fn expert_outputs_are_found_by_publish_time() {
        let mut r = ExpertRecorder::new(2, 4);
        r.record(5, 10, &[0.1, 0.2]);
        r.record(15, 20, &[0.3, 0.4]);
        r.record(25, 30, &[1.0]); // wrong length: dropped, not recorded
        assert_eq!(r.len(), 2);
        assert_eq!(r.dropped(), 1);
        assert_eq!(r.latest_at(9), None);
        assert_eq!(r.latest_at(10), Some(0));
        assert_eq!(r.latest_at(19), Some(0));
        assert_eq!(r.latest_at(1000), Some(1));
        assert_eq!(r.head(1), &[0.3, 0.4]);
        assert_eq!(r.obs_time_ns(1), Some(15));
        assert_eq!(r.published_ns(0), Some(10));
    }
}
