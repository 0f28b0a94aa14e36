//! The log expert: a planner whose plan is the log's own future poses from the decision
//! time (clamped to the log's end). Driven through the controller and dynamics like any
//! planner, it measures how much drift the loop itself adds.

use super::{Plan, Planner};
use crate::data::types::DrivingLog;
use crate::observation::{DT_WP_US, Frame, N_FUT, Observation};

/// The log's future as a plan (see the module docs).
#[derive(Clone, Copy, Debug)]
pub struct LogExpert<'a> {
    pub log: &'a DrivingLog,
}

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
    /// The log's poses at t + 0.5 … 3.0 s, exactly (no round trip through a frame).
    fn plan_world(&self, obs: &Observation) -> Vec<[f64; 2]> {
        (1..=N_FUT as i64)
            .map(|k| self.log.pose_clamped(obs.t_us + k * DT_WP_US).xy())
            .collect()
    }
}
