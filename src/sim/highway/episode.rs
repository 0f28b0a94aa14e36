//! One closed-loop highway-env episode: the [`HighwayEnv`] world driven by the rollout, the
//! IDM expert's run of the same seed as the reference, and the open-loop counterpart in the
//! Rust kinematic simulator; resampled to a 10 Hz [`EpisodeTrace`].

use anyhow::{Context, Result, bail};
use pyo3::prelude::*;

use super::bridge::{Bridge, SimFrame, ego_at, frame_at_or_before, ticks};
use super::demos::{agent_tracks, expert_frames, expert_log, highway_lane_map};
use super::{
    HIGHWAY_WHEELBASE, HighwayConfig, KEYFRAME_US, action_to_normalized, episode_name,
    highway_controller, normalized_to_action,
};
use crate::data::types::{AgentTrack, DrivingLog, Pose2, derive_ego_states, wrap_angle};
use crate::map::Route;
use crate::observation::kinematics::{LOOKBACK_US, estimate};
use crate::observation::scene::{AGENT_VELOCITY_SPAN_US, AgentState};
use crate::observation::{
    Command, DT_WP_US, LogScene, N_FUT, N_HIST, Observation, PoseHistory, Road, SceneSource,
    command_towards,
};
use crate::planner::Planner;
use crate::sim::control::{Controller, ControllerParams};
use crate::sim::dynamics::{Actuation, DynamicsKind, Limits, VehicleState};
use crate::sim::log_replay::OpenLoopReplay;
use crate::sim::rollout::{ExpertMix, NoProbe, NoiseConfig, Probe, RolloutOptions, rollout};
use crate::sim::trace::{EpisodeTrace, ReplanRecord, SIM_DT_US, StepRecord, Trace};
use crate::sim::world::World;
use crate::util::python::PythonEnv;

/// One closed-loop highway-env episode.
#[derive(Clone, Debug)]
pub struct HighwayEpisode {
    /// The 10 Hz trace, ready for [`crate::metrics::episode_metrics`].
    pub trace: EpisodeTrace,
    /// Mean |lateral offset| of the closed-loop ego from the closest lane centre, over
    /// every simulation frame (t = 0 included), m.
    pub lane_offset_mean: f64,
    /// Mean |ego heading − lane heading| over the same frames, rad.
    pub lane_heading_err_mean: f64,
    /// The expert's run of the same seed (what `trace.steps[].log` is).
    pub expert_log: DrivingLog,
    /// The other vehicles of the *closed-loop* run at every 10 Hz step (they react to the
    /// ego, so they differ from `expert_log.agents`). Ids match the expert log's.
    pub agents: Vec<AgentTrack>,
    /// Lane centre lines of the road network (for drawing).
    pub lanes: Vec<Vec<[f64; 2]>>,
}

/// Past positions by constant-velocity extrapolation backwards from the initial frame, at
/// times `t < 0` (`dt_us` spacing, covering the planner's 2 s history, the kinematics'
/// look-back, and one sample).
fn synthetic_past(first: &SimFrame, dt_us: i64) -> Vec<(i64, Pose2)> {
    let n = (N_HIST as i64 * DT_WP_US + LOOKBACK_US) / dt_us + 2;
    let (s, c) = first.pose.yaw.sin_cos();
    (1..=n)
        .rev()
        .map(|k| {
            let t = -k * dt_us;
            let d = first.speed * t as f64 * 1e-6;
            (
                t,
                Pose2::new(first.pose.x + d * c, first.pose.y + d * s, first.pose.yaw),
            )
        })
        .collect()
}

/// `log` with the constant-velocity past of its first state prepended (10 Hz, t < 0), so the
/// open-loop counterpart sees the same history as the closed loop before t = 0.
fn with_synthetic_past(log: &DrivingLog, first: &SimFrame) -> DrivingLog {
    let mut samples = synthetic_past(first, SIM_DT_US);
    samples.extend(log.ego.iter().map(|e| (e.t_us, e.pose)));
    let ego = derive_ego_states(&samples);
    let keyframes = (0..ego.len())
        .filter(|&i| ego[i].t_us.rem_euclid(KEYFRAME_US) == 0)
        .collect();
    DrivingLog {
        ego,
        keyframes,
        ..log.clone()
    }
}

/// highway-env as a [`World`]: the ego takes `ContinuousAction`s at every simulation frame
/// (see the module docs of [`super`]); the reference is the IDM expert's run of the same seed.
pub struct HighwayEnv<'b, 'py> {
    bridge: &'b Bridge<'py>,
    cfg: &'b HighwayConfig,
    expert: &'b DrivingLog,
    frames: Vec<SimFrame>,
    /// Actuation applied over the frame that ended at each frame (0 for the first).
    applied: Vec<Actuation>,
    history: Vec<(i64, Pose2)>,
    last_steer: f64,
    /// The 10 Hz tick at or after the first crash: the episode ends there.
    crash_end: Option<i64>,
    /// The expert log's scene: the route (the expert's lane 3 s ahead) and the road.
    scene: LogScene<'b>,
}

impl<'b, 'py> HighwayEnv<'b, 'py> {
    /// Reset the environment with `seed` (which must reproduce the expert's start) and start
    /// the ego with a constant-velocity past.
    pub fn new(
        bridge: &'b Bridge<'py>,
        cfg: &'b HighwayConfig,
        seed: u64,
        expert: &'b DrivingLog,
    ) -> Result<Self> {
        let first = bridge.reset(seed)?;
        let e0 = expert.ego.first().map(|e| e.pose).unwrap_or_default();
        if (first.pose.x - e0.x).abs() > 1e-9
            || (first.pose.y - e0.y).abs() > 1e-9
            || (first.pose.yaw - e0.yaw).abs() > 1e-9
        {
            bail!(
                "{}: highway-env is not deterministic: the closed-loop start {:?} differs from the expert's {:?}",
                expert.name,
                first.pose,
                e0
            );
        }
        let mut history = synthetic_past(&first, cfg.frame_time_us(1));
        history.push((0, first.pose));
        Ok(HighwayEnv {
            bridge,
            cfg,
            expert,
            frames: vec![first],
            applied: vec![Actuation::default()],
            history,
            last_steer: 0.0,
            crash_end: None,
            scene: LogScene::new(expert),
        })
    }

    fn current(&self) -> &SimFrame {
        self.frames.last().expect("at least one frame")
    }
}

impl World for HighwayEnv<'_, '_> {
    fn name(&self) -> &str {
        &self.expert.name
    }
    fn t0(&self) -> i64 {
        0
    }
    fn now(&self) -> i64 {
        self.current().t_us
    }
    fn done(&self) -> bool {
        self.frames.len() > self.cfg.n_frames() || self.crash_end.is_some_and(|e| self.now() >= e)
    }
    fn ego(&self) -> VehicleState {
        let k = estimate(&self.history, self.now()).unwrap_or_default();
        let (accel, yaw_rate) = (k.accel, k.yaw_rate);
        let cur = self.current();
        VehicleState {
            pose: cur.pose,
            speed: cur.speed.max(0.0),
            accel,
            steer: self.last_steer,
            yaw_rate,
        }
    }
    fn history(&self) -> &dyn PoseHistory {
        &self.history
    }
    /// The lateral offset of the expert pose 3 s later (clamped to the expert log's end) in
    /// the ego's current frame.
    fn command(&self) -> Command {
        let fut = self
            .expert
            .pose_clamped(self.now() + N_FUT as i64 * DT_WP_US);
        command_towards(&self.current().pose, &fut)
    }
    fn scene(&self) -> &dyn SceneSource {
        self
    }
    /// The IDM/MOBIL expert queried from the current frame (on a copy of the environment).
    fn expert_plan(&self, _obs: &Observation) -> Result<Option<Vec<[f64; 2]>>> {
        Ok(Some(self.bridge.expert_waypoints()?.to_vec()))
    }
    fn step(&mut self, cmd: Actuation, _probe: &mut dyn Probe) -> Result<()> {
        let (an, sn) = action_to_normalized(cmd);
        let act = normalized_to_action(an, sn);
        self.last_steer = act.steer;
        let f = self
            .bridge
            .step(an, sn, self.cfg.frame_time_us(self.frames.len()))?;
        self.history.push((f.t_us, f.pose));
        if f.crashed && self.crash_end.is_none() {
            // Stop at the first 10 Hz step at or after the crash.
            self.crash_end = Some((f.t_us + SIM_DT_US - 1) / SIM_DT_US * SIM_DT_US);
        }
        self.applied.push(act);
        self.frames.push(f);
        Ok(())
    }
    /// The frame's own record (at the simulation rate; [`run_episode`] resamples the frames
    /// to the 10 Hz trace).
    fn record(&self) -> StepRecord {
        let f = self.current();
        StepRecord {
            t_us: f.t_us,
            sim: self.ego(),
            log: self.expert.pose_clamped(f.t_us),
            log_speed: 0.0,
            open_loop: f.pose,
            applied: *self.applied.last().expect("one per frame"),
            collision: f.crashed,
            collided_with: Vec::new(),
            offroad: Some(!f.on_road),
            lat_lon: None,
        }
    }
}

/// What the planner sees of highway-env: the route and road of the expert log's scene, and
/// the other vehicles of the closed-loop run's frames (they react to the ego), each at the
/// last frame at or before t with its velocity over the last 0.5 s of frames (0 when it was
/// not seen that long ago).
impl SceneSource for HighwayEnv<'_, '_> {
    fn route_at(&self, t: i64) -> Option<&Route> {
        self.scene.route_at(t)
    }
    fn agents_near(&self, t: i64, at: [f64; 2], radius: f64, out: &mut Vec<AgentState>) -> bool {
        frame_agents(&self.frames, t, at, radius, out);
        true
    }
    fn road(&self) -> Option<Road<'_>> {
        self.scene.road()
    }
    fn describe(&self) -> String {
        format!("highway-env episode {}", self.expert.name)
    }
}

/// The other vehicles within `radius` of `at` in the last of `frames` at or before `t`, each
/// with its velocity over the last [`AGENT_VELOCITY_SPAN_US`] of frames (0 when it was not
/// in the frame that long before).
pub(crate) fn frame_agents(
    frames: &[SimFrame],
    t: i64,
    at: [f64; 2],
    radius: f64,
    out: &mut Vec<AgentState>,
) {
    let f = &frames[frame_at_or_before(frames, t)];
    let t_back = f.t_us - AGENT_VELOCITY_SPAN_US;
    let back = (frames[0].t_us <= t_back).then(|| &frames[frame_at_or_before(frames, t_back)]);
    for n in &f.neighbours {
        if (n.pose.x - at[0]).hypot(n.pose.y - at[1]) > radius {
            continue;
        }
        let vel = back
            .and_then(|b| b.neighbours.iter().find(|m| m.id == n.id).map(|m| (b, m)))
            .filter(|(b, _)| b.t_us < f.t_us)
            .map_or([0.0, 0.0], |(b, m)| {
                let dt = (f.t_us - b.t_us) as f64 * 1e-6;
                [(n.pose.x - m.pose.x) / dt, (n.pose.y - m.pose.y) / dt]
            });
        out.push(AgentState {
            pose: n.pose,
            vel,
            length: n.length,
            width: n.width,
        });
    }
}

/// What the closed-loop run left: frames, actuations per frame, replans, and the lanes.
struct ClosedLoop {
    expert: DrivingLog,
    frames: Vec<SimFrame>,
    applied: Vec<Actuation>,
    trace: Trace,
    lanes: Vec<Vec<[f64; 2]>>,
}

/// The expert's run, then the planner's, on one environment of `seed`; the rollout replans at
/// `policy_frequency` with `noise` on the actuation and the IDM expert mixed in as `mix` says.
fn simulate(
    py_env: &PythonEnv,
    cfg: &HighwayConfig,
    seed: u64,
    planner: &dyn Planner,
    controller: &Controller,
    noise: NoiseConfig,
    mix: ExpertMix,
) -> Result<ClosedLoop> {
    let name = episode_name(cfg, seed);
    Python::attach(|py| -> Result<_> {
        let bridge = Bridge::make(py, py_env, cfg, seed)?;
        let ef = expert_run(&bridge, cfg, seed).with_context(|| format!("{name}: expert run"))?;
        let lanes = bridge.lanes()?;
        let lane_map =
            std::sync::Arc::new(highway_lane_map(&lanes, super::demos::HIGHWAY_LANE_WIDTH)?);
        let expert = expert_log(cfg, seed, &ef, &lane_map);
        let mut world = HighwayEnv::new(&bridge, cfg, seed, &expert)?;
        let opts = RolloutOptions {
            replan_us: 1_000_000 / cfg.policy_frequency as i64,
            noise,
            expert: mix,
        };
        let trace = rollout(&mut world, planner, controller, &opts, &mut NoProbe)
            .with_context(|| format!("{name}: closed-loop run"))?;
        let HighwayEnv {
            frames, applied, ..
        } = world;
        bridge.close();
        Ok(ClosedLoop {
            expert,
            frames,
            applied,
            trace,
            lanes,
        })
    })
}

/// The IDM/MOBIL expert's run of an episode seed: it depends only on the settings and the
/// seed (highway-env is deterministic from a reset, which `HighwayEnv::new` checks against
/// it), so every row and seed that drives the episode shares one run per process instead of
/// simulating it again (half of highway-env's frames in a scenario).
fn expert_run(bridge: &Bridge<'_>, cfg: &HighwayConfig, seed: u64) -> Result<Vec<SimFrame>> {
    type Runs = std::sync::Mutex<std::collections::BTreeMap<String, std::sync::Arc<Vec<SimFrame>>>>;
    static RUNS: std::sync::OnceLock<Runs> = std::sync::OnceLock::new();
    let key = format!(
        "{}\n{seed}",
        serde_json::to_string(cfg).expect("settings serialise")
    );
    let runs = RUNS.get_or_init(Default::default);
    if let Some(f) = runs.lock().expect("no panic holding the runs").get(&key) {
        return Ok(f.as_ref().clone());
    }
    let frames = expert_frames(bridge, cfg, seed)?;
    runs.lock()
        .expect("no panic holding the runs")
        .insert(key, std::sync::Arc::new(frames.clone()));
    Ok(frames)
}

/// The 10 Hz steps of the closed-loop frames: `sim` interpolated at each tick (acceleration
/// and yaw rate by finite differences of the ticks), `applied` the action of the frame
/// interval holding the tick, `offroad` any frame since the previous tick, `collision`
/// highway-env's `crashed` at the last frame at or before the tick, `log` the expert.
fn resample(cl: &ClosedLoop, times: &[i64], ol: &Trace) -> Vec<StepRecord> {
    let (first_t, last_t) = cl.expert.time_span();
    let samples: Vec<(Pose2, f64)> = times.iter().map(|&t| ego_at(&cl.frames, t)).collect();
    let mut steps = Vec::with_capacity(times.len());
    for (j, &t) in times.iter().enumerate() {
        let (pose, speed) = samples[j];
        let (accel, yaw_rate) = if j == 0 {
            (0.0, 0.0)
        } else {
            let dt = (t - times[j - 1]) as f64 * 1e-6;
            (
                (speed - samples[j - 1].1) / dt,
                wrap_angle(pose.yaw - samples[j - 1].0.yaw) / dt,
            )
        };
        let k_end = cl
            .frames
            .partition_point(|f| f.t_us < t)
            .min(cl.frames.len() - 1);
        let applied = if j == 0 {
            Actuation::default()
        } else {
            cl.applied[k_end]
        };
        let k_last = frame_at_or_before(&cl.frames, t);
        let k_from = if j == 0 {
            0
        } else {
            cl.frames.partition_point(|f| f.t_us <= times[j - 1])
        };
        let offroad = (k_from..=k_last.max(k_from)).any(|k| !cl.frames[k].on_road);
        let collision = cl.frames[k_last].crashed;
        let log_state = cl.expert.ego_state_at(t.clamp(first_t, last_t));
        steps.push(StepRecord {
            t_us: t,
            sim: VehicleState {
                pose,
                speed,
                accel,
                steer: applied.steer,
                yaw_rate,
            },
            log: log_state.map_or_else(|| cl.expert.pose_clamped(t), |s| s.pose),
            log_speed: log_state.map_or(0.0, |s| s.speed),
            open_loop: ol.steps.get(j).map_or(pose, |s| s.sim.pose),
            applied,
            collision,
            collided_with: if collision {
                crash_partner(&cl.frames[k_last], &cl.expert.agents)
            } else {
                Vec::new()
            },
            offroad: Some(offroad),
            lat_lon: Some(highway_lat_lon(cl, t, pose)),
        });
    }
    steps
}

/// The highway-env drift split at tick `t` for the ego at `pose`: d_lat is highway-env's
/// offset from the closest lane centre line (interpolated between frames), d_lon the
/// along-lane position (along that lane's heading) minus the expert's at `t`.
fn highway_lat_lon(cl: &ClosedLoop, t: i64, pose: Pose2) -> [f64; 2] {
    let (i, s) = super::bridge::bracket(&cl.frames, t);
    let a = &cl.frames[i];
    let (lat, heading) = match cl.frames.get(i + 1).filter(|_| s > 0.0) {
        Some(b) => (
            a.lane_offset + (b.lane_offset - a.lane_offset) * s,
            a.lane_heading + wrap_angle(b.lane_heading - a.lane_heading) * s,
        ),
        None => (a.lane_offset, a.lane_heading),
    };
    let (first, last) = cl.expert.time_span();
    let e = cl.expert.pose_clamped(t.clamp(first, last));
    let (sn, cs) = heading.sin_cos();
    [lat, (pose.x - e.x) * cs + (pose.y - e.y) * sn]
}

/// The closed-loop rollout of `planner` on the episode of `seed` (the IDM expert's run of
/// the seed first, for the command and the route), actuation `noise` added and the IDM/MOBIL
/// expert mixed in as `expert` says: every replan's observation and (with `expert.label`)
/// the expert's plan, world frame, queried on a copy of the environment. DAgger's highway-env
/// rollouts.
pub fn rollout_trace(
    py_env: &PythonEnv,
    cfg: &HighwayConfig,
    seed: u64,
    planner: &dyn Planner,
    controller: &ControllerParams,
    noise: NoiseConfig,
    expert: ExpertMix,
) -> Result<Trace> {
    cfg.validate()?;
    let c = highway_controller(*controller);
    Ok(simulate(py_env, cfg, seed, planner, &c, noise, expert)?.trace)
}

/// Run one closed-loop highway-env episode (see the module docs of [`super`]): the IDM expert
/// and the planner on the same seed, scored against each other.
pub fn run_episode(
    py_env: &PythonEnv,
    cfg: &HighwayConfig,
    seed: u64,
    planner: &dyn Planner,
    controller: &ControllerParams,
) -> Result<HighwayEpisode> {
    run_episode_mixed(py_env, cfg, seed, planner, controller, ExpertMix::default())
}

/// [`run_episode`] with the IDM/MOBIL expert mixed in as `expert` says (`beta = 1`: the
/// expert's plan, queried from every visited state, drives through the controller; the
/// planner only names the inputs).
pub fn run_episode_mixed(
    py_env: &PythonEnv,
    cfg: &HighwayConfig,
    seed: u64,
    planner: &dyn Planner,
    controller: &ControllerParams,
    expert: ExpertMix,
) -> Result<HighwayEpisode> {
    cfg.validate()?;
    let name = episode_name(cfg, seed);
    let cl = simulate(
        py_env,
        cfg,
        seed,
        planner,
        &highway_controller(*controller),
        NoiseConfig::default(),
        expert,
    )?;
    let times = ticks(&cl.frames);
    let n_steps = times.len() - 1;
    // highway-env cannot be reset to the expert's state: the counterpart runs in the Rust
    // kinematic simulator on the expert log, with the same constant-velocity past.
    let ol_log = with_synthetic_past(&cl.expert, &cl.frames[0]);
    let ol_scene = LogScene::new(&ol_log);
    let mut ol_world = OpenLoopReplay::new(
        &ol_scene,
        0,
        n_steps,
        DynamicsKind::Kinematic,
        Limits::default(),
    )?;
    let ol = rollout(
        &mut ol_world,
        planner,
        &Controller::new(*controller),
        &RolloutOptions::default(),
        &mut NoProbe,
    )
    .with_context(|| format!("{name}: open-loop counterpart"))?;
    let steps = resample(&cl, &times, &ol);
    let replans = cl
        .trace
        .replans
        .iter()
        .map(|r| ReplanRecord {
            open_loop: ol
                .replans
                .get((r.t_us / DT_WP_US) as usize)
                .map(|o| o.closed_loop.clone())
                .unwrap_or_default(),
            ..r.clone()
        })
        .collect();
    let nf = cl.frames.len() as f64;
    let lane_offset_mean = cl.frames.iter().map(|f| f.lane_offset.abs()).sum::<f64>() / nf;
    let lane_heading_err_mean = cl
        .frames
        .iter()
        .map(|f| wrap_angle(f.pose.yaw - f.lane_heading).abs())
        .sum::<f64>()
        / nf;
    Ok(HighwayEpisode {
        trace: EpisodeTrace {
            scene: name,
            t0_us: 0,
            mirrored: false,
            kept_first_plan_d: Vec::new(),
            steps,
            replans,
        },
        lane_offset_mean,
        lane_heading_err_mean,
        agents: agent_tracks(&cl.frames, &times),
        expert_log: cl.expert,
        lanes: cl.lanes,
    })
}

/// Index into `agents` of the vehicle nearest to the ego at `frame` (within touching range).
fn crash_partner(frame: &SimFrame, agents: &[AgentTrack]) -> Vec<usize> {
    let ego_r = 0.5 * HIGHWAY_WHEELBASE.hypot(2.0);
    let nearest = frame
        .neighbours
        .iter()
        .map(|n| (n, (n.pose.x - frame.pose.x).hypot(n.pose.y - frame.pose.y)))
        .filter(|(n, d)| *d <= ego_r + 0.5 * n.length.hypot(n.width) + 1.0)
        .min_by(|a, b| a.1.total_cmp(&b.1));
    nearest
        .and_then(|(n, _)| {
            agents
                .iter()
                .position(|a| a.id == format!("vehicle-{}", n.id))
        })
        .into_iter()
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn highway_history_differences_and_synthetic_past() {
        let f0 = crate::sim::highway::bridge::test_frame(0, 100.0, false);
        let mut h = synthetic_past(&f0, SIM_DT_US);
        assert!(h.first().unwrap().0 <= -(N_HIST as i64) * DT_WP_US - LOOKBACK_US);
        h.push((0, f0.pose));
        let k = estimate(&h, 0).unwrap();
        assert!(
            (k.speed - 20.0).abs() < 1e-9 && k.accel.abs() < 1e-6 && k.yaw_rate.abs() < 1e-12,
            "{k:?}"
        );
        assert_eq!(crate::observation::history_at(&h, -2_000_000), [60.0, 0.0]);
        assert_eq!(crate::observation::history_at(&h, -50_000), [99.0, 0.0]);
    }

    /// highway-env's agents group on a hand-made scene: one vehicle 10 m ahead of the ego,
    /// both at 20 m/s along x, frames at 10 Hz.
    #[test]
    fn highway_agents_group_sees_one_vehicle_ten_metres_ahead() {
        use crate::observation::scene::{InputSet, SceneObs};
        use crate::sim::highway::bridge::Neighbour;
        let frames: Vec<SimFrame> = (0..=20)
            .map(|k| {
                let t = k * SIM_DT_US;
                let x = 20.0 * t as f64 * 1e-6;
                let mut f = crate::sim::highway::bridge::test_frame(t, x, false);
                f.neighbours = vec![Neighbour {
                    id: 3,
                    pose: Pose2::new(x + 10.0, 0.0, 0.0),
                    speed: 20.0,
                    length: 5.0,
                    width: 2.0,
                }];
                f
            })
            .collect();
        struct Frames(Vec<SimFrame>);
        impl SceneSource for Frames {
            fn route_at(&self, _: i64) -> Option<&Route> {
                None
            }
            fn agents_near(&self, t: i64, at: [f64; 2], r: f64, out: &mut Vec<AgentState>) -> bool {
                frame_agents(&self.0, t, at, r, out);
                true
            }
            fn road(&self) -> Option<Road<'_>> {
                None
            }
            fn describe(&self) -> String {
                "frames".into()
            }
        }
        let src = Frames(frames);
        let inputs = InputSet::parse("agents").unwrap();
        let t = 1_500_000;
        let ego = Pose2::new(30.0, 0.0, 0.0);
        let obs = SceneObs::build(inputs, crate::observation::Frame::Ego, t, &ego, &src).unwrap();
        let a = obs.agents.unwrap();
        let want = [10.0, 0.0, 1.0, 0.0, 20.0, 0.0, 5.0, 2.0, 1.0];
        for (got, want) in a[0].iter().zip(want) {
            assert!((got - want).abs() < 1e-9, "{:?}", a[0]);
        }
        assert!(
            a[1..].iter().all(|s| s.iter().all(|v| *v == 0.0)),
            "padding"
        );
        // At t = 0.3 s no frame is 0.5 s old: the velocity is 0.
        let early = Pose2::new(6.0, 0.0, 0.0);
        let obs = SceneObs::build(
            inputs,
            crate::observation::Frame::Ego,
            300_000,
            &early,
            &src,
        )
        .unwrap();
        assert_eq!(obs.agents.unwrap()[0][4], 0.0);
    }
}
