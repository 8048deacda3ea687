//! Directed-search matching: each frame feature is compared only with the map points whose
//! search circle (projected pixel, radius from the pose uncertainty) contains it.
//!
//! Steps (see `docs/detect.md`):
//! 1. Bucket the projected points in a pixel grid by the cell of their centre, keeping the
//!    largest radius per cell; a feature visits the cells within that radius of it (a radius
//!    larger than a cell just means more cells are visited).
//! 2. For each feature, take the points of its cell whose circle contains it (`|f - p|² <= r²`),
//!    compute squared L2 descriptor distances and keep the best two.
//! 3. Accept the best when `d1² <= max_distance_sq` and Lowe's ratio test passes in squared
//!    distances: `d1² < ratio² · d2²` (i.e. `d1 / d2 < ratio`). With a single candidate there
//!    is no second distance, so only an absolute limit can apply, and a stricter one
//!    (`max_distance_sq_single`): the search circle already excluded every other map point,
//!    but a new object's feature that happens to fall in one circle must not match it.
//! 4. A map point matches at most one feature: among features whose best is the same point,
//!    the smallest distance wins (ties: the lower feature index); the others are unmatched
//!    with reason [`UnmatchedReason::LostConflict`].

use crate::bucket::bucket_sort_into;
use crate::distance::{best_two, distances_sq_into_prefetching, prefetch_descriptor, Descriptor};
use crate::error::DetectError;
use crate::features::FrameFeatures;
use crate::projection::ProjectedPoint;

/// Matching parameters.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields, default))]
pub struct MatchConfig {
    /// Lowe's ratio `d1 / d2` (on plain, not squared, distances) below which the best candidate
    /// is accepted. In (0, 1]; 0.8 as ORB-SLAM and Lowe.
    pub ratio: f32,
    /// Absolute limit on the best squared descriptor distance (u8 units squared).
    pub max_distance_sq: u32,
    /// Stricter absolute limit applied when a feature has a single candidate (no ratio test
    /// is possible, so the distance alone must make the match unambiguous).
    pub max_distance_sq_single: u32,
    /// The second-best distance of the ratio test is taken over every map point within
    /// `max(own radius, ratio_radius_px)` of the feature, not only over the points whose search
    /// circle contains it, while the match itself must lie inside its own circle. The ratio
    /// test measures how distinctive a descriptor is in its neighbourhood; with tight circles
    /// (second pass, ~4 px) most features would otherwise have one or two candidates and the
    /// test would lose its power. 0 disables it.
    pub ratio_radius_px: f32,
    /// Smallest grid cell size in pixels (>= 1); on sparse maps the cells grow to twice the
    /// mean point spacing. Performance only: results do not depend on it.
    pub cell_size_px: f32,
    /// Search radii above this are clamped to it (guards the grid against absurd radii).
    pub max_radius_px: f32,
}

/// Default Lowe ratio.
pub const DEFAULT_RATIO: f32 = 0.8;
/// Default absolute limit on the squared descriptor distance: 0.7 of COLMAP's descriptor norm
/// (512 after its uint8 scaling), COLMAP's own `max_distance = 0.7` for SIFT matching.
pub const DEFAULT_MAX_DISTANCE_SQ: u32 = 358 * 358;
/// Default limit for single-candidate matches: 250² (on the chimney fixture, 95 % of true
/// leave-one-out matches are closer than 210-250, and only 1 % of unrelated descriptor pairs
/// are; `docs/detect.md`).
pub const DEFAULT_MAX_DISTANCE_SQ_SINGLE: u32 = 250 * 250;
/// Default neighbourhood of the ratio test.
pub const DEFAULT_RATIO_RADIUS_PX: f32 = 8.0;
/// Default grid cell size.
pub const DEFAULT_CELL_SIZE_PX: f32 = 16.0;
/// Default radius clamp.
pub const DEFAULT_MAX_RADIUS_PX: f32 = 64.0;

impl Default for MatchConfig {
    fn default() -> Self {
        MatchConfig {
            ratio: DEFAULT_RATIO,
            max_distance_sq: DEFAULT_MAX_DISTANCE_SQ,
            max_distance_sq_single: DEFAULT_MAX_DISTANCE_SQ_SINGLE,
            ratio_radius_px: DEFAULT_RATIO_RADIUS_PX,
            cell_size_px: DEFAULT_CELL_SIZE_PX,
            max_radius_px: DEFAULT_MAX_RADIUS_PX,
        }
    }
}

impl MatchConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), DetectError> {
        if !(self.ratio > 0.0 && self.ratio <= 1.0) {
            return Err(DetectError::InvalidConfig {
                field: "MatchConfig::ratio",
                value: self.ratio.to_string(),
                reason: "must be in (0, 1]",
            });
        }
        if !(self.cell_size_px.is_finite() && self.cell_size_px >= 1.0) {
            return Err(DetectError::InvalidConfig {
                field: "MatchConfig::cell_size_px",
                value: self.cell_size_px.to_string(),
                reason: "must be finite and >= 1",
            });
        }
        if !(self.ratio_radius_px.is_finite() && self.ratio_radius_px >= 0.0) {
            return Err(DetectError::InvalidConfig {
                field: "MatchConfig::ratio_radius_px",
                value: self.ratio_radius_px.to_string(),
                reason: "must be finite and >= 0",
            });
        }
        if !(self.max_radius_px.is_finite() && self.max_radius_px > 0.0) {
            return Err(DetectError::InvalidConfig {
                field: "MatchConfig::max_radius_px",
                value: self.max_radius_px.to_string(),
                reason: "must be finite and > 0",
            });
        }
        Ok(())
    }
}

/// One accepted correspondence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Match {
    /// Index into the frame features.
    pub feature_index: u32,
    /// Index of the map point (into the map's arrays, not a COLMAP id).
    pub map_index: u32,
    /// Index into the projected list the match was made against.
    pub projected_index: u32,
    /// Squared descriptor distance.
    pub distance_sq: u32,
}

/// Why a feature got no match.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum UnmatchedReason {
    /// No projected map point's search circle contains the feature (or its position is not
    /// finite): the map expects nothing there. The strongest sign of something new.
    NoCandidate,
    /// The best candidate's squared distance exceeds `max_distance_sq`.
    DistanceTooLarge,
    /// The ratio test failed: two candidates are about equally close (repetitive texture).
    Ambiguous,
    /// The feature passed both tests but another feature matched its map point more closely.
    LostConflict,
}

/// Counters of one matching run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MatchStats {
    /// Projected points placed in the grid.
    pub points_bucketed: u32,
    /// Cells of the grid.
    pub grid_cells: u32,
    /// Descriptor distances computed.
    pub distances_computed: u64,
    /// Features accepted by the tests with exactly one candidate (no ratio test possible).
    pub single_candidate_matches: u32,
}

/// The outcome of matching one frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MatchResult {
    /// Accepted matches, ordered by feature index.
    pub matches: Vec<Match>,
    /// Features without a match, ascending.
    pub unmatched_features: Vec<u32>,
    /// Why each feature in `unmatched_features` is unmatched (index-aligned with it).
    pub unmatched_reasons: Vec<UnmatchedReason>,
    /// Expected-but-unseen map points: indices into the projected list of points no feature
    /// matched, ascending.
    pub unseen_points: Vec<u32>,
    /// Counters.
    pub stats: MatchStats,
}

/// Grid of projected points, bucketed by the cell of their centre.
///
/// Both implementations share its geometry (bounds, cell size, the largest radius per cell and
/// the exact cell tests), so they consider exactly the same (feature, point) pairs.
///
/// Cache layout of the reference path: the points are renumbered ("local" index) in row-major
/// order of the cell holding their centre, and their positions, radii and indices are stored
/// contiguously in that order (structure of arrays), so a cell's points are one contiguous range
/// and the points of a row of cells are one range too. Each cell records the largest radius
/// among its points: a feature visits only the cells whose rectangle lies within that radius of
/// it, and tests their points with the exact circle. Building is O(n) (one counting sort),
/// whatever the radii.
#[derive(Debug)]
struct Grid {
    x0: f32,
    y0: f32,
    /// Largest point coordinates (the bounds are `[x0, x1] x [y0, y1]`).
    x1: f32,
    y1: f32,
    cell: f32,
    inv_cell: f32,
    cols: usize,
    rows: usize,
    /// Largest radius of all points.
    max_radius: f32,
    /// Local index range of cell `c`: `starts[c]..starts[c + 1]`.
    starts: Vec<u32>,
    /// Largest radius in each cell (`-1` for an empty cell).
    cell_max_radius: Vec<f32>,
    /// Per local index: centre x, centre y, radius², projected index.
    xs: Vec<f32>,
    ys: Vec<f32>,
    r2: Vec<f32>,
    /// Squared ratio-test radius, `max(r, ratio_radius)²`.
    r2w: Vec<f32>,
    pidx: Vec<u32>,
    /// Per local index: the point's descriptor, copied so a neighbourhood's descriptors are
    /// contiguous in memory.
    desc: Vec<Descriptor>,
    /// Per local index: the row of its descriptor in the slice candidates are compared
    /// against (`desc` if gathered, else the caller's map descriptors).
    didx: Vec<u32>,
    /// Whether `desc` was gathered.
    gathered: bool,
}

/// `floor` without a libm call; exact for |v| < 2^31. The grid code no longer needs it
/// ([`cell_index`] and [`cell_span`] give the same cells without it); kept as the form they are
/// tested against.
#[cfg(test)]
fn floor_f32(v: f32) -> f32 {
    let t = v as i32 as f32;
    if t > v {
        t - 1.0
    } else {
        t
    }
}

/// `(floor(v).max(0) as usize).min(n - 1)`, the clamped cell of a coordinate in cell units
/// (`n >= 1`), with one saturating conversion: for `v >= 0` truncation is `floor`, and
/// negative and NaN values convert to 0, which the clamp gives too (a test checks it against
/// the form with [`floor_f32`]).
#[inline]
fn cell_index(v: f32, n: usize) -> usize {
    (v as usize).min(n.saturating_sub(1))
}

/// The inclusive cell range `(cx0, cx1, cy0, cy1)` of the span `[lo_x, hi_x] x [lo_y, hi_y]`
/// given in cell units, clamped into a `cols x rows` grid (`cols, rows >= 1`), `None` if it
/// misses the grid. The same as flooring the four values, then `None` if `hi < 0` or
/// `lo >= n`, then clamping (`floor(v) < 0` iff `v < 0`, `floor(v) >= n` iff `v >= n` for an
/// integer n, and [`cell_index`] equals the clamped floor); a quiet NaN behaves as the floored
/// form's 0 does (a signalling NaN may not: on aarch64 the two `hi < 0` tests compile to one
/// `minnm`, which turns it into a NaN; [`Grid::cell_range`], the only caller, passes finite
/// values). A test compares the two forms.
#[inline]
fn cell_span(v: [f32; 4], cols: usize, rows: usize) -> Option<(usize, usize, usize, usize)> {
    let [lo_x, hi_x, lo_y, hi_y] = v;
    let (c, r) = (cols as f32, rows as f32);
    if hi_x < 0.0 || hi_y < 0.0 || lo_x >= c || lo_y >= r {
        return None;
    }
    Some((
        cell_index(lo_x, cols),
        cell_index(hi_x, cols),
        cell_index(lo_y, rows),
        cell_index(hi_y, rows),
    ))
}

/// Gather descriptors into grid order when each is expected in at least this many distances.
const GATHER_MIN_USES: f64 = 4.0;

/// [`Matcher`] prefetches the descriptor of the feature this many places ahead in its visiting
/// order (performance only).
const FEATURE_PREFETCH_AHEAD: usize = 4;

/// Point-grid cells are at least this many mean point spacings wide (performance only).
const SPARSE_CELL_PER_SPACING: f32 = 2.0;

/// Upper bound on grid cells (the cell size grows if the points spread over a larger area).
const MAX_GRID_CELLS: f32 = 1_048_576.0;

/// Stable counting sort of `(item, key)` pairs by key (< `n_keys`): the items in key order.
fn counting_sort(keys: &[(u32, usize)], n_keys: usize) -> Vec<u32> {
    let mut out = Vec::new();
    counting_sort_into(keys, n_keys, &mut Vec::new(), &mut out);
    out
}

/// [`counting_sort`] into reused buffers (`counts` is scratch space, `out` the result).
fn counting_sort_into(
    keys: &[(u32, usize)],
    n_keys: usize,
    counts: &mut Vec<u32>,
    out: &mut Vec<u32>,
) {
    bucket_sort_into(
        n_keys,
        keys.iter().map(|&(item, k)| (k, item)),
        0,
        counts,
        out,
    );
}

/// Cell size and counts of a grid over `[x_min, x_max] x [y_min, y_max]` (non-empty bounds):
/// `(cell, cols, rows)`, at least `cell_size_px` and at most [`MAX_GRID_CELLS`] cells.
fn grid_dims(
    x_min: f32,
    y_min: f32,
    x_max: f32,
    y_max: f32,
    cell_size_px: f32,
) -> (f32, usize, usize) {
    let area = (x_max - x_min).max(1.0) * (y_max - y_min).max(1.0);
    let cell = cell_size_px.max((area / MAX_GRID_CELLS).sqrt());
    let inv_cell = 1.0 / cell;
    let cols = (((x_max - x_min) * inv_cell).floor() as usize + 1).max(1);
    let rows = (((y_max - y_min) * inv_cell).floor() as usize + 1).max(1);
    (cell, cols, rows)
}

/// What the point grid's geometry needs from the projected points with a radius (NaN radii
/// left out): their pixel bounds, the largest ratio-circle radius `max(r, ratio_radius_px)`
/// (at least 0), and how many there are.
struct PointExtent {
    /// `[x_min, y_min, x_max, y_max]`, pixels (empty, i.e. min > max, without points).
    bounds: [f32; 4],
    max_radius: f32,
    count: usize,
}

impl PointExtent {
    const EMPTY: PointExtent = PointExtent {
        bounds: [
            f32::INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NEG_INFINITY,
        ],
        max_radius: 0.0,
        count: 0,
    };

    /// Folds in a point with radius `r` (left out if NaN).
    #[inline]
    fn add(&mut self, p: &ProjectedPoint, r: f32, ratio_radius_px: f32) {
        if r.is_nan() {
            return;
        }
        let [x_min, y_min, x_max, y_max] = &mut self.bounds;
        *x_min = x_min.min(p.pixel_px[0]);
        *y_min = y_min.min(p.pixel_px[1]);
        *x_max = x_max.max(p.pixel_px[0]);
        *y_max = y_max.max(p.pixel_px[1]);
        let rw = r.max(ratio_radius_px);
        self.max_radius = self.max_radius.max(rw);
        self.count += 1;
    }

    /// The point grid's cell size: at least `cell_size_px`, and at least twice the mean
    /// spacing of the points (`2 sqrt(area / count)`, ~4 points per cell) so that on sparse
    /// maps a feature's cell tests do not outnumber its circle tests (performance only: the
    /// same cell size for both implementations).
    fn cell_size(&self, cell_size_px: f32) -> f32 {
        let [x_min, y_min, x_max, y_max] = self.bounds;
        let area = f64::from((x_max - x_min).max(1.0)) * f64::from((y_max - y_min).max(1.0));
        let spacing = (area / self.count.max(1) as f64).sqrt() as f32;
        if spacing.is_finite() {
            cell_size_px.max(SPARSE_CELL_PER_SPACING * spacing)
        } else {
            cell_size_px
        }
    }

    fn of(projected: &[ProjectedPoint], radii: &[f32], ratio_radius_px: f32) -> PointExtent {
        let mut ext = PointExtent::EMPTY;
        for (p, &r) in projected.iter().zip(radii) {
            ext.add(p, r, ratio_radius_px);
        }
        ext
    }
}

impl Grid {
    /// A grid over `[x_min, y_min, x_max, y_max]` (empty if the bounds are empty) with every
    /// cell's largest radius unset (`-1`): the geometry [`Grid::shape`] gives for points with
    /// these bounds and this largest radius.
    fn with_bounds(bounds: [f32; 4], max_radius: f32, cell_size_px: f32) -> Grid {
        let mut grid = Grid::empty();
        grid.set_geometry(bounds, max_radius, cell_size_px);
        grid
    }

    /// An empty grid (no cells, no points), to be shaped by [`Grid::set_geometry`].
    fn empty() -> Grid {
        Grid {
            x0: 0.0,
            y0: 0.0,
            x1: 0.0,
            y1: 0.0,
            cell: 1.0,
            inv_cell: 1.0,
            cols: 0,
            rows: 0,
            max_radius: 0.0,
            starts: vec![0],
            cell_max_radius: Vec::new(),
            xs: Vec::new(),
            ys: Vec::new(),
            r2: Vec::new(),
            r2w: Vec::new(),
            pidx: Vec::new(),
            desc: Vec::new(),
            didx: Vec::new(),
            gathered: false,
        }
    }

    /// Gives the grid the geometry of [`Grid::with_bounds`], keeping its buffers' capacity;
    /// the per-point arrays are emptied and every cell's largest radius is unset (`-1`).
    fn set_geometry(&mut self, bounds: [f32; 4], max_radius: f32, cell_size_px: f32) {
        let [x_min, y_min, x_max, y_max] = bounds;
        self.max_radius = max_radius;
        self.starts.clear();
        self.starts.push(0);
        self.cell_max_radius.clear();
        self.xs.clear();
        self.ys.clear();
        self.r2.clear();
        self.r2w.clear();
        self.pidx.clear();
        self.desc.clear();
        self.didx.clear();
        self.gathered = false;
        // Empty bounds: no cells (the geometry of `Grid::empty`).
        let (x0, y0, x1, y1, (cell, cols, rows)) = if x_min > x_max || y_min > y_max {
            (0.0, 0.0, 0.0, 0.0, (1.0, 0, 0))
        } else {
            (
                x_min,
                y_min,
                x_max,
                y_max,
                grid_dims(x_min, y_min, x_max, y_max, cell_size_px),
            )
        };
        self.x0 = x0;
        self.y0 = y0;
        self.x1 = x1;
        self.y1 = y1;
        self.cell = cell;
        self.inv_cell = 1.0 / cell;
        self.cols = cols;
        self.rows = rows;
        self.cell_max_radius.resize(cols * rows, -1.0);
    }

    /// The grid's geometry only: bounds, cell size, the largest radius overall and per cell
    /// (no per-point arrays). Points with a NaN radius are left out.
    fn shape(
        projected: &[ProjectedPoint],
        radii: &[f32],
        cell_size_px: f32,
        ratio_radius_px: f32,
    ) -> Grid {
        let ext = PointExtent::of(projected, radii, ratio_radius_px);
        let mut grid = Grid::with_bounds(ext.bounds, ext.max_radius, ext.cell_size(cell_size_px));
        if grid.cols == 0 {
            return grid;
        }
        for (p, &r) in projected.iter().zip(radii) {
            if r.is_nan() {
                continue;
            }
            let c = grid.cell_of(p.pixel_px[0], p.pixel_px[1]);
            if let Some(m) = grid.cell_max_radius.get_mut(c) {
                *m = m.max(r.max(ratio_radius_px));
            }
        }
        grid
    }

    /// The reference path's grid: [`Grid::shape`] plus the points in cell order, and their
    /// descriptors gathered into that order when they are used often enough.
    fn build(
        projected: &[ProjectedPoint],
        radii: &[f32],
        map_descriptors: &[Descriptor],
        cell_size_px: f32,
        ratio_radius_px: f32,
        n_features: usize,
    ) -> Grid {
        let mut grid = Grid::shape(projected, radii, cell_size_px, ratio_radius_px);
        if grid.cols == 0 {
            return grid;
        }
        let n_cells = grid.cols * grid.rows;
        let keyed: Vec<(u32, usize)> = projected
            .iter()
            .zip(radii)
            .enumerate()
            .filter(|(_, (_, r))| !r.is_nan())
            .map(|(i, (p, _))| (i as u32, grid.cell_of(p.pixel_px[0], p.pixel_px[1])))
            .collect();
        let order = counting_sort(&keyed, n_cells);
        let n = order.len();
        grid.xs.reserve_exact(n);
        grid.ys.reserve_exact(n);
        grid.r2.reserve_exact(n);
        grid.r2w.reserve_exact(n);
        grid.pidx.reserve_exact(n);
        let mut counts = vec![0u32; n_cells + 1];
        for &pi in &order {
            let (Some(p), Some(&r)) = (projected.get(pi as usize), radii.get(pi as usize)) else {
                continue;
            };
            let c = grid.cell_of(p.pixel_px[0], p.pixel_px[1]);
            if let Some(k) = counts.get_mut(c + 1) {
                *k += 1;
            }
            grid.xs.push(p.pixel_px[0]);
            grid.ys.push(p.pixel_px[1]);
            grid.r2.push(r * r);
            let rw = r.max(ratio_radius_px);
            grid.r2w.push(rw * rw);
            grid.pidx.push(pi);
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        grid.starts = counts;
        // Gather the descriptors into local order only when each is expected to be compared
        // several times (the copy costs ~2 passes over 128 bytes per point): expected uses per
        // point = features x mean ratio-circle area / grid area.
        let max_radius = grid.max_radius;
        let n_pts = grid.xs.len().max(1) as f64;
        let mean_area =
            grid.r2w.iter().map(|&v| f64::from(v)).sum::<f64>() * std::f64::consts::PI / n_pts;
        let grid_area = f64::from(grid.x1 - grid.x0 + 2.0 * max_radius).max(1.0)
            * f64::from(grid.y1 - grid.y0 + 2.0 * max_radius).max(1.0);
        let uses_per_point = n_features as f64 * mean_area / grid_area;
        if uses_per_point < GATHER_MIN_USES {
            grid.didx = grid
                .pidx
                .iter()
                .map(|&pi| projected.get(pi as usize).map_or(u32::MAX, |p| p.map_index))
                .collect();
            return grid;
        }
        grid.gathered = true;
        grid.didx = (0..grid.pidx.len() as u32).collect();
        // Read in projected order (ascending map index within each frustum range, i.e.
        // sequential), write to the local slot.
        let mut local_of = vec![u32::MAX; projected.len()];
        for (l, &pi) in grid.pidx.iter().enumerate() {
            if let Some(slot) = local_of.get_mut(pi as usize) {
                *slot = l as u32;
            }
        }
        grid.desc = vec![[0u8; 128]; grid.pidx.len()];
        for (p, &l) in projected.iter().zip(&local_of) {
            if let (Some(dst), Some(src)) = (
                grid.desc.get_mut(l as usize),
                map_descriptors.get(p.map_index as usize),
            ) {
                *dst = *src;
            }
        }
        grid
    }

    /// Cell of a point centre (clamped into the grid; centres are inside by construction).
    fn cell_of(&self, x: f32, y: f32) -> usize {
        let (cx, cy) = self.cell_xy(x, y);
        cy * self.cols + cx
    }

    /// Column and row of [`Grid::cell_of`].
    #[inline]
    fn cell_xy(&self, x: f32, y: f32) -> (usize, usize) {
        let cx = cell_index((x - self.x0) * self.inv_cell, self.cols);
        let cy = cell_index((y - self.y0) * self.inv_cell, self.rows);
        (cx, cy)
    }

    /// Sort key of a feature: its cell, clamped into the grid (only the visiting order).
    fn sort_key(&self, x: f32, y: f32) -> Option<usize> {
        if !(x.is_finite() && y.is_finite()) || self.cols == 0 {
            return None;
        }
        Some(self.cell_of(x, y))
    }

    /// The cells a feature at (x, y) looks at, `(cx0, cx1, cy0, cy1)` inclusive: those within
    /// the largest radius of it, clamped into the grid; `None` if there are none (or the
    /// position is not finite).
    #[inline]
    fn cell_range(&self, x: f32, y: f32) -> Option<(usize, usize, usize, usize)> {
        if !(x.is_finite() && y.is_finite()) || self.cols == 0 {
            return None;
        }
        cell_span(
            [
                (x - self.max_radius - self.x0) * self.inv_cell,
                (x + self.max_radius - self.x0) * self.inv_cell,
                (y - self.max_radius - self.y0) * self.inv_cell,
                (y + self.max_radius - self.y0) * self.inv_cell,
            ],
            self.cols,
            self.rows,
        )
    }

    /// Whether cell (cx, cy) may hold a point whose ratio circle contains (x, y): the cell's
    /// rectangle lies within its largest radius of (x, y). Inclusive, with a little slack for
    /// rounding: the exact circle test follows.
    #[inline]
    fn reaches(&self, cx: usize, cy: usize, x: f32, y: f32) -> bool {
        let c = cy * self.cols + cx;
        let y_lo = self.y0 + cy as f32 * self.cell;
        let ddy = (y_lo - y).max(0.0).max(y - (y_lo + self.cell));
        let m = self.cell_max_radius.get(c).copied().unwrap_or(-1.0);
        let x_lo = self.x0 + cx as f32 * self.cell;
        let ddx = (x_lo - x).max(0.0).max(x - (x_lo + self.cell));
        m >= 0.0 && ddx * ddx + ddy * ddy <= m * m * 1.0001 + 1e-3
    }

    /// Calls `f(local range)` for every run of consecutive cells that may hold a point whose
    /// circle contains (x, y).
    fn for_each_candidate_range(&self, x: f32, y: f32, mut f: impl FnMut(usize, usize)) {
        let Some((cx0, cx1, cy0, cy1)) = self.cell_range(x, y) else {
            return;
        };
        for cy in cy0..=cy1 {
            let mut run: Option<(usize, usize)> = None;
            for cx in cx0..=cx1 {
                let c = cy * self.cols + cx;
                let reach = self.reaches(cx, cy, x, y);
                let (a, b) = (
                    self.starts.get(c).copied().unwrap_or(0) as usize,
                    self.starts.get(c + 1).copied().unwrap_or(0) as usize,
                );
                match (reach, run) {
                    (true, Some((ra, _))) => run = Some((ra, b)),
                    (true, None) => run = Some((a, b)),
                    (false, Some((ra, rb))) => {
                        f(ra, rb);
                        run = None;
                    }
                    (false, None) => {}
                }
            }
            if let Some((ra, rb)) = run {
                f(ra, rb);
            }
        }
    }
}

/// Sanitised search radius of a projected point: clamped to `max_radius_px`, NaN (= skip the
/// point) if its pixel, or radius is not finite or the radius is negative.
fn effective_radius(p: &ProjectedPoint, max_radius_px: f32) -> f32 {
    if p.pixel_px[0].is_finite() && p.pixel_px[1].is_finite() && p.radius_px >= 0.0 {
        // `min` also maps +inf to the clamp.
        p.radius_px.min(max_radius_px)
    } else {
        f32::NAN
    }
}

/// The checks both implementations make before matching: config, features, counts, and that
/// every projected point names a distinct, existing map point. `seen` is scratch space.
fn validate_inputs(
    projected: &[ProjectedPoint],
    map_descriptors: &[Descriptor],
    features: &FrameFeatures,
    cfg: &MatchConfig,
    seen: &mut Vec<u64>,
) -> Result<(), DetectError> {
    validate_config(projected, features, cfg)?;
    let mut ids = MapIndexCheck::new(map_descriptors.len(), seen);
    for (pi, p) in projected.iter().enumerate() {
        ids.check(projected, pi, p)?;
    }
    Ok(())
}

/// The config, the features and the number of projected points.
fn validate_config(
    projected: &[ProjectedPoint],
    features: &FrameFeatures,
    cfg: &MatchConfig,
) -> Result<(), DetectError> {
    cfg.validate()?;
    features.validate()?;
    // Results index projected points with u32, and the matcher keeps a flag in the top bit
    // of its candidates' point indices: at most 2^31 - 1 points (both implementations).
    if projected.len() > MAX_PROJECTED_POINTS {
        return Err(DetectError::TooMany {
            what: "projected points (at most 2^31 - 1)",
            count: projected.len(),
        });
    }
    Ok(())
}

/// Most projected points one matching run takes (`OWN_FLAG` must stay clear of the indices).
const MAX_PROJECTED_POINTS: usize = (OWN_FLAG - 1) as usize;

/// Checks that every projected point names an existing map point, and no point twice (one bit
/// per map point), one point at a time so the check can share a pass with other work.
struct MapIndexCheck<'a> {
    map_len: usize,
    seen: &'a mut Vec<u64>,
}

impl<'a> MapIndexCheck<'a> {
    fn new(map_len: usize, seen: &'a mut Vec<u64>) -> MapIndexCheck<'a> {
        seen.clear();
        seen.resize(map_len.div_ceil(64), 0);
        MapIndexCheck { map_len, seen }
    }

    /// Checks point `pi` (`p`) of `projected`; the first failing point in projected order
    /// gives the error.
    #[inline]
    fn check(
        &mut self,
        projected: &[ProjectedPoint],
        pi: usize,
        p: &ProjectedPoint,
    ) -> Result<(), DetectError> {
        let idx = p.map_index;
        let i = idx as usize;
        let (w, b) = (i / 64, 1u64 << (i % 64));
        let Some(word) = self.seen.get_mut(w).filter(|_| i < self.map_len) else {
            return Err(DetectError::MapIndexOutOfRange {
                projected_index: pi,
                map_index: idx,
                map_len: self.map_len,
            });
        };
        if *word & b != 0 {
            let first = projected
                .iter()
                .position(|p| p.map_index == idx)
                .unwrap_or(0);
            return Err(DetectError::DuplicateMapIndex {
                map_index: idx,
                first,
                second: pi,
            });
        }
        *word |= b;
        Ok(())
    }
}

/// Per feature: `Ok((projected index, distance, single candidate))` or why it failed.
type Verdict = Result<(u32, u32, bool), UnmatchedReason>;

/// The acceptance tests of one feature, from its best candidate inside its own circle
/// (`best_d`, at projected index `pi`), the best other distance of the neighbourhood
/// (`other_d`) and the number of candidates.
fn verdict(cfg: &MatchConfig, pi: u32, best_d: u32, other_d: u32, candidates: u32) -> Verdict {
    let ratio_sq = f64::from(cfg.ratio) * f64::from(cfg.ratio);
    let single = candidates == 1;
    let limit = if single {
        cfg.max_distance_sq_single.min(cfg.max_distance_sq)
    } else {
        cfg.max_distance_sq
    };
    if best_d > limit {
        Err(UnmatchedReason::DistanceTooLarge)
    } else if !single && (f64::from(best_d) >= ratio_sq * f64::from(other_d)) {
        Err(UnmatchedReason::Ambiguous)
    } else {
        Ok((pi, best_d, single))
    }
}

/// Conflicts (per projected point, the (distance, feature) minimum owns it) and the result
/// lists. `owner` is scratch space.
fn finish(
    projected: &[ProjectedPoint],
    candidate: &[Verdict],
    mut stats: MatchStats,
    owner: &mut Vec<(u32, u32)>,
) -> MatchResult {
    owner.clear();
    owner.resize(projected.len(), (u32::MAX, u32::MAX));
    for (fi, c) in candidate.iter().enumerate() {
        if let Ok((pi, d, _)) = *c {
            if let Some(o) = owner.get_mut(pi as usize) {
                if (d, fi as u32) < *o {
                    *o = (d, fi as u32);
                }
            }
        }
    }
    let mut result = MatchResult::default();
    for (fi, c) in candidate.iter().enumerate() {
        let fi = fi as u32;
        match *c {
            Ok((pi, d, single)) => {
                let owned = owner.get(pi as usize).is_some_and(|o| o.1 == fi);
                if owned {
                    if single {
                        stats.single_candidate_matches += 1;
                    }
                    result.matches.push(Match {
                        feature_index: fi,
                        map_index: projected.get(pi as usize).map_or(u32::MAX, |p| p.map_index),
                        projected_index: pi,
                        distance_sq: d,
                    });
                } else {
                    result.unmatched_features.push(fi);
                    result.unmatched_reasons.push(UnmatchedReason::LostConflict);
                }
            }
            Err(reason) => {
                result.unmatched_features.push(fi);
                result.unmatched_reasons.push(reason);
            }
        }
    }
    result.unseen_points = owner
        .iter()
        .enumerate()
        .filter(|(_, o)| o.1 == u32::MAX)
        .map(|(pi, _)| pi as u32)
        .collect();
    result.stats = stats;
    result
}

/// Matches frame features against projected map points by directed search.
///
/// `map_descriptors` is indexed by `ProjectedPoint::map_index` (normally `Map::descriptors()`).
/// Errors: invalid config, features not index-aligned, a map index out of range, or two
/// projected points naming the same map point. Projected points with a non-finite pixel or
/// radius are never matched (they end up in `unseen_points`); features with a non-finite
/// position are unmatched with [`UnmatchedReason::NoCandidate`].
///
/// This allocates its scratch space on every call; [`Matcher::run`] reuses it across calls
/// (same result).
pub fn directed_match(
    projected: &[ProjectedPoint],
    map_descriptors: &[Descriptor],
    features: &FrameFeatures,
    cfg: &MatchConfig,
) -> Result<MatchResult, DetectError> {
    Matcher::new().run(projected, map_descriptors, features, cfg)
}

/// The straightforward implementation of [`directed_match`] (feature by feature, each feature
/// gathering its candidates from the point grid, then [`best_two`]). Slower on large maps; kept
/// as the reference the optimised [`Matcher`] is tested against (the results are identical,
/// `MatchStats` included). Not part of the API: reached through [`crate::testing`].
#[doc(hidden)]
pub fn directed_match_reference(
    projected: &[ProjectedPoint],
    map_descriptors: &[Descriptor],
    features: &FrameFeatures,
    cfg: &MatchConfig,
) -> Result<MatchResult, DetectError> {
    validate_inputs(projected, map_descriptors, features, cfg, &mut Vec::new())?;
    let radii: Vec<f32> = projected
        .iter()
        .map(|p| effective_radius(p, cfg.max_radius_px))
        .collect();
    let grid = Grid::build(
        projected,
        &radii,
        map_descriptors,
        cfg.cell_size_px,
        cfg.ratio_radius_px,
        features.len(),
    );
    let desc_rows: &[Descriptor] = if grid.gathered {
        &grid.desc
    } else {
        map_descriptors
    };
    let mut stats = MatchStats {
        points_bucketed: grid.xs.len() as u32,
        grid_cells: (grid.cols * grid.rows) as u32,
        ..MatchStats::default()
    };

    let mut candidate: Vec<Verdict> = vec![Err(UnmatchedReason::NoCandidate); features.len()];
    // Visit features in cell order (cache reuse of the neighbourhood's descriptors).
    let keyed: Vec<(u32, usize)> = features
        .keypoints
        .iter()
        .enumerate()
        .filter_map(|(fi, kp)| grid.sort_key(kp.x_px, kp.y_px).map(|c| (fi as u32, c)))
        .collect();
    let order = counting_sort(&keyed, grid.cols * grid.rows);
    // Candidates within the ratio-test radius, and whether each is inside its own circle.
    let mut local_idx: Vec<u32> = Vec::new();
    let mut inside: Vec<bool> = Vec::new();
    let mut desc_idx: Vec<u32> = Vec::new();
    for &fi in &order {
        let (Some(kp), Some(desc)) = (
            features.keypoints.get(fi as usize),
            features.descriptors.get(fi as usize),
        ) else {
            continue;
        };
        local_idx.clear();
        desc_idx.clear();
        inside.clear();
        let (x, y) = (kp.x_px, kp.y_px);
        let mut n_inside = 0usize;
        grid.for_each_candidate_range(x, y, |a, b| {
            let (Some(xs), Some(ys), Some(r2), Some(r2w)) = (
                grid.xs.get(a..b),
                grid.ys.get(a..b),
                grid.r2.get(a..b),
                grid.r2w.get(a..b),
            ) else {
                return;
            };
            for (k, (((&px, &py), &rr), &rw)) in xs.iter().zip(ys).zip(r2).zip(r2w).enumerate() {
                let dx = x - px;
                let dy = y - py;
                let d2 = dx * dx + dy * dy;
                if d2 <= rw {
                    let own = d2 <= rr;
                    n_inside += usize::from(own);
                    local_idx.push((a + k) as u32);
                    desc_idx.push(grid.didx.get(a + k).copied().unwrap_or(u32::MAX));
                    inside.push(own);
                }
            }
        });
        if n_inside == 0 {
            continue;
        }
        let b2 = best_two(desc, desc_rows, &desc_idx);
        stats.distances_computed += u64::from(b2.candidates);
        let Some(pos) = b2.best else {
            continue;
        };
        // The match is the best candidate inside its own circle; the ratio test compares it
        // with the best other candidate of the whole neighbourhood.
        let (best_pos, best_d, other_d) = if inside.get(pos as usize).copied().unwrap_or(false) {
            (pos as usize, b2.best_distance_sq, b2.second_distance_sq)
        } else {
            let mut best = (usize::MAX, u32::MAX);
            for (k, (&di, &own)) in desc_idx.iter().zip(&inside).enumerate() {
                if own {
                    if let Some(d) = desc_rows.get(di as usize) {
                        let dist = crate::distance::distance_sq(desc, d);
                        if dist < best.1 {
                            best = (k, dist);
                        }
                    }
                }
            }
            (best.0, best.1, b2.best_distance_sq)
        };
        let pi = local_idx
            .get(best_pos)
            .and_then(|&l| grid.pidx.get(l as usize))
            .copied()
            .unwrap_or(u32::MAX);
        if let Some(slot) = candidate.get_mut(fi as usize) {
            *slot = verdict(cfg, pi, best_d, other_d, b2.candidates);
        }
    }
    Ok(finish(projected, &candidate, stats, &mut Vec::new()))
}

/// The candidates of one feature in [`Matcher`]'s pipeline, in the reference's visiting order:
/// local indices in the point grid with the own-circle flag in the top bit
/// ([`OWN_FLAG`]), and their map indices (descriptor rows).
#[derive(Debug, Default)]
struct Candidates {
    /// Feature index (`u32::MAX`: nothing pending).
    feature: u32,
    /// `packed[..len]` are the candidates and `rows[..len]` their map rows; the rest (both
    /// buffers have the same length) is room for branch-free and whole-chunk writes.
    packed: Vec<u32>,
    rows: Vec<u32>,
    len: usize,
}

/// Top bit of a [`Candidates`] entry: the feature lies inside the point's own circle.
const OWN_FLAG: u32 = 1 << 31;

impl Candidates {
    fn clear(&mut self) {
        self.feature = u32::MAX;
        self.len = 0;
    }

    /// The candidates' packed entries.
    #[inline(always)]
    fn entries(&self) -> &[u32] {
        self.packed.get(..self.len).unwrap_or(&[])
    }

    /// The candidates' map rows (index-aligned with [`Candidates::entries`]).
    #[inline(always)]
    fn map_rows(&self) -> &[u32] {
        self.rows.get(..self.len).unwrap_or(&[])
    }

    /// Makes room for `extra` more entries (and rows) after the current ones, so that
    /// `packed[len..len + extra]` and `rows[len..len + extra]` exist.
    #[inline(always)]
    fn reserve_chunks(&mut self, extra: usize) {
        let need = self.len + extra;
        if self.packed.len() < need {
            let n = need.next_power_of_two();
            self.packed.resize(n, 0);
            self.rows.resize(n, 0);
        }
    }
}

/// Directed-search matcher with reusable scratch space; gives exactly the result of
/// [`directed_match_reference`], faster.
///
/// It runs the reference's algorithm (the same point grid, the same cell tests, the same
/// visiting order, so the same candidates, ties and statistics) with three changes that only
/// affect speed:
/// * the points' centres and squared radii are laid out as arrays in the grid's local order,
///   and the circle tests of a run of cells take 8 points at a time (SSE2 on x86-64), with a
///   compaction of the hits that has no data-dependent branches;
/// * the descriptors are never copied: each feature's candidate descriptors (random rows of
///   the map's table) are requested from memory, spread over the loop, while the previous
///   feature's distances are computed ([`distances_sq_into_prefetching`]), a two-stage
///   software pipeline that hides much of the memory latency;
/// * every buffer, the point grid's included, is kept across calls (no allocation per frame
///   once the matcher has seen a frame as large).
#[derive(Debug)]
pub struct Matcher {
    /// How candidates are gathered (the widest form this CPU runs).
    gather: GatherKernel,
    seen: Vec<u64>,
    radii: Vec<f32>,
    /// The point grid's geometry, cell ranges and per-cell largest radii (its per-point arrays
    /// stay empty: the points are in `points`).
    grid: Option<Grid>,
    /// The projected points in the grid's local order (row-major cells, projected order within
    /// a cell), as the reference's `Grid::build` orders them.
    points: Vec<GridPoint>,
    /// The circle-test fields of `points`, as lanes.
    lanes: PointLanes,
    /// Per projected point: its point-grid cell (`u32::MAX`: skipped).
    cells: Vec<u32>,
    next_slot: Vec<u32>,
    /// Features with a cell key, and their visiting order.
    keyed: Vec<(u32, usize)>,
    order: Vec<u32>,
    counts: Vec<u32>,
    /// The feature whose candidates are being gathered and the one whose distances are due.
    gathering: Candidates,
    pending: Candidates,
    dists: Vec<u32>,
    candidate: Vec<Verdict>,
    owner: Vec<(u32, u32)>,
}

impl Default for Matcher {
    /// [`Matcher::new`].
    fn default() -> Matcher {
        Matcher::new()
    }
}

impl Matcher {
    /// A matcher with empty scratch space (it grows to the largest frame seen), gathering
    /// candidates with the widest form this CPU runs.
    pub fn new() -> Matcher {
        Matcher {
            gather: GatherKernel::best_available(),
            seen: Vec::new(),
            radii: Vec::new(),
            grid: None,
            points: Vec::new(),
            lanes: PointLanes::default(),
            cells: Vec::new(),
            next_slot: Vec::new(),
            keyed: Vec::new(),
            order: Vec::new(),
            counts: Vec::new(),
            gathering: Candidates::default(),
            pending: Candidates::default(),
            dists: Vec::new(),
            candidate: Vec::new(),
            owner: Vec::new(),
        }
    }

    /// Same as [`directed_match`], reusing this matcher's buffers.
    pub fn run(
        &mut self,
        projected: &[ProjectedPoint],
        map_descriptors: &[Descriptor],
        features: &FrameFeatures,
        cfg: &MatchConfig,
    ) -> Result<MatchResult, DetectError> {
        validate_config(projected, features, cfg)?;
        // One pass: map indices (the reference's checks, same first error), radii, extent.
        self.radii.clear();
        self.radii.reserve(projected.len());
        let mut ext = PointExtent::EMPTY;
        let mut ids = MapIndexCheck::new(map_descriptors.len(), &mut self.seen);
        for (pi, p) in projected.iter().enumerate() {
            ids.check(projected, pi, p)?;
            let r = effective_radius(p, cfg.max_radius_px);
            self.radii.push(r);
            ext.add(p, r, cfg.ratio_radius_px);
        }
        let mut grid = self.grid.take().unwrap_or_else(Grid::empty);
        grid.set_geometry(ext.bounds, ext.max_radius, ext.cell_size(cfg.cell_size_px));
        self.fill_points(&mut grid, projected, cfg.ratio_radius_px);
        self.lanes.fill(&self.points);
        let mut stats = MatchStats {
            points_bucketed: self.points.len() as u32,
            grid_cells: (grid.cols * grid.rows) as u32,
            ..MatchStats::default()
        };
        self.candidate.clear();
        self.candidate
            .resize(features.len(), Err(UnmatchedReason::NoCandidate));
        if grid.cols > 0 {
            self.visit_features(&grid, map_descriptors, features, cfg, &mut stats);
        }
        self.grid = Some(grid);
        Ok(finish(projected, &self.candidate, stats, &mut self.owner))
    }

    /// Buckets the points into `grid` (shaped by [`Grid::set_geometry`]): per-cell largest
    /// radii, cell ranges, and `self.points` in local order, one record per point (a single
    /// scattered write each). Points with a NaN radius are left out.
    fn fill_points(&mut self, grid: &mut Grid, projected: &[ProjectedPoint], ratio_radius_px: f32) {
        self.points.clear();
        if grid.cols == 0 {
            return;
        }
        let n_cells = grid.cols * grid.rows;
        grid.starts.clear();
        grid.starts.resize(n_cells + 1, 0);
        self.cells.clear();
        for (p, &r) in projected.iter().zip(&self.radii) {
            if r.is_nan() {
                self.cells.push(u32::MAX);
                continue;
            }
            let c = grid.cell_of(p.pixel_px[0], p.pixel_px[1]);
            self.cells.push(c as u32);
            if let Some(k) = grid.starts.get_mut(c + 1) {
                *k += 1;
            }
            if let Some(m) = grid.cell_max_radius.get_mut(c) {
                *m = m.max(r.max(ratio_radius_px));
            }
        }
        for i in 1..grid.starts.len() {
            grid.starts[i] += grid.starts[i - 1];
        }
        let n = grid.starts.get(n_cells).copied().unwrap_or(0) as usize;
        self.points.resize(n, GridPoint::default());
        self.next_slot.clear();
        self.next_slot
            .extend_from_slice(grid.starts.get(..n_cells).unwrap_or(&[]));
        for (pi, ((p, &r), &c)) in projected
            .iter()
            .zip(&self.radii)
            .zip(&self.cells)
            .enumerate()
        {
            let Some(slot) = self.next_slot.get_mut(c as usize) else {
                continue;
            };
            let s = *slot as usize;
            *slot += 1;
            let rw = r.max(ratio_radius_px);
            if let Some(gp) = self.points.get_mut(s) {
                *gp = GridPoint {
                    x: p.pixel_px[0],
                    y: p.pixel_px[1],
                    r2w: rw * rw,
                    r2: r * r,
                    projected_index: pi as u32,
                    map_index: p.map_index,
                };
            }
        }
    }

    /// The reference's feature loop as a two-stage pipeline: gather (and prefetch) the
    /// candidates of feature k, then compute the distances and verdict of feature k - 1.
    fn visit_features(
        &mut self,
        grid: &Grid,
        map_descriptors: &[Descriptor],
        features: &FrameFeatures,
        cfg: &MatchConfig,
        stats: &mut MatchStats,
    ) {
        // Visit features in cell order (neighbouring features share candidates, whose
        // descriptors are then still in cache), as the reference does.
        self.keyed.clear();
        self.keyed.extend(
            features
                .keypoints
                .iter()
                .enumerate()
                .filter_map(|(fi, kp)| grid.sort_key(kp.x_px, kp.y_px).map(|c| (fi as u32, c))),
        );
        counting_sort_into(
            &self.keyed,
            grid.cols * grid.rows,
            &mut self.counts,
            &mut self.order,
        );
        self.pending.clear();
        let order = std::mem::take(&mut self.order);
        for (k, &fi) in order.iter().enumerate() {
            let Some(kp) = features.keypoints.get(fi as usize) else {
                continue;
            };
            if let Some(q) = order
                .get(k + FEATURE_PREFETCH_AHEAD)
                .and_then(|&ahead| features.descriptors.get(ahead as usize))
            {
                prefetch_descriptor(q);
            }
            self.gathering.clear();
            let any_inside =
                self.gather
                    .run(grid, &self.lanes, kp.x_px, kp.y_px, &mut self.gathering);
            // A feature without a candidate inside its own circle is NoCandidate, with no
            // distance computed (as in the reference): it does not enter the pipeline.
            if any_inside {
                self.gathering.feature = fi;
                std::mem::swap(&mut self.gathering, &mut self.pending);
                // `gathering` now holds the previous pending feature (if any).
                self.decide(map_descriptors, features, cfg, stats);
            }
        }
        // The last pending feature.
        std::mem::swap(&mut self.gathering, &mut self.pending);
        self.decide(map_descriptors, features, cfg, stats);
        self.gathering.clear();
        self.pending.clear();
        self.order = order;
    }

    /// Distances, best two and verdict of the feature in `self.gathering` (the one that just
    /// left the pipeline), as in the reference: the match is the best candidate inside its
    /// own circle; the ratio test compares it with the best other candidate of the whole
    /// neighbourhood.
    fn decide(
        &mut self,
        map_descriptors: &[Descriptor],
        features: &FrameFeatures,
        cfg: &MatchConfig,
        stats: &mut MatchStats,
    ) {
        let c = &self.gathering;
        let fi = c.feature;
        let Some(q) = features.descriptors.get(fi as usize) else {
            return;
        };
        self.dists.clear();
        // While these distances are computed, the next feature's candidates are requested.
        distances_sq_into_prefetching(
            q,
            map_descriptors,
            c.map_rows(),
            &mut self.dists,
            self.pending.map_rows(),
        );
        // `BestTwo::push` and the first strict minimum inside the own circles, without
        // data-dependent branches: candidates ranked by `(distance << 32) | position`, which
        // orders like "smaller distance, then earlier" (ties keep the earlier as the best and
        // become the second).
        let mut best = u64::MAX;
        let mut second_d = u32::MAX;
        let mut inside = u64::MAX;
        for (k, (&d, &e)) in self.dists.iter().zip(c.entries()).enumerate() {
            let own = e & OWN_FLAG != 0;
            let cand = (u64::from(d) << 32) | k as u64;
            let lt = cand < best;
            second_d = if lt {
                (best >> 32) as u32
            } else {
                second_d.min(d)
            };
            best = best.min(cand);
            inside = if own { inside.min(cand) } else { inside };
        }
        let candidates = self.dists.len() as u32;
        stats.distances_computed += u64::from(candidates);
        if best == u64::MAX || inside == u64::MAX {
            return;
        }
        let (best_pos, best_d, other_d) = if inside == best {
            ((best & 0xFFFF_FFFF) as usize, (best >> 32) as u32, second_d)
        } else {
            (
                (inside & 0xFFFF_FFFF) as usize,
                (inside >> 32) as u32,
                (best >> 32) as u32,
            )
        };
        let pi = c
            .entries()
            .get(best_pos)
            .and_then(|&e| self.points.get((e & !OWN_FLAG) as usize))
            .map_or(u32::MAX, |p| p.projected_index);
        if let Some(slot) = self.candidate.get_mut(fi as usize) {
            *slot = verdict(cfg, pi, best_d, other_d, candidates);
        }
    }
}

/// Lane width of [`PointLanes`]' circle tests.
const LANES: usize = 8;

/// The circle-test fields of [`Matcher`]'s points as separate arrays in local order (a
/// sequential copy of the [`GridPoint`] records once they are bucketed), each padded with
/// [`LANES`] entries so that every run can be tested a whole chunk of lanes at a time.
#[derive(Debug, Default)]
struct PointLanes {
    x: Vec<f32>,
    y: Vec<f32>,
    r2w: Vec<f32>,
    r2: Vec<f32>,
    /// Map index (descriptor row); padding `u32::MAX`.
    m: Vec<u32>,
}

impl PointLanes {
    /// Copies the fields of `points` (padding: NaN centres, which no circle test accepts).
    fn fill(&mut self, points: &[GridPoint]) {
        self.x.clear();
        self.y.clear();
        self.r2w.clear();
        self.r2.clear();
        self.m.clear();
        // Room for the padding too: growing afterwards would copy each array.
        let n = points.len() + LANES;
        for v in [&mut self.x, &mut self.y, &mut self.r2w, &mut self.r2] {
            v.reserve(n);
        }
        self.m.reserve(n);
        self.x.extend(points.iter().map(|p| p.x));
        self.y.extend(points.iter().map(|p| p.y));
        self.r2w.extend(points.iter().map(|p| p.r2w));
        self.r2.extend(points.iter().map(|p| p.r2));
        self.m.extend(points.iter().map(|p| p.map_index));
        for v in [&mut self.x, &mut self.y, &mut self.r2w, &mut self.r2] {
            v.extend(std::iter::repeat_n(f32::NAN, LANES));
        }
        self.m.extend(std::iter::repeat_n(u32::MAX, LANES));
    }

    /// Bit masks of the chunk of [`LANES`] points starting at local index `i`: bit j of the
    /// first is set when point i + j's ratio circle contains (x, y) (`d2 <= rw²`, the
    /// reference's expression, feature minus point), of the second when its own circle does
    /// (`d2 <= r²`). `None` past the padded end.
    #[inline(always)]
    fn chunk_masks(&self, i: usize, x: f32, y: f32) -> Option<(u32, u32)> {
        let xs: &[f32; LANES] = self.x.get(i..i + LANES)?.try_into().ok()?;
        let ys: &[f32; LANES] = self.y.get(i..i + LANES)?.try_into().ok()?;
        let rw: &[f32; LANES] = self.r2w.get(i..i + LANES)?.try_into().ok()?;
        let ro: &[f32; LANES] = self.r2.get(i..i + LANES)?.try_into().ok()?;
        #[cfg(target_arch = "x86_64")]
        {
            Some(chunk_masks_sse2([xs, ys, rw, ro], x, y))
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Some(chunk_masks_lanes([xs, ys, rw, ro], x, y))
        }
    }
}

/// The mask of a chunk's lanes that lie before the end of its run (`left` points remain).
#[inline(always)]
fn valid_lanes(left: usize) -> u32 {
    if left >= LANES {
        u32::MAX
    } else {
        (1u32 << left) - 1
    }
}

/// One chunk of [`PointLanes`]: x, y, ratio radius² and own radius² of [`LANES`] points.
type Chunk<'a> = [&'a [f32; LANES]; 4];

/// [`PointLanes::chunk_masks`] as plain loops over the lanes (the form for targets other than
/// x86-64, and the one the x86-64 form is tested against).
#[cfg(any(not(target_arch = "x86_64"), test))]
#[inline(always)]
fn chunk_masks_lanes(chunk: Chunk<'_>, x: f32, y: f32) -> (u32, u32) {
    let [xs, ys, rw, ro] = chunk;
    let mut wide = 0u32;
    let mut own = 0u32;
    for j in 0..LANES {
        let dx = x - xs[j];
        let dy = y - ys[j];
        let d2 = dx * dx + dy * dy;
        wide |= u32::from(d2 <= rw[j]) << j;
        own |= u32::from(d2 <= ro[j]) << j;
    }
    (wide, own)
}

/// [`chunk_masks_lanes`] with SSE2 (part of every x86-64 CPU, so no run-time check): the same
/// IEEE operations per lane (subtract, two multiplies, add; `<=` is false for NaN in both),
/// two 4-lane halves, and the comparisons' sign bits as the masks. The compiler does not find
/// this form for the baseline target (it builds the masks bit by bit).
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
#[inline(always)]
fn chunk_masks_sse2(chunk: Chunk<'_>, x: f32, y: f32) -> (u32, u32) {
    let [xs, ys, rw, ro] = chunk;
    use std::arch::x86_64::{
        _mm_add_ps, _mm_cmple_ps, _mm_loadu_ps, _mm_movemask_ps, _mm_mul_ps, _mm_set1_ps,
        _mm_sub_ps,
    };
    let mut wide = 0u32;
    let mut own = 0u32;
    // SAFETY: SSE and SSE2 are part of the x86-64 baseline (every x86-64 CPU runs them; the
    // intrinsics are `unsafe` only because they carry `#[target_feature]`). `k` is 0 or 4, so
    // each unaligned 4-float load reads elements k..k + 4 of an array of LANES = 8 floats.
    unsafe {
        let (fx, fy) = (_mm_set1_ps(x), _mm_set1_ps(y));
        for k in [0, 4] {
            let px = _mm_loadu_ps(xs.as_ptr().add(k));
            let py = _mm_loadu_ps(ys.as_ptr().add(k));
            let pw = _mm_loadu_ps(rw.as_ptr().add(k));
            let po = _mm_loadu_ps(ro.as_ptr().add(k));
            let dx = _mm_sub_ps(fx, px);
            let dy = _mm_sub_ps(fy, py);
            let d2 = _mm_add_ps(_mm_mul_ps(dx, dx), _mm_mul_ps(dy, dy));
            wide |= (_mm_movemask_ps(_mm_cmple_ps(d2, pw)) as u32) << k;
            own |= (_mm_movemask_ps(_mm_cmple_ps(d2, po)) as u32) << k;
        }
    }
    (wide, own)
}

/// One projected point in [`Matcher`]'s grid: centre, squared ratio-circle and own radius,
/// projected and map index. Bucketing writes each point's record once, to its scattered slot;
/// [`PointLanes::fill`] then copies the circle-test fields out sequentially. (Scattering only
/// the projected index and gathering the fields from the projected list afterwards keeps no
/// second copy, but its random reads made each pass ~0.25 ms slower on `synthetic50k`.)
#[derive(Debug, Clone, Copy, Default)]
struct GridPoint {
    x: f32,
    y: f32,
    /// `max(r, ratio_radius_px)²`.
    r2w: f32,
    /// `r²`.
    r2: f32,
    projected_index: u32,
    map_index: u32,
}

/// The candidates of a feature at (x, y): every point of the reference's candidate cell runs
/// whose ratio circle contains it (`d2 <= rw²`, the reference's expression, feature minus
/// point), in local order, with its own-circle flag (`d2 <= r²`), and their map rows. Returns
/// whether any of them has the feature inside its own circle.
///
/// Each run of cells is tested [`LANES`] points at a time ([`PointLanes::chunk_masks`]). Every
/// lane's entry is then written, and the write position advances by the lane's hit bit: a
/// compaction without data-dependent branches.
#[inline]
fn gather_candidates(
    grid: &Grid,
    lanes: &PointLanes,
    x: f32,
    y: f32,
    out: &mut Candidates,
) -> bool {
    let mut inside = 0u32;
    grid.for_each_candidate_range(x, y, |a, b| {
        let chunks = (b - a).div_ceil(LANES);
        out.reserve_chunks(chunks * LANES);
        let need = out.len + chunks * LANES;
        let Some(dst) = out.packed.get_mut(out.len..need) else {
            return;
        };
        let mut n = 0usize;
        for c in 0..chunks {
            let i = a + c * LANES;
            let Some((wide, own)) = lanes.chunk_masks(i, x, y) else {
                break;
            };
            let valid = valid_lanes(b - i);
            let hits = wide & valid;
            inside |= own & hits;
            for j in 0..LANES {
                if let Some(slot) = dst.get_mut(n) {
                    *slot = (i + j) as u32 | (own >> j & 1) << 31;
                }
                n += (hits >> j & 1) as usize;
            }
        }
        out.len += n;
    });
    let Candidates {
        packed, rows, len, ..
    } = out;
    for (&e, row) in packed.iter().zip(rows.iter_mut()).take(*len) {
        *row = lanes
            .m
            .get((e & !OWN_FLAG) as usize)
            .copied()
            .unwrap_or(u32::MAX);
    }
    inside != 0
}

/// Which form of [`gather_candidates`] a [`Matcher`] runs; every form gives the same
/// candidates, rows and answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum GatherKernel {
    /// [`gather_candidates`] (portable; SSE2 circle tests on x86-64).
    Portable,
    /// [`gather_candidates_avx2`] (x86-64 with AVX2 and POPCNT, checked at run time).
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

impl GatherKernel {
    /// The widest form this CPU runs.
    fn best_available() -> GatherKernel {
        // The distance kernels' (cached) AVX2 check, and POPCNT (std caches that one).
        #[cfg(target_arch = "x86_64")]
        if crate::distance::Kernel::best_available() == crate::distance::Kernel::Avx2
            && std::arch::is_x86_feature_detected!("popcnt")
        {
            return GatherKernel::Avx2;
        }
        GatherKernel::Portable
    }

    /// Every form this CPU runs (for the tests).
    #[cfg(test)]
    fn available() -> Vec<GatherKernel> {
        let mut v = vec![GatherKernel::Portable];
        if GatherKernel::best_available() != GatherKernel::Portable {
            v.push(GatherKernel::best_available());
        }
        v
    }

    /// [`gather_candidates`] in this form.
    #[inline(always)]
    #[allow(unsafe_code)]
    fn run(self, grid: &Grid, lanes: &PointLanes, x: f32, y: f32, out: &mut Candidates) -> bool {
        match self {
            GatherKernel::Portable => gather_candidates(grid, lanes, x, y, out),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Avx2` is only chosen (`best_available`) when the CPU has AVX2 and POPCNT.
            GatherKernel::Avx2 => unsafe { gather_candidates_avx2(grid, lanes, x, y, out) },
        }
    }
}

/// For each 8-bit hit mask, the lanes of its set bits in ascending order (then zeros): the
/// lane selector that moves a chunk's hits to its front ("left-packing").
#[cfg(target_arch = "x86_64")]
const LEFT_PACK: [[u8; 8]; 256] = {
    let mut t = [[0u8; 8]; 256];
    let mut m = 0;
    while m < 256 {
        let (mut j, mut n) = (0, 0);
        while j < 8 {
            if m >> j & 1 == 1 {
                t[m][n] = j as u8;
                n += 1;
            }
            j += 1;
        }
        m += 1;
    }
    t
};

/// [`gather_candidates`] with AVX2: each chunk's eight circle tests in one 8-wide vector (the
/// same IEEE operations per lane: subtract, two multiplies, add, `<=` false for NaN), and its
/// hits, entries and map rows moved to the front by one lane permutation each
/// ([`LEFT_PACK`]) and stored as whole chunks; the write position advances by the number of
/// hits. Same candidates, rows and answer as [`gather_candidates`].
///
/// # Safety
/// The CPU must support AVX2 and POPCNT.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
#[target_feature(enable = "avx2,popcnt")]
unsafe fn gather_candidates_avx2(
    grid: &Grid,
    lanes: &PointLanes,
    x: f32,
    y: f32,
    out: &mut Candidates,
) -> bool {
    use std::arch::x86_64::{
        _mm256_add_epi32, _mm256_add_ps, _mm256_and_si256, _mm256_castps_si256, _mm256_cmp_ps,
        _mm256_cvtepu8_epi32, _mm256_loadu_ps, _mm256_loadu_si256, _mm256_movemask_ps,
        _mm256_mul_ps, _mm256_or_si256, _mm256_permutevar8x32_epi32, _mm256_set1_epi32,
        _mm256_set1_ps, _mm256_setr_epi32, _mm256_storeu_si256, _mm256_sub_ps, _mm_loadl_epi64,
        _CMP_LE_OQ,
    };
    let mut inside = 0u32;
    let fx = _mm256_set1_ps(x);
    let fy = _mm256_set1_ps(y);
    let iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let own_bit = _mm256_set1_epi32(OWN_FLAG as i32);
    grid.for_each_candidate_range(x, y, |a, b| {
        let chunks = (b - a).div_ceil(LANES);
        out.reserve_chunks(chunks * LANES);
        let need = out.len + chunks * LANES;
        let (Some(dst), Some(rows)) = (
            out.packed.get_mut(out.len..need),
            out.rows.get_mut(out.len..need),
        ) else {
            return;
        };
        let mut n = 0usize;
        for c in 0..chunks {
            let i = a + c * LANES;
            let (Some(xs), Some(ys), Some(rw), Some(ro), Some(ms)) = (
                lanes.x.get(i..i + LANES),
                lanes.y.get(i..i + LANES),
                lanes.r2w.get(i..i + LANES),
                lanes.r2.get(i..i + LANES),
                lanes.m.get(i..i + LANES),
            ) else {
                break;
            };
            // `n <= c * LANES`, so `n + LANES <= chunks * LANES = dst.len() = rows.len()`.
            let (Some(d), Some(r)) = (dst.get_mut(n..n + LANES), rows.get_mut(n..n + LANES)) else {
                break;
            };
            let valid = valid_lanes(b - i);
            // SAFETY: every pointer read or written is the start of a slice of LANES (8)
            // elements of 4 bytes checked just above (`get`/`get_mut`), so each unaligned
            // 32-byte load or store stays inside it; `LEFT_PACK[hits]` is 8 bytes, the size of
            // `_mm_loadl_epi64`'s read. AVX2 is enabled on this function, whose callers
            // guarantee the CPU has it.
            unsafe {
                let dx = _mm256_sub_ps(fx, _mm256_loadu_ps(xs.as_ptr()));
                let dy = _mm256_sub_ps(fy, _mm256_loadu_ps(ys.as_ptr()));
                let d2 = _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy));
                let wide_v = _mm256_cmp_ps::<_CMP_LE_OQ>(d2, _mm256_loadu_ps(rw.as_ptr()));
                let own_v = _mm256_cmp_ps::<_CMP_LE_OQ>(d2, _mm256_loadu_ps(ro.as_ptr()));
                let hits = _mm256_movemask_ps(wide_v) as u32 & valid;
                inside |= _mm256_movemask_ps(own_v) as u32 & hits;
                let entries = _mm256_or_si256(
                    _mm256_add_epi32(_mm256_set1_epi32(i as i32), iota),
                    _mm256_and_si256(_mm256_castps_si256(own_v), own_bit),
                );
                let sel = LEFT_PACK.get(hits as usize).unwrap_or(&[0; 8]);
                let perm = _mm256_cvtepu8_epi32(_mm_loadl_epi64(sel.as_ptr().cast()));
                _mm256_storeu_si256(
                    d.as_mut_ptr().cast(),
                    _mm256_permutevar8x32_epi32(entries, perm),
                );
                let m = _mm256_loadu_si256(ms.as_ptr().cast());
                _mm256_storeu_si256(r.as_mut_ptr().cast(), _mm256_permutevar8x32_epi32(m, perm));
                n += hits.count_ones() as usize;
            }
        }
        out.len += n;
    });
    inside != 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{kp, XorShift};

    fn pp(map_index: u32, x: f32, y: f32, r: f32) -> ProjectedPoint {
        ProjectedPoint {
            map_index,
            pixel_px: [x, y],
            depth_m: 5.0,
            radius_px: r,
        }
    }

    /// A descriptor at squared distance `d2` from the all-zero descriptor, spread over bytes.
    fn desc_at(d2: u32) -> Descriptor {
        // Put `v` into as many bytes as needed; exact only for values built from squares.
        let mut d = [0u8; 128];
        let mut rest = d2;
        for b in d.iter_mut() {
            let v = (f64::from(rest).sqrt().floor() as u32).min(255);
            *b = v as u8;
            rest -= v * v;
            if rest == 0 {
                break;
            }
        }
        assert_eq!(rest, 0, "cannot represent {d2}");
        d
    }

    fn features(points: &[(f32, f32)], descs: &[Descriptor]) -> FrameFeatures {
        FrameFeatures {
            keypoints: points.iter().map(|&(x, y)| kp(x, y)).collect(),
            descriptors: descs.to_vec(),
        }
    }

    fn cfg() -> MatchConfig {
        MatchConfig {
            max_distance_sq: 1_000_000,
            max_distance_sq_single: 1_000_000,
            ratio_radius_px: 0.0,
            ..MatchConfig::default()
        }
    }

    #[test]
    fn ratio_test_is_on_distances_not_squares_and_strict() {
        // d1 = 81, d2 = 100: d1/d2 = 0.81 >= 0.8 -> ambiguous; d1 = 79 passes.
        let q = [0u8; 128];
        let map = vec![desc_at(81 * 81), desc_at(100 * 100), desc_at(79 * 79)];
        let proj = [pp(0, 10.0, 10.0, 5.0), pp(1, 11.0, 10.0, 5.0)];
        let f = features(&[(10.0, 10.0)], &[q]);
        let r = directed_match(&proj, &map, &f, &cfg()).expect("valid");
        assert!(r.matches.is_empty());
        assert_eq!(r.unmatched_reasons, vec![UnmatchedReason::Ambiguous]);

        let proj = [pp(2, 10.0, 10.0, 5.0), pp(1, 11.0, 10.0, 5.0)];
        let r = directed_match(&proj, &map, &f, &cfg()).expect("valid");
        assert_eq!(r.matches.len(), 1);
        assert_eq!(r.matches[0].map_index, 2);
        assert_eq!(r.matches[0].distance_sq, 79 * 79);
        assert_eq!(r.unseen_points, vec![1]);
        // Squared distances against the unsquared ratio (7225 < 0.8 * 10000) would accept
        // d1 = 85; the correct test rejects it (0.85 > 0.8). The thesis' backwards test
        // (d2 < ratio * d1) would accept nothing ever.
        let map2 = vec![desc_at(85 * 85), desc_at(100 * 100)];
        let proj = [pp(0, 10.0, 10.0, 5.0), pp(1, 11.0, 10.0, 5.0)];
        let r = directed_match(&proj, &map2, &f, &cfg()).expect("valid");
        assert!(r.matches.is_empty(), "0.85 > 0.8 must fail");
        // Strict inequality, checked at a ratio exact in binary: d1/d2 = 0.5 is not < 0.5.
        let map3 = vec![desc_at(50 * 50), desc_at(100 * 100), desc_at(49 * 49)];
        let c = MatchConfig {
            ratio: 0.5,
            ..cfg()
        };
        let r = directed_match(&proj, &map3, &f, &c).expect("valid");
        assert_eq!(r.unmatched_reasons, vec![UnmatchedReason::Ambiguous]);
        let proj = [pp(2, 10.0, 10.0, 5.0), pp(1, 11.0, 10.0, 5.0)];
        let r = directed_match(&proj, &map3, &f, &c).expect("valid");
        assert_eq!(r.matches.len(), 1, "0.49 < 0.5");
    }

    #[test]
    fn ratio_test_looks_at_the_whole_neighbourhood() {
        // Feature at (50, 50). Point 0 (radius 3, contains it) is at distance 90; point 1 sits
        // 8 px away with radius 3 (does not contain the feature) and distance 100. Without the
        // ratio radius point 0 is a single candidate and matches; with a 12 px ratio radius the
        // test sees 90/100 = 0.9 and rejects it as ambiguous.
        let q = [0u8; 128];
        let map = vec![desc_at(90 * 90), desc_at(100 * 100), desc_at(50 * 50)];
        let f = features(&[(50.0, 50.0)], &[q]);
        let proj = [pp(0, 51.0, 50.0, 3.0), pp(1, 58.0, 50.0, 3.0)];
        let r = directed_match(&proj, &map, &f, &cfg()).expect("valid");
        assert_eq!(r.matches.len(), 1);
        let wide = MatchConfig {
            ratio_radius_px: 12.0,
            ..cfg()
        };
        let r = directed_match(&proj, &map, &f, &wide).expect("valid");
        assert_eq!(r.unmatched_reasons, vec![UnmatchedReason::Ambiguous]);
        // The closest descriptor outside the circle (point 2, distance 50) is never the match
        // itself: 90/50 fails, and point 2 stays unseen.
        let proj = [pp(0, 51.0, 50.0, 3.0), pp(2, 58.0, 50.0, 3.0)];
        let r = directed_match(&proj, &map, &f, &wide).expect("valid");
        assert!(r.matches.is_empty());
        assert_eq!(r.unseen_points, vec![0, 1]);
        // A distinctive match passes: 50 inside vs 100 outside.
        let proj = [pp(2, 51.0, 50.0, 3.0), pp(1, 58.0, 50.0, 3.0)];
        let r = directed_match(&proj, &map, &f, &wide).expect("valid");
        assert_eq!(r.matches.len(), 1);
        assert_eq!(r.matches[0].map_index, 2);
        // Only points outside every circle: no candidate at all.
        let f2 = features(&[(54.5, 50.0)], &[q]);
        let r = directed_match(&proj, &map, &f2, &wide).expect("valid");
        assert_eq!(r.unmatched_reasons, vec![UnmatchedReason::NoCandidate]);
    }

    #[test]
    fn single_candidate_uses_absolute_limit_only() {
        let q = [0u8; 128];
        let map = vec![desc_at(200 * 200)];
        let proj = [pp(0, 50.0, 50.0, 3.0)];
        let f = features(&[(51.0, 51.0)], &[q]);
        let mut c = cfg();
        c.max_distance_sq = 200 * 200;
        c.max_distance_sq_single = 200 * 200;
        let r = directed_match(&proj, &map, &f, &c).expect("valid");
        assert_eq!(r.matches.len(), 1);
        assert_eq!(r.stats.single_candidate_matches, 1);
        // The stricter single-candidate limit applies...
        c.max_distance_sq_single = 200 * 200 - 1;
        let r = directed_match(&proj, &map, &f, &c).expect("valid");
        assert_eq!(r.unmatched_reasons, vec![UnmatchedReason::DistanceTooLarge]);
        // ...and so does the general one when it is the smaller.
        c.max_distance_sq_single = 200 * 200;
        c.max_distance_sq = 200 * 200 - 1;
        let r = directed_match(&proj, &map, &f, &c).expect("valid");
        assert_eq!(r.unmatched_reasons, vec![UnmatchedReason::DistanceTooLarge]);
        assert_eq!(r.unseen_points, vec![0]);
    }

    #[test]
    fn circle_containment_is_exact_not_cell_based() {
        let q = [0u8; 128];
        let map = vec![desc_at(4)];
        let proj = [pp(0, 100.0, 100.0, 5.0)];
        // (104, 103) is at distance exactly 5: inside; (104, 103.5) is outside but same cell.
        let f = features(&[(104.0, 103.0), (104.0, 103.5)], &[q, q]);
        let r = directed_match(&proj, &map, &f, &cfg()).expect("valid");
        assert_eq!(r.matches.len(), 1);
        assert_eq!(r.matches[0].feature_index, 0);
        assert_eq!(r.unmatched_reasons, vec![UnmatchedReason::NoCandidate]);
    }

    #[test]
    fn conflicts_go_to_the_closest_feature_then_lowest_index() {
        let map = vec![desc_at(0)];
        let proj = [pp(0, 20.0, 20.0, 10.0)];
        let f = features(
            &[(20.0, 20.0), (21.0, 20.0), (22.0, 20.0)],
            &[desc_at(9), desc_at(4), desc_at(4)],
        );
        let r = directed_match(&proj, &map, &f, &cfg()).expect("valid");
        assert_eq!(r.matches.len(), 1);
        assert_eq!(
            r.matches[0].feature_index, 1,
            "distance 4 beats 9; tie -> lower index"
        );
        assert_eq!(r.unmatched_features, vec![0, 2]);
        assert_eq!(
            r.unmatched_reasons,
            vec![UnmatchedReason::LostConflict, UnmatchedReason::LostConflict]
        );
        assert!(r.unseen_points.is_empty());
    }

    #[test]
    fn radius_larger_than_cell_and_points_at_borders() {
        // Radius 50 with 16 px cells: the circle spans many cells, features anywhere inside find it.
        let map = vec![desc_at(1), desc_at(1), desc_at(1)];
        let proj = [
            pp(0, 0.0, 0.0, 50.0),
            pp(1, 1279.9, 719.9, 3.0),
            pp(2, 640.0, 0.5, 0.0),
        ];
        let q = [0u8; 128];
        let f = features(
            &[
                (35.0, 35.0),    // dist 49.5 from (0,0): inside
                (36.0, 36.0),    // 50.9: outside
                (1280.0, 720.0), // corner beyond the last pixel, 0.14 px from point 1
                (640.0, 0.5),    // radius 0 at exact position
                (-1.0e9, 5.0),   // far outside the grid
                (f32::NAN, 3.0),
            ],
            &[q; 6],
        );
        let mut c = cfg();
        c.cell_size_px = 16.0;
        let r = directed_match(&proj, &map, &f, &c).expect("valid");
        let matched: Vec<(u32, u32)> = r
            .matches
            .iter()
            .map(|m| (m.feature_index, m.map_index))
            .collect();
        assert_eq!(matched, vec![(0, 0), (2, 1), (3, 2)]);
        assert_eq!(r.unmatched_features, vec![1, 4, 5]);
        assert!(r
            .unmatched_reasons
            .iter()
            .all(|&x| x == UnmatchedReason::NoCandidate));
        assert_eq!(r.stats.points_bucketed, 3);
    }

    #[test]
    fn results_do_not_depend_on_cell_size() {
        // Pseudo-random scene; compare cell sizes 1, 7, 16, 100.
        let mut rng = XorShift(12345);
        let mut next = || rng.next_u64();
        let n_map = 400;
        let map: Vec<Descriptor> = (0..n_map)
            .map(|_| std::array::from_fn(|_| (next() % 64) as u8))
            .collect();
        let proj: Vec<ProjectedPoint> = (0..n_map as u32)
            .map(|i| {
                pp(
                    i,
                    (next() % 20000) as f32 / 100.0,
                    (next() % 15000) as f32 / 100.0,
                    (next() % 3000) as f32 / 100.0,
                )
            })
            .collect();
        // Half the features are noisy copies of a map point near it, half are random.
        let mut f = FrameFeatures::default();
        for i in 0..300 {
            if i % 2 == 0 {
                let p = proj[(next() % n_map as u64) as usize];
                let src = map[p.map_index as usize];
                f.keypoints
                    .push(kp(p.pixel_px[0] + 1.0, p.pixel_px[1] - 1.0));
                f.descriptors
                    .push(std::array::from_fn(|k| src[k] ^ (next() % 4) as u8));
            } else {
                f.keypoints.push(kp(
                    (next() % 20000) as f32 / 100.0,
                    (next() % 15000) as f32 / 100.0,
                ));
                f.descriptors
                    .push(std::array::from_fn(|_| (next() % 64) as u8));
            }
        }
        let base = directed_match(
            &proj,
            &map,
            &f,
            &MatchConfig {
                cell_size_px: 16.0,
                ..cfg()
            },
        )
        .expect("valid");
        assert!(base.matches.len() > 5, "the scene must produce matches");
        for cell in [1.0, 7.0, 100.0] {
            let r = directed_match(
                &proj,
                &map,
                &f,
                &MatchConfig {
                    cell_size_px: cell,
                    ..cfg()
                },
            )
            .expect("valid");
            assert_eq!(r.matches, base.matches, "cell {cell}");
            assert_eq!(r.unmatched_reasons, base.unmatched_reasons, "cell {cell}");
            assert_eq!(r.stats.distances_computed, base.stats.distances_computed);
        }
        // Brute force: every feature against every point whose circle contains it.
        let mut brute = 0u64;
        for k in &f.keypoints {
            for p in &proj {
                let d2 = (k.x_px - p.pixel_px[0]).powi(2) + (k.y_px - p.pixel_px[1]).powi(2);
                if d2 <= p.radius_px * p.radius_px {
                    brute += 1;
                }
            }
        }
        assert_eq!(base.stats.distances_computed, brute);
    }

    #[test]
    fn optimised_pass_equals_the_reference_on_random_scenes() {
        // Random scenes with many ties (descriptors from a 4-letter alphabet), points with
        // zero, small, large, infinite and invalid radii, features off the grid and NaN, and
        // every combination of ratio radius and cell size. The whole MatchResult must agree.
        let mut rng = XorShift(0x5EED);
        let mut next = move || rng.next_u64();
        // One matcher per gather form this CPU runs.
        let mut matchers: Vec<Matcher> = GatherKernel::available()
            .into_iter()
            .map(|gather| Matcher {
                gather,
                ..Matcher::default()
            })
            .collect();
        let mut total_matches = 0;
        let mut total_ambiguous = 0;
        for trial in 0..60 {
            let n_map = 50 + (next() % 400) as usize;
            let alphabet = if trial % 3 == 0 { 2 } else { 4 };
            let map: Vec<Descriptor> = (0..n_map)
                .map(|_| std::array::from_fn(|_| (next() % alphabet) as u8 * 20))
                .collect();
            let (w, h) = (50.0 + (next() % 300) as f32, 40.0 + (next() % 200) as f32);
            let mut proj: Vec<ProjectedPoint> = Vec::new();
            for i in 0..n_map as u32 {
                if next() % 5 == 0 {
                    continue; // not projected
                }
                let r = match next() % 10 {
                    0 => 0.0,
                    1 => f32::INFINITY,
                    2 => -1.0,
                    3 => 40.0 + (next() % 4000) as f32 / 100.0,
                    _ => (next() % 1500) as f32 / 100.0,
                };
                let x = if next() % 50 == 0 {
                    f32::NAN
                } else {
                    (next() % 10_000) as f32 / 10_000.0 * w
                };
                proj.push(pp(i, x, (next() % 10_000) as f32 / 10_000.0 * h, r));
            }
            // Shuffle so the projected order is not the map order.
            for i in (1..proj.len()).rev() {
                proj.swap(i, (next() % (i as u64 + 1)) as usize);
            }
            // Every fourth scene on integer pixels and radii: distances land exactly on the
            // circles (the inclusive tests must agree too).
            let snap = trial % 4 == 1;
            if snap {
                for p in &mut proj {
                    p.pixel_px = [p.pixel_px[0].round(), p.pixel_px[1].round()];
                    p.radius_px = p.radius_px.round();
                }
            }
            let mut f = FrameFeatures::default();
            for i in 0..(20 + next() % 300) {
                let (x, y, d) = if i % 2 == 0 && !proj.is_empty() {
                    let p = proj[(next() % proj.len() as u64) as usize];
                    let src = map[p.map_index as usize];
                    let jitter = |v: u64| (v % 600) as f32 / 100.0 - 3.0;
                    (
                        p.pixel_px[0] + jitter(next()),
                        p.pixel_px[1] + jitter(next()),
                        std::array::from_fn(|k| {
                            if next() % 8 == 0 {
                                src[k].wrapping_add(20)
                            } else {
                                src[k]
                            }
                        }),
                    )
                } else {
                    let x = match next() % 40 {
                        0 => f32::NAN,
                        1 => -1.0e9,
                        2 => w + 30.0,
                        _ => (next() % 10_000) as f32 / 10_000.0 * w,
                    };
                    (
                        x,
                        (next() % 10_000) as f32 / 10_000.0 * h,
                        std::array::from_fn(|_| (next() % alphabet) as u8 * 20),
                    )
                };
                let (x, y) = if snap { (x.round(), y.round()) } else { (x, y) };
                f.keypoints.push(kp(x, y));
                f.descriptors.push(d);
            }
            for ratio_radius_px in [0.0, 8.0, 25.0] {
                for cell_size_px in [1.0, 5.0, 16.0, 200.0] {
                    let c = MatchConfig {
                        ratio_radius_px,
                        cell_size_px,
                        max_distance_sq: if trial % 2 == 0 { 1_000_000 } else { 30_000 },
                        max_distance_sq_single: 20_000,
                        max_radius_px: 30.0,
                        ..MatchConfig::default()
                    };
                    let want = directed_match_reference(&proj, &map, &f, &c).expect("valid");
                    for matcher in &mut matchers {
                        let got = matcher.run(&proj, &map, &f, &c).expect("valid");
                        assert_eq!(
                            got, want,
                            "trial {trial}, ratio radius {ratio_radius_px}, cell {cell_size_px}, {:?}",
                            matcher.gather
                        );
                    }
                    assert_eq!(directed_match(&proj, &map, &f, &c).expect("valid"), want);
                    total_matches += want.matches.len();
                    total_ambiguous += want
                        .unmatched_reasons
                        .iter()
                        .filter(|&&r| r == UnmatchedReason::Ambiguous)
                        .count();
                }
            }
        }
        assert!(
            total_matches > 1000,
            "scenes must produce matches: {total_matches}"
        );
        assert!(
            total_ambiguous > 1000,
            "and ties / ambiguity: {total_ambiguous}"
        );
    }

    #[test]
    fn every_gather_form_gives_the_same_candidates() {
        // Points on a grid of mixed radii (some exactly on a feature's circle), features on
        // and between them and at special positions; each form's entries, rows and answer
        // are compared with the portable one's.
        let mut rng = XorShift(7);
        let mut next = || rng.next_u64();
        let mut proj = Vec::new();
        for i in 0..3000u32 {
            let (x, y) = ((next() % 4000) as f32 / 10.0, (next() % 3000) as f32 / 10.0);
            let r = match next() % 6 {
                0 => 0.0,
                1 => 4.0,
                2 => f32::NAN,
                _ => (next() % 2000) as f32 / 100.0,
            };
            proj.push(pp(i, x.round(), y.round(), r));
        }
        let map: Vec<Descriptor> = (0..3000).map(|i| [(i % 251) as u8; 128]).collect();
        let f = features(&[(10.0, 10.0)], &[[0u8; 128]]);
        let mut matcher = Matcher::new();
        matcher.run(&proj, &map, &f, &cfg()).expect("valid");
        let grid = matcher.grid.as_ref().expect("grid");
        let mut probes: Vec<(f32, f32)> = vec![
            (f32::NAN, 5.0),
            (5.0, f32::INFINITY),
            (-1e9, 3.0),
            (0.0, 0.0),
            (400.0, 300.0),
        ];
        for _ in 0..3000 {
            let (x, y) = (
                (next() % 4200) as f32 / 10.0 - 10.0,
                (next() % 3200) as f32 / 10.0 - 10.0,
            );
            probes.push(if next() % 3 == 0 {
                (x.round(), y.round())
            } else {
                (x, y)
            });
        }
        // Where the CPU has AVX2, that form is among those compared (not only the portable one
        // with itself).
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("popcnt")
        {
            assert!(GatherKernel::available().contains(&GatherKernel::Avx2));
        }
        let mut compared = 0;
        for kernel in GatherKernel::available() {
            for &(x, y) in &probes {
                let mut want = Candidates::default();
                let mut got = Candidates::default();
                want.clear();
                got.clear();
                let a = GatherKernel::Portable.run(grid, &matcher.lanes, x, y, &mut want);
                let b = kernel.run(grid, &matcher.lanes, x, y, &mut got);
                assert_eq!(a, b, "{kernel:?} at ({x}, {y})");
                assert_eq!(got.entries(), want.entries(), "{kernel:?} at ({x}, {y})");
                assert_eq!(got.map_rows(), want.map_rows(), "{kernel:?} at ({x}, {y})");
                compared += want.entries().len();
            }
        }
        assert!(compared > 10_000, "{compared}");
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn sse2_chunk_masks_equal_the_lane_loops() {
        let mut rng = XorShift(99);
        let mut next = || rng.next_u64();
        let specials = [f32::NAN, f32::INFINITY, -0.0, 0.0, 1e-30, 3.0];
        let mut hits = 0u32;
        for trial in 0..20_000 {
            let mut v = |scale: f32| -> [f32; LANES] {
                std::array::from_fn(|_| match next() % 16 {
                    0 => specials[(next() % specials.len() as u64) as usize],
                    _ => (next() % 2001) as f32 / 2000.0 * scale,
                })
            };
            let (xs, ys, rw, ro) = (v(20.0), v(20.0), v(60.0), v(30.0));
            let (x, y) = if trial % 7 == 0 {
                // On a point: d2 = 0, equal to a zero radius.
                (xs[0], ys[0])
            } else {
                (
                    (next() % 2001) as f32 / 100.0,
                    (next() % 2001) as f32 / 100.0,
                )
            };
            let want = chunk_masks_lanes([&xs, &ys, &rw, &ro], x, y);
            assert_eq!(
                chunk_masks_sse2([&xs, &ys, &rw, &ro], x, y),
                want,
                "trial {trial}"
            );
            hits += want.0.count_ones() + want.1.count_ones();
        }
        assert!(hits > 10_000, "the inputs must hit circles: {hits}");
    }

    #[test]
    fn cell_index_equals_the_floor_form() {
        let mut vals: Vec<f32> = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            -1.0,
            -1.5,
            1.0,
            7.999_999,
            8.0,
            9.5,
            1e9,
            3e9,
            -3e9,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            1e-45,
            -1e-45,
        ];
        let mut rng = XorShift(0x9E37_79B9);
        for _ in 0..100_000 {
            let s = rng.next_u64();
            // Random bits, with signalling NaNs made quiet: no caller passes a non-finite span,
            // and for signalling NaNs the optimiser's `a < 0 || b < 0` -> `minnm(a, b) < 0`
            // (aarch64) is not exact (minNum returns NaN for them), so the two forms are
            // compared on quiet NaNs, the only NaNs arithmetic produces.
            let v = f32::from_bits((s >> 16) as u32);
            vals.push(if v.is_nan() { f32::NAN } else { v });
            vals.push(((s >> 40) % 4096) as f32 / 16.0 - 8.0);
        }
        for &v in &vals {
            for n in [1usize, 2, 9, 1000, 1 << 20] {
                let want = (floor_f32(v).max(0.0) as usize).min(n - 1);
                assert_eq!(cell_index(v, n), want, "{v:e}, {n}");
            }
        }
        // `cell_span` against the floored form of both former range functions.
        let floored = |v: [f32; 4], cols: usize, rows: usize| {
            let [lo_x, hi_x, lo_y, hi_y] = v.map(floor_f32);
            let (c, r) = (cols as f32, rows as f32);
            if !(hi_x >= 0.0 && hi_y >= 0.0 && lo_x < c && lo_y < r) {
                return None;
            }
            Some((
                lo_x.max(0.0) as usize,
                hi_x.min(c - 1.0) as usize,
                lo_y.max(0.0) as usize,
                hi_y.min(r - 1.0) as usize,
            ))
        };
        let floored_grid = |v: [f32; 4], cols: usize, rows: usize| {
            let [lo_x, hi_x, lo_y, hi_y] = v.map(floor_f32);
            let (c, r) = (cols as f32, rows as f32);
            if hi_x < 0.0 || hi_y < 0.0 || lo_x >= c || lo_y >= r {
                return None;
            }
            Some((
                lo_x.max(0.0) as usize,
                (hi_x.min(c - 1.0)) as usize,
                lo_y.max(0.0) as usize,
                (hi_y.min(r - 1.0)) as usize,
            ))
        };
        for (k, w) in vals.windows(4).enumerate() {
            let v = [w[0], w[1], w[2], w[3]];
            let (cols, rows) = ([1usize, 3, 64, 1 << 20][k % 4], [1usize, 7, 100][k % 3]);
            assert_eq!(cell_span(v, cols, rows), floored(v, cols, rows), "{v:?}");
            assert_eq!(
                cell_span(v, cols, rows),
                floored_grid(v, cols, rows),
                "{v:?}"
            );
        }
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let map = vec![[0u8; 128]];
        let f = features(&[(1.0, 1.0)], &[[0u8; 128]]);
        assert!(matches!(
            directed_match(&[pp(3, 0.0, 0.0, 1.0)], &map, &f, &cfg()),
            Err(DetectError::MapIndexOutOfRange { map_index: 3, .. })
        ));
        assert!(matches!(
            directed_match(
                &[pp(0, 0.0, 0.0, 1.0), pp(0, 1.0, 0.0, 1.0)],
                &map,
                &f,
                &cfg()
            ),
            Err(DetectError::DuplicateMapIndex {
                first: 0,
                second: 1,
                ..
            })
        ));
        let bad = FrameFeatures {
            keypoints: vec![kp(0.0, 0.0)],
            descriptors: vec![],
        };
        assert!(matches!(
            directed_match(&[], &map, &bad, &cfg()),
            Err(DetectError::FeatureCountMismatch { .. })
        ));
        for ratio in [0.0, 1.5, f32::NAN] {
            assert!(directed_match(&[], &map, &f, &MatchConfig { ratio, ..cfg() }).is_err());
        }
        // Non-finite projected points are skipped, counted unseen.
        let r = directed_match(&[pp(0, f32::NAN, 0.0, 1.0)], &map, &f, &cfg()).expect("valid");
        assert!(r.matches.is_empty());
        assert_eq!(r.unseen_points, vec![0]);
        // Infinite radius is clamped, not a grid explosion.
        let r = directed_match(&[pp(0, 1.0, 1.0, f32::INFINITY)], &map, &f, &cfg()).expect("ok");
        assert_eq!(r.matches.len(), 1);
    }
}
