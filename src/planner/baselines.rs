//! The two baselines every table carries: constant velocity, and ridge-stabilised least
//! squares from the same normalised features to the 6 positions.

use anyhow::{Context, Result, bail};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::{Plan, Planner};
use crate::observation::{DT_WP, Frame, InputSet, N_OUT, Normalizer, Observation, Window};

/// Constant velocity: the current speed, straight ahead along the current heading.
#[derive(Clone, Copy, Debug)]
pub struct ConstantVelocity {
    pub frame: Frame,
}

impl Planner for ConstantVelocity {
    fn name(&self) -> String {
        "constant-velocity".into()
    }
    fn frame(&self) -> Frame {
        self.frame
    }
    fn plan(&self, obs: &Observation) -> Plan {
        let input = &obs.input;
        let (c, s) = (input.heading.cos(), input.heading.sin());
        let v = input.speed.max(0.0);
        std::array::from_fn(|k| {
            let d = v * DT_WP * (k + 1) as f64;
            [d * c, d * s]
        })
    }
}

/// Ridge-stabilised least squares from the normalised features (plus a bias) to positions.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LinearRegression {
    pub frame: Frame,
    pub inputs: InputSet,
    pub normalizer: Normalizer,
    /// Row-major `(features + 1) × N_OUT`, last row the bias.
    pub weights: Vec<f64>,
}

/// Ridge term on the normalised features (not on the bias); it only keeps constant
/// features (an unseen command, the constant heading of the ego frame) from making the
/// normal equations singular.
pub const RIDGE: f64 = 1e-6;

impl LinearRegression {
    /// Fit on `windows` (their observations' frame and input groups) normalised by
    /// `normalizer`.
    pub fn fit(windows: &[Window], normalizer: &Normalizer) -> Result<Self> {
        let n = windows.len();
        if n == 0 {
            bail!("linear regression needs at least one window");
        }
        let (frame, inputs) = (windows[0].obs.frame, windows[0].obs.inputs);
        let nf = inputs.n_features();
        normalizer.check(nf)?;
        let d = nf + 1;
        let rows: Vec<Vec<f32>> = windows
            .iter()
            .map(|w| normalizer.apply(&w.obs.features(inputs)))
            .collect();
        let x = DMatrix::from_fn(n, d, |i, j| if j == nf { 1.0 } else { rows[i][j] as f64 });
        let y = DMatrix::from_fn(n, N_OUT, |i, j| windows[i].future[j / 2][j % 2]);
        let mut xtx = x.transpose() * &x;
        for j in 0..nf {
            xtx[(j, j)] += RIDGE * n as f64;
        }
        let xty = x.transpose() * y;
        let w = xtx
            .cholesky()
            .context("linear regression: the normal equations are singular")?
            .solve(&xty);
        let weights = (0..d)
            .flat_map(|i| (0..N_OUT).map(move |j| (i, j)))
            .map(|(i, j)| w[(i, j)])
            .collect();
        Ok(LinearRegression {
            frame,
            inputs,
            normalizer: normalizer.clone(),
            weights,
        })
    }
}

impl Planner for LinearRegression {
    fn name(&self) -> String {
        "linear-regression".into()
    }
    fn frame(&self) -> Frame {
        self.frame
    }
    fn inputs(&self) -> InputSet {
        self.inputs
    }
    fn plan(&self, obs: &Observation) -> Plan {
        let x = self.normalizer.apply(&obs.features(self.inputs));
        let mut out = [0.0; N_OUT];
        for (j, o) in out.iter_mut().enumerate() {
            let mut acc = self.weights[x.len() * N_OUT + j];
            for (i, xi) in x.iter().enumerate() {
                acc += *xi as f64 * self.weights[i * N_OUT + j];
            }
            *o = acc;
        }
        std::array::from_fn(|k| [out[2 * k], out[2 * k + 1]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::types::Pose2;
    use crate::observation::{Actor, Command, N_FUT, N_HIST, PlannerInput};

    #[test]
    fn constant_velocity_goes_straight_in_the_ego_frame() {
        let input = PlannerInput {
            past: [[0.0; 2]; N_HIST],
            speed: 4.0,
            accel: 0.0,
            yaw_rate: 0.0,
            heading: 0.0,
            command: Command::Forward,
        };
        let obs = Observation {
            t_us: 0,
            origin: Pose2::default(),
            frame: Frame::Ego,
            inputs: InputSet::ego(),
            input,
            scene: Default::default(),
        };
        let p = ConstantVelocity { frame: Frame::Ego }.plan(&obs);
        assert_eq!(p[0], [2.0, 0.0]);
        assert!((p[5][0] - 12.0).abs() < 1e-12 && p[5][1] == 0.0);
    }

    #[test]
    fn linear_regression_recovers_a_linear_map() {
        // future_k = (speed·0.5·(k+1), 0): exactly linear in the speed feature.
        let windows: Vec<Window> = (0..50)
            .map(|i| {
                let v = i as f64 * 0.3;
                let input = PlannerInput {
                    past: [[-v * 2.0, 0.0], [-v * 1.5, 0.0], [-v, 0.0], [-v * 0.5, 0.0]],
                    speed: v,
                    accel: (i % 3) as f64,
                    yaw_rate: 0.0,
                    heading: 0.0,
                    command: Command::Forward,
                };
                Window {
                    scene: "s".into(),
                    actor: Actor::Ego,
                    obs: Observation {
                        t_us: i,
                        origin: Pose2::default(),
                        frame: Frame::Ego,
                        inputs: InputSet::ego(),
                        input,
                        scene: Default::default(),
                    },
                    future: std::array::from_fn(|k| [v * 0.5 * (k + 1) as f64, 0.0]),
                    mirrored: false,
                }
            })
            .collect();
        let feats: Vec<_> = windows
            .iter()
            .map(|w| w.obs.features(InputSet::ego()))
            .collect();
        let norm = Normalizer::fit(&feats);
        let lr = LinearRegression::fit(&windows, &norm).unwrap();
        let p = lr.plan(&windows[17].obs);
        for k in 0..N_FUT {
            assert!(
                (p[k][0] - windows[17].future[k][0]).abs() < 1e-3,
                "{:?}",
                p[k]
            );
        }
    }
}
