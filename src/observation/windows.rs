//! Training and evaluation windows: the nuScenes planning protocol. A window is anchored at
//! a current time t0 (a keyframe, or every `stride` seconds on the ego poses); its
//! observation is built by [`super::observe`] from the log, its labels are the m = 6 future
//! positions at 0.5 s spacing (t0 + 0.5 … t0 + 3.0 s) in the observation's frame.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

use super::scene::{LogScene, NoScene, SceneSource};
use super::{
    Command, DT_WP, DT_WP_US, N_FUT, N_HIST, ObsSpec, Observation, PlannerInput, PoseHistory,
    command_towards, observe,
};
use crate::data::types::{AgentClass, DrivingLog, US_PER_S};

/// Whose trajectory a window follows.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, Hash)]
#[serde(rename_all = "lowercase")]
pub enum Actor {
    Ego,
    /// An annotated vehicle (instance id), used by `--agents vehicles`.
    Agent(String),
}

/// One sample of the planning protocol: the observation at t0 and the labels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Window {
    pub scene: String,
    pub actor: Actor,
    /// What the planner sees at t0 (its origin is the actor's world pose at t0).
    pub obs: Observation,
    /// Future positions at t0 + 0.5 … 3.0 s, in the observation's frame.
    pub future: [[f64; 2]; N_FUT],
    /// Mirrored copy made by augmentation (its positions are not in the world any more).
    pub mirrored: bool,
}

impl Window {
    /// Decision time, µs.
    pub fn t0_us(&self) -> i64 {
        self.obs.t_us
    }
    /// The features the planner sees.
    pub fn input(&self) -> &PlannerInput {
        &self.obs.input
    }
    /// The same window mirrored about the longitudinal axis: y → −y, yaw rate → −yaw rate,
    /// LEFT ↔ RIGHT, the scene groups mirrored ([`Observation::mirrored`]).
    pub fn mirror(&self) -> Window {
        let flip = |p: [f64; 2]| [p[0], -p[1]];
        let mut w = self.clone();
        w.obs = self.obs.mirrored();
        w.future = self.future.map(flip);
        w.mirrored = true;
        w
    }
    /// Future positions mapped to the world frame (only meaningful when not mirrored).
    pub fn to_world(&self, p: [f64; 2]) -> [f64; 2] {
        self.obs.to_world(p)
    }
}

/// How current times are chosen.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct WindowOptions {
    /// Frame and input groups of the observation.
    pub spec: ObsSpec,
    /// Spacing of current times, seconds. `None`: the keyframes (2 Hz samples).
    pub stride_s: Option<f64>,
    /// Add moving annotated vehicles as extra trajectories.
    pub agent_vehicles: bool,
}

impl Default for WindowOptions {
    fn default() -> Self {
        WindowOptions {
            spec: ObsSpec::default(),
            stride_s: None,
            agent_vehicles: false,
        }
    }
}

/// Minimum displacement over the window for an annotated vehicle to count as moving, metres.
pub const MOVING_MIN_DISPLACEMENT: f64 = 2.0;

/// Driving command at `t0` from the log's own future (as in training); `None` when the log
/// ends before t0 + 3 s.
pub fn log_command(log: &DrivingLog, t0_us: i64) -> Option<Command> {
    let origin = log.ego_pose_at(t0_us)?;
    let fut = log.ego_pose_at(t0_us + N_FUT as i64 * DT_WP_US)?;
    Some(command_towards(&origin, &fut))
}

/// The log's own observation at `t0` (open loop): its history, its state, its command and
/// `scene` (the log's [`LogScene`]). `None` when the log does not cover t0 − 2 s … t0 + 3 s.
pub fn log_observation(
    log: &DrivingLog,
    t0_us: i64,
    spec: ObsSpec,
    scene: &dyn SceneSource,
) -> Option<Observation> {
    let origin = log.pose_known_at(t0_us, t0_us)?;
    observe(spec, t0_us, origin, log, log_command(log, t0_us)?, scene)
}

/// The ego window at `t0`, or `None` when the log does not cover t0 − 2 s … t0 + 3 s.
pub fn ego_window(
    log: &DrivingLog,
    t0_us: i64,
    spec: ObsSpec,
    scene: &dyn SceneSource,
) -> Option<Window> {
    let frame = spec.frame;
    let obs = log_observation(log, t0_us, spec, scene)?;
    let mut future = [[0.0; 2]; N_FUT];
    for (k, p) in future.iter_mut().enumerate() {
        *p = frame.to_frame(
            &obs.origin,
            log.ego_pose_at(t0_us + (k + 1) as i64 * DT_WP_US)?.xy(),
        );
    }
    Some(Window {
        scene: log.name.clone(),
        actor: Actor::Ego,
        obs,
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

/// Windows of one agent track at its annotation times (2 Hz), when it moves (ego inputs
/// only: [`build_windows`] refuses scene-aware inputs with agent windows).
fn agent_windows(log: &DrivingLog, spec: ObsSpec, out: &mut Vec<Window>) {
    let frame = spec.frame;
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
            let command = command_towards(&cur.pose, &at(N_FUT as isize).pose);
            let Some(obs) = observe(spec, cur.t_us, cur.pose, agent, command, &NoScene) else {
                continue;
            };
            let mut future = [[0.0; 2]; N_FUT];
            for (k, p) in future.iter_mut().enumerate() {
                *p = frame.to_frame(&cur.pose, at(k as isize + 1).pose.xy());
            }
            out.push(Window {
                scene: log.name.clone(),
                actor: Actor::Agent(agent.id.clone()),
                obs,
                future,
                mirrored: false,
            });
        }
    }
}

/// Every window of the given logs. Scenes too short for even one window are skipped with a
/// warning on stderr that counts them. Errors when no window at all can be built.
///
/// The scene-aware groups come from each log's [`LogScene`]; a log that cannot provide a
/// chosen group is an error naming it. Agent windows take `ego` inputs only (an annotated
/// vehicle has no route or view of its own here).
pub fn build_windows(logs: &[DrivingLog], opts: &WindowOptions) -> Result<Vec<Window>> {
    if opts.agent_vehicles && !opts.spec.inputs.is_ego_only() {
        bail!(
            "--agents vehicles takes inputs = [\"ego\"] only, not {}: annotated vehicles have no route or scene view of their own",
            opts.spec.inputs
        );
    }
    let mut out = Vec::new();
    let mut skipped = Vec::new();
    for log in logs {
        let before = out.len();
        let scene = LogScene::new(log);
        if let Some(t) = log.ego.first().map(|e| e.t_us) {
            scene.check(opts.spec.inputs, t)?;
        }
        for t0 in current_times(log, opts.stride_s) {
            if let Some(w) = ego_window(log, t0, opts.spec, &scene) {
                out.push(w);
            }
        }
        if out.len() == before {
            skipped.push(log.name.clone());
            continue;
        }
        if opts.agent_vehicles {
            agent_windows(log, opts.spec, &mut out);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::types::Pose2;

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
            source: crate::data::types::LogSource::Nuscenes,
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
                && w[0].input().command == Command::Forward
        );
        let e = build_windows(&[short], &opts).unwrap_err().to_string();
        assert!(e.contains("no window") && e.contains("1 scene"), "{e}");
    }

    #[test]
    fn mirror_flips_lateral_axis_and_commands() {
        let w = Window {
            scene: "s".into(),
            actor: Actor::Ego,
            obs: Observation {
                t_us: 0,
                origin: Pose2::default(),
                frame: super::super::Frame::Ego,
                inputs: Default::default(),
                scene: Default::default(),
                input: PlannerInput {
                    past: [[-4.0, 1.0]; N_HIST],
                    speed: 2.0,
                    accel: 0.1,
                    yaw_rate: 0.3,
                    heading: 0.0,
                    command: Command::Left,
                },
            },
            future: [[1.0, 2.5]; N_FUT],
            mirrored: false,
        };
        let m = w.mirror();
        assert_eq!(m.input().past[0], [-4.0, -1.0]);
        assert_eq!(m.future[5], [1.0, -2.5]);
        assert_eq!(m.input().yaw_rate, -0.3);
        assert_eq!(m.input().command, Command::Right);
        assert_eq!(m.input().speed, 2.0);
    }
}
