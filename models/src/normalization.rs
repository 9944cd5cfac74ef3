//! The joint-space normalisation a checkpoint was trained with: measured joint positions
//! are normalised on the way in, the denoised actions de-normalised on the way out, with
//! per-dimension statistics the trainer computed once over its training set and stored
//! beside the weights (`python/midmoe_train`). One transform, `x_n = (x − offset) / scale`,
//! for both:
//!
//! | tensor | shape | what |
//! |---|---|---|
//! | `normalization.qpos.offset`, `.scale` | `[qpos]` | joint positions (the mean and std of the training set) |
//! | `normalization.action.offset`, `.scale` | `[action]` | actions (mid-range and half-range: the training actions span `[-1, 1]`) |
//!
//! Untrained (deterministic) weights carry the identity (offset 0, scale 1), so they keep
//! the raw joint units they always had. A checkpoint without the four tensors is refused by
//! name, as any missing tensor is.
//!
//! ```
//! use models::normalization::Affine;
//! let a = Affine::new("normalization.action", vec![0.5, 0.0], vec![2.0, 1.0]).unwrap();
//! let mut x = [1.0_f32, -0.25];
//! a.denormalise(&mut x);
//! assert_eq!(x, [2.5, -0.25]);
//! a.normalise(&mut x);
//! assert_eq!(x, [1.0, -0.25]);
//! ```

use crate::transformer::WeightSource;
use crate::weights::TensorSpec;

/// Why the statistics cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NormalizationError {
    /// The checkpoint lacks a statistic, or has it with another shape.
    #[error(
        "{name}: {reason} (a trained checkpoint stores its normalisation statistics; see \
         models/src/normalization.rs)"
    )]
    Missing {
        /// The tensor's name.
        name: String,
        /// What the weight source said.
        reason: String,
    },
    /// A scale that is zero, negative or not finite, or an offset that is not finite.
    #[error(
        "{name}[{index}] = {value}: every scale must be positive and finite, every offset finite"
    )]
    Invalid {
        /// The tensor's name.
        name: String,
        /// The element.
        index: usize,
        /// Its value.
        value: f32,
    },
}

/// One per-dimension affine transform.
#[derive(Debug, Clone, PartialEq)]
pub struct Affine {
    offset: Vec<f32>,
    scale: Vec<f32>,
}

impl Affine {
    /// From its statistics; `prefix` (`normalization.qpos`) names them in errors.
    ///
    /// # Errors
    /// Invalid for a scale that is not positive and finite or an offset that is not finite.
    pub fn new(
        prefix: &str,
        offset: Vec<f32>,
        scale: Vec<f32>,
    ) -> Result<Self, NormalizationError> {
        let bad = |what: &str, index: usize, value: f32| NormalizationError::Invalid {
            name: format!("{prefix}.{what}"),
            index,
            value,
        };
        if let Some((i, &v)) = offset.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(bad("offset", i, v));
        }
        if let Some((i, &v)) = scale
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v > 0.0))
        {
            return Err(bad("scale", i, v));
        }
        Ok(Self { offset, scale })
    }

    /// The identity over `dim` values.
    pub fn identity(dim: usize) -> Self {
        Self {
            offset: vec![0.0; dim],
            scale: vec![1.0; dim],
        }
    }

    fn from_source(
        w: &dyn WeightSource,
        prefix: &str,
        dim: usize,
    ) -> Result<Self, NormalizationError> {
        let get = |what: &str| {
            let name = format!("{prefix}.{what}");
            w.get(&name, &[dim])
                .map(|v| v.into_owned())
                .map_err(|e| NormalizationError::Missing {
                    name,
                    reason: e.reason,
                })
        };
        Self::new(prefix, get("offset")?, get("scale")?)
    }

    /// Values per transform.
    pub fn dim(&self) -> usize {
        self.offset.len()
    }

    /// `x ← (x − offset) / scale` over the first `dim` values (fewer when `x` is shorter).
    pub fn normalise(&self, x: &mut [f32]) {
        for ((v, o), s) in x.iter_mut().zip(&self.offset).zip(&self.scale) {
            *v = (*v - o) / s;
        }
    }

    /// `x ← x · scale + offset`, repeating every `dim` values (a chunk of actions).
    pub fn denormalise(&self, x: &mut [f32]) {
        for row in x.chunks_mut(self.dim().max(1)) {
            for ((v, o), s) in row.iter_mut().zip(&self.offset).zip(&self.scale) {
                *v = *v * s + o;
            }
        }
    }

    /// The offsets.
    pub fn offset(&self) -> &[f32] {
        &self.offset
    }

    /// The scales.
    pub fn scale(&self) -> &[f32] {
        &self.scale
    }
}

/// Joint positions in, actions out.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalization {
    /// Applied to the measured joint positions before the observation plan.
    pub qpos: Affine,
    /// Undone on the denoised chunk.
    pub action: Affine,
}

impl Normalization {
    /// The tensors' prefix for the joint positions.
    pub const QPOS: &'static str = "normalization.qpos";
    /// The tensors' prefix for the actions.
    pub const ACTION: &'static str = "normalization.action";

    /// The statistics from a checkpoint (a [`Recorder`](crate::transformer::Recorder)
    /// records their names and shapes).
    ///
    /// # Errors
    /// Missing when a tensor is absent or has another shape; Invalid for a bad value.
    pub fn from_source(
        w: &dyn WeightSource,
        qpos_dim: usize,
        action_dim: usize,
    ) -> Result<Self, NormalizationError> {
        Ok(Self {
            qpos: Affine::from_source(w, Self::QPOS, qpos_dim)?,
            action: Affine::from_source(w, Self::ACTION, action_dim)?,
        })
    }

    /// The identity: what untrained weights carry.
    pub fn identity(qpos_dim: usize, action_dim: usize) -> Self {
        Self {
            qpos: Affine::identity(qpos_dim),
            action: Affine::identity(action_dim),
        }
    }

    /// True when both transforms are the identity.
    pub fn is_identity(&self) -> bool {
        [&self.qpos, &self.action]
            .iter()
            .all(|a| a.offset.iter().all(|o| *o == 0.0) && a.scale.iter().all(|s| *s == 1.0))
    }

    /// The four tensors' names.
    pub fn tensor_names() -> [String; 4] {
        [
            format!("{}.offset", Self::QPOS),
            format!("{}.scale", Self::QPOS),
            format!("{}.offset", Self::ACTION),
            format!("{}.scale", Self::ACTION),
        ]
    }

    /// The four tensors with their shapes (part of [`crate::policy::policy_spec`]).
    pub fn spec(qpos_dim: usize, action_dim: usize) -> Vec<TensorSpec> {
        let [qo, qs, ao, as_] = Self::tensor_names();
        vec![
            TensorSpec::new(qo, &[qpos_dim]),
            TensorSpec::new(qs, &[qpos_dim]),
            TensorSpec::new(ao, &[action_dim]),
            TensorSpec::new(as_, &[action_dim]),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::WeightSet;

    #[test]
    fn a_chunk_is_denormalised_row_by_row_and_round_trips() {
        let a = Affine::new("n", vec![1.0, -2.0], vec![0.5, 4.0]).unwrap();
        let mut chunk = [0.0, 0.0, 2.0, -1.0];
        a.denormalise(&mut chunk);
        assert_eq!(chunk, [1.0, -2.0, 2.0, -6.0]);
        let mut q = [2.0, -6.0];
        a.normalise(&mut q);
        assert_eq!(q, [2.0, -1.0]);
    }

    #[test]
    fn missing_and_bad_statistics_are_named() {
        let ws = WeightSet::new();
        let err = Normalization::from_source(&ws, 14, 14).unwrap_err();
        assert!(
            err.to_string().contains("normalization.qpos.offset"),
            "{err}"
        );
        let mut ws = WeightSet::new();
        for name in Normalization::tensor_names() {
            let v = if name.ends_with("scale") { 1.0 } else { 0.0 };
            ws.insert(&name, &[2], vec![v; 2]).unwrap();
        }
        assert!(Normalization::from_source(&ws, 2, 2).unwrap().is_identity());
        let err = Affine::new("normalization.action", vec![0.0], vec![0.0]).unwrap_err();
        assert_eq!(
            err,
            NormalizationError::Invalid {
                name: "normalization.action.scale".into(),
                index: 0,
                value: 0.0
            }
        );
    }
}
