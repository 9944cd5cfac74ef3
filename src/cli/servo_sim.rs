//! `midmoe servo-sim`: a simulated servo bus on a pseudo-terminal.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Args;
use firmware_bridge::sim::{SimConfig, serve_pty};

use runtime::launch::signal;

use super::{ArmArgs, CliError, FaultArgs, return_delay_units};

#[derive(Debug, Args)]
pub struct ServoSimArgs {
    #[command(flatten)]
    arm: ArmArgs,
    /// Also make this path a symlink to the pty (a stale symlink is replaced).
    #[arg(long, value_name = "PATH")]
    link: Option<PathBuf>,
    /// Bus baud rate for wire-time emulation (default: the arm description's).
    #[arg(long)]
    baud: Option<u32>,
    /// Return Delay Time every servo starts with, µs (servo factory default 500).
    #[arg(long, default_value_t = 500)]
    return_delay_us: u32,
    #[command(flatten)]
    faults: FaultArgs,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration_s: Option<f64>,
}

pub fn run(args: ServoSimArgs) -> Result<(), CliError> {
    let arm = args.arm.load()?;
    let mut config = SimConfig::from_arm(&arm);
    if let Some(baud) = args.baud {
        config.baud = baud;
    }
    config.return_delay = Some(return_delay_units(args.return_delay_us)?);
    config.faults = args.faults.rates()?;
    config.seed = args.faults.seed;
    let until = super::deadline_after(args.duration_s)?;

    signal::install();
    let sim = serve_pty(config.clone(), args.link.as_deref()).map_err(CliError::Sim)?;
    println!("{}", sim.client_path().display());
    if let Some(link) = sim.link() {
        eprintln!(
            "linked {} -> {}",
            link.display(),
            sim.client_path().display()
        );
    }
    eprintln!(
        "serving {} servos of arm '{}' at {} baud, return delay {} µs; Ctrl-C stops",
        config.servos.len(),
        arm.name(),
        config.baud,
        args.return_delay_us
    );
    while !signal::stop_requested() && until.is_none_or(|t| Instant::now() < t) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let stats = sim.stop().map_err(|e| CliError::Sim(e.into()))?;
    eprintln!("simulated bus: {stats}");
    Ok(())
}
