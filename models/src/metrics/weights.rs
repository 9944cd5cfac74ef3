//! Self-consistency weights (seed Algorithm 1 and appendix "Self-consistency weights").

use serde::{Deserialize, Serialize};

use super::MetricError;
use crate::config::RepresentationKind;

/// Which λ_E to weight the experts' adherence with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LambdaChoice {
    /// The seed's table ([`Lambdas::paper`]).
    Paper,
    /// λ_E = 1 (the seed's "Uniform Lambda" ablation).
    Uniform,
    /// λ_E = 1 / max over the dataset of Adherence_E ([`Lambdas::scale`]).
    Scale,
}

impl LambdaChoice {
    /// The lowercase name `FromStr` parses (`"paper"`, `"uniform"`, `"scale"`).
    pub const fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Uniform => "uniform",
            Self::Scale => "scale",
        }
    }
}

impl std::str::FromStr for LambdaChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(Self::Paper),
            "uniform" => Ok(Self::Uniform),
            "scale" => Ok(Self::Scale),
            _ => Err(format!("unknown lambda {s:?} (paper, uniform or scale)")),
        }
    }
}

/// λ per representation kind; always positive and finite.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lambdas {
    values: [f32; RepresentationKind::ALL.len()],
}

fn index(kind: RepresentationKind) -> usize {
    match kind {
        RepresentationKind::Bbox2d => 0,
        RepresentationKind::Bbox3d => 1,
        RepresentationKind::Grasp => 2,
        RepresentationKind::Keypoints => 3,
        RepresentationKind::Trace2d => 4,
        RepresentationKind::TracePose => 5,
        RepresentationKind::TraceDepth => 6,
        RepresentationKind::Language => 7,
    }
}

impl Lambdas {
    /// The seed's table: bounding box 2D 4.0, grasp plan 1.0, trace 2D 2.0, trace depth 2.0.
    /// Kinds the table leaves out (bbox3d, keypoints, trace pose-aware, language) get 1.0,
    /// the neutral weight; of them only trace pose-aware has an adherence here.
    pub fn paper() -> Self {
        let mut l = Self::uniform();
        l.values[index(RepresentationKind::Bbox2d)] = 4.0;
        l.values[index(RepresentationKind::Grasp)] = 1.0;
        l.values[index(RepresentationKind::Trace2d)] = 2.0;
        l.values[index(RepresentationKind::TraceDepth)] = 2.0;
        l
    }

    /// λ_E = 1 for every expert.
    pub fn uniform() -> Self {
        Self {
            values: [1.0; RepresentationKind::ALL.len()],
        }
    }

    /// The seed's scale normalisation λ_E ∝ 1 / max_{(s,a)} Adherence_E, with
    /// proportionality constant 1: λ_E = 1 / max_E, so every expert's largest weighted
    /// adherence over the dataset is 1. `max_adherence` lists each expert's maximum (a kind
    /// listed twice uses the larger); kinds not listed keep λ = 1. A maximum that is 0,
    /// negative or non-finite is an error (an expert that adheres perfectly everywhere has
    /// no scale).
    pub fn scale(max_adherence: &[(RepresentationKind, f32)]) -> Result<Self, MetricError> {
        let mut max = [None::<f32>; RepresentationKind::ALL.len()];
        for &(kind, m) in max_adherence {
            if !(m.is_finite() && m > 0.0) {
                return Err(MetricError::NonPositiveMax { kind, max: m });
            }
            let slot = &mut max[index(kind)];
            *slot = Some(slot.map_or(m, |s| s.max(m)));
        }
        let mut l = Self::uniform();
        for (value, m) in l.values.iter_mut().zip(max) {
            if let Some(m) = m {
                *value = 1.0 / m;
            }
        }
        if let Some(i) = l.values.iter().position(|v| !v.is_finite()) {
            // 1/m overflows f32 for m below ~3e-39.
            return Err(MetricError::NonPositiveMax {
                kind: RepresentationKind::ALL[i],
                max: 1.0 / l.values[i],
            });
        }
        Ok(l)
    }

    /// `paper`/`uniform`, or `scale` from `max_adherence` (ignored by the others).
    pub fn from_choice(
        choice: LambdaChoice,
        max_adherence: &[(RepresentationKind, f32)],
    ) -> Result<Self, MetricError> {
        match choice {
            LambdaChoice::Paper => Ok(Self::paper()),
            LambdaChoice::Uniform => Ok(Self::uniform()),
            LambdaChoice::Scale => Self::scale(max_adherence),
        }
    }

    /// λ for the expert predicting `kind`.
    pub fn get(&self, kind: RepresentationKind) -> f32 {
        self.values[index(kind)]
    }
}

/// The largest f32 below 1: the weight of any imperfect adherence too small to move
/// `exp` off 1 in f32, so that a weight is exactly 1 only for perfect adherence.
const BELOW_ONE: f32 = 1.0 - f32::EPSILON / 2.0;

/// The self-consistency weight `w = exp(−(1/|E|) Σ_E λ_E · Adherence_E) ∈ (0, 1]`.
///
/// **Sign.** The appendix prints `w = −exp(…)`, which would be in `[−1, 0)` and turn the
/// weighted behaviour-cloning loss into one to maximise. Algorithm 1 computes
/// `w_i = exp(−…)` and the appendix's own Reward-Weighted Regression derivation weights
/// each sample by `exp(R)` with the pseudo-reward `R = −(1/|E|) Σ λ_E Adherence_E`, which
/// is positive: the leading minus is a sign slip, so this weight is positive. 1 means the
/// demonstration follows every expert exactly; it falls towards 0 as adherence grows.
///
/// `adherence` lists one `(kind, adherence)` per expert (|E| = its length); each must be
/// finite and ≥ 0. Computed in f64; a weight that would round to 1 for a positive sum is
/// returned as the f32 just below 1, and one that would underflow as `f32::MIN_POSITIVE`,
/// so the result is in (0, 1], exactly 1 iff every adherence is 0, and never increases when
/// an adherence grows.
pub fn self_consistency_weight(
    adherence: &[(RepresentationKind, f32)],
    lambdas: &Lambdas,
) -> Result<f32, MetricError> {
    if adherence.is_empty() {
        return Err(MetricError::NoSamples);
    }
    let mut sum = 0.0f64;
    for &(kind, a) in adherence {
        if !a.is_finite() {
            return Err(MetricError::NonFinite { what: "adherence" });
        }
        if a < 0.0 {
            return Err(MetricError::Negative {
                what: "adherence",
                value: f64::from(a),
            });
        }
        sum += f64::from(lambdas.get(kind)) * f64::from(a);
    }
    let w = (-sum / adherence.len() as f64).exp() as f32;
    Ok(if sum > 0.0 {
        w.clamp(f32::MIN_POSITIVE, BELOW_ONE)
    } else {
        1.0
    })
}
