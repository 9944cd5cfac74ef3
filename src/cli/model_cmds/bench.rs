//! `midmoe bench`: per-module latency on the CPU kernels or the WGSL backend
//! ([`models::bench`]), and with `--per-kernel` the GPU time of each op kind from timestamp
//! queries; with `--system`, the whole run time per component (`bench_system`). This file
//! parses, prints and writes the files.

use std::path::PathBuf;

use clap::Args;
use midmoe_plot::{LatencyRow, latency_chart_png};
use models::bench::{BenchOptions, BenchReport};
use models::tuning::Selection;

use super::bench_system::{DEFAULT_DURATION_S, SystemBench, bench_system};
use super::{Backend, ModelArgs};
use crate::cli::CliError;
use crate::cli::kernel_choice::KernelArgs;
use crate::cli::output::{check_output, png_result, write_json};

#[derive(Debug, Args)]
pub struct BenchArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[arg(long, value_enum, default_value_t = Backend::Auto)]
    backend: Backend,
    /// Timed runs per module (after 2 warm-up runs).
    #[arg(long, default_value_t = 20, conflicts_with = "system")]
    runs: usize,
    /// Also write the figures as JSON.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Also draw the figures as a PNG bar chart (p50 / p99 / max per module, log-scale ms).
    #[arg(long, value_name = "FILE")]
    png: Option<PathBuf>,
    /// On wgpu: the GPU time of each op kind per module (timestamp queries).
    #[arg(long, conflicts_with = "system")]
    per_kernel: bool,
    /// The whole run time instead of single modules: synthetic cameras, the experts, the
    /// policy, the control loop and simulated buses, reported per component from the run's
    /// telemetry.
    #[arg(long)]
    system: bool,
    /// With --system: seconds to run [default: 10].
    #[arg(
        long,
        requires = "system",
        value_name = "S",
        allow_negative_numbers = true
    )]
    duration: Option<f64>,
    #[command(flatten)]
    kernels: KernelArgs,
}

/// The kernels' threads: the caller and one helper unless `MIDMOE_THREADS=1`.
fn threads() -> usize {
    if std::env::var_os("MIDMOE_THREADS").is_some_and(|v| v == "1") {
        1
    } else {
        2
    }
}

/// Per-module latency (p50, p99, max) over repeated runs after warm-up; with `--system`,
/// per component of a whole run.
pub fn bench(args: BenchArgs) -> Result<(), CliError> {
    if args.system {
        return bench_system(&SystemBench {
            model: args.model.model.as_deref(),
            weights: args.model.weights.as_deref(),
            backend: args.backend,
            duration_s: args.duration.unwrap_or(DEFAULT_DURATION_S),
            json: args.json.as_deref(),
            png: args.png.as_deref(),
            threads: threads(),
        });
    }
    if let Some(p) = &args.json {
        check_output("--json", p)?;
    }
    if let Some(p) = &args.png {
        check_output("--png", p)?;
    }
    let choice = args.backend.choose()?;
    println!("backend: {choice}");
    let (cfg, ws) = args.model.load()?;
    let kernels = args
        .kernels
        .policy()?
        .begin(&format!("{cfg:?}"), Selection::Measure)?;
    let options = BenchOptions {
        runs: args.runs,
        per_kernel: args.per_kernel,
        // Auto promised a working backend: a module failing on wgpu goes back to the CPU.
        cpu_fallback: args.backend == Backend::Auto,
        threads: threads(),
    };
    let on_fallback = |module: &str, e: &models::bench::ModuleError| {
        eprintln!("{module}: on wgpu: {e}; timing it on the CPU instead");
    };
    let report = models::bench::bench(&cfg, &ws, &choice, options, kernels.tuning(), on_fallback)
        .map_err(CliError::Bench)?;
    println!("{}", kernels.finish()?);
    for line in models::tuning::describe(&kernels.tuning().choices()) {
        println!("  {line}");
    }
    print_report(&args, &report)?;
    let failed = report.failures();
    if failed.is_empty() {
        Ok(())
    } else {
        Err(CliError::Argument(format!(
            "on wgpu: {}",
            failed.join("; ")
        )))
    }
}

fn print_report(args: &BenchArgs, report: &BenchReport) -> Result<(), CliError> {
    let BenchReport {
        model,
        backend,
        options,
        rows,
        ..
    } = report;
    let (threads, runs) = (options.threads, options.runs);
    println!("model {model}, backend {backend}, {threads} CPU threads, {runs} runs after warm-up");
    println!(
        "{:<18} {:>8} {:>10} {:>10} {:>10}",
        "module", "backend", "p50 ms", "p99 ms", "max ms"
    );
    for r in rows {
        match &r.stats {
            Ok(q) => println!(
                "{:<18} {:>8} {:>10.3} {:>10.3} {:>10.3}",
                r.name, r.backend, q.p50_ms, q.p99_ms, q.max_ms
            ),
            Err(e) => println!("{:<18} {:>8} failed: {e}", r.name, r.backend),
        }
    }
    if args.per_kernel {
        print_per_kernel(rows);
    }
    if let Some(path) = &args.json {
        write_json("--json", path, &report.json())?;
    }
    if let Some(path) = &args.png {
        let timed: Vec<LatencyRow<'_>> = rows
            .iter()
            .filter_map(|r| {
                let q = r.stats.as_ref().ok()?;
                Some(LatencyRow {
                    name: &r.name,
                    p50_ms: q.p50_ms,
                    p99_ms: q.p99_ms,
                    max_ms: q.max_ms,
                    samples_ms: &[],
                })
            })
            .collect();
        let title = format!("midmoe bench {model} {backend} {runs} runs");
        png_result("--png", path, latency_chart_png(path, &title, &timed))?;
    }
    Ok(())
}

fn print_per_kernel(rows: &[models::bench::ModuleRow]) {
    println!();
    println!(
        "{:<18} {:<14} {:>10} {:>7}",
        "module", "op kind", "GPU ms", "share"
    );
    for r in rows {
        match &r.per_kernel {
            None => println!("{:<18} (on the CPU: no kernel timing)", r.name),
            Some(Err(e)) => println!("{:<18} {e}", r.name),
            Some(Ok(kinds)) => {
                let total: f64 = kinds.values().sum();
                for (kind, ms) in kinds {
                    println!(
                        "{:<18} {kind:<14} {ms:>10.3} {:>6.1}%",
                        r.name,
                        100.0 * ms / total.max(1e-12)
                    );
                }
                println!("{:<18} {:<14} {total:>10.3}", r.name, "total");
            }
        }
    }
}
