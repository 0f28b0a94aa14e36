//! Kinematic bicycle backend (`"kinematic"`).
//!
//! The bicycle reference point is the **rear axle**, [`EGO_REAR_AXLE_OFFSET`] = 1.294 m
//! behind the box centre that [`VehicleState::pose`] reports; the conversion is exact
//! (centre = rear axle + offset · heading) in both directions.
//!
//! Model (rear axle `p`, heading ψ, longitudinal speed v, front-wheel angle δ, accel a,
//! wheelbase L = 2.588 m, curvature κ = tan δ / L):
//!
//! ```text
//! ṗ = v (cos ψ, sin ψ),   ψ̇ = v κ,   v̇ = a   (v ≥ 0: no reversing)
//! ```
//!
//! With δ and a held constant over a step the path is a circular arc (κ constant), so the
//! step is integrated **exactly** in arc length: the distance travelled is
//! s = v₀ t + a t²/2 (or v₀²/(2|a|) when braking to a stop inside the step, after which the
//! car stands still), the heading advances by κ s, and the rear axle moves along the chord
//! of length s · sinc(κ s / 2) in the direction ψ₀ + κ s / 2. This has no discretisation
//! error for any step length; only rounding remains (the unit tests keep a 3000-step circle
//! on its closed-form radius to 1e-6 m).
//!
//! Cost: one step is a handful of flops and five trigonometric calls, no allocation.
//! Measured (release; `cargo test --release --lib -- kinematic_throughput --ignored
//! --nocapture --test-threads=1`; 2-core build machine under a load average of ≈ 3):
//! ≈ 9.6 × 10⁶ steps/s (≈ 100 ns per step), ten times the 10⁶ steps/s target.

use nalgebra::Vector2;

use super::{
    Actuation, AgentBox, Dynamics, EGO_REAR_AXLE_OFFSET, Limits, StepOutcome, VehicleState,
};
use crate::data::types::{EGO_WHEELBASE, Pose2, wrap_angle};

/// `sin(x) / x`, accurate near 0.
#[inline]
pub(crate) fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-4 {
        1.0 - x * x / 6.0
    } else {
        x.sin() / x
    }
}

/// Kinematic bicycle with exact constant-input integration (see the module docs).
#[derive(Clone, Debug)]
pub struct KinematicBicycle {
    limits: Limits,
    wheelbase: f64,
    rear_offset: f64,
    /// Rear-axle position (authoritative; the box centre is derived from it).
    rear: Vector2<f64>,
    state: VehicleState,
}

impl KinematicBicycle {
    /// Ego geometry: wheelbase [`EGO_WHEELBASE`] = 2.588 m, rear axle 1.294 m behind the centre.
    pub fn new(limits: Limits) -> Self {
        Self::with_geometry(limits, EGO_WHEELBASE, EGO_REAR_AXLE_OFFSET)
    }

    /// Custom geometry: `wheelbase` (m, > 0) and `rear_offset` (m, distance from the pose
    /// reference point back to the rear axle).
    pub fn with_geometry(limits: Limits, wheelbase: f64, rear_offset: f64) -> Self {
        let mut k = Self {
            limits,
            wheelbase,
            rear_offset,
            rear: Vector2::zeros(),
            state: VehicleState::default(),
        };
        k.reset(VehicleState::default());
        k
    }

    /// The limits this backend applies.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Rear-axle position in the world frame, metres.
    pub fn rear_axle(&self) -> [f64; 2] {
        [self.rear.x, self.rear.y]
    }

    /// Advance the state (no agents, no allocation). Same as [`Dynamics::step`] minus the
    /// outcome wrapper.
    #[inline]
    pub fn advance(&mut self, cmd: Actuation, dt: f64) -> VehicleState {
        if !(dt.is_finite() && dt > 0.0) {
            return self.state;
        }
        let u = self.limits.apply(self.state.actuation(), cmd, dt);
        let v0 = self.state.speed;
        let a = u.accel;
        // Distance travelled and final speed; braking stops at v = 0 inside the step.
        let (s, v1) = if a < 0.0 && v0 + a * dt < 0.0 {
            (v0 * v0 / (-2.0 * a), 0.0)
        } else {
            (v0 * dt + 0.5 * a * dt * dt, v0 + a * dt)
        };
        let kappa = u.steer.tan() / self.wheelbase;
        let yaw0 = self.state.pose.yaw;
        let dpsi = kappa * s;
        let chord = s * sinc(0.5 * dpsi);
        let (sm, cm) = (yaw0 + 0.5 * dpsi).sin_cos();
        self.rear += Vector2::new(cm, sm) * chord;
        let yaw1 = wrap_angle(yaw0 + dpsi);
        let (s1, c1) = crate::util::geometry::sin_cos(yaw1);
        self.state = VehicleState {
            pose: Pose2 {
                x: self.rear.x + self.rear_offset * c1,
                y: self.rear.y + self.rear_offset * s1,
                yaw: yaw1,
            },
            speed: v1,
            accel: u.accel,
            steer: u.steer,
            yaw_rate: v1 * kappa,
        };
        self.state
    }
}

impl Dynamics for KinematicBicycle {
    fn name(&self) -> &'static str {
        "kinematic"
    }

    fn reset(&mut self, s: VehicleState) {
        let s = self.limits.sanitize(s);
        let (sn, cs) = s.pose.yaw.sin_cos();
        self.rear = Vector2::new(
            s.pose.x - self.rear_offset * cs,
            s.pose.y - self.rear_offset * sn,
        );
        self.state = s;
    }

    fn state(&self) -> VehicleState {
        self.state
    }

    fn step(&mut self, cmd: Actuation, dt: f64, _agents: &[AgentBox]) -> StepOutcome {
        StepOutcome {
            state: self.advance(cmd, dt),
            contacts: Vec::new(),
        }
    }

    fn detects_collisions(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Limits loose enough not to interfere with the closed-form checks.
    fn no_limits() -> Limits {
        Limits {
            max_accel: 100.0,
            max_steer: 1.5,
            max_jerk: f64::INFINITY,
            max_steer_rate: f64::INFINITY,
        }
    }

    #[test]
    fn kinematic_constant_steer_traces_closed_form_circle() {
        let (v, delta, dt) = (8.0, 0.2_f64, 0.1);
        let mut k = KinematicBicycle::new(no_limits());
        let start = VehicleState {
            pose: Pose2::new(1000.0, -250.0, 0.3),
            speed: v,
            steer: delta,
            ..Default::default()
        };
        k.reset(start);
        let r = EGO_WHEELBASE / delta.tan(); // rear-axle radius
        let [rx, ry] = k.rear_axle();
        // Centre of the turn: left of the rear axle, perpendicular to the heading.
        let (cx, cy) = (rx - r * 0.3_f64.sin(), ry + r * 0.3_f64.cos());
        let rc = (r * r + EGO_REAR_AXLE_OFFSET * EGO_REAR_AXLE_OFFSET).sqrt(); // box-centre radius
        let mut unwrapped = 0.3;
        let mut prev_yaw = 0.3;
        let n = 3000;
        let mut worst = 0.0_f64;
        for _ in 0..n {
            let s = k.advance(
                Actuation {
                    accel: 0.0,
                    steer: delta,
                },
                dt,
            );
            unwrapped += wrap_angle(s.pose.yaw - prev_yaw);
            prev_yaw = s.pose.yaw;
            let [rx, ry] = k.rear_axle();
            worst = worst.max((((rx - cx).powi(2) + (ry - cy).powi(2)).sqrt() - r).abs());
            let dc = ((s.pose.x - cx).powi(2) + (s.pose.y - cy).powi(2)).sqrt() - rc;
            worst = worst.max(dc.abs());
            assert!((s.yaw_rate - v / r).abs() < 1e-12);
        }
        assert!(worst < 1e-6, "off the circle by {worst} m");
        let t = n as f64 * dt;
        let expect = v * t / r;
        assert!(
            (unwrapped - 0.3 - expect).abs() < 1e-9,
            "{unwrapped} vs {expect}"
        );
    }

    #[test]
    fn kinematic_straight_line_with_accel() {
        let (v0, a, dt) = (3.0, 1.5, 0.05);
        let mut k = KinematicBicycle::new(no_limits());
        k.reset(VehicleState {
            pose: Pose2::new(10.0, 20.0, 0.0),
            speed: v0,
            accel: a,
            ..Default::default()
        });
        for i in 1..=200 {
            let s = k.advance(
                Actuation {
                    accel: a,
                    steer: 0.0,
                },
                dt,
            );
            let t = i as f64 * dt;
            let x = 10.0 + v0 * t + 0.5 * a * t * t;
            assert!((s.pose.x - x).abs() < 1e-9, "t={t}: {} vs {x}", s.pose.x);
            assert!((s.pose.y - 20.0).abs() < 1e-12);
            assert!((s.speed - (v0 + a * t)).abs() < 1e-9);
        }
    }

    #[test]
    fn kinematic_limits_and_rate_limits_enforced() {
        let l = Limits::default();
        let mut k = KinematicBicycle::new(l);
        k.reset(VehicleState::new(Pose2::default(), 10.0));
        let dt = 0.1;
        let mut prev = k.state();
        let (up, down) = (
            Actuation {
                accel: 50.0,
                steer: 3.0,
            },
            Actuation {
                accel: -50.0,
                steer: -3.0,
            },
        );
        // 50 saturated steps one way, then a command flipping sign every step.
        for i in 0..100 {
            let cmd = if i < 50 || i % 2 == 0 { up } else { down };
            let s = k.advance(cmd, dt);
            assert!(s.accel.abs() <= l.max_accel + 1e-12);
            assert!(s.steer.abs() <= l.max_steer + 1e-12);
            assert!((s.accel - prev.accel).abs() <= l.max_jerk * dt + 1e-12);
            assert!((s.steer - prev.steer).abs() <= l.max_steer_rate * dt + 1e-12);
            prev = s;
        }
        // After 50 steps of saturated commands both reached the magnitude limits.
        let mut k = KinematicBicycle::new(l);
        k.reset(VehicleState::new(Pose2::default(), 10.0));
        for _ in 0..50 {
            k.advance(
                Actuation {
                    accel: 50.0,
                    steer: 3.0,
                },
                dt,
            );
        }
        assert_eq!((k.state().accel, k.state().steer), (6.0, 0.6));
    }

    #[test]
    fn kinematic_speed_never_negative() {
        let mut k = KinematicBicycle::new(Limits::default());
        k.reset(VehicleState::new(Pose2::new(0.0, 0.0, 1.0), 2.0));
        let mut last = k.state();
        for _ in 0..200 {
            let s = k.advance(
                Actuation {
                    accel: -6.0,
                    steer: 0.3,
                },
                0.1,
            );
            assert!(s.speed >= 0.0);
            // Once stopped, it stays put.
            if last.speed == 0.0 {
                assert_eq!(
                    (s.pose.x, s.pose.y, s.pose.yaw),
                    (last.pose.x, last.pose.y, last.pose.yaw)
                );
            }
            last = s;
        }
        assert_eq!(last.speed, 0.0);
        // Braking to a stop inside one step travels exactly v²/(2|a|).
        let mut k = KinematicBicycle::new(no_limits());
        k.reset(VehicleState {
            speed: 1.0,
            accel: -4.0,
            ..Default::default()
        });
        let s = k.advance(
            Actuation {
                accel: -4.0,
                steer: 0.0,
            },
            1.0,
        );
        assert_eq!(s.speed, 0.0);
        assert!((s.pose.x - 0.125).abs() < 1e-12);
        // Negative initial speed is clamped.
        k.reset(VehicleState::new(Pose2::default(), -3.0));
        assert_eq!(k.state().speed, 0.0);
    }

    #[test]
    fn kinematic_reset_roundtrip_and_bad_dt() {
        let mut k = KinematicBicycle::new(Limits::default());
        let s0 = VehicleState::new(Pose2::new(5.0, 6.0, -2.0), 4.0);
        k.reset(s0);
        assert_eq!(k.state(), s0);
        let out = k.step(Actuation::default(), 0.0, &[]);
        assert_eq!(out.state, s0);
        let out = k.step(Actuation::default(), f64::NAN, &[]);
        assert_eq!(out.state, s0);
        assert!(out.contacts.is_empty());
    }
}
