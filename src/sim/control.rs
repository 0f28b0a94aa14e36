//! The tracking controller: turns a planner's waypoints into an [`Actuation`].
//!
//! * **Steering: pure pursuit** on the polyline `[plan_start, wp₁, …, wp_m]`. The pursuit
//!   reference point is the **rear axle** ([`EGO_REAR_AXLE_OFFSET`] = 1.294 m behind the box
//!   centre reported by [`VehicleState::pose`]), whose velocity is along the heading for a
//!   bicycle, so the classic geometry is exact: the lookahead distance is
//!   `L_d = clamp(lookahead_min + lookahead_gain · v, lookahead_min, lookahead_max)`
//!   (defaults 2.0 m + 0.3 s · v, capped at 15.0 m); the lookahead point lies `L_d` further
//!   along the path (arc length) than the rear axle's projection onto the path (the first and
//!   last segments are extended as straight lines when the projection or the lookahead point
//!   falls outside the polyline); with α the angle to that point in the vehicle frame and
//!   d its distance from the rear axle (= L_d when on the path),
//!   `steer = atan(2 L sin α / d)`, L = wheelbase 2.588 m. A lookahead point behind the
//!   axle (|α| > 90°) gives steer 0: the car cannot reverse, so it does not turn around.
//! * **Passed waypoints**: leading waypoints behind `plan_start` along its heading (the car
//!   is ahead of the plan's schedule) are moved onto `plan_start`, so their intervals ask for
//!   speed 0 and steering ignores them.
//! * **Speed: P control with preview.** Waypoint speeds are consecutive waypoint distances
//!   divided by `dt_wp` (including plan_start → wp₁); the speed of segment k is placed at the
//!   middle of its interval, t = (k + ½)·dt_wp after the plan time, and the profile is read
//!   by linear interpolation (clamped to the first/last segment) at
//!   `now + preview − plan_t0`. `accel = speed_kp · (v_target − v)`, default
//!   `speed_kp` = 3.0 1/s and `preview` = 0.3 s (≈ 1 / speed_kp, which removes most of the
//!   steady-state lag of a P controller on a speed ramp). No feed-forward term.
//! * **Degenerate plans → stop**: no waypoints, any non-finite coordinate, `dt_wp` not
//!   finite and > 0, or a polyline shorter than [`STOP_PATH_LENGTH`] = 1 mm in total
//!   (e.g. every waypoint at the current position) give target speed 0 and steer 0. The
//!   output is always finite (a non-finite state gives `accel = 0, steer = 0` components).
//!
//! The output is the *command*; the dynamics backend applies its [`Limits`] to it.
//!
//! [`Limits`]: crate::sim::dynamics::Limits

use serde::{Deserialize, Serialize};

use crate::data::types::{EGO_WHEELBASE, Pose2};
use crate::sim::dynamics::{Actuation, EGO_REAR_AXLE_OFFSET, VehicleState};

/// Total path length below which a plan is treated as "stop", metres.
pub const STOP_PATH_LENGTH: f64 = 1e-3;
/// Consecutive path points closer than this are merged, metres.
const MERGE_EPS: f64 = 1e-6;

/// Tuning of the tracking controller. Unknown keys are rejected; missing keys take the
/// defaults below.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerParams {
    /// Smallest lookahead distance, m (default 2.0).
    pub lookahead_min: f64,
    /// Lookahead growth with speed, s (default 0.3: L_d = 2.0 + 0.3·v).
    pub lookahead_gain: f64,
    /// Largest lookahead distance, m (default 15.0).
    pub lookahead_max: f64,
    /// Speed-error gain, 1/s (default 3.0).
    pub speed_kp: f64,
    /// Time ahead of `now` at which the target speed is read from the plan, s (default 0.3).
    pub preview: f64,
}

impl Default for ControllerParams {
    fn default() -> Self {
        Self {
            lookahead_min: 2.0,
            lookahead_gain: 0.3,
            lookahead_max: 15.0,
            speed_kp: 3.0,
            preview: 0.3,
        }
    }
}

impl ControllerParams {
    /// Refuse tunings the controller would only survive by clamping: the lookaheads, the
    /// lookahead gain and `speed_kp` must be positive and finite, `lookahead_min` at most
    /// `lookahead_max`, `preview` finite and ≥ 0. Errors name the `[controller]` key and value.
    pub fn validate(&self) -> anyhow::Result<()> {
        for (name, v) in [
            ("lookahead_min", self.lookahead_min),
            ("lookahead_gain", self.lookahead_gain),
            ("lookahead_max", self.lookahead_max),
            ("speed_kp", self.speed_kp),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                anyhow::bail!("controller.{name} must be positive and finite, got {v}");
            }
        }
        if self.lookahead_min > self.lookahead_max {
            anyhow::bail!(
                "controller.lookahead_min ({}) must be at most controller.lookahead_max ({})",
                self.lookahead_min,
                self.lookahead_max
            );
        }
        if !(self.preview >= 0.0 && self.preview.is_finite()) {
            anyhow::bail!(
                "controller.preview must be ≥ 0 and finite, got {}",
                self.preview
            );
        }
        Ok(())
    }
}

/// Pure pursuit + speed P-control tracking controller (see the module docs).
#[derive(Clone, Debug)]
pub struct Controller {
    params: ControllerParams,
    wheelbase: f64,
    rear_offset: f64,
}

/// Speed read from a plan's waypoint-speed profile `t` seconds after the plan time:
/// segment speeds |p_{k+1} − p_k| / `dt_wp` (p₀ = `start`) placed at (k + ½)·`dt_wp`,
/// linearly interpolated, clamped to the ends. 0 for an empty plan or `dt_wp` not > 0.
pub fn plan_speed_at(start: [f64; 2], plan: &[[f64; 2]], dt_wp: f64, t: f64) -> f64 {
    if plan.is_empty() || !(dt_wp.is_finite() && dt_wp > 0.0) {
        return 0.0;
    }
    let speeds: Vec<f64> = step_lengths(start, plan)
        .iter()
        .map(|l| l / dt_wp)
        .collect();
    speed_profile_at(&speeds, dt_wp, t)
}

/// |p_{k+1} − p_k| along `start`, `plan[0]`, `plan[1]`, …: the lengths behind the segment
/// speeds of [`plan_speed_at`] and the path's arc length.
fn step_lengths(start: [f64; 2], plan: &[[f64; 2]]) -> Vec<f64> {
    std::iter::once(start)
        .chain(plan.iter().copied())
        .zip(plan)
        .map(|(a, b)| (b[0] - a[0]).hypot(b[1] - a[1]))
        .collect()
}

/// [`plan_speed_at`] from its segment speeds (at least one).
fn speed_profile_at(seg: &[f64], dt_wp: f64, t: f64) -> f64 {
    let m = seg.len();
    let x = t / dt_wp - 0.5; // fractional segment index
    if x.is_nan() || x <= 0.0 {
        return seg[0];
    }
    if x >= (m - 1) as f64 {
        return seg[m - 1];
    }
    let k = x.floor() as usize;
    let f = x - k as f64;
    seg[k] * (1.0 - f) + seg[k + 1] * f
}

/// A plan as the controller tracks it, prepared once: the waypoints it has already passed
/// moved onto its start, and the path through them (`None`: the controller stops).
#[derive(Clone, Debug)]
pub struct PreparedPlan {
    t0_us: i64,
    dt_wp: f64,
    /// The segment speeds of [`plan_speed_at`] through the (moved) waypoints, computed
    /// once; filled whenever `path` is.
    speeds: Vec<f64>,
    path: Option<Path>,
}

impl PreparedPlan {
    /// `plan` as [`Controller::actuation`] takes it.
    pub fn new(t0_us: i64, start: Pose2, plan: &[[f64; 2]], dt_wp: f64) -> PreparedPlan {
        let finite_plan = start.x.is_finite()
            && start.y.is_finite()
            && plan.iter().all(|p| p[0].is_finite() && p[1].is_finite());
        let usable = !plan.is_empty() && finite_plan && dt_wp.is_finite() && dt_wp > 0.0;
        // Waypoints the vehicle has already passed (behind `start` along its heading) are
        // moved onto `start`: the vehicle is ahead of schedule there, so those intervals ask
        // for speed 0 and steering ignores them. Without this, an unsigned segment length
        // would ask for speed toward a point behind the car, and pursuit would turn it
        // around.
        let (sh, ch) = start.yaw.sin_cos();
        let mut ahead_seen = false;
        let points: Vec<[f64; 2]> = plan
            .iter()
            .map(|p| {
                let along = (p[0] - start.x) * ch + (p[1] - start.y) * sh;
                ahead_seen |= along > 0.0;
                if ahead_seen { *p } else { start.xy() }
            })
            .collect();
        let lengths = if usable {
            step_lengths(start.xy(), &points)
        } else {
            Vec::new()
        };
        let path = usable
            .then(|| Path::new(start.xy(), &points, &lengths))
            .filter(|p| p.pts.len() >= 2 && p.length() >= STOP_PATH_LENGTH);
        // The lengths become the segment speeds in place (a plan without a path has none).
        let mut speeds = if path.is_some() { lengths } else { Vec::new() };
        speeds.iter_mut().for_each(|l| *l /= dt_wp);
        PreparedPlan {
            t0_us,
            dt_wp,
            speeds,
            path,
        }
    }
}

/// A polyline with cumulative arc length, for projection and arc-length lookup.
#[derive(Clone, Debug)]
struct Path {
    pts: Vec<[f64; 2]>,
    /// Cumulative arc length at each point.
    s: Vec<f64>,
    /// Each segment's direction, `(b − a) / l` (its length `l` from `s`), computed once.
    dirs: Vec<[f64; 2]>,
}

impl Path {
    /// Through `start` and `plan`, merging points closer than [`MERGE_EPS`] to the last one
    /// kept; `lengths` are [`step_lengths`] of the same points (each the distance to the last
    /// one kept while the previous point was kept).
    fn new(start: [f64; 2], plan: &[[f64; 2]], lengths: &[f64]) -> Self {
        let mut pts = Vec::with_capacity(plan.len() + 1);
        let mut s = Vec::with_capacity(plan.len() + 1);
        pts.push(start);
        s.push(0.0);
        let mut prev_kept = true;
        for (&p, &step) in plan.iter().zip(lengths) {
            let q = pts[pts.len() - 1];
            let l = if prev_kept {
                step
            } else {
                (p[0] - q[0]).hypot(p[1] - q[1])
            };
            prev_kept = l > MERGE_EPS;
            if prev_kept {
                let total = s[s.len() - 1];
                pts.push(p);
                s.push(total + l);
            }
        }
        let dirs = pts
            .windows(2)
            .zip(s.windows(2))
            .map(|(p, s)| {
                let l = s[1] - s[0];
                [(p[1][0] - p[0][0]) / l, (p[1][1] - p[0][1]) / l]
            })
            .collect();
        Self { pts, s, dirs }
    }

    fn length(&self) -> f64 {
        self.s[self.s.len() - 1]
    }

    /// Arc length of the point of the path closest to `p`; the first segment is extended
    /// backwards and the last one forwards (so the result may be < 0 or > length).
    /// Needs at least two points.
    fn project(&self, p: [f64; 2]) -> f64 {
        let nseg = self.pts.len() - 1;
        let mut best = (f64::INFINITY, 0.0);
        for i in 0..nseg {
            let a = self.pts[i];
            let l = self.s[i + 1] - self.s[i];
            let [dx, dy] = self.dirs[i];
            let mut t = (p[0] - a[0]) * dx + (p[1] - a[1]) * dy;
            if i > 0 {
                t = t.max(0.0);
            }
            if i + 1 < nseg {
                t = t.min(l);
            }
            let (qx, qy) = (a[0] + dx * t, a[1] + dy * t);
            let d2 = (p[0] - qx).powi(2) + (p[1] - qy).powi(2);
            if d2 < best.0 {
                best = (d2, self.s[i] + t);
            }
        }
        best.1
    }

    /// Point at arc length `s` (linear extrapolation of the end segments outside [0, length]).
    fn point_at(&self, s: f64) -> [f64; 2] {
        let nseg = self.pts.len() - 1;
        // Segment index: last i with s_i <= s, within [0, nseg - 1].
        let i = self
            .s
            .partition_point(|&si| si <= s)
            .saturating_sub(1)
            .min(nseg - 1);
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        let l = self.s[i + 1] - self.s[i];
        let t = (s - self.s[i]) / l;
        [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]
    }
}

impl Controller {
    /// A controller for the ego geometry (wheelbase 2.588 m, rear axle 1.294 m behind the centre).
    pub fn new(params: ControllerParams) -> Self {
        Self::with_geometry(params, EGO_WHEELBASE, EGO_REAR_AXLE_OFFSET)
    }

    /// A controller for another geometry: `wheelbase` (m) and `rear_offset`, the distance
    /// from the pose reference point back to the rear axle (m).
    pub fn with_geometry(params: ControllerParams, wheelbase: f64, rear_offset: f64) -> Self {
        Self {
            params,
            wheelbase,
            rear_offset,
        }
    }

    /// The tuning.
    pub fn params(&self) -> &ControllerParams {
        &self.params
    }

    /// Lookahead distance at speed `v`, m: clamp(min + gain·v, min, max), at least 0.1 m.
    pub fn lookahead(&self, v: f64) -> f64 {
        let p = &self.params;
        let v = if v.is_finite() { v.max(0.0) } else { 0.0 };
        let lo = if p.lookahead_min.is_finite() {
            p.lookahead_min.max(0.1)
        } else {
            2.0
        };
        let hi = if p.lookahead_max.is_finite() {
            p.lookahead_max.max(lo)
        } else {
            lo
        };
        let ld = lo + p.lookahead_gain * v;
        if ld.is_finite() {
            ld.max(lo).min(hi)
        } else {
            lo
        }
    }

    /// The actuation command at time `now_us` (µs) for the vehicle in `state`.
    ///
    /// `plan`: world-frame waypoints (m) at times `plan_t0_us` + `dt_wp`·(k+1) s,
    /// k = 0..m−1, predicted at `plan_t0_us` (µs) when the vehicle was at `plan_start`.
    /// Returns the commanded accel (m/s²) and front-wheel steer (rad); always finite.
    /// [`Controller::actuation_for`] on [`PreparedPlan::new`].
    pub fn actuation(
        &self,
        state: &VehicleState,
        now_us: i64,
        plan_t0_us: i64,
        plan_start: Pose2,
        plan: &[[f64; 2]],
        dt_wp: f64,
    ) -> Actuation {
        self.actuation_for(
            state,
            now_us,
            &PreparedPlan::new(plan_t0_us, plan_start, plan, dt_wp),
        )
    }

    /// [`Controller::actuation`] for a plan prepared once when it was made (the rollout
    /// tracks one plan over several steps): the same command.
    pub fn actuation_for(
        &self,
        state: &VehicleState,
        now_us: i64,
        plan: &PreparedPlan,
    ) -> Actuation {
        let kp = if self.params.speed_kp.is_finite() {
            self.params.speed_kp
        } else {
            0.0
        };
        let v = if state.speed.is_finite() {
            state.speed.max(0.0)
        } else {
            0.0
        };
        let (plan_t0_us, dt_wp) = (plan.t0_us, plan.dt_wp);
        let Some(path) = plan.path.as_ref() else {
            // Stop: target speed 0, wheels straight.
            return Actuation {
                accel: finite_or_zero(kp * (0.0 - v)),
                steer: 0.0,
            };
        };
        // Speed.
        let preview = if self.params.preview.is_finite() {
            self.params.preview
        } else {
            0.0
        };
        let t = now_us.saturating_sub(plan_t0_us) as f64 * 1e-6 + preview;
        let v_target = speed_profile_at(&plan.speeds, dt_wp, t);
        let accel = finite_or_zero(kp * (v_target - v));

        // Steering: pure pursuit from the rear axle.
        let (sy, cy) = crate::util::geometry::sin_cos(state.pose.yaw);
        let rear = [
            state.pose.x - self.rear_offset * cy,
            state.pose.y - self.rear_offset * sy,
        ];
        let ld = self.lookahead(v);
        let s_proj = path.project(rear);
        let target = path.point_at(s_proj + ld);
        let (dx, dy) = (target[0] - rear[0], target[1] - rear[1]);
        let lx = cy * dx + sy * dy;
        let ly = -sy * dx + cy * dy;
        let d = lx.hypot(ly);
        // A lookahead point behind the rear axle means the car is past the path's end: it
        // cannot reverse, so it keeps its wheels straight rather than turning around.
        let steer = if d > 1e-6 && lx > 0.0 {
            (2.0 * self.wheelbase * (ly / d) / d.max(0.1)).atan()
        } else {
            0.0
        };
        Actuation {
            accel,
            steer: finite_or_zero(steer),
        }
    }
}

#[inline]
fn finite_or_zero(x: f64) -> f64 {
    if x.is_finite() { x } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::types::wrap_angle;
    use crate::sim::dynamics::{Dynamics, KinematicBicycle, Limits};

    const DT: f64 = 0.1;
    const DT_US: i64 = 100_000;

    #[test]
    fn validate_refuses_negative_non_finite_and_crossed_tunings() {
        assert!(ControllerParams::default().validate().is_ok());
        let d = ControllerParams::default();
        for (p, want) in [
            (
                ControllerParams {
                    speed_kp: -1.0,
                    ..d
                },
                "controller.speed_kp must be positive and finite, got -1",
            ),
            (
                ControllerParams {
                    lookahead_gain: f64::NAN,
                    ..d
                },
                "controller.lookahead_gain must be positive and finite, got NaN",
            ),
            (
                ControllerParams {
                    lookahead_max: f64::INFINITY,
                    ..d
                },
                "controller.lookahead_max must be positive and finite, got inf",
            ),
            (
                ControllerParams {
                    lookahead_min: 0.0,
                    ..d
                },
                "controller.lookahead_min must be positive and finite, got 0",
            ),
            (
                ControllerParams {
                    lookahead_min: 20.0,
                    ..d
                },
                "controller.lookahead_min (20) must be at most controller.lookahead_max (15)",
            ),
            (
                ControllerParams { preview: -0.1, ..d },
                "controller.preview must be ≥ 0 and finite, got -0.1",
            ),
            (
                ControllerParams {
                    preview: f64::NAN,
                    ..d
                },
                "controller.preview must be ≥ 0 and finite, got NaN",
            ),
        ] {
            let e = p.validate().unwrap_err().to_string();
            assert_eq!(e, want);
        }
        assert!(ControllerParams { preview: 0.0, ..d }.validate().is_ok());
    }

    #[test]
    fn control_params_serde_defaults_and_unknown_fields() {
        let p: ControllerParams = serde_json::from_str("{}").unwrap();
        assert_eq!(p, ControllerParams::default());
        let p: ControllerParams = serde_json::from_str(r#"{"speed_kp": 2.0}"#).unwrap();
        assert_eq!(p.speed_kp, 2.0);
        assert_eq!(p.lookahead_min, 2.0);
        assert!(serde_json::from_str::<ControllerParams>(r#"{"kp": 2.0}"#).is_err());
        let c = Controller::new(ControllerParams::default());
        assert_eq!(c.lookahead(0.0), 2.0);
        let d = ControllerParams::default();
        let ld10 =
            (d.lookahead_min + d.lookahead_gain * 10.0).clamp(d.lookahead_min, d.lookahead_max);
        assert!((c.lookahead(10.0) - ld10).abs() < 1e-12);
        assert_eq!(c.lookahead(100.0), 15.0);
    }

    #[test]
    fn path_from_step_lengths_equals_measuring_to_the_last_kept_point() {
        // The path as first written: each point measured against the last one kept.
        let reference = |start: [f64; 2], plan: &[[f64; 2]]| {
            let (mut pts, mut s) = (vec![start], vec![0.0]);
            for &p in plan {
                let q = pts[pts.len() - 1];
                let l: f64 = (p[0] - q[0]).hypot(p[1] - q[1]);
                if l > MERGE_EPS {
                    pts.push(p);
                    s.push(s[s.len() - 1] + l);
                }
            }
            (pts, s)
        };
        let e = 0.4 * MERGE_EPS;
        let start = [0.3, -0.7];
        let plans: [&[[f64; 2]]; 5] = [
            &[[1.0, 0.0], [3.0, 0.5], [6.0, 1.5]],
            // Repeats and steps below MERGE_EPS, in a row: the next point is measured from
            // the last kept one, not from the merged one.
            &[
                [0.3, -0.7],
                [0.3 + e, -0.7],
                [0.3 + 2.0 * e, -0.7],
                [2.0, 0.0],
            ],
            &[
                [1.0, 1.0],
                [1.0, 1.0],
                [1.0 + e, 1.0 - e],
                [1.0 + 3.0 * e, 1.0],
                [4.0, 2.0],
            ],
            &[[0.3 + e, -0.7]],
            &[],
        ];
        for plan in plans {
            let p = Path::new(start, plan, &step_lengths(start, plan));
            let (pts, s) = reference(start, plan);
            assert_eq!(p.pts, pts, "{plan:?}");
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&p.s), bits(&s), "{plan:?}");
        }
    }

    #[test]
    fn control_speed_profile_interpolation() {
        // Segments of 1, 2, 3 m over 0.5 s: 2, 4, 6 m/s at 0.25, 0.75, 1.25 s.
        let plan = [[1.0, 0.0], [3.0, 0.0], [6.0, 0.0]];
        let f = |t| plan_speed_at([0.0, 0.0], &plan, 0.5, t);
        assert_eq!(f(0.0), 2.0);
        assert!((f(0.5) - 3.0).abs() < 1e-12);
        assert!((f(1.0) - 5.0).abs() < 1e-12);
        assert_eq!(f(9.0), 6.0);
        assert_eq!(f(f64::NAN), 2.0);
        assert_eq!(plan_speed_at([0.0, 0.0], &[], 0.5, 1.0), 0.0);
    }

    /// Straight path along +x at `v` m/s: waypoints every 0.5 s for `secs` seconds.
    fn straight_plan(v: f64, secs: f64) -> Vec<[f64; 2]> {
        let m = (secs / 0.5) as usize;
        (1..=m).map(|k| [v * 0.5 * k as f64, 0.0]).collect()
    }

    #[test]
    fn control_straight_path_converges_from_lateral_offset() {
        let c = Controller::new(ControllerParams::default());
        let mut dynm = KinematicBicycle::new(Limits::default());
        let v = 10.0;
        dynm.reset(VehicleState::new(Pose2::new(0.0, 1.0, 0.0), v));
        let plan = straight_plan(v, 40.0);
        let start = Pose2::new(0.0, 0.0, 0.0);
        let mut max_after = 0.0_f64;
        for i in 0..200 {
            let now = i as i64 * DT_US;
            let cmd = c.actuation(&dynm.state(), now, 0, start, &plan, 0.5);
            let s = dynm.step(cmd, DT, &[]).state;
            if (i + 1) as f64 * DT >= 10.0 {
                max_after = max_after.max(s.pose.y.abs());
            }
        }
        println!("straight: max |lateral error| after 10 s = {max_after:.2e} m");
        assert!(max_after < 0.1, "lateral error {max_after}");
        assert!((dynm.state().speed - v).abs() < 0.05);
    }

    #[test]
    fn control_circle_path_radial_error() {
        // Circle of radius 30 m about the origin, driven counter-clockwise at 10 m/s; the
        // planner re-plans every 0.5 s from the current pose (6 s of waypoints on the circle).
        let (r, v) = (30.0, 10.0);
        let c = Controller::new(ControllerParams::default());
        let mut dynm = KinematicBicycle::new(Limits::default());
        let th0 = -0.4_f64;
        dynm.reset(VehicleState::new(
            Pose2::new(
                r * th0.cos(),
                r * th0.sin(),
                wrap_angle(th0 + std::f64::consts::FRAC_PI_2),
            ),
            v,
        ));
        let mut plan = Vec::new();
        let mut plan_start = dynm.state().pose;
        let mut plan_t = 0;
        let mut worst = 0.0_f64;
        for i in 0..400 {
            let now = i as i64 * DT_US;
            if i % 5 == 0 {
                let p = dynm.state().pose;
                let th = p.y.atan2(p.x);
                plan = (1..=12)
                    .map(|k| {
                        let a = th + v * 0.5 * k as f64 / r;
                        [r * a.cos(), r * a.sin()]
                    })
                    .collect();
                plan_start = p;
                plan_t = now;
            }
            let cmd = c.actuation(&dynm.state(), now, plan_t, plan_start, &plan, 0.5);
            let s = dynm.step(cmd, DT, &[]).state;
            worst = worst.max((s.pose.x.hypot(s.pose.y) - r).abs());
        }
        println!("circle R=30 m at 10 m/s, 40 s: max radial error = {worst:.3} m");
        assert!(worst < 0.3, "radial error {worst}");
    }

    #[test]
    fn control_tracks_with_rapier_backend() {
        use crate::sim::dynamics::RapierDynamics;
        // Straight from a 1 m offset, then the 30 m circle, on the physics backend.
        let c = Controller::new(ControllerParams::default());
        let mut dynm = RapierDynamics::new(Limits::default());
        let v = 10.0;
        dynm.reset(VehicleState::new(Pose2::new(0.0, 1.0, 0.0), v));
        let plan = straight_plan(v, 40.0);
        let start = Pose2::new(0.0, 0.0, 0.0);
        let mut max_after = 0.0_f64;
        for i in 0..200 {
            let cmd = c.actuation(&dynm.state(), i as i64 * DT_US, 0, start, &plan, 0.5);
            let s = dynm.step(cmd, DT, &[]).state;
            if (i + 1) as f64 * DT >= 10.0 {
                max_after = max_after.max(s.pose.y.abs());
            }
        }
        println!("rapier straight: max |lateral error| after 10 s = {max_after:.2e} m");
        assert!(max_after < 0.1, "lateral error {max_after}");
        let r = 30.0;
        dynm.reset(VehicleState::new(
            Pose2::new(r, 0.0, std::f64::consts::FRAC_PI_2),
            v,
        ));
        let (mut plan, mut plan_start, mut plan_t) = (Vec::new(), dynm.state().pose, 0);
        let mut worst = 0.0_f64;
        for i in 0..400 {
            let now = i as i64 * DT_US;
            if i % 5 == 0 {
                let p = dynm.state().pose;
                let th = p.y.atan2(p.x);
                plan = (1..=12)
                    .map(|k| {
                        let a = th + v * 0.5 * k as f64 / r;
                        [r * a.cos(), r * a.sin()]
                    })
                    .collect();
                plan_start = p;
                plan_t = now;
            }
            let cmd = c.actuation(&dynm.state(), now, plan_t, plan_start, &plan, 0.5);
            let s = dynm.step(cmd, DT, &[]).state;
            worst = worst.max((s.pose.x.hypot(s.pose.y) - r).abs());
        }
        println!("rapier circle R=30 m at 10 m/s, 40 s: max radial error = {worst:.3} m");
        assert!(worst < 0.3, "radial error {worst}");
    }

    #[test]
    fn control_speed_reaches_target() {
        let c = Controller::new(ControllerParams::default());
        let mut dynm = KinematicBicycle::new(Limits::default());
        dynm.reset(VehicleState::new(Pose2::new(0.0, 0.0, 0.0), 0.0));
        let plan = straight_plan(8.0, 60.0);
        let start = Pose2::new(0.0, 0.0, 0.0);
        for i in 0..150 {
            let cmd = c.actuation(&dynm.state(), i * DT_US, 0, start, &plan, 0.5);
            dynm.step(cmd, DT, &[]);
        }
        let v = dynm.state().speed;
        println!("speed after 15 s (target 8 m/s): {v:.4}");
        assert!((v - 8.0).abs() < 0.05, "speed {v}");
        // Slowing down works too.
        let plan = straight_plan(3.0, 60.0);
        let start = dynm.state().pose;
        let s0 = dynm.state();
        let plan: Vec<[f64; 2]> = plan.iter().map(|p| [p[0] + s0.pose.x, p[1]]).collect();
        for i in 0..150 {
            let cmd = c.actuation(&dynm.state(), i * DT_US, 0, start, &plan, 0.5);
            dynm.step(cmd, DT, &[]);
        }
        assert!(
            (dynm.state().speed - 3.0).abs() < 0.05,
            "{:?}",
            dynm.state()
        );
    }

    #[test]
    fn control_degenerate_inputs_are_finite() {
        let c = Controller::new(ControllerParams::default());
        let here = Pose2::new(5.0, -3.0, 0.7);
        let st = VehicleState::new(here, 4.0);
        // Every waypoint at the current position: stop, wheels straight.
        let a = c.actuation(&st, 0, 0, here, &[[5.0, -3.0]; 6], 0.5);
        assert_eq!(a.steer, 0.0);
        let kp = ControllerParams::default().speed_kp;
        assert!((a.accel + kp * 4.0).abs() < 1e-12, "{a:?}");
        let nan = f64::NAN;
        let inf = f64::INFINITY;
        let cases: Vec<(VehicleState, Pose2, Vec<[f64; 2]>, f64)> = vec![
            (st, here, vec![], 0.5),
            (st, here, vec![[nan, 1.0]; 6], 0.5),
            (st, here, vec![[inf, -inf]; 6], 0.5),
            (st, Pose2::new(nan, nan, nan), vec![[1.0, 1.0]; 6], 0.5),
            (st, here, vec![[6.0, -3.0], [7.0, -3.0]], 0.0),
            (st, here, vec![[6.0, -3.0], [7.0, -3.0]], nan),
            (st, here, vec![[6.0, -3.0], [7.0, -3.0]], -1.0),
            (
                VehicleState::new(Pose2::new(nan, 0.0, nan), nan),
                here,
                vec![[6.0, -3.0]],
                0.5,
            ),
            (VehicleState::new(here, inf), here, vec![[6.0, -3.0]], 0.5),
            (st, here, vec![[1e300, 1e300], [-1e300, 1e300]], 0.5),
            (st, here, vec![[5.0 + 1e-9, -3.0]; 3], 0.5),
            // Lookahead point straight behind the car.
            (
                st,
                here,
                vec![
                    [0.0, -3.0 - 5.0 * 0.7f64.tan()],
                    [-5.0, -3.0 - 10.0 * 0.7f64.tan()],
                ],
                0.5,
            ),
            (st, Pose2::new(0.0, 0.0, 0.0), vec![[1e-12, 0.0]], 1e-300),
        ];
        for (s, start, plan, dtw) in cases {
            for now in [i64::MIN / 4, -1, 0, 300_000, i64::MAX / 4] {
                let a = c.actuation(&s, now, 0, start, &plan, dtw);
                assert!(
                    a.accel.is_finite() && a.steer.is_finite(),
                    "{s:?} {plan:?} {dtw}: {a:?}"
                );
            }
        }
        // Weird tuning still gives finite output.
        let bad = Controller::new(ControllerParams {
            lookahead_min: nan,
            lookahead_gain: inf,
            lookahead_max: -1.0,
            speed_kp: nan,
            preview: inf,
        });
        let a = bad.actuation(&st, 0, 0, here, &[[6.0, -3.0], [8.0, -2.0]], 0.5);
        assert!(a.accel.is_finite() && a.steer.is_finite(), "{a:?}");
    }
}
