//! Closed-loop metrics of one episode, computed from its finished [`EpisodeTrace`], and their
//! aggregates (mean, median, p90) over episodes. One file per family:
//! [`drift`] (distance and heading to the reference, time-to-divergence, the open-loop
//! counterpart), [`safety`] (collision, off-road), [`progress`] (progress along the log,
//! speed error) and [`comfort`] (nuPlan comfort bounds, kinematic feasibility).
//!
//! [`Metric`] names every aggregate metric that reports, `check` and plots use, with its
//! unit, its good direction and how `check` tolerates a change.

pub mod comfort;
pub mod drift;
pub mod progress;
pub mod safety;

use serde::{Deserialize, Serialize};

use crate::sim::trace::EpisodeTrace;
use crate::util::stats::{Summary, summarize};

pub use comfort::Comfort;
pub use drift::{DIVERGENCE_M, Drift};
pub use progress::Progress;
pub use safety::Safety;

/// Metrics of one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub scene: String,
    pub t0_us: i64,
    #[serde(flatten)]
    pub drift: Drift,
    #[serde(flatten)]
    pub safety: Safety,
    #[serde(flatten)]
    pub progress: Progress,
    #[serde(flatten)]
    pub comfort: Comfort,
    /// Mean |offset from the lane centre| (highway-env only), m.
    #[serde(default)]
    pub lane_offset_mean: Option<f64>,
    /// Mean |heading − lane heading| (highway-env only), rad.
    #[serde(default)]
    pub lane_heading_err_mean: Option<f64>,
}

/// Metrics of one episode trace.
pub fn episode_metrics(tr: &EpisodeTrace) -> EpisodeMetrics {
    EpisodeMetrics {
        scene: tr.scene.clone(),
        t0_us: tr.t0_us,
        drift: drift::drift(tr),
        safety: safety::safety(tr),
        progress: progress::progress(tr),
        comfort: comfort::comfort(tr),
        lane_offset_mean: None,
        lane_heading_err_mean: None,
    }
}

/// Which way is better.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    LowerIsBetter,
    HigherIsBetter,
}

/// How `check` tolerates a change of a metric.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tolerance {
    /// Relative to the baseline: the scenario's `thresholds.drift_rel`.
    Relative,
    /// Absolute: the scenario's `thresholds.rate_abs`.
    Absolute,
}

/// An aggregate metric of a planner row (the mean over episodes, or a rate).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Metric {
    #[serde(rename = "d_mean")]
    DMean,
    #[serde(rename = "d_final")]
    DFinal,
    #[serde(rename = "time_to_divergence_s")]
    TimeToDivergence,
    /// d(H) − d_OL(H): the compounding gap at the horizon.
    #[serde(rename = "gap_final")]
    GapFinal,
    #[serde(rename = "collision_rate")]
    CollisionRate,
    #[serde(rename = "offroad_rate")]
    OffroadRate,
}

impl Metric {
    /// Name in reports, baselines and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Metric::DMean => "d_mean",
            Metric::DFinal => "d_final",
            Metric::TimeToDivergence => "time_to_divergence_s",
            Metric::GapFinal => "gap_final",
            Metric::CollisionRate => "collision_rate",
            Metric::OffroadRate => "offroad_rate",
        }
    }
    pub fn unit(self) -> &'static str {
        match self {
            Metric::DMean | Metric::DFinal | Metric::GapFinal => "m",
            Metric::TimeToDivergence => "s",
            Metric::CollisionRate | Metric::OffroadRate => "fraction of episodes",
        }
    }
    pub fn direction(self) -> Direction {
        match self {
            Metric::TimeToDivergence => Direction::HigherIsBetter,
            _ => Direction::LowerIsBetter,
        }
    }
    pub fn tolerance(self) -> Tolerance {
        match self {
            Metric::CollisionRate | Metric::OffroadRate => Tolerance::Absolute,
            _ => Tolerance::Relative,
        }
    }
    /// The episode's value (rates: 1 or 0); `None` where the episode has none (off-road
    /// without a map).
    pub fn of_episode(self, e: &EpisodeMetrics) -> Option<f64> {
        let b = |x: bool| if x { 1.0 } else { 0.0 };
        match self {
            Metric::DMean => Some(e.drift.d_mean),
            Metric::DFinal => Some(e.drift.d_final),
            Metric::TimeToDivergence => Some(e.drift.time_to_divergence_s),
            Metric::GapFinal => Some(e.drift.d_final - e.drift.ol_d_final),
            Metric::CollisionRate => Some(b(e.safety.collision)),
            Metric::OffroadRate => e.safety.offroad.map(b),
        }
    }
    /// The row's value; `None` where it has none.
    pub fn of_aggregate(self, a: &Aggregate) -> Option<f64> {
        match self {
            Metric::DMean => Some(a.d_mean.mean),
            Metric::DFinal => Some(a.d_final.mean),
            Metric::TimeToDivergence => Some(a.time_to_divergence_s.mean),
            Metric::GapFinal => Some(a.d_final.mean - a.ol_d_final.mean),
            Metric::CollisionRate => Some(a.collision_rate),
            Metric::OffroadRate => a.offroad_rate,
        }
    }
}

/// Aggregates over episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Aggregate {
    pub episodes: usize,
    pub d_mean: Summary,
    pub d_final: Summary,
    pub d_max: Summary,
    pub heading_err_mean: Summary,
    pub time_to_divergence_s: Summary,
    pub ol_d_mean: Summary,
    pub ol_d_final: Summary,
    pub progress_ratio: Summary,
    pub speed_err_mean: Summary,
    /// Fractions of episodes.
    pub collision_rate: f64,
    /// `None` when no episode had a map.
    pub offroad_rate: Option<f64>,
    pub comfortable_rate: f64,
    pub infeasible_rate: f64,
    /// Mean over episodes of d at 1, 2, … s, of the open-loop counterpart, and of the gap.
    pub d_curve: Vec<f64>,
    pub ol_d_curve: Vec<f64>,
    pub gap_curve: Vec<f64>,
}

fn curve(eps: &[EpisodeMetrics], f: impl Fn(&EpisodeMetrics) -> &Vec<f64>) -> Vec<f64> {
    let len = eps.iter().map(|e| f(e).len()).min().unwrap_or(0);
    (0..len)
        .map(|k| eps.iter().map(|e| f(e)[k]).sum::<f64>() / eps.len() as f64)
        .collect()
}

pub fn aggregate(eps: &[EpisodeMetrics]) -> Aggregate {
    let s = |f: fn(&EpisodeMetrics) -> f64| summarize(&eps.iter().map(f).collect::<Vec<_>>());
    let rate = |f: fn(&EpisodeMetrics) -> bool| {
        if eps.is_empty() {
            0.0
        } else {
            eps.iter().filter(|e| f(e)).count() as f64 / eps.len() as f64
        }
    };
    let with_map: Vec<bool> = eps.iter().filter_map(|e| e.safety.offroad).collect();
    Aggregate {
        episodes: eps.len(),
        d_mean: s(|e| e.drift.d_mean),
        d_final: s(|e| e.drift.d_final),
        d_max: s(|e| e.drift.d_max),
        heading_err_mean: s(|e| e.drift.heading_err_mean),
        time_to_divergence_s: s(|e| e.drift.time_to_divergence_s),
        ol_d_mean: s(|e| e.drift.ol_d_mean),
        ol_d_final: s(|e| e.drift.ol_d_final),
        progress_ratio: s(|e| e.progress.progress_ratio),
        speed_err_mean: s(|e| e.progress.speed_err_mean),
        collision_rate: rate(|e| e.safety.collision),
        offroad_rate: if with_map.is_empty() {
            None
        } else {
            Some(with_map.iter().filter(|x| **x).count() as f64 / with_map.len() as f64)
        },
        comfortable_rate: rate(|e| e.comfort.comfortable),
        infeasible_rate: rate(|e| e.comfort.infeasible),
        d_curve: curve(eps, |e| &e.drift.d_at_s),
        ol_d_curve: curve(eps, |e| &e.drift.ol_d_at_s),
        gap_curve: curve(eps, |e| &e.drift.gap_at_s),
    }
}

/// Synthetic traces for the metric families' tests: a straight log at constant speed, and
/// simulated egos that follow it, stop, or drift sideways.
#[cfg(test)]
pub(crate) mod testing {
    use crate::data::types::Pose2;
    use crate::sim::dynamics::{Actuation, VehicleState};
    use crate::sim::trace::{EpisodeTrace, SIM_DT, SIM_DT_US, StepRecord};

    /// A trace of `horizon_s` along +x at `speed`, with the simulated ego at `sim(τ, log)`.
    pub fn drive(
        speed: f64,
        horizon_s: f64,
        sim: impl Fn(f64, Pose2) -> VehicleState,
    ) -> EpisodeTrace {
        let n = (horizon_s / SIM_DT).round() as usize;
        let steps = (0..=n)
            .map(|i| {
                let t = i as f64 * SIM_DT;
                let log = Pose2::new(speed * t, 0.0, 0.0);
                let s = sim(t, log);
                StepRecord {
                    t_us: i as i64 * SIM_DT_US,
                    sim: s,
                    log,
                    log_speed: speed,
                    open_loop: log,
                    applied: Actuation::default(),
                    collision: false,
                    collided_with: Vec::new(),
                    offroad: None,
                }
            })
            .collect();
        EpisodeTrace {
            scene: "synthetic".into(),
            t0_us: 0,
            steps,
            replans: Vec::new(),
        }
    }

    /// The ego exactly on the log.
    pub fn straight_drive(speed: f64, horizon_s: f64) -> EpisodeTrace {
        drive(speed, horizon_s, |_, log| VehicleState::new(log, speed))
    }

    /// The ego standing at the log's start while the log drives on.
    pub fn stopped_drive(speed: f64, horizon_s: f64) -> EpisodeTrace {
        drive(speed, horizon_s, |_, _| {
            VehicleState::new(Pose2::default(), 0.0)
        })
    }

    /// The ego beside the log, `offset(τ)` metres to its left.
    pub fn offset_drive(speed: f64, horizon_s: f64, offset: impl Fn(f64) -> f64) -> EpisodeTrace {
        drive(speed, horizon_s, |t, log| {
            VehicleState::new(Pose2::new(log.x, offset(t), 0.0), speed)
        })
    }
}
