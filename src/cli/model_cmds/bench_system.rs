//! `midmoe bench --system`: the whole run time (synthetic cameras, the experts, the policy,
//! the control loop, simulated buses) for a few seconds, reported per component from the
//! run's own telemetry: p50 / p99 / max of each expert, the trunks, the encoder, one DDIM
//! step, the whole policy, the control tick (wall and CPU), each arm's bus cycle and the
//! chunk age — as a table, JSON and a PNG bar chart.
//!
//! The run report keeps quantiles, not samples (its recorders are summarised when the
//! threads stop, so the hot path never grows a buffer), so the PNG is a p50/p99/max bar
//! chart per component rather than a histogram.

use std::ffi::OsString;
use std::path::Path;

use clap::Parser;
use runtime::telemetry::{P3, RunReport};

use super::Backend;
use super::latency_chart::{Component, write_json_atomically, write_latency_chart};
use crate::cli::CliError;
use crate::cli::run::{RunArgs, run_report};

/// The default length of a system run, seconds.
pub const DEFAULT_DURATION_S: f64 = 10.0;

/// What `bench --system` needs from `midmoe bench`'s arguments.
pub struct SystemBench<'a> {
    pub model: &'a str,
    pub weights: Option<&'a Path>,
    pub backend: Backend,
    pub duration_s: f64,
    pub json: Option<&'a Path>,
    pub png: Option<&'a Path>,
    pub threads: usize,
}

/// `midmoe run`'s own arguments, parsed from the words `bench --system` passes on, so the
/// system runs exactly as `midmoe run` runs it.
#[derive(Debug, Parser)]
struct RunCommandLine {
    #[command(flatten)]
    run: RunArgs,
}

/// Refuses a duration a run cannot have, naming the flag.
pub fn check_duration(duration_s: f64) -> Result<(), CliError> {
    if duration_s.is_finite() && duration_s > 0.0 {
        Ok(())
    } else {
        Err(CliError::Argument(format!(
            "--duration must be a positive number of seconds, got {duration_s}"
        )))
    }
}

/// Refuses, before anything runs, an output path that cannot be written: a missing
/// directory or a directory in the file's place.
pub fn check_output(flag: &str, path: &Path) -> Result<(), CliError> {
    if path.is_dir() {
        return Err(CliError::Argument(format!(
            "{flag} {}: is a directory",
            path.display()
        )));
    }
    match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) if !dir.is_dir() => Err(CliError::Argument(format!(
            "{flag} {}: directory {} does not exist",
            path.display(),
            dir.display()
        ))),
        _ => Ok(()),
    }
}

fn backend_word(b: Backend) -> &'static str {
    match b {
        Backend::Auto => "auto",
        Backend::Cpu => "cpu",
        Backend::Wgpu => "wgpu",
    }
}

/// The run's components, in the order the table prints them (all in ms).
pub fn components(r: &RunReport) -> Vec<Component> {
    let samples = |name: &str| r.samples_ms.get(name).cloned().unwrap_or_default();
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
    let mut out: Vec<Component> = r
        .experts
        .iter()
        .map(|(name, e)| from_ms(format!("expert.{name}"), &e.ms))
        .collect();
    out.push(from_ms("trunks".into(), &r.trunks_ms));
    out.push(from_ms("encoder_fusion_kv".into(), &r.encoder_ms));
    out.push(from_ms("ddim_step".into(), &r.ddim_step_ms));
    out.push(from_ms("policy".into(), &r.policy_ms));
    out.push(from_us("control_tick_wall", &r.control_tick_us));
    out.push(from_us("control_tick_cpu", &r.control_tick_cpu_us));
    for a in &r.arms {
        out.push(from_ms(format!("bus_cycle.{}", a.name), &a.bus_cycle_ms));
    }
    out.push(from_ms("chunk_age".into(), &r.chunk_age_ms));
    out
}

/// Runs the system and reports it.
pub fn bench_system(b: &SystemBench<'_>) -> Result<(), CliError> {
    check_duration(b.duration_s)?;
    if let Some(p) = b.json {
        check_output("--json", p)?;
    }
    if let Some(p) = b.png {
        check_output("--png", p)?;
    }
    let mut words: Vec<OsString> = vec![
        "midmoe bench --system".into(),
        "--model".into(),
        b.model.into(),
        "--duration".into(),
        b.duration_s.to_string().into(),
        "--backend".into(),
        backend_word(b.backend).into(),
    ];
    if let Some(w) = b.weights {
        words.push("--weights".into());
        words.push(w.as_os_str().to_owned());
    }
    let run = RunCommandLine::try_parse_from(words)
        .map_err(|e| CliError::Argument(format!("bench --system: {e}")))?
        .run;
    let report = run_report(run)?.0.report;
    let rows = components(&report);
    println!(
        "system bench: model {}, backend {}, {} CPU threads, {:.1} s at {} Hz: {} ticks ({} missed), {} chunks",
        report.model,
        report.backend,
        b.threads,
        report.duration_s,
        report.rate_hz,
        report.ticks,
        report.missed_ticks,
        report.chunks
    );
    println!(
        "{:<24} {:>10} {:>10} {:>10}",
        "component", "p50 ms", "p99 ms", "max ms"
    );
    for c in &rows {
        println!(
            "{:<24} {:>10.3} {:>10.3} {:>10.3}",
            c.name, c.p50_ms, c.p99_ms, c.max_ms
        );
    }
    if let Some(path) = b.json {
        let modules: serde_json::Map<String, serde_json::Value> =
            rows.iter().map(|c| (c.name.clone(), c.json())).collect();
        let doc = serde_json::json!({
            "modules": modules,
            "backend": report.backend,
            "threads": b.threads,
            "model": report.model,
            "system": {
                "duration_s": report.duration_s,
                "rate_hz": report.rate_hz,
                "ticks": report.ticks,
                "missed_ticks": report.missed_ticks,
                "chunks": report.chunks,
                "chunks_starved": report.chunks_starved,
            },
        });
        write_json_atomically("--json", path, &doc)?;
        println!("json: {}", path.display());
    }
    if let Some(path) = b.png {
        let title = format!(
            "midmoe system {} {} {:.0} s",
            report.model, report.backend, report.duration_s
        );
        write_latency_chart(path, &title, &rows)?;
        println!(
            "png: {} (p50/p99/max bars over each component's latency histogram)",
            path.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::telemetry::{ArmReport, ExpertReport};
    use std::path::PathBuf;

    fn missing_dir_file() -> PathBuf {
        std::env::temp_dir()
            .join(format!("midmoe-no-such-dir-{}", std::process::id()))
            .join("f.json")
    }

    #[test]
    fn duration_must_be_positive_and_finite() {
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(check_duration(bad).is_err(), "{bad}");
        }
        assert!(check_duration(0.5).is_ok());
    }

    #[test]
    fn outputs_in_missing_directories_or_on_directories_are_refused() {
        let e = check_output("--json", &missing_dir_file()).unwrap_err();
        assert!(e.to_string().contains("does not exist"), "{e}");
        let e = check_output("--png", &std::env::temp_dir()).unwrap_err();
        assert!(e.to_string().contains("is a directory"), "{e}");
        assert!(check_output("--json", Path::new("relative.json")).is_ok());
    }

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
        let c = components(&r);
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
