//! Open-loop evaluation: the planner fed the log's own history, scored against the log's
//! future. Every encoding is scored on recovered positions.
//!
//! Definitions (per window, m = 6 steps at 0.5 s, e_k = ‖p̂_k − p_k‖):
//! - loss L1 / L2: the paper's Eq. 1 / Eq. 2 on positions, 1/(2m) Σ_k Σ_{x,y} |·| or (·)²;
//! - ADE = mean_k e_k, FDE = e_6;
//! - L2 at T ∈ {1, 2, 3} s, ST-P3 / AD-MLP / VAD convention: mean of e_k over k ≤ 2T;
//!   UniAD convention: e_{2T};
//! - collision at T: the ego footprint (4.084 × 1.73 m, heading from consecutive predicted
//!   points) placed at p̂_k overlaps an annotated vehicle, pedestrian or cyclist box at the
//!   same future keyframe. Steps where the expert itself overlaps are excluded. Reported in
//!   both conventions as for L2 (ST-P3: the mean per-step rate over k ≤ 2T; UniAD: the rate
//!   at k = 2T).

use serde::{Deserialize, Serialize};
use std::collections::HashMap;

use crate::data::types::{DrivingLog, EGO_LENGTH, EGO_WIDTH};
use crate::observation::{Actor, DT_WP_US, N_FUT, Window};
use crate::planner::encoding::Loss;
use crate::planner::{Plan, Planner};
use crate::util::geometry::Obb;

/// Per-window scores.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WindowScore {
    pub scene: String,
    pub t0_us: i64,
    pub loss_l1: f64,
    pub loss_l2: f64,
    pub ade: f64,
    pub fde: f64,
    /// e_k for k = 1..6.
    pub err: [f64; N_FUT],
    /// Collision of the predicted footprint at step k; `None` when not scored (the expert
    /// overlaps there, the window is not the ego's, or it is a mirrored copy).
    pub collision: [Option<bool>; N_FUT],
}

/// Aggregates over windows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct OpenLoopMetrics {
    pub windows: usize,
    pub loss_l1: f64,
    pub loss_l2: f64,
    pub ade: f64,
    pub fde: f64,
    /// ST-P3 / AD-MLP / VAD: mean of per-step L2 over steps up to 2T, T = 1, 2, 3 s.
    pub l2_stp3: [f64; 3],
    /// UniAD: L2 at step 2T.
    pub l2_uniad: [f64; 3],
    /// Collision rate (%), ST-P3 convention.
    pub collision_stp3: [f64; 3],
    /// Collision rate (%), UniAD convention.
    pub collision_uniad: [f64; 3],
}

/// An open-loop metric of the tables and paired comparisons.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OlMetric {
    LossL1,
    LossL2,
    Ade,
    Fde,
    /// ST-P3 / AD-MLP / VAD: mean per-step L2 up to T.
    #[serde(rename = "l2_1s")]
    L2At1s,
    #[serde(rename = "l2_2s")]
    L2At2s,
    #[serde(rename = "l2_3s")]
    L2At3s,
    /// UniAD: the L2 at T.
    #[serde(rename = "l2_uniad_1s")]
    L2UniadAt1s,
    #[serde(rename = "l2_uniad_2s")]
    L2UniadAt2s,
    #[serde(rename = "l2_uniad_3s")]
    L2UniadAt3s,
    /// Collision rate (%) up to 3 s, ST-P3 convention.
    #[serde(rename = "col_3s")]
    CollisionAt3s,
}

impl OlMetric {
    /// The metrics of the tables, in column order.
    pub const TABLE: [OlMetric; 9] = [
        OlMetric::LossL1,
        OlMetric::LossL2,
        OlMetric::Ade,
        OlMetric::Fde,
        OlMetric::L2At1s,
        OlMetric::L2At2s,
        OlMetric::L2At3s,
        OlMetric::L2UniadAt3s,
        OlMetric::CollisionAt3s,
    ];
    pub fn name(self) -> &'static str {
        match self {
            OlMetric::LossL1 => "loss_l1",
            OlMetric::LossL2 => "loss_l2",
            OlMetric::Ade => "ade",
            OlMetric::Fde => "fde",
            OlMetric::L2At1s => "l2_1s",
            OlMetric::L2At2s => "l2_2s",
            OlMetric::L2At3s => "l2_3s",
            OlMetric::L2UniadAt1s => "l2_uniad_1s",
            OlMetric::L2UniadAt2s => "l2_uniad_2s",
            OlMetric::L2UniadAt3s => "l2_uniad_3s",
            OlMetric::CollisionAt3s => "col_3s",
        }
    }
    /// The loss a model was trained with.
    pub fn loss(l: Loss) -> OlMetric {
        match l {
            Loss::L1 => OlMetric::LossL1,
            Loss::L2 => OlMetric::LossL2,
        }
    }
    /// Over a set of windows.
    pub fn of_aggregate(self, m: &OpenLoopMetrics) -> f64 {
        match self {
            OlMetric::LossL1 => m.loss_l1,
            OlMetric::LossL2 => m.loss_l2,
            OlMetric::Ade => m.ade,
            OlMetric::Fde => m.fde,
            OlMetric::L2At1s => m.l2_stp3[0],
            OlMetric::L2At2s => m.l2_stp3[1],
            OlMetric::L2At3s => m.l2_stp3[2],
            OlMetric::L2UniadAt1s => m.l2_uniad[0],
            OlMetric::L2UniadAt2s => m.l2_uniad[1],
            OlMetric::L2UniadAt3s => m.l2_uniad[2],
            OlMetric::CollisionAt3s => m.collision_stp3[2],
        }
    }
    /// Of one window; `None` for the collision rate (not a per-window figure).
    pub fn of_window(self, s: &WindowScore) -> Option<f64> {
        Some(match self {
            OlMetric::LossL1 => s.loss_l1,
            OlMetric::LossL2 => s.loss_l2,
            OlMetric::Ade => s.ade,
            OlMetric::Fde => s.fde,
            OlMetric::L2At1s => s.err[..2].iter().sum::<f64>() / 2.0,
            OlMetric::L2At2s => s.err[..4].iter().sum::<f64>() / 4.0,
            OlMetric::L2At3s => s.err.iter().sum::<f64>() / 6.0,
            OlMetric::L2UniadAt1s => s.err[1],
            OlMetric::L2UniadAt2s => s.err[3],
            OlMetric::L2UniadAt3s => s.err[5],
            OlMetric::CollisionAt3s => return None,
        })
    }
}

/// Agent boxes of a log at time `t_us` (collision partners only).
pub fn agent_boxes_at(log: &DrivingLog, t_us: i64) -> Vec<Obb> {
    log.agents
        .iter()
        .filter(|a| a.class.is_collision_partner())
        .filter_map(|a| {
            a.pose_at(t_us)
                .map(|p| Obb::from_pose(&p, a.size[1], a.size[0]))
        })
        .collect()
}

/// Steps shorter than this keep the previous heading (a standing car's tiny predicted
/// jitter must not spin its footprint), metres.
pub const MIN_HEADING_STEP: f64 = 0.5;

/// Heading of each point of a polyline that starts at `start`, from consecutive points
/// (the previous heading is kept across steps shorter than [`MIN_HEADING_STEP`]).
pub fn headings_along(start: [f64; 2], start_yaw: f64, pts: &[[f64; 2]]) -> Vec<f64> {
    let mut prev = start;
    let mut yaw = start_yaw;
    pts.iter()
        .map(|p| {
            let (dx, dy) = (p[0] - prev[0], p[1] - prev[1]);
            if dx * dx + dy * dy > MIN_HEADING_STEP * MIN_HEADING_STEP {
                yaw = dy.atan2(dx);
            }
            prev = *p;
            yaw
        })
        .collect()
}

/// Score one window's plan.
pub fn score_window(w: &Window, plan: &Plan, log: Option<&DrivingLog>) -> WindowScore {
    let err: [f64; N_FUT] = std::array::from_fn(|k| {
        let (dx, dy) = (plan[k][0] - w.future[k][0], plan[k][1] - w.future[k][1]);
        (dx * dx + dy * dy).sqrt()
    });
    let mut collision = [None; N_FUT];
    if let (Some(log), Actor::Ego, false) = (log, &w.actor, w.mirrored) {
        let world = |p: [f64; 2]| w.to_world(p);
        let pred: Vec<[f64; 2]> = plan.iter().map(|p| world(*p)).collect();
        let truth: Vec<[f64; 2]> = w.future.iter().map(|p| world(*p)).collect();
        let o = w.obs.origin.xy();
        let pred_yaw = headings_along(o, w.obs.origin.yaw, &pred);
        for k in 0..N_FUT {
            let t = w.t0_us() + (k as i64 + 1) * DT_WP_US;
            let agents = agent_boxes_at(log, t);
            let expert_yaw = log.ego_pose_at(t).map_or(w.obs.origin.yaw, |p| p.yaw);
            let expert = Obb {
                center: truth[k],
                yaw: expert_yaw,
                length: EGO_LENGTH,
                width: EGO_WIDTH,
            };
            if agents.iter().any(|a| a.overlaps(&expert)) {
                continue;
            }
            let ego = Obb {
                center: pred[k],
                yaw: pred_yaw[k],
                length: EGO_LENGTH,
                width: EGO_WIDTH,
            };
            collision[k] = Some(agents.iter().any(|a| a.overlaps(&ego)));
        }
    }
    WindowScore {
        scene: w.scene.clone(),
        t0_us: w.t0_us(),
        loss_l1: Loss::L1.on_positions(plan, &w.future),
        loss_l2: Loss::L2.on_positions(plan, &w.future),
        ade: err.iter().sum::<f64>() / N_FUT as f64,
        fde: err[N_FUT - 1],
        err,
        collision,
    }
}

/// Plan and score every window. `logs` supplies agents for collisions (by scene name).
pub fn evaluate(
    planner: &dyn Planner,
    windows: &[Window],
    logs: &[DrivingLog],
) -> Vec<WindowScore> {
    let by_name: HashMap<&str, &DrivingLog> = logs.iter().map(|l| (l.name.as_str(), l)).collect();
    windows
        .iter()
        .map(|w| {
            score_window(
                w,
                &planner.plan(&w.obs),
                by_name.get(w.scene.as_str()).copied(),
            )
        })
        .collect()
}

/// Aggregate window scores.
pub fn aggregate(scores: &[WindowScore]) -> OpenLoopMetrics {
    let n = scores.len();
    if n == 0 {
        return OpenLoopMetrics::default();
    }
    let mean = |f: &dyn Fn(&WindowScore) -> f64| scores.iter().map(f).sum::<f64>() / n as f64;
    let step_err = |k: usize| mean(&|s| s.err[k]);
    let col_rate = |k: usize| {
        let scored: Vec<bool> = scores.iter().filter_map(|s| s.collision[k]).collect();
        if scored.is_empty() {
            0.0
        } else {
            100.0 * scored.iter().filter(|c| **c).count() as f64 / scored.len() as f64
        }
    };
    let upto =
        |f: &dyn Fn(usize) -> f64, steps: usize| (0..steps).map(f).sum::<f64>() / steps as f64;
    OpenLoopMetrics {
        windows: n,
        loss_l1: mean(&|s| s.loss_l1),
        loss_l2: mean(&|s| s.loss_l2),
        ade: mean(&|s| s.ade),
        fde: mean(&|s| s.fde),
        l2_stp3: std::array::from_fn(|t| upto(&step_err, 2 * (t + 1))),
        l2_uniad: std::array::from_fn(|t| step_err(2 * (t + 1) - 1)),
        collision_stp3: std::array::from_fn(|t| upto(&col_rate, 2 * (t + 1))),
        collision_uniad: std::array::from_fn(|t| col_rate(2 * (t + 1) - 1)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conventions_differ_as_defined() {
        let mk = |e: [f64; 6]| WindowScore {
            scene: "s".into(),
            t0_us: 0,
            loss_l1: 0.0,
            loss_l2: 0.0,
            ade: e.iter().sum::<f64>() / 6.0,
            fde: e[5],
            err: e,
            collision: [
                Some(false),
                Some(true),
                None,
                Some(false),
                Some(false),
                Some(true),
            ],
        };
        let m = aggregate(&[mk([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])]);
        assert_eq!(m.l2_uniad, [2.0, 4.0, 6.0]);
        assert_eq!(m.l2_stp3, [1.5, 2.5, 3.5]);
        assert_eq!(m.collision_uniad, [100.0, 0.0, 100.0]);
        // Step 3 is excluded (rate 0 over no scored windows).
        assert_eq!(m.collision_stp3[0], 50.0);
    }

    #[test]
    fn headings_follow_consecutive_points() {
        let h = headings_along([0.0, 0.0], 0.3, &[[0.0, 0.0], [0.0, 1.0], [-1.0, 1.0]]);
        assert!((h[0] - 0.3).abs() < 1e-12);
        assert!((h[1] - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((h[2] - std::f64::consts::PI).abs() < 1e-12);
    }
}
