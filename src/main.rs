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
            let mut shown = e.to_string();
            eprintln!("error: {shown}");
            let mut source = std::error::Error::source(&e);
            while let Some(s) = source {
                // Most errors print their cause in their own message: say each thing once.
                let text = s.to_string();
                if !shown.contains(&text) {
                    eprintln!("  caused by: {text}");
                }
                shown = text;
                source = s.source();
            }
            ExitCode::FAILURE
        }
    }
}
