//! `midmoe`: the command-line entry point. It parses, wires and prints; the logic lives in the
//! workspace crates.

mod cli;

use std::process::ExitCode;

use clap::Parser;

/// Counts heap allocations for the run report's `allocations_after_start`.
#[global_allocator]
static ALLOC: midmoe_alloc_count::CountingAllocator = midmoe_alloc_count::CountingAllocator;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    match cli::dispatch(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // Every error says what failed; its causes follow, one per line.
            eprintln!("error: {e}");
            let mut source = std::error::Error::source(&e);
            while let Some(s) = source {
                eprintln!("  caused by: {s}");
                source = s.source();
            }
            ExitCode::FAILURE
        }
    }
}
