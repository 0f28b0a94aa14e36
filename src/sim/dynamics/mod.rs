//! Ego vehicle dynamics: the part of the simulator that turns an [`Actuation`]
//! (longitudinal acceleration and front-wheel steering angle) into the next
//! [`VehicleState`].
//!
//! Two interchangeable backends implement [`Dynamics`]:
//!
//! * [`kinematic::KinematicBicycle`] (`"kinematic"`): a kinematic bicycle integrated in
//!   closed form (exact for inputs held constant over a step). No collision detection.
//! * [`rapier::RapierDynamics`] (`"rapier2d"`): the ego is a dynamic rigid body in a
//!   top-down rapier2d world, driven by the forces of a dynamic bicycle model with linear
//!   tyres; agents are kinematic boxes, and the backend reports ego–agent overlaps.
//!
//! # Conventions (shared by both backends)
//!
//! * World frame: metres, x/y of the city map, yaw in radians counter-clockwise from +x,
//!   always wrapped to (−π, π] with [`wrap_angle`].
//! * [`VehicleState::pose`] is the pose of the **centre of the ego box**
//!   ([`EGO_LENGTH`] × [`EGO_WIDTH`]), which is also the centre of mass of the rapier body.
//!   (nuScenes logs the rear axle; this crate treats the logged pose as the box centre.)
//! * The axles are placed symmetrically about the box centre:
//!   the rear axle is [`EGO_REAR_AXLE_OFFSET`] = wheelbase / 2 = 1.294 m behind the centre,
//!   the front axle [`EGO_FRONT_AXLE_OFFSET`] = 1.294 m ahead of it
//!   (wheelbase [`EGO_WHEELBASE`] = 2.588 m).
//! * [`VehicleState::speed`] is the **longitudinal** speed (m/s, along the body heading).
//!   For a rigid body this component is the same at every point of the centre line, so it
//!   is both the rear-axle speed of the kinematic bicycle and the body-frame forward
//!   velocity of the rapier body. It is never negative (no reversing).
//! * Actuation is held constant over a step (zero-order hold) after the [`Limits`] are
//!   applied (see [`Limits::apply`]).
//!
//! [`wrap_angle`]: crate::data::types::wrap_angle
//! [`EGO_LENGTH`]: crate::data::types::EGO_LENGTH
//! [`EGO_WIDTH`]: crate::data::types::EGO_WIDTH
//! [`EGO_WHEELBASE`]: crate::data::types::EGO_WHEELBASE

pub mod kinematic;
pub mod rapier;

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::data::types::{EGO_WHEELBASE, Pose2};

pub use kinematic::KinematicBicycle;
pub use rapier::{RapierDynamics, RapierParams};

/// Distance from the box centre (the pose reference point) back to the rear axle, metres
/// (wheelbase / 2 = 1.294 m: axles symmetric about the centre).
pub const EGO_REAR_AXLE_OFFSET: f64 = EGO_WHEELBASE / 2.0;
/// Distance from the box centre forward to the front axle, metres (wheelbase / 2 = 1.294 m).
pub const EGO_FRONT_AXLE_OFFSET: f64 = EGO_WHEELBASE - EGO_REAR_AXLE_OFFSET;

/// Vehicle state the simulator advances.
///
/// See the [module docs](self) for the conventions: `pose` is the box centre,
/// `speed` the longitudinal speed.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct VehicleState {
    /// Pose of the box centre in the world frame (m, m, rad).
    pub pose: Pose2,
    /// Longitudinal speed, m/s, ≥ 0.
    pub speed: f64,
    /// Longitudinal acceleration currently applied by the actuator, m/s² (the value after
    /// [`Limits`]; the jerk limit is measured from it). While the car stands still with a
    /// braking command this stays negative although the car does not move.
    pub accel: f64,
    /// Front-wheel steering angle currently applied, rad (positive = left), after [`Limits`].
    pub steer: f64,
    /// Yaw rate, rad/s (counter-clockwise positive), at the end of the last step.
    pub yaw_rate: f64,
}

impl VehicleState {
    /// A state at `pose` moving straight at `speed` m/s with zero accel, steer and yaw rate.
    pub fn new(pose: Pose2, speed: f64) -> Self {
        Self {
            pose,
            speed,
            ..Self::default()
        }
    }

    /// World position of the rear-axle centre, metres
    /// ([`EGO_REAR_AXLE_OFFSET`] behind the box centre along the heading).
    pub fn rear_axle(&self) -> [f64; 2] {
        let (s, c) = self.pose.yaw.sin_cos();
        [
            self.pose.x - EGO_REAR_AXLE_OFFSET * c,
            self.pose.y - EGO_REAR_AXLE_OFFSET * s,
        ]
    }

    /// True when every field is finite.
    pub fn is_finite(&self) -> bool {
        self.pose.x.is_finite()
            && self.pose.y.is_finite()
            && self.pose.yaw.is_finite()
            && self.speed.is_finite()
            && self.accel.is_finite()
            && self.steer.is_finite()
            && self.yaw_rate.is_finite()
    }

    /// The actuation currently applied (`accel`, `steer`).
    pub fn actuation(&self) -> Actuation {
        Actuation {
            accel: self.accel,
            steer: self.steer,
        }
    }
}

/// A commanded (or applied) actuation.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct Actuation {
    /// Longitudinal acceleration, m/s² (negative = braking).
    pub accel: f64,
    /// Front-wheel steering angle, rad (positive = left).
    pub steer: f64,
}

/// An agent box the physics world should contain this step.
///
/// `pose` is the box centre at the **end** of the step (time t + dt); the rapier backend
/// moves the box linearly (yaw along the shortest arc) from its previous pose over the
/// step's substeps. An id seen for the first time appears directly at `pose`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AgentBox {
    /// Caller's agent id (reported back in [`StepOutcome::contacts`]).
    pub id: usize,
    /// Box centre and heading in the world frame (m, m, rad).
    pub pose: Pose2,
    /// Box length along its heading, metres.
    pub length: f64,
    /// Box width, metres.
    pub width: f64,
}

/// Result of one [`Dynamics::step`].
#[derive(Clone, Debug, PartialEq)]
pub struct StepOutcome {
    /// State at the end of the step.
    pub state: VehicleState,
    /// Ids of agents the ego touches this step (from physics contacts; empty for kinematic).
    /// Sorted ascending, without duplicates.
    pub contacts: Vec<usize>,
}

/// An ego dynamics backend.
///
/// Call [`reset`](Dynamics::reset) before the first step; `step` then advances the state by
/// `dt` seconds with `cmd` held constant (after [`Limits`]).
pub trait Dynamics: Send {
    /// Backend name as accepted by [`DynamicsKind::from_str`] (`"kinematic"`, `"rapier2d"`).
    fn name(&self) -> &'static str;
    /// Start from state `s` (drops all agents). Non-finite fields become 0, a negative speed
    /// becomes 0, and `accel`/`steer` are clamped to the magnitude limits.
    fn reset(&mut self, s: VehicleState);
    /// The current state.
    fn state(&self) -> VehicleState;
    /// Advance by `dt` seconds (must be finite and > 0; otherwise nothing moves and the
    /// current state is returned with no contacts). `agents` are the boxes present this step
    /// (ignored by the kinematic backend).
    fn step(&mut self, cmd: Actuation, dt: f64, agents: &[AgentBox]) -> StepOutcome;
    /// True when the backend itself detects collisions (fills [`StepOutcome::contacts`]).
    fn detects_collisions(&self) -> bool;
}

/// Actuator limits applied by both backends before integrating.
///
/// Defaults (documented values):
/// * `max_accel` = 6.0 m/s² (|accel| ≤ 6 m/s², braking and throttle alike),
/// * `max_steer` = 0.6 rad (|front-wheel angle| ≤ 0.6 rad ≈ 34°),
/// * `max_jerk` = 10.0 m/s³ (accel may change by at most 10 m/s³ · dt per step),
/// * `max_steer_rate` = 0.8 rad/s (steer may change by at most 0.8 rad/s · dt per step).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// Largest |accel|, m/s².
    pub max_accel: f64,
    /// Largest |steer|, rad.
    pub max_steer: f64,
    /// Largest |d accel / dt|, m/s³.
    pub max_jerk: f64,
    /// Largest |d steer / dt|, rad/s.
    pub max_steer_rate: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_accel: 6.0,
            max_steer: 0.6,
            max_jerk: 10.0,
            max_steer_rate: 0.8,
        }
    }
}

/// `x` limited to `[lo, hi]` without panicking on NaN bounds (unlike `f64::clamp`).
#[inline]
pub(crate) fn clamp_f(x: f64, lo: f64, hi: f64) -> f64 {
    x.max(lo).min(hi)
}

impl Limits {
    /// The actuation actually applied over a step of `dt` seconds, given the command `cmd`
    /// and the previously applied actuation `prev`:
    ///
    /// 1. a non-finite command component is replaced by 0;
    /// 2. the command is clamped to ±`max_accel`, ±`max_steer`;
    /// 3. the change from `prev` is limited to ±`max_jerk`·dt and ±`max_steer_rate`·dt;
    /// 4. the result is clamped to the magnitude limits again (in case `prev` was outside).
    #[inline]
    pub fn apply(&self, prev: Actuation, cmd: Actuation, dt: f64) -> Actuation {
        let finite_or_zero = |v: f64| if v.is_finite() { v } else { 0.0 };
        let dt = if dt.is_finite() && dt > 0.0 { dt } else { 0.0 };
        let (ma, ms) = (self.max_accel.abs(), self.max_steer.abs());
        let a_cmd = clamp_f(finite_or_zero(cmd.accel), -ma, ma);
        let s_cmd = clamp_f(finite_or_zero(cmd.steer), -ms, ms);
        let a_prev = finite_or_zero(prev.accel);
        let s_prev = finite_or_zero(prev.steer);
        let da = self.max_jerk.abs() * dt;
        let ds = self.max_steer_rate.abs() * dt;
        let accel = clamp_f(a_prev + clamp_f(a_cmd - a_prev, -da, da), -ma, ma);
        let steer = clamp_f(s_prev + clamp_f(s_cmd - s_prev, -ds, ds), -ms, ms);
        Actuation { accel, steer }
    }

    /// `s` made valid as an initial state: non-finite fields → 0, speed ≥ 0,
    /// accel/steer within the magnitude limits, yaw wrapped.
    pub fn sanitize(&self, s: VehicleState) -> VehicleState {
        let f = |v: f64| if v.is_finite() { v } else { 0.0 };
        let (ma, ms) = (self.max_accel.abs(), self.max_steer.abs());
        VehicleState {
            pose: Pose2 {
                x: f(s.pose.x),
                y: f(s.pose.y),
                yaw: crate::data::types::wrap_angle(f(s.pose.yaw)),
            },
            speed: f(s.speed).max(0.0),
            accel: clamp_f(f(s.accel), -ma, ma),
            steer: clamp_f(f(s.steer), -ms, ms),
            yaw_rate: f(s.yaw_rate),
        }
    }
}

/// Which [`Dynamics`] backend to use. Parses from / prints as `"kinematic"`, `"rapier2d"`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum DynamicsKind {
    /// [`KinematicBicycle`]: `"kinematic"`.
    #[default]
    #[serde(rename = "kinematic")]
    Kinematic,
    /// [`RapierDynamics`]: `"rapier2d"`.
    #[serde(rename = "rapier2d")]
    Rapier2d,
}

impl DynamicsKind {
    /// Every kind, in documentation order.
    pub const ALL: [DynamicsKind; 2] = [DynamicsKind::Kinematic, DynamicsKind::Rapier2d];

    /// The name used on the command line and in configs.
    pub fn as_str(&self) -> &'static str {
        match self {
            DynamicsKind::Kinematic => "kinematic",
            DynamicsKind::Rapier2d => "rapier2d",
        }
    }
}

impl fmt::Display for DynamicsKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for DynamicsKind {
    type Err = anyhow::Error;

    /// Exact (case-sensitive) match of `"kinematic"` or `"rapier2d"`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        DynamicsKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "unknown dynamics backend {s:?}; choices: {}",
                    DynamicsKind::ALL.map(|k| k.as_str()).join(", ")
                )
            })
    }
}

/// A new backend of the given kind with the given limits (default physical parameters).
/// Its state is [`VehicleState::default`] until [`Dynamics::reset`] is called.
pub fn make_dynamics(kind: DynamicsKind, limits: Limits) -> Box<dyn Dynamics> {
    match kind {
        DynamicsKind::Kinematic => Box::new(KinematicBicycle::new(limits)),
        DynamicsKind::Rapier2d => Box::new(RapierDynamics::new(limits)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dynamics_kind_parse_and_display() {
        for k in DynamicsKind::ALL {
            assert_eq!(k.to_string().parse::<DynamicsKind>().unwrap(), k);
            assert_eq!(make_dynamics(k, Limits::default()).name(), k.as_str());
        }
        let err = "bullet".parse::<DynamicsKind>().unwrap_err().to_string();
        assert!(err.contains("\"bullet\""), "{err}");
        assert!(
            err.contains("kinematic") && err.contains("rapier2d"),
            "{err}"
        );
        assert_eq!(
            serde_json::to_string(&DynamicsKind::Rapier2d).unwrap(),
            "\"rapier2d\""
        );
        assert!(make_dynamics(DynamicsKind::Rapier2d, Limits::default()).detects_collisions());
        assert!(!make_dynamics(DynamicsKind::Kinematic, Limits::default()).detects_collisions());
    }

    #[test]
    fn dynamics_limits_clamp_then_rate_limit() {
        let l = Limits::default();
        let prev = Actuation::default();
        // Magnitude clamp, then rate limit over 0.1 s: 1.0 m/s² and 0.08 rad at most.
        let a = l.apply(
            prev,
            Actuation {
                accel: 100.0,
                steer: -5.0,
            },
            0.1,
        );
        assert!(
            (a.accel - 1.0).abs() < 1e-12 && (a.steer + 0.08).abs() < 1e-12,
            "{a:?}"
        );
        // Long dt: the magnitude limit binds.
        let a = l.apply(
            prev,
            Actuation {
                accel: 100.0,
                steer: -5.0,
            },
            10.0,
        );
        assert_eq!((a.accel, a.steer), (6.0, -0.6));
        // Non-finite commands are treated as 0.
        let a = l.apply(
            Actuation {
                accel: 0.05,
                steer: 0.01,
            },
            Actuation {
                accel: f64::NAN,
                steer: f64::INFINITY,
            },
            0.1,
        );
        assert_eq!((a.accel, a.steer), (0.0, 0.0));
    }
}
