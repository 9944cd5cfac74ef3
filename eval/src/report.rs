//! What an evaluation prints and writes: the seed's sensitivity table and its JSON.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::error::EvalError;
use super::world_result::WorldResult;

/// One expert's Sensitivity Score.
#[derive(Debug, Clone, Serialize)]
pub struct ExpertScore {
    /// The expert's index in the model's config.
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
    /// Frames left out as unmeasurable for a reason of the frame (no arm measurable, a head
    /// that does not decode: `models::metrics::bimanual`) or unscorable (closed loop: no
    /// complete joint read).
    pub skipped: u64,
    /// Where and why the first of them was left out.
    pub first_skip: Option<String>,
}

/// The Robustness Index and the performances behind it.
#[derive(Debug, Clone, Serialize)]
pub struct Robustness {
    /// σ of the noise on every expert output.
    pub sigma: f32,
    /// How many noise realisations m.
    pub realisations: usize,
    /// The performance measure P (higher is better).
    pub performance: &'static str,
    /// P_0: unperturbed.
    pub p0: f64,
    /// P_j(σ), one per realisation.
    pub perturbed: Vec<f64>,
    /// RI(σ) = mean_j P_j / P_0; null where it is not defined (a model without experts:
    /// nothing to perturb).
    pub ri: Option<f64>,
}

/// One model's row: its Sensitivity Scores, its Robustness Index and how they were made.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// `offline` or `closed_loop`.
    pub mode: &'static str,
    /// The model config's name.
    pub model: String,
    /// Which backend ran the experts and the policy (and why, for `auto`).
    pub backend: String,
    /// The table's row label.
    pub label: String,
    /// The seed of the noise, the DDIM initial noise and the simulated cameras.
    pub seed: u64,
    /// Points of τ.
    pub horizon_points: usize,
    /// Timesteps between the points of τ.
    pub horizon_stride: usize,
    /// λ of the depth-aware trace's adherence.
    pub lambda_depth: f32,
    /// Each expert's Sensitivity Score, in the config's order.
    pub experts: Vec<ExpertScore>,
    /// RI(σ) and the performances behind it.
    pub robustness: Robustness,
    /// Offline: frames scored (all episodes); closed loop: control ticks recorded.
    pub frames: u64,
    /// Offline: episodes read; closed loop: runs made.
    pub episodes: usize,
    /// Episodes (or runs) that could not be used, each with why.
    pub skipped_episodes: Vec<String>,
    /// Closed loop: per run, whether the task-success predicate held and why not.
    pub runs: Vec<RunOutcome>,
    /// The PNG plots written.
    pub plots: Vec<PathBuf>,
    /// What to read the numbers with (how P was measured, what was left out).
    pub notes: Vec<String>,
    /// `world` mode: the success rate, every episode, jerk and where the results are.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub world: Option<WorldResult>,
}

/// One closed-loop run.
#[derive(Debug, Clone, Serialize)]
pub struct RunOutcome {
    /// 0: unperturbed; j ≥ 1: realisation j.
    pub run: usize,
    /// The run's seed (cameras, DDIM noise, probe noise).
    pub seed: u64,
    /// σ of the run's probe noise (0 unperturbed).
    pub sigma: f32,
    /// Whether the task-success predicate held.
    pub success: bool,
    /// Why the predicate failed (empty on success).
    pub failures: Vec<String>,
    /// Control ticks recorded.
    pub ticks: usize,
    /// Final end-effector distance from its start, per arm, metres.
    pub end_effector_drift_m: Vec<f64>,
    /// Protective safety actions the run took.
    pub safety_interventions: u64,
}

/// Where a column key (`kind#nth`) sits: the seed's table order (bounding box, grasp
/// plan, trace 2D, trace depth-aware), the other kinds after, then by occurrence.
fn column_rank(key: &str) -> (usize, usize) {
    const ORDER: [&str; 8] = [
        "bbox2d",
        "grasp",
        "trace2d",
        "trace_depth",
        "trace_pose",
        "bbox3d",
        "keypoints",
        "language",
    ];
    let (kind, nth) = key.split_once('#').unwrap_or((key, "0"));
    let rank = ORDER.iter().position(|k| *k == kind).unwrap_or(ORDER.len());
    (rank, nth.parse().unwrap_or(0))
}

/// The seed's column names.
fn column_name(kind: &str) -> String {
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

/// What `--json` holds: one row per evaluated model, in the order given.
#[derive(Debug, Clone, Serialize)]
pub struct EvalTable {
    /// One row per model.
    pub rows: Vec<EvalReport>,
    /// `world` mode: the PNG chart of the success rates.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub chart: Option<PathBuf>,
}

impl EvalReport {
    /// This row's SS columns: (column key, header, cell).
    fn ss_cells(&self) -> Vec<(String, String, String)> {
        self.experts
            .iter()
            .map(|e| {
                // A second expert of the same kind gets its own column.
                let nth = self.experts[..e.index.min(self.experts.len())]
                    .iter()
                    .filter(|o| o.kind == e.kind)
                    .count();
                let mut header = format!("SS: {}", column_name(e.kind));
                if nth > 0 {
                    let _ = write!(header, " #{}", nth + 1);
                }
                let cell = match (e.ss, e.defined) {
                    (Some(v), _) => format!("{v:.4}"),
                    (None, false) => "n/a".into(),
                    (None, true) => "none".into(),
                };
                (format!("{}#{nth}", e.kind), header, cell)
            })
            .collect()
    }

    /// The details under the table: P, per-expert counts and skips.
    fn details(&self, out: &mut String) {
        let r = &self.robustness;
        let _ = writeln!(
            out,
            "{} ({}, {}, σ = {}, m = {}, seed {}, τ {} points every {} steps): P = {}: P_0 = {:.6}, P_j = [{}]",
            self.label,
            self.mode.replace('_', " "),
            self.backend,
            r.sigma,
            r.realisations,
            self.seed,
            self.horizon_points,
            self.horizon_stride,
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
                "  expert {} {} on {}: {} samples",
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
            let _ = writeln!(out, "  skipped: {s}");
        }
        if let Some(w) = &self.world {
            w.describe(out);
        }
    }
}

impl EvalTable {
    /// The seed's table: one row per model, one column per representation's SS (the union
    /// over the rows, in the seed's column order; `-` where a model has no such expert),
    /// then RI(σ); the details of each row below it.
    pub fn table(&self) -> String {
        let mut keys: Vec<(String, String)> = Vec::new();
        for row in &self.rows {
            for (key, header, _) in row.ss_cells() {
                if !keys.iter().any(|(k, _)| *k == key) {
                    keys.push((key, header));
                }
            }
        }
        keys.sort_by_key(|(k, _)| column_rank(k));
        let sigmas: Vec<f32> = self.rows.iter().map(|r| r.robustness.sigma).collect();
        let ri_header = match sigmas.first() {
            Some(s) if sigmas.iter().all(|o| o == s) => format!("RI(σ={s})"),
            _ => "RI".to_owned(),
        };
        let mut header = vec!["Method".to_owned()];
        header.extend(keys.iter().map(|(_, h)| h.clone()));
        header.push(ri_header);
        let cells: Vec<Vec<String>> = self
            .rows
            .iter()
            .map(|row| {
                let ss = row.ss_cells();
                let mut line = vec![row.label.clone()];
                for (key, _) in &keys {
                    line.push(
                        ss.iter()
                            .find(|(k, _, _)| k == key)
                            .map_or("-".to_owned(), |(_, _, c)| c.clone()),
                    );
                }
                line.push(
                    row.robustness
                        .ri
                        .map_or_else(|| "n/a".to_owned(), |ri| format!("{ri:.4}")),
                );
                line
            })
            .collect();
        let widths: Vec<usize> = (0..header.len())
            .map(|i| {
                cells
                    .iter()
                    .map(|l| l[i].chars().count())
                    .chain([header[i].chars().count()])
                    .max()
                    .unwrap_or(0)
            })
            .collect();
        let fmt = |line: &[String]| {
            line.iter()
                .zip(&widths)
                .map(|(c, w)| format!("{c:<w$}", w = *w))
                .collect::<Vec<_>>()
                .join(" | ")
                .trim_end()
                .to_owned()
        };
        let mut out = String::new();
        let _ = writeln!(out, "{}", fmt(&header));
        let rule: Vec<String> = widths.iter().map(|w| "-".repeat(*w)).collect();
        let _ = writeln!(out, "{}", rule.join("-|-"));
        for line in &cells {
            let _ = writeln!(out, "{}", fmt(line));
        }
        for row in &self.rows {
            row.details(&mut out);
        }
        out
    }
}

/// Writes the JSON whole or not at all (`midmoe_plot::write_atomic`: a temporary sibling
/// renamed over the target).
pub fn write_json(path: &Path, report: &EvalTable) -> Result<(), EvalError> {
    let err = |why: String| EvalError::Output {
        what: "--json",
        path: path.to_path_buf(),
        why,
    };
    let json = serde_json::to_string_pretty(report).map_err(|e| err(e.to_string()))?;
    midmoe_plot::write_atomic(path, json.as_bytes()).map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(label: &str, experts: &[(&'static str, Option<f64>, bool)], ri: f64) -> EvalReport {
        EvalReport {
            mode: "offline",
            model: label.into(),
            backend: "cpu".into(),
            label: label.into(),
            seed: 0,
            horizon_points: 10,
            horizon_stride: 10,
            lambda_depth: 1.0,
            experts: experts
                .iter()
                .enumerate()
                .map(|(index, &(kind, ss, defined))| ExpertScore {
                    index,
                    kind,
                    camera: "cam_high".into(),
                    ss,
                    defined,
                    samples: 1,
                    skipped: 0,
                    first_skip: None,
                })
                .collect(),
            robustness: Robustness {
                sigma: 0.1,
                realisations: 3,
                performance: "action_error",
                p0: 0.5,
                perturbed: vec![0.5],
                ri: Some(ri),
            },
            frames: 1,
            episodes: 1,
            skipped_episodes: Vec::new(),
            runs: Vec::new(),
            plots: Vec::new(),
            notes: Vec::new(),
            world: None,
        }
    }

    #[test]
    fn the_table_has_the_seeds_columns_in_its_order_and_one_row_per_model() {
        let table = EvalTable {
            rows: vec![
                row(
                    "a",
                    &[("trace2d", Some(0.12), true), ("bbox2d", Some(0.06), true)],
                    0.8,
                ),
                row(
                    "b",
                    &[
                        ("grasp", None, true),
                        ("language", None, false),
                        ("trace2d", Some(0.5), true),
                        ("trace2d", Some(0.25), true),
                    ],
                    0.86,
                ),
            ],
            chart: None,
        };
        let text = table.table();
        let lines: Vec<&str> = text.lines().collect();
        let header: Vec<&str> = lines[0].split(" | ").map(str::trim).collect();
        assert_eq!(
            header,
            [
                "Method",
                "SS: Bounding Box",
                "SS: Grasp Plan",
                "SS: Trace 2D",
                "SS: Trace 2D #2",
                "SS: Language",
                "RI(σ=0.1)"
            ]
        );
        let a: Vec<&str> = lines[2].split(" | ").map(str::trim).collect();
        assert_eq!(a, ["a", "0.0600", "-", "0.1200", "-", "-", "0.8000"]);
        let b: Vec<&str> = lines[3].split(" | ").map(str::trim).collect();
        assert_eq!(b, ["b", "-", "none", "0.5000", "0.2500", "n/a", "0.8600"]);
    }
}
