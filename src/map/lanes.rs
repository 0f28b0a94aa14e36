//! Lane centre lines and road lines of a scenario (ScenarioNet sources, which carry a lane
//! graph instead of a drivable-area polygon), with a uniform-grid index for fast off-road
//! and distance queries.
//!
//! Coordinates are metres in the scenario's world frame (the frame of the ego and agent poses).
//!
//! # Off-road rule
//!
//! A point `p` is **on the road** when some lane centre line comes within that lane's
//! half width plus [`OFFROAD_MARGIN`] (0.3 m) of it:
//!
//! ```text
//! on_road(p)  ⇔  ∃ lane ℓ : dist(p, centreline ℓ) ≤ width(ℓ) / 2 + 0.3 m
//! ```
//!
//! and off the road otherwise. The width is the lane's own when the map feature has one, else
//! [`DEFAULT_LANE_WIDTH`] (3.6 m, a typical urban lane). Of ScenarioNet's conversions, nuScenes
//! stores no lane width and Argoverse 2 stores only zeros (none known), while Waymo stores an
//! (N, 2) array of the distances from each centre-line point to the left and right boundary,
//! which [`crate::data::scenarionet`] reads as a per-point width left + right and reduces to
//! the median over the lane. With one width for all lanes this is exactly
//! "the distance to the nearest lane centre line is more than half a lane width + 0.3 m";
//! with per-lane widths a point inside a wide lane is not declared off-road because a narrower
//! lane's centre line happens to be nearer. Distances are to the polyline (segments), so a
//! lane's region is a "sausage" of radius `width/2 + 0.3` around its centre line, with round
//! caps at its ends. Road lines are only kept for drawing; they do not take part in the rule.
//!
//! # Index and cost
//!
//! Every centre-line segment is registered in each grid cell (default [`DEFAULT_CELL_SIZE`]
//! = 5 m) that comes within its lane's reach (`width/2 + 0.3`) of it. [`LaneMap::offroad`]
//! then looks at the one cell of the query point and tests its segments, stopping at the first
//! one in reach: about 0.1–0.5 µs on the nuScenes scenarios. [`LaneMap::distance_to_centreline`]
//! searches cells in rings of growing radius around the point until no nearer segment can
//! remain. [`LaneMap::lines_near`] (for drawing) tests per-polyline bounding boxes.

use anyhow::{Result, bail};

use super::grid::{CellLists, Grid};
use crate::util::geometry::seg_dist2;

/// Lane width used when a lane has none of its own, metres.
pub const DEFAULT_LANE_WIDTH: f64 = 3.6;
/// Tolerance added to the half lane width before a point counts as off-road, metres.
pub const OFFROAD_MARGIN: f64 = 0.3;
/// Default grid cell size of the index, metres.
pub const DEFAULT_CELL_SIZE: f64 = 5.0;
/// Segments are registered in every cell they come within their reach plus this distance of
/// (metres), so that rounding at cell borders never loses a segment.
const CELL_MARGIN: f64 = 1e-6;

/// One lane: its centre line and (optionally) its width.
#[derive(Clone, Debug, PartialEq)]
pub struct Lane {
    /// Map feature id.
    pub id: String,
    /// Map feature type, e.g. `LANE_SURFACE_STREET`.
    pub kind: String,
    /// Centre line vertices, metres (at least one).
    pub centreline: Vec<[f64; 2]>,
    /// Lane width, metres; `None` uses [`DEFAULT_LANE_WIDTH`].
    pub width: Option<f64>,
}

impl Lane {
    /// The width used by the off-road rule: the lane's own, else [`DEFAULT_LANE_WIDTH`].
    pub fn effective_width(&self) -> f64 {
        self.width.unwrap_or(DEFAULT_LANE_WIDTH)
    }
    /// How far from the centre line a point is still on this lane: `width/2 + OFFROAD_MARGIN`.
    pub fn reach(&self) -> f64 {
        0.5 * self.effective_width() + OFFROAD_MARGIN
    }
}

/// A painted road line or road edge (drawing only).
#[derive(Clone, Debug, PartialEq)]
pub struct RoadLine {
    /// Map feature id.
    pub id: String,
    /// Map feature type, e.g. `ROAD_LINE_BROKEN_SINGLE_WHITE` or `ROAD_EDGE_BOUNDARY`.
    pub kind: String,
    /// Vertices, metres.
    pub points: Vec<[f64; 2]>,
}

/// One centre-line segment registered in one grid cell.
#[derive(Clone, Copy, Debug)]
struct CellSeg {
    a: [f64; 2],
    b: [f64; 2],
    /// Squared reach of the segment's lane.
    reach2: f64,
    /// Squared half width of the segment's lane (its surface, without the off-road margin).
    half2: f64,
    /// Index of the lane in `LaneMap::lanes`.
    lane: u32,
}

/// Lane centre lines and road lines of a scenario, indexed for point queries (see the module
/// docs for the off-road rule). The default value is an empty map, on which every point is
/// off-road.
#[derive(Clone, Debug, Default)]
pub struct LaneMap {
    lanes: Vec<Lane>,
    road_lines: Vec<RoadLine>,
    /// Bounding boxes `(min, max)` of the lanes' centre lines and of the road lines.
    lane_boxes: Vec<([f64; 2], [f64; 2])>,
    line_boxes: Vec<([f64; 2], [f64; 2])>,
    num_segments: usize,
    grid: Grid,
    /// The centre-line segments registered in each cell (within their lane's reach).
    cells: CellLists<CellSeg>,
    /// The cell size asked for (the grid may double it to stay small).
    cell_size: f64,
}

/// Squared distance between segment `a b` and the closed box `[lo, hi]` (0 when they meet).
fn seg_box_dist2(a: [f64; 2], b: [f64; 2], lo: [f64; 2], hi: [f64; 2]) -> f64 {
    let inside = |p: [f64; 2]| p[0] >= lo[0] && p[0] <= hi[0] && p[1] >= lo[1] && p[1] <= hi[1];
    if inside(a) || inside(b) {
        return 0.0;
    }
    let corners = [lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]];
    // Proper crossing of a box edge means distance 0.
    let cross = |o: [f64; 2], u: [f64; 2], v: [f64; 2]| {
        (u[0] - o[0]) * (v[1] - o[1]) - (u[1] - o[1]) * (v[0] - o[0])
    };
    let mut best = f64::INFINITY;
    for e in 0..4 {
        let (c, d) = (corners[e], corners[(e + 1) % 4]);
        let (d1, d2) = (cross(a, b, c), cross(a, b, d));
        let (d3, d4) = (cross(c, d, a), cross(c, d, b));
        if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
            && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
        {
            return 0.0;
        }
        best = best
            .min(seg_dist2(a, c, d))
            .min(seg_dist2(b, c, d))
            .min(seg_dist2(c, a, b))
            .min(seg_dist2(d, a, b));
    }
    best
}

fn bbox(points: &[[f64; 2]]) -> ([f64; 2], [f64; 2]) {
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    for p in points {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

/// Road-edge lines bound the road (ScenarioNet `ROAD_EDGE_*`).
fn is_road_edge(r: &RoadLine) -> bool {
    r.kind.starts_with("ROAD_EDGE")
}

fn boxes_meet(a: ([f64; 2], [f64; 2]), min: [f64; 2], max: [f64; 2]) -> bool {
    a.0[0] <= max[0] && a.1[0] >= min[0] && a.0[1] <= max[1] && a.1[1] >= min[1]
}

impl LaneMap {
    /// Build the map and its index from lanes and road lines, with the default cell size.
    ///
    /// Errors: a lane without vertices, a non-finite vertex (lane or road line), a lane width
    /// that is not finite and positive.
    pub fn from_lanes(lanes: Vec<Lane>, road_lines: Vec<RoadLine>) -> Result<LaneMap> {
        Self::with_cell_size(lanes, road_lines, DEFAULT_CELL_SIZE)
    }

    /// [`LaneMap::from_lanes`] with a chosen grid cell size (metres, > 0). The cell size only
    /// changes the speed of queries, never their answers.
    pub fn with_cell_size(
        lanes: Vec<Lane>,
        road_lines: Vec<RoadLine>,
        cell_size: f64,
    ) -> Result<LaneMap> {
        if !(cell_size.is_finite() && cell_size > 0.0) {
            bail!("lane map cell size must be finite and positive, got {cell_size}");
        }
        for l in &lanes {
            if l.centreline.is_empty() {
                bail!("lane {:?} ({}) has no centre-line points", l.id, l.kind);
            }
            if let Some(p) = l
                .centreline
                .iter()
                .find(|p| !(p[0].is_finite() && p[1].is_finite()))
            {
                bail!(
                    "lane {:?} ({}) has a non-finite centre-line point {p:?}",
                    l.id,
                    l.kind
                );
            }
            if let Some(w) = l.width
                && !(w.is_finite() && w > 0.0)
            {
                bail!(
                    "lane {:?} ({}) has width {w}; a lane width must be finite and positive",
                    l.id,
                    l.kind
                );
            }
        }
        for r in &road_lines {
            if let Some(p) = r
                .points
                .iter()
                .find(|p| !(p[0].is_finite() && p[1].is_finite()))
            {
                bail!(
                    "road line {:?} ({}) has a non-finite point {p:?}",
                    r.id,
                    r.kind
                );
            }
        }
        let lane_boxes: Vec<_> = lanes.iter().map(|l| bbox(&l.centreline)).collect();
        let line_boxes: Vec<_> = road_lines.iter().map(|r| bbox(&r.points)).collect();
        let mut map = LaneMap {
            lanes,
            road_lines,
            lane_boxes,
            line_boxes,
            cell_size,
            ..Default::default()
        };
        if map.lanes.is_empty() {
            return Ok(map);
        }
        map.index_segments();
        Ok(map)
    }

    /// Grid over the lanes' boxes grown by their reach, and every centre-line segment in the
    /// cells it comes within its lane's reach of.
    fn index_segments(&mut self) {
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for (l, b) in self.lanes.iter().zip(&self.lane_boxes) {
            let r = l.reach();
            for k in 0..2 {
                lo[k] = lo[k].min(b.0[k] - r);
                hi[k] = hi[k].max(b.1[k] + r);
            }
        }
        let grid = Grid::covering(lo, hi, self.cell_size, 0);
        let mut pairs: Vec<(u32, CellSeg)> = Vec::new();
        for (li, l) in self.lanes.iter().enumerate() {
            let r = l.reach();
            let pts = &l.centreline;
            let segs: Vec<([f64; 2], [f64; 2])> = if pts.len() == 1 {
                vec![(pts[0], pts[0])]
            } else {
                pts.windows(2).map(|w| (w[0], w[1])).collect()
            };
            for (a, b) in segs {
                self.num_segments += 1;
                let seg = CellSeg {
                    a,
                    b,
                    reach2: r * r,
                    half2: (0.5 * l.effective_width()).powi(2),
                    lane: li as u32,
                };
                let (i0, j0) = grid.cell_clamped([a[0].min(b[0]) - r, a[1].min(b[1]) - r]);
                let (i1, j1) = grid.cell_clamped([a[0].max(b[0]) + r, a[1].max(b[1]) + r]);
                for j in j0..=j1 {
                    for i in i0..=i1 {
                        let clo = grid.cell_min(i, j);
                        let chi = [clo[0] + grid.cell, clo[1] + grid.cell];
                        if seg_box_dist2(a, b, clo, chi) <= (r + CELL_MARGIN) * (r + CELL_MARGIN) {
                            pairs.push((grid.index(i, j) as u32, seg));
                        }
                    }
                }
            }
        }
        self.cells = CellLists::from_pairs(grid.n_cells(), pairs);
        self.grid = grid;
    }

    /// The lanes, in input order.
    pub fn lanes(&self) -> &[Lane] {
        &self.lanes
    }

    /// The road lines, in input order.
    pub fn road_lines(&self) -> &[RoadLine] {
        &self.road_lines
    }

    /// Whether the map has no lanes (then every point is off-road).
    pub fn is_empty(&self) -> bool {
        self.lanes.is_empty()
    }

    /// Number of centre-line segments (a one-point lane counts as one).
    pub fn num_segments(&self) -> usize {
        self.num_segments
    }

    /// Grid cell size of the index, metres.
    pub fn cell_size(&self) -> f64 {
        if self.lanes.is_empty() {
            self.cell_size
        } else {
            self.grid.cell
        }
    }

    /// Bounds `(min, max)` of all lane and road-line vertices; `None` for an empty map.
    pub fn bounds(&self) -> Option<([f64; 2], [f64; 2])> {
        let mut it = self
            .lane_boxes
            .iter()
            .chain(&self.line_boxes)
            .filter(|b| b.0[0] <= b.1[0]);
        let first = *it.next()?;
        Some(it.fold(first, |(lo, hi), b| {
            (
                [lo[0].min(b.0[0]), lo[1].min(b.0[1])],
                [hi[0].max(b.1[0]), hi[1].max(b.1[1])],
            )
        }))
    }

    /// Whether `p` is off the road (see the module docs): no lane centre line within that
    /// lane's `width/2 + 0.3 m`. True on an empty map and for NaN points. O(segments in the
    /// point's grid cell).
    #[inline]
    pub fn offroad(&self, p: [f64; 2]) -> bool {
        let Some((i, j)) = self.grid.cell_of(p) else {
            return true;
        };
        !self
            .cells
            .get(self.grid.index(i, j))
            .iter()
            .any(|s| seg_dist2(p, s.a, s.b) <= s.reach2)
    }

    /// Whether `p` is on a lane's surface: within half that lane's width of its centre line
    /// (the off-road rule without its 0.3 m margin).
    #[inline]
    pub fn on_surface(&self, p: [f64; 2]) -> bool {
        let Some((i, j)) = self.grid.cell_of(p) else {
            return false;
        };
        self.cells
            .get(self.grid.index(i, j))
            .iter()
            .any(|s| seg_dist2(p, s.a, s.b) <= s.half2)
    }

    /// The lane whose centre line is nearest to `p`, and the distance (m). `None` on an empty
    /// map or for a non-finite point.
    pub fn nearest_lane(&self, p: [f64; 2]) -> Option<(&Lane, f64)> {
        if self.lanes.is_empty() || !(p[0].is_finite() && p[1].is_finite()) {
            return None;
        }
        let mut best = (f64::INFINITY, u32::MAX);
        let consider = |best: &mut (f64, u32), s: &CellSeg| {
            let d2 = seg_dist2(p, s.a, s.b);
            if d2 < best.0 || (d2 == best.0 && s.lane < best.1) {
                *best = (d2, s.lane);
            }
        };
        let g = &self.grid;
        let fi = ((p[0] - g.origin[0]) * g.inv_cell).floor();
        let fj = ((p[1] - g.origin[1]) * g.inv_cell).floor();
        let far = 4.0 * (g.nx + g.ny) as f64;
        if fi < -far || fj < -far || fi > far || fj > far {
            // Far outside the grid: rings would be mostly empty; test every segment.
            for s in self.cells.items() {
                consider(&mut best, s);
            }
        } else {
            for ring in g.rings(p) {
                if ring.lower_bound * ring.lower_bound > best.0 {
                    break;
                }
                ring.for_each_cell(|k| {
                    for s in self.cells.get(k) {
                        consider(&mut best, s);
                    }
                });
            }
        }
        (best.1 != u32::MAX).then(|| (&self.lanes[best.1 as usize], best.0.sqrt()))
    }

    /// Whether the map has road-edge lines (`ROAD_EDGE_*` road lines).
    pub fn has_road_edges(&self) -> bool {
        self.road_lines.iter().any(is_road_edge)
    }

    /// Signed distance (m) along the ray from `origin` in the unit direction `dir` to the
    /// road's boundary within `max` metres, positive when `origin` is on the road, negative
    /// when off it; `±max` when nothing is met:
    /// - with road-edge lines: the first road-edge crossing; on the road means not
    ///   [`LaneMap::offroad`];
    /// - without: where the ray first enters or leaves the lane surfaces
    ///   ([`LaneMap::on_surface`], half a lane width from a centre line; sampled every
    ///   0.25 m, refined by bisection to 1 mm).
    pub fn ray_boundary(&self, origin: [f64; 2], dir: [f64; 2], max: f64) -> f64 {
        let at = |t: f64| [origin[0] + dir[0] * t, origin[1] + dir[1] * t];
        if self.has_road_edges() {
            let sign = if self.offroad(origin) { -1.0 } else { 1.0 };
            let end = at(max);
            let lo = [origin[0].min(end[0]), origin[1].min(end[1])];
            let hi = [origin[0].max(end[0]), origin[1].max(end[1])];
            let mut best = max;
            for (r, b) in self.road_lines.iter().zip(&self.line_boxes) {
                if !is_road_edge(r) || !boxes_meet(*b, lo, hi) {
                    continue;
                }
                for w in r.points.windows(2) {
                    if let Some(t) =
                        crate::map::drivable::ray_segment_culled(origin, dir, max, w[0], w[1])
                    {
                        best = best.min(t);
                    }
                }
            }
            return sign * best;
        }
        let on = self.on_surface(origin);
        let sign = if on { 1.0 } else { -1.0 };
        const STEP: f64 = 0.25;
        let mut prev = 0.0;
        let mut t = STEP;
        while t <= max + 1e-12 {
            if self.on_surface(at(t)) != on {
                let (mut a, mut b) = (prev, t);
                while b - a > 1e-3 {
                    let m = 0.5 * (a + b);
                    if self.on_surface(at(m)) != on {
                        b = m;
                    } else {
                        a = m;
                    }
                }
                return sign * b;
            }
            prev = t;
            t += STEP;
        }
        sign * max
    }

    /// Distance (m) from `p` to the nearest lane centre line; `None` on an empty map or for a
    /// non-finite point.
    pub fn distance_to_centreline(&self, p: [f64; 2]) -> Option<f64> {
        self.nearest_lane(p).map(|(_, d)| d)
    }

    /// Indices of the lanes whose centre line's bounding box meets `[min, max]`, in order.
    pub fn lane_indices_near(&self, min: [f64; 2], max: [f64; 2]) -> Vec<usize> {
        (0..self.lanes.len())
            .filter(|&i| boxes_meet(self.lane_boxes[i], min, max))
            .collect()
    }

    /// Lane centre lines whose bounding box meets the box `[min, max]`, whole, in input order.
    pub fn centrelines_near(&self, min: [f64; 2], max: [f64; 2]) -> Vec<Vec<[f64; 2]>> {
        self.lanes
            .iter()
            .zip(&self.lane_boxes)
            .filter(|(_, b)| boxes_meet(**b, min, max))
            .map(|(l, _)| l.centreline.clone())
            .collect()
    }

    /// Road lines whose bounding box meets the box `[min, max]`, whole, in input order.
    pub fn road_lines_near(&self, min: [f64; 2], max: [f64; 2]) -> Vec<Vec<[f64; 2]>> {
        self.road_lines
            .iter()
            .zip(&self.line_boxes)
            .filter(|(_, b)| boxes_meet(**b, min, max))
            .map(|(r, _)| r.points.clone())
            .collect()
    }

    /// Polylines for drawing near the box `[min, max]`: the lane centre lines
    /// ([`LaneMap::centrelines_near`]) followed by the road lines
    /// ([`LaneMap::road_lines_near`]), each whole.
    pub fn lines_near(&self, min: [f64; 2], max: [f64; 2]) -> Vec<Vec<[f64; 2]>> {
        let mut out = self.centrelines_near(min, max);
        out.extend(self.road_lines_near(min, max));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lane(id: &str, pts: Vec<[f64; 2]>, width: Option<f64>) -> Lane {
        Lane {
            id: id.into(),
            kind: "LANE_SURFACE_STREET".into(),
            centreline: pts,
            width,
        }
    }

    /// A straight lane along +x from (0, 0) to (100, 0), vertices every metre.
    fn straight(width: Option<f64>) -> LaneMap {
        let pts = (0..=100).map(|i| [i as f64, 0.0]).collect();
        LaneMap::from_lanes(vec![lane("s", pts, width)], vec![]).unwrap()
    }

    #[test]
    fn offroad_rule_on_a_straight_lane() {
        let m = straight(None);
        let reach = DEFAULT_LANE_WIDTH / 2.0 + OFFROAD_MARGIN; // 2.1 m
        for x in [0.0, 0.5, 37.3, 99.9, 100.0] {
            for side in [1.0, -1.0] {
                assert!(!m.offroad([x, side * (reach - 1e-9)]), "x={x} just inside");
                assert!(m.offroad([x, side * (reach + 1e-9)]), "x={x} just outside");
                assert!(!m.offroad([x, side * 1.0]));
            }
        }
        // Round caps at the ends.
        assert!(!m.offroad([-2.0, 0.0]) && !m.offroad([102.0, 0.0]));
        assert!(m.offroad([-2.2, 0.0]) && m.offroad([102.2, 0.0]));
        assert!(!m.offroad([101.4, 1.4])); // hypot = 1.98
        assert!(m.offroad([101.5, 1.5])); // hypot = 2.12
        // Far away, outside the grid, NaN.
        assert!(m.offroad([50.0, 500.0]) && m.offroad([-1e6, 0.0]) && m.offroad([f64::NAN, 0.0]));
        let d = m.distance_to_centreline([50.0, 2.5]).unwrap();
        assert!((d - 2.5).abs() < 1e-12, "{d}");
        let d = m.distance_to_centreline([-3.0, 4.0]).unwrap();
        assert!((d - 5.0).abs() < 1e-12, "{d}");
        let d = m.distance_to_centreline([50.0, 1e5]).unwrap();
        assert!((d - 1e5).abs() < 1e-6, "{d}");
        assert_eq!(m.distance_to_centreline([f64::NAN, 0.0]), None);
    }

    #[test]
    fn lane_width_is_used_when_given() {
        let m = straight(Some(5.0)); // reach 2.8 m
        assert!(!m.offroad([50.0, 2.79]) && m.offroad([50.0, 2.81]));
        // A wide lane next to a narrow one: inside the wide lane is on-road even where the
        // narrow lane's centre line is nearer.
        let wide = lane("wide", vec![[0.0, 0.0], [100.0, 0.0]], Some(8.0)); // reach 4.3
        let narrow = lane("narrow", vec![[0.0, 6.0], [100.0, 6.0]], Some(2.0)); // reach 1.3
        let m = LaneMap::from_lanes(vec![wide, narrow], vec![]).unwrap();
        assert!(!m.offroad([50.0, 4.2])); // 4.2 from wide, 1.8 from narrow
        assert!(m.offroad([50.0, 4.4])); // 4.4 from wide, 1.6 from narrow
        assert!(!m.offroad([50.0, 4.8])); // 1.2 from narrow
        let (l, d) = m.nearest_lane([50.0, 4.2]).unwrap();
        assert_eq!(l.id, "narrow");
        assert!((d - 1.8).abs() < 1e-12);
    }

    #[test]
    fn empty_map_and_bad_input() {
        let m = LaneMap::default();
        assert!(m.offroad([0.0, 0.0]) && m.is_empty());
        assert_eq!(m.distance_to_centreline([0.0, 0.0]), None);
        assert!(m.lines_near([-1.0; 2], [1.0; 2]).is_empty());
        let m = LaneMap::from_lanes(vec![], vec![]).unwrap();
        assert!(m.offroad([0.0, 0.0]) && m.bounds().is_none());

        let e = LaneMap::from_lanes(vec![lane("a", vec![], None)], vec![])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("\"a\"") && e.contains("no centre-line points"),
            "{e}"
        );
        let e = LaneMap::from_lanes(vec![lane("b", vec![[0.0, f64::NAN]], None)], vec![])
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"b\"") && e.contains("non-finite"), "{e}");
        let e = LaneMap::from_lanes(vec![lane("c", vec![[0.0, 0.0]], Some(-1.0))], vec![])
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"c\"") && e.contains("width -1"), "{e}");
        let r = RoadLine {
            id: "r".into(),
            kind: "ROAD_LINE_X".into(),
            points: vec![[f64::INFINITY, 0.0]],
        };
        let e = LaneMap::from_lanes(vec![], vec![r])
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"r\"") && e.contains("non-finite"), "{e}");
    }

    #[test]
    fn single_point_lane_is_a_disc() {
        let m = LaneMap::from_lanes(vec![lane("p", vec![[3.0, 4.0]], None)], vec![]).unwrap();
        assert!(!m.offroad([3.0, 6.0]) && m.offroad([3.0, 6.2]));
        assert!((m.distance_to_centreline([0.0, 0.0]).unwrap() - 5.0).abs() < 1e-12);
    }

    /// Deterministic pseudo-random numbers in [0, 1).
    fn rng(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    fn random_map(seed: &mut u64, n_lanes: usize) -> Vec<Lane> {
        (0..n_lanes)
            .map(|k| {
                let mut p = [rng(seed) * 200.0 - 100.0, rng(seed) * 200.0 - 100.0];
                let mut h = rng(seed) * std::f64::consts::TAU;
                let n = 1 + (rng(seed) * 30.0) as usize;
                let pts = (0..n)
                    .map(|_| {
                        let out = p;
                        h += (rng(seed) - 0.5) * 0.4;
                        let step = rng(seed) * 3.0;
                        p = [p[0] + step * h.cos(), p[1] + step * h.sin()];
                        out
                    })
                    .collect();
                let width = (k % 3 == 0).then(|| 2.0 + rng(seed) * 4.0);
                lane(&format!("l{k}"), pts, width)
            })
            .collect()
    }

    #[test]
    fn index_agrees_with_brute_force() {
        let mut seed = 7;
        let lanes = random_map(&mut seed, 60);
        let brute_off = |p: [f64; 2]| {
            !lanes.iter().any(|l| {
                let pts = &l.centreline;
                let r = l.reach();
                if pts.len() == 1 {
                    return seg_dist2(p, pts[0], pts[0]) <= r * r;
                }
                pts.windows(2).any(|w| seg_dist2(p, w[0], w[1]) <= r * r)
            })
        };
        let brute_dist = |p: [f64; 2]| {
            lanes
                .iter()
                .flat_map(|l| {
                    let pts = &l.centreline;
                    if pts.len() == 1 {
                        vec![seg_dist2(p, pts[0], pts[0])]
                    } else {
                        pts.windows(2).map(|w| seg_dist2(p, w[0], w[1])).collect()
                    }
                })
                .fold(f64::INFINITY, f64::min)
                .sqrt()
        };
        for cell in [0.7, 2.0, 5.0, 13.0, 100.0] {
            let m = LaneMap::with_cell_size(lanes.clone(), vec![], cell).unwrap();
            let mut offs = 0;
            for _ in 0..4000 {
                let p = [
                    rng(&mut seed) * 300.0 - 150.0,
                    rng(&mut seed) * 300.0 - 150.0,
                ];
                assert_eq!(m.offroad(p), brute_off(p), "cell {cell} p {p:?}");
                offs += m.offroad(p) as usize;
                let d = m.distance_to_centreline(p).unwrap();
                assert!(
                    (d - brute_dist(p)).abs() < 1e-9,
                    "cell {cell} p {p:?}: {d} vs {}",
                    brute_dist(p)
                );
            }
            assert!(offs > 100 && offs < 3900, "{offs}");
            // Far points.
            for p in [[1e4, -3e3], [-500.0, 20.0], [0.0, 900.0]] {
                assert!(m.offroad(p));
                assert!((m.distance_to_centreline(p).unwrap() - brute_dist(p)).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn lines_near_returns_lanes_then_road_lines() {
        let lanes = vec![
            lane("a", vec![[0.0, 0.0], [10.0, 0.0]], None),
            lane("b", vec![[100.0, 100.0], [110.0, 100.0]], None),
        ];
        let lines = vec![
            RoadLine {
                id: "r1".into(),
                kind: "ROAD_LINE_SOLID_SINGLE_WHITE".into(),
                points: vec![[0.0, 2.0], [10.0, 2.0]],
            },
            RoadLine {
                id: "r2".into(),
                kind: "ROAD_EDGE_BOUNDARY".into(),
                points: vec![[200.0, 0.0], [210.0, 0.0]],
            },
        ];
        let m = LaneMap::from_lanes(lanes, lines).unwrap();
        let got = m.lines_near([-5.0, -5.0], [5.0, 5.0]);
        assert_eq!(
            got,
            vec![vec![[0.0, 0.0], [10.0, 0.0]], vec![[0.0, 2.0], [10.0, 2.0]]]
        );
        assert_eq!(m.lines_near([95.0, -5.0], [250.0, 105.0]).len(), 2);
        assert!(m.lines_near([500.0; 2], [600.0; 2]).is_empty());
        assert_eq!(m.bounds(), Some(([0.0, 0.0], [210.0, 100.0])));
    }

    #[test]
    fn rays_to_the_corridor_edge_and_to_road_edges() {
        // One lane 3.5 m wide along x: its surface ends 1.75 m from the centre line.
        let m = LaneMap::from_lanes(
            vec![lane(
                "c",
                (0..=100).map(|i| [i as f64, 0.0]).collect(),
                Some(3.5),
            )],
            vec![],
        )
        .unwrap();
        let left = m.ray_boundary([50.0, 0.0], [0.0, 1.0], 30.0);
        assert!((left - 1.75).abs() < 2e-3, "{left}");
        assert_eq!(m.ray_boundary([50.0, 0.0], [1.0, 0.0], 30.0), 30.0);
        assert!((m.ray_boundary([50.0, 5.0], [0.0, -1.0], 30.0) + 3.25).abs() < 2e-3);
        assert!(m.on_surface([50.0, 1.7]) && !m.on_surface([50.0, 1.8]) && !m.offroad([50.0, 1.8]));
        // With road edges 3 m either side, the edges bound the rays.
        let edge = |id: &str, y: f64| RoadLine {
            id: id.into(),
            kind: "ROAD_EDGE_BOUNDARY".into(),
            points: vec![[0.0, y], [100.0, y]],
        };
        let m = LaneMap::from_lanes(
            vec![lane(
                "c",
                (0..=100).map(|i| [i as f64, 0.0]).collect(),
                Some(3.5),
            )],
            vec![edge("l", 3.0), edge("r", -3.0)],
        )
        .unwrap();
        assert!(m.has_road_edges());
        assert!((m.ray_boundary([50.0, 0.0], [0.0, -1.0], 30.0) - 3.0).abs() < 1e-9);
    }

    /// A nuScenes-sized map (400 lanes of ~30 one-metre segments crossing at intersections):
    /// the index answers like brute force on random points. Its speed is measured by
    /// `cargo bench --bench map`.
    #[test]
    fn grid_city_agrees_with_brute_force() {
        let m = grid_city();
        let mut seed = 3;
        for _ in 0..2000 {
            let p = [rng(&mut seed) * 320.0 - 10.0, rng(&mut seed) * 320.0 - 10.0];
            let brute = m.lanes().iter().all(|l| {
                let r = l.reach();
                let pts = &l.centreline;
                pts.windows(2).all(|w| seg_dist2(p, w[0], w[1]) > r * r)
            });
            assert_eq!(m.offroad(p), brute, "{p:?}");
        }
        assert_eq!(m.lanes().len(), 800);
    }
}

/// A synthetic city of lanes on a 15 m grid (for tests and the map benchmark).
#[doc(hidden)]
pub fn grid_city() -> LaneMap {
    let lane = |id: String, pts: Vec<[f64; 2]>| Lane {
        id,
        kind: "LANE_SURFACE_STREET".into(),
        centreline: pts,
        width: None,
    };
    let mut lanes = Vec::new();
    for k in 0..20 {
        let c = k as f64 * 15.0;
        for off in [-1.8, 1.8] {
            for s in 0..10 {
                let x0 = s as f64 * 30.0;
                lanes.push(lane(
                    format!("h{k}_{off}_{s}"),
                    (0..=30).map(|i| [x0 + i as f64, c + off]).collect(),
                ));
                lanes.push(lane(
                    format!("v{k}_{off}_{s}"),
                    (0..=30).map(|i| [c + off, x0 + i as f64]).collect(),
                ));
            }
        }
    }
    LaneMap::from_lanes(lanes, vec![]).expect("a valid synthetic map")
}
