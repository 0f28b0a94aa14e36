//! Planners ("agents" in Waymax's terms): anything that maps an [`Observation`] to 6 future
//! positions in the observation's frame — the learned MLP ([`learned`]), the two sanity
//! baselines every table carries ([`baselines`]: constant velocity and least-squares linear
//! regression on the same features), and the log expert ([`expert`]) that validates the loop.
//! The target encodings that turn network outputs into positions are in [`encoding`].

pub mod baselines;
pub mod encoding;
pub mod expert;
pub mod kept;
pub mod learned;
pub mod recovery;

use crate::observation::{Frame, InputSet, N_FUT, ObsSpec, Observation};

pub use baselines::{ConstantVelocity, LinearRegression, RIDGE};
pub use expert::LogExpert;
pub use kept::KeepFirstPlan;
pub use learned::{DenseLayer, InferenceMlp, LearnedPlanner};
pub use recovery::{RECOVERY_TAU_S, RecoveryExpert, recovery_plan, recovery_plan_world};

/// Six predicted positions in the observation's frame.
pub type Plan = [[f64; 2]; N_FUT];

pub trait Planner: Sync {
    /// Short name for tables.
    fn name(&self) -> String;
    /// The frame this planner's inputs and outputs use.
    fn frame(&self) -> Frame;
    /// The input groups it observes (the rollout builds exactly these).
    fn inputs(&self) -> InputSet {
        InputSet::ego()
    }
    /// Frame and inputs together.
    fn spec(&self) -> ObsSpec {
        ObsSpec {
            frame: self.frame(),
            inputs: self.inputs(),
        }
    }
    /// Six positions in the observation's frame.
    fn plan(&self, obs: &Observation) -> Plan;
    /// The plan in the world frame (the default maps [`Planner::plan`] through the
    /// observation's frame).
    fn plan_world(&self, obs: &Observation) -> Vec<[f64; 2]> {
        self.plan(obs).iter().map(|p| obs.to_world(*p)).collect()
    }
    /// [`Planner::plan_world`] for several observations at once (the lockstep rollout's
    /// replans across episodes). Entry i must equal `plan_world(obs[i])` bit for bit; the
    /// default calls it per observation, the MLP shares one matrix product per layer.
    fn plan_world_batch(&self, obs: &[&Observation]) -> Vec<Vec<[f64; 2]>> {
        obs.iter().map(|o| self.plan_world(o)).collect()
    }
}
