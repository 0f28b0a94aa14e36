//! A route: a polyline the ego is meant to follow, with arc length, and the Frenet frame
//! along it. Observations read points ahead of the ego's projection; the drift metrics split
//! the distance to the log into cross-track and along-track parts; the recovery expert
//! rejoins it.
//!
//! Projections beyond either end extend the end segments as straight lines, so a point
//! behind the start has a negative arc length and one past the end more than the length.

use crate::util::geometry::wrap_angle;
use crate::util::search::{pick_f64, pick_usize};

/// Consecutive points closer than this are merged, metres.
const MERGE_EPS: f64 = 1e-6;

/// Segments per bounding box of the projection's index.
const BLOCK: usize = 8;

/// A route polyline with cumulative arc length (at least two distinct points).
#[derive(Clone, Debug, PartialEq)]
pub struct Route {
    pts: Vec<[f64; 2]>,
    s: Vec<f64>,
    /// Bounding box `[min x, min y, max x, max y]` of each run of [`BLOCK`] segments.
    blocks: Vec<[f64; 4]>,
    /// The segments of each block lane by lane, for the distance pass of the projection.
    lanes: Vec<BlockLanes>,
}

/// The [`BLOCK`] segments of one block as columns: start point, unit direction (computed
/// once as the projection would; [`Route::segment_projection`] reads it here too), and the
/// clamp of the projection's parameter (`[0, length]`; −∞ / +∞ on the side where an end
/// segment extends past the route's end). Lanes past the last segment are zero and unused.
#[derive(Clone, Debug, PartialEq)]
struct BlockLanes {
    ax: [f64; BLOCK],
    ay: [f64; BLOCK],
    ux: [f64; BLOCK],
    uy: [f64; BLOCK],
    lo: [f64; BLOCK],
    hi: [f64; BLOCK],
}

impl BlockLanes {
    /// The squared distance from `p` to each lane's segment, computed as
    /// [`Route::segment_projection`] computes it (the same operations in the same order, so
    /// the same bits; `max(−∞)` and `min(+∞)` leave a finite parameter as it is).
    #[inline(always)]
    fn dist2(&self, p: [f64; 2]) -> [f64; BLOCK] {
        let mut d2 = [0.0; BLOCK];
        for l in 0..BLOCK {
            let (px, py) = (p[0] - self.ax[l], p[1] - self.ay[l]);
            let t = (px * self.ux[l] + py * self.uy[l])
                .max(self.lo[l])
                .min(self.hi[l]);
            let (qx, qy) = (self.ax[l] + self.ux[l] * t, self.ay[l] + self.uy[l] * t);
            let (dx, dy) = (p[0] - qx, p[1] - qy);
            d2[l] = dx * dx + dy * dy;
        }
        d2
    }
}

/// A point's position in the route's Frenet frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frenet {
    /// Arc length of the projection (extended past the ends), metres.
    pub s: f64,
    /// Signed cross-track offset, left of the travel direction positive, metres.
    pub lateral: f64,
    /// Index of the segment projected on.
    pub segment: usize,
}

impl Route {
    /// The route through `points` (duplicates merged); `None` with fewer than two distinct
    /// points or a non-finite one.
    pub fn new(points: &[[f64; 2]]) -> Option<Route> {
        let mut pts: Vec<[f64; 2]> = Vec::with_capacity(points.len());
        let mut s = Vec::with_capacity(points.len());
        for &p in points {
            if !(p[0].is_finite() && p[1].is_finite()) {
                return None;
            }
            match pts.last() {
                None => {
                    pts.push(p);
                    s.push(0.0);
                }
                Some(q) => {
                    let l = (p[0] - q[0]).hypot(p[1] - q[1]);
                    if l > MERGE_EPS {
                        let total = s[s.len() - 1] + l;
                        pts.push(p);
                        s.push(total);
                    }
                }
            }
        }
        if pts.len() < 2 {
            return None;
        }
        let blocks = (0..pts.len() - 1)
            .step_by(BLOCK)
            .map(|i0| {
                let mut b = [
                    f64::INFINITY,
                    f64::INFINITY,
                    f64::NEG_INFINITY,
                    f64::NEG_INFINITY,
                ];
                for p in &pts[i0..(i0 + BLOCK + 1).min(pts.len())] {
                    b = [
                        b[0].min(p[0]),
                        b[1].min(p[1]),
                        b[2].max(p[0]),
                        b[3].max(p[1]),
                    ];
                }
                b
            })
            .collect();
        let units: Vec<[f64; 2]> = (0..pts.len() - 1)
            .map(|i| {
                let (a, b) = (pts[i], pts[i + 1]);
                let l = s[i + 1] - s[i];
                [(b[0] - a[0]) / l, (b[1] - a[1]) / l]
            })
            .collect();
        let nseg = pts.len() - 1;
        let lanes = (0..nseg)
            .step_by(BLOCK)
            .map(|i0| {
                let mut b = BlockLanes {
                    ax: [0.0; BLOCK],
                    ay: [0.0; BLOCK],
                    ux: [0.0; BLOCK],
                    uy: [0.0; BLOCK],
                    lo: [f64::NEG_INFINITY; BLOCK],
                    hi: [f64::INFINITY; BLOCK],
                };
                for (l, i) in (i0..(i0 + BLOCK).min(nseg)).enumerate() {
                    let u: [f64; 2] = units[i];
                    (b.ax[l], b.ay[l], b.ux[l], b.uy[l]) = (pts[i][0], pts[i][1], u[0], u[1]);
                    if i > 0 {
                        b.lo[l] = 0.0;
                    }
                    if i + 1 < nseg {
                        b.hi[l] = s[i + 1] - s[i];
                    }
                }
                b
            })
            .collect();
        Some(Route {
            pts,
            s,
            blocks,
            lanes,
        })
    }

    pub fn points(&self) -> &[[f64; 2]] {
        &self.pts
    }

    pub fn length(&self) -> f64 {
        self.s[self.s.len() - 1]
    }

    /// The projection of `p` (see the module docs for the ends): the nearest segment, the
    /// first one on a tie — exactly what a scan over every segment ([`Route::frenet_within`]
    /// over all arc lengths) gives, found faster. The segments come in blocks with bounding
    /// boxes; one block's nearest segment bounds the answer from above, and every block whose
    /// box is farther than that bound (with a margin far above rounding) cannot hold the
    /// answer, so only the other blocks are scanned, in order, as the full scan would. The
    /// end blocks are always scanned (their end segments extend past the box).
    pub fn frenet(&self, p: [f64; 2]) -> Frenet {
        self.nearest_in(p, 0, self.pts.len() - 1)
    }

    /// The nearest of segments `first..last` (the first one on a tie), as a scan over them
    /// gives: the block of the nearest box bounds the answer from above; the blocks whose
    /// box is farther than that (with a margin far above rounding) are skipped, except the
    /// two end blocks, whose end segments extend past their box. The distances of a block
    /// are computed lane by lane ([`BlockLanes::dist2`]); each kept block's first nearest
    /// lane, blocks in order with the first kept on a tie, is the scan's first nearest
    /// segment, and its projection is computed as the scan computes it.
    fn nearest_in(&self, p: [f64; 2], first: usize, last: usize) -> Frenet {
        let (b0, b1) = (first / BLOCK, (last.max(first + 1) - 1) / BLOCK);
        // Block k's nearest segment within the window: (squared distance, segment).
        let in_block = |k: usize| -> (f64, usize) {
            let d2 = self.lanes[k].dist2(p);
            let base = k * BLOCK;
            let mut best = (f64::INFINITY, usize::MAX);
            // The running minimum through selects, not a branch (which lane is nearer is
            // data-dependent): the same first-on-a-tie result.
            for i in base.max(first)..(base + BLOCK).min(last) {
                let nearer = d2[i - base] < best.0;
                best = (
                    pick_f64(nearer, d2[i - base], best.0),
                    pick_usize(nearer, i, best.1),
                );
            }
            best
        };
        let best = if b1 == b0 {
            in_block(b0)
        } else {
            let nb = self.blocks.len();
            let lb2 = |b: &[f64; 4]| {
                let dx = (b[0] - p[0]).max(0.0).max(p[0] - b[2]);
                let dy = (b[1] - p[1]).max(0.0).max(p[1] - b[3]);
                dx * dx + dy * dy
            };
            // Each block's bound once (on the stack for windows of up to 64 blocks).
            let mut bounds = [0.0; 64];
            let kept = (b1 - b0 < bounds.len()).then(|| {
                for k in b0..=b1 {
                    bounds[k - b0] = lb2(&self.blocks[k]);
                }
            });
            let bound = |k: usize| match kept {
                Some(()) => bounds[k - b0],
                None => lb2(&self.blocks[k]),
            };
            // The first block of the smallest bound, as `min_by` picks it.
            let mut nearest = b0;
            for k in b0 + 1..=b1 {
                nearest = pick_usize(bound(k).total_cmp(&bound(nearest)).is_lt(), k, nearest);
            }
            let bounding = in_block(nearest);
            let cutoff = bounding.0 + 1e-6 * (1.0 + bounding.0);
            let mut best = (f64::INFINITY, usize::MAX);
            for k in b0..=b1 {
                if k != 0 && k != nb - 1 && bound(k) > cutoff {
                    continue;
                }
                let c = if k == nearest { bounding } else { in_block(k) };
                if c.0 < best.0 {
                    best = c;
                }
            }
            best
        };
        if best.1 == usize::MAX {
            return Frenet {
                s: 0.0,
                lateral: 0.0,
                segment: 0,
            };
        }
        self.segment_projection(p, best.1).1
    }

    /// The projection onto the nearest of `segments` (visited in ascending order: the first
    /// one wins a tie): the plain scan the tests hold [`Route::nearest_in`] to.
    #[cfg(test)]
    fn nearest_of(&self, p: [f64; 2], segments: impl Iterator<Item = usize>) -> Frenet {
        let mut best = (
            f64::INFINITY,
            Frenet {
                s: 0.0,
                lateral: 0.0,
                segment: 0,
            },
        );
        for i in segments {
            let c = self.segment_projection(p, i);
            if c.0 < best.0 {
                best = c;
            }
        }
        best.1
    }

    /// The squared distance from `p` to segment `i` (the end segments extended past the
    /// route's ends) and the projection onto it.
    #[inline]
    fn segment_projection(&self, p: [f64; 2], i: usize) -> (f64, Frenet) {
        let nseg = self.pts.len() - 1;
        let a = self.pts[i];
        let l = self.s[i + 1] - self.s[i];
        let lane = &self.lanes[i / BLOCK];
        let [ux, uy] = [lane.ux[i % BLOCK], lane.uy[i % BLOCK]];
        let (px, py) = (p[0] - a[0], p[1] - a[1]);
        let mut t = px * ux + py * uy;
        if i > 0 {
            t = t.max(0.0);
        }
        if i + 1 < nseg {
            t = t.min(l);
        }
        let (qx, qy) = (a[0] + ux * t, a[1] + uy * t);
        let d2 = (p[0] - qx).powi(2) + (p[1] - qy).powi(2);
        let lateral = ux * py - uy * px; // cross: left positive
        (
            d2,
            Frenet {
                s: self.s[i] + t,
                lateral,
                segment: i,
            },
        )
    }

    /// The projection of `p` onto the segments that overlap arc lengths `[s_lo, s_hi]` (the
    /// local projection near a known arc length); the end segments still extend past the
    /// ends. What a scan over those segments gives, with the blocks of [`Route::frenet`].
    pub fn frenet_within(&self, p: [f64; 2], s_lo: f64, s_hi: f64) -> Frenet {
        let (first, last) = self.segments_within(s_lo, s_hi);
        self.nearest_in(p, first, last)
    }

    /// The segments `first..last` that overlap arc lengths `[s_lo, s_hi]` (at least one).
    fn segments_within(&self, s_lo: f64, s_hi: f64) -> (usize, usize) {
        let nseg = self.pts.len() - 1;
        let first = self
            .s
            .partition_point(|&si| si < s_lo)
            .saturating_sub(1)
            .min(nseg - 1);
        let last = self
            .s
            .partition_point(|&si| si <= s_hi)
            .clamp(first + 1, nseg);
        (first, last)
    }

    /// Arc length of every point (the first is 0).
    pub fn arc_lengths(&self) -> &[f64] {
        &self.s
    }

    /// Segment index holding arc length `s` (the end segments for `s` outside).
    fn segment_at(&self, s: f64) -> usize {
        self.s
            .partition_point(|&si| si <= s)
            .saturating_sub(1)
            .min(self.pts.len() - 2)
    }

    /// The point at arc length `s` (extrapolated linearly outside [0, length]).
    pub fn point_at(&self, s: f64) -> [f64; 2] {
        let i = self.segment_at(s);
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        let t = (s - self.s[i]) / (self.s[i + 1] - self.s[i]);
        [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]
    }

    /// Heading (rad) of the segment holding arc length `s`.
    pub fn heading_at(&self, s: f64) -> f64 {
        let i = self.segment_at(s);
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        wrap_angle((b[1] - a[1]).atan2(b[0] - a[0]))
    }

    /// The world point at Frenet coordinates `(s, lateral)`.
    pub fn to_world(&self, s: f64, lateral: f64) -> [f64; 2] {
        let p = self.point_at(s);
        let (sn, cs) = self.heading_at(s).sin_cos();
        [p[0] - sn * lateral, p[1] + cs * lateral]
    }

    /// `n` points every `spacing` metres ahead of arc length `s0` (`s0 + spacing`, …).
    pub fn points_ahead(&self, s0: f64, n: usize, spacing: f64) -> Vec<[f64; 2]> {
        (1..=n)
            .map(|k| self.point_at(s0 + spacing * k as f64))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn indexed_projection_equals_the_scan_over_every_segment() {
        use rand::rngs::StdRng;
        use rand::{RngExt, SeedableRng};
        let mut rng = StdRng::seed_from_u64(3);
        let mut compared = 0;
        for case in 0..40 {
            // Random walks (they cross themselves), a circle driven twice (exact ties between
            // laps), short routes of one to three blocks, and one of 150 blocks (more than the
            // 64 block bounds kept on the stack).
            let n = [2, 17, 33, 50, 400, 1200][case % 6];
            let pts: Vec<[f64; 2]> = if case % 7 == 3 {
                (0..n)
                    .map(|k| {
                        let a = 4.0 * std::f64::consts::PI * k as f64 / n as f64;
                        [600.0 + 30.0 * a.cos(), 1200.0 + 30.0 * a.sin()]
                    })
                    .collect()
            } else {
                let (mut x, mut y, mut h) = (800.0, 1500.0, 0.0f64);
                (0..n)
                    .map(|_| {
                        h += rng.random_range(-0.6..0.6);
                        x += 2.0 * h.cos();
                        y += 2.0 * h.sin();
                        [x, y]
                    })
                    .collect()
            };
            let Some(r) = Route::new(&pts) else { continue };
            for _ in 0..200 {
                let k = rng.random_range(0..pts.len());
                let p = [
                    pts[k][0] + rng.random_range(-40.0..40.0),
                    pts[k][1] + rng.random_range(-40.0..40.0),
                ];
                let fast = r.frenet(p);
                let scan = r.nearest_of(p, 0..r.pts.len() - 1);
                assert_eq!(fast.segment, scan.segment, "case {case}, {p:?}");
                assert_eq!(fast.s.to_bits(), scan.s.to_bits());
                assert_eq!(fast.lateral.to_bits(), scan.lateral.to_bits());
                // A window of arc lengths (as the drift's local projection asks).
                let s0 = rng.random_range(-20.0..r.length() + 20.0);
                let (lo, hi) = (
                    s0 - rng.random_range(0.0..60.0),
                    s0 + rng.random_range(0.0..60.0),
                );
                let (first, last) = r.segments_within(lo, hi);
                let fast = r.frenet_within(p, lo, hi);
                let scan = r.nearest_of(p, first..last);
                assert_eq!(
                    (fast.segment, fast.s.to_bits(), fast.lateral.to_bits()),
                    (scan.segment, scan.s.to_bits(), scan.lateral.to_bits()),
                    "case {case}, {p:?}, window [{lo}, {hi}]"
                );
                compared += 1;
            }
            // On the points themselves (ties between the two segments that meet there).
            for q in &pts {
                let fast = r.frenet(*q);
                let scan = r.nearest_of(*q, 0..r.pts.len() - 1);
                assert_eq!(
                    (fast.segment, fast.s.to_bits()),
                    (scan.segment, scan.s.to_bits())
                );
            }
        }
        assert!(compared > 5000);
    }

    #[test]
    fn frenet_of_a_straight_route_and_its_extensions() {
        let r = Route::new(&[[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [20.0, 0.0]]).unwrap();
        assert_eq!(r.points().len(), 3);
        assert!((r.length() - 20.0).abs() < 1e-12);
        let f = r.frenet([5.0, 1.5]);
        assert!((f.s - 5.0).abs() < 1e-12 && (f.lateral - 1.5).abs() < 1e-12);
        let f = r.frenet([-3.0, -2.0]);
        assert!(
            (f.s + 3.0).abs() < 1e-12 && (f.lateral + 2.0).abs() < 1e-12,
            "{f:?}"
        );
        let f = r.frenet([25.0, 0.5]);
        assert!((f.s - 25.0).abs() < 1e-12, "{f:?}");
        assert_eq!(r.point_at(-1.0), [-1.0, 0.0]);
        let ahead = r.points_ahead(5.0, 3, 4.0);
        assert_eq!(ahead, vec![[9.0, 0.0], [13.0, 0.0], [17.0, 0.0]]);
        let w = r.to_world(12.0, 1.0);
        assert!((w[0] - 12.0).abs() < 1e-12 && (w[1] - 1.0).abs() < 1e-12);
        assert!(Route::new(&[[1.0, 1.0], [1.0, 1.0]]).is_none());
        // The local projection only looks at the segments near the given arc lengths.
        let u = Route::new(&[[0.0, 0.0], [10.0, 0.0], [10.0, 4.0], [0.0, 4.0]]).unwrap();
        let p = [2.0, 1.5];
        assert!((u.frenet(p).s - 2.0).abs() < 1e-12);
        let near_end = u.frenet_within(p, 20.0, 30.0);
        assert!((near_end.s - 22.0).abs() < 1e-12 && (near_end.lateral - 2.5).abs() < 1e-12);
    }

    #[test]
    fn frenet_on_a_corner() {
        let r = Route::new(&[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]).unwrap();
        let f = r.frenet([9.0, 4.0]); // 1 m left of the second leg, 4 m along it
        assert!(
            (f.s - 14.0).abs() < 1e-12 && (f.lateral - 1.0).abs() < 1e-12,
            "{f:?}"
        );
        assert!((r.heading_at(14.0) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }
}
