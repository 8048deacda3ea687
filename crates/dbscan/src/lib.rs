//! Exact, deterministic, grid-accelerated DBSCAN over points of any fixed dimension (image
//! pixels in 2D, world positions in 3D), label-identical to scikit-learn.
//!
//! Semantics (those of `sklearn.cluster.DBSCAN` with the euclidean metric):
//! - the neighbourhood of a point is every point at euclidean distance `<= eps` (the point itself
//!   included), tested as `dx*dx + dy*dy (+ dz*dz ...) <= eps*eps` in `f64`, summed in axis
//!   order, which is what scikit-learn's kd-tree radius query computes for float64 data;
//! - a point is *core* when its neighbourhood holds at least `min_points` points;
//! - clusters are numbered 0, 1, ... in the order scikit-learn discovers them: it walks the points
//!   in index order and, at each not-yet-labelled core point, expands a whole cluster before going
//!   on. A border point reachable from several clusters therefore gets the label of the cluster
//!   whose lowest-index core point comes first, exactly like scikit-learn
//!   (`sklearn/cluster/_dbscan_inner.pyx`);
//! - points in no cluster are noise, label [`NOISE`] (-1).
//!
//! Neighbour search uses a uniform grid with a cell side slightly larger than `eps` (so a
//! neighbourhood always lies within the 3^D cells around a point); the grid is dense (counting
//! sort, O(n)) when the bounding box holds at most a few cells per point, otherwise the cells are
//! sorted and looked up by binary search. For bounded point density the run time is O(n).
//! Points are `[f32; D]` or `[f64; D]` ([`Point`]); `eps` is in their unit.
//!
//! ```
//! use mapdelta_dbscan::{dbscan, DbscanParams, NOISE};
//! let points = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [10.0, 10.0]];
//! let c = dbscan(&points, &DbscanParams { eps: 1.0, min_points: 2 }).unwrap();
//! assert_eq!(c.labels, vec![0, 0, 0, NOISE]);
//! assert_eq!(c.num_clusters, 1);
//! ```

use thiserror::Error;

/// Label of a point that belongs to no cluster.
pub const NOISE: i32 = -1;

/// Relative enlargement of the grid cell over `eps`: absorbs the rounding of the cell-coordinate
/// division so two points within `eps` never land more than one cell apart.
const CELL_MARGIN: f64 = 1e-6;

/// Largest supported bounding-box extent in cells along an axis. Beyond it the rounding error of
/// the cell coordinate could exceed [`CELL_MARGIN`].
const MAX_CELLS_PER_AXIS: f64 = 1e9;

/// The dense grid is used while it has at most this many cells per point (plus a constant).
const DENSE_CELLS_PER_POINT: usize = 4;
/// Constant allowance of dense cells regardless of the point count.
const DENSE_CELLS_BASE: usize = 4096;

/// Largest number of neighbour rows a point's search walks: 3^(D-1) for the largest supported
/// dimension, 3.
const MAX_ROWS: usize = 9;

/// A point DBSCAN can cluster: `D` coordinates, read as `f64`.
pub trait Point<const D: usize>: Copy {
    /// The coordinates, exactly converted to `f64`.
    fn coords(&self) -> [f64; D];
}

impl<const D: usize> Point<D> for [f32; D] {
    #[inline]
    fn coords(&self) -> [f64; D] {
        self.map(f64::from)
    }
}

impl<const D: usize> Point<D> for [f64; D] {
    #[inline]
    fn coords(&self) -> [f64; D] {
        *self
    }
}

/// DBSCAN parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DbscanParams {
    /// Neighbourhood radius (inclusive), in the points' unit (pixels for image points, metres
    /// for world points). Must be finite and > 0.
    pub eps: f64,
    /// Minimum neighbourhood size of a core point, the point itself included (scikit-learn's
    /// `min_samples`). Must be >= 1.
    pub min_points: usize,
}

/// Errors of [`dbscan`] / [`Dbscan::run`].
#[derive(Debug, Error, Clone, PartialEq)]
pub enum DbscanError {
    /// `eps` is not a finite positive number.
    #[error("eps must be finite and > 0, got {eps}")]
    InvalidEps {
        /// The rejected radius.
        eps: f64,
    },
    /// `min_points` is zero.
    #[error("min_points must be >= 1, got {min_points}")]
    InvalidMinPoints {
        /// The rejected count.
        min_points: usize,
    },
    /// A coordinate is NaN or infinite.
    #[error("point {index} has a non-finite coordinate {coords:?}")]
    NonFinitePoint {
        /// Index of the point in the input.
        index: usize,
        /// Its coordinates.
        coords: Vec<f64>,
    },
    /// More points than u32 indices can address.
    #[error("{count} points: at most 2^32 - 2 are supported")]
    TooManyPoints {
        /// The number of points given.
        count: usize,
    },
    /// The points span more than 1e9 cells of side eps along an axis, or more cells in all
    /// than a 64-bit cell key can number.
    #[error("points span {extent} along an axis, too many cells of side eps ({eps})")]
    ExtentTooLarge {
        /// The larger bounding-box side.
        extent: f64,
        /// The radius.
        eps: f64,
    },
}

/// Result of a DBSCAN run, index-aligned with the input points.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Clustering {
    /// Cluster label of each point: 0..num_clusters, or [`NOISE`].
    pub labels: Vec<i32>,
    /// Whether each point is a core point.
    pub is_core: Vec<bool>,
    /// Number of clusters found.
    pub num_clusters: usize,
}

impl Clustering {
    /// Indices of the points of each cluster, in increasing index order; entry `k` is cluster `k`.
    pub fn members(&self) -> Vec<Vec<u32>> {
        let mut out = vec![Vec::new(); self.num_clusters];
        for (i, &label) in self.labels.iter().enumerate() {
            if let Some(list) = usize::try_from(label).ok().and_then(|l| out.get_mut(l)) {
                list.push(i as u32);
            }
        }
        out
    }
}

/// Cell lookup of the grid: cells are numbered with axis 0 fastest
/// (`c0 + n0 * (c1 + n1 * (c2 + ...))`).
#[derive(Debug, Default)]
enum CellIndex {
    /// No grid built yet.
    #[default]
    Empty,
    /// `starts[c]..starts[c + 1]` is the range of sorted points in cell `c`; length cells + 1.
    Dense { starts: Vec<u32> },
    /// Occupied cells sorted by key, with the start of each in the sorted point order; a final
    /// sentinel start equals n.
    Sparse { keys: Vec<u64>, starts: Vec<u32> },
}

/// A reusable DBSCAN runner over `D`-dimensional points: keeps its scratch buffers between runs
/// so a per-frame call does not allocate once warmed up. Deterministic: the result depends only
/// on the input.
#[derive(Debug)]
pub struct Dbscan<const D: usize> {
    /// Points sorted by cell, as f64.
    sorted: Vec<[f64; D]>,
    /// Original index of each sorted point.
    sorted_index: Vec<u32>,
    /// Cell key of each input point.
    point_cell: Vec<u64>,
    /// Cell coordinates of each input point.
    point_c: Vec<[u32; D]>,
    /// Neighbour count of each input point.
    counts: Vec<u32>,
    cells: CellIndex,
    /// Cells along each axis.
    dims: [u64; D],
    /// Key stride of each axis (`dims[0] * ... * dims[axis - 1]`).
    strides: [u64; D],
    stack: Vec<u32>,
    scratch_keys: Vec<(u64, u32)>,
}

impl<const D: usize> Default for Dbscan<D> {
    fn default() -> Self {
        Self {
            sorted: Vec::new(),
            sorted_index: Vec::new(),
            point_cell: Vec::new(),
            point_c: Vec::new(),
            counts: Vec::new(),
            cells: CellIndex::Empty,
            dims: [1; D],
            strides: [1; D],
            stack: Vec::new(),
            scratch_keys: Vec::new(),
        }
    }
}

impl<const D: usize> Dbscan<D> {
    /// A runner with empty scratch buffers. `D` must be 1, 2 or 3 ([`Dbscan::run`] does not
    /// compile for others).
    pub fn new() -> Self {
        Self::default()
    }

    /// Cluster `points` into `out` (its buffers are reused).
    pub fn run<P: Point<D>>(
        &mut self,
        points: &[P],
        params: &DbscanParams,
        out: &mut Clustering,
    ) -> Result<(), DbscanError> {
        const { assert!(D >= 1 && D <= 3, "DBSCAN supports 1 to 3 dimensions") };
        let eps = params.eps;
        if !(eps.is_finite() && eps > 0.0) {
            return Err(DbscanError::InvalidEps { eps });
        }
        if params.min_points == 0 {
            return Err(DbscanError::InvalidMinPoints {
                min_points: params.min_points,
            });
        }
        let n = points.len();
        if n >= u32::MAX as usize {
            // Indices are stored as u32; 4 billion features per frame is not a real input.
            return Err(DbscanError::TooManyPoints { count: n });
        }
        out.labels.clear();
        out.labels.resize(n, NOISE);
        out.is_core.clear();
        out.is_core.resize(n, false);
        out.num_clusters = 0;
        if n == 0 {
            return Ok(());
        }
        self.build_grid(points, eps)?;
        let eps_sq = eps * eps;

        // Pass 1: neighbour counts -> core flags.
        self.counts.clear();
        self.counts.resize(n, 0);
        for (i, point) in points.iter().enumerate() {
            let mut count = 0u32;
            self.for_each_neighbour(i, point.coords(), eps_sq, |_| count += 1);
            self.counts[i] = count;
        }
        for (core, &count) in out.is_core.iter_mut().zip(&self.counts) {
            *core = count as usize >= params.min_points;
        }

        // Pass 2: scikit-learn's expansion order. Labelling at push time instead of pop time gives
        // the same labels (one cluster is expanded completely before the next starts) and keeps
        // the stack free of duplicates.
        let mut stack = std::mem::take(&mut self.stack);
        let mut label = 0i32;
        for start in 0..n {
            if out.labels[start] != NOISE || !out.is_core[start] {
                continue;
            }
            out.labels[start] = label;
            stack.clear();
            stack.push(start as u32);
            while let Some(i) = stack.pop() {
                let i = i as usize;
                if !out.is_core[i] {
                    continue;
                }
                let p = points[i].coords();
                let labels = &mut out.labels;
                self.for_each_neighbour(i, p, eps_sq, |j| {
                    let j = j as usize;
                    if labels[j] == NOISE {
                        labels[j] = label;
                        stack.push(j as u32);
                    }
                });
            }
            label += 1;
        }
        self.stack = stack;
        out.num_clusters = label as usize;
        Ok(())
    }

    /// Assign cells, sort points by cell and build the cell index.
    fn build_grid<P: Point<D>>(&mut self, points: &[P], eps: f64) -> Result<(), DbscanError> {
        let n = points.len();
        let mut lo = [f64::INFINITY; D];
        let mut hi = [f64::NEG_INFINITY; D];
        for (index, p) in points.iter().enumerate() {
            let c = p.coords();
            if !c.iter().all(|v| v.is_finite()) {
                return Err(DbscanError::NonFinitePoint {
                    index,
                    coords: c.to_vec(),
                });
            }
            for axis in 0..D {
                lo[axis] = lo[axis].min(c[axis]);
                hi[axis] = hi[axis].max(c[axis]);
            }
        }
        let cell = eps * (1.0 + CELL_MARGIN);
        let extent = (0..D).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
        if extent / cell > MAX_CELLS_PER_AXIS {
            return Err(DbscanError::ExtentTooLarge { extent, eps });
        }
        let mut num_cells = 1u64;
        for axis in 0..D {
            self.dims[axis] = ((hi[axis] - lo[axis]) / cell).floor() as u64 + 1;
            self.strides[axis] = num_cells;
            num_cells = num_cells
                .checked_mul(self.dims[axis])
                .ok_or(DbscanError::ExtentTooLarge { extent, eps })?;
        }
        self.point_cell.clear();
        self.point_c.clear();
        for p in points {
            let c = p.coords();
            let mut cc = [0u32; D];
            let mut key = 0u64;
            for axis in 0..D {
                let ca = (((c[axis] - lo[axis]) / cell).floor() as u64).min(self.dims[axis] - 1);
                cc[axis] = ca as u32;
                key += ca * self.strides[axis];
            }
            self.point_c.push(cc);
            self.point_cell.push(key);
        }
        let dense_limit = (DENSE_CELLS_PER_POINT * n + DENSE_CELLS_BASE) as u64;
        self.sorted.clear();
        self.sorted.resize(n, [0.0; D]);
        self.sorted_index.clear();
        self.sorted_index.resize(n, 0);
        if num_cells <= dense_limit {
            // Counting sort by cell (stable: within a cell, increasing index).
            let mut starts = match std::mem::take(&mut self.cells) {
                CellIndex::Dense { starts } => starts,
                _ => Vec::new(),
            };
            starts.clear();
            starts.resize(num_cells as usize + 1, 0);
            for &c in &self.point_cell {
                starts[c as usize + 1] += 1;
            }
            for c in 0..num_cells as usize {
                starts[c + 1] += starts[c];
            }
            let mut fill = starts.clone();
            for (i, &c) in self.point_cell.iter().enumerate() {
                let slot = fill[c as usize] as usize;
                fill[c as usize] += 1;
                self.sorted[slot] = points[i].coords();
                self.sorted_index[slot] = i as u32;
            }
            self.cells = CellIndex::Dense { starts };
        } else {
            self.scratch_keys.clear();
            self.scratch_keys.extend(
                self.point_cell
                    .iter()
                    .enumerate()
                    .map(|(i, &c)| (c, i as u32)),
            );
            self.scratch_keys.sort_unstable();
            let mut keys = Vec::new();
            let mut starts = Vec::new();
            for (slot, &(c, i)) in self.scratch_keys.iter().enumerate() {
                if keys.last() != Some(&c) {
                    keys.push(c);
                    starts.push(slot as u32);
                }
                self.sorted[slot] = points[i as usize].coords();
                self.sorted_index[slot] = i;
            }
            starts.push(n as u32);
            self.cells = CellIndex::Sparse { keys, starts };
        }
        Ok(())
    }

    /// Call `f(j)` for every point `j` (original index) with squared distance <= `eps_sq` to
    /// point `i` at `p` (including `i` itself).
    #[inline]
    fn for_each_neighbour(&self, i: usize, p: [f64; D], eps_sq: f64, mut f: impl FnMut(u32)) {
        let c = self.point_c[i];
        // Cells along axis 0 are contiguous keys: one key range per combination of the other
        // axes' offsets (-1, 0, +1), 3^(D-1) ranges in all.
        let x_lo = u64::from(c[0]).saturating_sub(1);
        let x_hi = (u64::from(c[0]) + 1).min(self.dims[0] - 1);
        let mut lo = [0u64; D];
        let mut hi = [0u64; D];
        for axis in 1..D {
            lo[axis] = u64::from(c[axis]).saturating_sub(1);
            hi[axis] = (u64::from(c[axis]) + 1).min(self.dims[axis] - 1);
        }
        // The key offsets of those ranges (at most 3^(D-1) = 9 for D <= 3).
        let mut bases = [0u64; MAX_ROWS];
        let mut rows = 1;
        for axis in 1..D {
            let mut next = [0u64; MAX_ROWS];
            let mut k = 0;
            for v in lo[axis]..=hi[axis] {
                for &b in &bases[..rows] {
                    next[k] = b + v * self.strides[axis];
                    k += 1;
                }
            }
            bases = next;
            rows = k;
        }
        for &base in &bases[..rows] {
            let first = base + x_lo;
            let last = base + x_hi;
            let range = match &self.cells {
                CellIndex::Empty => 0..0,
                CellIndex::Dense { starts } => {
                    starts[first as usize] as usize..starts[last as usize + 1] as usize
                }
                CellIndex::Sparse { keys, starts } => {
                    let a = keys.partition_point(|&k| k < first);
                    let b = keys.partition_point(|&k| k <= last);
                    starts[a] as usize..starts[b] as usize
                }
            };
            let pts = &self.sorted[range.clone()];
            let idx = &self.sorted_index[range];
            for (q, &j) in pts.iter().zip(idx) {
                let mut d_sq = 0.0;
                for axis in 0..D {
                    let d = p[axis] - q[axis];
                    d_sq += d * d;
                }
                if d_sq <= eps_sq {
                    f(j);
                }
            }
        }
    }
}

/// Cluster `points` with DBSCAN; see the crate docs for the exact semantics.
pub fn dbscan<P: Point<D>, const D: usize>(
    points: &[P],
    params: &DbscanParams,
) -> Result<Clustering, DbscanError> {
    let mut out = Clustering::default();
    Dbscan::<D>::new().run(points, params, &mut out)?;
    Ok(out)
}

/// Reference implementations for tests and benchmarks; not part of the API.
#[doc(hidden)]
pub mod testing {
    use super::{Clustering, DbscanError, DbscanParams, Point, NOISE};

    /// O(n^2) reference: scikit-learn's algorithm transcribed literally (neighbourhood lists,
    /// then the stack expansion of `_dbscan_inner.pyx` labelling at pop time).
    pub fn dbscan_reference<P: Point<D>, const D: usize>(
        points: &[P],
        params: &DbscanParams,
    ) -> Result<Clustering, DbscanError> {
        let eps = params.eps;
        if !(eps.is_finite() && eps > 0.0) {
            return Err(DbscanError::InvalidEps { eps });
        }
        if params.min_points == 0 {
            return Err(DbscanError::InvalidMinPoints {
                min_points: params.min_points,
            });
        }
        let coords: Vec<[f64; D]> = points.iter().map(Point::coords).collect();
        for (index, c) in coords.iter().enumerate() {
            if !c.iter().all(|v| v.is_finite()) {
                return Err(DbscanError::NonFinitePoint {
                    index,
                    coords: c.to_vec(),
                });
            }
        }
        let eps_sq = eps * eps;
        let n = coords.len();
        let neighbourhoods: Vec<Vec<usize>> = (0..n)
            .map(|i| {
                (0..n)
                    .filter(|&j| {
                        let d_sq: f64 = (0..D)
                            .map(|a| {
                                let d = coords[i][a] - coords[j][a];
                                d * d
                            })
                            .fold(0.0, |acc, v| acc + v);
                        d_sq <= eps_sq
                    })
                    .collect()
            })
            .collect();
        let is_core: Vec<bool> = neighbourhoods
            .iter()
            .map(|nb| nb.len() >= params.min_points)
            .collect();
        let mut labels = vec![NOISE; n];
        let mut label = 0i32;
        let mut stack = Vec::new();
        for start in 0..n {
            if labels[start] != NOISE || !is_core[start] {
                continue;
            }
            let mut i = start;
            loop {
                if labels[i] == NOISE {
                    labels[i] = label;
                    if is_core[i] {
                        stack.extend(neighbourhoods[i].iter().filter(|&&v| labels[v] == NOISE));
                    }
                }
                match stack.pop() {
                    Some(v) => i = v,
                    None => break,
                }
            }
            label += 1;
        }
        Ok(Clustering {
            labels,
            is_core,
            num_clusters: label as usize,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::testing::dbscan_reference;
    use super::*;

    fn params(eps: f64, min_points: usize) -> DbscanParams {
        DbscanParams { eps, min_points }
    }

    #[test]
    fn rejects_bad_parameters_and_points() {
        let pts = [[0.0f32, 0.0]];
        assert!(matches!(
            dbscan(&pts, &params(0.0, 2)),
            Err(DbscanError::InvalidEps { .. })
        ));
        assert!(matches!(
            dbscan(&pts, &params(f64::NAN, 2)),
            Err(DbscanError::InvalidEps { .. })
        ));
        assert!(matches!(
            dbscan(&pts, &params(1.0, 0)),
            Err(DbscanError::InvalidMinPoints { .. })
        ));
        let bad = [[0.0f32, 0.0], [f32::NAN, 1.0]];
        assert!(matches!(
            dbscan(&bad, &params(1.0, 1)),
            Err(DbscanError::NonFinitePoint { index: 1, .. })
        ));
        let far = [[0.0f32, 0.0], [1e12, 0.0]];
        assert!(matches!(
            dbscan(&far, &params(1e-3, 1)),
            Err(DbscanError::ExtentTooLarge { .. })
        ));
    }

    #[test]
    fn empty_and_single() {
        let c = dbscan::<[f32; 2], 2>(&[], &params(1.0, 1)).unwrap();
        assert_eq!(c.num_clusters, 0);
        assert!(c.labels.is_empty());
        let c = dbscan(&[[5.0, 5.0]], &params(1.0, 1)).unwrap();
        assert_eq!(c.labels, vec![0]);
        let c = dbscan(&[[5.0, 5.0]], &params(1.0, 2)).unwrap();
        assert_eq!(c.labels, vec![NOISE]);
    }

    #[test]
    fn tie_at_exactly_eps_is_a_neighbour() {
        // 3-4-5 triangle: distance exactly 5.
        let pts = [[0.0, 0.0], [3.0, 4.0]];
        assert_eq!(dbscan(&pts, &params(5.0, 2)).unwrap().labels, vec![0, 0]);
        assert_eq!(
            dbscan(&pts, &params(4.999, 2)).unwrap().labels,
            vec![NOISE, NOISE]
        );
    }

    #[test]
    fn border_point_goes_to_first_discovered_cluster() {
        // Two cores (indices 1 and 2) with min_points = 4; point 0 sits between them and
        // is a border of both. Cluster 0 is the one of core index 1 (discovered first).
        let pts = [
            [5.0, 0.0],  // 0: border of both
            [10.0, 0.0], // 1: core of right cluster
            [0.0, 0.0],  // 2: core of left cluster
            [11.0, 0.0],
            [12.0, 0.0],
            [-1.0, 0.0],
            [-2.0, 0.0],
        ];
        let c = dbscan(&pts, &params(5.0, 4)).unwrap();
        let r = dbscan_reference(&pts, &params(5.0, 4)).unwrap();
        assert_eq!(c, r);
        assert_eq!(c.labels[0], 0);
        assert_eq!(c.labels[1], 0);
        assert_eq!(c.labels[2], 1);
        assert!(!c.is_core[0]);
    }

    #[test]
    fn sparse_grid_path_matches_reference() {
        // Extent/eps large relative to n forces the sorted-cell lookup.
        let mut pts = Vec::new();
        let mut s = 12345u64;
        for _ in 0..300 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let x = (s >> 40) as f32 / 16.0;
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let y = (s >> 40) as f32 / 16.0;
            pts.push([x, y]);
            pts.push([x + 0.5, y]);
            pts.push([x, y + 0.75]);
        }
        let p = params(1.0, 2);
        let mut runner = Dbscan::new();
        let mut out = Clustering::default();
        runner.run(&pts, &p, &mut out).unwrap();
        assert!(matches!(runner.cells, CellIndex::Sparse { .. }));
        assert_eq!(out, dbscan_reference(&pts, &p).unwrap());
        assert!(out.num_clusters >= 250);
    }

    /// Deterministic pseudo-random points in a cube of side `side`, in a few dense blobs and
    /// uniform clutter.
    fn blobs_3d(n: usize, side: f64, seed: u64) -> Vec<[f64; 3]> {
        let mut s = seed;
        let mut next = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let centres: Vec<[f64; 3]> = (0..4)
            .map(|_| [next() * side, next() * side, next() * side])
            .collect();
        (0..n)
            .map(|i| {
                if i % 3 == 0 {
                    [next() * side, next() * side, next() * side]
                } else {
                    let c = centres[i % centres.len()];
                    [
                        c[0] + (next() - 0.5) * 0.6,
                        c[1] + (next() - 0.5) * 0.6,
                        c[2] + (next() - 0.5) * 0.6,
                    ]
                }
            })
            .collect()
    }

    #[test]
    fn three_dimensional_points_match_the_reference_on_both_grids() {
        for (side, seed) in [(3.0, 1u64), (40.0, 2), (500.0, 3)] {
            let pts = blobs_3d(600, side, seed);
            for (eps, min_points) in [(0.2, 5), (0.35, 3), (1.0, 8)] {
                let p = params(eps, min_points);
                let mut runner = Dbscan::new();
                let mut out = Clustering::default();
                runner.run(&pts, &p, &mut out).unwrap();
                assert_eq!(
                    out,
                    dbscan_reference(&pts, &p).unwrap(),
                    "side {side} eps {eps}"
                );
            }
        }
        // The large cube holds more cells than the dense limit: the sorted lookup ran.
        let mut runner = Dbscan::new();
        let mut out = Clustering::default();
        runner
            .run(&blobs_3d(600, 500.0, 3), &params(0.2, 5), &mut out)
            .unwrap();
        assert!(matches!(runner.cells, CellIndex::Sparse { .. }));
        assert!(out.num_clusters >= 1);
    }

    #[test]
    fn three_dimensional_neighbours_across_every_axis() {
        // A chain along the space diagonal: each step is within eps only in 3D distance.
        let pts: Vec<[f64; 3]> = (0..10).map(|i| [i as f64 * 0.5; 3]).collect();
        // Steps are sqrt(0.75) = 0.866 long, more than 0.5 along any axis.
        assert_eq!(dbscan(&pts, &params(0.867, 2)).unwrap().num_clusters, 1);
        let c = dbscan(&pts, &params(0.865, 2)).unwrap();
        assert_eq!(c.labels, vec![NOISE; 10]);
        let bad = [[0.0, 0.0, f64::NAN]];
        assert!(matches!(
            dbscan(&bad, &params(1.0, 1)),
            Err(DbscanError::NonFinitePoint { index: 0, .. })
        ));
    }
}
