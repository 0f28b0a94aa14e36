//! Drift: how far the simulated ego is from the reference (log) at each 0.1 s step.
//!
//! - d(τ) = ‖xy_sim(τ) − xy_log(τ)‖; `d_mean` is its mean over the steps τ > 0 (closed-loop
//!   ADE), `d_final` = d(H), `d_max` its maximum; `d_at_s[k]` = d(k+1 s).
//! - heading error |wrap(ψ_sim − ψ_log)| (mean, final, max).
//! - time-to-divergence: the first τ with d(τ) > 2 m, or H if never.
//! - `ol_*`: the same d(τ) for the open-loop counterpart; `gap_at_s` = d − d_ol per second.
//! - `ol_plan_err_at_s[k]`: the open-loop error at T = k + 1 s (1, 2, 3) of the plan made from
//!   the log state at t0 (the counterpart's first plan): ‖plan(T) − log(t0 + T)‖, the
//!   planner's offline error on the episode's start.
//! - `kept_plan_d_at_s[k]`: d at T = 1, 2, 3 s of the same start driven by the planner kept
//!   to its first plan ([`crate::planner::KeepFirstPlan`]: same controller, dynamics and
//!   noise, no replanning). The compounding factor d(T) / d_kept(T) is exactly 1 for a
//!   planner whose replans continue its first plan, and the start offset sits in both
//!   terms, so an injected offset that is merely kept is not counted as growth.
//! - `ol_ade`: the open-loop ADE of that same first plan, the mean of ‖plan(T) − log(t0 + T)‖
//!   over its 6 waypoints (0.5 … 3 s): the planner's offline score on the episode's start.
//! - `d_profile`: d at every 0.5 s (for the growth exponent α of d(t) ≈ c·t^α).
//! - the drift split, from the trace's `lat_lon` (see [`StepRecord::lat_lon`]): d_lat(τ),
//!   the signed cross-track offset from the log path (left positive), and d_lon(τ), the
//!   along-track position minus the log's. `d_lat_mean` / `d_lat_final` are the mean over
//!   τ > 0 and the final value of |d_lat|, `d_lon_mean` / `d_lon_final` the same of |d_lon|,
//!   `d_lon_final_signed` the signed final d_lon (negative: behind the log); `d_lat_at_s`
//!   (|d_lat|) and `d_lon_at_s` (signed) every second. `None` (empty) when the world does
//!   not measure the split.

use serde::{Deserialize, Serialize};

use crate::data::types::wrap_angle;
#[cfg(doc)]
use crate::sim::trace::StepRecord;
use crate::sim::trace::{EpisodeTrace, SIM_DT};

/// d(τ) above this counts as divergence, metres.
pub const DIVERGENCE_M: f64 = 2.0;

/// The drift family of one episode.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Drift {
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
    pub ol_plan_err_at_s: Vec<f64>,
    #[serde(default)]
    pub kept_plan_d_at_s: Vec<f64>,
    #[serde(default)]
    pub ol_ade: Option<f64>,
    pub d_profile: Vec<f64>,
    #[serde(default)]
    pub d_lat_mean: Option<f64>,
    #[serde(default)]
    pub d_lat_final: Option<f64>,
    #[serde(default)]
    pub d_lon_mean: Option<f64>,
    #[serde(default)]
    pub d_lon_final: Option<f64>,
    #[serde(default)]
    pub d_lon_final_signed: Option<f64>,
    #[serde(default)]
    pub d_lat_at_s: Vec<f64>,
    #[serde(default)]
    pub d_lon_at_s: Vec<f64>,
}

/// The drift split of a trace: (|d_lat|, d_lon) per step, when every step has it.
fn lat_lon(tr: &EpisodeTrace) -> Option<(Vec<f64>, Vec<f64>)> {
    tr.steps
        .iter()
        .map(|s| s.lat_lon.map(|[a, b]| (a.abs(), b)))
        .collect::<Option<Vec<_>>>()
        .map(|v| v.into_iter().unzip())
}

pub(crate) fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Mean over the steps after the first (τ > 0); 0 for a one-step trace.
pub(crate) fn mean_after0(v: &[f64]) -> f64 {
    let n = v.len().saturating_sub(1);
    if n == 0 {
        0.0
    } else {
        v[1..].iter().sum::<f64>() / n as f64
    }
}

/// Values every `every_s` seconds after the start (every 10th step for 1 s).
fn every(v: &[f64], every_s: f64) -> Vec<f64> {
    let per = (every_s / SIM_DT).round() as usize;
    let n = v.len().saturating_sub(1);
    (1..=n / per).map(|k| v[k * per]).collect()
}

/// Horizons of the matched-horizon comparison, seconds.
pub const MATCHED_HORIZONS_S: [usize; 3] = [1, 2, 3];

/// ‖plan[k] − log(t0 + k · 0.5 s)‖ for waypoint `k` of the counterpart's first plan (made
/// from the log state at t0; index 0 is its start); `None` without a counterpart or past the
/// plan or the trace.
fn first_plan_err(tr: &EpisodeTrace, k: usize) -> Option<f64> {
    let p = tr.replans.first()?.open_loop.get(k)?;
    let per_wp = (0.5 / SIM_DT).round() as usize;
    Some(dist(*p, tr.steps.get(k * per_wp)?.log.xy()))
}

/// The open-loop error at 1, 2, 3 s of the counterpart's first plan; empty without a
/// counterpart.
fn first_plan_errors(tr: &EpisodeTrace) -> Vec<f64> {
    // The plan is [start, wp(0.5 s), wp(1.0 s), …]: T seconds is index 2T.
    MATCHED_HORIZONS_S
        .iter()
        .map_while(|&t| first_plan_err(tr, 2 * t))
        .collect()
}

/// The open-loop ADE of the counterpart's first plan over its waypoints at 0.5 … 3 s;
/// `None` without a counterpart or when the trace is shorter than the plan.
fn first_plan_ade(tr: &EpisodeTrace) -> Option<f64> {
    let n = tr.replans.first()?.open_loop.len();
    let errs: Vec<f64> = (1..n)
        .map(|k| first_plan_err(tr, k))
        .collect::<Option<_>>()?;
    (!errs.is_empty()).then(|| errs.iter().sum::<f64>() / errs.len() as f64)
}

/// Drift of one trace (see the module docs).
pub fn drift(tr: &EpisodeTrace) -> Drift {
    let steps = &tr.steps;
    let n = steps.len().saturating_sub(1);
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
    let ttd = d
        .iter()
        .position(|&x| x > DIVERGENCE_M)
        .map_or(n as f64 * SIM_DT, |i| i as f64 * SIM_DT);
    let d_at_s = every(&d, 1.0);
    let ol_d_at_s = every(&d_ol, 1.0);
    let gap_at_s = d_at_s.iter().zip(&ol_d_at_s).map(|(a, b)| a - b).collect();
    let split = lat_lon(tr);
    let lon_abs = split
        .as_ref()
        .map(|(_, lon)| lon.iter().map(|v| v.abs()).collect::<Vec<_>>());
    Drift {
        d_lat_mean: split.as_ref().map(|(lat, _)| mean_after0(lat)),
        d_lat_final: split.as_ref().map(|(lat, _)| lat[n]),
        d_lon_mean: lon_abs.as_ref().map(|v| mean_after0(v)),
        d_lon_final: lon_abs.as_ref().map(|v| v[n]),
        d_lon_final_signed: split.as_ref().map(|(_, lon)| lon[n]),
        d_lat_at_s: split
            .as_ref()
            .map_or_else(Vec::new, |(lat, _)| every(lat, 1.0)),
        d_lon_at_s: split
            .as_ref()
            .map_or_else(Vec::new, |(_, lon)| every(lon, 1.0)),
        d_mean: mean_after0(&d),
        d_final: d[n],
        d_max: d.iter().cloned().fold(0.0, f64::max),
        heading_err_mean: mean_after0(&he),
        heading_err_final: he[n],
        heading_err_max: he.iter().cloned().fold(0.0, f64::max),
        time_to_divergence_s: ttd,
        ol_d_mean: mean_after0(&d_ol),
        ol_d_final: d_ol[n],
        ol_plan_err_at_s: first_plan_errors(tr),
        kept_plan_d_at_s: tr
            .kept_first_plan_d
            .iter()
            .copied()
            .take(MATCHED_HORIZONS_S.len())
            .collect(),
        ol_ade: first_plan_ade(tr),
        d_profile: every(&d, 0.5),
        d_at_s,
        ol_d_at_s,
        gap_at_s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::testing::{offset_drive, straight_drive};

    #[test]
    fn open_loop_ade_of_the_first_plan() {
        use crate::observation::Command;
        use crate::sim::trace::ReplanRecord;
        // Log along x at 5 m/s; a first plan 1 m to the left at 0.5 … 1.5 s, then 2 m.
        let mut tr = straight_drive(5.0, 8.0);
        assert_eq!(drift(&tr).ol_ade, None, "no counterpart, no open-loop ADE");
        let plan: Vec<[f64; 2]> = std::iter::once([0.0, 0.0])
            .chain((1..=6).map(|k| [2.5 * k as f64, if k <= 3 { 1.0 } else { 2.0 }]))
            .collect();
        tr.replans.push(ReplanRecord {
            t_us: 0,
            command: Command::Forward,
            closed_loop: plan.clone(),
            open_loop: plan,
            obs: None,
            label: None,
            expert_drove: false,
        });
        let d = drift(&tr);
        assert!((d.ol_ade.unwrap() - 1.5).abs() < 1e-12, "{:?}", d.ol_ade);
        assert_eq!(d.ol_plan_err_at_s, vec![1.0, 2.0, 2.0]);
    }

    #[test]
    fn on_the_log_nothing_drifts() {
        let d = drift(&straight_drive(5.0, 8.0));
        assert_eq!((d.d_mean, d.d_final, d.d_max), (0.0, 0.0, 0.0));
        assert_eq!(d.time_to_divergence_s, 8.0);
        assert_eq!(d.d_at_s.len(), 8);
        assert_eq!(d.heading_err_max, 0.0);
    }

    #[test]
    fn a_lateral_offset_growing_linearly() {
        // Offset 0.5 m per second to the left: d(τ) = 0.5 τ, diverges after 4 s.
        let d = drift(&offset_drive(5.0, 8.0, |t| 0.5 * t));
        assert!((d.d_final - 4.0).abs() < 1e-9, "{}", d.d_final);
        assert!((d.d_at_s[1] - 1.0).abs() < 1e-9);
        // Mean over τ = 0.1 … 8.0 of 0.5 τ = 0.5 · 4.05.
        assert!((d.d_mean - 2.025).abs() < 1e-9, "{}", d.d_mean);
        assert!((d.time_to_divergence_s - 4.1).abs() < 1e-9);
        // The open-loop counterpart sits on the log here: the gap is the whole drift.
        assert_eq!(d.ol_d_mean, 0.0);
        assert!((d.gap_at_s[7] - 4.0).abs() < 1e-9);
        // All of it is cross-track.
        assert!((d.d_lat_final.unwrap() - 4.0).abs() < 1e-9);
        assert!((d.d_lat_mean.unwrap() - 2.025).abs() < 1e-9);
        assert_eq!(d.d_lon_mean, Some(0.0));
    }

    #[test]
    fn lagging_behind_is_along_track_drift() {
        // The ego drives at 4 m/s beside a 5 m/s log, 0.5 m to its right: d_lon = −t.
        let tr =
            crate::metrics::testing::drive(5.0, 8.0, |t, _| crate::sim::dynamics::VehicleState {
                pose: crate::data::types::Pose2::new(4.0 * t, -0.5, 0.0),
                speed: 4.0,
                ..Default::default()
            });
        let d = drift(&tr);
        assert!((d.d_lon_final_signed.unwrap() + 8.0).abs() < 1e-9);
        assert!((d.d_lon_final.unwrap() - 8.0).abs() < 1e-9);
        assert!((d.d_lat_mean.unwrap() - 0.5).abs() < 1e-9);
        assert!((d.d_lon_at_s[1] + 2.0).abs() < 1e-9 && d.d_lat_at_s[1] == 0.5);
    }
}
