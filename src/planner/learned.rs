//! The trained MLP as a planner: normalised features → plain-Rust MLP forward → the
//! encoding's recovered positions. Inference needs no tensor library; training (burn) is in
//! `learn`, which writes the weights this module reads.

use anyhow::{Result, bail};

use super::encoding::Encoding;
use super::{Plan, Planner};
use crate::observation::{Frame, InputSet, N_FUT, N_OUT, Normalizer, ObsSpec, Observation};

/// The trained MLP with its normalisation and encoding.
#[derive(Clone, Debug)]
pub struct LearnedPlanner {
    pub label: String,
    pub encoding: Encoding,
    pub frame: Frame,
    pub inputs: InputSet,
    pub normalizer: Normalizer,
    pub mlp: InferenceMlp,
}

impl LearnedPlanner {
    pub fn new(
        label: String,
        encoding: Encoding,
        spec: ObsSpec,
        normalizer: Normalizer,
        mlp: InferenceMlp,
    ) -> Result<Self> {
        let n_in = spec.inputs.n_features();
        normalizer.check(n_in)?;
        if mlp.layers.is_empty() {
            bail!("model has no layers");
        }
        if mlp.n_in() != n_in || mlp.n_out() != N_OUT {
            bail!(
                "model maps {} inputs to {} outputs, but inputs {} have {n_in} features and plans {N_OUT} outputs",
                mlp.n_in(),
                mlp.n_out(),
                spec.inputs
            );
        }
        for (k, l) in mlp.layers.iter().enumerate() {
            if l.weight.len() != l.n_in * l.n_out || l.bias.len() != l.n_out {
                bail!(
                    "layer {k} ({} → {}) has {} weights and {} biases",
                    l.n_in,
                    l.n_out,
                    l.weight.len(),
                    l.bias.len()
                );
            }
            if k > 0 && mlp.layers[k - 1].n_out != l.n_in {
                bail!(
                    "layer {k} takes {} inputs but layer {} gives {}",
                    l.n_in,
                    k - 1,
                    mlp.layers[k - 1].n_out
                );
            }
            if let Some(v) = l.weight.iter().chain(&l.bias).find(|v| !v.is_finite()) {
                bail!("layer {k} holds a non-finite weight ({v}); every weight must be finite");
            }
        }
        Ok(LearnedPlanner {
            label,
            encoding,
            frame: spec.frame,
            inputs: spec.inputs,
            normalizer,
            mlp,
        })
    }
}

fn to_plan(pts: &[[f64; 2]]) -> Plan {
    let mut out = [[0.0; 2]; N_FUT];
    out.copy_from_slice(&pts[..N_FUT]);
    out
}

impl Planner for LearnedPlanner {
    fn name(&self) -> String {
        self.label.clone()
    }
    fn frame(&self) -> Frame {
        self.frame
    }
    fn inputs(&self) -> InputSet {
        self.inputs
    }
    fn plan(&self, obs: &Observation) -> Plan {
        let x = self.normalizer.apply(&obs.features(self.inputs));
        let o = self.mlp.forward(&x);
        let out: Vec<[f64; 2]> = o.chunks(2).map(|c| [c[0] as f64, c[1] as f64]).collect();
        to_plan(&self.encoding.recover(&out))
    }
}

/// One dense layer, weight row-major `[n_in][n_out]`.
#[derive(Clone, Debug, PartialEq)]
pub struct DenseLayer {
    pub n_in: usize,
    pub n_out: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

/// The trained MLP as plain arrays: ReLU after every layer but the last.
#[derive(Clone, Debug, PartialEq)]
pub struct InferenceMlp {
    pub layers: Vec<DenseLayer>,
}

impl InferenceMlp {
    pub fn n_in(&self) -> usize {
        self.layers.first().map_or(0, |l| l.n_in)
    }
    pub fn n_out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.n_out)
    }

    /// Forward one input vector.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut h = x.to_vec();
        let last = self.layers.len().saturating_sub(1);
        for (k, l) in self.layers.iter().enumerate() {
            let mut out = l.bias.clone();
            for (i, &xi) in h.iter().enumerate() {
                let row = &l.weight[i * l.n_out..(i + 1) * l.n_out];
                for (o, w) in out.iter_mut().zip(row) {
                    *o += xi * w;
                }
            }
            if k != last {
                for o in out.iter_mut() {
                    *o = o.max(0.0);
                }
            }
            h = out;
        }
        h
    }
}
