//! Sensitivity Score and Robustness Index (seed §"Metrics"), with the pluggable
//! performance measure P the Robustness Index compares.

use nalgebra::Point3;

use super::MetricError;
use crate::config::RepresentationKind;

/// A running mean in f64 (Welford's update `m += (x − m)/n`): O(1) memory, no growing
/// sum to lose precision in, exact for a constant stream.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct RunningMean {
    count: u64,
    mean: f64,
}

impl RunningMean {
    fn add(&mut self, x: f64) {
        self.count += 1;
        self.mean += (x - self.mean) / self.count as f64;
    }

    fn value(&self) -> Result<f64, MetricError> {
        if self.count == 0 {
            Err(MetricError::NoSamples)
        } else {
            Ok(self.mean)
        }
    }
}

/// SS(E) = E_{s,τ}[Adherence(E(s), τ)] for one expert: the mean of its adherence over every
/// state added (lower = the policy follows the expert more closely). Streaming, O(1) memory.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensitivityScore {
    kind: RepresentationKind,
    mean: RunningMean,
}

impl SensitivityScore {
    /// An empty score for the expert predicting `kind`.
    pub fn new(kind: RepresentationKind) -> Self {
        Self {
            kind,
            mean: RunningMean::default(),
        }
    }

    /// The expert's representation.
    pub fn kind(&self) -> RepresentationKind {
        self.kind
    }

    /// Adds one state's adherence (finite, ≥ 0).
    pub fn add(&mut self, a: f32) -> Result<(), MetricError> {
        if !a.is_finite() {
            return Err(MetricError::NonFinite { what: "adherence" });
        }
        if a < 0.0 {
            return Err(MetricError::Negative {
                what: "adherence",
                value: f64::from(a),
            });
        }
        self.mean.add(f64::from(a));
        Ok(())
    }

    /// The mean so far; `NoSamples` before the first [`Self::add`].
    pub fn score(&self) -> Result<f64, MetricError> {
        self.mean.value()
    }

    /// States added so far.
    pub fn count(&self) -> u64 {
        self.mean.count
    }
}

/// RI(σ) = (1/m) Σ_j P_j(σ) / P_0: the mean ratio of the performance under each of `m`
/// perturbation realisations to the unperturbed performance (1 = unaffected by the noise).
/// `p0` must be positive and finite, each `P_j` finite and ≥ 0, `m ≥ 1`.
pub fn robustness_index(p0: f64, perturbed: &[f64]) -> Result<f64, MetricError> {
    if !(p0.is_finite() && p0 > 0.0) {
        return Err(MetricError::NonPositiveBaseline(p0));
    }
    if perturbed.is_empty() {
        return Err(MetricError::NoSamples);
    }
    let mut mean = RunningMean::default();
    for &p in perturbed {
        if !p.is_finite() {
            return Err(MetricError::NonFinite {
                what: "perturbed performance",
            });
        }
        if p < 0.0 {
            return Err(MetricError::Negative {
                what: "perturbed performance",
                value: p,
            });
        }
        mean.add(p / p0);
    }
    let ri = mean.value()?;
    if !ri.is_finite() {
        // A P_j so much larger than a tiny P_0 that the ratio overflows.
        return Err(MetricError::NonFinite {
            what: "robustness index",
        });
    }
    Ok(ri)
}

/// A performance measure P for the Robustness Index: higher is better, and positive once
/// any sample is in, so the ratio P_j / P_0 is defined.
pub trait Performance {
    /// Short name for reports (e.g. `"action_error"`).
    fn name(&self) -> &'static str;
    /// P over the samples added so far; `NoSamples` before any.
    fn value(&self) -> Result<f64, MetricError>;
}

/// Offline P: `1 / (1 + MSE)` of predicted against recorded actions, the mean over every
/// action value added (radians for joints, the gripper's normalised units).
///
/// Why this form: RI needs a measure that is higher-is-better and positive; `1/(1 + MSE)`
/// is 1 for perfect prediction, falls monotonically with the error, never reaches 0, and
/// needs no per-dataset scale.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ActionErrorPerformance {
    squared_error: RunningMean,
}

impl ActionErrorPerformance {
    /// An empty measure (no predictions yet).
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one prediction (e.g. one action chunk, flattened) and its recorded actions.
    pub fn add(&mut self, predicted: &[f32], recorded: &[f32]) -> Result<(), MetricError> {
        if predicted.len() != recorded.len() || predicted.is_empty() {
            return Err(MetricError::ActionLength {
                predicted: predicted.len(),
                recorded: recorded.len(),
            });
        }
        if !predicted.iter().chain(recorded).all(|v| v.is_finite()) {
            return Err(MetricError::NonFinite { what: "actions" });
        }
        for (p, r) in predicted.iter().zip(recorded) {
            let e = f64::from(*p) - f64::from(*r);
            self.squared_error.add(e * e);
        }
        Ok(())
    }

    /// The mean squared error so far.
    pub fn mean_squared_error(&self) -> Result<f64, MetricError> {
        self.squared_error.value()
    }

    /// P = `1 / (1 + MSE)` ∈ (0, 1].
    ///
    /// # Errors
    /// NoSamples before the first [`Self::add`].
    pub fn value(&self) -> Result<f64, MetricError> {
        Ok(1.0 / (1.0 + self.squared_error.value()?))
    }
}

impl Performance for ActionErrorPerformance {
    fn name(&self) -> &'static str {
        "action_error"
    }
    fn value(&self) -> Result<f64, MetricError> {
        ActionErrorPerformance::value(self)
    }
}

/// The least success rate [`TaskSuccessPerformance`] reports: with no successful episode
/// P would be 0 and RI undefined (P_0 = 0) or always 0; flooring at 1e-3 keeps RI defined
/// and still makes "no success" 1000× worse than "always succeeds".
pub const SUCCESS_FLOOR: f64 = 1e-3;

/// Closed-loop P: the fraction of episodes whose task-success predicate held, floored at
/// [`SUCCESS_FLOOR`]. The built-in predicate ([`Self::add_reached`]): an end effector ended
/// within `radius` metres of a target point (world frame).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TaskSuccessPerformance {
    episodes: u64,
    successes: u64,
}

impl TaskSuccessPerformance {
    /// An empty measure (no episodes yet).
    pub fn new() -> Self {
        Self::default()
    }

    /// Records one episode's outcome.
    pub fn add_episode(&mut self, success: bool) {
        self.episodes += 1;
        self.successes += u64::from(success);
    }

    /// Records an episode as a success iff `end_effector` is within `radius` m of `target`;
    /// returns the outcome.
    pub fn add_reached(
        &mut self,
        end_effector: &Point3<f64>,
        target: &Point3<f64>,
        radius: f64,
    ) -> Result<bool, MetricError> {
        let finite = end_effector
            .iter()
            .chain(target.iter())
            .all(|c| c.is_finite());
        if !finite || !radius.is_finite() {
            return Err(MetricError::NonFinite {
                what: "success predicate",
            });
        }
        if radius < 0.0 {
            return Err(MetricError::Negative {
                what: "success radius",
                value: radius,
            });
        }
        let success = nalgebra::distance(end_effector, target) <= radius;
        self.add_episode(success);
        Ok(success)
    }

    /// Episodes recorded so far.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// Episodes recorded as successes.
    pub fn successes(&self) -> u64 {
        self.successes
    }

    /// P = successes / episodes, at least [`SUCCESS_FLOOR`].
    ///
    /// # Errors
    /// NoSamples before the first episode.
    pub fn value(&self) -> Result<f64, MetricError> {
        if self.episodes == 0 {
            return Err(MetricError::NoSamples);
        }
        Ok((self.successes as f64 / self.episodes as f64).max(SUCCESS_FLOOR))
    }
}

impl Performance for TaskSuccessPerformance {
    fn name(&self) -> &'static str {
        "task_success"
    }
    fn value(&self) -> Result<f64, MetricError> {
        TaskSuccessPerformance::value(self)
    }
}
