//! `--kernels` and `--tuning`: how the CPU convolutions choose their form
//! ([`models::tuning`]), shared by `run`, `bench` and `inspect`.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use models::config::ModelConfig;
use models::tuning::{self, Selection, TuningFile, TuningKey};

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

/// The choices in force for one command, begun before any executor is built.
pub struct KernelSession {
    selection: Selection,
    key: TuningKey,
    save_to: Option<PathBuf>,
    loaded: bool,
    began: Instant,
}

impl KernelArgs {
    /// Sets the selection (`default` where `--kernels` is not given) and loads `--tuning`.
    pub fn begin(&self, cfg: &ModelConfig, default: &str) -> Result<KernelSession, CliError> {
        let word = self.kernels.as_deref().unwrap_or(default);
        let selection = Selection::parse(word).ok_or_else(|| {
            CliError::Argument(format!(
                "--kernels {word:?}: expected measure, fixed or a form's name"
            ))
        })?;
        tuning::set_selection(selection);
        let key = TuningKey::here(tuning::fingerprint(&format!("{cfg:?}")));
        let mut loaded = false;
        if let Some(path) = &self.tuning
            && path.exists()
        {
            TuningFile::load(path, &key)?.apply();
            loaded = true;
        }
        Ok(KernelSession {
            selection,
            key,
            // Only measured choices are worth a file.
            save_to: self
                .tuning
                .clone()
                .filter(|_| !loaded && selection == Selection::Measure),
            loaded,
            began: Instant::now(),
        })
    }
}

impl KernelSession {
    /// Writes `--tuning` if it was measured now; the one-line summary to print.
    pub fn finish(self) -> Result<String, CliError> {
        let choices = tuning::choices();
        if let Some(path) = &self.save_to {
            TuningFile::current(self.key).save(path)?;
        }
        let how = match self.selection {
            Selection::Fixed => "fixed rules".to_owned(),
            Selection::Measure if self.loaded => "from the tuning file".to_owned(),
            Selection::Measure => "measured".to_owned(),
            Selection::Force(f) => format!("forced {}", f.name()),
        };
        Ok(format!(
            "kernels ({how}, ISA {}): {} conv shapes: {}; model built in {:.2} s{}",
            kernels::cpu::isa::caps().tier(),
            choices.len(),
            tuning::summary(&choices),
            self.began.elapsed().as_secs_f64(),
            match &self.save_to {
                Some(p) => format!("; choices written to {}", p.display()),
                None => String::new(),
            }
        ))
    }
}
