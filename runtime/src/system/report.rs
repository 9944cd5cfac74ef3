//! The run report, built from what the threads handed back after every one of them has
//! stopped (nothing here runs on a hot path).

use std::collections::BTreeMap;

use super::RunLabels;
use super::record::Recording;
use super::threads::Joined;
use crate::latency::LatencyRecorder;
use crate::telemetry::{ArmReport, ExpertReport, RtReport, RunReport, ms, samples_ms, us};

/// The report of a finished run and, when recorded, its record.
pub(super) fn build_report(
    labels: &RunLabels,
    rate_hz: f64,
    perturb_sigma: f32,
    period_ns: u64,
    mut j: Joined,
) -> (RunReport, Option<Recording>) {
    let (ctl, timing, policy) = (&j.control, &j.timing, &j.policy);
    let mut report = RunReport {
        model: labels.model.clone(),
        backend: labels.backend.clone(),
        duration_s: (j.end_ns - j.start_ns) as f64 * 1e-9,
        rate_hz,
        ticks: timing.ticks,
        missed_ticks: timing.missed_ticks,
        tick_jitter_us: us(&timing.jitter_ns).into(),
        bare_loop_jitter_us: us(&j.bare_loop).into(),
        control_tick_us: us(&timing.tick_ns).into(),
        control_tick_cpu_us: us(&timing.tick_cpu_ns).into(),
        policy_ms: ms(&policy.policy_ns).into(),
        trunks_ms: ms(&policy.trunks_ns).into(),
        encoder_ms: ms(&policy.encoder_ns).into(),
        ddim_step_ms: ms(&policy.ddim_step_ns).into(),
        chunks_published: policy.inferences,
        chunks: ctl.stats.chunks,
        chunks_starved: ctl.stats.starved,
        chunk_age_ms: ms(&ctl.stats.chunk_age_ns).into(),
        experts: BTreeMap::new(),
        safety_interventions: 0,
        safety_by_kind: BTreeMap::new(),
        bus_errors: j.buses.iter().map(|b| b.bus_errors).sum(),
        arms: Vec::new(),
        allocations_after_start: j.allocations_after_start,
        rt: RtReport {
            sched_fifo: j.rt.fifo.as_ref().ok().copied(),
            cpu: j.rt.affinity.as_ref().ok().copied(),
            mlockall: j.rt.mlockall.is_ok(),
            warning: j.rt.warning(),
        },
        perturb_sigma,
        samples_ms: BTreeMap::new(),
    };
    // Raw samples for histograms.
    let mut samples = |name: String, r: &LatencyRecorder| {
        report.samples_ms.insert(name, samples_ms(r));
    };
    for e in &j.experts {
        samples(format!("expert.{}", e.name), &e.run_ns);
    }
    samples("trunks".into(), &policy.trunks_ns);
    samples("encoder_fusion_kv".into(), &policy.encoder_ns);
    samples("ddim_step".into(), &policy.ddim_step_ns);
    samples("policy".into(), &policy.policy_ns);
    samples("control_tick_wall".into(), &timing.tick_ns);
    samples("control_tick_cpu".into(), &timing.tick_cpu_ns);
    samples("chunk_age".into(), &ctl.stats.chunk_age_ns);
    for (port, b) in ctl.arms.iter().zip(&j.buses) {
        samples(format!("bus_cycle.{}", port.name), &b.cycle_ns);
    }
    for (idx, e) in j.experts.iter().enumerate() {
        report.experts.insert(
            e.name.clone(),
            ExpertReport {
                ms: ms(&e.run_ns).into(),
                staleness_ms: ms(&policy.staleness_ns[idx]).into(),
                runs: e.runs,
                masked: policy.masked[idx],
            },
        );
    }
    for (port, b) in ctl.arms.iter().zip(&j.buses) {
        for (kind, n) in port.safety.interventions().iter() {
            *report.safety_by_kind.entry(kind.to_string()).or_default() += n;
            report.safety_interventions += n;
        }
        report.arms.push(ArmReport {
            name: port.name.clone(),
            writes: port.writes,
            failed_reads: port.failed_reads,
            bus_behind: port.bus_behind,
            warmup_ticks: port.warmup_ticks,
            bus_errors: b.bus_errors,
            retries: b.retries,
            max_writes_while_failing: port.max_writes_while_failing,
            final_mode: format!("{:?}", port.safety.state()),
            bus_cycle_ms: ms(&b.cycle_ns).into(),
        });
    }
    let recording = j.control.take_recorder().map(|ticks| Recording {
        period_ns,
        ticks,
        experts: j
            .experts
            .iter_mut()
            .filter_map(|e| e.record.take())
            .collect(),
        chunks: j.policy.record.take(),
    });
    (report, recording)
}
