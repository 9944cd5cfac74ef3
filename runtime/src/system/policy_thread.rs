//! The policy thread: takes the latest frames, joint state and expert outputs, runs the
//! observation (trunks, encoder, fusion, K/V — once) and the DDIM loop on the cached K/V,
//! and publishes the chunk stamped with its observation time.
//!
//! Staleness: each expert output's age is the policy's observation time minus the
//! expert's. Past the bound the expert is masked (its embedding replaced by zeros) or, if
//! configured, the policy waits up to a timeout for a fresher one and masks only then.
//! Either way it is counted per expert.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use models::config::ModelConfig;
use models::ddim::{GaussianNoise, NoiseSource};
use models::policy::{ExpertRunner, Frame, ObservationStage, PolicyHead, preprocess_camera};
use serde::Deserialize;

use super::messages::{ChunkMsg, ExpertOutput, FrameSet, JointStateMsg};
use super::record::ChunkRecorder;
use super::workers::ExpertStats;
use crate::clock::Clock;
use crate::latency::LatencyRecorder;
use crate::sync::triple_buffer::{Reader, Writer};

/// What to do with an expert output older than the bound.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OnStale {
    /// Mask it (zero embedding) and go on.
    Mask,
    /// Wait for a fresher one, up to `wait_timeout_ms`, then mask.
    Wait,
}

/// When an expert output is too old for the policy (`[run.staleness]`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StalenessConfig {
    /// The largest age used as is, ms: the policy's observation time minus the capture time
    /// of the expert output's frame.
    pub max_age_ms: f64,
    /// What to do with an older one.
    pub on_stale: OnStale,
    /// With [`OnStale::Wait`], how long to wait for a fresher one per observation, ms.
    pub wait_timeout_ms: f64,
}

impl Default for StalenessConfig {
    fn default() -> Self {
        Self {
            max_age_ms: 500.0,
            on_stale: OnStale::Mask,
            wait_timeout_ms: 50.0,
        }
    }
}

/// Fault injection for tests and demos: from `after_ns` (relative to start) every chunk
/// the policy publishes carries a NaN, in the first value of every step (the first arm's
/// first joint), so whichever step is played, that arm's target is not finite.
#[derive(Debug, Clone, Copy)]
pub struct NanAfter {
    /// Time after the run's start, ns on the injected clock.
    pub after_ns: u64,
}

/// Where the experts run ([`crate::system::SystemConfig::expert_schedule`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ExpertSchedule {
    /// Chosen at start by measurement (`midmoe run`'s warm-up rehearsal); a run started
    /// without one takes [`Threads`](Self::Threads).
    Auto,
    /// Each expert on its own thread at `expert_hz`, beside the policy.
    Threads,
    /// A stage of the policy's pipeline: before each observation the policy thread runs the
    /// next expert in turn (one per cycle) on the same frames. On few cores this keeps
    /// the experts from taking the policy's CPU at the moment it needs it.
    Inline,
}

impl ExpertSchedule {
    /// Its name in reports and options.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Threads => "threads",
            Self::Inline => "inline",
        }
    }
}

impl std::str::FromStr for ExpertSchedule {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "threads" => Ok(Self::Threads),
            "inline" => Ok(Self::Inline),
            _ => Err(format!("{s:?}: expected auto, threads or inline")),
        }
    }
}

/// Whether a chunk begun at `began_ns` and taking `expected_ns` arrives before the last
/// chunk (observed at `last_obs_ns`, reaching `reach_ns` past it) runs out; with no chunk
/// yet there is nothing to run out.
pub fn arrives_in_time(
    began_ns: u64,
    expected_ns: u64,
    last_obs_ns: Option<u64>,
    reach_ns: u64,
) -> bool {
    last_obs_ns.is_none_or(|o| began_ns.saturating_add(expected_ns) <= o.saturating_add(reach_ns))
}

/// One expert the policy thread runs itself ([`ExpertSchedule::Inline`]).
pub struct InlineExpert {
    /// What the report calls it: `index:kind`.
    pub name: String,
    /// The expert model.
    pub runner: ExpertRunner,
    /// Its latest output (seq 0: none yet).
    pub out: ExpertOutput,
}

/// The policy on its own thread: everything it reads and writes, wired before the start.
pub struct PolicyWorker {
    /// The model's configuration (camera size, action width and chunk length).
    pub cfg: ModelConfig,
    /// The policy model: observation stage and DDIM sampler.
    pub head: PolicyHead,
    /// All cameras' frames, from the camera thread.
    pub frames: Reader<FrameSet>,
    /// The joint state to condition on, from the control thread.
    pub joints: Reader<JointStateMsg>,
    /// Each expert's output, in the model's expert order (empty when they run inline).
    pub experts: Vec<Reader<ExpertOutput>>,
    /// The experts this thread runs itself, one per cycle in turn (empty: they run on
    /// their own threads).
    pub inline: Vec<InlineExpert>,
    /// How far past its observation one chunk reaches (actions × control period): an
    /// inline expert waits for a later cycle when running it now would make this chunk
    /// arrive after the last one runs out.
    pub chunk_reach_ns: u64,
    /// Where the chunks go, to the control thread.
    pub chunks: Writer<ChunkMsg>,
    /// How old an expert output may be.
    pub staleness: StalenessConfig,
    /// Seed of the DDIM starting noise.
    pub seed: u64,
    /// Fault injection: NaN chunks from a time on; None: off.
    pub nan_after: Option<NanAfter>,
    /// Emulated latency (lockstep): a chunk is published this long after its inference
    /// began.
    pub latency_ns: u64,
    /// Records every chunk published (closed-loop eval); `None`: nothing recorded.
    pub record: Option<ChunkRecorder>,
}

/// What the policy thread measured, handed back when it stops.
#[derive(Debug)]
pub struct PolicyStats {
    /// Chunks published.
    pub inferences: u64,
    /// Observations that published no chunk: an input refused or a model (device) error.
    pub errors: u64,
    /// Per published chunk: from taking the inputs to publishing, ns.
    pub policy_ns: LatencyRecorder,
    /// Per observation: time in the camera trunks, ns.
    pub trunks_ns: LatencyRecorder,
    /// Per observation: time in the encoder, fusion and K/V projection, ns.
    pub encoder_ns: LatencyRecorder,
    /// Per DDIM step on the cached K/V, ns.
    pub ddim_step_ns: LatencyRecorder,
    /// Per expert: staleness (ns) at each use, and masked uses.
    pub staleness_ns: Vec<LatencyRecorder>,
    /// Per expert: uses where its output was too old (or missing) and its embedding was
    /// replaced by zeros.
    pub masked: Vec<u64>,
    /// What the experts run inline measured (empty on [`ExpertSchedule::Threads`]).
    pub inline_experts: Vec<ExpertStats>,
    /// The chunks recorded, if asked for.
    pub record: Option<ChunkRecorder>,
}

impl PolicyWorker {
    /// Runs one observation and one DDIM sampling per new frame set (once a complete
    /// joint state has arrived) until `stop` is set. `start_ns` is the run's start (for
    /// [`NanAfter`]); `published` is set to the chunks published so far; `capacity` sizes
    /// the latency recorders.
    pub fn run(
        mut self,
        clock: &dyn Clock,
        start_ns: u64,
        stop: &AtomicBool,
        published: &AtomicU64,
        capacity: usize,
    ) -> PolicyStats {
        let k = self.experts.len().max(self.inline.len());
        let mut inline_stats: Vec<ExpertStats> = self
            .inline
            .iter_mut()
            .map(|e| ExpertStats {
                name: std::mem::take(&mut e.name),
                runs: 0,
                errors: 0,
                run_ns: LatencyRecorder::with_capacity(capacity),
                record: None,
            })
            .collect();
        let mut cycle = 0usize;
        // Running averages (1/8 per sample) of the policy's own time per cycle and of each
        // inline expert's, and the last chunk's observation time: the inline deadline.
        let mut policy_avg_ns = 0u64;
        let mut expert_avg_ns = vec![0u64; self.inline.len()];
        let mut last_obs: Option<u64> = None;
        let avg = |a: u64, x: u64| if a == 0 { x } else { a - a / 8 + x / 8 };
        let mut stats = PolicyStats {
            inferences: 0,
            errors: 0,
            policy_ns: LatencyRecorder::with_capacity(capacity),
            trunks_ns: LatencyRecorder::with_capacity(capacity),
            encoder_ns: LatencyRecorder::with_capacity(capacity),
            ddim_step_ns: LatencyRecorder::with_capacity(capacity * 16),
            staleness_ns: (0..k)
                .map(|_| LatencyRecorder::with_capacity(capacity))
                .collect(),
            masked: vec![0; k],
            inline_experts: Vec::new(),
            record: self.record.take(),
        };
        let mut masked_now = vec![false; k];
        // Everything the loop touches, made once.
        let cams = self.cfg.cameras.count;
        let hw = 3 * self.cfg.cameras.height * self.cfg.cameras.width;
        let mut images = vec![vec![0.0f32; hw]; cams];
        let zeros = vec![0.0f32; self.cfg.transformer.d_model];
        let qdim = self.cfg.action.dim;
        let mut actions = vec![0.0f32; self.cfg.action.chunk * qdim];
        let mut noise = GaussianNoise::new(self.seed);
        let max_age = (self.staleness.max_age_ms * 1e6) as u64;
        let wait_ns = (self.staleness.wait_timeout_ms * 1e6) as u64;
        let mut last_frames = 0;
        let mut seq = 0;
        while !stop.load(Ordering::Relaxed) {
            let now = clock.now_ns();
            self.frames.update();
            self.joints.update();
            let (fs, js) = (self.frames.output(), *self.joints.output());
            // Never condition on a made-up position: wait for a complete joint state.
            if fs.seq == 0 || fs.seq == last_frames || js.seq == 0 || !js.complete {
                clock.sleep_until(now + 1_000_000);
                continue;
            }
            last_frames = fs.seq;
            let obs_time = fs.time_ns;
            let began = clock.now_ns();
            let mut ok = true;
            for (i, (frame, image)) in fs.frames.iter().zip(&mut images).enumerate() {
                let f = Frame {
                    data: frame,
                    height: fs.height,
                    width: fs.width,
                };
                ok &= preprocess_camera(&f, &self.cfg, image).is_ok()
                    && self.head.set_camera_input(i, image).is_ok();
            }
            // Inline schedule: the next expert in turn, on these frames — unless the chunk
            // would then arrive after the last one runs out (the arms come first; the
            // expert runs on a later cycle, and its ageing output is masked past the bound).
            let mut expert_ns = 0;
            let turn = (!self.inline.is_empty()).then(|| cycle % self.inline.len());
            let in_time = |j: usize| {
                arrives_in_time(
                    began,
                    policy_avg_ns + expert_avg_ns[j],
                    last_obs,
                    self.chunk_reach_ns,
                )
            };
            if let Some(j) = turn.filter(|&j| in_time(j)) {
                cycle += 1;
                let e = &mut self.inline[j];
                let frame = fs.frames.get(e.runner.camera()).map(|data| Frame {
                    data,
                    height: fs.height,
                    width: fs.width,
                });
                let t0 = clock.now_ns();
                match frame.map(|f| e.runner.run(&f)) {
                    Some(Ok(())) => {
                        e.out.head.copy_from_slice(e.runner.head_output());
                        e.out.embed.copy_from_slice(e.runner.embed());
                        e.out.seq += 1;
                        e.out.obs_time_ns = obs_time;
                        expert_ns = clock.now_ns().saturating_sub(t0);
                        expert_avg_ns[j] = avg(expert_avg_ns[j], expert_ns);
                        inline_stats[j].runs += 1;
                        inline_stats[j].run_ns.record(expert_ns);
                    }
                    _ => inline_stats[j].errors += 1,
                }
            }
            for (j, e) in self.inline.iter().enumerate() {
                let age = if e.out.seq == 0 {
                    u64::MAX
                } else {
                    obs_time.saturating_sub(e.out.obs_time_ns)
                };
                if age != u64::MAX {
                    stats.staleness_ns[j].record(age);
                }
                masked_now[j] = age > max_age;
                let embed: &[f32] = if age > max_age {
                    stats.masked[j] += 1;
                    &zeros
                } else {
                    &e.out.embed
                };
                ok &= self.head.set_expert_input(j, embed).is_ok();
            }
            // Expert outputs: fresh enough, or (after waiting, if configured) masked.
            let wait_until = began + wait_ns;
            for (j, reader) in self.experts.iter_mut().enumerate() {
                loop {
                    reader.update();
                    let e = reader.output();
                    let age = if e.seq == 0 {
                        u64::MAX
                    } else {
                        obs_time.saturating_sub(e.obs_time_ns)
                    };
                    let stale = age > max_age;
                    if stale
                        && self.staleness.on_stale == OnStale::Wait
                        && clock.now_ns() < wait_until
                        && !stop.load(Ordering::Relaxed)
                    {
                        clock.sleep_until(clock.now_ns() + 1_000_000);
                        continue;
                    }
                    if age != u64::MAX {
                        stats.staleness_ns[j].record(age);
                    }
                    masked_now[j] = stale;
                    let embed: &[f32] = if stale {
                        stats.masked[j] += 1;
                        &zeros
                    } else {
                        &e.embed
                    };
                    ok &= self.head.set_expert_input(j, embed).is_ok();
                    break;
                }
            }
            ok &= self
                .head
                .set_qpos(js.qpos.get(..qdim).unwrap_or(&[]))
                .is_ok();
            if !ok {
                stats.errors += 1;
                clock.sleep_until(clock.now_ns() + 1_000_000);
                continue;
            }
            let (mut mark, mut stage) = (clock.now_ns(), ObservationStage::Encoder);
            let (trunks, encoder) = (&mut stats.trunks_ns, &mut stats.encoder_ns);
            let (mut t_trunks, mut t_encoder) = (0u64, 0u64);
            let observed = self.head.run_observation_staged(|next| {
                let t = clock.now_ns();
                match stage {
                    ObservationStage::Trunks => t_trunks += t - mark,
                    _ => t_encoder += t - mark,
                }
                (mark, stage) = (t, next);
            });
            if observed.is_err() {
                // A device error: no chunk from this observation (the chunk ages, the
                // control loop holds and its watchdog takes over if it lasts).
                stats.errors += 1;
                continue;
            }
            trunks.record(t_trunks);
            encoder.record(t_encoder);
            noise.fill(&mut actions);
            let mut step_mark = clock.now_ns();
            let steps = &mut stats.ddim_step_ns;
            let sampled = self.head.sample_observed(&mut actions, |_| {
                let t = clock.now_ns();
                steps.record(t - step_mark);
                step_mark = t;
            });
            if sampled.is_err() {
                stats.errors += 1;
                continue;
            }
            if let Some(n) = self.nan_after
                && clock.now_ns().saturating_sub(start_ns) >= n.after_ns
            {
                // In every step, not only the first: a late chunk starts at a later step
                // (the ones whose time passed are never played), and its target must still
                // carry the NaN.
                for first in actions.iter_mut().step_by(qdim) {
                    *first = f32::NAN;
                }
            }
            // Lockstep: the chunk is out once the policy's latency has passed.
            clock.sleep_until(began + self.latency_ns);
            let out = self.chunks.input();
            out.actions.copy_from_slice(&actions);
            seq += 1;
            out.seq = seq;
            out.obs_time_ns = obs_time;
            self.chunks.publish();
            if let Some(r) = &mut stats.record {
                r.record(obs_time, clock.now_ns(), &actions, &masked_now);
            }
            stats.inferences += 1;
            published.store(stats.inferences, Ordering::Release);
            let took = clock.now_ns().saturating_sub(began);
            stats.policy_ns.record(took);
            policy_avg_ns = avg(policy_avg_ns, took.saturating_sub(expert_ns));
            last_obs = Some(obs_time);
        }
        stats.inline_experts = inline_stats;
        stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_inline_expert_waits_when_the_chunk_would_come_too_late() {
        const MS: u64 = 1_000_000;
        // The last chunk saw frames at 1000 ms and reaches 200 ms: due by 1200 ms.
        assert!(arrives_in_time(
            1080 * MS,
            70 * MS,
            Some(1000 * MS),
            200 * MS
        ));
        assert!(arrives_in_time(
            1130 * MS,
            70 * MS,
            Some(1000 * MS),
            200 * MS
        ));
        assert!(!arrives_in_time(
            1131 * MS,
            70 * MS,
            Some(1000 * MS),
            200 * MS
        ));
        // Before the first chunk nothing runs out.
        assert!(arrives_in_time(u64::MAX, u64::MAX, None, 200 * MS));
    }
}
