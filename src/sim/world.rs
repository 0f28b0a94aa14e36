//! The [`World`] a rollout drives: whatever advances the ego under an actuation and knows
//! the reference (expert) state and what an observation needs. Implemented by the log-replay
//! worlds ([`super::log_replay::LogReplay`] over any [`super::dynamics::Dynamics`], and
//! [`super::log_replay::OpenLoopReplay`], reset to the log at every replan) and by
//! highway-env ([`super::highway::HighwayEnv`]).

use anyhow::Result;

use crate::observation::{Command, NoScene, Observation, PoseHistory, SceneSource};
use crate::sim::dynamics::{Actuation, VehicleState};
use crate::sim::rollout::Probe;
use crate::sim::trace::StepRecord;

pub trait World {
    /// Episode name (the scene), for traces and errors.
    fn name(&self) -> &str;
    /// Start time, µs.
    fn t0(&self) -> i64;
    /// Current time, µs.
    fn now(&self) -> i64;
    /// Whether the episode has ended (horizon reached, or a crash in highway-env).
    fn done(&self) -> bool;
    /// The ego state the controller tracks from.
    fn ego(&self) -> VehicleState;
    /// The ego's pose history up to now (world frame): the observation's past positions and
    /// its causal speed, acceleration and yaw rate come from it.
    fn history(&self) -> &dyn PoseHistory;
    /// The driving command now (from the reference's future).
    fn command(&self) -> Command;
    /// What the scene-aware observation groups read (route, agents, road); the default has
    /// none, so only `ego` planners can drive the world.
    fn scene(&self) -> &dyn SceneSource {
        &NoScene
    }
    /// The expert's plan from the current state (world frame, the 6 waypoints at 0.5 s):
    /// log replay's recovery expert, highway-env's IDM/MOBIL expert queried on a copy of the
    /// environment. `None`: this world has no expert that labels any state.
    fn expert_plan(&self, _obs: &Observation) -> Result<Option<Vec<[f64; 2]>>> {
        Ok(None)
    }
    /// Called at each replan, before the observation is built (the open-loop world resets
    /// the ego to the log here).
    fn begin_replan(&mut self) -> Result<()> {
        Ok(())
    }
    /// How many more steps the episode takes at most, when known (the trace reserves room
    /// for them); 0 when not known.
    fn steps_left(&self) -> usize {
        0
    }
    /// Advance one step with `cmd` held over it; `probe` times the world's own stages.
    fn step(&mut self, cmd: Actuation, probe: &mut dyn Probe) -> Result<()>;
    /// The record of the current step.
    fn record(&self) -> StepRecord;
}
