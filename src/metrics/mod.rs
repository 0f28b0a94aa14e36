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
use std::collections::BTreeMap;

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
    /// The mirrored start of a `both_sides` perturbation.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub mirrored: bool,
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
        mirrored: tr.mirrored,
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
    /// Closer to 1 is better (progress ratios).
    TowardsOne,
}

/// How `check` tolerates a change of a metric.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tolerance {
    /// Relative to the baseline: the scenario's `thresholds.drift_rel`.
    Relative,
    /// Absolute: the scenario's `thresholds.rate_abs`.
    Absolute,
}

macro_rules! metrics {
    ($($variant:ident => $name:literal, $unit:literal, $dir:ident, $tol:ident, $doc:literal;)*) => {
        /// An aggregate metric of a planner row (the mean over episodes, or a rate).
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        pub enum Metric {
            $(#[doc = $doc] #[serde(rename = $name)] $variant,)*
        }
        impl Metric {
            /// Every metric, in report order.
            pub const ALL: &'static [Metric] = &[$(Metric::$variant,)*];
            /// Name in reports, baselines and on the command line.
            pub fn name(self) -> &'static str {
                match self { $(Metric::$variant => $name,)* }
            }
            pub fn unit(self) -> &'static str {
                match self { $(Metric::$variant => $unit,)* }
            }
            pub fn direction(self) -> Direction {
                match self { $(Metric::$variant => Direction::$dir,)* }
            }
            pub fn tolerance(self) -> Tolerance {
                match self { $(Metric::$variant => Tolerance::$tol,)* }
            }
            /// What it measures.
            pub fn doc(self) -> &'static str {
                match self { $(Metric::$variant => $doc,)* }
            }
        }
    };
}

metrics! {
    DMean => "d_mean", "m", LowerIsBetter, Relative, "mean distance to the reference over the horizon";
    DFinal => "d_final", "m", LowerIsBetter, Relative, "distance to the reference at the horizon";
    DLatMean => "d_lat_mean", "m", LowerIsBetter, Relative, "mean |cross-track offset| from the log path (highway-env: from the lane centre)";
    DLatFinal => "d_lat_final", "m", LowerIsBetter, Relative, "|cross-track offset| at the horizon";
    DLonMean => "d_lon_mean", "m", LowerIsBetter, Relative, "mean |along-track position − the reference's|";
    DLonFinal => "d_lon_final", "m", LowerIsBetter, Relative, "|along-track position − the reference's| at the horizon";
    TimeToDivergence => "time_to_divergence_s", "s", HigherIsBetter, Relative, "first time the distance exceeds 2 m";
    GapFinal => "gap_final", "m", LowerIsBetter, Relative, "closed-loop minus open-loop distance at the horizon";
    CollisionRate => "collision_rate", "fraction of episodes", LowerIsBetter, Absolute, "episodes with an ego-agent overlap";
    OffroadRate => "offroad_rate", "fraction of episodes", LowerIsBetter, Absolute, "episodes with a box corner more than 0.3 m off the drivable area";
    StallRate => "stall_rate", "fraction of episodes", LowerIsBetter, Absolute, "episodes ending below 0.5 m/s while the log still moves over 2 m/s in the final second";
    ProgressRatio => "progress_ratio", "ratio", TowardsOne, Relative, "distance driven over the log's distance, each floored at nuPlan's 2 m";
    RouteProgress => "route_progress", "ratio", TowardsOne, Relative, "progress along the log path";
    ComfortRate => "comfortable_rate", "fraction of episodes", HigherIsBetter, Absolute, "episodes within every nuPlan comfort bound";
}

impl Metric {
    /// The episode's value (rates: 1 or 0); `None` where the episode has none (off-road
    /// without a map).
    pub fn of_episode(self, e: &EpisodeMetrics) -> Option<f64> {
        let b = |x: bool| if x { 1.0 } else { 0.0 };
        match self {
            Metric::DMean => Some(e.drift.d_mean),
            Metric::DFinal => Some(e.drift.d_final),
            Metric::DLatMean => e.drift.d_lat_mean,
            Metric::DLatFinal => e.drift.d_lat_final,
            Metric::DLonMean => e.drift.d_lon_mean,
            Metric::DLonFinal => e.drift.d_lon_final,
            Metric::TimeToDivergence => Some(e.drift.time_to_divergence_s),
            Metric::GapFinal => Some(e.drift.d_final - e.drift.ol_d_final),
            Metric::CollisionRate => Some(b(e.safety.collision)),
            Metric::OffroadRate => e.safety.offroad.map(b),
            Metric::StallRate => Some(b(e.progress.stalled)),
            Metric::ProgressRatio => Some(e.progress.progress_ratio),
            Metric::RouteProgress => Some(e.progress.route_progress),
            Metric::ComfortRate => Some(b(e.comfort.comfortable)),
        }
    }
    /// The row's value; `None` where it has none.
    pub fn of_aggregate(self, a: &Aggregate) -> Option<f64> {
        match self {
            Metric::DMean => Some(a.d_mean.mean),
            Metric::DFinal => Some(a.d_final.mean),
            Metric::DLatMean => a.d_lat_mean.map(|s| s.mean),
            Metric::DLatFinal => a.d_lat_final.map(|s| s.mean),
            Metric::DLonMean => a.d_lon_mean.map(|s| s.mean),
            Metric::DLonFinal => a.d_lon_final.map(|s| s.mean),
            Metric::TimeToDivergence => Some(a.time_to_divergence_s.mean),
            Metric::GapFinal => Some(a.d_final.mean - a.ol_d_final.mean),
            Metric::CollisionRate => Some(a.collision_rate),
            Metric::OffroadRate => a.offroad_rate,
            Metric::StallRate => Some(a.stall_rate),
            Metric::ProgressRatio => Some(a.progress_ratio.mean),
            Metric::RouteProgress => Some(a.route_progress.mean),
            Metric::ComfortRate => Some(a.comfortable_rate),
        }
    }
}

/// One episode of a row, averaged over the row's training seeds: the unit that paired
/// differences and scene-bootstrap intervals work on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMean {
    pub scene: String,
    pub t0_us: i64,
    /// The mirrored start of a `both_sides` perturbation.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub mirrored: bool,
    /// Seeds averaged.
    pub seeds: usize,
    /// Every [`Metric`] the episode has, as the mean over seeds (rates: the fraction of seeds).
    pub values: BTreeMap<Metric, f64>,
    /// Mean over seeds of d at 1, 2, … s.
    pub d_at_s: Vec<f64>,
}

/// Per-episode means over seeds: `per_seed[s][e]` is episode `e` of seed `s` (every seed
/// drives the same episodes).
pub fn episode_means(per_seed: &[Vec<EpisodeMetrics>]) -> Vec<EpisodeMean> {
    let Some(first) = per_seed.first() else {
        return Vec::new();
    };
    (0..first.len())
        .map(|e| {
            let eps: Vec<&EpisodeMetrics> = per_seed.iter().map(|s| &s[e]).collect();
            let mut values = BTreeMap::new();
            for &m in Metric::ALL {
                let v: Vec<f64> = eps.iter().filter_map(|x| m.of_episode(x)).collect();
                if !v.is_empty() {
                    values.insert(m, v.iter().sum::<f64>() / v.len() as f64);
                }
            }
            let len = eps.iter().map(|x| x.drift.d_at_s.len()).min().unwrap_or(0);
            let d_at_s = (0..len)
                .map(|k| eps.iter().map(|x| x.drift.d_at_s[k]).sum::<f64>() / eps.len() as f64)
                .collect();
            EpisodeMean {
                scene: first[e].scene.clone(),
                t0_us: first[e].t0_us,
                mirrored: first[e].mirrored,
                seeds: eps.len(),
                values,
                d_at_s,
            }
        })
        .collect()
}

/// The matched-horizon comparison of closed and open loop, and the growth of d(t).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Compounding {
    /// T, seconds.
    pub horizons_s: Vec<usize>,
    /// Mean closed-loop d(T) over episodes, m.
    pub closed_loop_d: Vec<f64>,
    /// Mean open-loop error at T of the plan made from the log state at t0, m.
    pub open_loop_err: Vec<f64>,
    /// Mean d(T) of the same starts driven with the first plan kept (no replanning), m.
    #[serde(default)]
    pub kept_plan_d: Vec<f64>,
    /// closed_loop_d / kept_plan_d: how much replanning compounds (> 1) or corrects (< 1)
    /// the drift of the first plan; exactly 1 for a planner whose replans continue its
    /// first plan, and a start offset that is kept is not growth.
    pub factor: Vec<f64>,
    /// Least-squares fit of the mean d(t) ≈ c·t^α over (0, H] (every 0.5 s, log-log).
    #[serde(deserialize_with = "nan_from_null")]
    pub alpha: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub c: f64,
}

fn nan_from_null<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Fit y ≈ c·t^α by least squares on (ln t, ln y) over the points with y > 0; NaN with fewer
/// than two such points.
pub fn power_fit(t: &[f64], y: &[f64]) -> (f64, f64) {
    let pts: Vec<(f64, f64)> = t
        .iter()
        .zip(y)
        .filter(|(t, y)| **t > 0.0 && **y > 0.0 && y.is_finite())
        .map(|(t, y)| (t.ln(), y.ln()))
        .collect();
    if pts.len() < 2 {
        return (f64::NAN, f64::NAN);
    }
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx <= 0.0 {
        return (f64::NAN, f64::NAN);
    }
    let alpha = sxy / sxx;
    (alpha, (my - alpha * mx).exp())
}

/// Aggregates over episodes (pooled over a row's seeds).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Aggregate {
    pub episodes: usize,
    pub d_mean: Summary,
    pub d_final: Summary,
    pub d_max: Summary,
    /// The drift split over the episodes that measure it (`None` when none does).
    #[serde(default)]
    pub d_lat_mean: Option<Summary>,
    #[serde(default)]
    pub d_lat_final: Option<Summary>,
    #[serde(default)]
    pub d_lon_mean: Option<Summary>,
    #[serde(default)]
    pub d_lon_final: Option<Summary>,
    pub heading_err_mean: Summary,
    pub time_to_divergence_s: Summary,
    pub ol_d_mean: Summary,
    pub ol_d_final: Summary,
    /// Open-loop ADE of the plan from the log state at each start (`None` without the
    /// open-loop counterpart).
    #[serde(default)]
    pub ol_ade: Option<Summary>,
    pub progress_ratio: Summary,
    pub route_progress: Summary,
    pub speed_err_mean: Summary,
    /// Fractions of episodes.
    pub collision_rate: f64,
    /// `None` when no episode had a map.
    pub offroad_rate: Option<f64>,
    pub stall_rate: f64,
    pub comfortable_rate: f64,
    pub infeasible_rate: f64,
    /// Mean over episodes of d at 1, 2, … s, of the open-loop counterpart, and of the gap.
    pub d_curve: Vec<f64>,
    pub ol_d_curve: Vec<f64>,
    pub gap_curve: Vec<f64>,
    /// Mean over episodes of |d_lat| and of the signed d_lon at 1, 2, … s.
    #[serde(default)]
    pub d_lat_curve: Vec<f64>,
    #[serde(default)]
    pub d_lon_curve: Vec<f64>,
    pub compounding: Compounding,
}

fn curve(eps: &[EpisodeMetrics], f: impl Fn(&EpisodeMetrics) -> &Vec<f64>) -> Vec<f64> {
    let len = eps.iter().map(|e| f(e).len()).min().unwrap_or(0);
    (0..len)
        .map(|k| eps.iter().map(|e| f(e)[k]).sum::<f64>() / eps.len() as f64)
        .collect()
}

fn compounding(eps: &[EpisodeMetrics]) -> Compounding {
    let cl = curve(eps, |e| &e.drift.d_at_s);
    let ol = curve(eps, |e| &e.drift.ol_plan_err_at_s);
    let first = curve(eps, |e| &e.drift.kept_plan_d_at_s);
    let horizons: Vec<usize> = drift::MATCHED_HORIZONS_S
        .iter()
        .copied()
        .take(ol.len().min(cl.len()).min(first.len()))
        .collect();
    let closed: Vec<f64> = horizons.iter().map(|&t| cl[t - 1]).collect();
    let open: Vec<f64> = ol[..horizons.len()].to_vec();
    let first: Vec<f64> = first[..horizons.len()].to_vec();
    let profile = curve(eps, |e| &e.drift.d_profile);
    let times: Vec<f64> = (1..=profile.len()).map(|k| 0.5 * k as f64).collect();
    let (alpha, c) = power_fit(&times, &profile);
    Compounding {
        factor: closed.iter().zip(&first).map(|(a, b)| a / b).collect(),
        horizons_s: horizons,
        closed_loop_d: closed,
        open_loop_err: open,
        kept_plan_d: first,
        alpha,
        c,
    }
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
    let some = |f: fn(&EpisodeMetrics) -> Option<f64>| {
        let v: Vec<f64> = eps.iter().filter_map(f).collect();
        (!v.is_empty()).then(|| summarize(&v))
    };
    Aggregate {
        episodes: eps.len(),
        d_mean: s(|e| e.drift.d_mean),
        d_final: s(|e| e.drift.d_final),
        d_max: s(|e| e.drift.d_max),
        d_lat_mean: some(|e| e.drift.d_lat_mean),
        d_lat_final: some(|e| e.drift.d_lat_final),
        d_lon_mean: some(|e| e.drift.d_lon_mean),
        d_lon_final: some(|e| e.drift.d_lon_final),
        heading_err_mean: s(|e| e.drift.heading_err_mean),
        time_to_divergence_s: s(|e| e.drift.time_to_divergence_s),
        ol_d_mean: s(|e| e.drift.ol_d_mean),
        ol_d_final: s(|e| e.drift.ol_d_final),
        ol_ade: some(|e| e.drift.ol_ade),
        progress_ratio: s(|e| e.progress.progress_ratio),
        route_progress: s(|e| e.progress.route_progress),
        speed_err_mean: s(|e| e.progress.speed_err_mean),
        collision_rate: rate(|e| e.safety.collision),
        offroad_rate: if with_map.is_empty() {
            None
        } else {
            Some(with_map.iter().filter(|x| **x).count() as f64 / with_map.len() as f64)
        },
        stall_rate: rate(|e| e.progress.stalled),
        comfortable_rate: rate(|e| e.comfort.comfortable),
        infeasible_rate: rate(|e| e.comfort.infeasible),
        d_curve: curve(eps, |e| &e.drift.d_at_s),
        ol_d_curve: curve(eps, |e| &e.drift.ol_d_at_s),
        gap_curve: curve(eps, |e| &e.drift.gap_at_s),
        d_lat_curve: curve(eps, |e| &e.drift.d_lat_at_s),
        d_lon_curve: curve(eps, |e| &e.drift.d_lon_at_s),
        compounding: compounding(eps),
    }
}

#[cfg(test)]
mod aggregate_tests {
    use super::*;
    use crate::metrics::testing::{offset_drive, straight_drive};

    #[test]
    fn power_fit_recovers_the_exponent() {
        let t: Vec<f64> = (1..=16).map(|k| 0.5 * k as f64).collect();
        let y: Vec<f64> = t.iter().map(|t| 0.3 * t.powf(1.7)).collect();
        let (a, c) = power_fit(&t, &y);
        assert!((a - 1.7).abs() < 1e-9 && (c - 0.3).abs() < 1e-9, "{a} {c}");
        assert!(power_fit(&[1.0], &[2.0]).0.is_nan());
    }

    #[test]
    fn seed_means_average_metrics_and_rates() {
        let a = episode_metrics(&straight_drive(5.0, 8.0));
        let b = episode_metrics(&offset_drive(5.0, 8.0, |t| 0.5 * t));
        let means = episode_means(&[vec![a.clone()], vec![b.clone()]]);
        assert_eq!(means.len(), 1);
        let m = &means[0];
        assert_eq!(m.seeds, 2);
        let want = (a.drift.d_mean + b.drift.d_mean) / 2.0;
        assert!((m.values[&Metric::DMean] - want).abs() < 1e-12);
        assert!(
            !m.values.contains_key(&Metric::OffroadRate),
            "no map, no off-road"
        );
        let agg = aggregate(&[a, b]);
        assert_eq!(Metric::DMean.of_aggregate(&agg), Some(want));
        // Linear drift: d(t) = 0.5 t, α = 1.
        assert!(
            (agg.compounding.alpha - 1.0).abs() < 0.3,
            "{:?}",
            agg.compounding
        );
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
                    lat_lon: Some([s.pose.y, s.pose.x - log.x]),
                }
            })
            .collect();
        EpisodeTrace {
            scene: "synthetic".into(),
            t0_us: 0,
            mirrored: false,
            kept_first_plan_d: Vec::new(),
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
