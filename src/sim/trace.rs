//! What a rollout writes and the metrics and recordings read: one record per simulation step
//! and one per replan, plus the time constants of the loop. This module sits below both the
//! rollout and the metrics, so neither imports the other.

use serde::{Deserialize, Serialize};

use crate::data::types::Pose2;
use crate::observation::{Command, DT_WP_US, N_HIST, Observation};
use crate::sim::dynamics::{Actuation, VehicleState};

/// Simulation step, microseconds (10 Hz).
pub const SIM_DT_US: i64 = 100_000;
/// Simulation step, seconds.
pub const SIM_DT: f64 = 0.1;
/// Replanning period, microseconds (2 Hz).
pub const REPLAN_US: i64 = DT_WP_US;
/// Simulation steps per replan (2 Hz at 10 Hz).
pub const STEPS_PER_REPLAN: usize = (REPLAN_US / SIM_DT_US) as usize;
/// History needed before a start, microseconds.
pub const HISTORY_US: i64 = N_HIST as i64 * DT_WP_US;

/// One simulated step (index 0 is the state at t0).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub t_us: i64,
    pub sim: VehicleState,
    /// Reference (log or expert) pose at the same time.
    pub log: Pose2,
    pub log_speed: f64,
    /// Open-loop counterpart's pose (reset to the log at every replan).
    pub open_loop: Pose2,
    /// Actuation applied over the step that ended here (after limits and noise).
    pub applied: Actuation,
    /// Ego box overlaps an agent box (vehicle, pedestrian, cyclist).
    pub collision: bool,
    /// Agent ids (indices into the log's agents) in collision.
    pub collided_with: Vec<usize>,
    /// Some corner of the ego box is more than 0.3 m outside the drivable area; `None`
    /// without a map.
    pub offroad: Option<bool>,
    /// The drift split `[d_lat, d_lon]`, m: log replay: the signed cross-track offset from
    /// the log path (left positive) and the along-track position minus the log's at this
    /// time; highway-env: the offset from the lane centre line and the along-lane position
    /// minus the expert's. `None` where a world does not measure it.
    #[serde(default)]
    pub lat_lon: Option<[f64; 2]>,
}

/// One replan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplanRecord {
    pub t_us: i64,
    pub command: Command,
    /// Closed-loop plan in the world frame, starting at the simulated pose.
    pub closed_loop: Vec<[f64; 2]>,
    /// Open-loop plan from the log's history, starting at the log pose (empty without an
    /// open-loop counterpart).
    pub open_loop: Vec<[f64; 2]>,
    /// The closed-loop planner's observation (what it saw: the recordings draw its scene
    /// groups, on-policy training labels it). Not serialised.
    #[serde(skip)]
    pub obs: Option<Observation>,
    /// The expert's plan from the same state (world frame), when the rollout asked for
    /// labels or mixes the expert in.
    #[serde(skip)]
    pub label: Option<Vec<[f64; 2]>>,
    /// Whether the expert's plan, not the planner's, was tracked after this replan (the
    /// β-mixture of on-policy training).
    #[serde(default)]
    pub expert_drove: bool,
}

/// What one rollout wrote.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trace {
    pub steps: Vec<StepRecord>,
    pub replans: Vec<ReplanRecord>,
}

/// A whole episode: the closed-loop trace with its open-loop counterpart merged in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeTrace {
    pub scene: String,
    pub t0_us: i64,
    /// The start perturbation was mirrored (−lateral, −heading): the second of the two
    /// episodes a start gives with `perturbation.both_sides`.
    pub mirrored: bool,
    /// d at 1, 2, 3 s of the same start driven by the planner kept to its first plan
    /// ([`crate::planner::KeepFirstPlan`]): the compounding factor's reference. Empty where
    /// the world does not drive it.
    pub kept_first_plan_d: Vec<f64>,
    pub steps: Vec<StepRecord>,
    pub replans: Vec<ReplanRecord>,
}

impl EpisodeTrace {
    /// Merge a closed-loop trace and its open-loop counterpart (same steps and replans):
    /// the counterpart's poses go to `open_loop` of each step, its plans to `open_loop` of
    /// each replan. Without a counterpart the log pose stands in.
    pub fn merge(scene: &str, t0_us: i64, closed: Trace, open: Option<&Trace>) -> EpisodeTrace {
        let Trace {
            mut steps,
            mut replans,
        } = closed;
        for (i, s) in steps.iter_mut().enumerate() {
            s.open_loop = open
                .and_then(|o| o.steps.get(i))
                .map_or(s.log, |o| o.sim.pose);
        }
        if let Some(o) = open {
            for (r, o) in replans.iter_mut().zip(&o.replans) {
                r.open_loop = o.closed_loop.clone();
            }
        }
        EpisodeTrace {
            scene: scene.to_string(),
            t0_us,
            mirrored: false,
            kept_first_plan_d: Vec::new(),
            steps,
            replans,
        }
    }
}
