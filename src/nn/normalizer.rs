//! Input normalisation: x ↦ (x − mean) / std per feature, with statistics from the dataset.
//!
//! As in CORL (`compute_mean_std`, `normalize_states`): std is the population standard
//! deviation plus `eps` (1e-3), so constant features map to 0 rather than blowing up. The
//! statistics are part of an agent's checkpoint, because a policy trained on normalised inputs
//! is meaningless without them. Normalisation runs on the host as batches are uploaded: it is
//! B × dim multiply-adds, and it keeps the device graph free of constant-folding work.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// CORL's `eps` for the std.
pub const DEFAULT_EPS: f32 = 1e-3;

/// Per-feature affine normaliser.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalizer {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Normalizer {
    /// The identity map on `dim` features.
    pub fn identity(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    /// Statistics of `rows` (row-major, `dim` features per row).
    pub fn from_rows(rows: &[f32], dim: usize, eps: f32) -> Result<Self> {
        if dim == 0 {
            return Ok(Self::identity(0));
        }
        if rows.is_empty() || !rows.len().is_multiple_of(dim) {
            return Err(Error::Normalizer {
                message: format!(
                    "{} values cannot be split into rows of {dim} features",
                    rows.len()
                ),
            });
        }
        let n = rows.len() / dim;
        // f64 accumulators: a million rows of f32 lose digits otherwise.
        let mut sum = vec![0.0f64; dim];
        let mut sq = vec![0.0f64; dim];
        for (i, row) in rows.chunks_exact(dim).enumerate() {
            for (j, &x) in row.iter().enumerate() {
                if !x.is_finite() {
                    return Err(Error::Normalizer {
                        message: format!("row {i} feature {j} is {x}"),
                    });
                }
                sum[j] += x as f64;
                sq[j] += (x as f64) * (x as f64);
            }
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / n as f64).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(s, m)| ((s / n as f64 - m * m).max(0.0).sqrt()) as f32 + eps)
            .collect();
        Ok(Self {
            mean: mean.into_iter().map(|m| m as f32).collect(),
            std,
        })
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Normalises `rows` (row-major, `dim` features per row) in place.
    pub fn apply(&self, rows: &mut [f32]) {
        let dim = self.dim();
        if dim == 0 {
            return;
        }
        debug_assert_eq!(rows.len() % dim, 0);
        for row in rows.chunks_exact_mut(dim) {
            for ((x, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
                *x = (*x - m) / s;
            }
        }
    }

    /// A normalised copy of `rows`.
    pub fn normalized(&self, rows: &[f32]) -> Vec<f32> {
        let mut out = rows.to_vec();
        self.apply(&mut out);
        out
    }

    /// Inverse map, for reading normalised values back in data units.
    pub fn denormalize(&self, rows: &mut [f32]) {
        let dim = self.dim();
        if dim == 0 {
            return;
        }
        for row in rows.chunks_exact_mut(dim) {
            for ((x, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
                *x = *x * s + m;
            }
        }
    }
}

/// The normalisers of an agent's inputs: observations and (if goal-conditioned) goals.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputNormalizer {
    pub obs: Normalizer,
    /// Dimension 0 when the agent has no goal input.
    pub goal: Normalizer,
}

impl InputNormalizer {
    /// No normalisation.
    pub fn identity(obs_dim: usize, goal_dim: usize) -> Self {
        Self {
            obs: Normalizer::identity(obs_dim),
            goal: Normalizer::identity(goal_dim),
        }
    }

    /// Observation statistics from `obs` rows; goals (which live in a projection of the state)
    /// from `goals` rows when given, else left unnormalised.
    pub fn from_dataset(
        obs: &[f32],
        obs_dim: usize,
        goals: Option<(&[f32], usize)>,
    ) -> Result<Self> {
        let goal = match goals {
            Some((rows, dim)) => Normalizer::from_rows(rows, dim, DEFAULT_EPS)?,
            None => Normalizer::identity(0),
        };
        Ok(Self {
            obs: Normalizer::from_rows(obs, obs_dim, DEFAULT_EPS)?,
            goal,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics_match_hand_computed_values() {
        // Feature 0: 1, 3 → mean 2, std 1; feature 1: constant 5 → std 0 (+ eps).
        let n = Normalizer::from_rows(&[1.0, 5.0, 3.0, 5.0], 2, 1e-3).unwrap();
        assert_eq!(n.mean, vec![2.0, 5.0]);
        assert!(
            (n.std[0] - 1.001).abs() < 1e-6 && (n.std[1] - 1e-3).abs() < 1e-9,
            "{:?}",
            n.std
        );
        let mut x = vec![3.0, 5.0];
        n.apply(&mut x);
        assert!((x[0] - 1.0 / 1.001).abs() < 1e-6 && x[1] == 0.0, "{x:?}");
        n.denormalize(&mut x);
        assert!((x[0] - 3.0).abs() < 1e-6 && (x[1] - 5.0).abs() < 1e-6);
    }

    #[test]
    fn bad_rows_are_errors() {
        assert!(Normalizer::from_rows(&[1.0, 2.0, 3.0], 2, 1e-3).is_err());
        assert!(Normalizer::from_rows(&[], 2, 1e-3).is_err());
        assert!(Normalizer::from_rows(&[1.0, f32::NAN], 2, 1e-3).is_err());
    }
}
