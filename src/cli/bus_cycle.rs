//! `midmoe bus-cycle`: the bus layer alone, end to end:
//! the simulated arm on a pseudo-terminal (or a real bus with `--port`), opened with the
//! serial transport as a U2D2 would be, driven by 50 Hz cycles.

use std::path::PathBuf;

use clap::Args;
use firmware_bridge::driver::{Driver, DriverConfig};
use firmware_bridge::sim::{SimConfig, serve_pty};
use firmware_bridge::transport::serial::SerialTransport;
use runtime::bus_cycle::{BusCycleConfig, BusCycleReport, run_bus_cycles};
use runtime::clock::MonotonicClock;
use runtime::latency::Summary;

use super::{ArmArgs, CliError, FaultArgs, ReadMode, return_delay_units};

#[derive(Debug, Args)]
pub struct BusCycleArgs {
    #[command(flatten)]
    arm: ArmArgs,
    /// Drive a real bus on this serial device instead of the simulator. Its servos must be
    /// set up for the arm (IDs, drive modes, return delay matching --return-delay-us).
    #[arg(long, value_name = "PATH")]
    port: Option<PathBuf>,
    /// Seconds to run.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Control rate, Hz (default: the aloha-bench rig's).
    #[arg(long, default_value_t = midmoe_rig::Rig::aloha_bench().control_rate_hz())]
    rate_hz: f64,
    /// How the state is read each cycle.
    #[arg(long, value_enum, default_value_t = ReadMode::Fast)]
    read: ReadMode,
    /// The servos' Return Delay Time, µs (ALOHA sets 0; the simulator is configured to it).
    #[arg(long, default_value_t = 0)]
    return_delay_us: u32,
    /// Extra attempts for a failed read within a cycle.
    #[arg(long, default_value_t = 0)]
    retries: u8,
    #[command(flatten)]
    faults: FaultArgs,
}

pub fn run(args: BusCycleArgs) -> Result<(), CliError> {
    let arm = args.arm.load()?;
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        return Err(CliError::Argument(format!(
            "--seconds must be > 0, got {}",
            args.seconds
        )));
    }
    let delay_units = return_delay_units(args.return_delay_us)?;
    let cfg = BusCycleConfig {
        rate_hz: args.rate_hz,
        cycles: (args.seconds * args.rate_hz).round() as u64,
        mode: args.read.into(),
        ..BusCycleConfig::default()
    };

    // The simulator lives as long as the run when there is no real bus.
    let (device, sim) = match &args.port {
        Some(port) => (port.clone(), None),
        None => {
            let mut config = SimConfig::from_arm(&arm);
            config.return_delay = Some(delay_units);
            config.faults = args.faults.rates()?;
            config.seed = args.faults.seed;
            let sim = serve_pty(config, None).map_err(CliError::Sim)?;
            (sim.client_path().to_path_buf(), Some(sim))
        }
    };
    let transport = SerialTransport::open(&device, arm.baud_rate()).map_err(CliError::Transport)?;
    if let Some(warning) = transport.latency_warning() {
        eprintln!("warning: {warning}");
    }
    println!(
        "bus: {} ({}), arm '{}', {} servos at {} baud, {} Hz for {} s, {:?} sync read",
        device.display(),
        if sim.is_some() { "simulated" } else { "real" },
        arm.name(),
        arm.all_ids().len(),
        arm.baud_rate(),
        args.rate_hz,
        args.seconds,
        cfg.mode
    );
    let config = DriverConfig {
        retries: args.retries,
        return_delay_us: u16::from(delay_units) * 2,
        ..DriverConfig::default()
    };
    let driver = Driver::new(transport, config).map_err(CliError::Driver)?;
    let report = run_bus_cycles(driver, &arm, &MonotonicClock, &cfg).map_err(CliError::BusCycle)?;
    print_report(&report);
    if let Some(sim) = sim {
        let stats = sim.stop().map_err(|e| CliError::Sim(e.into()))?;
        println!(
            "simulator: {} requests, {} replies, {} dropped, {} corrupted, {} late",
            stats.requests, stats.replies, stats.dropped, stats.corrupted, stats.late
        );
    }
    Ok(())
}

fn row(name: &str, s: &Summary) {
    println!(
        "  {name:<22} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
        s.p50, s.p99, s.p999, s.max
    );
}

fn print_report(r: &BusCycleReport) {
    println!(
        "cycles: {} (complete reads {}, missed ticks {})",
        r.cycles, r.complete_reads, r.missed_ticks
    );
    println!(
        "  {:<22} {:>9} {:>9} {:>9} {:>9}",
        "µs", "p50", "p99", "p99.9", "max"
    );
    row("bus cycle (write+read)", &r.cycle_us);
    row("tick jitter", &r.tick_jitter_us);
    println!(
        "servo read errors: {}, write errors: {}, alerts: {}, tracking error on the last cycle: {} pulses",
        r.servo_read_errors, r.write_errors, r.alerts, r.last_tracking_error_pulses
    );
    for (kind, count) in &r.error_kinds {
        println!("  {kind}: {count}");
    }
}
