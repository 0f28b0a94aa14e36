//! IDM/MOBIL expert runs as [`DrivingLog`]s: the reference of every highway-env episode, and
//! the demonstrations `sim-eval train --source highway-env` learns from.

use anyhow::{Context, Result};
use pyo3::prelude::*;

use super::bridge::{Bridge, SimFrame, ego_at, neighbours_at, ticks};
use super::{AGENT_HEIGHT_M, HighwayConfig, KEYFRAME_US, episode_name};
use crate::data::types::{AgentClass, AgentPose, AgentTrack, DrivingLog, Pose2, derive_ego_states};
use crate::map::lanes::{Lane, LaneMap, RoadLine};
use crate::util::python::PythonEnv;

/// highway-env's lane width (`AbstractLane.DEFAULT_WIDTH`), m.
pub const HIGHWAY_LANE_WIDTH: f64 = 4.0;

/// The road of highway-env as a [`LaneMap`]: its lane centre lines, each `width` wide
/// (highway-env's is [`HIGHWAY_LANE_WIDTH`]), and as road edges the lane borders with no
/// lane beyond them (each border is offset half a lane width; it is an edge when a point
/// 0.1 m past its middle is on no lane's surface).
pub fn highway_lane_map(centrelines: &[Vec<[f64; 2]>], width: f64) -> Result<LaneMap> {
    let lanes: Vec<Lane> = centrelines
        .iter()
        .enumerate()
        .map(|(i, c)| Lane {
            id: i.to_string(),
            kind: "highway-env lane".into(),
            centreline: c.clone(),
            width: Some(width),
        })
        .collect();
    let surface = LaneMap::from_lanes(lanes.clone(), Vec::new())?;
    let mut edges = Vec::new();
    for (i, c) in centrelines.iter().enumerate() {
        for side in [1.0, -1.0] {
            let border = offset_polyline(c, side * 0.5 * width);
            let beyond = offset_polyline(c, side * (0.5 * width + 0.1));
            let Some(mid) = polyline_middle(&beyond) else {
                continue;
            };
            if !surface.on_surface(mid) {
                edges.push(RoadLine {
                    id: format!("{i}-{}", if side > 0.0 { "left" } else { "right" }),
                    kind: "ROAD_EDGE_BOUNDARY".into(),
                    points: border,
                });
            }
        }
    }
    LaneMap::from_lanes(lanes, edges)
}

/// `pts` offset by `d` to the left (right for `d < 0`), vertex normals from the adjacent
/// segments.
fn offset_polyline(pts: &[[f64; 2]], d: f64) -> Vec<[f64; 2]> {
    let n = pts.len();
    (0..n)
        .map(|i| {
            let (a, b) = (pts[i.saturating_sub(1)], pts[(i + 1).min(n - 1)]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let l = dx.hypot(dy).max(1e-12);
            [pts[i][0] - dy / l * d, pts[i][1] + dx / l * d]
        })
        .collect()
}

/// The point halfway along a polyline by arc length.
fn polyline_middle(pts: &[[f64; 2]]) -> Option<[f64; 2]> {
    let r = crate::map::Route::new(pts)?;
    Some(r.point_at(0.5 * r.length()))
}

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

/// Expert frames → a [`DrivingLog`]: ego at 10 Hz, keyframes every 0.5 s, agents at the
/// keyframes, and the road's `lanes`.
pub(crate) fn expert_log(
    cfg: &HighwayConfig,
    seed: u64,
    frames: &[SimFrame],
    lanes: &std::sync::Arc<LaneMap>,
) -> DrivingLog {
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
        lanes: Some(lanes.clone()),
        source: crate::data::types::LogSource::HighwayEnv,
    }
}

/// IDM/MOBIL expert demonstrations: `episodes` episodes with seeds `seed`, `seed + 1`, …,
/// each a [`DrivingLog`] named `highway-<env_id>-seed<k>` (ego at 10 Hz, keyframes every
/// 0.5 s, the other vehicles as [`AgentTrack`]s of class Vehicle and size
/// `[width, length, 1.5]` at the keyframes, the road's lanes ([`highway_lane_map`]), no
/// polygon map). `cfg.seeds` is not used.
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
            let lanes =
                std::sync::Arc::new(highway_lane_map(&bridge.lanes()?, HIGHWAY_LANE_WIDTH)?);
            logs.push(expert_log(cfg, s, &frames, &lanes));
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
        let lanes = std::sync::Arc::new(LaneMap::default());
        let log = expert_log(&cfg, 7, &frames, &lanes);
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
    fn highway_road_edges_are_the_outer_lane_borders() {
        // Three straight lanes at y = 0, 4, 8: the road spans y ∈ [−2, 10].
        let c: Vec<Vec<[f64; 2]>> = (0..3)
            .map(|k| vec![[0.0, 4.0 * k as f64], [500.0, 4.0 * k as f64]])
            .collect();
        let map = highway_lane_map(&c, HIGHWAY_LANE_WIDTH).unwrap();
        let mut edges: Vec<f64> = map
            .road_lines()
            .iter()
            .map(|r| {
                assert_eq!(r.kind, "ROAD_EDGE_BOUNDARY");
                r.points[0][1]
            })
            .collect();
        edges.sort_by(f64::total_cmp);
        assert_eq!(edges, vec![-2.0, 10.0]);
        // From the middle lane: 6 m to the left edge, 6 m to the right edge, capped ahead.
        let o = [100.0, 4.0];
        assert!((map.ray_boundary(o, [0.0, 1.0], 30.0) - 6.0).abs() < 1e-9);
        assert!((map.ray_boundary(o, [0.0, -1.0], 30.0) - 6.0).abs() < 1e-9);
        assert_eq!(map.ray_boundary(o, [1.0, 0.0], 30.0), 30.0);
    }
}
