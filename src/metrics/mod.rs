//! Closed-loop metrics of one episode, and their aggregates (mean, median, p90).
//!
//! Definitions (τ = time since t0, steps every 0.1 s up to the horizon H):
//! - d(τ) = ‖xy_sim(τ) − xy_log(τ)‖; `d_mean` is its mean over all steps τ > 0 (closed-loop
//!   ADE), `d_final` = d(H), `d_max` its maximum; `d_at_s[k]` = d(k+1 s).
//! - heading error |wrap(ψ_sim − ψ_log)| (mean, final, max).
//! - time-to-divergence: the first τ with d(τ) > 2 m, or H if never.
//! - `ol_*`: the same d(τ) for the open-loop counterpart; `gap_at_s` = d − d_ol per second.
//! - collision: the ego box overlaps any log agent box (vehicle, pedestrian, cyclist) at some
//!   step; at-fault and non-fault collisions count alike (agents are non-reactive replays).
//! - off-road: some ego box corner more than 0.3 m outside the drivable area at some step.
//! - progress ratio: arc length advanced along the log path (projection of the final sim
//!   position minus projection of the start) divided by the log path's own length.
//! - comfort (nuPlan bounds): longitudinal accel in [−4.05, 2.40] m/s², |lateral accel| ≤
//!   4.89 m/s², |yaw rate| ≤ 0.95 rad/s, |yaw accel| ≤ 1.93 rad/s², |longitudinal jerk| ≤
//!   4.13 m/s³, |jerk| ≤ 8.37 m/s³, all at every step; signals are finite differences of the
//!   simulated states at 10 Hz (no smoothing filter, unlike nuPlan).
//! - kinematic infeasibility (Waymax's inverse bicycle): from consecutive simulated poses,
//!   |a| > 10.4 m/s² or |κ| > 0.3 1/m at some step.
//! - speed error: mean |v_sim − v_log|.

use serde::{Deserialize, Serialize};

use crate::data::types::wrap_angle;
use crate::sim::trace::{EpisodeTrace, SIM_DT};
use crate::util::geometry::{arc_length, project_on_polyline};
use crate::util::stats::{Summary, summarize};

/// d(τ) above this counts as divergence, metres.
pub const DIVERGENCE_M: f64 = 2.0;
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

/// Metrics of one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub scene: String,
    pub t0_us: i64,
    pub d_at_s: Vec<f64>,
    pub d_mean: f64,
    pub d_final: f64,
    pub d_max: f64,
    pub heading_err_mean: f64,
    pub heading_err_final: f64,
    pub heading_err_max: f64,
    pub time_to_divergence_s: f64,
    pub ol_d_at_s: Vec<f64>,
    pub ol_d_mean: f64,
    pub ol_d_final: f64,
    pub gap_at_s: Vec<f64>,
    pub collision: bool,
    pub first_collision_s: Option<f64>,
    pub offroad: Option<bool>,
    pub progress_ratio: f64,
    pub speed_err_mean: f64,
    pub comfortable: bool,
    pub comfort_violations: Vec<String>,
    pub infeasible: bool,
    /// Mean |offset from the lane centre| (highway-env only), m.
    #[serde(default)]
    pub lane_offset_mean: Option<f64>,
    /// Mean |heading − lane heading| (highway-env only), rad.
    #[serde(default)]
    pub lane_heading_err_mean: Option<f64>,
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Arc length of `p` projected on `path`, extended past the path's end along its last
/// segment (so an ego that drives beyond where the log stopped gets progress > 1).
fn along_extended(path: &[[f64; 2]], len: f64, p: [f64; 2]) -> f64 {
    let (s, _, _) = project_on_polyline(path, p);
    let n = path.len();
    if n < 2 || s < len - 1e-9 {
        return s;
    }
    // The last segment with a usable direction.
    let last = path[n - 1];
    let Some(prev) = path.iter().rev().skip(1).find(|q| dist(**q, last) > 0.1) else {
        return s;
    };
    let d = dist(*prev, last);
    let beyond =
        ((p[0] - last[0]) * (last[0] - prev[0]) + (p[1] - last[1]) * (last[1] - prev[1])) / d;
    s + beyond.max(0.0)
}

/// Metrics of one episode trace.
pub fn episode_metrics(tr: &EpisodeTrace) -> EpisodeMetrics {
    let steps = &tr.steps;
    let n = steps.len().saturating_sub(1);
    let horizon = n as f64 * SIM_DT;
    let d: Vec<f64> = steps
        .iter()
        .map(|s| dist(s.sim.pose.xy(), s.log.xy()))
        .collect();
    let d_ol: Vec<f64> = steps
        .iter()
        .map(|s| dist(s.open_loop.xy(), s.log.xy()))
        .collect();
    let he: Vec<f64> = steps
        .iter()
        .map(|s| wrap_angle(s.sim.pose.yaw - s.log.yaw).abs())
        .collect();
    let per_s = (1.0 / SIM_DT).round() as usize;
    let at_s = |v: &[f64]| -> Vec<f64> { (1..=n / per_s).map(|k| v[k * per_s]).collect() };
    let mean_after0 = |v: &[f64]| {
        if n == 0 {
            0.0
        } else {
            v[1..].iter().sum::<f64>() / n as f64
        }
    };
    let ttd = d
        .iter()
        .position(|&x| x > DIVERGENCE_M)
        .map_or(horizon, |i| i as f64 * SIM_DT);
    let d_at_s = at_s(&d);
    let ol_d_at_s = at_s(&d_ol);
    let gap_at_s = d_at_s.iter().zip(&ol_d_at_s).map(|(a, b)| a - b).collect();
    let first_collision_s = steps
        .iter()
        .position(|s| s.collision)
        .map(|i| i as f64 * SIM_DT);
    let offroad = if steps.iter().all(|s| s.offroad.is_none()) {
        None
    } else {
        Some(steps.iter().any(|s| s.offroad == Some(true)))
    };
    // Progress along the log path.
    let path: Vec<[f64; 2]> = steps.iter().map(|s| s.log.xy()).collect();
    let log_len = arc_length(&path);
    let s_start = along_extended(&path, log_len, steps[0].sim.pose.xy());
    let s_end = along_extended(&path, log_len, steps[n].sim.pose.xy());
    let progress_ratio = if log_len > 0.5 {
        (s_end - s_start) / log_len
    } else {
        1.0
    };
    let speed_err_mean = mean_after0(
        &steps
            .iter()
            .map(|s| (s.sim.speed - s.log_speed).abs())
            .collect::<Vec<_>>(),
    );

    // Comfort from finite differences of the simulated states.
    let mut violations: Vec<String> = Vec::new();
    let mut flag = |name: &str, bad: bool| {
        if bad && !violations.iter().any(|v| v == name) {
            violations.push(name.to_string());
        }
    };
    for k in 1..=n {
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
    // Inverse bicycle from consecutive poses.
    let mut infeasible = false;
    let v: Vec<f64> = (1..=n)
        .map(|k| dist(steps[k].sim.pose.xy(), steps[k - 1].sim.pose.xy()) / SIM_DT)
        .collect();
    for k in 1..=n {
        let ds = v[k - 1] * SIM_DT;
        if ds > 0.05 {
            let kappa = wrap_angle(steps[k].sim.pose.yaw - steps[k - 1].sim.pose.yaw) / ds;
            infeasible |= kappa.abs() > INFEASIBLE_CURVATURE;
        }
        if k >= 2 {
            infeasible |= ((v[k - 1] - v[k - 2]) / SIM_DT).abs() > INFEASIBLE_ACCEL;
        }
    }
    EpisodeMetrics {
        scene: tr.scene.clone(),
        t0_us: tr.t0_us,
        d_mean: mean_after0(&d),
        d_final: d[n],
        d_max: d.iter().cloned().fold(0.0, f64::max),
        heading_err_mean: mean_after0(&he),
        heading_err_final: he[n],
        heading_err_max: he.iter().cloned().fold(0.0, f64::max),
        time_to_divergence_s: ttd,
        ol_d_mean: mean_after0(&d_ol),
        ol_d_final: d_ol[n],
        d_at_s,
        ol_d_at_s,
        gap_at_s,
        collision: first_collision_s.is_some(),
        first_collision_s,
        offroad,
        progress_ratio,
        speed_err_mean,
        comfortable: violations.is_empty(),
        comfort_violations: violations,
        infeasible,
        lane_offset_mean: None,
        lane_heading_err_mean: None,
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
    let with_map: Vec<bool> = eps.iter().filter_map(|e| e.offroad).collect();
    Aggregate {
        episodes: eps.len(),
        d_mean: s(|e| e.d_mean),
        d_final: s(|e| e.d_final),
        d_max: s(|e| e.d_max),
        heading_err_mean: s(|e| e.heading_err_mean),
        time_to_divergence_s: s(|e| e.time_to_divergence_s),
        ol_d_mean: s(|e| e.ol_d_mean),
        ol_d_final: s(|e| e.ol_d_final),
        progress_ratio: s(|e| e.progress_ratio),
        speed_err_mean: s(|e| e.speed_err_mean),
        collision_rate: rate(|e| e.collision),
        offroad_rate: if with_map.is_empty() {
            None
        } else {
            Some(with_map.iter().filter(|x| **x).count() as f64 / with_map.len() as f64)
        },
        comfortable_rate: rate(|e| e.comfortable),
        infeasible_rate: rate(|e| e.infeasible),
        d_curve: curve(eps, |e| &e.d_at_s),
        ol_d_curve: curve(eps, |e| &e.ol_d_at_s),
        gap_curve: curve(eps, |e| &e.gap_at_s),
    }
}
