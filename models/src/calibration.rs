//! int8 calibration as a file. `midmoe quantize --out FILE` measures the input range of every
//! quantised convolution on the frames a user gives it (real frames from the robot's own
//! cameras, ideally); `midmoe run --calibration FILE` (and `forward`) build the int8 plans from
//! those ranges instead of calibrating on whatever the cameras show at start-up.
//!
//! A range is only meaningful for the weights it was measured with, so every plan's entry
//! carries a fingerprint of its quantised convolutions' f32 weights (FNV-1a over the bits) and
//! the op count; a file from another model or checkpoint is refused, naming the plan.
//!
//! ```json
//! {"format": "midmoe-calibration/1", "model": "compact", "calibration_frames": 4,
//!  "plans": [{"name": "expert0", "ops": 61, "weights_fingerprint": "9f…",
//!             "ranges": [{"op": 0, "min": -2.1, "max": 2.6}, …]}, …, {"name": "trunks", …}]}
//! ```

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::plan::{Op, Plan, Storage, TensorDesc};
use crate::quant::Calibration;

/// The format tag this build reads and writes.
pub const FORMAT: &str = "midmoe-calibration/1";
/// The entry of the observation plan's camera trunks.
pub const TRUNKS: &str = "trunks";

/// The name of expert `j`'s entry.
pub fn expert_entry(j: usize) -> String {
    format!("expert{j}")
}

/// The widest input range a file may give a quantised convolution: no activation of a
/// normalised image comes near it (the trained sim policy's widest is ≈ 15), and a range
/// far wider quantises every real input to its zero point — a corrupt file, not a model.
pub const MAX_RANGE: f32 = 1.0e6;

/// Why a calibration file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    /// Reading or writing the file failed.
    #[error("calibration file {path}: I/O failed")]
    Io {
        /// The file (or its temporary sibling).
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not JSON of the calibration format.
    #[error("calibration file {path}: not valid JSON of the calibration format: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The JSON parser's message.
        message: String,
    },
    /// The file's format tag is not the one this build reads.
    #[error("calibration file: format {got:?}, this build reads {FORMAT:?}")]
    Format {
        /// The format tag in the file.
        got: String,
    },
    /// The file was made for another model.
    #[error("calibration file is for model {file:?}, the model is {want:?}")]
    Model {
        /// The model the file names.
        file: String,
        /// The model being calibrated.
        want: String,
    },
    /// The file has no entry for a plan the model runs in int8.
    #[error("calibration file has no entry {0:?} (it was made for another configuration)")]
    MissingPlan(String),
    /// The file has ranges for a plan this model runs in f32.
    #[error("calibration file has ranges for {0}, which this model runs in f32 (another config?)")]
    Unused(String),
    /// A plan's entry covers another number of ops than the plan has.
    #[error("calibration {plan}: {got} ops, the plan has {want} (another model or config)")]
    OpCount {
        /// The plan.
        plan: String,
        /// Ops in the entry.
        got: usize,
        /// Ops in the plan.
        want: usize,
    },
    /// A plan's entry was measured with other weights.
    #[error(
        "calibration {plan}: made with other weights (fingerprint {got}, these weights {want})"
    )]
    Weights {
        /// The plan.
        plan: String,
        /// The weights fingerprint in the file.
        got: String,
        /// The fingerprint of the weights loaded.
        want: String,
    },
    /// A range names an op that is not a quantised convolution.
    #[error("calibration {plan}: op {op} is not a quantised convolution of the plan")]
    NotAConv {
        /// The plan.
        plan: String,
        /// The op index.
        op: usize,
    },
    /// A quantised convolution has no range.
    #[error("calibration {plan}: no range for convolution op {op}")]
    MissingRange {
        /// The plan.
        plan: String,
        /// The op index.
        op: usize,
    },
    /// A range is not finite or has min above max.
    #[error(
        "calibration {plan}: op {op} has range [{min}, {max}] (must be finite, min <= max, within ±{MAX_RANGE})"
    )]
    BadRange {
        /// The plan.
        plan: String,
        /// The op index.
        op: usize,
        /// The range's lower end.
        min: f32,
        /// The range's upper end.
        max: f32,
    },
    /// An op has two ranges.
    #[error("calibration {plan}: op {op} listed twice")]
    Duplicate {
        /// The plan.
        plan: String,
        /// The op index.
        op: usize,
    },
}

/// One convolution's measured input range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OpRange {
    /// Index of the convolution in the plan's op list.
    pub op: usize,
    /// Smallest input value seen over the calibration frames.
    pub min: f32,
    /// Largest input value seen over the calibration frames.
    pub max: f32,
}

/// The ranges of one plan's quantised convolutions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanCalibration {
    /// The plan's entry name: [`TRUNKS`] or [`expert_entry`]`(j)`.
    pub name: String,
    /// Number of ops of the plan the ranges were measured on (a guard against another config).
    pub ops: usize,
    /// FNV-1a of the quantised convolutions' f32 weight bits, 16 lowercase hex digits.
    pub weights_fingerprint: String,
    /// One range per quantised convolution, in op order.
    pub ranges: Vec<OpRange>,
}

/// A whole policy's calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationFile {
    /// Format tag; must be [`FORMAT`].
    pub format: String,
    /// Name of the model configuration the ranges belong to.
    pub model: String,
    /// How many frames the ranges were measured over.
    pub calibration_frames: usize,
    /// One entry per quantised plan.
    pub plans: Vec<PlanCalibration>,
}

/// The convolutions `select` quantises, in op order: (op index, weight tensor).
fn selected_convs<'p>(
    plan: &'p Plan,
    select: &dyn Fn(&TensorDesc) -> bool,
) -> impl Iterator<Item = (usize, &'p TensorDesc)> {
    plan.ops.iter().enumerate().filter_map(move |(i, op)| {
        let Op::Conv2d { w, .. } = op else {
            return None;
        };
        let desc = plan.tensor(*w);
        (select(desc) && matches!(desc.storage, Storage::Weight { .. })).then_some((i, desc))
    })
}

/// FNV-1a over the f32 bits of the selected convolutions' weights, hex.
fn fingerprint(plan: &Plan, select: &dyn Fn(&TensorDesc) -> bool) -> String {
    let mut h = crate::weights::Fnv1a64::new();
    for (_, desc) in selected_convs(plan, select) {
        let Storage::Weight { offset } = desc.storage else {
            continue;
        };
        h = h.write_f32s(&plan.weights[offset..offset + desc.len()]);
    }
    format!("{:016x}", h.finish())
}

impl PlanCalibration {
    /// The entry for `plan`'s convolutions that `select` quantises, from a measured
    /// calibration (ops without a range — never reached — are left out).
    pub fn measured(
        name: &str,
        plan: &Plan,
        cal: &Calibration,
        select: &dyn Fn(&TensorDesc) -> bool,
    ) -> Self {
        let ranges = selected_convs(plan, select)
            .filter_map(|(op, _)| {
                cal.ranges
                    .get(op)
                    .copied()
                    .flatten()
                    .map(|(min, max)| OpRange { op, min, max })
            })
            .collect();
        Self {
            name: name.to_owned(),
            ops: plan.ops.len(),
            weights_fingerprint: fingerprint(plan, select),
            ranges,
        }
    }

    /// The calibration to quantise `plan` with, after checking that this entry was made for
    /// this plan and these weights and covers every selected convolution.
    pub fn for_plan(
        &self,
        plan: &Plan,
        samples: usize,
        select: &dyn Fn(&TensorDesc) -> bool,
    ) -> Result<Calibration, CalibrationFileError> {
        let plan_name = || self.name.clone();
        if self.ops != plan.ops.len() {
            return Err(CalibrationFileError::OpCount {
                plan: plan_name(),
                got: self.ops,
                want: plan.ops.len(),
            });
        }
        let want = fingerprint(plan, select);
        if self.weights_fingerprint != want {
            return Err(CalibrationFileError::Weights {
                plan: plan_name(),
                got: self.weights_fingerprint.clone(),
                want,
            });
        }
        let convs: Vec<usize> = selected_convs(plan, select).map(|(i, _)| i).collect();
        let mut ranges = vec![None; plan.ops.len()];
        for r in &self.ranges {
            if !convs.contains(&r.op) {
                return Err(CalibrationFileError::NotAConv {
                    plan: plan_name(),
                    op: r.op,
                });
            }
            let within = |v: f32| v.is_finite() && v.abs() <= MAX_RANGE;
            if !(within(r.min) && within(r.max) && r.min <= r.max) {
                return Err(CalibrationFileError::BadRange {
                    plan: plan_name(),
                    op: r.op,
                    min: r.min,
                    max: r.max,
                });
            }
            if ranges[r.op].replace((r.min, r.max)).is_some() {
                return Err(CalibrationFileError::Duplicate {
                    plan: plan_name(),
                    op: r.op,
                });
            }
        }
        if let Some(&op) = convs.iter().find(|&&op| ranges[op].is_none()) {
            return Err(CalibrationFileError::MissingRange {
                plan: plan_name(),
                op,
            });
        }
        Ok(Calibration {
            ranges,
            samples: samples.max(1),
        })
    }
}

impl CalibrationFile {
    /// An empty file (no entries) for `model`, measured over `calibration_frames` frames.
    pub fn new(model: &str, calibration_frames: usize) -> Self {
        Self {
            format: FORMAT.to_owned(),
            model: model.to_owned(),
            calibration_frames,
            plans: Vec::new(),
        }
    }

    /// Parses and checks the format tag and the model name.
    pub fn parse(text: &str, path: &Path, model: &str) -> Result<Self, CalibrationFileError> {
        let file: Self = serde_json::from_str(text).map_err(|e| CalibrationFileError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        if file.format != FORMAT {
            return Err(CalibrationFileError::Format { got: file.format });
        }
        if file.model != model {
            return Err(CalibrationFileError::Model {
                file: file.model,
                want: model.to_owned(),
            });
        }
        Ok(file)
    }

    /// Reads `path` and checks it as [`CalibrationFile::parse`] does.
    ///
    /// # Errors
    /// Io when the file cannot be read; otherwise as `parse`.
    pub fn load(path: &Path, model: &str) -> Result<Self, CalibrationFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationFileError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path, model)
    }

    /// Writes the file through a temporary sibling renamed into place, so an interrupted
    /// write never leaves a half-written calibration.
    pub fn save(&self, path: &Path) -> Result<(), CalibrationFileError> {
        let io = |source| CalibrationFileError::Io {
            path: path.to_owned(),
            source,
        };
        let text = serde_json::to_string_pretty(self).map_err(|e| io(std::io::Error::other(e)))?;
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".tmp");
        let tmp = PathBuf::from(tmp);
        let mut f = std::fs::File::create(&tmp).map_err(io)?;
        f.write_all(text.as_bytes()).map_err(io)?;
        f.sync_all().map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// The entry named `name`.
    ///
    /// # Errors
    /// MissingPlan when the file has no such entry.
    pub fn plan(&self, name: &str) -> Result<&PlanCalibration, CalibrationFileError> {
        self.plans
            .iter()
            .find(|p| p.name == name)
            .ok_or_else(|| CalibrationFileError::MissingPlan(name.to_owned()))
    }

    /// Adds or replaces an entry.
    pub fn insert(&mut self, entry: PlanCalibration) {
        match self.plans.iter_mut().find(|p| p.name == entry.name) {
            Some(p) => *p = entry,
            None => self.plans.push(entry),
        }
    }
}
