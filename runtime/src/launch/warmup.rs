//! The warm-up rehearsal: before any thread starts, the policy and the experts run on one
//! frame set from the run's cameras — alone, beside the experts on their threads at their
//! rate, and with the experts inline (one per cycle) — so that the run knows, and says, whether
//! its chunks will arrive in time, and takes the expert schedule that keeps up best.
//!
//! Chunk timing: chunk `k` is computed from frames captured at `o_k` and arrives at
//! `o_k + L` (`L` the policy's latency); the next observation takes the frames captured
//! after that, up to one camera period `P` later, so chunk `k + 1` arrives by
//! `o_k + 2L + P`. Chunk `k` covers `o_k + H` (`H` = actions per chunk × control period), so
//! the arms keep moving only while `2L + P ≤ H`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use models::policy::{PolicyParts, preprocess_camera};

use models::frame::frame_views;

use super::LaunchError;
use super::policy::capture_set;
use crate::observe::Camera;
use crate::system::SystemConfig;
use crate::system::policy_thread::ExpertSchedule;

/// Timed policy runs per measurement (after one untimed).
const RUNS: usize = 4;

/// What the rehearsal measured, ns (medians of [`RUNS`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Warmup {
    /// The policy (observation + DDIM) alone.
    pub policy_alone_ns: u64,
    /// Each expert alone, in config order.
    pub expert_alone_ns: Vec<u64>,
    /// The policy with every expert running on its own thread at its rate.
    pub policy_beside_threads_ns: u64,
    /// One inline cycle: the next expert, then the policy.
    pub inline_cycle_ns: u64,
    /// The camera period.
    pub camera_period_ns: u64,
    /// How far one chunk reaches: actions per chunk × control period.
    pub horizon_ns: u64,
    /// The largest expert-output age used unmasked.
    pub max_age_ns: u64,
    /// The schedule the run takes.
    pub chosen: ExpertSchedule,
    /// Why it was chosen.
    pub reason: &'static str,
}

impl Warmup {
    /// The policy's latency per cycle under `schedule`.
    pub fn latency_ns(&self, schedule: ExpertSchedule) -> u64 {
        match schedule {
            ExpertSchedule::Inline => self.inline_cycle_ns,
            _ => self.policy_beside_threads_ns,
        }
    }

    /// The longest gap between chunk observations under `schedule`: `2L + P` (module doc).
    pub fn chunk_reach_ns(&self, schedule: ExpertSchedule) -> u64 {
        2 * self.latency_ns(schedule) + self.camera_period_ns
    }

    /// Whether the chosen schedule's chunks arrive before the last one runs out.
    pub fn keeps_up(&self) -> bool {
        self.chunk_reach_ns(self.chosen) <= self.horizon_ns
    }

    /// How old an inline expert's output gets: refreshed once every `n` cycles.
    pub fn inline_staleness_ns(&self) -> u64 {
        let n = self.expert_alone_ns.len() as u64;
        n * (self.inline_cycle_ns + self.camera_period_ns / 2)
    }

    /// What `midmoe run` prints at start.
    pub fn describe(&self) -> Vec<String> {
        let ms = |ns: u64| ns as f64 * 1e-6;
        let experts: Vec<String> = self
            .expert_alone_ns
            .iter()
            .map(|&e| format!("{:.1}", ms(e)))
            .collect();
        let reach = self.chunk_reach_ns(self.chosen);
        let experts = if experts.is_empty() {
            "none".to_owned()
        } else {
            format!("{} ms", experts.join(", "))
        };
        let mut lines = vec![
            format!(
                "warm-up: policy {:.1} ms alone, {:.1} ms beside the expert threads, {:.1} ms a cycle with one expert inline; experts alone {experts}",
                ms(self.policy_alone_ns),
                ms(self.policy_beside_threads_ns),
                ms(self.inline_cycle_ns),
            ),
            format!(
                "experts: {} ({}); chunks every ≤ {:.0} ms (2 × {:.0} ms policy + {:.0} ms camera period) against a {:.0} ms chunk",
                self.chosen.name(),
                self.reason,
                ms(reach),
                ms(self.latency_ns(self.chosen)),
                ms(self.camera_period_ns),
                ms(self.horizon_ns)
            ),
        ];
        if !self.keeps_up() {
            lines.push(format!(
                "warning: this machine cannot keep up: chunks would reach {:.0} ms past their frames, the chunk covers {:.0} ms, so the arms will starve and hold, and the watchdog will turn torque off. What would help: a smaller model (--model tiny), the GPU (--backend wgpu), fewer experts in the config, a kernel tuning measured on a quiet machine (--tuning FILE), or a slower control rate (--rate)",
                ms(reach),
                ms(self.horizon_ns)
            ));
        }
        lines
    }
}

/// Rehearses the run on one frame set captured at `now_ns` and picks the expert schedule
/// (`cfg.expert_schedule` unless `auto`). Allocates (this is start-up).
pub fn rehearse(
    parts: &mut PolicyParts,
    cameras: &mut [Box<dyn Camera>],
    cfg: &SystemConfig,
    now_ns: u64,
) -> Result<Warmup, LaunchError> {
    let frames = capture_set(cameras, now_ns)?;
    let views = frame_views(&frames);
    let frame = |i: usize| views.get(i).copied();
    let model = parts.cfg.clone();
    let hw = 3 * model.cameras.height * model.cameras.width;
    let mut images = vec![vec![0.0f32; hw]; frames.len()];
    let qpos = vec![0.0f32; model.action.dim];
    let mut actions = vec![0.0f32; model.action.chunk * model.action.dim];
    let failed = LaunchError::Warmup;
    for (i, image) in images.iter_mut().enumerate() {
        if let Some(f) = frame(i) {
            preprocess_camera(&f, &model, image).map_err(failed)?;
            parts.head.set_camera_input(i, image).map_err(failed)?;
        }
    }
    // Experts alone; their embeddings are the policy's inputs from here on.
    let mut expert_alone_ns = Vec::with_capacity(parts.experts.len());
    for (j, e) in parts.experts.iter_mut().enumerate() {
        let Some(f) = frame(e.camera()) else {
            expert_alone_ns.push(0);
            continue;
        };
        e.run(&f).map_err(failed)?;
        let t = Instant::now();
        e.run(&f).map_err(failed)?;
        expert_alone_ns.push(t.elapsed().as_nanos() as u64);
        parts.head.set_expert_input(j, e.embed()).map_err(failed)?;
    }
    parts.head.set_qpos(&qpos).map_err(failed)?;
    let head = &mut parts.head;
    let mut policy = || -> Result<u64, LaunchError> {
        let t = Instant::now();
        head.run_observation().map_err(failed)?;
        head.sample(&mut actions).map_err(failed)?;
        Ok(t.elapsed().as_nanos() as u64)
    };
    let median = |mut v: Vec<u64>| {
        v.sort_unstable();
        v[v.len() / 2]
    };
    policy()?;
    let policy_alone_ns = median((0..RUNS).map(|_| policy()).collect::<Result<_, _>>()?);

    // Beside the experts on their threads, at their rate, as the run starts them.
    let stop = AtomicBool::new(false);
    let period = if cfg.expert_hz > 0.0 {
        Duration::from_secs_f64(1.0 / cfg.expert_hz)
    } else {
        Duration::ZERO
    };
    let experts = &mut parts.experts;
    let views_ref = &views;
    let policy_beside_threads_ns = std::thread::scope(|sc| {
        for e in experts.iter_mut() {
            let stop = &stop;
            sc.spawn(move || {
                let _ = crate::rt::set_this_thread_nice(crate::system::EXPERT_NICE);
                let Some(f) = views_ref.get(e.camera()).copied() else {
                    return;
                };
                while !stop.load(Ordering::Relaxed) {
                    let next = Instant::now() + period;
                    let _ = e.run(&f);
                    while !stop.load(Ordering::Relaxed) && Instant::now() < next {
                        std::thread::sleep(Duration::from_millis(1));
                    }
                }
            });
        }
        let r = (0..RUNS).map(|_| policy()).collect::<Result<Vec<_>, _>>();
        stop.store(true, Ordering::Relaxed);
        r.map(median)
    })?;

    // Inline: the next expert, then the policy, on one thread.
    let mut inline = Vec::with_capacity(RUNS);
    for k in 0..RUNS {
        let t = Instant::now();
        if !parts.experts.is_empty() {
            let j = k % parts.experts.len();
            let e = &mut parts.experts[j];
            if let Some(f) = frame(e.camera()) {
                e.run(&f).map_err(failed)?;
            }
        }
        parts.head.run_observation().map_err(failed)?;
        parts.head.sample(&mut actions).map_err(failed)?;
        inline.push(t.elapsed().as_nanos() as u64);
    }
    let mut w = Warmup {
        policy_alone_ns,
        expert_alone_ns,
        policy_beside_threads_ns,
        inline_cycle_ns: median(inline),
        camera_period_ns: (1e9 / cfg.camera_hz) as u64,
        horizon_ns: (model.action.chunk as f64 * 1e9 / cfg.rate_hz) as u64,
        max_age_ns: (cfg.staleness.max_age_ms * 1e6) as u64,
        chosen: ExpertSchedule::Threads,
        reason: "",
    };
    (w.chosen, w.reason) = match cfg.expert_schedule {
        ExpertSchedule::Threads => (ExpertSchedule::Threads, "as configured"),
        ExpertSchedule::Inline => (ExpertSchedule::Inline, "as configured"),
        ExpertSchedule::Auto if parts.experts.is_empty() => (ExpertSchedule::Threads, "no experts"),
        ExpertSchedule::Auto if cfg.perturb_sigma > 0.0 || cfg.stall_expert.is_some() => (
            ExpertSchedule::Threads,
            "the probe and fault injection need expert threads",
        ),
        ExpertSchedule::Auto if w.inline_staleness_ns() > w.max_age_ns => (
            ExpertSchedule::Threads,
            "inline, each expert would be older than the staleness bound",
        ),
        ExpertSchedule::Auto => {
            if w.inline_cycle_ns < w.policy_beside_threads_ns {
                (
                    ExpertSchedule::Inline,
                    "measured: a shorter cycle than beside the expert threads",
                )
            } else {
                (
                    ExpertSchedule::Threads,
                    "measured: a shorter cycle than inline",
                )
            }
        }
    };
    Ok(w)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn warm(latency_ms: u64) -> Warmup {
        Warmup {
            policy_alone_ns: latency_ms * 1_000_000,
            expert_alone_ns: vec![10_000_000; 4],
            policy_beside_threads_ns: latency_ms * 1_000_000,
            inline_cycle_ns: latency_ms * 1_000_000,
            camera_period_ns: 20_000_000,
            horizon_ns: 200_000_000,
            max_age_ns: 500_000_000,
            chosen: ExpertSchedule::Inline,
            reason: "test",
        }
    }

    #[test]
    fn keeps_up_while_two_latencies_and_a_frame_fit_in_a_chunk() {
        // 2 × 90 + 20 = 200: just in time; one more millisecond is too late.
        assert!(warm(90).keeps_up());
        assert!(!warm(91).keeps_up());
        let slow = warm(120).describe();
        assert!(
            slow.iter()
                .any(|l| l.starts_with("warning: this machine cannot keep up"))
        );
        assert!(!warm(60).describe().iter().any(|l| l.starts_with("warning")));
        // Four experts refreshed one per 60 ms cycle (+ half a frame): 280 ms old at most.
        assert_eq!(warm(60).inline_staleness_ns(), 280_000_000);
    }
}
