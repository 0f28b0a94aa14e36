//! Progress along the reference, stalls, and speed tracking.
//!
//! - progress ratio: the arc length the simulated ego drove over the horizon over the log's
//!   own arc length over the same horizon, each floored at nuPlan's minimum progress of 2 m
//!   (`score_progress_threshold` of `ego_progress_along_expert_route`), so a log that barely
//!   moves cannot blow the ratio up: an ego that drives 40 m beside a log that creeps 0.3 m
//!   reads 20, not 133; both standing reads 1. Unlike nuPlan's score it is not capped at 1:
//!   driving farther than the log is reported as such;
//! - route progress: how far the ego got *along the log path* — the projection of its final
//!   position minus that of its start (extended past the path's end along the last segment),
//!   over the path's length floored at the same 2 m. Leaving the path at a turn reads as low
//!   route progress even when the ego drove on, so stalls are counted separately:
//! - stall: at the end of the horizon the simulated ego is below 0.5 m/s while the log is
//!   still moving: its mean speed over the final second is above 2 m/s (the same on every
//!   source; a log that stops at the end is not stalled behind);
//! - speed error: mean |v_sim − v_log| over the steps after the first.

use serde::{Deserialize, Serialize};

use super::drift::{dist, mean_after0};
use crate::sim::trace::{EpisodeTrace, SIM_DT};
use crate::util::geometry::{arc_length, project_on_polyline};

/// Final speed below this counts as stopped, m/s.
pub const STALL_SPEED: f64 = 0.5;
/// ... when the log's mean speed over the final second is above this, m/s.
pub const STALL_LOG_SPEED: f64 = 2.0;
/// The final stretch of the log whose mean speed decides a stall, s.
pub const STALL_WINDOW_S: f64 = 1.0;
/// nuPlan's minimum progress (`score_progress_threshold`), m: the progress ratios floor
/// both the ego's and the log's distance at it.
pub const MIN_PROGRESS_M: f64 = 2.0;

/// The progress family of one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub progress_ratio: f64,
    pub route_progress: f64,
    pub stalled: bool,
    pub speed_err_mean: f64,
}

/// Arc length of `p` projected on `path`, extended past the path's end along its last
/// segment (so an ego that drives beyond where the log stopped gets progress > 1).
fn along_extended(path: &[[f64; 2]], len: f64, p: [f64; 2]) -> f64 {
    let (s, _, _) = project_on_polyline(path, p);
    let n = path.len();
    if n < 2 || s < len - 1e-9 {
        return s;
    }
    let last = path[n - 1];
    let Some(prev) = path.iter().rev().skip(1).find(|q| dist(**q, last) > 0.1) else {
        return s;
    };
    let d = dist(*prev, last);
    let beyond =
        ((p[0] - last[0]) * (last[0] - prev[0]) + (p[1] - last[1]) * (last[1] - prev[1])) / d;
    s + beyond.max(0.0)
}

/// Progress of one trace (see the module docs).
pub fn progress(tr: &EpisodeTrace) -> Progress {
    let steps = &tr.steps;
    let n = steps.len().saturating_sub(1);
    let path: Vec<[f64; 2]> = steps.iter().map(|s| s.log.xy()).collect();
    let driven: Vec<[f64; 2]> = steps.iter().map(|s| s.sim.pose.xy()).collect();
    let log_len = arc_length(&path);
    let s_start = along_extended(&path, log_len, driven[0]);
    let s_end = along_extended(&path, log_len, driven[n]);
    let window = ((STALL_WINDOW_S / SIM_DT).round() as usize).clamp(1, n.max(1));
    let tail = &steps[n + 1 - window.min(n + 1)..];
    let log_final_speed = tail.iter().map(|s| s.log_speed).sum::<f64>() / tail.len() as f64;
    let speed_err: Vec<f64> = steps
        .iter()
        .map(|s| (s.sim.speed - s.log_speed).abs())
        .collect();
    let floor = log_len.max(MIN_PROGRESS_M);
    Progress {
        progress_ratio: arc_length(&driven).max(MIN_PROGRESS_M) / floor,
        route_progress: (s_end - s_start) / floor,
        stalled: steps[n].sim.speed < STALL_SPEED && log_final_speed > STALL_LOG_SPEED,
        speed_err_mean: mean_after0(&speed_err),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::types::Pose2;
    use crate::metrics::testing::{drive, stopped_drive, straight_drive};
    use crate::sim::dynamics::VehicleState;

    #[test]
    fn following_the_log_is_progress_one() {
        let p = progress(&straight_drive(5.0, 8.0));
        assert!(
            (p.progress_ratio - 1.0).abs() < 1e-9,
            "{}",
            p.progress_ratio
        );
        assert!((p.route_progress - 1.0).abs() < 1e-9);
        assert!(!p.stalled);
        assert_eq!(p.speed_err_mean, 0.0);
    }

    #[test]
    fn a_stopped_ego_makes_no_progress_and_stalls() {
        let p = progress(&stopped_drive(5.0, 8.0));
        // The 40 m log against nuPlan's 2 m floor of the ego's distance: 2 / 40.
        assert!((p.progress_ratio - 0.05).abs() < 1e-9 && p.route_progress.abs() < 1e-9);
        assert!(p.stalled);
        assert!((p.speed_err_mean - 5.0).abs() < 1e-9);
    }

    #[test]
    fn a_creeping_log_cannot_blow_the_ratio_up() {
        // The log creeps 0.3 m over 8 s while the ego drives 40 m: 40 / 2, not 40 / 0.3.
        let tr = drive(0.3 / 8.0, 8.0, |t, _| {
            VehicleState::new(Pose2::new(5.0 * t, 0.0, 0.0), 5.0)
        });
        let p = progress(&tr);
        assert!(
            (p.progress_ratio - 20.0).abs() < 1e-9,
            "{}",
            p.progress_ratio
        );
        assert!(!p.stalled);
        // Both standing: 1.
        let p = progress(&drive(0.0, 8.0, |_, log| VehicleState::new(log, 0.0)));
        assert_eq!((p.progress_ratio, p.route_progress), (1.0, 0.0));
    }

    #[test]
    fn stopping_with_a_log_that_stops_is_not_a_stall() {
        // The log drives 5 m/s for 6 s, then stands 2 s; the ego stops with it.
        let tr = drive(5.0, 8.0, |t, log| {
            VehicleState::new(log, if t < 6.0 { 5.0 } else { 0.0 })
        });
        let mut tr = tr;
        for s in tr.steps.iter_mut().filter(|s| s.t_us >= 6_000_000) {
            s.log_speed = 0.0;
        }
        assert!(!progress(&tr).stalled);
        // The same ego against a log still moving at the end: stalled.
        let tr = drive(5.0, 8.0, |t, log| {
            VehicleState::new(log, if t < 6.0 { 5.0 } else { 0.0 })
        });
        assert!(progress(&tr).stalled);
    }

    #[test]
    fn leaving_the_path_keeps_driven_progress_but_loses_route_progress() {
        // At the log's speed but turned 90° left after 2 s: it drove as far as the log.
        let tr = drive(5.0, 8.0, |t, _| {
            let p = if t <= 2.0 {
                Pose2::new(5.0 * t, 0.0, 0.0)
            } else {
                Pose2::new(10.0, 5.0 * (t - 2.0), std::f64::consts::FRAC_PI_2)
            };
            VehicleState::new(p, 5.0)
        });
        let p = progress(&tr);
        assert!(
            (p.progress_ratio - 1.0).abs() < 1e-9,
            "{}",
            p.progress_ratio
        );
        assert!(p.route_progress < 0.3, "{}", p.route_progress);
        assert!(!p.stalled);
    }
}
