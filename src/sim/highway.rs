//! The highway-env backend: closed-loop episodes in highway-env (through the pyo3 bridge
//! `python/sim_eval_highway.py`), scored by the same [`metrics::episode_metrics`] as the
//! nuScenes log-replay loop, and IDM/MOBIL expert demonstrations as [`DrivingLog`]s that
//! [`crate::learn::train::train`] takes unchanged.
//!
//! # One episode ([`run_episode`])
//!
//! 1. **Expert.** The environment is reset with the episode's seed, the ego is replaced by an
//!    `IDMVehicle` at the same state (IDM longitudinal control, MOBIL lane changes; the
//!    environment drives it and ignores actions) and simulated for `duration_s` (or until it
//!    crashes). Its path, resampled at 10 Hz, is the episode's *expert log*; the other
//!    vehicles become its agents.
//! 2. **Closed loop.** The environment is reset with the same seed (same road, same traffic,
//!    same initial ego state: checked) and the ego takes `ContinuousAction`s. Every
//!    1 / `policy_frequency` s (0.5 s by default) the planner sees the ego's own simulated
//!    history (4 past positions at 0.5 s spacing in its own frame; speed, acceleration and
//!    yaw rate by backward finite differences over the last simulation frames) and the
//!    driving command from the expert: the lateral offset of the expert pose 3 s later
//!    (clamped to the expert log's end) in the ego's current frame
//!    ([`Command::from_lateral`]). Before t = 0 the ego has no past: its history there is
//!    the constant-velocity extrapolation backwards of its initial state (highway-env starts
//!    every vehicle straight along its lane at constant speed).
//! 3. **Control at the simulation rate.** highway-env applies one action for a whole policy
//!    period; to track the plan like the Rust loop does (10 Hz), the environment is made
//!    with its `policy_frequency` equal to `simulation_frequency`, so one `env.step` is one
//!    simulation frame, and [`Controller::actuation`] runs at every frame on the latest plan.
//!    `policy_frequency` in [`HighwayConfig`] is therefore the *replanning* rate, not
//!    highway-env's. The controller uses highway-env's vehicle geometry
//!    ([`HIGHWAY_WHEELBASE`] = 5 m, rear axle [`HIGHWAY_REAR_AXLE_OFFSET`] = 2.5 m behind the
//!    centre: its bicycle model has the axles at ± length / 2). Commands go through
//!    [`action_to_normalized`]; highway-env has no jerk or steering-rate limit.
//! 4. **Trace.** An [`EpisodeTrace`] at 10 Hz (a 15 Hz simulation is resampled by linear
//!    interpolation): `sim` = the simulated ego (acceleration and yaw rate by finite
//!    differences of the 10 Hz samples), `log` = the expert pose at the same time (clamped
//!    to the expert log's end if the expert crashed earlier), `collision` = highway-env's
//!    `crashed` flag, `offroad` = `Some(!on_road)` (any frame since the previous step),
//!    `open_loop` = [`open_loop_counterpart`] on the expert log. highway-env cannot be reset
//!    to the expert's state, so the **open-loop counterpart runs in the Rust kinematic
//!    simulator** (kinematic bicycle with the nuScenes geometry and default [`Limits`], the
//!    same planner and controller parameters) on the expert log, with the same
//!    constant-velocity past prepended for t < 0. A crash ends the episode: the trace stops
//!    at the first 10 Hz step at or after the crash (its `collision` is true), with no
//!    padding; [`metrics::episode_metrics`] then works on the shorter trace (its horizon is
//!    the trace's length).
//!
//! Replans fall on the first simulation frame at or after each multiple of
//! 1 / `policy_frequency` s (at 15 Hz and 2 Hz: 0, 0.533, 1.0, 1.533 s, …); the controller
//! reads the plan by elapsed time, so the irregular spacing is handled.
//!
//! # The bridge
//!
//! `python/sim_eval_highway.py` only drives the environment and reads its state back as
//! plain values. It makes the env headless (`render_mode=None`, `SDL_VIDEODRIVER=dummy`,
//! `disable_env_checker`), with one frame per `env.step` and an empty observation
//! (`AttributesObservation` with no attributes: the default pandas `Kinematics`
//! observation cost about two thirds of every frame; observations use no randomness, so
//! the episodes are identical, checked on highway-fast, merge and roundabout). merge-v0 and
//! roundabout-v0 compute a reward term (`action in [0, 2]`) that raises for a continuous
//! action at every reset and step; the bridge hands their `_rewards` `None` instead of the
//! action vector (rewards are never used). Vehicles get stable ids (order of first
//! appearance), so a vehicle has the same id in the expert and closed-loop runs of a seed.
//! Every random draw of these four environments goes through the env's seeded
//! `np_random` (the road's generator, also passed by `follow_road` to `next_lane`), and
//! the action space is seeded too: the same seed gives the same episode.
//!
//! # Coordinates
//!
//! highway-env's world (x, y) is used as is, read as a mathematical frame: heading from +x
//! towards +y, positive steering increases it. That matches sim-eval's convention (yaw
//! counter-clockwise, positive steer = left); highway-env's *screen* draws y downwards, so
//! its pictures are mirrored, and its "left lane" is our right.
//!
//! # Scaling of actions
//!
//! highway-env's `ContinuousAction` maps [−1, 1]² linearly to acceleration in
//! [−5, 5] m/s² and steering in [−π/4, π/4] rad and clips. [`action_to_normalized`] and
//! [`normalized_to_action`] are that map and its inverse, with the same clipping.
//!
//! [`metrics::episode_metrics`]: crate::metrics::episode_metrics
//! [`Limits`]: crate::sim::dynamics::Limits

use std::f64::consts::FRAC_PI_4;
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};
use pyo3::call::PyCallArgs;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyModule};
use serde::{Deserialize, Serialize};

use crate::sim::control::{Controller, ControllerParams};
use crate::data::types::{
    AgentClass, AgentPose, AgentTrack, DrivingLog, Pose2, derive_ego_states, lerp_pose, wrap_angle,
};
use crate::sim::dynamics::{Actuation, DynamicsKind, VehicleState};
use crate::sim::env::{
    EpisodeTrace, LoopConfig, Policy, ReplanRecord, SIM_DT_US, StepRecord, open_loop_counterpart,
};
use crate::util::geometry::to_local;
use crate::planner::Planner;
use crate::util::python::{PythonEnv, import};
use crate::observation::{Command, DT_WP, DT_WP_US, N_FUT, N_HIST, PlannerInput};

/// The highway-env scenarios this backend accepts.
pub const ENV_IDS: [&str; 4] = ["highway-fast-v0", "highway-v0", "merge-v0", "roundabout-v0"];
/// Simulation frequencies accepted, Hz.
pub const SIM_FREQUENCIES: [u32; 2] = [10, 15];
/// highway-env's `ContinuousAction` acceleration range: [−5, 5] m/s².
pub const HIGHWAY_ACCEL_MAX: f64 = 5.0;
/// highway-env's `ContinuousAction` steering range: [−π/4, π/4] rad.
pub const HIGHWAY_STEER_MAX: f64 = FRAC_PI_4;
/// highway-env vehicle length (its bicycle model's wheelbase), metres.
pub const HIGHWAY_WHEELBASE: f64 = 5.0;
/// Rear axle behind the box centre in highway-env's bicycle model, metres.
pub const HIGHWAY_REAR_AXLE_OFFSET: f64 = 2.5;
/// Height given to highway-env vehicles in [`AgentTrack::size`], metres.
pub const AGENT_HEIGHT_M: f64 = 1.5;
/// The Python bridge module.
pub const BRIDGE_MODULE: &str = "sim_eval_highway";
/// Keyframe spacing of demonstration logs, µs (0.5 s, the protocol's spacing).
pub const KEYFRAME_US: i64 = DT_WP_US;

fn default_env_id() -> String {
    "highway-fast-v0".into()
}
fn default_simulation_frequency() -> u32 {
    10
}
fn default_policy_frequency() -> u32 {
    2
}
fn default_lanes_count() -> u32 {
    3
}
fn default_vehicles_count() -> u32 {
    20
}
fn default_duration_s() -> f64 {
    20.0
}
fn default_seeds() -> Vec<u64> {
    (0..10).collect()
}

/// Settings of the highway-env backend (the `[highway]` table of a scenario file). Unknown
/// keys are rejected; missing keys take the defaults below.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HighwayConfig {
    /// One of [`ENV_IDS`] (default `highway-fast-v0`).
    #[serde(default = "default_env_id")]
    pub env_id: String,
    /// highway-env simulation frequency, Hz: 10 or 15 (default 10). Traces are 10 Hz either way.
    #[serde(default = "default_simulation_frequency")]
    pub simulation_frequency: u32,
    /// Replanning rate, Hz (default 2, the 0.5 s protocol). The controller runs at every
    /// simulation frame (see the module docs); 1 ..= `simulation_frequency`.
    #[serde(default = "default_policy_frequency")]
    pub policy_frequency: u32,
    /// Lanes (highway-v0 / highway-fast-v0 only; default 3), 1 ..= 10.
    #[serde(default = "default_lanes_count")]
    pub lanes_count: u32,
    /// Other vehicles (highway-v0 / highway-fast-v0 only; default 20), ≤ 200.
    #[serde(default = "default_vehicles_count")]
    pub vehicles_count: u32,
    /// Episode length, seconds (default 20), in (0, 600]; a crash ends it earlier.
    #[serde(default = "default_duration_s")]
    pub duration_s: f64,
    /// Episode seeds (default 0 ..= 9); at least one.
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
}

impl Default for HighwayConfig {
    fn default() -> Self {
        HighwayConfig {
            env_id: default_env_id(),
            simulation_frequency: default_simulation_frequency(),
            policy_frequency: default_policy_frequency(),
            lanes_count: default_lanes_count(),
            vehicles_count: default_vehicles_count(),
            duration_s: default_duration_s(),
            seeds: default_seeds(),
        }
    }
}

impl HighwayConfig {
    /// Check every field; the error names the field and what is accepted.
    pub fn validate(&self) -> Result<()> {
        if !ENV_IDS.contains(&self.env_id.as_str()) {
            bail!(
                "highway.env_id {:?} is not supported; choices: {}",
                self.env_id,
                ENV_IDS.join(", ")
            );
        }
        if !SIM_FREQUENCIES.contains(&self.simulation_frequency) {
            bail!(
                "highway.simulation_frequency must be 10 or 15 Hz, got {}",
                self.simulation_frequency
            );
        }
        if self.policy_frequency == 0 || self.policy_frequency > self.simulation_frequency {
            bail!(
                "highway.policy_frequency must be in 1 ..= simulation_frequency ({}) Hz, got {}",
                self.simulation_frequency,
                self.policy_frequency
            );
        }
        if !(1..=10).contains(&self.lanes_count) {
            bail!(
                "highway.lanes_count must be in 1 ..= 10, got {}",
                self.lanes_count
            );
        }
        if self.vehicles_count > 200 {
            bail!(
                "highway.vehicles_count must be at most 200, got {}",
                self.vehicles_count
            );
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0 && self.duration_s <= 600.0) {
            bail!(
                "highway.duration_s must be in (0, 600] seconds, got {}",
                self.duration_s
            );
        }
        if self.seeds.is_empty() {
            bail!("highway.seeds is empty: give at least one episode seed");
        }
        Ok(())
    }

    /// Simulation frames per episode.
    pub fn n_frames(&self) -> usize {
        (self.duration_s * self.simulation_frequency as f64)
            .round()
            .max(1.0) as usize
    }

    /// Time of simulation frame `k`, µs (exact at 10 Hz, rounded to the µs at 15 Hz).
    pub fn frame_time_us(&self, k: usize) -> i64 {
        let f = self.simulation_frequency as i64;
        (k as i64 * 1_000_000 + f / 2) / f
    }

    fn py_config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("simulation_frequency", self.simulation_frequency)?;
        d.set_item("lanes_count", self.lanes_count)?;
        d.set_item("vehicles_count", self.vehicles_count)?;
        // The Rust side counts frames; highway-env's own time limit never cuts first.
        d.set_item("duration", self.duration_s + 1.0)?;
        Ok(d)
    }
}

fn clip_unit(x: f64) -> f64 {
    if x.is_finite() {
        x.clamp(-1.0, 1.0)
    } else {
        0.0
    }
}

/// Our actuation (acceleration m/s², front-wheel steer rad) → highway-env's normalised
/// `ContinuousAction` `(accel, steer)`, each in [−1, 1]: divided by 5 m/s² and π/4 rad and
/// clipped. A non-finite component becomes 0.
pub fn action_to_normalized(a: Actuation) -> (f64, f64) {
    (
        clip_unit(a.accel / HIGHWAY_ACCEL_MAX),
        clip_unit(a.steer / HIGHWAY_STEER_MAX),
    )
}

/// The inverse of [`action_to_normalized`]: normalised `(accel, steer)` (clipped to [−1, 1],
/// non-finite → 0) → acceleration in [−5, 5] m/s² and steer in [−π/4, π/4] rad, as
/// highway-env applies them.
pub fn normalized_to_action(accel_norm: f64, steer_norm: f64) -> Actuation {
    Actuation {
        accel: clip_unit(accel_norm) * HIGHWAY_ACCEL_MAX,
        steer: clip_unit(steer_norm) * HIGHWAY_STEER_MAX,
    }
}

/// The tracking controller with highway-env's vehicle geometry.
pub fn highway_controller(params: ControllerParams) -> Controller {
    Controller::with_geometry(params, HIGHWAY_WHEELBASE, HIGHWAY_REAR_AXLE_OFFSET)
}

/// Another vehicle in one frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Neighbour {
    /// Stable id within an episode (order of first appearance; the same vehicle has the
    /// same id in the expert and closed-loop runs of a seed).
    pub id: u64,
    pub pose: Pose2,
    pub speed: f64,
    pub length: f64,
    pub width: f64,
}

/// The state of the environment after one simulation frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimFrame {
    /// Frame time, µs (frame index / simulation frequency).
    pub t_us: i64,
    /// Ego box centre and heading (wrapped).
    pub pose: Pose2,
    /// Ego speed, m/s (highway-env's, signed).
    pub speed: f64,
    pub crashed: bool,
    pub on_road: bool,
    /// Lateral offset of the ego from the closest lane's centre line (left positive), m.
    pub lane_offset: f64,
    /// That lane's heading at the ego, rad.
    pub lane_heading: f64,
    pub neighbours: Vec<Neighbour>,
}

fn get<'py, T: FromPyObjectOwned<'py>>(d: &Bound<'py, PyDict>, key: &str) -> Result<T> {
    let v = d
        .get_item(key)
        .map_err(|e| anyhow!("highway-env bridge state: reading {key:?}: {e}"))?
        .ok_or_else(|| anyhow!("highway-env bridge state has no {key:?}"))?;
    v.extract::<T>().map_err(|e| {
        let e: PyErr = e.into();
        anyhow!("highway-env bridge state: {key:?}: {e}")
    })
}

fn parse_frame(obj: &Bound<'_, PyAny>, t_us: i64) -> Result<SimFrame> {
    let d = obj
        .cast::<PyDict>()
        .map_err(|e| anyhow!("highway-env bridge returned a non-dict state: {e}"))?;
    let raw: Vec<(u64, f64, f64, f64, f64, f64, f64)> = get(d, "neighbours")?;
    let frame = SimFrame {
        t_us,
        pose: Pose2::new(get(d, "x")?, get(d, "y")?, wrap_angle(get(d, "heading")?)),
        speed: get(d, "speed")?,
        crashed: get(d, "crashed")?,
        on_road: get(d, "on_road")?,
        lane_offset: get(d, "lane_offset")?,
        lane_heading: wrap_angle(get(d, "lane_heading")?),
        neighbours: raw
            .into_iter()
            .map(|(id, x, y, h, speed, length, width)| Neighbour {
                id,
                pose: Pose2::new(x, y, wrap_angle(h)),
                speed,
                length,
                width,
            })
            .collect(),
    };
    let finite = frame.pose.x.is_finite()
        && frame.pose.y.is_finite()
        && frame.pose.yaw.is_finite()
        && frame.speed.is_finite()
        && frame.lane_offset.is_finite();
    if !finite {
        bail!(
            "highway-env returned a non-finite ego state at t = {} µs: {:?}",
            t_us,
            frame.pose
        );
    }
    Ok(frame)
}

/// One environment behind the bridge.
struct Bridge<'py> {
    module: Bound<'py, PyModule>,
    handle: Bound<'py, PyAny>,
}

impl<'py> Bridge<'py> {
    fn make(py: Python<'py>, env: &PythonEnv, cfg: &HighwayConfig, seed: u64) -> Result<Self> {
        let module = import(py, env, BRIDGE_MODULE)?;
        let config = cfg
            .py_config(py)
            .map_err(|e| anyhow!("highway-env config: {e}"))?;
        let handle = module
            .call_method1("make", (cfg.env_id.as_str(), config, seed))
            .map_err(|e| {
                anyhow!(
                    "highway-env: making {} (seed {seed}) failed: {e}",
                    cfg.env_id
                )
            })?;
        Ok(Bridge { module, handle })
    }

    fn call(&self, name: &str, args: impl PyCallArgs<'py>) -> Result<Bound<'py, PyAny>> {
        self.module
            .call_method1(name, args)
            .map_err(|e| anyhow!("highway-env bridge {name}() failed: {e}"))
    }

    fn reset(&self, seed: u64) -> Result<SimFrame> {
        parse_frame(&self.call("reset", (&self.handle, seed))?, 0)
    }

    fn use_idm_expert(&self) -> Result<SimFrame> {
        parse_frame(&self.call("use_idm_expert", (&self.handle,))?, 0)
    }

    fn step(&self, accel_norm: f64, steer_norm: f64, t_us: i64) -> Result<SimFrame> {
        parse_frame(
            &self.call("step", (&self.handle, accel_norm, steer_norm))?,
            t_us,
        )
    }

    fn lanes(&self) -> Result<Vec<Vec<[f64; 2]>>> {
        let l = self.call("lanes", (&self.handle,))?;
        let l: Vec<Vec<Vec<f64>>> = l.extract().map_err(|e| anyhow!("highway-env lanes: {e}"))?;
        l.into_iter()
            .map(|pl| {
                pl.into_iter()
                    .map(|p| match p[..] {
                        [x, y] => Ok([x, y]),
                        _ => Err(anyhow!(
                            "highway-env lanes: a point has {} coordinates",
                            p.len()
                        )),
                    })
                    .collect()
            })
            .collect()
    }

    fn close(&self) {
        // Closing only frees the viewer (none headless); its failure changes nothing.
        let _ = self.call("close", (&self.handle,));
    }
}

/// Run the IDM/MOBIL expert for one seed: frames at the simulation rate, up to the end or
/// the expert's crash.
fn expert_frames(bridge: &Bridge<'_>, cfg: &HighwayConfig, seed: u64) -> Result<Vec<SimFrame>> {
    bridge.reset(seed)?;
    let mut frames = vec![bridge.use_idm_expert()?];
    for k in 1..=cfg.n_frames() {
        let f = bridge.step(0.0, 0.0, cfg.frame_time_us(k))?;
        let crashed = f.crashed;
        frames.push(f);
        if crashed {
            break;
        }
    }
    Ok(frames)
}

/// Index of the last frame at or before `t` (frames sorted, `frames[0].t_us` ≤ `t`).
fn frame_at_or_before(frames: &[SimFrame], t: i64) -> usize {
    frames.partition_point(|f| f.t_us <= t).saturating_sub(1)
}

/// Interpolation position of `t` among the frames: (i, s) with t between frames i and i+1.
fn bracket(frames: &[SimFrame], t: i64) -> (usize, f64) {
    let i = frame_at_or_before(frames, t);
    if i + 1 >= frames.len() || frames[i].t_us >= t {
        return (i, 0.0);
    }
    let (a, b) = (frames[i].t_us, frames[i + 1].t_us);
    (i, (t - a) as f64 / (b - a) as f64)
}

/// 10 Hz times covered by the frames: 0, 0.1 s, … up to the last frame.
fn ticks(frames: &[SimFrame]) -> Vec<i64> {
    let last = frames.last().map_or(0, |f| f.t_us);
    (0..=last / SIM_DT_US).map(|j| j * SIM_DT_US).collect()
}

/// Ego pose and speed at `t`, interpolated between frames.
fn ego_at(frames: &[SimFrame], t: i64) -> (Pose2, f64) {
    let (i, s) = bracket(frames, t);
    if s == 0.0 {
        return (frames[i].pose, frames[i].speed);
    }
    let (a, b) = (&frames[i], &frames[i + 1]);
    (
        lerp_pose(&a.pose, &b.pose, s),
        a.speed + (b.speed - a.speed) * s,
    )
}

/// Other vehicles at `t` (interpolated; only those present in both surrounding frames).
fn neighbours_at(frames: &[SimFrame], t: i64) -> Vec<Neighbour> {
    let (i, s) = bracket(frames, t);
    if s == 0.0 {
        return frames[i].neighbours.clone();
    }
    let b = &frames[i + 1];
    frames[i]
        .neighbours
        .iter()
        .filter_map(|na| {
            b.neighbours
                .iter()
                .find(|nb| nb.id == na.id)
                .map(|nb| Neighbour {
                    pose: lerp_pose(&na.pose, &nb.pose, s),
                    speed: na.speed + (nb.speed - na.speed) * s,
                    ..*na
                })
        })
        .collect()
}

/// Agent tracks of the other vehicles, sampled at `times`.
fn agent_tracks(frames: &[SimFrame], times: &[i64]) -> Vec<AgentTrack> {
    let mut tracks: Vec<AgentTrack> = Vec::new();
    let mut index: std::collections::BTreeMap<u64, usize> = std::collections::BTreeMap::new();
    for &t in times {
        for n in neighbours_at(frames, t) {
            let k = *index.entry(n.id).or_insert_with(|| {
                tracks.push(AgentTrack {
                    id: format!("vehicle-{}", n.id),
                    category: "vehicle.car".into(),
                    class: AgentClass::Vehicle,
                    size: [n.width, n.length, AGENT_HEIGHT_M],
                    poses: Vec::new(),
                });
                tracks.len() - 1
            });
            tracks[k].poses.push(AgentPose {
                t_us: t,
                pose: n.pose,
            });
        }
    }
    tracks
}

/// The episode name of a seed.
pub fn episode_name(cfg: &HighwayConfig, seed: u64) -> String {
    format!("highway-{}-seed{}", cfg.env_id, seed)
}

/// Expert frames → a [`DrivingLog`]: ego at 10 Hz, keyframes every 0.5 s, agents at the keyframes.
fn expert_log(cfg: &HighwayConfig, seed: u64, frames: &[SimFrame]) -> DrivingLog {
    let times = ticks(frames);
    let samples: Vec<(i64, Pose2)> = times.iter().map(|&t| (t, ego_at(frames, t).0)).collect();
    let ego = derive_ego_states(&samples);
    let keyframes: Vec<usize> = (0..ego.len())
        .filter(|&i| ego[i].t_us % KEYFRAME_US == 0)
        .collect();
    let key_times: Vec<i64> = keyframes.iter().map(|&i| ego[i].t_us).collect();
    let name = episode_name(cfg, seed);
    DrivingLog {
        token: name.clone(),
        name,
        location: cfg.env_id.clone(),
        ego,
        keyframes,
        agents: agent_tracks(frames, &key_times),
        map: None,
        lanes: None,
    }
}

/// IDM/MOBIL expert demonstrations: `episodes` episodes with seeds `seed`, `seed + 1`, …,
/// each a [`DrivingLog`] named `highway-<env_id>-seed<k>` (ego at 10 Hz, keyframes every
/// 0.5 s, the other vehicles as [`AgentTrack`]s of class Vehicle and size
/// `[width, length, 1.5]` at the keyframes, no map). `cfg.seeds` is not used.
pub fn collect_demos(
    py_env: &PythonEnv,
    cfg: &HighwayConfig,
    episodes: usize,
    seed: u64,
) -> Result<Vec<DrivingLog>> {
    cfg.validate()?;
    Python::attach(|py| {
        let bridge = Bridge::make(py, py_env, cfg, seed)?;
        let mut logs = Vec::with_capacity(episodes);
        for k in 0..episodes as u64 {
            let s = seed.wrapping_add(k);
            let frames = expert_frames(&bridge, cfg, s)
                .with_context(|| format!("expert episode, seed {s}"))?;
            logs.push(expert_log(cfg, s, &frames));
        }
        bridge.close();
        Ok(logs)
    })
}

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
/// times `t < 0` (`dt_us` spacing, covering the planner's 2 s history plus one sample).
fn synthetic_past(first: &SimFrame, dt_us: i64) -> Vec<(i64, Pose2)> {
    let n = (N_HIST as i64 * DT_WP_US) / dt_us + 2;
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

/// Signed speed over a history interval (positive along the later heading).
fn interval_speed(a: &(i64, Pose2), b: &(i64, Pose2)) -> f64 {
    let dt = (b.0 - a.0) as f64 * 1e-6;
    let (dx, dy) = (b.1.x - a.1.x, b.1.y - a.1.y);
    let d = dx.hypot(dy);
    let along = dx * b.1.yaw.cos() + dy * b.1.yaw.sin();
    if along >= 0.0 { d / dt } else { -d / dt }
}

/// Speed, acceleration and yaw rate at the end of `history` by backward finite differences
/// over its last frames (at least three samples: the synthetic past guarantees them).
fn backward_differences(history: &[(i64, Pose2)]) -> (f64, f64, f64) {
    let n = history.len();
    let (a, b, c) = (&history[n - 3], &history[n - 2], &history[n - 1]);
    let v_prev = interval_speed(a, b);
    let v = interval_speed(b, c);
    let dt = (c.0 - b.0) as f64 * 1e-6;
    let dt_mid = (c.0 - a.0) as f64 * 0.5e-6;
    (v, (v - v_prev) / dt_mid, wrap_angle(c.1.yaw - b.1.yaw) / dt)
}

/// The expert's pose at `t`, clamped to its log's span.
fn expert_pose_clamped(log: &DrivingLog, t: i64) -> Pose2 {
    let (first, last) = log.time_span();
    log.ego_pose_at(t.clamp(first, last)).unwrap_or_default()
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

/// Open-loop settings for the Rust-side counterpart (kinematic bicycle, default limits).
pub fn open_loop_config(controller: &ControllerParams, horizon_s: f64) -> LoopConfig {
    LoopConfig {
        controller: *controller,
        open_loop: true,
        ..LoopConfig::unperturbed(horizon_s, DynamicsKind::Kinematic)
    }
}

/// The closed-loop run: frames at the simulation rate, the applied actuation per frame and
/// the replans.
struct ClosedLoop {
    frames: Vec<SimFrame>,
    applied: Vec<Actuation>,
    replans: Vec<(i64, Command, Vec<[f64; 2]>)>,
}

fn closed_loop(
    bridge: &Bridge<'_>,
    cfg: &HighwayConfig,
    seed: u64,
    expert: &DrivingLog,
    planner: &dyn Planner,
    controller: &Controller,
) -> Result<ClosedLoop> {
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
    let frame_dt_us = cfg.frame_time_us(1);
    let mut history = synthetic_past(&first, frame_dt_us);
    history.push((0, first.pose));
    let replan_us = 1_000_000 / cfg.policy_frequency as i64;
    let mut next_replan = 0_i64;
    let (mut plan, mut plan_t, mut plan_start): (Vec<[f64; 2]>, i64, Pose2) =
        (Vec::new(), 0, first.pose);
    let mut replans = Vec::new();
    let mut applied = vec![Actuation::default()];
    let mut frames = vec![first];
    let mut crash_end: Option<i64> = None;
    let mut last_steer = 0.0;
    for k in 0..cfg.n_frames() {
        let cur = frames.last().expect("at least one frame");
        let t = cur.t_us;
        if crash_end.is_some_and(|end| t >= end) {
            break;
        }
        let (speed, accel, yaw_rate) = backward_differences(&history);
        if t >= next_replan && crash_end.is_none() {
            let fut = expert_pose_clamped(expert, t + N_FUT as i64 * DT_WP_US);
            let command = Command::from_lateral(to_local(&cur.pose, fut.xy())[1]);
            let past: [[f64; 2]; N_HIST] = std::array::from_fn(|j| {
                crate::sim::env::history_at(&history, t - (N_HIST - j) as i64 * DT_WP_US)
            });
            let input = PlannerInput::from_world(
                planner.frame(),
                &cur.pose,
                &past,
                speed,
                accel,
                yaw_rate,
                command,
            );
            plan = planner
                .plan(&input)
                .iter()
                .map(|p| planner.frame().to_world(&cur.pose, *p))
                .collect();
            plan_t = t;
            plan_start = cur.pose;
            replans.push((
                t,
                command,
                std::iter::once(plan_start.xy())
                    .chain(plan.iter().copied())
                    .collect(),
            ));
            while next_replan <= t {
                next_replan += replan_us;
            }
        }
        let state = VehicleState {
            pose: cur.pose,
            speed: cur.speed.max(0.0),
            accel,
            steer: last_steer,
            yaw_rate,
        };
        let cmd = controller.actuation(&state, t, plan_t, plan_start, &plan, DT_WP);
        let (an, sn) = action_to_normalized(cmd);
        let act = normalized_to_action(an, sn);
        last_steer = act.steer;
        let f = bridge.step(an, sn, cfg.frame_time_us(k + 1))?;
        history.push((f.t_us, f.pose));
        if f.crashed && crash_end.is_none() {
            // Stop at the first 10 Hz step at or after the crash.
            crash_end = Some((f.t_us + SIM_DT_US - 1) / SIM_DT_US * SIM_DT_US);
        }
        applied.push(act);
        frames.push(f);
    }
    Ok(ClosedLoop {
        frames,
        applied,
        replans,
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

/// Run one closed-loop highway-env episode (see the module docs): the IDM expert and the
/// planner on the same seed, scored against each other.
pub fn run_episode(
    py_env: &PythonEnv,
    cfg: &HighwayConfig,
    seed: u64,
    planner: &dyn Planner,
    controller: &ControllerParams,
) -> Result<HighwayEpisode> {
    cfg.validate()?;
    let name = episode_name(cfg, seed);
    let (expert, cl, lanes) = Python::attach(|py| -> Result<_> {
        let bridge = Bridge::make(py, py_env, cfg, seed)?;
        let ef =
            expert_frames(&bridge, cfg, seed).with_context(|| format!("{name}: expert run"))?;
        let expert = expert_log(cfg, seed, &ef);
        let ctrl = highway_controller(*controller);
        let cl = closed_loop(&bridge, cfg, seed, &expert, planner, &ctrl)
            .with_context(|| format!("{name}: closed-loop run"))?;
        let lanes = bridge.lanes()?;
        bridge.close();
        Ok((expert, cl, lanes))
    })?;

    let times = ticks(&cl.frames);
    let n_steps = times.len() - 1;
    let ol_log = with_synthetic_past(&expert, &cl.frames[0]);
    let ol = open_loop_counterpart(
        &ol_log,
        0,
        n_steps,
        &Policy::Planner(planner),
        &open_loop_config(controller, n_steps as f64 * 0.1),
    )
    .with_context(|| format!("{name}: open-loop counterpart"))?;

    let (first_t, last_t) = expert.time_span();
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
        // The frame interval containing t: its action, and the frames since the previous step.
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
        let te = t.clamp(first_t, last_t);
        let log_state = expert.ego_state_at(te);
        steps.push(StepRecord {
            t_us: t,
            sim: VehicleState {
                pose,
                speed,
                accel,
                steer: applied.steer,
                yaw_rate,
            },
            log: log_state.map_or_else(|| expert_pose_clamped(&expert, t), |s| s.pose),
            log_speed: log_state.map_or(0.0, |s| s.speed),
            open_loop: ol.poses.get(j).copied().unwrap_or(pose),
            applied,
            collision,
            collided_with: if collision {
                crash_partner(&cl.frames[k_last], &expert.agents)
            } else {
                Vec::new()
            },
            offroad: Some(offroad),
        });
    }
    let replans = cl
        .replans
        .iter()
        .map(|(t, command, closed)| ReplanRecord {
            t_us: *t,
            command: *command,
            closed_loop: closed.clone(),
            open_loop: ol
                .plans
                .get((*t / DT_WP_US) as usize)
                .cloned()
                .unwrap_or_default(),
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
            steps,
            replans,
        },
        lane_offset_mean,
        lane_heading_err_mean,
        agents: agent_tracks(&cl.frames, &times),
        expert_log: expert,
        lanes,
    })
}

/// Throughput of the bridge against pure Python, measured in one run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BridgeBench {
    pub env_id: String,
    /// Simulation frames stepped in each measurement.
    pub frames: usize,
    /// Frames per second through the bridge from Rust (step + reading the state back).
    pub bridge_frames_per_s: f64,
    /// Frames per second of `env.step` called from pure Python on the same env
    /// (one frame per step, nothing read back).
    pub python_frames_per_s: f64,
    /// highway-env's own policy-rate stepping from pure Python: `env.step` at
    /// `policy_frequency` (simulation_frequency / policy_frequency frames per step), in
    /// policy steps per second.
    pub python_policy_steps_per_s: f64,
    /// `bridge_frames_per_s` expressed in policy steps per second.
    pub bridge_policy_steps_per_s: f64,
}

/// Rounds of [`bench_bridge`]; each rate is the best round (the least disturbed by
/// other load on the machine).
pub const BENCH_ROUNDS: usize = 3;

/// Measure [`BridgeBench`] on `cfg` (zero action, the ego not the IDM, resetting on a crash):
/// [`BENCH_ROUNDS`] interleaved rounds of the bridge loop and the two pure-Python loops.
pub fn bench_bridge(
    py_env: &PythonEnv,
    cfg: &HighwayConfig,
    seed: u64,
    frames: usize,
) -> Result<BridgeBench> {
    cfg.validate()?;
    let frames = frames.max(1);
    Python::attach(|py| {
        let bridge = Bridge::make(py, py_env, cfg, seed)?;
        let py_bench = |policy_frequency: Option<u32>, n: usize| -> Result<f64> {
            let config = cfg
                .py_config(py)
                .map_err(|e| anyhow!("highway-env config: {e}"))?;
            let r = bridge.call(
                "bench_pure_python",
                (cfg.env_id.as_str(), config, seed, n, policy_frequency),
            )?;
            let r = r
                .cast::<PyDict>()
                .map_err(|e| anyhow!("bench_pure_python: {e}"))?;
            let steps: f64 = get(r, "steps")?;
            let secs: f64 = get(r, "seconds")?;
            Ok(steps / secs)
        };
        let ratio = cfg.simulation_frequency as f64 / cfg.policy_frequency as f64;
        let policy_steps = ((frames as f64 / ratio).round() as usize).max(1);
        let (mut bridge_rate, mut py_rate, mut py_policy_rate) = (0.0_f64, 0.0_f64, 0.0_f64);
        for _ in 0..BENCH_ROUNDS {
            bridge.reset(seed)?;
            let start = Instant::now();
            for k in 1..=frames {
                let f = bridge.step(0.0, 0.0, cfg.frame_time_us(k))?;
                if f.crashed {
                    bridge.reset(seed)?;
                }
            }
            bridge_rate = bridge_rate.max(frames as f64 / start.elapsed().as_secs_f64());
            py_rate = py_rate.max(py_bench(None, frames)?);
            py_policy_rate =
                py_policy_rate.max(py_bench(Some(cfg.policy_frequency), policy_steps)?);
        }
        bridge.close();
        Ok(BridgeBench {
            env_id: cfg.env_id.clone(),
            frames,
            bridge_frames_per_s: bridge_rate,
            python_frames_per_s: py_rate,
            python_policy_steps_per_s: py_policy_rate,
            bridge_policy_steps_per_s: bridge_rate / ratio,
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn highway_action_scaling_both_ways_and_clipping() {
        let a = Actuation {
            accel: 2.5,
            steer: FRAC_PI_4 / 2.0,
        };
        assert_eq!(action_to_normalized(a), (0.5, 0.5));
        assert_eq!(normalized_to_action(0.5, 0.5), a);
        assert_eq!(
            action_to_normalized(Actuation {
                accel: -5.0,
                steer: -FRAC_PI_4
            }),
            (-1.0, -1.0)
        );
        // Clipping at ±1 both ways.
        assert_eq!(
            action_to_normalized(Actuation {
                accel: 12.0,
                steer: -3.0
            }),
            (1.0, -1.0)
        );
        assert_eq!(
            normalized_to_action(-7.0, 2.0),
            Actuation {
                accel: -5.0,
                steer: FRAC_PI_4
            }
        );
        // Non-finite → 0.
        assert_eq!(
            action_to_normalized(Actuation {
                accel: f64::NAN,
                steer: f64::INFINITY
            }),
            (0.0, 0.0)
        );
        assert_eq!(
            normalized_to_action(f64::NAN, f64::NEG_INFINITY),
            Actuation::default()
        );
        // Round trip inside the range.
        for (acc, st) in [(0.0, 0.0), (-4.9, 0.7), (1.234, -0.3)] {
            let (x, y) = action_to_normalized(Actuation {
                accel: acc,
                steer: st,
            });
            let b = normalized_to_action(x, y);
            assert!(
                (b.accel - acc).abs() < 1e-12 && (b.steer - st).abs() < 1e-12,
                "{b:?}"
            );
        }
    }

    #[test]
    fn highway_config_defaults_and_validation() {
        let c: HighwayConfig = toml::from_str("").unwrap();
        assert_eq!(c, HighwayConfig::default());
        c.validate().unwrap();
        assert_eq!(c.n_frames(), 200);
        assert!(toml::from_str::<HighwayConfig>("lanes = 3").is_err());
        let c: HighwayConfig =
            toml::from_str("env_id = \"roundabout-v0\"\nsimulation_frequency = 15\nseeds = [4]")
                .unwrap();
        c.validate().unwrap();
        assert_eq!(c.frame_time_us(1), 66_667);
        assert_eq!(c.frame_time_us(3), 200_000);
        let bad = |f: &dyn Fn(&mut HighwayConfig)| {
            let mut c = HighwayConfig::default();
            f(&mut c);
            c.validate().unwrap_err().to_string()
        };
        assert!(bad(&|c| c.env_id = "racetrack-v0".into()).contains("highway-fast-v0"));
        assert!(bad(&|c| c.simulation_frequency = 5).contains("10 or 15"));
        assert!(bad(&|c| c.policy_frequency = 0).contains("policy_frequency"));
        assert!(bad(&|c| c.policy_frequency = 11).contains("policy_frequency"));
        assert!(bad(&|c| c.lanes_count = 0).contains("lanes_count"));
        assert!(bad(&|c| c.duration_s = f64::NAN).contains("duration_s"));
        assert!(bad(&|c| c.seeds.clear()).contains("seeds"));
    }

    fn frame(t_us: i64, x: f64, crashed: bool) -> SimFrame {
        SimFrame {
            t_us,
            pose: Pose2::new(x, 0.0, 0.0),
            speed: 20.0,
            crashed,
            on_road: true,
            lane_offset: 0.0,
            lane_heading: 0.0,
            neighbours: vec![Neighbour {
                id: 3,
                pose: Pose2::new(x + 10.0, 4.0, 0.0),
                speed: 20.0,
                length: 5.0,
                width: 2.0,
            }],
        }
    }

    #[test]
    fn highway_resampling_15hz_to_10hz() {
        let cfg = HighwayConfig {
            simulation_frequency: 15,
            ..HighwayConfig::default()
        };
        // 20 m/s for 1 s at 15 Hz.
        let frames: Vec<SimFrame> = (0..=15)
            .map(|k| {
                frame(
                    cfg.frame_time_us(k),
                    20.0 * cfg.frame_time_us(k) as f64 * 1e-6,
                    false,
                )
            })
            .collect();
        let log = expert_log(&cfg, 7, &frames);
        assert_eq!(log.name, "highway-highway-fast-v0-seed7");
        assert_eq!(log.ego.len(), 11);
        assert_eq!(log.keyframes, vec![0, 5, 10]);
        for e in &log.ego {
            assert!(
                (e.pose.x - 20.0 * e.t_us as f64 * 1e-6).abs() < 1e-9,
                "{e:?}"
            );
            assert!((e.speed - 20.0).abs() < 1e-6, "{e:?}");
        }
        assert_eq!(log.agents.len(), 1);
        assert_eq!(log.agents[0].size, [2.0, 5.0, AGENT_HEIGHT_M]);
        assert_eq!(
            log.agents[0]
                .poses
                .iter()
                .map(|p| p.t_us)
                .collect::<Vec<_>>(),
            vec![0, 500_000, 1_000_000]
        );
    }

    #[test]
    fn highway_history_differences_and_synthetic_past() {
        let f0 = frame(0, 100.0, false);
        let mut h = synthetic_past(&f0, SIM_DT_US);
        assert!(h.first().unwrap().0 <= -(N_HIST as i64) * DT_WP_US);
        h.push((0, f0.pose));
        let (v, a, w) = backward_differences(&h);
        assert!(
            (v - 20.0).abs() < 1e-9 && a.abs() < 1e-6 && w.abs() < 1e-12,
            "{v} {a} {w}"
        );
        assert_eq!(crate::sim::env::history_at(&h, -2_000_000), [60.0, 0.0]);
        assert_eq!(crate::sim::env::history_at(&h, -50_000), [99.0, 0.0]);
    }
}
