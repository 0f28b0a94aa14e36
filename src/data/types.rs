//! Driving logs and the plain data types every later stage reads: ego states, agent tracks,
//! the log with its road geometry (from `map`). Poses and angles come from `util::geometry`.

use serde::{Deserialize, Serialize};

pub use crate::util::geometry::{Pose2, lerp_pose, wrap_angle};
use std::sync::Arc;

use crate::map::DrivableArea;
use crate::map::lanes::LaneMap;
use crate::util::search::partition_slice_by_time;

/// Ego footprint of the nuScenes car (Renault Zoe), metres.
pub const EGO_LENGTH: f64 = 4.084;
/// Ego footprint width, metres.
pub const EGO_WIDTH: f64 = 1.730;
/// Half the ego box's diagonal, `0.5 · EGO_LENGTH.hypot(EGO_WIDTH)` (a test checks the
/// bits), metres: how far the box reaches from its centre.
pub const EGO_REACH: f64 = 2.2176539405416706;
/// Ego wheelbase, metres.
pub const EGO_WHEELBASE: f64 = 2.588;

/// Attribution carried by every output derived from nuScenes.
pub const NUSCENES_ATTRIBUTION: &str = "nuScenes, Motional, CC BY-NC-SA 4.0";

/// Microseconds per second.
pub const US_PER_S: f64 = 1e6;

/// One ego sample of a log: time and pose, plus finite-difference derivatives over time.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EgoState {
    /// Timestamp in microseconds.
    pub t_us: i64,
    pub pose: Pose2,
    /// Speed along the path, m/s (finite differences over time, never indices).
    pub speed: f64,
    /// Longitudinal acceleration, m/s².
    pub accel: f64,
    /// Yaw rate, rad/s.
    pub yaw_rate: f64,
}

/// Coarse agent class used by collision metrics and `--agents vehicles`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AgentClass {
    Vehicle,
    Pedestrian,
    Cyclist,
    /// Barriers, cones, debris, animals…: not counted as collision partners.
    Other,
}

impl AgentClass {
    /// Map a nuScenes category name (e.g. `vehicle.car`, `human.pedestrian.adult`) to a class.
    pub fn from_nuscenes_category(name: &str) -> Self {
        if name.starts_with("vehicle.bicycle") || name.starts_with("vehicle.motorcycle") {
            AgentClass::Cyclist
        } else if name.starts_with("vehicle.") {
            AgentClass::Vehicle
        } else if name.starts_with("human.pedestrian") {
            AgentClass::Pedestrian
        } else {
            AgentClass::Other
        }
    }
    /// Vehicles, pedestrians and cyclists count for collisions.
    pub fn is_collision_partner(&self) -> bool {
        !matches!(self, AgentClass::Other)
    }
}

/// An agent pose at one annotated time.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentPose {
    pub t_us: i64,
    pub pose: Pose2,
}

/// An annotated agent (one nuScenes instance).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentTrack {
    /// Instance token (nuScenes) or track id (ScenarioNet).
    pub id: String,
    /// Dataset category name, e.g. `vehicle.car`.
    pub category: String,
    pub class: AgentClass,
    /// Box size `[width, length, height]`, metres.
    pub size: [f64; 3],
    /// Annotated poses, sorted by time (2 Hz keyframes for nuScenes).
    pub poses: Vec<AgentPose>,
}

/// Largest gap between two annotations that is still interpolated across (µs).
pub const MAX_INTERP_GAP_US: i64 = 1_100_000;

impl AgentTrack {
    /// Pose at time `t_us`, linearly interpolated between the two surrounding annotations
    /// (yaw by the shortest arc). `None` outside the annotated span or across a gap longer
    /// than [`MAX_INTERP_GAP_US`].
    pub fn pose_at(&self, t_us: i64) -> Option<Pose2> {
        let i = partition_slice_by_time(&self.poses, |p| p.t_us, t_us, |ti| ti < t_us);
        if i < self.poses.len() && self.poses[i].t_us == t_us {
            return Some(self.poses[i].pose);
        }
        if i == 0 || i == self.poses.len() {
            return None;
        }
        let (a, b) = (&self.poses[i - 1], &self.poses[i]);
        if b.t_us - a.t_us > MAX_INTERP_GAP_US {
            return None;
        }
        let s = (t_us - a.t_us) as f64 / (b.t_us - a.t_us) as f64;
        Some(lerp_pose(&a.pose, &b.pose, s))
    }
}

/// One driving log (a nuScenes scene, or a ScenarioNet scenario): the expert ego track,
/// its keyframes, the annotated agents and the road geometry.
#[derive(Clone, Debug)]
pub struct DrivingLog {
    /// Scene name, e.g. `scene-0103`.
    pub name: String,
    /// Scene token (nuScenes) or scenario id.
    pub token: String,
    /// Map location, e.g. `boston-seaport`.
    pub location: String,
    /// Ego states at every ego pose, sorted by time.
    pub ego: Vec<EgoState>,
    /// Indices into `ego` of the keyframes (2 Hz samples), sorted.
    pub keyframes: Vec<usize>,
    /// Annotated agents.
    pub agents: Vec<AgentTrack>,
    /// The location's drivable area, when the map file is present.
    pub map: Option<Arc<DrivableArea>>,
    /// Lane centre lines (ScenarioNet and highway-env sources, which have no drivable-area
    /// polygon).
    pub lanes: Option<Arc<LaneMap>>,
    /// Where the log comes from (decides how a route is read from it).
    pub source: LogSource,
}

/// The kind of source a log comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LogSource {
    /// The nuScenes tables: ego poses, annotations, drivable-area polygons.
    Nuscenes,
    /// A ScenarioNet scenario: tracks and lane centre lines.
    ScenarioNet,
    /// An IDM/MOBIL expert run in highway-env: its lanes and the other vehicles.
    HighwayEnv,
}

impl DrivingLog {
    /// Ego pose interpolated at `t_us` between the surrounding ego samples. `None` outside the log.
    pub fn ego_pose_at(&self, t_us: i64) -> Option<Pose2> {
        let ego = &self.ego;
        let i = partition_slice_by_time(ego, |e| e.t_us, t_us, |ti| ti < t_us);
        if i < ego.len() && ego[i].t_us == t_us {
            return Some(ego[i].pose);
        }
        if i == 0 || i == ego.len() {
            return None;
        }
        let (a, b) = (&ego[i - 1], &ego[i]);
        let s = (t_us - a.t_us) as f64 / (b.t_us - a.t_us) as f64;
        Some(lerp_pose(&a.pose, &b.pose, s))
    }

    /// Full ego state interpolated at `t_us` (pose and derivatives). `None` outside the log.
    pub fn ego_state_at(&self, t_us: i64) -> Option<EgoState> {
        let ego = &self.ego;
        let i = partition_slice_by_time(ego, |e| e.t_us, t_us, |ti| ti < t_us);
        if i < ego.len() && ego[i].t_us == t_us {
            return Some(ego[i]);
        }
        if i == 0 || i == ego.len() {
            return None;
        }
        let (a, b) = (&ego[i - 1], &ego[i]);
        let s = (t_us - a.t_us) as f64 / (b.t_us - a.t_us) as f64;
        Some(EgoState {
            t_us,
            pose: lerp_pose(&a.pose, &b.pose, s),
            speed: a.speed + (b.speed - a.speed) * s,
            accel: a.accel + (b.accel - a.accel) * s,
            yaw_rate: a.yaw_rate + (b.yaw_rate - a.yaw_rate) * s,
        })
    }

    /// Ego pose at `t_us` with `t_us` clamped to the log's span (the first or last pose
    /// outside it; the default pose for a log without ego samples).
    pub fn pose_clamped(&self, t_us: i64) -> Pose2 {
        let (first, last) = self.time_span();
        self.ego_pose_at(t_us.clamp(first, last))
            .unwrap_or_default()
    }

    /// Ego pose at `t_us`; past the log's end, the last pose carried on along its heading at
    /// the last speed (constant velocity), before its start the first pose.
    pub fn pose_extrapolated(&self, t_us: i64) -> Pose2 {
        let Some(last) = self.ego.last() else {
            return Pose2::default();
        };
        if t_us <= last.t_us {
            return self.pose_clamped(t_us);
        }
        let d = last.speed.max(0.0) * (t_us - last.t_us) as f64 / US_PER_S;
        let p = last.pose;
        Pose2::new(p.x + d * p.yaw.cos(), p.y + d * p.yaw.sin(), p.yaw)
    }

    /// Time of the first and last ego sample, µs.
    pub fn time_span(&self) -> (i64, i64) {
        (
            self.ego.first().map_or(0, |e| e.t_us),
            self.ego.last().map_or(0, |e| e.t_us),
        )
    }
}

/// Fill speed, longitudinal acceleration and yaw rate of a time-sorted pose sequence by
/// finite differences over time (central where possible, one-sided at the ends).
/// Speed is signed by the motion direction relative to the heading.
pub fn derive_ego_states(samples: &[(i64, Pose2)]) -> Vec<EgoState> {
    let n = samples.len();
    // Time differences from the integer microseconds, so absolute epoch times (~1.5e9 s)
    // cost no precision.
    let dt = |a: usize, b: usize| (samples[b].0 - samples[a].0) as f64 / US_PER_S;
    let diff_idx = |i: usize| -> (usize, usize) {
        if n < 2 {
            (0, 0)
        } else if i == 0 {
            (0, 1)
        } else if i == n - 1 {
            (n - 2, n - 1)
        } else {
            (i - 1, i + 1)
        }
    };
    let mut speed = vec![0.0; n];
    let mut yaw_rate = vec![0.0; n];
    for i in 0..n {
        let (a, b) = diff_idx(i);
        if a == b {
            continue;
        }
        let dt = dt(a, b);
        let (pa, pb) = (&samples[a].1, &samples[b].1);
        let (dx, dy) = (pb.x - pa.x, pb.y - pa.y);
        let yaw = samples[i].1.yaw;
        // Project the displacement on the heading: negative when reversing.
        let along = dx * yaw.cos() + dy * yaw.sin();
        let dist = (dx * dx + dy * dy).sqrt();
        speed[i] = if along >= 0.0 { dist / dt } else { -dist / dt };
        yaw_rate[i] = wrap_angle(pb.yaw - pa.yaw) / dt;
    }
    let mut accel = vec![0.0; n];
    for i in 0..n {
        let (a, b) = diff_idx(i);
        if a == b {
            continue;
        }
        accel[i] = (speed[b] - speed[a]) / dt(a, b);
    }
    (0..n)
        .map(|i| EgoState {
            t_us: samples[i].0,
            pose: samples[i].1,
            speed: speed[i],
            accel: accel[i],
            yaw_rate: yaw_rate[i],
        })
        .collect()
}

/// Yaw (rad) of a unit quaternion `[w, x, y, z]` about the z axis.
pub fn quaternion_yaw(q: [f64; 4]) -> f64 {
    let [w, x, y, z] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn past_its_end_a_log_carries_on_at_its_last_velocity() {
        // 5 m/s heading 90° (north), samples at 0 … 1 s.
        let samples: Vec<(i64, Pose2)> = (0..=10)
            .map(|k| {
                (
                    k * 100_000,
                    Pose2::new(0.0, 0.5 * k as f64, std::f64::consts::FRAC_PI_2),
                )
            })
            .collect();
        let log = DrivingLog {
            name: "t".into(),
            token: String::new(),
            location: String::new(),
            ego: derive_ego_states(&samples),
            keyframes: Vec::new(),
            agents: Vec::new(),
            map: None,
            lanes: None,
            source: LogSource::Nuscenes,
        };
        let p = log.pose_extrapolated(3_000_000);
        assert!(p.x.abs() < 1e-9 && (p.y - 15.0).abs() < 1e-9, "{p:?}");
        assert_eq!(log.pose_extrapolated(500_000), log.pose_clamped(500_000));
        assert_eq!(log.pose_extrapolated(-1), log.pose_clamped(0));
        // Clamping would have stopped it at the last pose.
        assert!((log.pose_clamped(3_000_000).y - 5.0).abs() < 1e-9);
    }

    #[test]
    fn ego_reach_is_half_the_diagonal_bit_for_bit() {
        assert_eq!(
            EGO_REACH.to_bits(),
            (0.5 * EGO_LENGTH.hypot(EGO_WIDTH)).to_bits()
        );
    }
}
