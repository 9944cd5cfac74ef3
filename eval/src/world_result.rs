//! What the world evaluation measured (`midmoe eval --world TASK`): each episode's result as
//! `OUT/LABEL/RUN/seed_S.json` holds it, and one model's summary as the report's `world`
//! holds it. The world loop makes them; the report prints and writes them.

use std::path::PathBuf;

use midmoe_world::task::Task;
use models::metrics::AdherenceTally;
use serde::{Deserialize, Serialize};

/// One episode's result: what `OUT/LABEL/RUN/seed_S.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// The world's seed (the objects' initial poses).
    pub seed: u64,
    /// The run's seed (DDIM noise).
    pub run_seed: u64,
    /// The robustness probe's seed, where it differs from `run_seed`.
    #[serde(default)]
    pub probe_seed: Option<u64>,
    /// σ of the probe noise on every expert output (0: unperturbed).
    pub sigma: f32,
    /// The task succeeded.
    pub success: bool,
    /// How the episode ended (`success`, `time_limit`, …).
    pub end: String,
    /// Control periods it lasted.
    pub steps: u32,
    /// Its highest reward.
    pub max_reward: u32,
    /// Protective safety actions the runtime took.
    pub safety_interventions: u64,
    /// Action chunks the policy published.
    pub chunks: u64,
    /// Control ticks with no chunk to play (the arms held).
    #[serde(default)]
    pub starved_ticks: u64,
    /// The policy's time per chunk, median, ms (the emulated latency in lockstep).
    #[serde(default)]
    pub policy_ms_p50: Option<f64>,
    /// Jerk of the commanded goal positions at the wire, rad/s³ (RMS over the arm joints).
    pub jerk_commanded: f64,
    /// Jerk of the measured positions after the smoothing filter, rad/s³.
    pub jerk_measured: f64,
    /// The world's record (initial object poses, commanded and measured trajectories).
    pub record: PathBuf,
    /// FNV-1a of the trajectories, hex (equal digests: the same motion to the bit).
    pub digest: String,
    /// A failure's PNG strip.
    pub strip: Option<PathBuf>,
    /// The first chunk the policy published: de-normalised actions, row-major `[chunk,
    /// 14]` (the peer's comparison).
    #[serde(default)]
    pub first_chunk: Vec<f32>,
    /// Its observation time, world clock, ns.
    #[serde(default)]
    pub first_chunk_obs_ns: Option<u64>,
    /// Which experts it was computed with masked (no output young enough yet).
    #[serde(default)]
    pub first_chunk_masked: Vec<bool>,
    /// Unperturbed episodes: each expert's adherence over this episode's outputs.
    pub adherence: Vec<AdherenceTally>,
    /// Where the experts and the policy ran.
    pub backend: String,
    /// Wall time of the episode, s.
    pub wall_s: f64,
    /// Wall time the world spent rendering, s.
    pub render_s: f64,
}

/// The world evaluation of one model: what the report's `world` holds.
#[derive(Debug, Clone, Serialize)]
pub struct WorldResult {
    /// The task.
    pub task: Task,
    /// `lockstep` or `real-time`.
    pub clock: &'static str,
    /// The blend the runs used.
    pub blend: String,
    /// Lockstep: the emulated policy latency, ms.
    pub policy_latency_ms: Option<f64>,
    /// The median over the episodes of each one's median policy time per chunk, ms.
    pub policy_ms_p50: Option<f64>,
    /// Control ticks with no chunk to play, summed over the episodes.
    pub starved_ticks: u64,
    /// Unperturbed episodes and how many succeeded.
    pub episodes: usize,
    /// Successes among them.
    pub successes: usize,
    /// successes / episodes.
    pub success_rate: f64,
    /// 95% Wilson interval of the success rate.
    pub wilson95: [f64; 2],
    /// Mean jerk of the commanded goal positions, rad/s³.
    pub jerk_commanded: f64,
    /// Mean jerk of the smoothed measured positions, rad/s³.
    pub jerk_measured: f64,
    /// The smoothing filter of `jerk_measured`.
    pub jerk_filter: String,
    /// The world's rendering as a share of the episodes' wall time.
    pub render_share: f64,
    /// Mean wall time per episode, s.
    pub mean_wall_s: f64,
    /// Every unperturbed episode.
    pub per_episode: Vec<EpisodeResult>,
    /// Per realisation j ≥ 1: successes and the rate on the same seeds with the probe on.
    pub perturbed: Vec<PerturbedRate>,
    /// Where the results are.
    pub out: PathBuf,
}

impl WorldResult {
    /// The lines under the table: the success rate, the perturbed rates, the failures.
    pub(crate) fn describe(&self, out: &mut String) {
        use std::fmt::Write as _;
        let _ = writeln!(
            out,
            "  {} {}: success {}/{} = {:.1}% (95% Wilson {:.1}–{:.1}%), blend {}, policy latency {}, {} starved ticks, jerk {:.1} rad/s³ commanded, {:.1} measured (smoothed); {:.1} s wall per episode, {:.0}% of it rendering",
            self.task,
            self.clock,
            self.successes,
            self.episodes,
            100.0 * self.success_rate,
            100.0 * self.wilson95[0],
            100.0 * self.wilson95[1],
            self.blend,
            match (self.policy_latency_ms, self.policy_ms_p50) {
                (Some(ms), _) => format!("{ms} ms emulated"),
                (None, Some(p50)) => format!("real, p50 {p50:.1} ms"),
                (None, None) => "real".to_owned(),
            },
            self.starved_ticks,
            self.jerk_commanded,
            self.jerk_measured,
            self.mean_wall_s,
            100.0 * self.render_share
        );
        for p in &self.perturbed {
            let _ = writeln!(
                out,
                "  perturbed r{} (σ = {}): success {}/{} = {:.1}% (95% Wilson {:.1}–{:.1}%)",
                p.realisation,
                p.per_episode.first().map_or(0.0, |r| r.sigma),
                p.successes,
                p.per_episode.len(),
                100.0 * p.success_rate,
                100.0 * p.wilson95[0],
                100.0 * p.wilson95[1]
            );
        }
        let failed: Vec<String> = self
            .per_episode
            .iter()
            .filter(|r| !r.success)
            .map(|r| r.seed.to_string())
            .collect();
        if !failed.is_empty() {
            let _ = writeln!(
                out,
                "  failed seeds: {} (strips: {}/clean/seed_S_failure.png)",
                failed.join(" "),
                self.out.display()
            );
        }
    }
}

/// The perturbed episodes of one realisation.
#[derive(Debug, Clone, Serialize)]
pub struct PerturbedRate {
    /// Realisation j (≥ 1).
    pub realisation: usize,
    /// Successes.
    pub successes: usize,
    /// successes / episodes.
    pub success_rate: f64,
    /// 95% Wilson interval.
    pub wilson95: [f64; 2],
    /// Every episode.
    pub per_episode: Vec<EpisodeResult>,
}
