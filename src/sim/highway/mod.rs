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

pub mod bridge;
pub mod demos;
mod episode;

use std::f64::consts::FRAC_PI_4;

use anyhow::{Result, bail};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use serde::{Deserialize, Serialize};

use crate::observation::DT_WP_US;
use crate::sim::control::{Controller, ControllerParams};
use crate::sim::dynamics::Actuation;

pub use bridge::{
    Bridge, BridgeBench, EXPERT_MAX_HORIZON_S, ExpertSample, Neighbour, SimFrame, bench_bridge,
    bench_bridge_paired,
};
pub use demos::collect_demos;
pub use episode::{HighwayEnv, HighwayEpisode, rollout_trace, run_episode, run_episode_mixed};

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

/// The episode name of a seed.
pub fn episode_name(cfg: &HighwayConfig, seed: u64) -> String {
    format!("highway-{}-seed{}", cfg.env_id, seed)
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
}
