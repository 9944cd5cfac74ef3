//! The camera thread and the expert threads. Each owns its buffers and its model state;
//! after start-up a loop iteration allocates nothing (see the run report's
//! `allocations_after_start`).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use models::ddim::{GaussianNoise, NoiseSource};
use models::policy::{ExpertRunner, Frame};

use super::messages::{CameraFrame, ExpertOutput, FrameSet};
use super::record::ExpertRecorder;
use crate::clock::Clock;
use crate::latency::LatencyRecorder;
use crate::observe::Camera;
use crate::sync::triple_buffer::{Reader, Writer};
use crate::ticker::{OverrunPolicy, Ticker};

/// Captures every camera at a fixed rate and publishes the set to the policy and each
/// expert's camera to that expert.
pub struct CameraWorker {
    /// The cameras, in the model's camera order.
    pub cameras: Vec<Box<dyn Camera>>,
    /// All frames, to the policy thread.
    pub to_policy: Writer<FrameSet>,
    /// (camera index, the expert's frame buffer).
    pub to_experts: Vec<(usize, Writer<CameraFrame>)>,
    /// Capture period, ns on the injected clock.
    pub period_ns: u64,
    /// Emulated latency (lockstep): frames are published this long after their tick.
    pub latency_ns: u64,
}

/// What the camera thread measured, handed back when it stops.
#[derive(Debug)]
pub struct CameraStats {
    /// Frame sets published (every camera captured).
    pub sets: u64,
    /// Ticks where a camera's capture failed: nothing published.
    pub errors: u64,
    /// Per published set: capture and copy time, ns.
    pub capture_ns: LatencyRecorder,
}

impl CameraWorker {
    /// Captures every camera at each tick until `stop` is set (late ticks are skipped, not
    /// caught up); `capacity` sizes the latency recorder.
    pub fn run(mut self, clock: &dyn Clock, stop: &AtomicBool, capacity: usize) -> CameraStats {
        let mut stats = CameraStats {
            sets: 0,
            errors: 0,
            capture_ns: LatencyRecorder::with_capacity(capacity),
        };
        let mut ticker = Ticker::new(clock.now_ns(), self.period_ns, OverrunPolicy::SkipMissed);
        let mut seq = 0;
        while !stop.load(Ordering::Relaxed) {
            let tick = ticker.wait(clock);
            let began = clock.now_ns();
            let set = self.to_policy.input();
            let mut ok = true;
            for (cam, buf) in self.cameras.iter_mut().zip(&mut set.frames) {
                if cam.capture(tick.deadline_ns, buf).is_err() {
                    ok = false;
                }
            }
            if !ok {
                // A failed capture publishes nothing: the consumers keep the last good
                // frames, and their staleness shows it.
                stats.errors += 1;
                continue;
            }
            // Lockstep: the frames reach their readers once the camera's latency has passed.
            clock.sleep_until(tick.deadline_ns + self.latency_ns);
            seq += 1;
            set.seq = seq;
            set.time_ns = tick.deadline_ns;
            for (i, w) in &mut self.to_experts {
                let f = w.input();
                f.data.copy_from_slice(&set.frames[*i]);
                f.seq = seq;
                f.time_ns = tick.deadline_ns;
                w.publish();
            }
            self.to_policy.publish();
            stats.sets += 1;
            stats
                .capture_ns
                .record(clock.now_ns().saturating_sub(began));
        }
        stats
    }
}

/// A deliberately stalled expert, for fault-injection tests and demos: from `after_ns` (on
/// the run's clock, relative to start) the expert stops publishing.
#[derive(Debug, Clone, Copy)]
pub struct StallAfter {
    /// Time after the run's start, ns.
    pub after_ns: u64,
}

/// One expert on its own thread.
pub struct ExpertWorker {
    /// What the report calls it: `index:kind`.
    pub name: String,
    /// The expert model.
    pub runner: ExpertRunner,
    /// Its camera's frames, from the camera thread.
    pub frames: Reader<CameraFrame>,
    /// Its outputs, to the policy thread.
    pub out: Writer<ExpertOutput>,
    /// Minimum time between runs (0: as fast as frames come).
    pub period_ns: u64,
    /// Robustness probe: σ of N(0, σ²) added to the head and embedding (0: off).
    pub perturb_sigma: f32,
    /// Seed of the robustness probe's noise (one stream per expert).
    pub seed: u64,
    /// Fault injection: stop publishing from a time on; None: off.
    pub stall: Option<StallAfter>,
    /// Optional record of every published output (`midmoe eval`); None: off.
    pub record: Option<ExpertRecorder>,
    /// Emulated latency (lockstep): an output is published this long after its run began.
    pub latency_ns: u64,
}

/// What an expert thread measured, handed back when it stops.
#[derive(Debug)]
pub struct ExpertStats {
    /// The expert's name (from [`ExpertWorker::name`]).
    pub name: String,
    /// Outputs published.
    pub runs: u64,
    /// Frames the model failed on: nothing published.
    pub errors: u64,
    /// Per published output: model run, perturbation and publish, ns.
    pub run_ns: LatencyRecorder,
    /// The record of published outputs, if one was attached.
    pub record: Option<ExpertRecorder>,
}

impl ExpertWorker {
    /// Runs the expert on each new frame, at most once per `period_ns`, until `stop` is
    /// set. `start_ns` is the run's start (for [`StallAfter`]); `runs` is set to the outputs
    /// published so far; `capacity` sizes the latency recorder.
    pub fn run(
        mut self,
        clock: &dyn Clock,
        start_ns: u64,
        stop: &AtomicBool,
        runs: &AtomicU64,
        capacity: usize,
    ) -> ExpertStats {
        let mut stats = ExpertStats {
            name: std::mem::take(&mut self.name),
            runs: 0,
            errors: 0,
            run_ns: LatencyRecorder::with_capacity(capacity),
            record: self.record.take(),
        };
        let mut noise = GaussianNoise::new(self.seed);
        let mut eps = vec![
            0.0f32;
            self.out
                .input()
                .embed
                .len()
                .max(self.out.input().head.len())
        ];
        let mut last_frame = 0;
        let mut next_run = clock.now_ns();
        let mut seq = 0;
        while !stop.load(Ordering::Relaxed) {
            let now = clock.now_ns();
            if let Some(s) = self.stall
                && now.saturating_sub(start_ns) >= s.after_ns
            {
                clock.sleep_until(now + 5_000_000);
                continue;
            }
            if now < next_run {
                clock.sleep_until(next_run);
                continue;
            }
            self.frames.update();
            let f = self.frames.output();
            if f.seq == 0 || f.seq == last_frame {
                // No new frame: look again in a millisecond.
                clock.sleep_until(now + 1_000_000);
                continue;
            }
            last_frame = f.seq;
            let obs_time = f.time_ns;
            let frame = Frame {
                data: &f.data,
                height: f.height,
                width: f.width,
            };
            let began = clock.now_ns();
            if self.runner.run(&frame).is_err() {
                stats.errors += 1;
                continue;
            }
            let out = self.out.input();
            out.head.copy_from_slice(self.runner.head_output());
            out.embed.copy_from_slice(self.runner.embed());
            if self.perturb_sigma > 0.0 {
                perturb(&mut noise, &mut eps, self.perturb_sigma, &mut out.head);
                perturb(&mut noise, &mut eps, self.perturb_sigma, &mut out.embed);
            }
            seq += 1;
            out.seq = seq;
            out.obs_time_ns = obs_time;
            // Lockstep: the output is out once the expert's latency has passed.
            clock.sleep_until(began + self.latency_ns);
            let out = self.out.input();
            if let Some(r) = &mut stats.record {
                r.record(obs_time, clock.now_ns(), &out.head);
            }
            self.out.publish();
            let done = clock.now_ns();
            stats.run_ns.record(done.saturating_sub(began));
            stats.runs += 1;
            runs.store(stats.runs, Ordering::Release);
            next_run = began + self.period_ns;
        }
        stats
    }
}

/// x += σ·ε, ε ~ N(0, 1) from the seeded generator (the seed's Robustness Index noise).
pub fn perturb(noise: &mut GaussianNoise, eps: &mut [f32], sigma: f32, x: &mut [f32]) {
    let eps = &mut eps[..x.len()];
    noise.fill(eps);
    for (v, e) in x.iter_mut().zip(eps.iter()) {
        *v += sigma * e;
    }
}
