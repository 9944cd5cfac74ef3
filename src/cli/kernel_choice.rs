//! `--kernels` and `--tuning`: how the CPU convolutions choose their form
//! ([`models::tuning::KernelPolicy`]), shared by `run`, `bench` and `inspect`.

use std::path::PathBuf;

use clap::Args;
use models::tuning::{KernelPolicy, Selection};

use super::CliError;

#[derive(Debug, Clone, Args)]
pub struct KernelArgs {
    /// How each CPU convolution picks its implementation: `measure` (time every form this
    /// CPU runs on the model's shapes, keep the fastest; int8 only where it beats f32),
    /// `fixed` (the built-in rules, nothing timed) or one form's name to force it
    /// (f32-packed, f32-direct, f32-winograd, f32-winograd-lanes, f32-narrow, int8-vnni512,
    /// int8-avxvnni, int8-avx2, int8-portable) [default: measure].
    #[arg(long, value_name = "HOW")]
    pub kernels: Option<String>,
    /// Kernel choices: read from FILE if it exists (refused if made for another build, CPU,
    /// ISA or model), else measured and written there.
    #[arg(long, value_name = "FILE")]
    pub tuning: Option<PathBuf>,
}

impl KernelArgs {
    /// The kernel policy the flags name (no selection: the command's default).
    pub fn policy(&self) -> Result<KernelPolicy, CliError> {
        let selection = match &self.kernels {
            Some(word) => Some(Selection::parse(word).ok_or_else(|| {
                CliError::Argument(format!(
                    "--kernels {word:?}: expected measure, fixed or a form's name"
                ))
            })?),
            None => None,
        };
        Ok(KernelPolicy {
            selection,
            file: self.tuning.clone(),
        })
    }
}
