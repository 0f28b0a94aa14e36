//! Drivable-area geometry: the union of the nuScenes `drivable_area` polygons of one city,
//! with a uniform-grid index for fast point queries.
//!
//! Coordinates are metres in the city map frame (the frame of the ego and agent poses).
//!
//! # Semantics
//!
//! The area is the **union** of its polygons; each polygon is its exterior ring minus its hole
//! rings, with even-odd parity inside a polygon. The nuScenes maps contain polygons that
//! overlap each other (and touch along shared edges), so parity is kept per polygon and a
//! point is inside when it is inside any polygon.
//!
//! Point-in-polygon follows the classic half-open ray-casting rule (a +x ray; an edge counts
//! when exactly one end is strictly above the point and the crossing is strictly to the right).
//! Points exactly on the boundary therefore get a definite but arbitrary answer; use
//! [`DrivableArea::outside_by`] with a tolerance for decisions.
//!
//! # Index and cost
//!
//! Every ring edge is stored in each grid cell (default 5 m) that it touches. Each cell keeps
//! the per-polygon inside/outside state of its centre `c`. A query point `p` in the cell is
//! resolved from `c` along the path `p → q = (c.x, p.y) → c`, testing only the cell's own
//! edges, so [`DrivableArea::contains`] costs O(edges in the cell) (2.1–2.5 on average over the
//! non-empty cells of the four nuScenes maps, at most 17), independent of the map size. The result equals brute-force ray casting except for
//! points whose helper point `q` lies within floating-point rounding (~1e-12 m) of a
//! non-axis-aligned edge or exactly on a vertex — a set of measure zero.
//!
//! Distance queries search grid cells in rings of growing radius around the point.

use anyhow::{Context, Result, anyhow, bail};
use serde_json::Value;
use std::path::Path;

use super::grid::{CellLists, Grid};
use crate::util::geometry::seg_dist2;

/// Default grid cell size, metres. The ray casts of the observation (16 per replan) test
/// every edge of each cell they cross, and the inside test every edge of one cell: 5 m
/// cells made the scene-aware closed loop 4–5% faster than 10 m ones on nuScenes-mini (3 and
/// 4 m were no faster). The answers do not depend on the cell size (the inside test up to
/// the measure-zero cases in the module docs); `sim-eval check --all` reproduced every
/// baseline after the change from 10 m.
pub const DEFAULT_CELL_SIZE: f64 = 5.0;
/// Largest accepted |coordinate| of a GeoJSON position, metres: a city map spans kilometres,
/// so anything beyond ±10⁷ m is a broken file (and would make the grid degenerate).
pub const MAX_ABS_COORDINATE_M: f64 = 1e7;
/// Search radius of [`DrivableArea::outside_by`], metres; farther points report +∞.
pub const OUTSIDE_SEARCH_RADIUS: f64 = 50.0;
/// Edges are registered in every cell they come within this distance of (metres), so that
/// edges not in a cell are far enough for their crossing tests to be decided robustly.
const CELL_MARGIN: f64 = 1e-6;
/// Hits closer than the point where the ray's grid walk left a cell, minus this (metres,
/// well below [`CELL_MARGIN`] and far above rounding), are settled before walking on.
const RAY_SETTLE_MARGIN_M: f64 = 1e-7;
/// Per-cell polygon bitmask width; cells with more distinct polygons use a slower path.
const MASK_BITS: usize = 64;

/// A polygon: exterior ring first, then holes. Rings are closed (last vertex == first).
pub type Polygon = Vec<Vec<[f64; 2]>>;

/// One edge registered in one grid cell.
#[derive(Clone, Copy, Debug)]
struct CellSeg {
    a: [f64; 2],
    b: [f64; 2],
    /// Global edge index (into `DrivableArea::edges`).
    id: u32,
    /// Index of the edge's polygon among the polygons with edges in this cell.
    local: u32,
    /// Whether the +y ray from the cell centre crosses this edge ([`up_of`]).
    center_up: bool,
}

/// Cell kinds.
const KIND_NORMAL: u8 = 0;
/// The whole cell lies inside a polygon none of whose edges touch the cell.
const KIND_FULL: u8 = 1;
/// More than [`MASK_BITS`] polygons have edges in the cell: reference set in `overflow`.
const KIND_OVERFLOW: u8 = 2;

/// Source of [`DrivableArea::id`].
static NEXT_AREA_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

thread_local! {
    /// ((area id, origin bits), contains) of the last [`DrivableArea::ray_boundary`] origin.
    static LAST_CONTAINS: std::cell::Cell<Option<((u64, [u64; 2]), bool)>> =
        const { std::cell::Cell::new(None) };
    /// Scratch list of ray hits, reused across calls.
    static RAY_HITS: std::cell::RefCell<Vec<f64>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The drivable area of one map (see the module docs for the exact semantics).
#[derive(Debug, Clone)]
pub struct DrivableArea {
    /// Unique per built area (clones share it, and their contents): the key of the
    /// per-thread origin cache of [`Self::ray_boundary`].
    id: u64,
    name: String,
    polygons: Vec<Polygon>,
    /// All ring edges `[a, b]` (zero-length edges dropped), in input order.
    edges: Vec<[[f64; 2]; 2]>,
    bounds_min: [f64; 2],
    bounds_max: [f64; 2],
    grid: Grid,
    /// The edges registered in each cell.
    cells: CellLists<CellSeg>,
    /// Bit `l` set: the cell centre is inside the cell's local polygon `l`.
    cell_mask: Vec<u64>,
    cell_kind: Vec<u8>,
    /// For overflow cells, sorted by cell: (cell, local polygons containing the centre).
    overflow: Vec<(u32, Vec<u32>)>,
}

/// Cross product `(b − a) × (p − a)`: > 0 when `p` is left of `a → b`.
#[inline(always)]
fn cross(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
}

/// Whether the +x ray from `p` crosses edge `a → b` (half-open in y, strict in x); the
/// brute-force reference of the tests.
#[cfg(test)]
#[inline(always)]
fn right_of(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> bool {
    if (a[1] > p[1]) == (b[1] > p[1]) {
        return false;
    }
    let c = cross(a, b, p);
    if b[1] > a[1] { c > 0.0 } else { c < 0.0 }
}

/// Whether the +y ray from `p` crosses edge `a → b` (half-open in x, strict in y).
#[inline(always)]
fn up_of(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> bool {
    if (a[0] > p[0]) == (b[0] > p[0]) {
        return false;
    }
    let c = cross(a, b, p);
    if b[0] > a[0] { c < 0.0 } else { c > 0.0 }
}

/// Whether segment `a b` intersects the closed axis-aligned box `[lo, hi]` (separating axes:
/// x, y and the segment normal).
fn seg_intersects_box(a: [f64; 2], b: [f64; 2], lo: [f64; 2], hi: [f64; 2]) -> bool {
    if a[0].max(b[0]) < lo[0]
        || a[0].min(b[0]) > hi[0]
        || a[1].max(b[1]) < lo[1]
        || a[1].min(b[1]) > hi[1]
    {
        return false;
    }
    let s = [
        cross(a, b, lo),
        cross(a, b, [hi[0], lo[1]]),
        cross(a, b, hi),
        cross(a, b, [lo[0], hi[1]]),
    ];
    !(s.iter().all(|&v| v > 0.0) || s.iter().all(|&v| v < 0.0))
}

impl DrivableArea {
    /// Load a GeoJSON drivable-area file (MultiPolygon, Polygon, Feature, FeatureCollection or
    /// GeometryCollection of those). Errors name the file, and for malformed JSON the line and
    /// column.
    pub fn load(path: &Path) -> anyhow::Result<DrivableArea> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading drivable area file {}", path.display()))?;
        Self::from_geojson_str(&text, &path.display().to_string())
    }

    /// Parse GeoJSON text; `origin_name` (a file path or label) is used in error messages and
    /// returned by [`DrivableArea::name`].
    ///
    /// A leading UTF-8 byte-order mark is skipped (line and column numbers then count from
    /// after it, as editors show them).
    pub fn from_geojson_str(s: &str, origin_name: &str) -> Result<Self> {
        let s = s.strip_prefix('\u{feff}').unwrap_or(s);
        let value: Value = serde_json::from_str(s).map_err(|e| json_error(s, origin_name, e))?;
        let mut polygons = Vec::new();
        parse_geometry(&value, "$", origin_name, &mut polygons)?;
        if polygons.is_empty() {
            bail!("{origin_name}: GeoJSON contains no polygons");
        }
        Self::from_polygons(polygons, origin_name)
    }

    /// Build from polygons (exterior ring first, then holes; rings may be closed or open —
    /// open rings are closed implicitly). Coordinates must be finite; each ring needs at least
    /// 3 distinct vertices.
    pub fn from_polygons(polygons: Vec<Polygon>, name: &str) -> Result<Self> {
        Self::build(polygons, name, DEFAULT_CELL_SIZE)
    }

    fn build(mut polygons: Vec<Polygon>, name: &str, cell_size: f64) -> Result<Self> {
        let (edges, edge_poly, lo, hi) = collect_edges(&mut polygons, name)?;
        // Grid covering the bounds with one spare cell on each side.
        let grid = Grid::covering(lo, hi, cell_size, 1);
        let edge_cells = register_edges(&grid, &edges, name)?;
        let (cells, local_count) =
            local_segments(&grid, &edge_cells, &edges, &edge_poly, polygons.len());
        let (cell_mask, cell_kind, overflow) = centre_parity(
            &grid,
            &cells,
            &edges,
            &edge_poly,
            &local_count,
            polygons.len(),
        );
        Ok(DrivableArea {
            id: NEXT_AREA_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            name: name.to_string(),
            polygons,
            edges,
            bounds_min: lo,
            bounds_max: hi,
            grid,
            cells,
            cell_mask,
            cell_kind,
            overflow,
        })
    }

    /// The origin name given at construction (the file path for [`DrivableArea::load`]).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The polygons (exterior ring first, then holes; rings closed).
    pub fn polygons(&self) -> &[Polygon] {
        &self.polygons
    }

    /// Number of ring edges (zero-length edges excluded).
    pub fn num_edges(&self) -> usize {
        self.edges.len()
    }

    /// Grid cell size of the index, metres.
    pub fn cell_size(&self) -> f64 {
        self.grid.cell
    }

    /// Axis-aligned bounds `(min, max)` of all vertices, metres.
    pub fn bounds(&self) -> ([f64; 2], [f64; 2]) {
        (self.bounds_min, self.bounds_max)
    }

    /// Whether `p` (world, m) is inside the drivable area (union of polygons, holes
    /// excluded). Points outside the bounds and NaN points are outside. O(edges in one cell).
    #[inline]
    pub fn contains(&self, p: [f64; 2]) -> bool {
        let Some((i, j)) = self.grid.cell_of(p) else {
            return false;
        };
        let k = self.grid.index(i, j);
        let kind = self.cell_kind[k];
        if kind == KIND_FULL {
            return true;
        }
        let segs = self.cells.get(k);
        let cx = self.grid.origin[0] + (i as f64 + 0.5) * self.grid.cell;
        if kind == KIND_OVERFLOW {
            return self.contains_overflow(k, segs, p, cx);
        }
        let mut mask = self.cell_mask[k];
        for s in segs {
            mask ^= (toggles(s, p, cx) as u64) << s.local;
        }
        mask != 0
    }

    /// [`Self::contains`] of every point; points in one cell share one pass over its edges.
    pub fn contains_all<const N: usize>(&self, ps: &[[f64; 2]; N]) -> [bool; N] {
        let mut out = [false; N];
        let mut done = [false; N];
        let cells = ps.map(|p| self.grid.cell_of(p));
        for a in 0..N {
            if done[a] {
                continue;
            }
            let Some((i, j)) = cells[a] else {
                done[a] = true;
                continue;
            };
            let k = self.grid.index(i, j);
            let kind = self.cell_kind[k];
            if kind != KIND_NORMAL {
                out[a] = self.contains(ps[a]);
                done[a] = true;
                continue;
            }
            // The points of this cell, their masks toggled by the cell's edges in one pass.
            let same: [bool; N] = std::array::from_fn(|b| !done[b] && cells[b] == Some((i, j)));
            let cx = self.grid.origin[0] + (i as f64 + 0.5) * self.grid.cell;
            let mut mask = [self.cell_mask[k]; N];
            for seg in self.cells.get(k) {
                for b in 0..N {
                    mask[b] ^= ((same[b] & toggles(seg, ps[b], cx)) as u64) << seg.local;
                }
            }
            for b in 0..N {
                if same[b] {
                    out[b] = mask[b] != 0;
                    done[b] = true;
                }
            }
        }
        out
    }

    #[cold]
    fn contains_overflow(&self, k: usize, segs: &[CellSeg], p: [f64; 2], cx: f64) -> bool {
        let n_local = segs.iter().map(|s| s.local as usize + 1).max().unwrap_or(0);
        let mut parity = vec![false; n_local];
        let idx = self
            .overflow
            .binary_search_by_key(&(k as u32), |(c, _)| *c)
            .expect("overflow cell registered");
        for &l in &self.overflow[idx].1 {
            parity[l as usize] = true;
        }
        for s in segs {
            if toggles(s, p, cx) {
                parity[s.local as usize] ^= true;
            }
        }
        parity.iter().any(|&b| b)
    }

    /// Minimum distance (m) from `p` to any ring edge (exterior or hole) within `max_radius`
    /// (m); `None` when no edge is that close (or `p` is NaN). Where polygons overlap, their
    /// edges inside the union count too (they are ring edges, not boundary of the union).
    pub fn distance_to_boundary(&self, p: [f64; 2], max_radius: f64) -> Option<f64> {
        if max_radius.is_nan() || max_radius < 0.0 || !p[0].is_finite() || !p[1].is_finite() {
            return None;
        }
        let g = &self.grid;
        let gx1 = g.origin[0] + g.nx as f64 * g.cell;
        let gy1 = g.origin[1] + g.ny as f64 * g.cell;
        let ddx = (g.origin[0] - p[0]).max(p[0] - gx1).max(0.0);
        let ddy = (g.origin[1] - p[1]).max(p[1] - gy1).max(0.0);
        if ddx.hypot(ddy) > max_radius {
            return None;
        }
        let mut best2 = f64::INFINITY;
        for ring in g.rings(p) {
            let lb = ring.lower_bound;
            if lb > max_radius || lb * lb > best2 {
                break;
            }
            ring.for_each_cell(|k| {
                for s in self.cells.get(k) {
                    best2 = best2.min(seg_dist2(p, s.a, s.b));
                }
            });
        }
        let d = best2.sqrt();
        (d <= max_radius).then_some(d)
    }

    /// How far `p` is outside the drivable area, metres: 0 when inside; otherwise the
    /// distance to the nearest ring edge, searched up to [`OUTSIDE_SEARCH_RADIUS`] (50 m) and
    /// `f64::INFINITY` beyond (and for NaN points). Off-road test: `outside_by(corner) > tol`.
    #[inline]
    pub fn outside_by(&self, p: [f64; 2]) -> f64 {
        if self.contains(p) {
            return 0.0;
        }
        self.outside_distance(p)
    }

    /// [`Self::outside_by`] of a point known to be outside.
    fn outside_distance(&self, p: [f64; 2]) -> f64 {
        self.distance_to_boundary(p, OUTSIDE_SEARCH_RADIUS)
            .unwrap_or(f64::INFINITY)
    }

    /// Whether any of `ps` is more than `tol` outside (`outside_by(p) > tol`), with the
    /// inside tests of points that share a cell done in one pass ([`Self::contains_all`]).
    ///
    /// For `0 ≤ tol < 50 m` an outside point is more than `tol` outside unless an edge lies
    /// within `tol` of it ([`Self::edge_within`]), which needs no search in rings out to
    /// [`OUTSIDE_SEARCH_RADIUS`].
    pub fn any_outside_by<const N: usize>(&self, ps: &[[f64; 2]; N], tol: f64) -> bool {
        let inside = self.contains_all(ps);
        let near = (0.0..OUTSIDE_SEARCH_RADIUS - 1e-3).contains(&tol);
        ps.iter().zip(inside).any(|(&p, inside)| {
            !inside
                && if near {
                    !self.edge_within(p, tol)
                } else {
                    self.outside_distance(p) > tol
                }
        })
    }

    /// Whether some ring edge's distance to `p`, as [`Self::distance_to_boundary`] computes
    /// it (the square root of [`seg_dist2`]), is at most `tol` (`0 ≤ tol`): the same as
    /// that nearest distance being at most `tol`, since the square root keeps order. Only
    /// the cells within `r = tol` + 1 mm of `p` can hold such an edge (each edge is
    /// registered in every cell it touches), and only edges whose bounding box comes within
    /// `r` of `p` are measured: an edge farther than `r` is farther than `tol` far above
    /// rounding.
    fn edge_within(&self, p: [f64; 2], tol: f64) -> bool {
        let r = tol + 1e-3;
        let (lo, hi) = ([p[0] - r, p[1] - r], [p[0] + r, p[1] + r]);
        let mut found = false;
        self.grid.cells_in_box(lo, hi, |k| {
            found = found
                || self.cells.get(k).iter().any(|s| {
                    s.a[0].max(s.b[0]) >= lo[0]
                        && s.a[0].min(s.b[0]) <= hi[0]
                        && s.a[1].max(s.b[1]) >= lo[1]
                        && s.a[1].min(s.b[1]) <= hi[1]
                        && seg_dist2(p, s.a, s.b).sqrt() <= tol
                });
        });
        found
    }

    /// Signed distance (m) along the ray from `origin` in the unit direction `dir` to where
    /// it first leaves the drivable area (origin inside: positive) or enters it (origin
    /// outside: negative), searched up to `max` metres; `±max` when nothing changes within
    /// it. Only the grid cells the ray passes are tested.
    ///
    /// The observation casts 16 rays from one origin: whether the origin is inside is kept
    /// per thread for the last (area, origin) asked, so it is computed once, not per ray. The
    /// hits are tested nearest first by picking the minimum each time (the first one usually
    /// answers), not by sorting them all; the answer is the same as testing them in sorted
    /// order, since the test depends on `t` only.
    pub fn ray_boundary(&self, origin: [f64; 2], dir: [f64; 2], max: f64) -> f64 {
        let inside = self.contains_cached(origin);
        let end = [origin[0] + dir[0] * max, origin[1] + dir[1] * max];
        // The nearest pending hit at or before `limit` that changes inside/outside, nearest
        // first; hits tested and not changing it are dropped.
        let settle = |ts: &mut Vec<f64>, limit: f64| -> Option<f64> {
            loop {
                if ts.is_empty() {
                    return None;
                }
                let mut m = 0;
                for (i, &t) in ts.iter().enumerate().skip(1) {
                    if t.total_cmp(&ts[m]).is_lt() {
                        m = i;
                    }
                }
                if ts[m] > limit {
                    return None;
                }
                let t = ts.swap_remove(m);
                let q = t + 1e-6;
                let p = [origin[0] + dir[0] * q, origin[1] + dir[1] * q];
                if self.contains(p) != inside {
                    return Some(if inside { t } else { -t });
                }
            }
        };
        RAY_HITS.with_borrow_mut(|ts| {
            ts.clear();
            // Once the walk has left a cell, every hit before the point where it left is
            // known (an edge is registered in every cell it comes within `CELL_MARGIN` of),
            // so those can be settled without walking further.
            let hit = self.grid.cells_along_until(origin, end, |k, exit| {
                for s in self.cells.get(k) {
                    if let Some(t) = ray_segment_culled(origin, dir, max, s.a, s.b) {
                        ts.push(t);
                    }
                }
                match settle(ts, exit * max - RAY_SETTLE_MARGIN_M) {
                    Some(d) => std::ops::ControlFlow::Break(d),
                    None => std::ops::ControlFlow::Continue(()),
                }
            });
            hit.or_else(|| settle(ts, f64::INFINITY))
                .unwrap_or(if inside { max } else { -max })
        })
    }

    /// [`Self::contains`], remembered per thread for the last (area id, origin bits).
    fn contains_cached(&self, p: [f64; 2]) -> bool {
        let key = (self.id, [p[0].to_bits(), p[1].to_bits()]);
        LAST_CONTAINS.with(|c| match c.get() {
            Some((k, inside)) if k == key => inside,
            _ => {
                let inside = self.contains(p);
                c.set(Some((key, inside)));
                inside
            }
        })
    }

    /// Ring edges `[a, b]` intersecting the closed box `[min, max]` (m), each once, in input
    /// order. For drawing the outline near an episode.
    pub fn edges_near(&self, min: [f64; 2], max: [f64; 2]) -> Vec<[[f64; 2]; 2]> {
        let mut ids: Vec<u32> = Vec::new();
        self.grid.cells_in_box(min, max, |k| {
            ids.extend(self.cells.get(k).iter().map(|s| s.id));
        });
        ids.sort_unstable();
        ids.dedup();
        ids.into_iter()
            .map(|e| self.edges[e as usize])
            .filter(|&[a, b]| seg_intersects_box(a, b, min, max))
            .collect()
    }
}

/// Every ring edge (zero-length edges dropped) with its polygon, and the bounds; rings are
/// closed in place. Errors: no polygons, an empty polygon, a non-finite vertex, a ring with
/// fewer than 3 distinct vertices.
#[allow(clippy::type_complexity)]
fn collect_edges(
    polygons: &mut [Polygon],
    name: &str,
) -> Result<(Vec<[[f64; 2]; 2]>, Vec<u32>, [f64; 2], [f64; 2])> {
    if polygons.is_empty() {
        bail!("{name}: no polygons");
    }
    if polygons.len() > u32::MAX as usize {
        bail!("{name}: too many polygons");
    }
    let mut edges: Vec<[[f64; 2]; 2]> = Vec::new();
    let mut edge_poly: Vec<u32> = Vec::new();
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    for (pi, poly) in polygons.iter_mut().enumerate() {
        if poly.is_empty() {
            bail!("{name}: polygon {pi} has no rings");
        }
        for (ri, ring) in poly.iter_mut().enumerate() {
            for (vi, v) in ring.iter().enumerate() {
                if !v[0].is_finite() || !v[1].is_finite() {
                    bail!(
                        "{name}: polygon {pi} ring {ri} vertex {vi} has a non-finite coordinate {v:?}"
                    );
                }
                for k in 0..2 {
                    lo[k] = lo[k].min(v[k]);
                    hi[k] = hi[k].max(v[k]);
                }
            }
            if ring.len() >= 2 && ring.first() != ring.last() {
                let first = ring[0];
                ring.push(first);
            }
            let mut distinct: Vec<[f64; 2]> = ring.clone();
            distinct.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
            distinct.dedup();
            if distinct.len() < 3 {
                bail!("{name}: polygon {pi} ring {ri} has fewer than 3 distinct vertices");
            }
            for w in ring.windows(2) {
                if w[0] != w[1] {
                    edges.push([w[0], w[1]]);
                    edge_poly.push(pi as u32);
                }
            }
        }
    }
    if edges.len() >= u32::MAX as usize {
        bail!("{name}: too many edges");
    }
    Ok((edges, edge_poly, lo, hi))
}

/// The edges registered in every cell they touch (within [`CELL_MARGIN`]), in edge order.
fn register_edges(grid: &Grid, edges: &[[[f64; 2]; 2]], name: &str) -> Result<CellLists<u32>> {
    let mut pairs: Vec<(u32, u32)> = Vec::new(); // (cell, edge)
    let m = [CELL_MARGIN, CELL_MARGIN];
    for (e, &[a, b]) in edges.iter().enumerate() {
        let lo = [a[0].min(b[0]) - m[0], a[1].min(b[1]) - m[1]];
        let hi = [a[0].max(b[0]) + m[0], a[1].max(b[1]) + m[1]];
        let (i0, j0) = grid.cell_clamped(lo);
        let (i1, j1) = grid.cell_clamped(hi);
        for j in j0..=j1 {
            for i in i0..=i1 {
                let l = grid.cell_min(i, j);
                let blo = [l[0] - CELL_MARGIN, l[1] - CELL_MARGIN];
                let bhi = [
                    l[0] + grid.cell + CELL_MARGIN,
                    l[1] + grid.cell + CELL_MARGIN,
                ];
                if seg_intersects_box(a, b, blo, bhi) {
                    pairs.push((grid.index(i, j) as u32, e as u32));
                }
            }
        }
    }
    if pairs.len() >= u32::MAX as usize {
        bail!("{name}: grid index too large");
    }
    Ok(CellLists::from_pairs(grid.n_cells(), pairs))
}

/// Each cell's edges as [`CellSeg`]s: the local numbering of their polygons within the
/// cell and the cell centre's +y-ray crossing; plus the number of local polygons per cell.
fn local_segments(
    grid: &Grid,
    edge_cells: &CellLists<u32>,
    edges: &[[[f64; 2]; 2]],
    edge_poly: &[u32],
    n_polygons: usize,
) -> (CellLists<CellSeg>, Vec<u32>) {
    let mut local_of = vec![u32::MAX; n_polygons];
    let mut local_count = vec![0u32; grid.n_cells()];
    let cells = edge_cells.map_cells(|k, ids| {
        let c = grid.cell_center(k % grid.nx, k / grid.nx);
        let mut used: Vec<u32> = Vec::new();
        let segs = ids
            .iter()
            .map(|&e| {
                let p = edge_poly[e as usize];
                if local_of[p as usize] == u32::MAX {
                    local_of[p as usize] = used.len() as u32;
                    used.push(p);
                }
                let [a, b] = edges[e as usize];
                CellSeg {
                    a,
                    b,
                    id: e,
                    local: local_of[p as usize],
                    center_up: up_of(a, b, c),
                }
            })
            .collect();
        local_count[k] = used.len() as u32;
        for p in used {
            local_of[p as usize] = u32::MAX;
        }
        segs
    });
    (cells, local_count)
}

/// Per-cell state of the cell centre: the bit mask of local polygons containing it, the
/// cell kind, and the overflow cells' reference sets; by +y rays, one grid column at a time.
#[allow(clippy::type_complexity)]
fn centre_parity(
    grid: &Grid,
    cells: &CellLists<CellSeg>,
    edges: &[[[f64; 2]; 2]],
    edge_poly: &[u32],
    local_count: &[u32],
    n_polygons: usize,
) -> (Vec<u64>, Vec<u8>, Vec<(u32, Vec<u32>)>) {
    let n_cells = grid.n_cells();
    let mut cell_mask = vec![0u64; n_cells];
    let mut cell_kind = vec![KIND_NORMAL; n_cells];
    let mut overflow: Vec<(u32, Vec<u32>)> = Vec::new();
    let mut parity = vec![false; n_polygons];
    let mut local_of = vec![u32::MAX; n_polygons];
    let mut column: Vec<u32> = Vec::new();
    for i in 0..grid.nx {
        let cx = grid.cell_center(i, 0)[0];
        column.clear();
        column.extend(
            edges
                .iter()
                .enumerate()
                .filter(|(_, [a, b])| (a[0] > cx) != (b[0] > cx))
                .map(|(e, _)| e as u32),
        );
        for j in 0..grid.ny {
            let k = grid.index(i, j);
            let c = grid.cell_center(i, j);
            let mut odd: Vec<u32> = Vec::new();
            for &e in &column {
                let [a, b] = edges[e as usize];
                if up_of(a, b, c) {
                    let p = edge_poly[e as usize] as usize;
                    parity[p] = !parity[p];
                    odd.push(p as u32);
                }
            }
            // `odd` lists toggled polygons (with repeats); keep those with odd parity.
            odd.retain(|&p| {
                let keep = parity[p as usize];
                parity[p as usize] = false;
                keep
            });
            if odd.is_empty() {
                continue;
            }
            for s in cells.get(k) {
                local_of[edge_poly[s.id as usize] as usize] = s.local;
            }
            let mut full = false;
            let mut refs: Vec<u32> = Vec::new();
            for &p in &odd {
                match local_of[p as usize] {
                    u32::MAX => full = true,
                    l => refs.push(l),
                }
            }
            for s in cells.get(k) {
                local_of[edge_poly[s.id as usize] as usize] = u32::MAX;
            }
            if full {
                cell_kind[k] = KIND_FULL;
            } else if local_count[k] as usize > MASK_BITS {
                cell_kind[k] = KIND_OVERFLOW;
                refs.sort_unstable();
                overflow.push((k as u32, refs));
            } else {
                cell_mask[k] = refs.iter().fold(0u64, |m, &l| m | (1u64 << l));
            }
        }
    }
    // Overflow cells whose centre is outside every local polygon still need the slow path.
    for k in 0..n_cells {
        if cell_kind[k] == KIND_NORMAL && local_count[k] as usize > MASK_BITS {
            cell_kind[k] = KIND_OVERFLOW;
            overflow.push((k as u32, Vec::new()));
        }
    }
    overflow.sort_unstable_by_key(|(k, _)| *k);
    (cell_mask, cell_kind, overflow)
}

/// [`ray_segment`], with the same answers, skipping its two divisions where the products
/// alone decide: a quotient `n / den` is certainly negative when the signs differ and
/// `|n| ≥ |den|·1e-300` (no underflow to −0), and certainly above `m` when the signs agree
/// and `|n| > |den|·m·(1 + 1e-12)` (rounding of the product is ~1e-16).
#[inline(always)]
pub fn ray_segment_culled(
    origin: [f64; 2],
    dir: [f64; 2],
    max: f64,
    a: [f64; 2],
    b: [f64; 2],
) -> Option<f64> {
    let [den, tn, un] = ray_products(origin, dir, a, b);
    let ad = den.abs();
    // Bitwise `&` and `|` (every comparison evaluated): the outcome is data-dependent, so
    // branching on each comparison mispredicts; the same truth value either way.
    let outside = |n: f64, m: f64| {
        let same = (n < 0.0) == (den < 0.0);
        (!same & (n != 0.0) & (n.abs() >= ad * 1e-300))
            | (same & (n.abs() > ad * m * (1.0 + 1e-12)))
    };
    if outside(un, 1.0) | outside(tn, max) {
        return None;
    }
    ray_hit([den, tn, un], max)
}

/// Ray parameter `t ∈ [0, max]` where the ray `origin + t·dir` (unit `dir`) meets segment
/// `a b`, if it does.
pub fn ray_segment(
    origin: [f64; 2],
    dir: [f64; 2],
    max: f64,
    a: [f64; 2],
    b: [f64; 2],
) -> Option<f64> {
    ray_hit(ray_products(origin, dir, a, b), max)
}

/// `[den, tn, un]` of ray `origin + t·dir` and segment `a b`: with `e = b − a` and
/// `w = a − origin`, `den = dir × e`, `tn = w × e`, `un = w × dir` (`t = tn / den`,
/// `u = un / den` along the segment).
#[inline(always)]
fn ray_products(origin: [f64; 2], dir: [f64; 2], a: [f64; 2], b: [f64; 2]) -> [f64; 3] {
    let e = [b[0] - a[0], b[1] - a[1]];
    let w = [a[0] - origin[0], a[1] - origin[1]];
    [
        dir[0] * e[1] - dir[1] * e[0],
        w[0] * e[1] - w[1] * e[0],
        w[0] * dir[1] - w[1] * dir[0],
    ]
}

/// The hit of [`ray_products`]: `t = tn / den` when the ray and the segment are not
/// parallel, `t ∈ [0, max]` and `u = un / den ∈ [0, 1]`.
#[inline(always)]
fn ray_hit([den, tn, un]: [f64; 3], max: f64) -> Option<f64> {
    if den.abs() < 1e-12 {
        return None;
    }
    let t = tn / den;
    let u = un / den;
    (t >= 0.0 && t <= max && (0.0..=1.0).contains(&u)).then_some(t)
}

/// Whether edge `s` flips its polygon's parity between the cell centre and `p`, along
/// `p → q = (cx, p.y)` (+x-ray crossings at p vs q) and `q → c` (+y-ray crossings at q vs c).
#[inline(always)]
fn toggles(s: &CellSeg, p: [f64; 2], cx: f64) -> bool {
    let (a, b) = (s.a, s.b);
    let dx = b[0] - a[0];
    let dy = b[1] - a[1];
    let t = dx * (p[1] - a[1]);
    // cross(a, b, q) with q = (cx, p.y).
    let cq = t - dy * (cx - a[0]);
    // Every test evaluated and combined with bitwise operators, not branched on (each is
    // data-dependent): the truth value of crossing the +x ray's span (p → q) and then the
    // +y ray's (q → c), each only where the edge spans it.
    let cp = t - dy * (p[0] - a[0]);
    let up = dy > 0.0;
    let (rp, rq) = (strictly_signed(up, cp), strictly_signed(up, cq));
    let spans_y = (a[1] > p[1]) != (b[1] > p[1]);
    let uq = strictly_signed(!(dx > 0.0), cq);
    let spans_x = (a[0] > cx) != (b[0] > cx);
    (spans_y & (rp != rq)) ^ (spans_x & (uq != s.center_up))
}

/// `v > 0` where `positive`, else `v < 0`, without a branch on either.
#[inline(always)]
fn strictly_signed(positive: bool, v: f64) -> bool {
    (positive & (v > 0.0)) | (!positive & (v < 0.0))
}

/// Malformed-JSON error with file, line and column, and a hint for NaN/Infinity literals.
fn json_error(s: &str, origin: &str, e: serde_json::Error) -> anyhow::Error {
    let (line, col) = (e.line(), e.column());
    let mut hint = "";
    if let Some(text) = s.lines().nth(line.saturating_sub(1)) {
        let lo = col.saturating_sub(12).min(text.len());
        let hi = (col + 12).min(text.len());
        let near = text.get(lo..hi).unwrap_or("").to_ascii_lowercase();
        if near.contains("nan") || near.contains("inf") {
            hint = " (non-finite numbers such as NaN or Infinity are not valid JSON/GeoJSON coordinates)";
        }
    }
    anyhow!("{origin}: malformed JSON at line {line}, column {col}: {e}{hint}")
}

fn parse_geometry(v: &Value, path: &str, origin: &str, out: &mut Vec<Polygon>) -> Result<()> {
    let obj = v.as_object().ok_or_else(|| {
        anyhow!(
            "{origin}: {path}: expected a GeoJSON object, found {}",
            kind_of(v)
        )
    })?;
    let ty = obj
        .get("type")
        .and_then(Value::as_str)
        .ok_or_else(|| anyhow!("{origin}: {path}: missing or non-string \"type\""))?;
    let field = |name: &str| -> Result<&Vec<Value>> {
        match obj.get(name) {
            Some(Value::Array(a)) => Ok(a),
            Some(other) => bail!(
                "{origin}: {path}.{name}: expected an array, found {}",
                kind_of(other)
            ),
            None => bail!("{origin}: {path}: {ty} without \"{name}\""),
        }
    };
    match ty {
        "MultiPolygon" => {
            for (i, poly) in field("coordinates")?.iter().enumerate() {
                out.push(parse_polygon(
                    poly,
                    &format!("{path}.coordinates[{i}]"),
                    origin,
                )?);
            }
        }
        "Polygon" => {
            let coords = obj
                .get("coordinates")
                .ok_or_else(|| anyhow!("{origin}: {path}: Polygon without \"coordinates\""))?;
            out.push(parse_polygon(
                coords,
                &format!("{path}.coordinates"),
                origin,
            )?);
        }
        "Feature" => match obj.get("geometry") {
            None | Some(Value::Null) => {}
            Some(g) => parse_geometry(g, &format!("{path}.geometry"), origin, out)?,
        },
        "FeatureCollection" => {
            for (i, f) in field("features")?.iter().enumerate() {
                parse_geometry(f, &format!("{path}.features[{i}]"), origin, out)?;
            }
        }
        "GeometryCollection" => {
            for (i, g) in field("geometries")?.iter().enumerate() {
                parse_geometry(g, &format!("{path}.geometries[{i}]"), origin, out)?;
            }
        }
        other => bail!(
            "{origin}: {path}: unsupported GeoJSON type \"{other}\" (expected MultiPolygon, Polygon, Feature, FeatureCollection or GeometryCollection)"
        ),
    }
    Ok(())
}

fn parse_polygon(v: &Value, path: &str, origin: &str) -> Result<Polygon> {
    let rings = v.as_array().ok_or_else(|| {
        anyhow!(
            "{origin}: {path}: expected an array of rings, found {}",
            kind_of(v)
        )
    })?;
    if rings.is_empty() {
        bail!("{origin}: {path}: polygon with no rings");
    }
    let mut out = Vec::with_capacity(rings.len());
    for (r, ring) in rings.iter().enumerate() {
        let rp = format!("{path}[{r}]");
        let pts = ring.as_array().ok_or_else(|| {
            anyhow!(
                "{origin}: {rp}: expected an array of positions, found {}",
                kind_of(ring)
            )
        })?;
        let mut verts = Vec::with_capacity(pts.len());
        for (k, pt) in pts.iter().enumerate() {
            let bad = || {
                anyhow!(
                    "{origin}: {rp}[{k}]: expected a position [x, y], found {}",
                    short(pt)
                )
            };
            let arr = pt.as_array().ok_or_else(bad)?;
            if arr.len() < 2 {
                return Err(bad());
            }
            let x = arr[0].as_f64().ok_or_else(bad)?;
            let y = arr[1].as_f64().ok_or_else(bad)?;
            if !x.is_finite() || !y.is_finite() {
                bail!("{origin}: {rp}[{k}]: non-finite coordinate [{x}, {y}]");
            }
            if x.abs() > MAX_ABS_COORDINATE_M || y.abs() > MAX_ABS_COORDINATE_M {
                bail!(
                    "{origin}: {rp}[{k}]: coordinate [{x:?}, {y:?}] is outside the physical range: \
                     positions must lie within ±{MAX_ABS_COORDINATE_M:e} m"
                );
            }
            verts.push([x, y]);
        }
        if verts.len() < 3 {
            bail!(
                "{origin}: {rp}: ring with {} positions (need at least 3 distinct vertices)",
                verts.len()
            );
        }
        out.push(verts);
    }
    Ok(out)
}

fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn short(v: &Value) -> String {
    let s = v.to_string();
    if s.len() > 60 {
        format!("{}…", &s[..s.floor_char_boundary(60)])
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    /// Brute force: inside any polygon, even-odd over its rings, classic crossing formula.
    fn brute_contains(polys: &[Polygon], p: [f64; 2]) -> bool {
        polys.iter().any(|poly| {
            let mut inside = false;
            for ring in poly {
                for w in ring.windows(2) {
                    let (a, b) = (w[0], w[1]);
                    if (a[1] > p[1]) != (b[1] > p[1]) {
                        let x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1]);
                        if p[0] < x {
                            inside = !inside;
                        }
                    }
                }
            }
            inside
        })
    }

    /// Brute force with the index's own crossing predicate ([`right_of`]): must agree with
    /// `contains` even for points within rounding of (or exactly on) diagonal edges.
    fn brute_contains_exact_rule(polys: &[Polygon], p: [f64; 2]) -> bool {
        polys.iter().any(|poly| {
            poly.iter()
                .flat_map(|ring| ring.windows(2))
                .filter(|w| right_of(w[0], w[1], p))
                .count()
                % 2
                == 1
        })
    }

    /// Points on edges (interpolated, so within rounding of the edge), and vertices.
    fn points_on_edges(area: &DrivableArea, n: usize, seed: u64) -> Vec<[f64; 2]> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..n)
            .map(|k| {
                let [a, b] = area.edges[rng.random_range(0..area.edges.len())];
                if k % 10 == 0 {
                    return a;
                }
                let t: f64 = rng.random_range(0.0..1.0);
                [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
            })
            .collect()
    }

    fn brute_dist(polys: &[Polygon], p: [f64; 2]) -> f64 {
        let mut best = f64::INFINITY;
        for poly in polys {
            for ring in poly {
                for w in ring.windows(2) {
                    if w[0] != w[1] {
                        best = best.min(seg_dist2(p, w[0], w[1]));
                    }
                }
            }
        }
        best.sqrt()
    }

    fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<[f64; 2]> {
        vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]
    }

    /// Square with a square hole, an island in the hole, an L-shape, a rectangle overlapping
    /// the L-shape, a diamond and a rotated star-ish polygon crossing grid lines at odd angles.
    fn synthetic() -> Vec<Polygon> {
        let mut star = Vec::new();
        for k in 0..=14 {
            let ang = k as f64 * std::f64::consts::TAU / 14.0 + 0.1;
            let r = if k % 2 == 0 { 40.0 } else { 17.0 };
            star.push([250.0 + r * ang.cos(), 60.0 + r * ang.sin()]);
        }
        *star.last_mut().unwrap() = star[0];
        vec![
            vec![rect(0.0, 0.0, 100.0, 100.0), rect(30.0, 30.0, 70.0, 70.0)],
            vec![rect(45.0, 45.0, 55.0, 55.0)],
            vec![vec![
                [120.0, 0.0],
                [200.0, 0.0],
                [200.0, 20.0],
                [140.0, 20.0],
                [140.0, 100.0],
                [120.0, 100.0],
                [120.0, 0.0],
            ]],
            vec![rect(130.0, 10.0, 160.0, 40.0)],
            vec![vec![
                [50.0, 110.0],
                [80.0, 140.0],
                [50.0, 170.0],
                [20.0, 140.0],
                [50.0, 110.0],
            ]],
            vec![star],
        ]
    }

    #[test]
    fn contains_matches_brute_force_synthetic() {
        let polys = synthetic();
        let area = DrivableArea::from_polygons(polys.clone(), "synthetic").unwrap();
        let mut rng = StdRng::seed_from_u64(1);
        let mut n_in = 0;
        for _ in 0..10_000 {
            let p = [
                rng.random_range(-20.0..320.0),
                rng.random_range(-20.0..190.0),
            ];
            let got = area.contains(p);
            assert_eq!(got, brute_contains(&polys, p), "at {p:?}");
            n_in += got as usize;
        }
        assert!(n_in > 1500 && n_in < 8000, "{n_in}");
        for p in points_on_edges(&area, 5000, 12) {
            assert_eq!(
                area.contains(p),
                brute_contains_exact_rule(&polys, p),
                "on edge at {p:?}"
            );
        }
        // Lattice points, many exactly on (axis-aligned) edges, vertices and cell lines: the
        // half-open rule must still match brute force for axis-aligned geometry.
        let axis_aligned: Vec<Polygon> = polys[..4].to_vec();
        let area = DrivableArea::from_polygons(axis_aligned.clone(), "lattice").unwrap();
        for xi in -10..=420 {
            for yi in -10..=220 {
                let p = [xi as f64 * 0.5, yi as f64 * 0.5];
                assert_eq!(
                    area.contains(p),
                    brute_contains(&axis_aligned, p),
                    "at {p:?}"
                );
            }
        }
        // Specific points.
        let area = DrivableArea::from_polygons(polys, "synthetic").unwrap();
        assert!(area.contains([10.0, 10.0]));
        assert!(!area.contains([40.0, 40.0])); // hole
        assert!(area.contains([50.0, 50.0])); // island in the hole
        assert!(area.contains([150.0, 30.0])); // overlap of L and rectangle: union, not XOR
        assert!(area.contains([125.0, 90.0]));
        assert!(!area.contains([170.0, 50.0]));
        assert!(!area.contains([-1000.0, 0.0]));
        assert!(!area.contains([f64::NAN, 0.0]));
    }

    #[test]
    fn distance_and_outside_by_match_brute_force() {
        let polys = synthetic();
        let area = DrivableArea::from_polygons(polys.clone(), "synthetic").unwrap();
        let mut rng = StdRng::seed_from_u64(2);
        for _ in 0..5000 {
            let p = [
                rng.random_range(-80.0..380.0),
                rng.random_range(-80.0..250.0),
            ];
            let bd = brute_dist(&polys, p);
            for r in [0.5, 7.0, 23.0, 1e9] {
                match area.distance_to_boundary(p, r) {
                    Some(d) => assert!((d - bd).abs() < 1e-9 && d <= r, "{p:?} r={r} {d} vs {bd}"),
                    None => assert!(bd > r, "{p:?} r={r} brute {bd}"),
                }
            }
            let ob = area.outside_by(p);
            if brute_contains(&polys, p) {
                assert_eq!(ob, 0.0);
            } else if bd <= OUTSIDE_SEARCH_RADIUS {
                assert!((ob - bd).abs() < 1e-9, "{p:?} {ob} {bd}");
            } else {
                assert_eq!(ob, f64::INFINITY);
            }
        }
        // Far outside the grid.
        assert_eq!(area.distance_to_boundary([-5000.0, 0.0], 100.0), None);
        let d = area.distance_to_boundary([-5000.0, 50.0], 1e9).unwrap();
        assert!((d - 5000.0).abs() < 1e-9);
        assert_eq!(area.distance_to_boundary([f64::NAN, 0.0], 10.0), None);
        assert_eq!(area.outside_by([f64::NAN, 0.0]), f64::INFINITY);
    }

    #[test]
    fn edges_near_matches_brute_force() {
        let polys = synthetic();
        let area = DrivableArea::from_polygons(polys, "synthetic").unwrap();
        let mut rng = StdRng::seed_from_u64(3);
        for _ in 0..500 {
            let c = [
                rng.random_range(-50.0..350.0),
                rng.random_range(-50.0..220.0),
            ];
            let h = [rng.random_range(0.0..40.0), rng.random_range(0.0..40.0)];
            let (lo, hi) = ([c[0] - h[0], c[1] - h[1]], [c[0] + h[0], c[1] + h[1]]);
            let got = area.edges_near(lo, hi);
            let want: Vec<_> = area
                .edges
                .iter()
                .copied()
                .filter(|&[a, b]| seg_intersects_box(a, b, lo, hi))
                .collect();
            assert_eq!(got, want);
        }
        let (lo, hi) = area.bounds();
        assert_eq!(area.edges_near(lo, hi).len(), area.num_edges());
        assert!(
            area.edges_near([1e6, 1e6], [1e6 + 1.0, 1e6 + 1.0])
                .is_empty()
        );
    }

    #[test]
    fn many_overlapping_polygons_in_one_cell() {
        // 80 overlapping tiny squares in one cell exceed the 64-bit mask: slow path.
        let mut polys: Vec<Polygon> = (0..80)
            .map(|k| {
                let o = k as f64 * 0.05;
                vec![rect(1.0 + o, 1.0 + o, 2.0 + o, 2.0 + o)]
            })
            .collect();
        polys.push(vec![rect(0.0, 0.0, 30.0, 30.0), rect(0.5, 0.5, 8.0, 8.0)]);
        let area = DrivableArea::from_polygons(polys.clone(), "many").unwrap();
        assert!(!area.overflow.is_empty());
        let mut rng = StdRng::seed_from_u64(4);
        for _ in 0..5000 {
            let p = [rng.random_range(-1.0..12.0), rng.random_range(-1.0..12.0)];
            assert_eq!(area.contains(p), brute_contains(&polys, p), "at {p:?}");
        }
    }

    #[test]
    fn parses_geojson_variants() {
        let poly = r#"{"type":"Polygon","coordinates":[[[0,0],[10,0],[10,10],[0,10],[0,0]],[[2,2],[4,2],[4,4],[2,4],[2,2]]]}"#;
        let a = DrivableArea::from_geojson_str(poly, "poly").unwrap();
        assert!(a.contains([5.0, 5.0]) && !a.contains([3.0, 3.0]));
        assert_eq!(a.bounds(), ([0.0, 0.0], [10.0, 10.0]));
        assert_eq!(a.num_edges(), 8);
        let feat = format!(r#"{{"type":"Feature","properties":{{}},"geometry":{poly}}}"#);
        assert!(
            DrivableArea::from_geojson_str(&feat, "feat")
                .unwrap()
                .contains([5.0, 5.0])
        );
        let multi = r#"{"type":"MultiPolygon","coordinates":[[[[20,0],[30,0],[30,10],[20,0]]]]}"#;
        let fc = format!(
            r#"{{"type":"FeatureCollection","features":[{feat},{{"type":"Feature","geometry":{multi}}}]}}"#
        );
        let a = DrivableArea::from_geojson_str(&fc, "fc").unwrap();
        assert!(a.contains([5.0, 5.0]) && a.contains([28.0, 2.0]) && !a.contains([15.0, 5.0]));
        assert_eq!(a.polygons().len(), 2);
        // Open ring closed implicitly.
        let open = r#"{"type":"Polygon","coordinates":[[[0,0],[10,0],[10,10]]]}"#;
        let a = DrivableArea::from_geojson_str(open, "open").unwrap();
        assert!(a.contains([8.0, 2.0]) && !a.contains([2.0, 8.0]));
    }

    #[test]
    fn error_messages() {
        let err = |s: &str| {
            format!(
                "{:#}",
                DrivableArea::from_geojson_str(s, "x.geojson").unwrap_err()
            )
        };
        let e =
            err("{\"type\": \"MultiPolygon\",\n \"coordinates\": [[[[0, 0], [1, 0]\n [1, 1]]]]}");
        assert!(
            e.contains("x.geojson") && e.contains("line 3") && e.contains("column"),
            "{e}"
        );
        let e = err(r#"{"type":"Point","coordinates":[0,0]}"#);
        assert!(e.contains("unsupported GeoJSON type \"Point\""), "{e}");
        let e = err(r#"{"type":"Polygon","coordinates":[[[0,0],[1,"a"],[1,1],[0,0]]]}"#);
        assert!(
            e.contains("$.coordinates[0][1]") && e.contains("expected a position"),
            "{e}"
        );
        let e = err(r#"{"type":"Polygon","coordinates":[[[0,0],[1,1],[0,0]]]}"#);
        assert!(e.contains("fewer than 3 distinct"), "{e}");
        let e = err(r#"{"type":"MultiPolygon"}"#);
        assert!(e.contains("without \"coordinates\""), "{e}");
        let e = err(r#"{"type":"FeatureCollection","features":[]}"#);
        assert!(e.contains("no polygons"), "{e}");
        let e = err(r#"[1,2]"#);
        assert!(e.contains("expected a GeoJSON object"), "{e}");
        let e = err(r#"{"type":"Polygon","coordinates":[[[0,0],[1e999,0],[1,1],[0,0]]]}"#);
        assert!(e.contains("x.geojson"), "{e}");
        // Programmatic non-finite input.
        let e = format!(
            "{:#}",
            DrivableArea::from_polygons(
                vec![vec![vec![[0.0, 0.0], [f64::INFINITY, 0.0], [1.0, 1.0]]]],
                "prog"
            )
            .unwrap_err()
        );
        assert!(e.contains("non-finite"), "{e}");
    }

    #[test]
    fn file_errors() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nope.geojson");
        let e = format!("{:#}", DrivableArea::load(&missing).unwrap_err());
        assert!(e.contains("nope.geojson"), "{e}");
        let nan = dir.path().join("nan.geojson");
        std::fs::write(
            &nan,
            "{\"type\": \"MultiPolygon\", \"coordinates\": [[[[0, 0], [NaN, 0], [1, 1], [0, 0]]]]}",
        )
        .unwrap();
        let e = format!("{:#}", DrivableArea::load(&nan).unwrap_err());
        assert!(
            e.contains("nan.geojson") && e.contains("line 1") && e.contains("NaN"),
            "{e}"
        );
        let ok = dir.path().join("ok.geojson");
        std::fs::write(
            &ok,
            r#"{"type":"MultiPolygon","coordinates":[[[[0,0],[4,0],[4,4],[0,4],[0,0]]]]}"#,
        )
        .unwrap();
        let a = DrivableArea::load(&ok).unwrap();
        assert!(a.contains([1.0, 1.0]));
        assert!(a.name().ends_with("ok.geojson"));
    }

    fn dataroot() -> std::path::PathBuf {
        std::path::PathBuf::from(
            std::env::var("NUSCENES_DATAROOT")
                .expect("set NUSCENES_DATAROOT to the nuScenes root (the folder holding maps/drivable_area/*.geojson)"),
        )
    }

    const CITIES: [&str; 4] = [
        "boston-seaport",
        "singapore-onenorth",
        "singapore-queenstown",
        "singapore-hollandvillage",
    ];

    fn load_city(city: &str) -> DrivableArea {
        let path = dataroot()
            .join("maps/drivable_area")
            .join(format!("{city}.geojson"));
        DrivableArea::load(&path).unwrap_or_else(|e| panic!("{e:#}"))
    }

    /// Random points in the bounds plus points jittered within ±1 m of vertices (near edges).
    fn sample_points(area: &DrivableArea, n: usize, seed: u64) -> Vec<[f64; 2]> {
        let mut rng = StdRng::seed_from_u64(seed);
        let (lo, hi) = area.bounds();
        let verts: Vec<[f64; 2]> = area
            .polygons()
            .iter()
            .flatten()
            .flatten()
            .copied()
            .collect();
        (0..n)
            .map(|k| {
                if k % 2 == 0 {
                    [
                        rng.random_range(lo[0]..hi[0]),
                        rng.random_range(lo[1]..hi[1]),
                    ]
                } else {
                    let v = verts[rng.random_range(0..verts.len())];
                    [
                        v[0] + rng.random_range(-1.0..1.0),
                        v[1] + rng.random_range(-1.0..1.0),
                    ]
                }
            })
            .collect()
    }

    #[test]
    fn real_boston_matches_brute_force() {
        let area = load_city("boston-seaport");
        let polys = area.polygons().to_vec();
        let pts = sample_points(&area, 2000, 11);
        let mut n_in = 0;
        for &p in &pts {
            let got = area.contains(p);
            assert_eq!(got, brute_contains(&polys, p), "at {p:?}");
            n_in += got as usize;
            let bd = brute_dist(&polys, p);
            match area.distance_to_boundary(p, 20.0) {
                Some(d) => assert!((d - bd).abs() < 1e-9, "{p:?} {d} {bd}"),
                None => assert!(bd > 20.0),
            }
            let ob = area.outside_by(p);
            if got {
                assert_eq!(ob, 0.0);
            } else if bd <= OUTSIDE_SEARCH_RADIUS {
                assert!((ob - bd).abs() < 1e-9);
            } else {
                assert_eq!(ob, f64::INFINITY);
            }
        }
        assert!(n_in > 200 && n_in < 1800, "{n_in}");
        // Boundary points: same answer as ray casting with the same crossing rule.
        for p in points_on_edges(&area, 2000, 13) {
            assert_eq!(
                area.contains(p),
                brute_contains_exact_rule(&polys, p),
                "on edge at {p:?}"
            );
            assert!(area.outside_by(p) < 1e-9);
        }
    }

    #[test]
    fn real_maps_agree_with_brute_force() {
        for city in CITIES {
            let area = load_city(city);
            let polys = area.polygons().to_vec();
            for p in sample_points(&area, 400, 5) {
                assert_eq!(
                    area.contains(p),
                    brute_contains(&polys, p),
                    "{city} at {p:?}"
                );
            }
            assert!(
                area.num_edges() > 1000,
                "{city}: {} edges",
                area.num_edges()
            );
        }
    }

    /// The ray cast before the grid walk's fast path, over every edge: all hits sorted, the
    /// first after which containment differs from the origin's.
    fn brute_ray(area: &DrivableArea, origin: [f64; 2], dir: [f64; 2], max: f64) -> f64 {
        let inside = area.contains(origin);
        let mut ts: Vec<f64> = area
            .edges
            .iter()
            .filter_map(|&[a, b]| ray_segment(origin, dir, max, a, b))
            .collect();
        ts.sort_by(f64::total_cmp);
        for t in ts {
            let q = t + 1e-6;
            if area.contains([origin[0] + dir[0] * q, origin[1] + dir[1] * q]) != inside {
                return if inside { t } else { -t };
            }
        }
        if inside { max } else { -max }
    }

    /// The shared-cell inside test of several points equals `contains` point by point: the
    /// corners of ego-sized boxes (mostly one cell) and of spread quadruples (several).
    #[test]
    fn contains_all_equals_contains_per_point() {
        let (mut n, mut inside) = (0, 0);
        for c in CITIES {
            let area = load_city(c);
            let pts = sample_points(&area, 400, 5);
            for (k, &p) in pts.iter().enumerate() {
                let h = [2.3, 0.9, 7.0][k % 3];
                let corners = [
                    [p[0] - h, p[1] - 1.0],
                    [p[0] + h, p[1] - 1.0],
                    [p[0] + h, p[1] + 1.0],
                    [p[0] - h, p[1] + 1.0],
                ];
                let spread = [
                    p,
                    pts[(k + 1) % pts.len()],
                    corners[2],
                    pts[(k + 7) % pts.len()],
                ];
                for q in [corners, spread] {
                    let want = q.map(|x| area.contains(x));
                    assert_eq!(area.contains_all(&q), want, "{c} at {q:?}");
                    for tol in [0.0, 0.1, 0.3, 2.0, 60.0] {
                        assert_eq!(
                            area.any_outside_by(&q, tol),
                            q.iter().any(|x| area.outside_by(*x) > tol),
                            "{c} at {q:?}, tol {tol}"
                        );
                    }
                    n += 4;
                    inside += want.iter().filter(|b| **b).count();
                }
            }
        }
        assert!(
            inside > n / 4 && inside < n * 3 / 4,
            "{inside} of {n} inside"
        );
    }

    /// The culled ray-segment test equals the plain one bit for bit: on random segments, and
    /// on segments on a half-metre lattice with axis and diagonal rays, where the ray passes
    /// exactly through vertices, starts on edges and ends exactly on them.
    #[test]
    fn culled_ray_segment_equals_the_plain_test() {
        let mut rng = StdRng::seed_from_u64(5);
        let (mut n, mut hits) = (0, 0);
        let d = std::f64::consts::FRAC_1_SQRT_2;
        let dirs = [
            [1.0, 0.0],
            [0.0, 1.0],
            [-1.0, 0.0],
            [0.0, -1.0],
            [d, d],
            [-d, d],
        ];
        for case in 0..400_000 {
            let lattice = case % 2 == 0;
            let mut pt = |r: f64| -> [f64; 2] {
                if lattice {
                    [
                        (rng.random_range(-64..64) as f64) * 0.5,
                        (rng.random_range(-64..64) as f64) * 0.5,
                    ]
                } else {
                    [rng.random_range(-r..r), rng.random_range(-r..r)]
                }
            };
            let (origin, a, b) = (pt(5.0), pt(40.0), pt(40.0));
            let dir = if lattice {
                dirs[case / 2 % dirs.len()]
            } else {
                let th: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                [th.cos(), th.sin()]
            };
            let max = if case % 3 == 0 { 30.0 } else { 12.5 };
            let want = ray_segment(origin, dir, max, a, b);
            let got = ray_segment_culled(origin, dir, max, a, b);
            assert_eq!(
                got.map(f64::to_bits),
                want.map(f64::to_bits),
                "origin {origin:?} dir {dir:?} max {max} a {a:?} b {b:?}"
            );
            n += 1;
            hits += usize::from(want.is_some());
        }
        assert!(hits > n / 20, "{hits} hits of {n}");
    }

    /// 16 rays per origin (as the drivable input casts them) on every mini map, origins
    /// interleaved between two maps and repeated, against the brute-force reference, bit
    /// for bit.
    #[test]
    fn real_map_rays_match_brute_force() {
        let areas: Vec<DrivableArea> = CITIES.iter().map(|c| load_city(c)).collect();
        let dirs: Vec<[f64; 2]> = (0..16)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 16.0;
                [a.cos(), a.sin()]
            })
            .collect();
        let mut checked = 0;
        for (ai, area) in areas.iter().enumerate() {
            let other = &areas[(ai + 1) % areas.len()];
            let pts = sample_points(area, 100, 11);
            for (n, &p) in pts.iter().enumerate() {
                for (d, &dir) in dirs.iter().enumerate() {
                    let want = brute_ray(area, p, dir, 30.0);
                    assert_eq!(
                        area.ray_boundary(p, dir, 30.0).to_bits(),
                        want.to_bits(),
                        "{} at {p:?} dir {dir:?}",
                        area.name()
                    );
                    if d % 5 == 0 {
                        // Another map at the same origin, then another origin here: the
                        // origin cache must not answer for either.
                        let q = pts[(n + 1) % pts.len()];
                        assert_eq!(
                            other.ray_boundary(p, dir, 30.0).to_bits(),
                            brute_ray(other, p, dir, 30.0).to_bits()
                        );
                        assert_eq!(
                            area.ray_boundary(q, dir, 30.0).to_bits(),
                            brute_ray(area, q, dir, 30.0).to_bits()
                        );
                    }
                    checked += 1;
                }
            }
        }
        assert_eq!(checked, CITIES.len() * 100 * 16);
    }

    #[test]
    fn rays_to_the_boundary_of_a_corridor() {
        // A corridor 3.5 m wide along x (y from -1.75 to 1.75), 100 m long.
        let a = DrivableArea::from_polygons(
            vec![vec![vec![
                [0.0, -1.75],
                [100.0, -1.75],
                [100.0, 1.75],
                [0.0, 1.75],
            ]]],
            "corridor",
        )
        .unwrap();
        let left = a.ray_boundary([50.0, 0.0], [0.0, 1.0], 30.0);
        let right = a.ray_boundary([50.0, 0.0], [0.0, -1.0], 30.0);
        let ahead = a.ray_boundary([50.0, 0.0], [1.0, 0.0], 30.0);
        assert!(
            (left - 1.75).abs() < 1e-9 && (right - 1.75).abs() < 1e-9,
            "{left} {right}"
        );
        assert_eq!(ahead, 30.0);
        let d = std::f64::consts::FRAC_1_SQRT_2;
        assert!((a.ray_boundary([50.0, 0.0], [d, d], 30.0) - 1.75 * 2f64.sqrt()).abs() < 1e-9);
        // From outside, 2 m above the corridor, looking down: −(distance to entry).
        assert!((a.ray_boundary([50.0, 3.75], [0.0, -1.0], 30.0) + 2.0).abs() < 1e-9);
        assert_eq!(a.ray_boundary([50.0, 40.0], [0.0, 1.0], 30.0), -30.0);
    }
}
