//! The dataset passes' progress on stderr: an indicatif bar per episode on a terminal, one
//! plain line per episode otherwise (logs, CI), and messages that never tear the bar.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressStyle};

pub struct Progress {
    bar: Option<ProgressBar>,
    terminal: bool,
}

impl Progress {
    pub fn new() -> Self {
        Self {
            bar: None,
            terminal: std::io::stderr().is_terminal(),
        }
    }

    fn finish(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish_and_clear();
        }
    }
}

impl midmoe_dataset::Progress for Progress {
    /// A bar for episode `index` of `total` (`frames` long).
    fn start(&mut self, index: usize, total: usize, name: &str, frames: usize) {
        self.finish();
        if !self.terminal {
            return;
        }
        let bar = ProgressBar::new(frames as u64);
        let style = ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} frames  {per_sec}  eta {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
        bar.set_style(style);
        bar.set_prefix(format!("{}/{total} {name}", index + 1));
        self.bar = Some(bar);
    }

    fn set_step(&mut self, done: usize) {
        if let Some(bar) = &self.bar {
            bar.set_position(done as u64);
        }
    }

    /// A line on stderr, above the bar when there is one.
    fn note(&mut self, line: &str) {
        match &self.bar {
            Some(bar) => bar.suspend(|| eprintln!("{line}")),
            None => eprintln!("{line}"),
        }
    }

    /// Ends the current bar; `line` is printed in its place (always, bar or not).
    fn done(&mut self, line: &str) {
        self.finish();
        eprintln!("{line}");
    }
}
