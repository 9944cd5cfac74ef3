//! Chunk execution: the policy emits chunks of `chunk_len` actions, one per `step_ns`,
//! computed from an observation taken at `obs_time_ns`; the control loop asks for the target
//! at its own tick times.
//!
//! **Timing convention.** Step `i` (0-based) of a chunk is the target for
//! `obs_time_ns + (i + 1)·step_ns`: step 0 is the action one step after the observation.
//! A chunk *covers* the control time `now` when `obs_time_ns ≤ now ≤ obs_time_ns +
//! chunk_len·step_ns`. Between two step times the target is linearly interpolated (so the
//! control rate need not equal the chunk step rate); between the observation and step 0's time
//! the target is step 0 (there is no earlier prediction to interpolate from). Steps whose time
//! passed while the chunk was being computed are never played: sampling is by time, not by a
//! cursor, so a chunk that arrives `k` steps late starts at its step `k`.
//!
//! Storage for `max_chunks` chunks is allocated in [`ChunkPlayer::new`]; `push` and `sample`
//! only copy into it. Chunks must arrive in non-decreasing observation time; the oldest kept
//! chunk is dropped to make room.

mod blend;

pub use blend::{Blend, DEFAULT_CROSSFADE_TICKS, DEFAULT_ENSEMBLE_M, ParseBlendError};

/// The shape of the chunks and how to play them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlayerConfig {
    /// Values per step (14 for bimanual ALOHA).
    pub dim: usize,
    /// Steps per chunk.
    pub chunk_len: usize,
    /// Time between a chunk's steps, ns.
    pub step_ns: u64,
    /// How overlapping chunks combine.
    pub blend: Blend,
    /// Chunks kept; at least `chunk_len` for [`Blend::Ensemble`] (a chunk pushed every step
    /// still covers the control time `chunk_len` steps later).
    pub max_chunks: usize,
}

/// Why a config or a chunk was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ChunkError {
    /// `dim`, `chunk_len`, `step_ns` or `max_chunks` is 0.
    #[error("dim, chunk_len, step_ns and max_chunks must all be at least 1")]
    ZeroSize,
    /// [`Blend::Ensemble`] with fewer kept chunks than steps per chunk.
    #[error("ensembling needs max_chunks ≥ chunk_len ({chunk_len}), got {max_chunks}")]
    TooFewChunksForEnsemble {
        /// Steps per chunk.
        chunk_len: usize,
        /// Chunks kept.
        max_chunks: usize,
    },
    /// `max_chunks × chunk_len × dim` overflows `usize`.
    #[error("chunk storage of {max_chunks} × {chunk_len} × {dim} values overflows")]
    TooLarge {
        /// Chunks kept.
        max_chunks: usize,
        /// Steps per chunk.
        chunk_len: usize,
        /// Values per step.
        dim: usize,
    },
    /// [`Blend::Ensemble`] with a NaN or infinite `m`.
    #[error("ensemble decay m must be finite")]
    BadEnsembleDecay,
    /// A chunk of the wrong length.
    #[error("a chunk needs {expected} values (chunk_len × dim), got {got}")]
    WrongLength {
        /// `chunk_len × dim`.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A chunk observed before the newest one kept.
    #[error("chunk observed at {got_ns} ns is older than the newest kept chunk ({newest_ns} ns)")]
    OutOfOrder {
        /// Observation time of the newest kept chunk, ns.
        newest_ns: u64,
        /// Observation time of the chunk pushed, ns.
        got_ns: u64,
    },
}

/// What [`ChunkPlayer::sample`] produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Playback {
    /// `out` holds the target. `chunk_seq` is the newest chunk that contributed; `age_ns` is
    /// `now − ` its observation time.
    Fresh {
        /// Sequence number of the newest contributing chunk.
        chunk_seq: u64,
        /// `now` minus that chunk's observation time, ns.
        age_ns: u64,
    },
    /// No kept chunk covers `now` (or `out` has the wrong length): `out` is untouched.
    Starved,
}

#[derive(Debug, Clone, Copy)]
struct SlotMeta {
    seq: u64,
    obs_time_ns: u64,
    /// Push counter: identifies a chunk even if the caller reuses `seq`.
    generation: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Fade {
    from_generation: u64,
    /// Samples taken since the takeover, 1..=ticks.
    done: u32,
}

/// Plays chunks back at the control loop's times.
#[derive(Debug, Clone)]
pub struct ChunkPlayer {
    cfg: PlayerConfig,
    /// `max_chunks × chunk_len × dim` values; slot `s` starts at `s·chunk_len·dim`.
    values: Vec<f32>,
    meta: Vec<SlotMeta>,
    /// Next slot to write, and how many slots hold a chunk (oldest = `head − len`).
    head: usize,
    len: usize,
    next_generation: u64,
    /// Cross-fade: the chunk currently played, and the fade into it in progress.
    current_generation: Option<u64>,
    fade: Option<Fade>,
    /// The previous chunk's value during a fade.
    scratch: Vec<f32>,
    last_fresh_ns: Option<u64>,
}

impl ChunkPlayer {
    /// Checks `cfg` and allocates all storage.
    pub fn new(cfg: PlayerConfig) -> Result<Self, ChunkError> {
        if cfg.dim == 0 || cfg.chunk_len == 0 || cfg.step_ns == 0 || cfg.max_chunks == 0 {
            return Err(ChunkError::ZeroSize);
        }
        if let Blend::Ensemble { m } = cfg.blend {
            if !m.is_finite() {
                return Err(ChunkError::BadEnsembleDecay);
            }
            if cfg.max_chunks < cfg.chunk_len {
                return Err(ChunkError::TooFewChunksForEnsemble {
                    chunk_len: cfg.chunk_len,
                    max_chunks: cfg.max_chunks,
                });
            }
        }
        let total = cfg
            .chunk_len
            .checked_mul(cfg.dim)
            .and_then(|per_chunk| per_chunk.checked_mul(cfg.max_chunks))
            .ok_or(ChunkError::TooLarge {
                max_chunks: cfg.max_chunks,
                chunk_len: cfg.chunk_len,
                dim: cfg.dim,
            })?;
        let empty = SlotMeta {
            seq: 0,
            obs_time_ns: 0,
            generation: 0,
        };
        Ok(Self {
            cfg,
            values: vec![0.0; total],
            meta: vec![empty; cfg.max_chunks],
            head: 0,
            len: 0,
            next_generation: 0,
            current_generation: None,
            fade: None,
            scratch: vec![0.0; cfg.dim],
            last_fresh_ns: None,
        })
    }

    /// The shape and blend it was built with.
    pub fn config(&self) -> &PlayerConfig {
        &self.cfg
    }

    /// Keeps a new chunk (step `i` = target for `obs_time_ns + (i+1)·step_ns`), dropping the
    /// oldest if full. `actions` is step-major: step `i` is `actions[i·dim .. (i+1)·dim]`.
    /// Non-finite values are kept as they are: the safety layer refuses them downstream.
    pub fn push(&mut self, seq: u64, obs_time_ns: u64, actions: &[f32]) -> Result<(), ChunkError> {
        let per_chunk = self.cfg.chunk_len * self.cfg.dim;
        if actions.len() != per_chunk {
            return Err(ChunkError::WrongLength {
                expected: per_chunk,
                got: actions.len(),
            });
        }
        if let Some(newest) = self.newest_slot() {
            let newest_ns = self.meta[newest].obs_time_ns;
            if obs_time_ns < newest_ns {
                return Err(ChunkError::OutOfOrder {
                    newest_ns,
                    got_ns: obs_time_ns,
                });
            }
        }
        let slot = self.head;
        self.values[slot * per_chunk..(slot + 1) * per_chunk].copy_from_slice(actions);
        self.meta[slot] = SlotMeta {
            seq,
            obs_time_ns,
            generation: self.next_generation,
        };
        self.next_generation += 1;
        self.head = (self.head + 1) % self.cfg.max_chunks;
        self.len = (self.len + 1).min(self.cfg.max_chunks);
        Ok(())
    }

    /// Writes the target for `now_ns` into `out` (length `dim`), blended per the config.
    /// Never allocates.
    pub fn sample(&mut self, now_ns: u64, out: &mut [f32]) -> Playback {
        if out.len() != self.cfg.dim {
            return Playback::Starved;
        }
        // Slots oldest → newest; the newest covering chunk is the one reported.
        let Some(newest) = (0..self.len)
            .rev()
            .map(|k| self.slot_by_age(k))
            .find(|&slot| self.covers(slot, now_ns))
        else {
            return Playback::Starved;
        };
        match self.cfg.blend {
            Blend::None => self.interpolate(newest, now_ns, out),
            Blend::Ensemble { m } => self.ensemble(m, now_ns, out),
            Blend::CrossFade { ticks } => self.cross_fade(ticks, newest, now_ns, out),
        }
        self.last_fresh_ns = Some(now_ns);
        let meta = self.meta[newest];
        Playback::Fresh {
            chunk_seq: meta.seq,
            age_ns: now_ns - meta.obs_time_ns,
        }
    }

    /// When `sample` last returned [`Playback::Fresh`] (the safety layer's watchdog input).
    pub fn last_fresh_ns(&self) -> Option<u64> {
        self.last_fresh_ns
    }

    /// Forgets every chunk and any fade in progress.
    pub fn reset(&mut self) {
        self.head = 0;
        self.len = 0;
        self.current_generation = None;
        self.fade = None;
        self.last_fresh_ns = None;
    }

    /// The slot holding the `k`-th oldest kept chunk (`k < len`).
    fn slot_by_age(&self, k: usize) -> usize {
        let max = self.cfg.max_chunks;
        (self.head + max - self.len + k) % max
    }

    fn newest_slot(&self) -> Option<usize> {
        (self.len > 0).then(|| self.slot_by_age(self.len - 1))
    }

    fn slot_of_generation(&self, generation: u64) -> Option<usize> {
        (0..self.len)
            .map(|k| self.slot_by_age(k))
            .find(|&slot| self.meta[slot].generation == generation)
    }

    fn end_ns(&self, slot: usize) -> u64 {
        let span = self.cfg.step_ns.saturating_mul(self.cfg.chunk_len as u64);
        self.meta[slot].obs_time_ns.saturating_add(span)
    }

    fn covers(&self, slot: usize, now_ns: u64) -> bool {
        (self.meta[slot].obs_time_ns..=self.end_ns(slot)).contains(&now_ns)
    }

    /// The chunk in `slot` at `now_ns` (which it covers), into `out`.
    fn interpolate(&self, slot: usize, now_ns: u64, out: &mut [f32]) {
        let dim = self.cfg.dim;
        let step = self.cfg.step_ns;
        let chunk = &self.values[slot * self.cfg.chunk_len * dim..][..self.cfg.chunk_len * dim];
        let step0_ns = self.meta[slot].obs_time_ns.saturating_add(step);
        let since_step0 = now_ns.saturating_sub(step0_ns);
        let index = (since_step0 / step) as usize;
        let remainder = since_step0 % step;
        if remainder == 0 || index + 1 >= self.cfg.chunk_len {
            // On a step time (or before step 0, or at the last step): that step exactly,
            // so an infinite neighbour cannot turn a finite step into NaN.
            let index = index.min(self.cfg.chunk_len - 1);
            out.copy_from_slice(&chunk[index * dim..][..dim]);
            return;
        }
        let fraction = (remainder as f64 / step as f64) as f32;
        let (a, b) = (
            &chunk[index * dim..][..dim],
            &chunk[(index + 1) * dim..][..dim],
        );
        for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
            *o = a + (b - a) * fraction;
        }
    }

    /// Weighted mean over every covering chunk, weight `exp(−m·i)`, `i = 0` the oldest.
    fn ensemble(&mut self, m: f32, now_ns: u64, out: &mut [f32]) {
        // Taken out for the loop and put back: moving a Vec does not allocate.
        let mut prediction = std::mem::take(&mut self.scratch);
        out.fill(0.0);
        let mut total_weight = 0.0f32;
        let mut i = 0u32;
        for k in 0..self.len {
            let slot = self.slot_by_age(k);
            if !self.covers(slot, now_ns) {
                continue;
            }
            let weight = (-m * i as f32).exp();
            self.interpolate(slot, now_ns, &mut prediction);
            for (o, &p) in out.iter_mut().zip(&prediction) {
                *o += weight * p;
            }
            total_weight += weight;
            i += 1;
        }
        // At least one chunk covers `now` (the caller found it), so the weight is > 0.
        for o in out.iter_mut() {
            *o /= total_weight;
        }
        self.scratch = prediction;
    }

    /// The newest covering chunk, faded in from the chunk it took over from.
    fn cross_fade(&mut self, ticks: u32, newest: usize, now_ns: u64, out: &mut [f32]) {
        let newest_generation = self.meta[newest].generation;
        if let Some(current) = self.current_generation
            && current != newest_generation
        {
            self.fade = (ticks > 0).then_some(Fade {
                from_generation: current,
                done: 0,
            });
        }
        self.current_generation = Some(newest_generation);
        self.interpolate(newest, now_ns, out);
        let Some(fade) = self.fade.as_mut() else {
            return;
        };
        fade.done += 1;
        let (from_generation, done) = (fade.from_generation, fade.done);
        let from = self
            .slot_of_generation(from_generation)
            .filter(|&slot| self.covers(slot, now_ns));
        match from {
            Some(from) if done < ticks => {
                let mut previous = std::mem::take(&mut self.scratch);
                self.interpolate(from, now_ns, &mut previous);
                let alpha = done as f32 / ticks as f32;
                for (o, &p) in out.iter_mut().zip(&previous) {
                    *o = p + (*o - p) * alpha;
                }
                self.scratch = previous;
            }
            // Faded in completely, or the previous chunk no longer covers now: the new one.
            _ => self.fade = None,
        }
    }
}

#[cfg(test)]
mod tests;
