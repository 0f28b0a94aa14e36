//! The log expert: a planner whose plan is the log's own future poses from the decision
//! time; past the log's end it carries the last pose on at the last speed, so that a plan
//! reaching beyond the log does not read as a stop (clamped to the last pose it made the
//! controller brake in the final 3 s of every log). Driven through the controller and
//! dynamics like any planner, it measures how much drift the loop itself adds.

use super::{Plan, Planner};
use crate::data::types::DrivingLog;
use crate::observation::{DT_WP_US, Frame, N_FUT, Observation};

/// The log's future as a plan (see the module docs).
#[derive(Clone, Copy, Debug)]
pub struct LogExpert<'a> {
    pub log: &'a DrivingLog,
}

/// Offsets of the poses each plan waypoint averages, µs. The 10 Hz ego poses of the nuScenes
/// mini tables (rebuilt from the CAN bus) jump by up to 0.4 m for a single sample (an
/// implied ±41 m/s²); tracking such a jump made the controller brake and accelerate at its
/// limits, which is the planner's plan, not the driver's motion. A 0.4 s mean removes it
/// and moves a smooth path by millimetres.
pub const SMOOTH_US: [i64; 5] = [-200_000, -100_000, 0, 100_000, 200_000];

/// Name of the expert's report row.
pub const EXPERT_NAME: &str = "expert-log";

impl Planner for LogExpert<'_> {
    fn name(&self) -> String {
        EXPERT_NAME.into()
    }
    fn frame(&self) -> Frame {
        Frame::Ego
    }
    fn plan(&self, obs: &Observation) -> Plan {
        let w = self.plan_world(obs);
        std::array::from_fn(|k| obs.frame.to_frame(&obs.origin, w[k]))
    }
    /// The log's positions at t + 0.5 … 3.0 s (no round trip through a frame), each the
    /// mean of the 5 poses 0.1 s apart around it (see [`SMOOTH_US`]).
    fn plan_world(&self, obs: &Observation) -> Vec<[f64; 2]> {
        (1..=N_FUT as i64)
            .map(|k| {
                let t = obs.t_us + k * DT_WP_US;
                let pts: Vec<[f64; 2]> = SMOOTH_US
                    .iter()
                    .map(|d| self.log.pose_extrapolated(t + d).xy())
                    .collect();
                let n = pts.len() as f64;
                [
                    pts.iter().map(|p| p[0]).sum::<f64>() / n,
                    pts.iter().map(|p| p[1]).sum::<f64>() / n,
                ]
            })
            .collect()
    }
}
