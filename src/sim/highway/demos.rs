//! IDM/MOBIL expert runs as [`DrivingLog`]s: the reference of every highway-env episode, and
//! the demonstrations `sim-eval train --source highway-env` learns from.

use anyhow::{Context, Result};
use pyo3::prelude::*;

use super::bridge::{Bridge, SimFrame, ego_at, neighbours_at, ticks};
use super::{AGENT_HEIGHT_M, HighwayConfig, KEYFRAME_US, episode_name};
use crate::data::types::{AgentClass, AgentPose, AgentTrack, DrivingLog, Pose2, derive_ego_states};
use crate::util::python::PythonEnv;

/// Run the IDM/MOBIL expert for one seed: frames at the simulation rate, up to the end or
/// the expert's crash.
pub(crate) fn expert_frames(
    bridge: &Bridge<'_>,
    cfg: &HighwayConfig,
    seed: u64,
) -> Result<Vec<SimFrame>> {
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

/// Agent tracks of the other vehicles, sampled at `times`.
pub(crate) fn agent_tracks(frames: &[SimFrame], times: &[i64]) -> Vec<AgentTrack> {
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

/// Expert frames → a [`DrivingLog`]: ego at 10 Hz, keyframes every 0.5 s, agents at the keyframes.
pub(crate) fn expert_log(cfg: &HighwayConfig, seed: u64, frames: &[SimFrame]) -> DrivingLog {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::highway::bridge::test_frame;

    #[test]
    fn highway_resampling_15hz_to_10hz() {
        let cfg = HighwayConfig {
            simulation_frequency: 15,
            ..HighwayConfig::default()
        };
        // 20 m/s for 1 s at 15 Hz.
        let frames: Vec<SimFrame> = (0..=15)
            .map(|k| {
                test_frame(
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
}
