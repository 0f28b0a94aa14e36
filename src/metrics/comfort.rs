//! Comfort and kinematic feasibility of the simulated motion.
//!
//! - comfort (nuPlan bounds): longitudinal accel in [−4.05, 2.40] m/s², |lateral accel| ≤
//!   4.89 m/s², |yaw rate| ≤ 0.95 rad/s, |yaw accel| ≤ 1.93 rad/s², |longitudinal jerk| ≤
//!   4.13 m/s³, |jerk| ≤ 8.37 m/s³, all at every step; from the simulated states at 10 Hz.
//! - kinematic infeasibility (Waymax's inverse bicycle): from consecutive simulated poses,
//!   |a| > 10.4 m/s² or |κ| > 0.3 1/m at some step.

use serde::{Deserialize, Serialize};

use super::drift::dist;
use crate::data::types::wrap_angle;
use crate::sim::trace::{EpisodeTrace, SIM_DT};

/// nuPlan comfort bounds.
pub const LON_ACCEL_MIN: f64 = -4.05;
pub const LON_ACCEL_MAX: f64 = 2.40;
pub const LAT_ACCEL_MAX: f64 = 4.89;
pub const YAW_RATE_MAX: f64 = 0.95;
pub const YAW_ACCEL_MAX: f64 = 1.93;
pub const LON_JERK_MAX: f64 = 4.13;
pub const JERK_MAX: f64 = 8.37;
/// Waymax kinematic-infeasibility thresholds.
pub const INFEASIBLE_ACCEL: f64 = 10.4;
pub const INFEASIBLE_CURVATURE: f64 = 0.3;

/// The comfort family of one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Comfort {
    pub comfortable: bool,
    /// The bounds broken at some step, in the order first broken.
    pub comfort_violations: Vec<String>,
    pub infeasible: bool,
}

/// The nuPlan bounds broken over the trace.
fn violations(tr: &EpisodeTrace) -> Vec<String> {
    let steps = &tr.steps;
    let mut out: Vec<String> = Vec::new();
    let mut flag = |name: &str, bad: bool| {
        if bad && !out.iter().any(|v| v == name) {
            out.push(name.to_string());
        }
    };
    for k in 1..steps.len() {
        let (a, b) = (&steps[k - 1].sim, &steps[k].sim);
        let lon = b.accel;
        let lat = b.speed * b.yaw_rate;
        let lat_prev = a.speed * a.yaw_rate;
        flag("lon_accel", !(LON_ACCEL_MIN..=LON_ACCEL_MAX).contains(&lon));
        flag("lat_accel", lat.abs() > LAT_ACCEL_MAX);
        flag("yaw_rate", b.yaw_rate.abs() > YAW_RATE_MAX);
        flag(
            "yaw_accel",
            ((b.yaw_rate - a.yaw_rate) / SIM_DT).abs() > YAW_ACCEL_MAX,
        );
        let jerk_lon = (b.accel - a.accel) / SIM_DT;
        let jerk_lat = (lat - lat_prev) / SIM_DT;
        flag("lon_jerk", jerk_lon.abs() > LON_JERK_MAX);
        flag("jerk", jerk_lon.hypot(jerk_lat) > JERK_MAX);
    }
    out
}

/// Whether the inverse bicycle of consecutive poses breaks Waymax's bounds.
fn infeasible(tr: &EpisodeTrace) -> bool {
    let steps = &tr.steps;
    let n = steps.len().saturating_sub(1);
    let v: Vec<f64> = (1..=n)
        .map(|k| dist(steps[k].sim.pose.xy(), steps[k - 1].sim.pose.xy()) / SIM_DT)
        .collect();
    let mut bad = false;
    for k in 1..=n {
        let ds = v[k - 1] * SIM_DT;
        if ds > 0.05 {
            let kappa = wrap_angle(steps[k].sim.pose.yaw - steps[k - 1].sim.pose.yaw) / ds;
            bad |= kappa.abs() > INFEASIBLE_CURVATURE;
        }
        if k >= 2 {
            bad |= ((v[k - 1] - v[k - 2]) / SIM_DT).abs() > INFEASIBLE_ACCEL;
        }
    }
    bad
}

/// Comfort of one trace (see the module docs).
pub fn comfort(tr: &EpisodeTrace) -> Comfort {
    let comfort_violations = violations(tr);
    Comfort {
        comfortable: comfort_violations.is_empty(),
        comfort_violations,
        infeasible: infeasible(tr),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::testing::{stopped_drive, straight_drive};

    #[test]
    fn a_steady_drive_is_comfortable_and_feasible() {
        let c = comfort(&straight_drive(5.0, 4.0));
        assert!(c.comfortable && !c.infeasible, "{c:?}");
    }

    #[test]
    fn a_hard_brake_and_a_sharp_jump_are_flagged() {
        let mut tr = straight_drive(5.0, 4.0);
        tr.steps[10].sim.accel = -6.0;
        let c = comfort(&tr);
        assert!(!c.comfortable);
        assert_eq!(c.comfort_violations[0], "lon_accel");
        assert!(c.comfort_violations.contains(&"lon_jerk".to_string()));
        // A 3 m sideways jump in one step: |κ| far beyond 0.3 1/m.
        let mut tr = stopped_drive(5.0, 4.0);
        tr.steps[5].sim.pose.y += 3.0;
        tr.steps[5].sim.pose.yaw = 1.0;
        assert!(comfort(&tr).infeasible);
    }
}
