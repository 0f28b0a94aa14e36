//! What a planner sees: the observation built at each decision time, by one function
//! ([`observe`]) for every path that needs one — training windows ([`windows`]), the
//! log-replay worlds and highway-env in `sim`, and the benchmark.
//!
//! An observation at time t holds n = 4 past positions at 0.5 s spacing (t − 2.0 … t − 0.5 s)
//! read from a pose history ([`history`]), the current speed, longitudinal acceleration and
//! yaw rate ([`EgoStatus`], estimated causally from the same history by [`kinematics`]), and a
//! driving command. Nothing after t is read, except the command: it comes from the
//! reference's own future, as the nuScenes planning protocol defines it. Positions are expressed in the current ego
//! frame (x forward, y to the left), or with [`Frame::Translate`] only translated (the
//! paper's Eq. 3).
//!
//! The driving command follows ST-P3 / AD-MLP / VAD: the lateral offset y of the 3 s future
//! point of the reference (the log) in the current ego frame (y to the left) gives LEFT for
//! y ≥ +2 m, RIGHT for y ≤ −2 m, FORWARD otherwise. It is always computed in the rotated ego
//! frame, whatever frame the positions use.

pub mod history;
pub mod kinematics;
pub mod normalize;
pub mod scene;
pub mod windows;

use serde::{Deserialize, Serialize};

use crate::data::types::{DrivingLog, Pose2};
use crate::util::geometry::{to_local, translate_only};

pub use history::{CausalRules, PoseHistory, SampledHistory, causal_pose, history_at};
pub use normalize::{MIN_STD, Normalizer};
pub use scene::{AgentState, InputGroup, InputSet, LogScene, NoScene, Road, SceneObs, SceneSource};
pub use windows::{
    Actor, MOVING_MIN_DISPLACEMENT, Window, WindowOptions, build_windows, current_times,
    ego_window, log_command,
};

/// Past poses in the input.
pub const N_HIST: usize = 4;
/// Future waypoints predicted.
pub const N_FUT: usize = 6;
/// Spacing of past and future poses, seconds.
pub const DT_WP: f64 = 0.5;
/// Spacing of past and future poses, microseconds.
pub const DT_WP_US: i64 = 500_000;
/// Lateral offset at 3 s that turns FORWARD into LEFT / RIGHT, metres.
pub const COMMAND_THRESHOLD: f64 = 2.0;
/// Features of the ego group: 4 past (x, y), speed, accel, yaw rate, current heading in the frame
/// (cos, sin), one-hot command (3).
pub const N_FEATURES: usize = 2 * N_HIST + 3 + 2 + 3;
/// The ego group's history and status features (past positions, speed, acceleration, yaw
/// rate): what state dropout removes. Heading and command stay.
pub const EGO_STATE_FEATURES: std::ops::Range<usize> = 0..2 * N_HIST + 3;
/// Output count: 6 (x, y).
pub const N_OUT: usize = 2 * N_FUT;

/// Coordinate frame of past and future positions.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, Hash, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Frame {
    /// Translate by the current pose, then rotate by the current yaw (x forward, y left).
    #[default]
    Ego,
    /// Translate only (the paper's Eq. 3): axes stay aligned with the map.
    Translate,
}

impl Frame {
    /// This frame around `origin`, with the rotation computed once for many points (the
    /// same numbers as the per-call methods).
    pub fn placed(self, origin: &Pose2) -> PlacedFrame {
        PlacedFrame {
            frame: self,
            origin: *origin,
            sin_cos: match self {
                Frame::Ego => origin.yaw.sin_cos(),
                Frame::Translate => (0.0, 1.0),
            },
        }
    }
    /// A world point expressed in this frame around `origin`.
    pub fn to_frame(&self, origin: &Pose2, p: [f64; 2]) -> [f64; 2] {
        self.placed(origin).to_frame(p)
    }
    /// A world heading expressed in this frame around `origin` (no rotation needed).
    pub fn heading_in(&self, origin: &Pose2, yaw: f64) -> f64 {
        match self {
            Frame::Ego => crate::util::geometry::wrap_angle(yaw - origin.yaw),
            Frame::Translate => yaw,
        }
    }
    /// A world vector (a velocity) expressed in this frame around `origin`.
    pub fn vector_in(&self, origin: &Pose2, v: [f64; 2]) -> [f64; 2] {
        self.placed(origin).vector_in(v)
    }
    /// A point in this frame around `origin` back to the world.
    pub fn to_world(&self, origin: &Pose2, p: [f64; 2]) -> [f64; 2] {
        self.placed(origin).to_world(p)
    }
}

/// A [`Frame`] around one origin ([`Frame::placed`]).
#[derive(Clone, Copy, Debug)]
pub struct PlacedFrame {
    frame: Frame,
    origin: Pose2,
    /// `origin.yaw.sin_cos()` (ego frame).
    sin_cos: (f64, f64),
}

impl PlacedFrame {
    /// A world point in the frame ([`to_local`] for the ego frame, term for term).
    #[inline]
    pub fn to_frame(&self, p: [f64; 2]) -> [f64; 2] {
        match self.frame {
            Frame::Ego => {
                let (s, c) = self.sin_cos;
                let dx = p[0] - self.origin.x;
                let dy = p[1] - self.origin.y;
                [c * dx + s * dy, -s * dx + c * dy]
            }
            Frame::Translate => translate_only(&self.origin, p),
        }
    }
    /// A point in the frame back to the world ([`crate::util::geometry::to_world`] for the
    /// ego frame, term for term).
    #[inline]
    pub fn to_world(&self, p: [f64; 2]) -> [f64; 2] {
        match self.frame {
            Frame::Ego => {
                let (s, c) = self.sin_cos;
                let o = &self.origin;
                [o.x + c * p[0] - s * p[1], o.y + s * p[0] + c * p[1]]
            }
            Frame::Translate => [p[0] + self.origin.x, p[1] + self.origin.y],
        }
    }
    /// A world heading in the frame.
    #[inline]
    pub fn heading_in(&self, yaw: f64) -> f64 {
        self.frame.heading_in(&self.origin, yaw)
    }
    /// A world vector (a velocity) in the frame.
    #[inline]
    pub fn vector_in(&self, v: [f64; 2]) -> [f64; 2] {
        match self.frame {
            Frame::Ego => {
                let (s, c) = self.sin_cos;
                [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
            }
            Frame::Translate => v,
        }
    }
}

/// The high-level driving command.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Hash)]
#[serde(rename_all = "UPPERCASE")]
pub enum Command {
    Left,
    Forward,
    Right,
}

impl Command {
    /// From the lateral offset (ego frame, y to the left) of the 3 s future point.
    pub fn from_lateral(y: f64) -> Self {
        if y >= COMMAND_THRESHOLD {
            Command::Left
        } else if y <= -COMMAND_THRESHOLD {
            Command::Right
        } else {
            Command::Forward
        }
    }
    pub fn index(&self) -> usize {
        match self {
            Command::Left => 0,
            Command::Forward => 1,
            Command::Right => 2,
        }
    }
    pub fn mirrored(&self) -> Self {
        match self {
            Command::Left => Command::Right,
            Command::Forward => Command::Forward,
            Command::Right => Command::Left,
        }
    }
}

/// What the planner sees at one decision time, already in the chosen frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannerInput {
    /// Past positions at t0 − 2.0, −1.5, −1.0, −0.5 s.
    pub past: [[f64; 2]; N_HIST],
    pub speed: f64,
    pub accel: f64,
    pub yaw_rate: f64,
    /// Current heading in the frame: 0 in the ego frame, the map yaw in the translate frame.
    pub heading: f64,
    pub command: Command,
}

impl PlannerInput {
    /// Raw (un-normalised) feature vector.
    pub fn features(&self) -> [f64; N_FEATURES] {
        let mut f = [0.0; N_FEATURES];
        for (k, p) in self.past.iter().enumerate() {
            f[2 * k] = p[0];
            f[2 * k + 1] = p[1];
        }
        f[2 * N_HIST] = self.speed;
        f[2 * N_HIST + 1] = self.accel;
        f[2 * N_HIST + 2] = self.yaw_rate;
        f[2 * N_HIST + 3] = self.heading.cos();
        f[2 * N_HIST + 4] = self.heading.sin();
        f[2 * N_HIST + 5 + self.command.index()] = 1.0;
        f
    }

    /// Build from world-frame past positions and the current pose.
    pub fn from_world(
        frame: Frame,
        origin: &Pose2,
        past_world: &[[f64; 2]; N_HIST],
        speed: f64,
        accel: f64,
        yaw_rate: f64,
        command: Command,
    ) -> Self {
        let placed = frame.placed(origin);
        let past = past_world.map(|p| placed.to_frame(p));
        let heading = match frame {
            Frame::Ego => 0.0,
            Frame::Translate => origin.yaw,
        };
        PlannerInput {
            past,
            speed,
            accel,
            yaw_rate,
            heading,
            command,
        }
    }
}

/// Speed, longitudinal acceleration and yaw rate as the planner is given them.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct EgoStatus {
    /// m/s.
    pub speed: f64,
    /// m/s².
    pub accel: f64,
    /// rad/s.
    pub yaw_rate: f64,
}

/// What a planner observes: its frame and its input groups.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct ObsSpec {
    pub frame: Frame,
    pub inputs: InputSet,
}

/// The planner's view at one decision time: the ego group ([`PlannerInput`]) and the
/// scene-aware groups ([`SceneObs`]), already in `frame`, and where that frame sits in the
/// world.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Decision time, µs.
    pub t_us: i64,
    /// World pose of the frame origin (the ego at `t_us`).
    pub origin: Pose2,
    pub frame: Frame,
    /// The groups built (the ego group's values are always computed; they enter the features
    /// only when `inputs` has `ego`).
    pub inputs: InputSet,
    pub input: PlannerInput,
    #[serde(default)]
    pub scene: SceneObs,
}

impl Observation {
    /// A point in the observation's frame back to the world.
    pub fn to_world(&self, p: [f64; 2]) -> [f64; 2] {
        self.frame.to_world(&self.origin, p)
    }

    /// The raw (un-normalised) feature vector of `inputs`, in [`InputSet`] order (its layout
    /// is [`InputSet::feature_names`]). A group `inputs` has but the observation was not
    /// built with reads as NaN, so a planner's plan turns non-finite and the rollout reports
    /// it rather than planning on zeros.
    pub fn features(&self, inputs: InputSet) -> Vec<f64> {
        let mut out = Vec::with_capacity(inputs.n_features());
        self.push_features(inputs, &mut out);
        out
    }

    /// [`Observation::features`], appended to `out`.
    pub fn push_features(&self, inputs: InputSet, out: &mut Vec<f64>) {
        let start = out.len();
        if inputs.has(InputGroup::Ego) {
            out.extend(self.input.features());
        }
        if self.scene.push_features(inputs, out).is_none() {
            out.truncate(start);
            out.resize(start + inputs.n_features(), f64::NAN);
        }
    }

    /// Mirrored about the frame's longitudinal axis: y → −y, heading and yaw rate negate,
    /// LEFT ↔ RIGHT, and the scene groups mirror ([`SceneObs::mirrored`]). The result is not
    /// in the world any more.
    pub fn mirrored(&self) -> Observation {
        let flip = |p: [f64; 2]| [p[0], -p[1]];
        let mut o = *self;
        o.input.past = self.input.past.map(flip);
        o.input.yaw_rate = -self.input.yaw_rate;
        o.input.heading = -self.input.heading;
        o.input.command = self.input.command.mirrored();
        o.scene = self.scene.mirrored();
        o
    }
}

/// Build the planner's observation at `t_us`: the 4 past positions read from `history`
/// (world frame) at t − 2.0 … t − 0.5 s, expressed in `spec.frame` around `origin`, the
/// causal speed, acceleration and yaw rate of the same history ([`kinematics::estimate`]),
/// `command`, and the scene-aware groups of `spec.inputs` from `scene`
/// ([`SceneObs::build`]). `None` when the history does not cover those times or `scene`
/// cannot provide a chosen group ([`SceneSource::check`] says which).
///
/// This is the only place that turns a history and a scene into planner features: training
/// windows, the closed loop, the open-loop counterpart, highway-env, the experts' labels and
/// the benchmark all call it.
pub fn observe(
    spec: ObsSpec,
    t_us: i64,
    origin: Pose2,
    history: &dyn PoseHistory,
    command: Command,
    scene: &dyn SceneSource,
) -> Option<Observation> {
    let frame = spec.frame;
    let status = kinematics::estimate(history, t_us)?;
    let mut past = [[0.0; 2]; N_HIST];
    for (k, p) in past.iter_mut().enumerate() {
        *p = history.position_known_at(t_us - (N_HIST - k) as i64 * DT_WP_US, t_us)?;
    }
    let scene = SceneObs::build(spec.inputs, frame, t_us, &origin, scene)?;
    Some(Observation {
        t_us,
        origin,
        frame,
        inputs: spec.inputs,
        scene,
        input: PlannerInput::from_world(
            frame,
            &origin,
            &past,
            status.speed,
            status.accel,
            status.yaw_rate,
            command,
        ),
    })
}

/// The driving command at `t` from a reference path: the lateral offset of the reference
/// pose 3 s later in the frame of the reference pose at `t` (see the module docs).
pub fn command_towards(origin: &Pose2, future: &Pose2) -> Command {
    Command::from_lateral(to_local(origin, future.xy())[1])
}

/// Driving command at `t` from the log, with both poses clamped to the log's span (so it is
/// defined up to the log's end).
pub fn log_command_clamped(log: &DrivingLog, t: i64) -> Command {
    command_towards(
        &log.pose_clamped(t),
        &log.pose_clamped(t + N_FUT as i64 * DT_WP_US),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_thresholds_follow_the_y_left_convention() {
        assert_eq!(Command::from_lateral(2.0), Command::Left);
        assert_eq!(Command::from_lateral(1.99), Command::Forward);
        assert_eq!(Command::from_lateral(-2.0), Command::Right);
        assert_eq!(Command::Left.mirrored(), Command::Right);
    }
}
