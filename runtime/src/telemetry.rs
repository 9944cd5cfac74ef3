//! The run report: latency percentiles per stage, missed ticks, jitter, staleness, safety
//! interventions, bus errors. Every recorder is preallocated and owned by the thread that
//! records into it; the threads hand their recorders back when they stop, and only then is
//! anything sorted, summarised or serialised.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use crate::latency::{LatencyRecorder, Summary};

/// p50 / p99 / max.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct P3 {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

/// p50 / p99 / p99.9 / max.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct P4 {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest.
    pub max: f64,
}

/// p50 / p99.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct P2 {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
}

/// p50 / max.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct P50Max {
    /// Median.
    pub p50: f64,
    /// Largest.
    pub max: f64,
}

impl From<Summary> for P3 {
    fn from(s: Summary) -> Self {
        Self {
            p50: s.p50,
            p99: s.p99,
            max: s.max,
        }
    }
}

impl From<Summary> for P4 {
    fn from(s: Summary) -> Self {
        Self {
            p50: s.p50,
            p99: s.p99,
            p999: s.p999,
            max: s.max,
        }
    }
}

impl From<Summary> for P2 {
    fn from(s: Summary) -> Self {
        Self {
            p50: s.p50,
            p99: s.p99,
        }
    }
}

impl From<Summary> for P50Max {
    fn from(s: Summary) -> Self {
        Self {
            p50: s.p50,
            max: s.max,
        }
    }
}

/// One expert's figures.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ExpertReport {
    /// Time per run (preprocessing + the ResNet + heads), ms.
    pub ms: P3,
    /// How old its output was when the policy used it (policy observation time − the
    /// expert's observation time), ms; a masked use counts with its age.
    pub staleness_ms: P50Max,
    /// Times the expert ran.
    pub runs: u64,
    /// Policy inferences that masked this expert (too stale, or none yet).
    pub masked: u64,
}

/// One arm's figures.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ArmReport {
    /// The arm's name, from its description.
    pub name: String,
    /// Ticks that wrote goals to the bus.
    pub writes: u64,
    /// Ticks whose state read failed.
    pub failed_reads: u64,
    /// Ticks before the policy's first chunk: the arm held its start pose.
    pub warmup_ticks: u64,
    /// Bus faults seen on this arm, recovered by a retry or not.
    pub bus_errors: u64,
    /// Transaction attempts the driver repeated.
    pub retries: u64,
    /// Ticks with no new command because the bus thread was still busy with the last one.
    pub bus_behind: u64,
    /// Goal writes issued while the reads were failing (bounded by the safety layer's
    /// `max_failed_reads`).
    pub max_writes_while_failing: u64,
    /// The safety layer's mode at the end.
    pub final_mode: String,
    /// Bus cycle (write + read) time, ms.
    pub bus_cycle_ms: P3,
}

/// Real-time settings applied to the control thread.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RtReport {
    /// The SCHED_FIFO priority it got, if any.
    pub sched_fifo: Option<u8>,
    /// The CPU it was pinned to, if any.
    pub cpu: Option<usize>,
    /// Whether the process's memory was locked (`mlockall`).
    pub mlockall: bool,
    /// Why something requested was not applied.
    pub warning: Option<String>,
}

/// Everything `midmoe run --report FILE` writes (each field is documented in the README).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RunReport {
    /// The model config's name.
    pub model: String,
    /// The backend that ran the policy (`cpu` today).
    pub backend: String,
    /// Wall time of the run, s.
    pub duration_s: f64,
    /// The control rate, Hz.
    pub rate_hz: f64,
    /// Control ticks run.
    pub ticks: u64,
    /// Ticks skipped by the overrun policy.
    pub missed_ticks: u64,
    /// Wake-up lateness of the control thread against its absolute deadlines, µs.
    pub tick_jitter_us: P4,
    /// The same measured by a bare `clock_nanosleep` loop in the same run (the peer).
    pub bare_loop_jitter_us: P4,
    /// Wall time of one control tick's work (read state, chunk playback, safety, publish), µs.
    pub control_tick_us: P3,
    /// CPU time of the same, µs.
    pub control_tick_cpu_us: P3,
    /// One whole policy inference (observation + DDIM loop), ms.
    pub policy_ms: P3,
    /// The camera trunks, the rest of the observation (encoder, fusion, K/V), one DDIM step, ms.
    pub trunks_ms: P3,
    /// The rest of the observation (token projections, encoder, fusion, K/V), ms.
    pub encoder_ms: P3,
    /// One denoising step, ms.
    pub ddim_step_ms: P3,
    /// Chunks the policy published (one per inference).
    pub chunks_published: u64,
    /// Chunks taken by the control loop (fewer than published when two land between ticks).
    pub chunks: u64,
    /// Control ticks with no chunk covering the time (the arm holds).
    pub chunks_starved: u64,
    /// Age of the chunk in use when a tick sampled it (now − its observation time), ms.
    pub chunk_age_ms: P3,
    /// Per expert, keyed by its name.
    pub experts: BTreeMap<String, ExpertReport>,
    /// Safety interventions in all (ticks × kinds).
    pub safety_interventions: u64,
    /// Safety interventions per kind, keyed by
    /// [`Intervention::name`](crate::safety::Intervention::name).
    pub safety_by_kind: BTreeMap<String, u64>,
    /// Bus faults on every arm, recovered by a retry or not.
    pub bus_errors: u64,
    /// Per arm.
    pub arms: Vec<ArmReport>,
    /// Heap allocations by the run's own threads (camera, experts, policy, control, bus)
    /// between the end of warm-up and the end of the run (`null` when the counting allocator
    /// is not installed).
    pub allocations_after_start: Option<u64>,
    /// The real-time setup the control thread got.
    pub rt: RtReport,
    /// Robustness probe: σ of the Gaussian noise added to the expert outputs (0 = off).
    pub perturb_sigma: f32,
    /// Every kept sample per component, ms, for histograms (`midmoe bench --system --png`);
    /// not in the JSON. Keys: `expert.<name>`, `trunks`, `encoder_fusion_kv`, `ddim_step`,
    /// `policy`, `control_tick_wall`, `control_tick_cpu`, `bus_cycle.<arm>`, `chunk_age`.
    #[serde(skip)]
    pub samples_ms: BTreeMap<String, Vec<f64>>,
}

/// `recorder`'s kept samples, ns → ms.
pub fn samples_ms(r: &LatencyRecorder) -> Vec<f64> {
    r.samples().iter().map(|&ns| ns as f64 * 1e-6).collect()
}

/// `recorder`'s percentiles scaled from ns to ms.
pub fn ms(r: &LatencyRecorder) -> Summary {
    r.summary(1e-6)
}

/// `recorder`'s percentiles scaled from ns to µs.
pub fn us(r: &LatencyRecorder) -> Summary {
    r.summary(1e-3)
}

/// One component of a run in ms, as `midmoe bench --system` reports it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Component {
    /// Its name: `expert.<name>`, `trunks`, … (the keys of [`RunReport::samples_ms`]).
    pub name: String,
    /// Median, ms.
    pub p50_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
    /// Largest, ms.
    pub max_ms: f64,
    /// Every kept sample, ms (empty when the report kept none for it).
    pub samples_ms: Vec<f64>,
}

impl RunReport {
    /// The run's components in table order (experts, trunks, encoder, DDIM step, policy,
    /// control tick wall and CPU, each arm's bus cycle, chunk age), µs figures turned into ms.
    pub fn components(&self) -> Vec<Component> {
        let samples = |name: &str| self.samples_ms.get(name).cloned().unwrap_or_default();
        let from_ms = |name: String, p: &P3| Component {
            samples_ms: samples(&name),
            name,
            p50_ms: p.p50,
            p99_ms: p.p99,
            max_ms: p.max,
        };
        let from_us = |name: &str, p: &P3| Component {
            name: name.to_owned(),
            p50_ms: p.p50 * 1e-3,
            p99_ms: p.p99 * 1e-3,
            max_ms: p.max * 1e-3,
            samples_ms: samples(name),
        };
        let mut out: Vec<Component> = self
            .experts
            .iter()
            .map(|(name, e)| from_ms(format!("expert.{name}"), &e.ms))
            .collect();
        out.push(from_ms("trunks".into(), &self.trunks_ms));
        out.push(from_ms("encoder_fusion_kv".into(), &self.encoder_ms));
        out.push(from_ms("ddim_step".into(), &self.ddim_step_ms));
        out.push(from_ms("policy".into(), &self.policy_ms));
        out.push(from_us("control_tick_wall", &self.control_tick_us));
        out.push(from_us("control_tick_cpu", &self.control_tick_cpu_us));
        for a in &self.arms {
            out.push(from_ms(format!("bus_cycle.{}", a.name), &a.bus_cycle_ms));
        }
        out.push(from_ms("chunk_age".into(), &self.chunk_age_ms));
        out
    }

    /// The table printed at the end of a run.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "midmoe run: model {}, backend {}, {:.1} s at {} Hz",
            self.model, self.backend, self.duration_s, self.rate_hz
        );
        let _ = writeln!(
            s,
            "ticks {} (missed {}), chunks {} (starved ticks {}), safety interventions {}, bus errors {}, allocations after start {}",
            self.ticks,
            self.missed_ticks,
            self.chunks,
            self.chunks_starved,
            self.safety_interventions,
            self.bus_errors,
            self.allocations_after_start
                .map_or("not counted".to_owned(), |n| n.to_string())
        );
        let _ = writeln!(
            s,
            "  {:<28} {:>9} {:>9} {:>9} {:>9}",
            "", "p50", "p99", "p99.9", "max"
        );
        let mut row4 = |name: &str, p: &P4| {
            let _ = writeln!(
                s,
                "  {name:<28} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
                p.p50, p.p99, p.p999, p.max
            );
        };
        row4("tick jitter µs", &self.tick_jitter_us);
        row4("bare sleep-loop jitter µs", &self.bare_loop_jitter_us);
        let mut row3 = |name: &str, p: &P3| {
            let _ = writeln!(
                s,
                "  {name:<28} {:>9.2} {:>9.2} {:>9} {:>9.2}",
                p.p50, p.p99, "", p.max
            );
        };
        row3("control tick µs", &self.control_tick_us);
        row3("control tick CPU µs", &self.control_tick_cpu_us);
        row3("policy ms", &self.policy_ms);
        row3("  trunks ms", &self.trunks_ms);
        row3("  encoder+fusion+K/V ms", &self.encoder_ms);
        row3("  DDIM step ms", &self.ddim_step_ms);
        row3("chunk age ms", &self.chunk_age_ms);
        for a in &self.arms {
            row3(&format!("bus cycle ms ({})", a.name), &a.bus_cycle_ms);
        }
        for (name, e) in &self.experts {
            let _ = writeln!(
                s,
                "  expert {name:<21} {:>9.2} {:>9.2} ms; staleness p50 {:.1} max {:.1} ms; {} runs, masked {}",
                e.ms.p50, e.ms.p99, e.staleness_ms.p50, e.staleness_ms.max, e.runs, e.masked
            );
        }
        for a in &self.arms {
            let _ = writeln!(
                s,
                "  arm {}: {} writes, {} failed reads, {} ticks waiting on the bus, final mode {}",
                a.name, a.writes, a.failed_reads, a.bus_behind, a.final_mode
            );
        }
        for (kind, n) in self.safety_by_kind.iter().filter(|(_, n)| **n > 0) {
            let _ = writeln!(s, "  safety {kind}: {n}");
        }
        if let Some(w) = &self.rt.warning {
            let _ = writeln!(s, "  real time: {w}");
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every component of the report, µs figures turned into ms.
    #[test]
    fn components_cover_the_report_in_ms() {
        let p = |a: f64| P3 {
            p50: a,
            p99: 2.0 * a,
            max: 3.0 * a,
        };
        let mut r = RunReport {
            control_tick_us: p(100.0),
            control_tick_cpu_us: p(50.0),
            policy_ms: p(10.0),
            trunks_ms: p(1.0),
            encoder_ms: p(2.0),
            ddim_step_ms: p(0.5),
            chunk_age_ms: p(20.0),
            ..RunReport::default()
        };
        r.experts.insert(
            "bbox".into(),
            ExpertReport {
                ms: p(4.0),
                ..ExpertReport::default()
            },
        );
        for name in ["left", "right"] {
            r.arms.push(ArmReport {
                name: name.into(),
                bus_cycle_ms: p(2.5),
                ..ArmReport::default()
            });
        }
        r.samples_ms.insert("policy".into(), vec![9.0, 10.0, 31.0]);
        let c = r.components();
        assert_eq!(c[4].samples_ms, [9.0, 10.0, 31.0], "the policy's samples");
        assert!(c[0].samples_ms.is_empty());
        let names: Vec<&str> = c.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "expert.bbox",
                "trunks",
                "encoder_fusion_kv",
                "ddim_step",
                "policy",
                "control_tick_wall",
                "control_tick_cpu",
                "bus_cycle.left",
                "bus_cycle.right",
                "chunk_age"
            ]
        );
        let wall = &c[5];
        assert_eq!((wall.p50_ms, wall.p99_ms, wall.max_ms), (0.1, 0.2, 0.3));
        assert_eq!(c[0].max_ms, 12.0);
    }
}
