//! The one spatial index of the map layer: a uniform grid over a bounding box, per-cell
//! item lists in one flat array, and nearest-first ring search. The drivable area
//! ([`super::drivable`]) stores polygon edges in it, the lane map ([`super::lanes`]) lane
//! segments.

use crate::util::search::pick_f64;

/// Upper bound on the number of grid cells; the cell size doubles until the grid fits.
pub const MAX_CELLS: usize = 1 << 22;

/// A uniform grid: lower-left corner, cell size (m), its inverse, and cell counts. Cell
/// `(i, j)` covers `[origin + (i, j)·cell, origin + (i + 1, j + 1)·cell)`; its index is
/// `j·nx + i`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Grid {
    pub origin: [f64; 2],
    pub cell: f64,
    pub inv_cell: f64,
    pub nx: usize,
    pub ny: usize,
}

/// `x.floor() as i64` without the libm call (baseline x86-64 has no rounding instruction):
/// the truncation, one less where it rounded up; the same for every f64, NaN (0) and the
/// saturated ends included.
#[inline]
pub fn floor_i64(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x {
        i.saturating_sub(1)
    } else {
        i
    }
}

impl Grid {
    /// A grid over the box `[lo, hi]` with `pad` spare cells on each side, cells of
    /// `cell_size` metres, doubled until there are at most [`MAX_CELLS`].
    pub fn covering(lo: [f64; 2], hi: [f64; 2], cell_size: f64, pad: usize) -> Grid {
        let dims = |cell: f64| {
            let n = |k: usize| (((hi[k] - lo[k]) / cell).floor() as usize + 1 + 2 * pad).max(1);
            (n(0), n(1))
        };
        let mut cell = cell_size;
        while {
            let (nx, ny) = dims(cell);
            nx.saturating_mul(ny) > MAX_CELLS
        } {
            cell *= 2.0;
        }
        let (nx, ny) = dims(cell);
        let pad = pad as f64 * cell;
        Grid {
            origin: [lo[0] - pad, lo[1] - pad],
            cell,
            inv_cell: 1.0 / cell,
            nx,
            ny,
        }
    }

    pub fn n_cells(&self) -> usize {
        self.nx * self.ny
    }

    #[inline(always)]
    pub fn index(&self, i: usize, j: usize) -> usize {
        j * self.nx + i
    }

    /// Cell of `p`, `None` outside the grid (or for NaN).
    #[inline(always)]
    pub fn cell_of(&self, p: [f64; 2]) -> Option<(usize, usize)> {
        let fx = (p[0] - self.origin[0]) * self.inv_cell;
        let fy = (p[1] - self.origin[1]) * self.inv_cell;
        if fx >= 0.0 && fy >= 0.0 && fx < self.nx as f64 && fy < self.ny as f64 {
            Some((fx as usize, fy as usize))
        } else {
            None
        }
    }

    /// Cell of `p`, clamped to the grid.
    pub fn cell_clamped(&self, p: [f64; 2]) -> (usize, usize) {
        let fx = ((p[0] - self.origin[0]) * self.inv_cell).floor();
        let fy = ((p[1] - self.origin[1]) * self.inv_cell).floor();
        (
            fx.clamp(0.0, (self.nx - 1) as f64) as usize,
            fy.clamp(0.0, (self.ny - 1) as f64) as usize,
        )
    }

    /// Lower-left corner of cell `(i, j)`.
    pub fn cell_min(&self, i: usize, j: usize) -> [f64; 2] {
        [
            self.origin[0] + i as f64 * self.cell,
            self.origin[1] + j as f64 * self.cell,
        ]
    }

    /// Centre of cell `(i, j)`.
    pub fn cell_center(&self, i: usize, j: usize) -> [f64; 2] {
        [
            self.origin[0] + (i as f64 + 0.5) * self.cell,
            self.origin[1] + (j as f64 + 0.5) * self.cell,
        ]
    }

    /// Call `f` with the index of every grid cell that meets the box `[min, max]` (rows
    /// from the bottom, left to right; cells outside the grid skipped, nothing for an empty
    /// or NaN box).
    pub fn cells_in_box(&self, min: [f64; 2], max: [f64; 2], mut f: impl FnMut(usize)) {
        if !(min[0] <= max[0] && min[1] <= max[1]) {
            return;
        }
        let to_idx = |v: f64, o: f64, n: usize| -> i64 {
            floor_i64((v - o) * self.inv_cell).clamp(-1, n as i64)
        };
        let i0 = to_idx(min[0], self.origin[0], self.nx).max(0);
        let i1 = to_idx(max[0], self.origin[0], self.nx).min(self.nx as i64 - 1);
        let j0 = to_idx(min[1], self.origin[1], self.ny).max(0);
        let j1 = to_idx(max[1], self.origin[1], self.ny).min(self.ny as i64 - 1);
        for j in j0..=j1 {
            for i in i0..=i1 {
                f(self.index(i as usize, j as usize));
            }
        }
    }

    /// Square rings of cells around `p`, nearest first: ring r holds the cells at Chebyshev
    /// distance r (in cells) from p's (possibly virtual, outside the grid) cell. Rings start
    /// at the first that touches the grid and end with the one that covers all of it.
    pub fn rings(&self, p: [f64; 2]) -> Rings<'_> {
        let pi = floor_i64((p[0] - self.origin[0]) * self.inv_cell);
        let pj = floor_i64((p[1] - self.origin[1]) * self.inv_cell);
        let (nx, ny) = (self.nx as i64, self.ny as i64);
        let r0 = 0.max(-pi).max(pi - (nx - 1)).max(-pj).max(pj - (ny - 1));
        let r_far = pi
            .abs()
            .max((pi - (nx - 1)).abs())
            .max(pj.abs().max((pj - (ny - 1)).abs()));
        Rings {
            grid: self,
            pi,
            pj,
            r: r0,
            r_far,
        }
    }
}

impl Grid {
    /// Call `f` with the index of every grid cell the segment `a → b` passes through, in
    /// order from `a` (a grid walk; cells outside the grid are skipped).
    pub fn cells_along(&self, a: [f64; 2], b: [f64; 2], mut f: impl FnMut(usize)) {
        self.cells_along_until(a, b, |k, _| {
            f(k);
            std::ops::ControlFlow::<()>::Continue(())
        });
    }

    /// [`Self::cells_along`], also giving `f` the fraction of `a → b` at which the walk
    /// leaves the cell (1 for the last one), and stopping at the first `Break`.
    pub fn cells_along_until<R>(
        &self,
        a: [f64; 2],
        b: [f64; 2],
        mut f: impl FnMut(usize, f64) -> std::ops::ControlFlow<R>,
    ) -> Option<R> {
        if self.nx == 0 || self.ny == 0 {
            return None;
        }
        let to = |p: [f64; 2]| {
            [
                (p[0] - self.origin[0]) * self.inv_cell,
                (p[1] - self.origin[1]) * self.inv_cell,
            ]
        };
        let (ga, gb) = (to(a), to(b));
        let (mut i, mut j) = (floor_i64(ga[0]), floor_i64(ga[1]));
        let (ie, je) = (floor_i64(gb[0]), floor_i64(gb[1]));
        let (dx, dy) = (gb[0] - ga[0], gb[1] - ga[1]);
        let (si, sj) = (dx.signum() as i64, dy.signum() as i64);
        let next = |g: f64, d: f64, c: i64| {
            if d > 0.0 {
                ((c + 1) as f64 - g) / d
            } else if d < 0.0 {
                (c as f64 - g) / d
            } else {
                f64::INFINITY
            }
        };
        let (mut tx, mut ty) = (next(ga[0], dx, i), next(ga[1], dy, j));
        let (ddx, ddy) = (
            if dx != 0.0 {
                1.0 / dx.abs()
            } else {
                f64::INFINITY
            },
            if dy != 0.0 {
                1.0 / dy.abs()
            } else {
                f64::INFINITY
            },
        );
        let (nx, ny) = (self.nx as i64, self.ny as i64);
        let max_steps = (ie - i).abs() + (je - j).abs() + 2;
        for _ in 0..=max_steps {
            let last = i == ie && j == je;
            if i >= 0 && j >= 0 && i < nx && j < ny {
                let exit = if last { 1.0 } else { tx.min(ty).min(1.0) };
                if let std::ops::ControlFlow::Break(r) = f((j * nx + i) as usize, exit) {
                    return Some(r);
                }
            }
            if last {
                break;
            }
            // One step along x or y, as selects rather than a branch (which way is
            // data-dependent and mispredicts): the same values as branching.
            let step_x = tx < ty;
            (tx, ty) = (
                pick_f64(step_x, tx + ddx, tx),
                pick_f64(step_x, ty, ty + ddy),
            );
            (i, j) = (i + si * i64::from(step_x), j + sj * i64::from(!step_x));
        }
        None
    }
}

/// Iterator over the [`Ring`]s of [`Grid::rings`].
pub struct Rings<'g> {
    grid: &'g Grid,
    pi: i64,
    pj: i64,
    r: i64,
    r_far: i64,
}

/// One ring of cells.
pub struct Ring<'g> {
    grid: &'g Grid,
    pi: i64,
    pj: i64,
    r: i64,
    /// Every point of the ring's cells is at least this far from the query point (metres).
    pub lower_bound: f64,
}

impl<'g> Iterator for Rings<'g> {
    type Item = Ring<'g>;
    fn next(&mut self) -> Option<Ring<'g>> {
        if self.r > self.r_far {
            return None;
        }
        let r = self.r;
        self.r += 1;
        Some(Ring {
            grid: self.grid,
            pi: self.pi,
            pj: self.pj,
            r,
            lower_bound: (r - 1).max(0) as f64 * self.grid.cell,
        })
    }
}

impl Ring<'_> {
    /// Call `f` with the index of every ring cell inside the grid.
    pub fn for_each_cell(&self, mut f: impl FnMut(usize)) {
        let (nx, ny) = (self.grid.nx as i64, self.grid.ny as i64);
        let (pi, pj, r) = (self.pi, self.pj, self.r);
        let mut visit = |i: i64, j: i64| {
            if i >= 0 && j >= 0 && i < nx && j < ny {
                f((j * nx + i) as usize);
            }
        };
        if r == 0 {
            visit(pi, pj);
            return;
        }
        let (ia, ib) = ((pi - r).max(0), (pi + r).min(nx - 1));
        for i in ia..=ib {
            visit(i, pj - r);
            visit(i, pj + r);
        }
        for j in (pj - r + 1).max(0)..=(pj + r - 1).min(ny - 1) {
            visit(pi - r, j);
            visit(pi + r, j);
        }
    }
}

/// Items per grid cell in one flat array: cell `k` owns `items[start[k]..start[k + 1]]`.
#[derive(Clone, Debug)]
pub struct CellLists<T> {
    start: Vec<u32>,
    items: Vec<T>,
}

impl<T> Default for CellLists<T> {
    fn default() -> Self {
        CellLists {
            start: vec![0],
            items: Vec::new(),
        }
    }
}

impl<T: Clone> CellLists<T> {
    /// From `(cell, item)` pairs, keeping the pairs' order within each cell (a stable
    /// counting sort by cell).
    pub fn from_pairs(n_cells: usize, pairs: Vec<(u32, T)>) -> Self {
        let mut start = vec![0u32; n_cells + 1];
        for (k, _) in &pairs {
            start[*k as usize + 1] += 1;
        }
        for k in 0..n_cells {
            start[k + 1] += start[k];
        }
        let mut fill = start.clone();
        let mut slots: Vec<Option<T>> = vec![None; pairs.len()];
        for (k, item) in pairs {
            slots[fill[k as usize] as usize] = Some(item);
            fill[k as usize] += 1;
        }
        CellLists {
            start,
            items: slots
                .into_iter()
                .map(|s| s.expect("every slot filled"))
                .collect(),
        }
    }

    /// The same cells with each cell's items mapped by `f(cell, items)` (which must return
    /// one item per input item).
    pub fn map_cells<U>(&self, mut f: impl FnMut(usize, &[T]) -> Vec<U>) -> CellLists<U> {
        let mut items = Vec::with_capacity(self.items.len());
        for k in 0..self.start.len().saturating_sub(1) {
            let out = f(k, self.get(k));
            debug_assert_eq!(out.len(), self.get(k).len());
            items.extend(out);
        }
        CellLists {
            start: self.start.clone(),
            items,
        }
    }
}

impl<T> CellLists<T> {
    /// The items of cell `k`.
    #[inline(always)]
    pub fn get(&self, k: usize) -> &[T] {
        &self.items[self.start[k] as usize..self.start[k + 1] as usize]
    }
    /// Every item, cell by cell.
    pub fn items(&self) -> &[T] {
        &self.items
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_i64_equals_floor_as_i64() {
        let mut xs = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            2.999_999_999,
            -2.000_000_001,
            1e18,
            -1e18,
            9.3e18,
            -9.3e18,
            9.2e18,
            f64::MAX,
            f64::MIN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            f64::EPSILON,
            -f64::EPSILON,
            4503599627370495.5,
            -4503599627370495.5,
        ];
        let mut v = 0.37f64;
        for _ in 0..10_000 {
            v = (v * 7919.0 + 0.123).fract();
            xs.push((v - 0.5) * 2e4);
            xs.push((v - 0.5) * 8.0);
        }
        for x in xs {
            assert_eq!(floor_i64(x), x.floor() as i64, "{x}");
        }
    }

    #[test]
    fn covering_pads_and_caps_the_cell_count() {
        let g = Grid::covering([0.0, 0.0], [95.0, 40.0], 10.0, 1);
        assert_eq!((g.nx, g.ny, g.origin), (12, 7, [-10.0, -10.0]));
        assert_eq!(g.cell_of([-10.0, -10.0]), Some((0, 0)));
        assert_eq!(g.cell_of([-10.1, 0.0]), None);
        assert_eq!(g.cell_clamped([-50.0, 500.0]), (0, 6));
        let big = Grid::covering([0.0, 0.0], [1e6, 1e6], 1.0, 0);
        assert!(big.n_cells() <= MAX_CELLS && big.cell >= 1.0);
    }

    #[test]
    fn rings_visit_every_cell_once_nearest_first() {
        let g = Grid::covering([0.0, 0.0], [49.0, 29.0], 10.0, 0);
        let mut seen = vec![0; g.n_cells()];
        let mut last_lb = -1.0;
        for ring in g.rings([12.0, 3.0]) {
            assert!(ring.lower_bound >= last_lb);
            last_lb = ring.lower_bound;
            ring.for_each_cell(|k| seen[k] += 1);
        }
        assert!(seen.iter().all(|&c| c == 1), "{seen:?}");
        // From far outside: the first ring is the one that reaches the grid.
        let first = g.rings([-100.0, 5.0]).next().unwrap();
        assert!(first.lower_bound > 50.0);
    }

    #[test]
    fn cell_lists_keep_insertion_order_within_a_cell() {
        let l = CellLists::from_pairs(3, vec![(2, 'a'), (0, 'b'), (2, 'c'), (0, 'd')]);
        assert_eq!(l.get(0), &['b', 'd']);
        assert!(l.get(1).is_empty());
        assert_eq!(l.get(2), &['a', 'c']);
        let m = l.map_cells(|k, it| it.iter().map(|c| format!("{k}{c}")).collect());
        assert_eq!(m.get(2), &["2a".to_string(), "2c".to_string()]);
    }
    #[test]
    fn cells_along_walk_the_segment_in_order() {
        let g = Grid::covering([0.0, 0.0], [39.0, 39.0], 10.0, 0);
        let mut seen = Vec::new();
        g.cells_along([1.0, 1.0], [35.0, 12.0], |k| seen.push(k));
        // (0,0) (1,0) (2,0) (2,1)? the line passes y = 10 at x ≈ 29.9: cells x 0,1,2 in row 0,
        // then x 2 (if it crosses y = 10 before x = 30) and 3 in row 1.
        assert_eq!(seen.first(), Some(&0));
        assert_eq!(seen.last(), Some(&g.index(3, 1)));
        assert!(seen.windows(2).all(|w| w[0] != w[1]));
        let mut v = Vec::new();
        g.cells_along([15.0, 35.0], [15.0, -20.0], |k| v.push(k));
        assert_eq!(
            v,
            vec![g.index(1, 3), g.index(1, 2), g.index(1, 1), g.index(1, 0)]
        );
    }
}
