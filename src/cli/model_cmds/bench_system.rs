//! `midmoe bench --system`: the whole run time (synthetic cameras, the experts, the policy,
//! the control loop, simulated buses) for a few seconds, reported per component from the
//! run's own telemetry: p50 / p99 / max of each expert, the trunks, the encoder, one DDIM
//! step, the whole policy, the control tick (wall and CPU), each arm's bus cycle and the
//! chunk age — as a table, JSON and a PNG bar chart.
//!
//! The run report keeps quantiles, not samples (its recorders are summarised when the
//! threads stop, so the hot path never grows a buffer), so the PNG is a p50/p99/max bar
//! chart per component rather than a histogram.

use std::path::Path;

use midmoe_plot::{LatencyRow, latency_chart_png};
use runtime::launch::{BusSpec, WeightsOrigin};
use runtime::observe::CameraSource;
use runtime::session::{PolicySource, Rig, RunSpec, Session};
use runtime::system::SystemConfig;
use runtime::telemetry::Component;

use crate::cli::Backend;
use crate::cli::CliError;
use crate::cli::output::{check_output, png_result, write_json};
use crate::cli::run::SYNTHETIC_CAMERA_SIZE;

/// The default length of a system run, seconds.
pub const DEFAULT_DURATION_S: f64 = 10.0;

/// What `bench --system` needs from `midmoe bench`'s arguments.
pub struct SystemBench<'a> {
    pub model: Option<&'a str>,
    pub weights: Option<&'a Path>,
    pub backend: Backend,
    pub duration_s: f64,
    pub json: Option<&'a Path>,
    pub png: Option<&'a Path>,
    pub threads: usize,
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

/// The JSON figures of one component in `midmoe bench --json`.
fn component_json(c: &Component) -> serde_json::Value {
    serde_json::json!({"p50_ms": c.p50_ms, "p99_ms": c.p99_ms, "max_ms": c.max_ms})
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
    // The system on the simulated servo bus, never the world: `midmoe run --sim-bus`.
    let loaded = crate::cli::load_model(b.model, b.weights)?;
    let origin = match b.weights {
        Some(path) if loaded.provenance.policy_trained() => {
            WeightsOrigin::Checkpoint(path.to_owned())
        }
        Some(path) => WeightsOrigin::Untrained(path.to_owned()),
        None => WeightsOrigin::Seeded,
    };
    let rig = Rig::Devices {
        buses: vec![BusSpec::Sim, BusSpec::Sim],
        cameras: CameraSource::Synthetic,
        camera_size: SYNTHETIC_CAMERA_SIZE,
    };
    let policy = PolicySource {
        cfg: loaded.config,
        weights: &loaded.weights,
        origin,
    };
    let spec = RunSpec {
        system: SystemConfig {
            duration_s: b.duration_s,
            ..SystemConfig::default()
        },
        backend: b.backend.pref(),
        ..RunSpec::new(rig, policy)
    };
    let session = Session::start(spec)?;
    for line in session.notes() {
        println!("{line}");
    }
    let report = session.run()?.run.report;
    let rows = report.components();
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
        let modules: serde_json::Map<String, serde_json::Value> = rows
            .iter()
            .map(|c| (c.name.clone(), component_json(c)))
            .collect();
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
        write_json("--json", path, &doc)?;
        println!("json: {}", path.display());
    }
    if let Some(path) = b.png {
        let title = format!(
            "midmoe system {} {} {:.0} s",
            report.model, report.backend, report.duration_s
        );
        let chart: Vec<LatencyRow<'_>> = rows
            .iter()
            .map(|c| LatencyRow {
                name: &c.name,
                p50_ms: c.p50_ms,
                p99_ms: c.p99_ms,
                max_ms: c.max_ms,
                samples_ms: &c.samples_ms,
            })
            .collect();
        png_result("--png", path, latency_chart_png(path, &title, &chart))?;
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
}
