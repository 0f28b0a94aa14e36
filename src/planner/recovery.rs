//! The recovery expert: labels any state near a log with the 6 waypoints (0.5 s apart) that
//! rejoin the log path, in the path's Frenet frame ([`LogPath`]):
//!
//! - the lateral offset decays as e(t) = e(0)·exp(−t/τ) (τ = [`RECOVERY_TAU_S`] by default);
//! - the along-track position advances by the log's own along-track increments, from the
//!   current along-track position: s(t) = s(0) + s_log(t0 + t) − s_log(t0);
//! - the waypoints are the world points at (s(t), e(t)), expressed in the observation's frame.
//!
//! On the log (e(0) = 0, s(0) = s_log(t0)) the labels are the log's own future positions.
//! It labels the perturbed training copies and the states DAgger visits, and drives the
//! β-mixture's expert steps in log replay.

use super::{Plan, Planner};
use crate::data::types::Pose2;
use crate::observation::scene::LogPath;
use crate::observation::{DT_WP_US, Frame, N_FUT, Observation};

/// Default time constant of the lateral decay, seconds.
pub const RECOVERY_TAU_S: f64 = 1.0;

/// Name of the recovery expert's report row.
pub const RECOVERY_NAME: &str = "recovery-expert";

/// The recovery waypoints (world frame) from `pose` at `t_us` (see the module docs).
pub fn recovery_plan_world(path: &LogPath, t_us: i64, pose: &Pose2, tau_s: f64) -> Vec<[f64; 2]> {
    let f = path.frenet_near(pose.xy(), t_us);
    let s_now = path.s_at(t_us);
    (1..=N_FUT as i64)
        .map(|k| {
            let dt = k * DT_WP_US;
            let s = f.s + (path.s_at(t_us + dt) - s_now);
            let e = f.lateral * (-(dt as f64 * 1e-6) / tau_s).exp();
            path.route().to_world(s, e)
        })
        .collect()
}

/// The recovery waypoints in `frame` around `pose`.
pub fn recovery_plan(path: &LogPath, t_us: i64, pose: &Pose2, frame: Frame, tau_s: f64) -> Plan {
    let w = recovery_plan_world(path, t_us, pose, tau_s);
    std::array::from_fn(|k| frame.to_frame(pose, w[k]))
}

/// The recovery expert as a planner on one log.
#[derive(Clone, Copy, Debug)]
pub struct RecoveryExpert<'a> {
    pub path: &'a LogPath,
    pub tau_s: f64,
}

impl Planner for RecoveryExpert<'_> {
    fn name(&self) -> String {
        RECOVERY_NAME.into()
    }
    fn frame(&self) -> Frame {
        Frame::Ego
    }
    fn plan(&self, obs: &Observation) -> Plan {
        recovery_plan(self.path, obs.t_us, &obs.origin, obs.frame, self.tau_s)
    }
    fn plan_world(&self, obs: &Observation) -> Vec<[f64; 2]> {
        recovery_plan_world(self.path, obs.t_us, &obs.origin, self.tau_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::types::{DrivingLog, LogSource, derive_ego_states};

    const V: f64 = 5.0;

    /// A 20 s log at 10 Hz at 5 m/s: along x (`radius` = None) or on a circle of `radius`
    /// turning left around (0, radius).
    fn log(radius: Option<f64>) -> DrivingLog {
        let samples: Vec<(i64, Pose2)> = (0..=200)
            .map(|k| {
                let s = V * k as f64 * 0.1;
                let p = match radius {
                    None => Pose2::new(s, 0.0, 0.0),
                    Some(r) => {
                        let a = s / r;
                        Pose2::new(r * a.sin(), r - r * a.cos(), a)
                    }
                };
                (k * 100_000, p)
            })
            .collect();
        let ego = derive_ego_states(&samples);
        DrivingLog {
            name: "recovery".into(),
            token: "recovery".into(),
            location: "test".into(),
            keyframes: (0..ego.len()).step_by(5).collect(),
            ego,
            agents: Vec::new(),
            map: None,
            lanes: None,
            source: LogSource::Nuscenes,
        }
    }

    /// The log pose at `t` offset `e` to the left, turned by `dyaw`.
    fn offset_pose(l: &DrivingLog, t: i64, e: f64, dyaw: f64) -> Pose2 {
        let p = l.pose_clamped(t);
        Pose2::new(p.x - p.yaw.sin() * e, p.y + p.yaw.cos() * e, p.yaw + dyaw)
    }

    #[test]
    fn on_the_log_the_labels_are_the_log_future() {
        for radius in [None, Some(40.0)] {
            let l = log(radius);
            let path = LogPath::new(&l).unwrap();
            for t in [2_000_000, 5_250_000, 9_900_000] {
                let pose = l.pose_clamped(t);
                let plan = recovery_plan(&path, t, &pose, Frame::Ego, RECOVERY_TAU_S);
                for (k, p) in plan.iter().enumerate() {
                    let want = Frame::Ego
                        .to_frame(&pose, l.pose_clamped(t + (k as i64 + 1) * DT_WP_US).xy());
                    let err = (p[0] - want[0]).hypot(p[1] - want[1]);
                    assert!(err < 1e-6, "{radius:?} t {t} k {k}: {p:?} vs {want:?}");
                }
            }
        }
    }

    #[test]
    fn offsets_decay_with_tau_on_a_straight() {
        let l = log(None);
        let path = LogPath::new(&l).unwrap();
        let t = 4_000_000; // x = 20
        for (e0, dyaw) in [(0.0, 0.0), (1.0, 0.0), (-2.0, 10f64.to_radians())] {
            let pose = offset_pose(&l, t, e0, dyaw);
            let world = recovery_plan_world(&path, t, &pose, RECOVERY_TAU_S);
            let ego = recovery_plan(&path, t, &pose, Frame::Ego, RECOVERY_TAU_S);
            for k in 1..=N_FUT {
                let tk = 0.5 * k as f64;
                // By hand: x = 20 + 5 t, y = e0 · exp(−t / 1 s).
                let (x, y) = (20.0 + V * tk, e0 * (-tk).exp());
                let w = world[k - 1];
                assert!((w[0] - x).abs() < 1e-9 && (w[1] - y).abs() < 1e-9, "{w:?}");
                // In the ego frame: rotated by −dyaw about the ego.
                let (dx, dy) = (x - 20.0, y - e0);
                let (s, c) = dyaw.sin_cos();
                let want = [c * dx + s * dy, -s * dx + c * dy];
                let p = ego[k - 1];
                assert!((p[0] - want[0]).abs() < 1e-9 && (p[1] - want[1]).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn offsets_decay_with_tau_on_an_arc() {
        // Radius 40 m, left turn: a left offset e sits on the circle of radius 40 − e.
        let r = 40.0;
        let l = log(Some(r));
        let path = LogPath::new(&l).unwrap();
        let t = 4_000_000; // arc length 20 m
        for (e0, dyaw) in [(0.0, 0.0), (1.0, 0.0), (-2.0, 10f64.to_radians())] {
            let pose = offset_pose(&l, t, e0, dyaw);
            let world = recovery_plan_world(&path, t, &pose, RECOVERY_TAU_S);
            for k in 1..=N_FUT {
                let tk = 0.5 * k as f64;
                let a = (20.0 + V * tk) / r;
                let e = e0 * (-tk).exp();
                let want = [(r - e) * a.sin(), r - (r - e) * a.cos()];
                let w = world[k - 1];
                // The path is the 10 Hz polyline of the circle: its chords (0.5 m) sag by
                // 0.5² / (8 · 40) < 1 mm, and their normals turn by up to half a chord's
                // angle (0.5 / 80 rad) from the radius, which moves an offset e by e · 0.5 / 80
                // along the track (and the start's projection by as much again).
                let tol = 1e-3 + 2.0 * e0.abs() * 0.5 / (2.0 * r);
                let err = (w[0] - want[0]).hypot(w[1] - want[1]);
                assert!(
                    err < tol,
                    "e0 {e0} k {k}: {w:?} vs {want:?} ({err} > {tol})"
                );
            }
        }
    }
}
