//! Causal kinematics: the speed, longitudinal acceleration and yaw rate a planner is given at
//! time t, estimated from the poses at or before t only — one estimator for every source
//! (log windows, annotated agents, the simulated ego, highway-env).
//!
//! - speed v(t) = ‖p(t) − p(t − 0.1 s)‖ / 0.1 s, negative when the displacement points
//!   against the heading at t (reversing);
//! - yaw rate ω(t) = wrap(ψ(t) − ψ(t − 0.1 s)) / 0.1 s;
//! - acceleration a(t) = (v(t) − v(t − 0.5 s)) / 0.5 s, with v(t − 0.5 s) the same backward
//!   difference.
//!
//! Poses between samples are interpolated by the history ([`super::PoseHistory`]), so the
//! estimate does not depend on the sampling rate: on 2 Hz annotations the speed is that of
//! the last 0.5 s interval, on the 10 Hz ego poses that of the last step.

use super::{EgoStatus, PoseHistory};
use crate::data::types::wrap_angle;

/// Span of the backward difference for speed and yaw rate, µs.
pub const SPEED_SPAN_US: i64 = 100_000;
/// Span between the two speeds of the acceleration, µs.
pub const ACCEL_SPAN_US: i64 = 500_000;
/// How far back the estimate reads, µs.
pub const LOOKBACK_US: i64 = SPEED_SPAN_US + ACCEL_SPAN_US;

/// Speed and yaw rate over the `SPEED_SPAN_US` ending at `t`.
fn backward(history: &dyn PoseHistory, t: i64, now: i64) -> Option<(f64, f64)> {
    let a = history.pose_known_at(t - SPEED_SPAN_US, now)?;
    let b = history.pose_known_at(t, now)?;
    let dt = SPEED_SPAN_US as f64 * 1e-6;
    let (dx, dy) = (b.x - a.x, b.y - a.y);
    let dist = dx.hypot(dy);
    let along = dx * b.yaw.cos() + dy * b.yaw.sin();
    let v = if along >= 0.0 { dist / dt } else { -dist / dt };
    Some((v, wrap_angle(b.yaw - a.yaw) / dt))
}

/// The causal estimate at `t` (see the module docs); `None` where the history does not reach
/// back [`LOOKBACK_US`].
pub fn estimate(history: &dyn PoseHistory, t: i64) -> Option<EgoStatus> {
    let (speed, yaw_rate) = backward(history, t, t)?;
    let (v_before, _) = backward(history, t - ACCEL_SPAN_US, t)?;
    Some(EgoStatus {
        speed,
        accel: (speed - v_before) / (ACCEL_SPAN_US as f64 * 1e-6),
        yaw_rate,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::types::Pose2;
    use crate::observation::SampledHistory;

    /// An arc driven with speed 5 + 2t m/s and yaw rate 0.1 rad/s, sampled at 10 Hz.
    fn arc(until_us: i64) -> Vec<(i64, Pose2)> {
        let mut out = Vec::new();
        let (mut x, mut y, mut yaw) = (0.0, 0.0, 0.0);
        let mut t = -3_000_000;
        while t <= until_us {
            out.push((t, Pose2::new(x, y, yaw)));
            let s = t as f64 * 1e-6;
            let v = 5.0 + 2.0 * (s + 3.0) * 0.1;
            x += v * 0.1 * yaw.cos();
            y += v * 0.1 * yaw.sin();
            yaw += 0.01;
            t += 100_000;
        }
        out
    }

    #[test]
    fn speed_accel_and_yaw_rate_of_a_known_motion() {
        let h = arc(0);
        let s = estimate(&h, 0).unwrap();
        // Speed over the last step (t = −0.1 → 0): the speed set at t = −0.1 s.
        assert!((s.speed - (5.0 + 0.2 * 2.9)).abs() < 1e-3, "{s:?}");
        assert!((s.yaw_rate - 0.1).abs() < 1e-9, "{s:?}");
        assert!((s.accel - 0.2).abs() < 1e-3, "{s:?}");
        // Reversing gives a negative speed.
        let back: Vec<(i64, Pose2)> = (0..10)
            .map(|k| (k * 100_000, Pose2::new(-0.5 * k as f64, 0.0, 0.0)))
            .collect();
        assert!((estimate(&back, 900_000).unwrap().speed + 5.0).abs() < 1e-9);
    }

    #[test]
    fn the_estimate_at_t_ignores_every_pose_after_t() {
        let h = arc(3_000_000);
        let t = 1_000_000;
        let mut changed = h.clone();
        for s in changed.iter_mut().filter(|s| s.0 > t) {
            s.1 = Pose2::new(s.1.x + 40.0, s.1.y - 7.0, s.1.yaw + 1.0);
        }
        let a = estimate(&SampledHistory(&h), t).unwrap();
        let b = estimate(&SampledHistory(&changed), t).unwrap();
        assert_eq!(a.speed.to_bits(), b.speed.to_bits());
        assert_eq!(a.accel.to_bits(), b.accel.to_bits());
        assert_eq!(a.yaw_rate.to_bits(), b.yaw_rate.to_bits());
    }
}
