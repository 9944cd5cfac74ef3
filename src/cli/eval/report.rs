//! What `midmoe eval` prints and writes: the seed's sensitivity table and its JSON.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::EvalError;

/// One expert's Sensitivity Score.
#[derive(Debug, Clone, Serialize)]
pub struct ExpertScore {
    pub index: usize,
    /// Its representation (`bbox2d`, `grasp`, `trace2d`, `trace_depth`, …).
    pub kind: &'static str,
    /// The camera it looks at (τ is projected into it).
    pub camera: String,
    /// Mean adherence; null when no frame could be scored or the kind has no adherence.
    pub ss: Option<f64>,
    /// Whether the seed defines an adherence for this kind.
    pub defined: bool,
    /// Frames (or recorded outputs) scored.
    pub samples: u64,
    /// Frames left out because neither arm's τ could be projected.
    pub skipped: u64,
    pub first_skip: Option<String>,
}

/// The Robustness Index and the performances behind it.
#[derive(Debug, Clone, Serialize)]
pub struct Robustness {
    pub sigma: f32,
    pub realisations: usize,
    /// The performance measure P (higher is better).
    pub performance: &'static str,
    /// P_0: unperturbed.
    pub p0: f64,
    /// P_j(σ), one per realisation.
    pub perturbed: Vec<f64>,
    /// RI(σ) = mean_j P_j / P_0.
    pub ri: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// `offline` or `closed_loop`.
    pub mode: &'static str,
    pub model: String,
    /// The table's row label.
    pub label: String,
    pub seed: u64,
    pub horizon_points: usize,
    pub horizon_stride: usize,
    pub lambda_depth: f32,
    pub experts: Vec<ExpertScore>,
    pub robustness: Robustness,
    /// Offline: frames scored (all episodes); closed loop: control ticks recorded.
    pub frames: u64,
    /// Offline: episodes read; closed loop: runs made.
    pub episodes: usize,
    /// Episodes (or runs) that could not be used, each with why.
    pub skipped_episodes: Vec<String>,
    /// Closed loop: per run, whether the task-success predicate held and why not.
    pub runs: Vec<RunOutcome>,
    pub plots: Vec<PathBuf>,
    pub notes: Vec<String>,
}

/// One closed-loop run.
#[derive(Debug, Clone, Serialize)]
pub struct RunOutcome {
    /// 0: unperturbed; j ≥ 1: realisation j.
    pub run: usize,
    pub seed: u64,
    pub sigma: f32,
    pub success: bool,
    /// Why the predicate failed (empty on success).
    pub failures: Vec<String>,
    pub ticks: usize,
    /// Final end-effector distance from its start, per arm, metres.
    pub end_effector_drift_m: Vec<f64>,
    pub safety_interventions: u64,
}

/// The seed's column names.
pub fn column_name(kind: &str) -> String {
    match kind {
        "bbox2d" => "Bounding Box".into(),
        "bbox3d" => "Bounding Box 3D".into(),
        "grasp" => "Grasp Plan".into(),
        "keypoints" => "Keypoints".into(),
        "trace2d" => "Trace 2D".into(),
        "trace_pose" => "Trace Pose-Aware".into(),
        "trace_depth" => "Trace Depth-Aware".into(),
        "language" => "Language".into(),
        other => other.into(),
    }
}

impl EvalReport {
    /// The seed's table: one row, one column per expert's SS, then RI(σ).
    pub fn table(&self) -> String {
        let mut cols: Vec<(String, String)> = vec![("Method".into(), self.label.clone())];
        for e in &self.experts {
            let mut name = format!("SS: {}", column_name(e.kind));
            if self.experts.iter().filter(|o| o.kind == e.kind).count() > 1 {
                let _ = write!(name, " ({})", e.index);
            }
            let value = match (e.ss, e.defined) {
                (Some(v), _) => format!("{v:.4}"),
                (None, false) => "n/a".into(),
                (None, true) => "none".into(),
            };
            cols.push((name, value));
        }
        cols.push((
            format!("RI(σ={})", self.robustness.sigma),
            format!("{:.4}", self.robustness.ri),
        ));
        let widths: Vec<usize> = cols
            .iter()
            .map(|(h, v)| h.chars().count().max(v.chars().count()))
            .collect();
        let mut out = String::new();
        let _ = writeln!(
            out,
            "midmoe eval ({}): model {}, σ = {}, m = {}, seed {}, τ {} points every {} steps",
            self.mode.replace('_', " "),
            self.model,
            self.robustness.sigma,
            self.robustness.realisations,
            self.seed,
            self.horizon_points,
            self.horizon_stride
        );
        let row = |pick: &dyn Fn(&(String, String)) -> String| {
            cols.iter()
                .zip(&widths)
                .map(|(c, w)| format!("{:<w$}", pick(c), w = *w))
                .collect::<Vec<_>>()
                .join(" | ")
        };
        let _ = writeln!(out, "{}", row(&|c| c.0.clone()));
        let _ = writeln!(
            out,
            "{}",
            widths
                .iter()
                .map(|w| "-".repeat(*w))
                .collect::<Vec<_>>()
                .join("-|-")
        );
        let _ = writeln!(out, "{}", row(&|c| c.1.clone()));
        let r = &self.robustness;
        let _ = writeln!(
            out,
            "P = {}: P_0 = {:.6}, P_j = [{}]",
            r.performance,
            r.p0,
            r.perturbed
                .iter()
                .map(|p| format!("{p:.6}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        for e in &self.experts {
            let _ = write!(
                out,
                "expert {} {} on {}: {} samples",
                e.index, e.kind, e.camera, e.samples
            );
            if e.skipped > 0 {
                let _ = write!(
                    out,
                    ", {} skipped ({})",
                    e.skipped,
                    e.first_skip.as_deref().unwrap_or("")
                );
            }
            if !e.defined {
                let _ = write!(out, " (the seed defines no adherence for {})", e.kind);
            }
            out.push('\n');
        }
        for s in &self.skipped_episodes {
            let _ = writeln!(out, "skipped: {s}");
        }
        out
    }
}

/// Writes the JSON whole or not at all: a temporary file renamed over the target.
pub fn write_json(path: &Path, report: &EvalReport) -> Result<(), EvalError> {
    let err = |why: String| EvalError::Output {
        what: "--json",
        path: path.to_path_buf(),
        why,
    };
    let json = serde_json::to_string_pretty(report).map_err(|e| err(e.to_string()))?;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, json)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            err(e.to_string())
        })
}
