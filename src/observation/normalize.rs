//! Feature normalisation, fitted on the train split only and stored with the checkpoint.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

use super::N_FEATURES;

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
    pub fn fit(inputs: &[[f64; N_FEATURES]]) -> Self {
        let n = inputs.len().max(1) as f64;
        let mut mean = vec![0.0; N_FEATURES];
        for f in inputs {
            for (m, v) in mean.iter_mut().zip(f) {
                *m += v / n;
            }
        }
        let mut std = vec![0.0; N_FEATURES];
        for f in inputs {
            for ((s, v), m) in std.iter_mut().zip(f).zip(&mean) {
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
    pub fn apply(&self, f: &[f64; N_FEATURES]) -> [f32; N_FEATURES] {
        let mut out = [0.0f32; N_FEATURES];
        for i in 0..N_FEATURES {
            out[i] = ((f[i] - self.mean[i]) / self.std[i]) as f32;
        }
        out
    }
    pub fn check(&self) -> Result<()> {
        if self.mean.len() != N_FEATURES || self.std.len() != N_FEATURES {
            bail!(
                "normalisation has {} means and {} stds, expected {N_FEATURES} features",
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
