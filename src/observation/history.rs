//! Pose histories an observation reads its past positions from: a driving log's own ego
//! track, an annotated agent's track, or a simulated ego's sampled history.

use crate::data::types::{AgentTrack, DrivingLog, Pose2, lerp_pose};

/// A pose track over time (world frame).
pub trait PoseHistory {
    /// The pose at `t_us`, or `None` where the track does not define one.
    fn pose_at(&self, t_us: i64) -> Option<Pose2>;
    /// The position at `t_us`.
    fn position_at(&self, t_us: i64) -> Option<[f64; 2]> {
        self.pose_at(t_us).map(|p| p.xy())
    }
}

/// The log's ego track, interpolated between its samples; `None` outside the log.
impl PoseHistory for DrivingLog {
    fn pose_at(&self, t_us: i64) -> Option<Pose2> {
        self.ego_pose_at(t_us)
    }
}

/// An annotated agent's track (see [`AgentTrack::pose_at`]).
impl PoseHistory for AgentTrack {
    fn pose_at(&self, t_us: i64) -> Option<Pose2> {
        AgentTrack::pose_at(self, t_us)
    }
}

/// A time-sorted sampled history (a simulated ego), read by linear interpolation and clamped
/// to its ends: defined at every time.
#[derive(Clone, Copy, Debug)]
pub struct SampledHistory<'a>(pub &'a [(i64, Pose2)]);

impl PoseHistory for SampledHistory<'_> {
    fn pose_at(&self, t: i64) -> Option<Pose2> {
        let h = self.0;
        let i = h.partition_point(|s| s.0 < t);
        if h.is_empty() {
            return None;
        }
        if i < h.len() && h[i].0 == t {
            return Some(h[i].1);
        }
        if i == 0 {
            return Some(h[0].1);
        }
        if i == h.len() {
            return Some(h[i - 1].1);
        }
        let (a, b) = (&h[i - 1], &h[i]);
        Some(lerp_pose(&a.1, &b.1, (t - a.0) as f64 / (b.0 - a.0) as f64))
    }
}

/// Position of a time-sorted pose history at `t` (linear interpolation, clamped to its
/// ends); `[0, 0]` for an empty history.
pub fn history_at(history: &[(i64, Pose2)], t: i64) -> [f64; 2] {
    SampledHistory(history).position_at(t).unwrap_or([0.0, 0.0])
}

/// A simulated ego's own sampled history (time-sorted), as [`SampledHistory`] reads it.
impl PoseHistory for Vec<(i64, Pose2)> {
    fn pose_at(&self, t_us: i64) -> Option<Pose2> {
        SampledHistory(self).pose_at(t_us)
    }
}
