//! The pyo3 bridge to `python/sim_eval_highway.py`: one environment, its frames read back as
//! plain values, and interpolation between frames.

use std::time::Instant;

use anyhow::{Result, anyhow, bail};
use pyo3::call::PyCallArgs;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyModule};
use serde::{Deserialize, Serialize};

use super::{BRIDGE_MODULE, HighwayConfig};
use crate::data::types::{Pose2, lerp_pose, wrap_angle};
use crate::observation::{DT_WP_US, N_FUT};
use crate::sim::trace::SIM_DT_US;
use crate::util::python::{PythonEnv, import};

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

/// One sample of the IDM/MOBIL expert's look-ahead from the current frame
/// ([`Bridge::expert_states`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExpertSample {
    /// Time after the queried frame, µs.
    pub dt_us: i64,
    /// The expert ego's box centre and heading (wrapped), highway-env's world frame (the
    /// frame of [`SimFrame::pose`]).
    pub pose: Pose2,
    pub speed: f64,
    /// Lateral offset from the closest lane's centre line (left positive), m.
    pub lane_offset: f64,
    pub crashed: bool,
}

/// Longest look-ahead [`Bridge::expert_states`] accepts, s (`EXPERT_MAX_HORIZON_S` in the
/// bridge module, which checks it).
pub const EXPERT_MAX_HORIZON_S: f64 = 60.0;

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
pub struct Bridge<'py> {
    module: Bound<'py, PyModule>,
    handle: Bound<'py, PyAny>,
}

impl<'py> Bridge<'py> {
    pub fn make(py: Python<'py>, env: &PythonEnv, cfg: &HighwayConfig, seed: u64) -> Result<Self> {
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

    /// The bridge's Python handle of this environment (for calling other bridge functions
    /// through [`Bridge::call`]).
    pub fn handle(&self) -> &Bound<'py, PyAny> {
        &self.handle
    }

    pub fn call(&self, name: &str, args: impl PyCallArgs<'py>) -> Result<Bound<'py, PyAny>> {
        self.module
            .call_method1(name, args)
            .map_err(|e| anyhow!("highway-env bridge {name}() failed: {e}"))
    }

    pub fn reset(&self, seed: u64) -> Result<SimFrame> {
        parse_frame(&self.call("reset", (&self.handle, seed))?, 0)
    }

    pub fn use_idm_expert(&self) -> Result<SimFrame> {
        parse_frame(&self.call("use_idm_expert", (&self.handle,))?, 0)
    }

    pub fn step(&self, accel_norm: f64, steer_norm: f64, t_us: i64) -> Result<SimFrame> {
        parse_frame(
            &self.call("step", (&self.handle, accel_norm, steer_norm))?,
            t_us,
        )
    }

    /// The current frame read again (changes nothing), stamped `t_us`.
    pub fn state(&self, t_us: i64) -> Result<SimFrame> {
        parse_frame(&self.call("state", (&self.handle,))?, t_us)
    }

    /// What the IDM/MOBIL expert would do from the current frame, whoever drives the ego:
    /// on a deep copy of the road (vehicles, objects, random generator) the ego is replaced
    /// by a fresh `IDMVehicle` in its state (position, heading, speed) and the copy is
    /// stepped frame by frame as the expert run's `env.step` steps it, for `horizon_s` (bit
    /// for bit the answer of the whole-environment copy stepped with `env.step`,
    /// `expert_plan_reference` in the Python bridge, at about half the cost); the samples are at `every_s`, 2 `every_s`, … `horizon_s` after now
    /// (between two frames, their linear interpolation). The environment, its random
    /// generators and the bridge's bookkeeping are left as they were, so querying does
    /// not change the episode. `horizon_s` must be in (0, [`EXPERT_MAX_HORIZON_S`]] and a
    /// whole multiple of `every_s` > 0; the error names the bad value.
    pub fn expert_states(&self, horizon_s: f64, every_s: f64) -> Result<Vec<ExpertSample>> {
        let r = self.call("expert_plan", (&self.handle, horizon_s, every_s))?;
        let list = r
            .cast::<pyo3::types::PyList>()
            .map_err(|e| anyhow!("highway-env expert_plan returned a non-list: {e}"))?;
        let mut out = Vec::with_capacity(list.len());
        for (j, item) in list.iter().enumerate() {
            let d = item
                .cast::<PyDict>()
                .map_err(|e| anyhow!("highway-env expert_plan sample {j} is not a dict: {e}"))?;
            let t: f64 = get(d, "t")?;
            let want = (j + 1) as f64 * every_s;
            if (t - want).abs() > 1e-9 * want.max(1.0) {
                bail!(
                    "highway-env expert_plan sample {j} is at {t} s, expected {want} s (every_s {every_s})"
                );
            }
            let s = ExpertSample {
                dt_us: (t * 1e6).round() as i64,
                pose: Pose2::new(get(d, "x")?, get(d, "y")?, wrap_angle(get(d, "heading")?)),
                speed: get(d, "speed")?,
                lane_offset: get(d, "lane_offset")?,
                crashed: get(d, "crashed")?,
            };
            if !(s.pose.x.is_finite()
                && s.pose.y.is_finite()
                && s.pose.yaw.is_finite()
                && s.speed.is_finite()
                && s.lane_offset.is_finite())
            {
                bail!(
                    "highway-env expert_plan returned a non-finite state at +{t} s: {:?}, speed {}, lane offset {}",
                    s.pose,
                    s.speed,
                    s.lane_offset
                );
            }
            out.push(s);
        }
        let n = (horizon_s / every_s).round();
        if out.len() as f64 != n {
            bail!(
                "highway-env expert_plan returned {} samples for horizon_s {horizon_s} and every_s {every_s}, expected {n}",
                out.len()
            );
        }
        Ok(out)
    }

    /// The expert's positions (x, y) at `every_s`, … `horizon_s` after now, world frame
    /// (see [`Bridge::expert_states`]).
    pub fn expert_plan(&self, horizon_s: f64, every_s: f64) -> Result<Vec<[f64; 2]>> {
        Ok(self
            .expert_states(horizon_s, every_s)?
            .iter()
            .map(|s| s.pose.xy())
            .collect())
    }

    /// The expert's [`N_FUT`] positions at the protocol's spacing ([`DT_WP_US`]: 0.5, 1.0,
    /// … 3.0 s after now), world frame: the label of the current state.
    pub fn expert_waypoints(&self) -> Result<[[f64; 2]; N_FUT]> {
        let every_s = DT_WP_US as f64 * 1e-6;
        let v = self.expert_plan(N_FUT as f64 * every_s, every_s)?;
        v.try_into().map_err(|v: Vec<[f64; 2]>| {
            anyhow!(
                "highway-env expert_plan returned {} waypoints, expected {N_FUT}",
                v.len()
            )
        })
    }

    /// A hash of every random generator the episode could draw from (the env's, the
    /// road's, the action space's, numpy's global one and Python's `random`).
    pub fn rng_fingerprint(&self) -> Result<String> {
        self.call("rng_fingerprint", (&self.handle,))?
            .extract()
            .map_err(|e| anyhow!("highway-env rng_fingerprint: {e}"))
    }

    pub fn lanes(&self) -> Result<Vec<Vec<[f64; 2]>>> {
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

    pub fn close(&self) {
        // Closing only frees the viewer (none headless); its failure changes nothing.
        let _ = self.call("close", (&self.handle,));
    }
}

/// Index of the last frame at or before `t` (frames sorted, `frames[0].t_us` ≤ `t`).
pub(crate) fn frame_at_or_before(frames: &[SimFrame], t: i64) -> usize {
    frames.partition_point(|f| f.t_us <= t).saturating_sub(1)
}

/// Interpolation position of `t` among the frames: (i, s) with t between frames i and i+1.
pub(crate) fn bracket(frames: &[SimFrame], t: i64) -> (usize, f64) {
    let i = frame_at_or_before(frames, t);
    if i + 1 >= frames.len() || frames[i].t_us >= t {
        return (i, 0.0);
    }
    let (a, b) = (frames[i].t_us, frames[i + 1].t_us);
    (i, (t - a) as f64 / (b - a) as f64)
}

/// 10 Hz times covered by the frames: 0, 0.1 s, … up to the last frame.
pub(crate) fn ticks(frames: &[SimFrame]) -> Vec<i64> {
    let last = frames.last().map_or(0, |f| f.t_us);
    (0..=last / SIM_DT_US).map(|j| j * SIM_DT_US).collect()
}

/// Ego pose and speed at `t`, interpolated between frames.
pub(crate) fn ego_at(frames: &[SimFrame], t: i64) -> (Pose2, f64) {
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
pub(crate) fn neighbours_at(frames: &[SimFrame], t: i64) -> Vec<Neighbour> {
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
            bridge_rate = bridge_rate.max(bridge_frames_per_s(&bridge, cfg, seed, frames)?);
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

/// One timed round of [`bench_bridge`]'s bridge loop: `frames` frames from a reset, in
/// frames per second.
fn bridge_frames_per_s(
    bridge: &Bridge,
    cfg: &HighwayConfig,
    seed: u64,
    frames: usize,
) -> Result<f64> {
    bridge.reset(seed)?;
    let start = Instant::now();
    for k in 1..=frames {
        let f = bridge.step(0.0, 0.0, cfg.frame_time_us(k))?;
        if f.crashed {
            bridge.reset(seed)?;
        }
    }
    Ok(frames as f64 / start.elapsed().as_secs_f64())
}

/// highway-env's bridge rate interleaved with a Rust rate, round by round: per round, one
/// timed round of [`bench_bridge`]'s bridge loop (`frames` frames), then `rust()` (which
/// returns its own rate), so that both sides have rounds over the same stretch of time (the
/// machine's speed drifts over minutes). Returns `[bridge frames/s, rust's rate]` per round.
pub fn bench_bridge_paired(
    py_env: &PythonEnv,
    cfg: &HighwayConfig,
    seed: u64,
    frames: usize,
    rounds: usize,
    mut rust: impl FnMut() -> Result<f64>,
) -> Result<Vec<[f64; 2]>> {
    cfg.validate()?;
    let frames = frames.max(1);
    Python::attach(|py| {
        let bridge = Bridge::make(py, py_env, cfg, seed)?;
        // One untimed round warms the env.
        bridge_frames_per_s(&bridge, cfg, seed, frames)?;
        let out = (0..rounds)
            .map(|_| Ok([bridge_frames_per_s(&bridge, cfg, seed, frames)?, rust()?]))
            .collect::<Result<Vec<_>>>();
        bridge.close();
        out
    })
}

/// A frame at `x` on a straight road with one neighbour 10 m ahead in the next lane (tests).
#[cfg(test)]
pub(crate) fn test_frame(t_us: i64, x: f64, crashed: bool) -> SimFrame {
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
