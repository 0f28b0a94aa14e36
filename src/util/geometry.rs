//! Planar geometry shared by the simulator and the metrics: frame transforms, oriented boxes
//! and polyline projection.
//!
//! Conventions: all lengths are metres, all angles radians, counter-clockwise positive, yaw
//! measured from the world +x axis (see [`Pose2`]). A *local* (ego) frame has its origin at a
//! pose, +x pointing forward along the pose's heading and +y to its left. Points are `[x, y]`.

use serde::{Deserialize, Serialize};

/// A planar pose in a world (city map) frame: metres and radians (yaw counter-clockwise from +x).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Pose2 {
    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Self { x, y, yaw }
    }
    pub fn xy(&self) -> [f64; 2] {
        [self.x, self.y]
    }
}

thread_local! {
    /// The last angle [`sin_cos`] was asked for (its bits) and its answer.
    static LAST_SIN_COS: std::cell::Cell<(u64, (f64, f64))> =
        const { std::cell::Cell::new((0, (0.0, 1.0))) };
}

/// `a.sin_cos()`, remembered per thread for the last angle asked: a closed-loop step asks for
/// its new heading's sine and cosine in the dynamics, the off-road box and the collision box
/// (and, when one world runs alone, in the next step's controller). The same bits as
/// `a.sin_cos()` (the cache starts at angle +0, whose answer is exactly (0, 1)).
#[inline]
pub fn sin_cos(a: f64) -> (f64, f64) {
    let bits = a.to_bits();
    LAST_SIN_COS.with(|c| {
        let (k, v) = c.get();
        if k == bits {
            return v;
        }
        let v = a.sin_cos();
        c.set((bits, v));
        v
    })
}

/// Wrap an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    // Already in range: unchanged, bit for bit (re-wrapping would round).
    if a > -std::f64::consts::PI && a <= std::f64::consts::PI {
        return a;
    }
    let mut r =
        (a + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
    if r <= -std::f64::consts::PI {
        r += 2.0 * std::f64::consts::PI;
    }
    r
}

/// Linear interpolation of poses; yaw along the shortest arc.
pub fn lerp_pose(a: &Pose2, b: &Pose2, s: f64) -> Pose2 {
    Pose2 {
        x: a.x + (b.x - a.x) * s,
        y: a.y + (b.y - a.y) * s,
        yaw: wrap_angle(a.yaw + wrap_angle(b.yaw - a.yaw) * s),
    }
}

/// World point → local frame of `origin`: translate by −origin, then rotate by −yaw.
/// The result has x forward and y to the left of `origin` (metres).
#[inline]
pub fn to_local(origin: &Pose2, p: [f64; 2]) -> [f64; 2] {
    let (s, c) = origin.yaw.sin_cos();
    let dx = p[0] - origin.x;
    let dy = p[1] - origin.y;
    [c * dx + s * dy, -s * dx + c * dy]
}

/// Local point of `origin`'s frame (x forward, y left) → world point. Inverse of [`to_local`].
#[inline]
pub fn to_world(origin: &Pose2, p_local: [f64; 2]) -> [f64; 2] {
    let (s, c) = origin.yaw.sin_cos();
    [
        origin.x + c * p_local[0] - s * p_local[1],
        origin.y + s * p_local[0] + c * p_local[1],
    ]
}

/// World point expressed relative to `origin`'s position only (no rotation): `p − origin.xy`.
/// Axes stay parallel to the world axes.
#[inline]
pub fn translate_only(origin: &Pose2, p: [f64; 2]) -> [f64; 2] {
    [p[0] - origin.x, p[1] - origin.y]
}

/// World pose → pose in `origin`'s local frame; the yaw is relative and wrapped to (−π, π].
#[inline]
pub fn pose_to_local(origin: &Pose2, pose: &Pose2) -> Pose2 {
    let [x, y] = to_local(origin, pose.xy());
    Pose2 {
        x,
        y,
        yaw: wrap_angle(pose.yaw - origin.yaw),
    }
}

/// Pose in `origin`'s local frame → world pose; yaw wrapped to (−π, π]. Inverse of
/// [`pose_to_local`] (up to the yaw wrap).
#[inline]
pub fn pose_to_world(origin: &Pose2, local: &Pose2) -> Pose2 {
    let [x, y] = to_world(origin, local.xy());
    Pose2 {
        x,
        y,
        yaw: wrap_angle(local.yaw + origin.yaw),
    }
}

/// Heading (rad, in (−π, π]) of the direction from `a` to `b`: `atan2(b.y − a.y, b.x − a.x)`.
/// Returns 0 when `a == b`.
#[inline]
pub fn heading_between(a: [f64; 2], b: [f64; 2]) -> f64 {
    (b[1] - a[1]).atan2(b[0] - a[0])
}

/// An oriented rectangle: `center` (world, m), `yaw` (rad) of its length axis, `length` (m,
/// along the yaw direction) and `width` (m, across it).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obb {
    pub center: [f64; 2],
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
}

impl Obb {
    /// Box centred on the pose's position and aligned with its heading.
    ///
    /// Note: nuScenes ego poses are at the rear axle, not the box centre; use
    /// [`Obb::from_pose_offset`] with the rear-axle→centre distance for the ego.
    pub fn from_pose(pose: &Pose2, length: f64, width: f64) -> Self {
        Obb {
            center: pose.xy(),
            yaw: pose.yaw,
            length,
            width,
        }
    }

    /// Box aligned with the pose's heading whose centre lies `center_offset` metres ahead of
    /// the pose position (negative: behind).
    pub fn from_pose_offset(pose: &Pose2, length: f64, width: f64, center_offset: f64) -> Self {
        let (s, c) = pose.yaw.sin_cos();
        Obb {
            center: [pose.x + c * center_offset, pose.y + s * center_offset],
            yaw: pose.yaw,
            length,
            width,
        }
    }

    /// The four corners in counter-clockwise order: front-left, rear-left, rear-right,
    /// front-right ("front" is +yaw direction, "left" is +90°).
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let (s, c) = sin_cos(self.yaw);
        let (hl, hw) = (0.5 * self.length, 0.5 * self.width);
        let f = [c * hl, s * hl]; // half-length along heading
        let l = [-s * hw, c * hw]; // half-width to the left
        let [cx, cy] = self.center;
        [
            [cx + f[0] + l[0], cy + f[1] + l[1]],
            [cx - f[0] + l[0], cy - f[1] + l[1]],
            [cx - f[0] - l[0], cy - f[1] - l[1]],
            [cx + f[0] - l[0], cy + f[1] - l[1]],
        ]
    }

    /// Whether the box contains the point (boundary included).
    pub fn contains_point(&self, p: [f64; 2]) -> bool {
        let local = to_local(
            &Pose2 {
                x: self.center[0],
                y: self.center[1],
                yaw: self.yaw,
            },
            p,
        );
        local[0].abs() <= 0.5 * self.length && local[1].abs() <= 0.5 * self.width
    }

    /// Exact overlap test by the separating axis theorem (the four edge normals of the two
    /// boxes). Boxes are closed sets: boxes that merely touch (an edge or a corner in common)
    /// **count as overlapping**. Zero-size boxes are allowed (a zero-width box is a segment).
    pub fn overlaps(&self, other: &Obb) -> bool {
        let (sa, ca) = sin_cos(self.yaw);
        let (sb, cb) = other.yaw.sin_cos();
        let (ha_l, ha_w) = (0.5 * self.length.abs(), 0.5 * self.width.abs());
        let (hb_l, hb_w) = (0.5 * other.length.abs(), 0.5 * other.width.abs());
        let d = [
            other.center[0] - self.center[0],
            other.center[1] - self.center[1],
        ];
        // Unit axes of A and B: along length (u) and width (v).
        let ua = [ca, sa];
        let va = [-sa, ca];
        let ub = [cb, sb];
        let vb = [-sb, cb];
        let dot = |a: [f64; 2], b: [f64; 2]| a[0] * b[0] + a[1] * b[1];
        // Rotation terms |ua·ub| etc. shared by the four axes.
        let uu = dot(ua, ub).abs();
        let uv = dot(ua, vb).abs();
        let vu = dot(va, ub).abs();
        let vv = dot(va, vb).abs();
        // Axis ua.
        if dot(d, ua).abs() > ha_l + hb_l * uu + hb_w * uv {
            return false;
        }
        // Axis va.
        if dot(d, va).abs() > ha_w + hb_l * vu + hb_w * vv {
            return false;
        }
        // Axis ub.
        if dot(d, ub).abs() > hb_l + ha_l * uu + ha_w * vu {
            return false;
        }
        // Axis vb.
        if dot(d, vb).abs() > hb_w + ha_l * uv + ha_w * vv {
            return false;
        }
        true
    }
}

/// Squared distance from `p` to segment `a b` (a point when `a == b`).
#[inline(always)]
pub fn seg_dist2(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let (px, py) = (p[0] - a[0], p[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        ((px * dx + py * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (ex, ey) = (px - t * dx, py - t * dy);
    ex * ex + ey * ey
}

/// Total length (m) of a polyline (sum of its segment lengths); 0 for fewer than 2 points.
pub fn arc_length(poly: &[[f64; 2]]) -> f64 {
    poly.windows(2)
        .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
        .sum()
}

/// Nearest point of a polyline to `p`: returns `(s, lateral_dist, seg_index)` where `s` is the
/// arc length (m) from the polyline start to the nearest point, `lateral_dist` (m, ≥ 0) the
/// distance from `p` to it and `seg_index` the segment `poly[i]→poly[i+1]` it lies on. Ties go
/// to the first segment. A single point gives `(0, |p − poly[0]|, 0)`; an empty polyline
/// gives `(0, +∞, 0)`. See [`project_on_polyline_signed`] for a signed offset.
pub fn project_on_polyline(poly: &[[f64; 2]], p: [f64; 2]) -> (f64, f64, usize) {
    let (s, d, i) = project_on_polyline_signed(poly, p);
    (s, d.abs(), i)
}

/// As [`project_on_polyline`], but the lateral offset is signed: positive when `p` is to the
/// left of the travel direction of the nearest segment, negative to its right (0 on it, and
/// for a point beyond an end of the polyline the sign is that of the end segment's side).
/// A single-point polyline gives a non-negative distance.
pub fn project_on_polyline_signed(poly: &[[f64; 2]], p: [f64; 2]) -> (f64, f64, usize) {
    match poly.len() {
        0 => return (0.0, f64::INFINITY, 0),
        1 => return (0.0, (p[0] - poly[0][0]).hypot(p[1] - poly[0][1]), 0),
        _ => {}
    }
    let mut best = (f64::INFINITY, 0.0, 0.0, 0usize); // (d², s, signed side, seg)
    let mut s_start = 0.0;
    for (i, w) in poly.windows(2).enumerate() {
        let (a, b) = (w[0], w[1]);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len2 = dx * dx + dy * dy;
        let len = len2.sqrt();
        let t = if len2 > 0.0 {
            (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (qx, qy) = (a[0] + t * dx, a[1] + t * dy);
        let d2 = (p[0] - qx).powi(2) + (p[1] - qy).powi(2);
        if d2 < best.0 {
            let cross = dx * (p[1] - a[1]) - dy * (p[0] - a[0]);
            let side = if cross < 0.0 { -1.0 } else { 1.0 };
            best = (d2, s_start + t * len, side, i);
        }
        s_start += len;
    }
    (best.1, best.2 * best.0.sqrt(), best.3)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }
    fn close2(a: [f64; 2], b: [f64; 2]) -> bool {
        close(a[0], b[0]) && close(a[1], b[1])
    }

    #[test]
    fn remembered_sin_cos_equals_sin_cos() {
        // The fresh cache (angle +0), −0 (other bits), repeats, and angles in between.
        for a in [0.0, -0.0, 0.0, 1.3, 1.3, -2.9, 0.0, f64::NAN, 1e300, 1.3] {
            let (s, c) = sin_cos(a);
            let (s0, c0) = a.sin_cos();
            assert_eq!(
                (s.to_bits(), c.to_bits()),
                (s0.to_bits(), c0.to_bits()),
                "{a}"
            );
        }
    }

    #[test]
    fn local_world_roundtrip_and_axes() {
        let o = Pose2::new(10.0, 5.0, FRAC_PI_2); // facing +y
        // A point 1 m ahead (world +y) is local +x; 1 m to the world −x is local left (+y).
        assert!(close2(to_local(&o, [10.0, 6.0]), [1.0, 0.0]));
        assert!(close2(to_local(&o, [9.0, 5.0]), [0.0, 1.0]));
        assert!(close2(to_world(&o, [1.0, 0.0]), [10.0, 6.0]));
        assert!(close2(translate_only(&o, [11.0, 7.0]), [1.0, 2.0]));
        let o = Pose2::new(-3.0, 2.5, 2.2);
        for p in [[0.0, 0.0], [100.0, -40.0], [-3.0, 2.5]] {
            assert!(close2(to_world(&o, to_local(&o, p)), p));
        }
        let pose = Pose2::new(4.0, -1.0, -3.0);
        let l = pose_to_local(&o, &pose);
        assert!(close(l.yaw, wrap_angle(-3.0 - 2.2)));
        let w = pose_to_world(&o, &l);
        assert!(close(w.x, pose.x) && close(w.y, pose.y) && close(w.yaw, pose.yaw));
    }

    #[test]
    fn corners_ccw() {
        let b = Obb {
            center: [1.0, 2.0],
            yaw: FRAC_PI_2,
            length: 4.0,
            width: 2.0,
        };
        let c = b.corners();
        // Facing +y: front-left is (0, 4), rear-left (0, 0), rear-right (2, 0), front-right (2, 4).
        assert!(close2(c[0], [0.0, 4.0]));
        assert!(close2(c[1], [0.0, 0.0]));
        assert!(close2(c[2], [2.0, 0.0]));
        assert!(close2(c[3], [2.0, 4.0]));
        // Shoelace area positive (CCW) and equal to length*width.
        let area: f64 = (0..4)
            .map(|i| c[i][0] * c[(i + 1) % 4][1] - c[(i + 1) % 4][0] * c[i][1])
            .sum::<f64>()
            / 2.0;
        assert!(close(area, 8.0));
        let o = Obb::from_pose_offset(&Pose2::new(0.0, 0.0, FRAC_PI_2), 4.0, 2.0, 1.5);
        assert!(close2(o.center, [0.0, 1.5]));
    }

    /// Brute-force reference: polygons intersect iff some edge pair crosses or one contains a
    /// corner of the other.
    fn brute_overlap(a: &Obb, b: &Obb) -> bool {
        let (ca, cb) = (a.corners(), b.corners());
        if ca.iter().any(|&p| b.contains_point(p)) || cb.iter().any(|&p| a.contains_point(p)) {
            return true;
        }
        let cross = |o: [f64; 2], p: [f64; 2], q: [f64; 2]| {
            (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])
        };
        for i in 0..4 {
            for j in 0..4 {
                let (p1, p2) = (ca[i], ca[(i + 1) % 4]);
                let (q1, q2) = (cb[j], cb[(j + 1) % 4]);
                let d1 = cross(p1, p2, q1);
                let d2 = cross(p1, p2, q2);
                let d3 = cross(q1, q2, p1);
                let d4 = cross(q1, q2, p2);
                if d1 * d2 < 0.0 && d3 * d4 < 0.0 {
                    return true;
                }
            }
        }
        false
    }

    #[test]
    fn rotated_overlap_cases_aabb_gets_wrong() {
        // Two thin boxes at 45°, side by side along the diagonal direction. Their AABBs overlap
        // heavily but the boxes are 2 m apart across their width.
        let a = Obb {
            center: [0.0, 0.0],
            yaw: FRAC_PI_4,
            length: 10.0,
            width: 1.0,
        };
        let off = 2.0 / 2f64.sqrt();
        let b = Obb {
            center: [-off, off],
            yaw: FRAC_PI_4,
            length: 10.0,
            width: 1.0,
        };
        assert!(!a.overlaps(&b) && !b.overlaps(&a));
        // Closer: 0.9 m apart centre to centre across width → overlap (widths sum to 1 m).
        let off = 0.9 / 2f64.sqrt();
        let c = Obb {
            center: [-off, off],
            yaw: FRAC_PI_4,
            length: 10.0,
            width: 1.0,
        };
        assert!(a.overlaps(&c));
        // A rotated square near the corner of an axis-aligned one: AABBs overlap, boxes don't.
        let sq = Obb {
            center: [0.0, 0.0],
            yaw: 0.0,
            length: 2.0,
            width: 2.0,
        };
        let diamond = Obb {
            center: [1.0 + 0.75, 1.0 + 0.75],
            yaw: FRAC_PI_4,
            length: 2.0,
            width: 2.0,
        };
        // The diamond's edge facing the square lies on x + y = 3.5 − √2 ≈ 2.09 > 2 (the corner).
        assert!(!sq.overlaps(&diamond));
        // Moved in: that edge is on x + y = 3.2 − √2 ≈ 1.79 < 2.
        let diamond2 = Obb {
            center: [1.6, 1.6],
            yaw: FRAC_PI_4,
            length: 2.0,
            width: 2.0,
        };
        assert!(sq.overlaps(&diamond2));
        // Touching edges count as overlap.
        let t = Obb {
            center: [2.0, 0.5],
            yaw: 0.0,
            length: 2.0,
            width: 2.0,
        };
        assert!(sq.overlaps(&t));
        // Cross shape: no corner inside the other, yet overlapping.
        let h = Obb {
            center: [0.0, 0.0],
            yaw: 0.0,
            length: 10.0,
            width: 1.0,
        };
        let v = Obb {
            center: [0.0, 0.0],
            yaw: FRAC_PI_2,
            length: 10.0,
            width: 1.0,
        };
        assert!(h.overlaps(&v));
    }

    #[test]
    fn overlap_matches_brute_force() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let mut n_overlap = 0;
        for _ in 0..20000 {
            let mk = |rng: &mut rand::rngs::StdRng| Obb {
                center: [rng.random_range(-4.0..4.0), rng.random_range(-4.0..4.0)],
                yaw: rng.random_range(-PI..PI),
                length: rng.random_range(0.5..5.0),
                width: rng.random_range(0.2..2.5),
            };
            let a = mk(&mut rng);
            let b = mk(&mut rng);
            let sat = a.overlaps(&b);
            assert_eq!(sat, b.overlaps(&a));
            assert_eq!(sat, brute_overlap(&a, &b), "{a:?} {b:?}");
            n_overlap += sat as usize;
        }
        assert!(n_overlap > 2000 && n_overlap < 18000, "{n_overlap}");
    }

    #[test]
    fn polyline_helpers() {
        let poly = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]];
        assert!(close(arc_length(&poly), 20.0));
        assert_eq!(arc_length(&poly[..1]), 0.0);
        let (s, d, i) = project_on_polyline(&poly, [3.0, 2.0]);
        assert!(close(s, 3.0) && close(d, 2.0) && i == 0);
        let (s, d, i) = project_on_polyline(&poly, [12.0, 4.0]);
        assert!(close(s, 14.0) && close(d, 2.0) && i == 1);
        // Signed: left of the first segment (+y) is positive; right of the second (x > 10) negative.
        assert!(close(project_on_polyline_signed(&poly, [3.0, 2.0]).1, 2.0));
        assert!(close(
            project_on_polyline_signed(&poly, [3.0, -2.0]).1,
            -2.0
        ));
        assert!(close(
            project_on_polyline_signed(&poly, [12.0, 4.0]).1,
            -2.0
        ));
        // Before the start: clamps to s = 0.
        let (s, d, _) = project_on_polyline(&poly, [-3.0, 4.0]);
        assert!(close(s, 0.0) && close(d, 5.0));
        // Past the end.
        let (s, d, i) = project_on_polyline(&poly, [10.0, 13.0]);
        assert!(close(s, 20.0) && close(d, 3.0) && i == 1);
        // Degenerate inputs.
        assert_eq!(project_on_polyline(&[], [1.0, 1.0]).1, f64::INFINITY);
        let (s, d, i) = project_on_polyline(&[[1.0, 1.0]], [4.0, 5.0]);
        assert!(close(s, 0.0) && close(d, 5.0) && i == 0);
        // Zero-length segment inside the polyline.
        let poly = [[0.0, 0.0], [0.0, 0.0], [5.0, 0.0]];
        let (s, d, i) = project_on_polyline(&poly, [2.0, 1.0]);
        assert!(close(s, 2.0) && close(d, 1.0) && i == 1);
        assert!(close(heading_between([0.0, 0.0], [0.0, 2.0]), FRAC_PI_2));
        assert!(close(heading_between([1.0, 1.0], [0.0, 1.0]), PI));
        assert_eq!(heading_between([1.0, 1.0], [1.0, 1.0]), 0.0);
    }
}
