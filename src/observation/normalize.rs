//! Feature normalisation, fitted on the train split only and stored with the checkpoint.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// Per-feature normalisation computed on the train split only and stored with the checkpoint.
/// A feature with (near) zero variance keeps scale 1, so it cannot blow up: mini_train has no
/// RIGHT command at all.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

/// Below this standard deviation a feature is only centred, not scaled.
pub const MIN_STD: f64 = 1e-6;

impl Normalizer {
    /// Fit on feature rows of equal length (the train split's).
    pub fn fit<R: AsRef<[f64]>>(rows: &[R]) -> Self {
        let d = rows.first().map_or(0, |r| r.as_ref().len());
        let n = rows.len().max(1) as f64;
        let mut mean = vec![0.0; d];
        for f in rows {
            for (m, v) in mean.iter_mut().zip(f.as_ref()) {
                *m += v / n;
            }
        }
        let mut std = vec![0.0; d];
        for f in rows {
            for ((s, v), m) in std.iter_mut().zip(f.as_ref()).zip(&mean) {
                *s += (v - m).powi(2) / n;
            }
        }
        for s in std.iter_mut() {
            *s = s.sqrt();
            if !(*s > MIN_STD) {
                *s = 1.0;
            }
        }
        Normalizer { mean, std }
    }
    /// Features this normaliser was fitted on.
    pub fn n_features(&self) -> usize {
        self.mean.len()
    }
    /// Normalise `f` (of [`Normalizer::n_features`] values) into `out`.
    pub fn apply_into(&self, f: &[f64], out: &mut [f32]) {
        debug_assert_eq!(f.len(), self.mean.len());
        for (((o, v), m), s) in out.iter_mut().zip(f).zip(&self.mean).zip(&self.std) {
            *o = ((v - m) / s) as f32;
        }
    }
    pub fn apply(&self, f: &[f64]) -> Vec<f32> {
        let mut out = vec![0.0f32; f.len()];
        self.apply_into(f, &mut out);
        out
    }
    /// Check the statistics for `n_features` features.
    pub fn check(&self, n_features: usize) -> Result<()> {
        if self.mean.len() != n_features || self.std.len() != n_features {
            bail!(
                "normalisation has {} means and {} stds, expected {n_features} features",
                self.mean.len(),
                self.std.len()
            );
        }
        if self.mean.iter().chain(&self.std).any(|v| !v.is_finite())
            || self.std.iter().any(|s| *s <= 0.0)
        {
            bail!("normalisation statistics hold a non-finite or non-positive value");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::observation::{N_FEATURES, N_HIST};

    #[test]
    fn zero_variance_feature_keeps_unit_scale() {
        let mut a = [0.0; N_FEATURES];
        a[0] = 1.0;
        let mut b = a;
        b[0] = 3.0;
        let n = Normalizer::fit(&[a, b]);
        assert_eq!(n.std[2 * N_HIST + 5 + 2], 1.0); // RIGHT never set
        let out = n.apply(&b);
        assert!(out.iter().all(|v| v.is_finite()));
        assert!((out[0] - 1.0).abs() < 1e-6);
    }
}
