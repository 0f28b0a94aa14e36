//! Pose histories an observation reads from: a driving log's own ego track, an annotated
//! agent's track, or a simulated ego's sampled history — always **as known at the decision
//! time**: [`PoseHistory::pose_known_at`] builds the pose at a past time from the samples at
//! or before `now` only ([`causal_pose`]).

use crate::data::types::{AgentTrack, DrivingLog, MAX_INTERP_GAP_US, Pose2, lerp_pose, wrap_angle};
use crate::util::search::partition_by_time;

/// A pose track over time (world frame), read causally.
pub trait PoseHistory {
    /// The pose at `t_query` as known at `now` (`t_query ≤ now`): from the samples at or
    /// before `now` only. `None` where the track does not define one.
    fn pose_known_at(&self, t_query: i64, now: i64) -> Option<Pose2>;
    /// The position at `t_query` as known at `now`.
    fn position_known_at(&self, t_query: i64, now: i64) -> Option<[f64; 2]> {
        self.pose_known_at(t_query, now).map(|p| p.xy())
    }
}

/// How [`causal_pose`] treats a query before the first sample and long gaps.
#[derive(Clone, Copy, Debug)]
pub struct CausalRules {
    /// Before the first sample: the first pose (`true`) or `None`.
    pub clamp_start: bool,
    /// Longest gap between samples that is interpolated across, and how far past the last
    /// visible sample a pose is extrapolated; `None`: unlimited.
    pub max_gap_us: Option<i64>,
}

/// The pose at `t_query` from the `n` time-sorted samples `(t(i), pose(i))` that are at or
/// before `now`: interpolated between two visible samples; after the last visible one,
/// extrapolated linearly from the last two (constant velocity and yaw rate; the last pose
/// alone when only one is visible). `None` for `t_query > now`.
pub fn causal_pose(
    n: usize,
    t: impl Fn(usize) -> i64,
    pose: impl Fn(usize) -> Pose2,
    t_query: i64,
    now: i64,
    rules: CausalRules,
) -> Option<Pose2> {
    if t_query > now || n == 0 {
        return None;
    }
    let visible = partition_by_time(n, &t, now, |ti| ti <= now);
    if visible == 0 {
        return None;
    }
    let i = below(&t, visible, t_query, now);
    if i < visible && t(i) == t_query {
        return Some(pose(i));
    }
    let gap_ok = |dt: i64| rules.max_gap_us.is_none_or(|g| dt <= g);
    if i == 0 {
        return rules.clamp_start.then(|| pose(0));
    }
    if i < visible {
        let (ta, tb) = (t(i - 1), t(i));
        if !gap_ok(tb - ta) {
            return None;
        }
        let s = (t_query - ta) as f64 / (tb - ta) as f64;
        return Some(lerp_pose(&pose(i - 1), &pose(i), s));
    }
    // After the last visible sample: extrapolate.
    let t1 = t(visible - 1);
    if !gap_ok(t_query - t1) {
        return None;
    }
    let p1 = pose(visible - 1);
    if visible < 2 || t_query == t1 {
        return Some(p1);
    }
    let t0 = t(visible - 2);
    if !gap_ok(t1 - t0) {
        return Some(p1);
    }
    let p0 = pose(visible - 2);
    let s = (t_query - t1) as f64 / (t1 - t0) as f64;
    Some(Pose2 {
        x: p1.x + (p1.x - p0.x) * s,
        y: p1.y + (p1.y - p0.y) * s,
        yaw: wrap_angle(p1.yaw + wrap_angle(p1.yaw - p0.yaw) * s),
    })
}

/// `partition_point(t < t_query)` over the `visible` samples at or before `now`, for
/// `t_query ≤ now` (what the full search capped at `visible` gives): for `t_query = now` it
/// is `visible` less the samples at exactly `t_query` (found walking back), otherwise a
/// search below `visible` only.
#[inline]
fn below(t: &impl Fn(usize) -> i64, visible: usize, t_query: i64, now: i64) -> usize {
    if t_query == now {
        let mut i = visible;
        while i > 0 && t(i - 1) == t_query {
            i -= 1;
        }
        return i;
    }
    partition_by_time(visible, t, t_query, |ti| ti < t_query)
}

/// The log's ego track; `None` before the log starts.
impl PoseHistory for DrivingLog {
    fn pose_known_at(&self, t_query: i64, now: i64) -> Option<Pose2> {
        causal_pose(
            self.ego.len(),
            |i| self.ego[i].t_us,
            |i| self.ego[i].pose,
            t_query,
            now,
            CausalRules {
                clamp_start: false,
                max_gap_us: None,
            },
        )
    }
}

/// An annotated agent's track: gaps longer than [`MAX_INTERP_GAP_US`] are not bridged, and
/// an agent not annotated within that long before `now` is not known at `now`.
impl PoseHistory for AgentTrack {
    fn pose_known_at(&self, t_query: i64, now: i64) -> Option<Pose2> {
        causal_pose(
            self.poses.len(),
            |i| self.poses[i].t_us,
            |i| self.poses[i].pose,
            t_query,
            now,
            CausalRules {
                clamp_start: false,
                max_gap_us: Some(MAX_INTERP_GAP_US),
            },
        )
    }
}

/// A time-sorted sampled history (a simulated ego): clamped to its first sample before it.
#[derive(Clone, Copy, Debug)]
pub struct SampledHistory<'a>(pub &'a [(i64, Pose2)]);

impl PoseHistory for SampledHistory<'_> {
    fn pose_known_at(&self, t_query: i64, now: i64) -> Option<Pose2> {
        let h = self.0;
        causal_pose(
            h.len(),
            |i| h[i].0,
            |i| h[i].1,
            t_query,
            now,
            CausalRules {
                clamp_start: true,
                max_gap_us: None,
            },
        )
    }
}

/// A simulated ego's own sampled history, as [`SampledHistory`] reads it.
impl PoseHistory for Vec<(i64, Pose2)> {
    fn pose_known_at(&self, t_query: i64, now: i64) -> Option<Pose2> {
        SampledHistory(self).pose_known_at(t_query, now)
    }
}

/// A perturbed start: the ego offset from the log's pose at t0 by `lateral_m` to the left of
/// the log heading, turned by `heading_rad`, with its speed scaled by `speed_scale`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StartOffset {
    pub lateral_m: f64,
    pub heading_rad: f64,
    pub speed_scale: f64,
}

impl Default for StartOffset {
    fn default() -> Self {
        StartOffset {
            lateral_m: 0.0,
            heading_rad: 0.0,
            speed_scale: 1.0,
        }
    }
}

impl StartOffset {
    pub fn is_none(&self) -> bool {
        *self == StartOffset::default()
    }
    /// The perturbed pose of a log pose.
    pub fn apply(&self, log_pose: &Pose2) -> Pose2 {
        let (s, c) = log_pose.yaw.sin_cos();
        Pose2 {
            x: log_pose.x - s * self.lateral_m,
            y: log_pose.y + c * self.lateral_m,
            yaw: wrap_angle(log_pose.yaw + self.heading_rad),
        }
    }
}

/// The past of a (perturbed) start at `t0`: the log's own poses every `dt_us` over `span_us`
/// before t0 (t0 itself excluded). With `moved = Some((start, speed_scale))` each is moved
/// with the start — it keeps its place relative to the log's pose at t0, re-anchored at
/// `start` (rotated and shifted with it, stretched by `speed_scale`), so the history's
/// kinematics match the start; with `None` it is the log's past as is. The closed loop's
/// start and the perturbed training windows both build their history with it.
pub fn moved_history(
    log: &DrivingLog,
    t0: i64,
    moved: Option<(Pose2, f64)>,
    dt_us: i64,
    span_us: i64,
) -> Vec<(i64, Pose2)> {
    let log_t0 = log.pose_clamped(t0);
    (0..span_us / dt_us)
        .map(|k| {
            let t = t0 - span_us + k * dt_us;
            let p = log.pose_clamped(t);
            let Some((start, scale)) = moved else {
                return (t, p);
            };
            let rel = crate::util::geometry::pose_to_local(&log_t0, &p);
            let scaled = Pose2::new(rel.x * scale, rel.y * scale, rel.yaw);
            (t, crate::util::geometry::pose_to_world(&start, &scaled))
        })
        .collect()
}

/// Position of a time-sorted pose history at `t` as known at its last sample (interpolated,
/// clamped to the first sample); `[0, 0]` for an empty history.
pub fn history_at(history: &[(i64, Pose2)], t: i64) -> [f64; 2] {
    let now = history.last().map_or(t, |h| h.0.max(t));
    SampledHistory(history)
        .position_known_at(t, now)
        .unwrap_or([0.0, 0.0])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The capped search equals the full partition point capped at `visible`, with repeated
    /// sample times and queries on, between and before them.
    #[test]
    fn search_below_visible_equals_the_capped_partition_point() {
        use rand::rngs::StdRng;
        use rand::{RngExt, SeedableRng};
        let mut rng = StdRng::seed_from_u64(9);
        for _ in 0..2000 {
            let n = rng.random_range(1..12);
            let mut ts: Vec<i64> = (0..n).map(|_| rng.random_range(0..20) * 5).collect();
            ts.sort_unstable();
            let now = rng.random_range(-5..110);
            let visible = ts.partition_point(|&x| x <= now);
            let q = if rng.random_range(0..3) == 0 {
                now
            } else {
                now - rng.random_range(0..60)
            };
            let want = ts.partition_point(|&x| x < q).min(visible);
            assert_eq!(
                below(&|i| ts[i], visible, q, now),
                want,
                "{ts:?} now {now} q {q}"
            );
        }
    }

    fn track() -> Vec<(i64, Pose2)> {
        (0..5)
            .map(|k| {
                (
                    k * 100_000,
                    Pose2::new(k as f64, 2.0 * k as f64, 0.1 * k as f64),
                )
            })
            .collect()
    }

    #[test]
    fn interpolates_between_visible_samples_and_extrapolates_after_them() {
        let h = track();
        let s = SampledHistory(&h);
        let p = s.pose_known_at(150_000, 400_000).unwrap();
        assert!((p.x - 1.5).abs() < 1e-12 && (p.y - 3.0).abs() < 1e-12);
        // Known at 0.2 s, the pose at 0.2 s is the sample, the sample at 0.3 s unseen.
        assert_eq!(s.pose_known_at(200_000, 200_000), Some(h[2].1));
        // Between samples with the later one in the future: extrapolated, not interpolated.
        let p = s.pose_known_at(250_000, 250_000).unwrap();
        assert!(
            (p.x - 2.5).abs() < 1e-12 && (p.yaw - 0.25).abs() < 1e-12,
            "{p:?}"
        );
        let mut moved = h.clone();
        moved[3].1 = Pose2::new(100.0, 100.0, 1.0);
        assert_eq!(
            SampledHistory(&moved).pose_known_at(250_000, 250_000),
            s.pose_known_at(250_000, 250_000)
        );
        // The future is never answered; before the start, clamped.
        assert_eq!(s.pose_known_at(300_000, 200_000), None);
        assert_eq!(s.pose_known_at(-50_000, 200_000), Some(h[0].1));
    }

    #[test]
    fn agents_are_not_bridged_across_long_gaps() {
        let rules = CausalRules {
            clamp_start: false,
            max_gap_us: Some(1_000_000),
        };
        let t = [0, 500_000, 3_000_000];
        let p = |i: usize| Pose2::new(i as f64, 0.0, 0.0);
        assert!(causal_pose(3, |i| t[i], p, 1_000_000, 3_000_000, rules).is_none());
        assert!(causal_pose(3, |i| t[i], p, 250_000, 3_000_000, rules).is_some());
        // Last seen 2.5 s before now: not known any more.
        assert!(causal_pose(2, |i| t[i], p, 2_900_000, 2_900_000, rules).is_none());
        assert!(causal_pose(3, |i| t[i], p, -1, 3_000_000, rules).is_none());
    }
}
