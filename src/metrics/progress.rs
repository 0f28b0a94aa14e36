//! Progress along the reference and speed tracking.
//!
//! - progress ratio: arc length advanced along the log path (projection of the final sim
//!   position minus projection of the start, extended past the path's end along its last
//!   segment) divided by the log path's own length; 1 for a log that barely moves.
//! - speed error: mean |v_sim − v_log| over the steps after the first.

use serde::{Deserialize, Serialize};

use super::drift::{dist, mean_after0};
use crate::sim::trace::EpisodeTrace;
use crate::util::geometry::{arc_length, project_on_polyline};

/// The progress family of one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub progress_ratio: f64,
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
    let log_len = arc_length(&path);
    let s_start = along_extended(&path, log_len, steps[0].sim.pose.xy());
    let s_end = along_extended(&path, log_len, steps[n].sim.pose.xy());
    let progress_ratio = if log_len > 0.5 {
        (s_end - s_start) / log_len
    } else {
        1.0
    };
    let speed_err: Vec<f64> = steps
        .iter()
        .map(|s| (s.sim.speed - s.log_speed).abs())
        .collect();
    Progress {
        progress_ratio,
        speed_err_mean: mean_after0(&speed_err),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::testing::{stopped_drive, straight_drive};

    #[test]
    fn following_the_log_is_progress_one() {
        let p = progress(&straight_drive(5.0, 8.0));
        assert!(
            (p.progress_ratio - 1.0).abs() < 1e-9,
            "{}",
            p.progress_ratio
        );
        assert_eq!(p.speed_err_mean, 0.0);
    }

    #[test]
    fn a_stopped_ego_makes_no_progress() {
        let p = progress(&stopped_drive(5.0, 8.0));
        assert!(p.progress_ratio.abs() < 1e-9, "{}", p.progress_ratio);
        assert!((p.speed_err_mean - 5.0).abs() < 1e-9);
    }
}
