//! The paper's target encodings (Zhou et al., "Residual Chain Prediction for Autonomous
//! Driving Path Planning"), as plain arithmetic on waypoints. The tensor version used for
//! training lives in `model`, and is tested against this one.
//!
//! p_t (t = 1..m) are the future positions, p_0 = 0 the current position, o_t the output.
//!
//! | encoding | output | training target | recovered positions |
//! |---|---|---|---|
//! | `relative` (Eq. 3) | position | p_t | p̂_t = o_t |
//! | `delta` (Eq. 4) | Δ'_t | Δ_t = p_t − p_{t−1} | p̂_t = Σ_{i≤t} o_i (Eq. 6) |
//! | `residual-chain` (Eq. 8, Table I row 3) | Δ'_t | r_t = p_t − Σ_{i<t} Δ'_i | p̂_t = Σ_{i≤t} o_i |
//! | `residual-chain-detached` | Δ'_t | r_t, with stop-gradient on Σ_{i<t} Δ'_i | p̂_t = Σ_{i≤t} o_i |
//!
//! The residual-chain target sums to t − 1 (Table I), not t (Eq. 8), since summing to t
//! would put o_t in its own target.

use serde::{Deserialize, Serialize};

/// A target encoding.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Hash,
    Serialize,
    Deserialize,
    clap::ValueEnum,
    PartialOrd,
    Ord,
)]
#[serde(rename_all = "kebab-case")]
pub enum Encoding {
    Relative,
    Delta,
    ResidualChain,
    ResidualChainDetached,
}

impl Encoding {
    pub const ALL: [Encoding; 4] = [
        Encoding::Relative,
        Encoding::Delta,
        Encoding::ResidualChain,
        Encoding::ResidualChainDetached,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            Encoding::Relative => "relative",
            Encoding::Delta => "delta",
            Encoding::ResidualChain => "residual-chain",
            Encoding::ResidualChainDetached => "residual-chain-detached",
        }
    }

    /// Whether outputs are per-step deltas that are summed to recover positions.
    pub fn outputs_deltas(&self) -> bool {
        !matches!(self, Encoding::Relative)
    }

    /// Positions p̂_1..p̂_m recovered from model outputs o_1..o_m.
    pub fn recover(&self, out: &[[f64; 2]]) -> Vec<[f64; 2]> {
        if !self.outputs_deltas() {
            return out.to_vec();
        }
        let mut acc = [0.0, 0.0];
        out.iter()
            .map(|o| {
                acc = [acc[0] + o[0], acc[1] + o[1]];
                acc
            })
            .collect()
    }

    /// Outputs that recover exactly the positions `p` (the inverse of [`Self::recover`]).
    pub fn encode(&self, p: &[[f64; 2]]) -> Vec<[f64; 2]> {
        if !self.outputs_deltas() {
            return p.to_vec();
        }
        let mut prev = [0.0, 0.0];
        p.iter()
            .map(|q| {
                let d = [q[0] - prev[0], q[1] - prev[1]];
                prev = *q;
                d
            })
            .collect()
    }

    /// The training target for each step, given the ground truth `p` and the model's current
    /// outputs `out` (only the residual-chain encodings depend on the outputs).
    pub fn targets(&self, p: &[[f64; 2]], out: &[[f64; 2]]) -> Vec<[f64; 2]> {
        match self {
            Encoding::Relative => p.to_vec(),
            Encoding::Delta => Encoding::Delta.encode(p),
            Encoding::ResidualChain | Encoding::ResidualChainDetached => {
                let mut chain = [0.0, 0.0]; // p_0 + Σ_{i<t} Δ'_i, with p_0 = 0
                p.iter()
                    .zip(out)
                    .map(|(q, o)| {
                        let r = [q[0] - chain[0], q[1] - chain[1]];
                        chain = [chain[0] + o[0], chain[1] + o[1]];
                        r
                    })
                    .collect()
            }
        }
    }
}

impl std::fmt::Display for Encoding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Encoding {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        Encoding::ALL
            .into_iter()
            .find(|e| e.name() == s)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "unknown encoding {s:?}; expected one of: {}",
                    Encoding::ALL.map(|e| e.name()).join(", ")
                )
            })
    }
}

/// Loss of Eq. 1 (L1) and Eq. 2 (L2), with the 1/(2m) normalisation.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Hash,
    Serialize,
    Deserialize,
    clap::ValueEnum,
    PartialOrd,
    Ord,
)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    L1,
    L2,
}

impl Loss {
    pub const ALL: [Loss; 2] = [Loss::L1, Loss::L2];
    pub fn name(&self) -> &'static str {
        match self {
            Loss::L1 => "l1",
            Loss::L2 => "l2",
        }
    }
    /// 1/(2m) Σ_t Σ_{x,y} |e| (L1) or e² (L2) over the m steps of one trajectory.
    pub fn on_positions(&self, pred: &[[f64; 2]], truth: &[[f64; 2]]) -> f64 {
        let m = truth.len() as f64;
        let sum: f64 = pred
            .iter()
            .zip(truth)
            .flat_map(|(a, b)| [a[0] - b[0], a[1] - b[1]])
            .map(|e| match self {
                Loss::L1 => e.abs(),
                Loss::L2 => e * e,
            })
            .sum();
        sum / (2.0 * m)
    }
}

impl std::fmt::Display for Loss {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Loss {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        Loss::ALL
            .into_iter()
            .find(|e| e.name() == s)
            .ok_or_else(|| anyhow::anyhow!("unknown loss {s:?}; expected one of: l1, l2"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn path() -> Vec<[f64; 2]> {
        vec![
            [1.0, 0.1],
            [2.2, 0.3],
            [3.1, 0.9],
            [4.5, 1.2],
            [6.0, 2.0],
            [7.2, 3.1],
        ]
    }

    #[test]
    fn recovery_inverts_encoding_for_every_encoding() {
        for e in Encoding::ALL {
            let rec = e.recover(&e.encode(&path()));
            for (a, b) in rec.iter().zip(path()) {
                assert!(
                    (a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12,
                    "{e}"
                );
            }
        }
    }

    #[test]
    fn residual_chain_targets_hand_computed_three_steps() {
        // p = (1,0), (3,1), (6,3); outputs o = (0.5,0), (2,2), (1,1).
        let p = [[1.0, 0.0], [3.0, 1.0], [6.0, 3.0]];
        let o = [[0.5, 0.0], [2.0, 2.0], [1.0, 1.0]];
        // r_1 = p_1 − 0 = (1,0); r_2 = p_2 − o_1 = (2.5,1); r_3 = p_3 − (o_1+o_2) = (3.5,1).
        let r = Encoding::ResidualChain.targets(&p, &o);
        assert_eq!(r, vec![[1.0, 0.0], [2.5, 1.0], [3.5, 1.0]]);
        assert_eq!(Encoding::ResidualChainDetached.targets(&p, &o), r);
        // Delta ignores the outputs: Δ = (1,0), (2,1), (3,2).
        assert_eq!(
            Encoding::Delta.targets(&p, &o),
            vec![[1.0, 0.0], [2.0, 1.0], [3.0, 2.0]]
        );
        // With perfect deltas the residual-chain target equals the delta target.
        let perfect = Encoding::Delta.encode(&p);
        assert_eq!(
            Encoding::ResidualChain.targets(&p, &perfect),
            Encoding::Delta.targets(&p, &p)
        );
    }

    #[test]
    fn loss_normalisation_is_one_over_two_m() {
        let truth = [[0.0, 0.0], [0.0, 0.0]];
        let pred = [[1.0, -1.0], [2.0, 0.0]];
        assert!((Loss::L1.on_positions(&pred, &truth) - 4.0 / 4.0).abs() < 1e-12);
        assert!((Loss::L2.on_positions(&pred, &truth) - 6.0 / 4.0).abs() < 1e-12);
    }

    #[test]
    fn names_round_trip_and_unknown_is_rejected() {
        for e in Encoding::ALL {
            assert_eq!(e.name().parse::<Encoding>().unwrap(), e);
        }
        let err = "chain".parse::<Encoding>().unwrap_err().to_string();
        assert!(
            err.contains("\"chain\"") && err.contains("residual-chain"),
            "{err}"
        );
    }
}
