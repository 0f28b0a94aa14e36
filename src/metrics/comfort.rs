//! Comfort and kinematic feasibility of the simulated motion, from the simulated ego
//! **state** at 10 Hz: its speed and its heading (never from the actuator command).
//!
//! As nuPlan's comfort metrics (`nuplan/planning/metrics/utils/state_extractors.py`), the
//! signals come from the ego state's own dynamics rather than from positions differenced
//! twice or three times, and are smoothed with Savitzky–Golay filters (least-squares
//! polynomials over a sliding window; the first and last full window is fitted at the
//! edges, as scipy's `mode="interp"`):
//! - longitudinal acceleration: the first derivative of the speed (window 5, degree 2),
//!   smoothed (window 7, degree 2; nuPlan smooths its state acceleration with window 8,
//!   which an odd-window filter cannot take);
//! - lateral acceleration: the centripetal speed × yaw rate, smoothed the same way;
//! - jerk: the first derivative of the smoothed longitudinal acceleration and of the
//!   acceleration magnitude (window 15, degree 2, as nuPlan);
//! - yaw rate: the first derivative of the unwrapped heading (window 5, degree 2); yaw
//!   acceleration: its second derivative (window 5, degree 3), as nuPlan.
//!
//! Positions are not differentiated: at 10 Hz a pose jitter of a few centimetres becomes
//! metres per second squared after two differences and tens of m/s³ after three (the
//! nuScenes mini ego poses, rebuilt from the CAN bus, jump by up to ±40 m/s² implied between
//! samples), so a pose-based filter fails even the log itself.
//!
//! Bounds (nuPlan), at every step: longitudinal accel in [−4.05, 2.40] m/s², |lateral accel|
//! ≤ 4.89 m/s², |yaw rate| ≤ 0.95 rad/s, |yaw accel| ≤ 1.93 rad/s², |longitudinal jerk| ≤
//! 4.13 m/s³, |jerk| ≤ 8.37 m/s³.
//!
//! Kinematic infeasibility (Waymax's inverse bicycle): from consecutive simulated poses,
//! |a| > 10.4 m/s² or |κ| > 0.3 1/m at some step.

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
    /// The bounds broken at some step, in the order of [`BOUNDS`].
    pub comfort_violations: Vec<String>,
    pub infeasible: bool,
}

/// Savitzky–Golay filter of the samples `y` (spacing `dt`): at every sample, the `deriv`-th
/// derivative of the degree-`order` least-squares polynomial over the `window` samples
/// centred on it (the first or last full window near the edges). The window shrinks to the
/// largest odd length that fits, and the degree to below it.
pub fn savgol(y: &[f64], dt: f64, window: usize, order: usize, deriv: usize) -> Vec<f64> {
    let n = y.len();
    let w = if window > n { n - (1 - n % 2) } else { window };
    if n == 0 || w == 0 {
        return vec![0.0; n];
    }
    let order = order.min(w - 1);
    if deriv > order {
        return vec![0.0; n];
    }
    let half = w / 2;
    (0..n)
        .map(|i| {
            let start = i.saturating_sub(half).min(n - w);
            let xs: Vec<f64> = (start..start + w)
                .map(|j| (j as f64 - i as f64) * dt)
                .collect();
            let c = polyfit(&xs, &y[start..start + w], order);
            // The deriv-th derivative of Σ c_k x^k at x = 0 is deriv!·c_deriv.
            c[deriv] * (1..=deriv).product::<usize>() as f64
        })
        .collect()
}

/// Least-squares polynomial coefficients (lowest degree first) through `(x, y)`.
fn polyfit(x: &[f64], y: &[f64], order: usize) -> Vec<f64> {
    let m = order + 1;
    let mut a = vec![vec![0.0; m + 1]; m];
    for (xi, yi) in x.iter().zip(y) {
        let pw: Vec<f64> = (0..2 * m).map(|k| xi.powi(k as i32)).collect();
        for r in 0..m {
            for c in 0..m {
                a[r][c] += pw[r + c];
            }
            a[r][m] += pw[r] * yi;
        }
    }
    // Gaussian elimination with partial pivoting.
    for col in 0..m {
        let piv = (col..m)
            .max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))
            .expect("non-empty");
        a.swap(col, piv);
        let d = a[col][col];
        if d.abs() < 1e-300 {
            continue;
        }
        for r in 0..m {
            if r != col {
                let f = a[r][col] / d;
                for c in col..=m {
                    a[r][c] -= f * a[col][c];
                }
            }
        }
    }
    (0..m)
        .map(|r| {
            if a[r][r].abs() < 1e-300 {
                0.0
            } else {
                a[r][m] / a[r][r]
            }
        })
        .collect()
}

/// Headings without the ±π jumps.
fn unwrap(yaw: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(yaw.len());
    for (k, &y) in yaw.iter().enumerate() {
        out.push(if k == 0 {
            y
        } else {
            out[k - 1] + wrap_angle(y - yaw[k - 1])
        });
    }
    out
}

/// The smoothed signals of the simulated poses (see the module docs).
#[derive(Clone, Debug, Default)]
pub struct ComfortSignals {
    pub lon_accel: Vec<f64>,
    pub lat_accel: Vec<f64>,
    pub yaw_rate: Vec<f64>,
    pub yaw_accel: Vec<f64>,
    pub lon_jerk: Vec<f64>,
    pub jerk: Vec<f64>,
}

/// The comfort signals of a trace's simulated poses.
pub fn signals(tr: &EpisodeTrace) -> ComfortSignals {
    let speed: Vec<f64> = tr.steps.iter().map(|s| s.sim.speed).collect();
    let yaw = unwrap(&tr.steps.iter().map(|s| s.sim.pose.yaw).collect::<Vec<_>>());
    let dt = SIM_DT;
    let yaw_rate = savgol(&yaw, dt, 5, 2, 1);
    let lon = savgol(&savgol(&speed, dt, 5, 2, 1), dt, 7, 2, 0);
    let centripetal: Vec<f64> = speed.iter().zip(&yaw_rate).map(|(v, w)| v * w).collect();
    let lat = savgol(&centripetal, dt, 7, 2, 0);
    let mag: Vec<f64> = lon.iter().zip(&lat).map(|(a, b)| a.hypot(*b)).collect();
    ComfortSignals {
        lon_jerk: savgol(&lon, dt, 15, 2, 1),
        jerk: savgol(&mag, dt, 15, 2, 1),
        lon_accel: lon,
        lat_accel: lat,
        yaw_accel: savgol(&yaw, dt, 5, 3, 2),
        yaw_rate,
    }
}

/// The bounds, in the order violations are listed.
pub const BOUNDS: [&str; 6] = [
    "lon_accel",
    "lat_accel",
    "yaw_rate",
    "yaw_accel",
    "lon_jerk",
    "jerk",
];

/// The nuPlan bounds the smoothed signals break at some step.
fn violations(sig: &ComfortSignals) -> Vec<String> {
    let any = |v: &[f64], bad: &dyn Fn(f64) -> bool| v.iter().any(|&x| bad(x));
    let broken = [
        any(&sig.lon_accel, &|a| {
            !(LON_ACCEL_MIN..=LON_ACCEL_MAX).contains(&a)
        }),
        any(&sig.lat_accel, &|a| a.abs() > LAT_ACCEL_MAX),
        any(&sig.yaw_rate, &|a| a.abs() > YAW_RATE_MAX),
        any(&sig.yaw_accel, &|a| a.abs() > YAW_ACCEL_MAX),
        any(&sig.lon_jerk, &|a| a.abs() > LON_JERK_MAX),
        any(&sig.jerk, &|a| a.abs() > JERK_MAX),
    ];
    BOUNDS
        .iter()
        .zip(broken)
        .filter(|(_, b)| *b)
        .map(|(n, _)| n.to_string())
        .collect()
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
    let comfort_violations = violations(&signals(tr));
    Comfort {
        comfortable: comfort_violations.is_empty(),
        comfort_violations,
        infeasible: infeasible(tr),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::types::Pose2;
    use crate::metrics::testing::{drive, stopped_drive, straight_drive};
    use crate::sim::dynamics::VehicleState;

    #[test]
    fn savgol_is_exact_on_polynomials_of_its_degree() {
        let dt = 0.1;
        let y: Vec<f64> = (0..30)
            .map(|k| 1.0 + 2.0 * (k as f64 * dt) + 3.0 * (k as f64 * dt).powi(2))
            .collect();
        let d1 = savgol(&y, dt, 5, 2, 1);
        let d2 = savgol(&y, dt, 7, 2, 2);
        for k in 0..30 {
            let t = k as f64 * dt;
            assert!((d1[k] - (2.0 + 6.0 * t)).abs() < 1e-9, "{k}: {}", d1[k]);
            assert!((d2[k] - 6.0).abs() < 1e-8, "{k}: {}", d2[k]);
        }
        // Short input: the window shrinks; empty input is empty.
        assert_eq!(savgol(&[1.0, 2.0, 3.0], dt, 15, 2, 1).len(), 3);
        assert!(savgol(&[], dt, 5, 2, 1).is_empty());
    }

    #[test]
    fn a_steady_drive_is_comfortable_and_feasible() {
        let c = comfort(&straight_drive(5.0, 4.0));
        assert!(c.comfortable && !c.infeasible, "{c:?}");
        let c = comfort(&stopped_drive(5.0, 4.0));
        assert!(c.comfortable, "{c:?}");
    }

    #[test]
    fn a_steady_turn_reads_its_centripetal_acceleration() {
        // 10 m/s on circles of radius 50 m (2 m/s², 0.2 rad/s) and 15 m (6.7 m/s²).
        for (r, ok) in [(50.0, true), (15.0, false)] {
            let tr = drive(10.0, 6.0, |t, _| {
                let a = 10.0 * t / r;
                VehicleState::new(Pose2::new(r * a.sin(), r * (1.0 - a.cos()), a), 10.0)
            });
            let s = signals(&tr);
            let mid = s.lat_accel.len() / 2;
            assert!(
                (s.lat_accel[mid] - 100.0 / r).abs() < 1e-6,
                "{}",
                s.lat_accel[mid]
            );
            assert!((s.yaw_rate[mid] - 10.0 / r).abs() < 1e-9);
            let c = comfort(&tr);
            assert_eq!(c.comfortable, ok, "{c:?}");
            if !ok {
                assert_eq!(c.comfort_violations, vec!["lat_accel".to_string()]);
            }
        }
    }

    #[test]
    fn a_hard_brake_is_flagged_from_the_motion_not_the_actuator() {
        // 10 m/s, braking at 6 m/s² from t = 1 s to a stop: the poses show it.
        let tr = drive(10.0, 4.0, |t, _| {
            let (x, v) = if t < 1.0 {
                (10.0 * t, 10.0)
            } else {
                let tb = (t - 1.0).min(10.0 / 6.0);
                (10.0 + 10.0 * tb - 3.0 * tb * tb, 10.0 - 6.0 * tb)
            };
            VehicleState::new(Pose2::new(x, 0.0, 0.0), v)
        });
        let c = comfort(&tr);
        assert!(!c.comfortable);
        assert_eq!(c.comfort_violations[0], "lon_accel");
        // The actuator field alone changes nothing: a steady drive with a wild `accel`.
        // Neither does a pose jitter of 5 cm, which differencing positions would turn into
        // tens of m/s³.
        let mut tr = straight_drive(5.0, 4.0);
        tr.steps[10].sim.accel = -9.0;
        tr.steps[20].sim.pose.x += 0.05;
        assert!(comfort(&tr).comfortable);
        // A 3 m sideways jump in one step: |κ| far beyond 0.3 1/m.
        let mut tr = stopped_drive(5.0, 4.0);
        tr.steps[5].sim.pose.y += 3.0;
        tr.steps[5].sim.pose.yaw = 1.0;
        assert!(comfort(&tr).infeasible);
    }
}
