//! Training and evaluation windows: the nuScenes planning protocol.
//!
//! A window is anchored at a current time t0 (a keyframe, or every `stride` seconds on the
//! ego poses). It holds n = 4 past positions at 0.5 s spacing (t0 − 2.0 … t0 − 0.5 s), the
//! current speed, longitudinal acceleration and yaw rate, a driving command, and m = 6
//! future positions at 0.5 s spacing (t0 + 0.5 … t0 + 3.0 s). Positions are expressed in the
//! current ego frame (x forward, y to the left), or with `Frame::Translate` only translated
//! (the paper's Eq. 3).
//!
//! The driving command follows ST-P3 / AD-MLP / VAD: the lateral offset y of the 3 s future
//! point in the current ego frame (y to the left) gives LEFT for y ≥ +2 m, RIGHT for
//! y ≤ −2 m, FORWARD otherwise. It is always computed in the rotated ego frame, whatever
//! frame the positions use.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

use crate::data::types::{AgentClass, DrivingLog, Pose2, US_PER_S, wrap_angle};
use crate::util::geometry::{to_local, translate_only};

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
/// Input feature count: 4 past (x, y), speed, accel, yaw rate, current heading in the frame
/// (cos, sin), one-hot command (3).
pub const N_FEATURES: usize = 2 * N_HIST + 3 + 2 + 3;
/// Output count: 6 (x, y).
pub const N_OUT: usize = 2 * N_FUT;

/// Coordinate frame of past and future positions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Hash, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Frame {
    /// Translate by the current pose, then rotate by the current yaw (x forward, y left).
    Ego,
    /// Translate only (the paper's Eq. 3): axes stay aligned with the map.
    Translate,
}

impl Frame {
    /// A world point expressed in this frame around `origin`.
    pub fn to_frame(&self, origin: &Pose2, p: [f64; 2]) -> [f64; 2] {
        match self {
            Frame::Ego => to_local(origin, p),
            Frame::Translate => translate_only(origin, p),
        }
    }
    /// A point in this frame around `origin` back to the world.
    pub fn to_world(&self, origin: &Pose2, p: [f64; 2]) -> [f64; 2] {
        match self {
            Frame::Ego => crate::util::geometry::to_world(origin, p),
            Frame::Translate => [p[0] + origin.x, p[1] + origin.y],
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
        let past = past_world.map(|p| frame.to_frame(origin, p));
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

/// Whose trajectory a window follows.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, Hash)]
#[serde(rename_all = "lowercase")]
pub enum Actor {
    Ego,
    /// An annotated vehicle (instance id), used by `--agents vehicles`.
    Agent(String),
}

/// One sample of the planning protocol.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Window {
    pub scene: String,
    pub t0_us: i64,
    pub actor: Actor,
    /// World pose at t0 (the frame origin).
    pub origin: Pose2,
    pub frame: Frame,
    pub input: PlannerInput,
    /// Future positions at t0 + 0.5 … 3.0 s, in `frame`.
    pub future: [[f64; 2]; N_FUT],
    /// Mirrored copy made by augmentation (its positions are not in the world any more).
    pub mirrored: bool,
}

impl Window {
    /// The same window mirrored about the longitudinal axis: y → −y, yaw rate → −yaw rate,
    /// LEFT ↔ RIGHT.
    pub fn mirror(&self) -> Window {
        let flip = |p: [f64; 2]| [p[0], -p[1]];
        let mut w = self.clone();
        w.input.past = self.input.past.map(flip);
        w.future = self.future.map(flip);
        w.input.yaw_rate = -self.input.yaw_rate;
        w.input.heading = -self.input.heading;
        w.input.command = self.input.command.mirrored();
        w.mirrored = true;
        w
    }
    /// Future positions mapped to the world frame (only meaningful when not mirrored).
    pub fn to_world(&self, p: [f64; 2]) -> [f64; 2] {
        self.frame.to_world(&self.origin, p)
    }
}

/// How current times are chosen.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct WindowOptions {
    pub frame: Frame,
    /// Spacing of current times, seconds. `None`: the keyframes (2 Hz samples).
    pub stride_s: Option<f64>,
    /// Add moving annotated vehicles as extra trajectories.
    pub agent_vehicles: bool,
}

impl Default for WindowOptions {
    fn default() -> Self {
        WindowOptions {
            frame: Frame::Ego,
            stride_s: None,
            agent_vehicles: false,
        }
    }
}

/// Minimum displacement over the window for an annotated vehicle to count as moving, metres.
pub const MOVING_MIN_DISPLACEMENT: f64 = 2.0;

/// Driving command at `t0` from the log's own future (as in training).
pub fn log_command(log: &DrivingLog, t0_us: i64) -> Option<Command> {
    let origin = log.ego_pose_at(t0_us)?;
    let fut = log.ego_pose_at(t0_us + N_FUT as i64 * DT_WP_US)?;
    Some(Command::from_lateral(to_local(&origin, fut.xy())[1]))
}

/// Planner input from the log's own history at `t0` (open loop).
pub fn log_input(log: &DrivingLog, t0_us: i64, frame: Frame) -> Option<PlannerInput> {
    let state = log.ego_state_at(t0_us)?;
    let mut past = [[0.0; 2]; N_HIST];
    for (k, p) in past.iter_mut().enumerate() {
        let t = t0_us - (N_HIST - k) as i64 * DT_WP_US;
        *p = log.ego_pose_at(t)?.xy();
    }
    let command = log_command(log, t0_us)?;
    Some(PlannerInput::from_world(
        frame,
        &state.pose,
        &past,
        state.speed,
        state.accel,
        state.yaw_rate,
        command,
    ))
}

/// The ego window at `t0`, or `None` when the log does not cover t0 − 2 s … t0 + 3 s.
pub fn ego_window(log: &DrivingLog, t0_us: i64, frame: Frame) -> Option<Window> {
    let input = log_input(log, t0_us, frame)?;
    let origin = log.ego_pose_at(t0_us)?;
    let mut future = [[0.0; 2]; N_FUT];
    for (k, p) in future.iter_mut().enumerate() {
        *p = frame.to_frame(
            &origin,
            log.ego_pose_at(t0_us + (k + 1) as i64 * DT_WP_US)?.xy(),
        );
    }
    Some(Window {
        scene: log.name.clone(),
        t0_us,
        actor: Actor::Ego,
        origin,
        frame,
        input,
        future,
        mirrored: false,
    })
}

/// Candidate current times of a log: keyframes, or every `stride_s` over the ego poses.
pub fn current_times(log: &DrivingLog, stride_s: Option<f64>) -> Vec<i64> {
    match stride_s {
        None => log.keyframes.iter().map(|&i| log.ego[i].t_us).collect(),
        Some(s) => {
            let (t_first, t_last) = log.time_span();
            let step = (s * US_PER_S).round() as i64;
            let mut out = Vec::new();
            let mut t = t_first;
            while step > 0 && t <= t_last {
                out.push(t);
                t += step;
            }
            out
        }
    }
}

/// Windows of one agent track at its annotation times (2 Hz), when it moves.
fn agent_windows(log: &DrivingLog, frame: Frame, out: &mut Vec<Window>) {
    for agent in log.agents.iter().filter(|a| a.class == AgentClass::Vehicle) {
        let n = agent.poses.len();
        if n < N_HIST + N_FUT + 1 {
            continue;
        }
        for c in N_HIST..n - N_FUT {
            let at = |k: isize| agent.poses[(c as isize + k) as usize];
            // Require exact 0.5 s spacing (within 10 %) so the window follows the protocol.
            let spaced = (-(N_HIST as isize)..N_FUT as isize)
                .all(|k| ((at(k + 1).t_us - at(k).t_us) - DT_WP_US).abs() <= DT_WP_US / 10);
            if !spaced {
                continue;
            }
            let first = at(-(N_HIST as isize)).pose;
            let last = at(N_FUT as isize).pose;
            if ((last.x - first.x).powi(2) + (last.y - first.y).powi(2)).sqrt()
                < MOVING_MIN_DISPLACEMENT
            {
                continue;
            }
            let cur = at(0);
            let (prev, next) = (at(-1), at(1));
            let dt = (next.t_us - prev.t_us) as f64 / US_PER_S;
            let dist = |a: &Pose2, b: &Pose2| ((b.x - a.x).powi(2) + (b.y - a.y).powi(2)).sqrt();
            let speed = dist(&prev.pose, &next.pose) / dt;
            let v_back = dist(&prev.pose, &cur.pose) / ((cur.t_us - prev.t_us) as f64 / US_PER_S);
            let v_fwd = dist(&cur.pose, &next.pose) / ((next.t_us - cur.t_us) as f64 / US_PER_S);
            let accel = (v_fwd - v_back) / (dt / 2.0);
            let yaw_rate = wrap_angle(next.pose.yaw - prev.pose.yaw) / dt;
            let origin = cur.pose;
            let mut past = [[0.0; 2]; N_HIST];
            for (k, p) in past.iter_mut().enumerate() {
                *p = at(k as isize - N_HIST as isize).pose.xy();
            }
            let fut_world = at(N_FUT as isize).pose.xy();
            let command = Command::from_lateral(to_local(&origin, fut_world)[1]);
            let input =
                PlannerInput::from_world(frame, &origin, &past, speed, accel, yaw_rate, command);
            let mut future = [[0.0; 2]; N_FUT];
            for (k, p) in future.iter_mut().enumerate() {
                *p = frame.to_frame(&origin, at(k as isize + 1).pose.xy());
            }
            out.push(Window {
                scene: log.name.clone(),
                t0_us: cur.t_us,
                actor: Actor::Agent(agent.id.clone()),
                origin,
                frame,
                input,
                future,
                mirrored: false,
            });
        }
    }
}

/// Every window of the given logs. Scenes too short for even one window are skipped with a
/// warning on stderr that counts them. Errors when no window at all can be built.
pub fn build_windows(logs: &[DrivingLog], opts: &WindowOptions) -> Result<Vec<Window>> {
    let mut out = Vec::new();
    let mut skipped = Vec::new();
    for log in logs {
        let before = out.len();
        for t0 in current_times(log, opts.stride_s) {
            if let Some(w) = ego_window(log, t0, opts.frame) {
                out.push(w);
            }
        }
        if out.len() == before {
            skipped.push(log.name.clone());
            continue;
        }
        if opts.agent_vehicles {
            agent_windows(log, opts.frame, &mut out);
        }
    }
    if !skipped.is_empty() {
        eprintln!(
            "warning: skipped {} scene(s) too short for a {:.1} s history + {:.1} s future window: {}",
            skipped.len(),
            N_HIST as f64 * DT_WP,
            N_FUT as f64 * DT_WP,
            skipped.join(", ")
        );
    }
    if out.is_empty() {
        bail!(
            "no window of {:.1} s history + {:.1} s future fits in any of the {} scene(s) given",
            N_HIST as f64 * DT_WP,
            N_FUT as f64 * DT_WP,
            logs.len()
        );
    }
    Ok(out)
}

/// Per-feature normalisation computed on the train split only and stored with the checkpoint.
/// A feature with (near) zero variance keeps scale 1, so it cannot blow up: mini_train has no
/// RIGHT command at all.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

/// Below this standard deviation a feature is only centred, not scaled.
pub const MIN_STD: f64 = 1e-6;

impl Normalizer {
    pub fn fit(inputs: &[[f64; N_FEATURES]]) -> Self {
        let n = inputs.len().max(1) as f64;
        let mut mean = vec![0.0; N_FEATURES];
        for f in inputs {
            for (m, v) in mean.iter_mut().zip(f) {
                *m += v / n;
            }
        }
        let mut std = vec![0.0; N_FEATURES];
        for f in inputs {
            for ((s, v), m) in std.iter_mut().zip(f).zip(&mean) {
                *s += (v - m).powi(2) / n;
            }
        }
        for s in std.iter_mut() {
            *s = s.sqrt();
            if !(*s > MIN_STD) {
                *s = 1.0;
            }
        }
        Normalizer { mean, std }
    }
    pub fn apply(&self, f: &[f64; N_FEATURES]) -> [f32; N_FEATURES] {
        let mut out = [0.0f32; N_FEATURES];
        for i in 0..N_FEATURES {
            out[i] = ((f[i] - self.mean[i]) / self.std[i]) as f32;
        }
        out
    }
    pub fn check(&self) -> Result<()> {
        if self.mean.len() != N_FEATURES || self.std.len() != N_FEATURES {
            bail!(
                "normalisation has {} means and {} stds, expected {N_FEATURES} features",
                self.mean.len(),
                self.std.len()
            );
        }
        if self.mean.iter().chain(&self.std).any(|v| !v.is_finite())
            || self.std.iter().any(|s| *s <= 0.0)
        {
            bail!("normalisation statistics hold a non-finite or non-positive value");
        }
        Ok(())
    }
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

    #[test]
    fn zero_variance_feature_keeps_unit_scale() {
        let mut a = [0.0; N_FEATURES];
        a[0] = 1.0;
        let mut b = a;
        b[0] = 3.0;
        let n = Normalizer::fit(&[a, b]);
        assert_eq!(n.std[2 * N_HIST + 5 + 2], 1.0); // RIGHT never set
        let out = n.apply(&b);
        assert!(out.iter().all(|v| v.is_finite()));
        assert!((out[0] - 1.0).abs() < 1e-6);
    }

    fn straight_log(name: &str, seconds: f64) -> DrivingLog {
        let n = (seconds * 10.0) as usize + 1;
        let samples: Vec<(i64, Pose2)> = (0..n)
            .map(|i| (i as i64 * 100_000, Pose2::new(i as f64 * 0.5, 0.0, 0.0)))
            .collect();
        DrivingLog {
            name: name.into(),
            token: name.into(),
            location: "test".into(),
            ego: crate::data::types::derive_ego_states(&samples),
            keyframes: (0..n).step_by(5).collect(),
            agents: Vec::new(),
            map: None,
            lanes: None,
        }
    }

    #[test]
    fn scenes_too_short_for_the_window_are_skipped_and_none_at_all_is_an_error() {
        let opts = WindowOptions::default();
        let short = straight_log("short", 4.0); // < 2 s history + 3 s future
        let long = straight_log("long", 10.0);
        let w = build_windows(&[short.clone(), long], &opts).unwrap();
        assert!(!w.is_empty() && w.iter().all(|w| w.scene == "long"));
        // t0 from 2.0 s to 7.0 s at 0.5 s: 11 windows; future at 3 s is 15 m ahead (5 m/s).
        assert_eq!(w.len(), 11);
        assert!(
            (w[0].future[N_FUT - 1][0] - 15.0).abs() < 1e-9
                && w[0].input.command == Command::Forward
        );
        let e = build_windows(&[short], &opts).unwrap_err().to_string();
        assert!(e.contains("no window") && e.contains("1 scene"), "{e}");
    }

    #[test]
    fn mirror_flips_lateral_axis_and_commands() {
        let w = Window {
            scene: "s".into(),
            t0_us: 0,
            actor: Actor::Ego,
            origin: Pose2::default(),
            frame: Frame::Ego,
            input: PlannerInput {
                past: [[-4.0, 1.0]; N_HIST],
                speed: 2.0,
                accel: 0.1,
                yaw_rate: 0.3,
                heading: 0.0,
                command: Command::Left,
            },
            future: [[1.0, 2.5]; N_FUT],
            mirrored: false,
        };
        let m = w.mirror();
        assert_eq!(m.input.past[0], [-4.0, -1.0]);
        assert_eq!(m.future[5], [1.0, -2.5]);
        assert_eq!(m.input.yaw_rate, -0.3);
        assert_eq!(m.input.command, Command::Right);
        assert_eq!(m.input.speed, 2.0);
    }
}
