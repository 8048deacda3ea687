//! The free-space map: OctoMap-style clamped log-odds occupancy over a voxel grid, integrated
//! at build time from every observation ray (mapping camera centre -> map point), stored as a
//! sparse, Morton-sorted array of the voxels some ray touched, and queried zero-copy.
//!
//! Per observing image (one "scan"), each voxel is updated at most once: the voxel holding a
//! map point the image saw gets a hit ([`LOG_ODDS_HIT`]); every other voxel that a ray of the
//! image crosses, from the camera centre up to `surface_margin_m` before the point, gets a miss
//! ([`LOG_ODDS_MISS`]); a voxel both hit and crossed in one scan counts as hit. Log-odds are
//! clamped to [`LOG_ODDS_MIN`]..=[`LOG_ODDS_MAX`] after every update, so no voxel becomes too
//! certain to change. Voxels strictly behind a surface, and space no ray crossed, are never
//! touched: they are [`Occupancy::Unknown`]. See `docs/formats.md` for the reasoning.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use crate::error::MapError;
use crate::format::{
    morton_decode, morton_encode, FreeSpaceParams, FreeSpaceVoxel, FREE_SPACE_LOG_ODDS_QUANTUM,
    FREE_SPACE_MAX_DIM, MAX_ABS_COORD_M,
};
use crate::index::Grid;

/// Log-odds added to the voxel of a map point for each image that observed it
/// (probability 0.7, OctoMap's default).
pub const LOG_ODDS_HIT: f32 = 0.85;
/// Log-odds added to a voxel an observation ray crosses, once per image
/// (probability 0.4, OctoMap's default).
pub const LOG_ODDS_MISS: f32 = -0.4;
/// Lower clamp of the log-odds (probability 0.12, OctoMap's default).
pub const LOG_ODDS_MIN: f32 = -2.0;
/// Upper clamp of the log-odds (probability 0.97, OctoMap's default).
pub const LOG_ODDS_MAX: f32 = 3.5;
/// A voxel is [`Occupancy::Free`] at log-odds <= this (probability <= 0.31: at least two
/// images more saw through it than saw a point in it).
pub const FREE_MAX_LOG_ODDS: f32 = -0.8;
/// A voxel is [`Occupancy::Occupied`] at log-odds > this (probability > 0.5, OctoMap's
/// occupancy threshold).
pub const OCCUPIED_MIN_LOG_ODDS: f32 = 0.0;
/// Default voxel edge of the free-space grid, metres.
pub const DEFAULT_FREE_SPACE_VOXEL_M: f64 = 0.10;
/// Default surface margin, in voxels: rays stop clearing space this far before the point.
pub const DEFAULT_SURFACE_MARGIN_VOXELS: f64 = 2.0;

const FREE_MAX_MILLI: i16 = -800;
const OCCUPIED_MIN_MILLI: i16 = 0;

/// Empty voxels the grid keeps around the cameras and points on each side.
const GRID_PAD_VOXELS: f64 = 1.0;

/// What the free-space map says about a place.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Occupancy {
    /// Mapping cameras saw through it (log-odds <= [`FREE_MAX_LOG_ODDS`]).
    Free,
    /// A mapped surface (log-odds > [`OCCUPIED_MIN_LOG_ODDS`]).
    Occupied,
    /// Never crossed by a ray (behind surfaces, outside every view, outside the grid), or the
    /// evidence is too weak or contradictory either way.
    Unknown,
}

fn classify(log_odds_milli: i16) -> Occupancy {
    if log_odds_milli <= FREE_MAX_MILLI {
        Occupancy::Free
    } else if log_odds_milli > OCCUPIED_MIN_MILLI {
        Occupancy::Occupied
    } else {
        Occupancy::Unknown
    }
}

/// Settings of the free-space map built by the writer.
#[derive(Debug, Clone, PartialEq)]
pub struct FreeSpaceOptions {
    /// Voxel edge length, metres (default [`DEFAULT_FREE_SPACE_VOXEL_M`]).
    pub voxel_size_m: f64,
    /// Rays stop clearing space this far before their map point, metres; `None`:
    /// [`DEFAULT_SURFACE_MARGIN_VOXELS`] voxels.
    pub surface_margin_m: Option<f64>,
}

impl Default for FreeSpaceOptions {
    fn default() -> Self {
        Self {
            voxel_size_m: DEFAULT_FREE_SPACE_VOXEL_M,
            surface_margin_m: None,
        }
    }
}

/// Which mapping cameras observed each point, for the free-space map. Index-aligned with the
/// point arrays of a [`crate::MapInput`]: the cameras of point i are
/// `track_cameras[track_offsets[i] .. track_offsets[i + 1]]`, indices into
/// `camera_centers_enu_m`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Observations {
    /// Centre of each mapping image's camera, ENU metres (same frame as the points).
    pub camera_centers_enu_m: Vec<[f64; 3]>,
    /// Start of each point's cameras in `track_cameras`, plus a final end (length N + 1).
    pub track_offsets: Vec<usize>,
    /// Camera indices of all tracks, concatenated.
    pub track_cameras: Vec<u32>,
}

impl Observations {
    /// Builds the table from per-point lists of camera indices.
    pub fn from_tracks<T, I>(camera_centers_enu_m: Vec<[f64; 3]>, tracks: T) -> Self
    where
        T: IntoIterator<Item = I>,
        I: IntoIterator<Item = u32>,
    {
        let mut track_offsets = vec![0];
        let mut track_cameras = Vec::new();
        for t in tracks {
            track_cameras.extend(t);
            track_offsets.push(track_cameras.len());
        }
        Self {
            camera_centers_enu_m,
            track_offsets,
            track_cameras,
        }
    }

    /// Number of points described.
    pub fn point_count(&self) -> usize {
        self.track_offsets.len().saturating_sub(1)
    }

    /// Number of observations (rays).
    pub fn ray_count(&self) -> usize {
        self.track_cameras.len()
    }

    /// The camera indices of point `i` (empty if out of range).
    pub fn track(&self, i: usize) -> &[u32] {
        match (self.track_offsets.get(i), self.track_offsets.get(i + 1)) {
            (Some(&a), Some(&b)) => self.track_cameras.get(a..b).unwrap_or(&[]),
            _ => &[],
        }
    }

    fn check(&self, point_count: usize) -> Result<(), MapError> {
        let bad = |message: String| MapError::InvalidInput { message };
        if self.point_count() != point_count {
            return Err(bad(format!(
                "observations describe {} points (track_offsets has {} entries), the map has {point_count}",
                self.point_count(),
                self.track_offsets.len()
            )));
        }
        if self.track_offsets.first() != Some(&0)
            || self.track_offsets.last() != Some(&self.track_cameras.len())
            || self.track_offsets.windows(2).any(|w| w[0] > w[1])
        {
            return Err(bad(
                "observation track_offsets must rise from 0 to the number of track entries"
                    .to_string(),
            ));
        }
        if self.camera_centers_enu_m.len() > u32::MAX as usize {
            return Err(bad("more than 2^32 cameras".to_string()));
        }
        for (i, c) in self.camera_centers_enu_m.iter().enumerate() {
            if !c
                .iter()
                .all(|v| v.is_finite() && v.abs() <= f64::from(MAX_ABS_COORD_M))
            {
                return Err(bad(format!(
                    "camera centre {i} at {c:?} is not finite or beyond {MAX_ABS_COORD_M} m"
                )));
            }
        }
        let n_cams = self.camera_centers_enu_m.len();
        if let Some(c) = self.track_cameras.iter().find(|&&c| c as usize >= n_cams) {
            return Err(bad(format!(
                "a track names camera {c}, but there are {n_cams} camera centres"
            )));
        }
        Ok(())
    }
}

/// What the writer built: the parameters and the sorted entries.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct BuiltFreeSpace {
    pub(crate) params: FreeSpaceParams,
    pub(crate) voxels: Vec<FreeSpaceVoxel>,
}

/// Statistics of a free-space map.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FreeSpaceStats {
    /// Voxel edge length, metres.
    pub voxel_size_m: f64,
    /// Where rays stopped clearing space before their point, metres.
    pub surface_margin_m: f64,
    /// Voxels along East, North, Up.
    pub dims: [u32; 3],
    /// Stored (observed) voxels.
    pub voxel_count: u64,
    /// Of which [`Occupancy::Free`].
    pub free_count: u64,
    /// Of which [`Occupancy::Occupied`].
    pub occupied_count: u64,
    /// Observation rays integrated.
    pub ray_count: u64,
    /// Bytes of the two free-space sections.
    pub bytes: u64,
}

impl FreeSpaceStats {
    pub(crate) fn of(p: &FreeSpaceParams) -> Self {
        Self {
            voxel_size_m: p.voxel_size_m,
            surface_margin_m: p.surface_margin_m,
            dims: p.dims,
            voxel_count: p.voxel_count,
            free_count: p.free_count,
            occupied_count: p.occupied_count,
            ray_count: p.ray_count,
            bytes: std::mem::size_of::<FreeSpaceParams>() as u64
                + p.voxel_count * std::mem::size_of::<FreeSpaceVoxel>() as u64,
        }
    }
}

/// A cheap hasher for Morton codes (keys come from the writer's own input, not an adversary).
#[derive(Default)]
struct MortonHasher(u64);

impl Hasher for MortonHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(8) ^ u64::from(b)).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        }
    }
    fn write_u64(&mut self, v: u64) {
        // MurmurHash3's 64-bit finaliser: every input bit reaches every output bit (hashbrown
        // takes the bucket from the low bits and a tag from the top ones; a plain
        // multiplicative hash leaves Morton codes clustered and probe chains long).
        let mut x = v ^ (v >> 33);
        x = x.wrapping_mul(0xff51_afd7_ed55_8ccd);
        x ^= x >> 33;
        x = x.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
        self.0 = x ^ (x >> 33);
    }
}

/// A voxel being integrated: its log-odds and the last scan that updated it (0: never).
#[derive(Clone, Copy)]
struct Cell {
    log_odds: f32,
    scan: u32,
}

/// Voxels per side of a brick (a power of two).
const BRICK: u32 = 4;
const BRICK_CELLS: usize = (BRICK * BRICK * BRICK) as usize;
const EMPTY_BRICK: [Cell; BRICK_CELLS] = [Cell {
    log_odds: 0.0,
    scan: 0,
}; BRICK_CELLS];

/// The voxels being integrated, in 4 x 4 x 4 bricks allocated as rays first reach them. A ray
/// stays in a brick for several DDA steps, so remembering the last brick saves most hash
/// lookups, and the brick table stays small enough for the cache.
#[derive(Default)]
struct Bricks {
    index: HashMap<u64, u32, BuildHasherDefault<MortonHasher>>,
    bricks: Vec<[u32; 3]>,
    cells: Vec<[Cell; BRICK_CELLS]>,
    last: Option<(u64, usize)>,
}

impl Bricks {
    fn cell_mut(&mut self, k: [u32; 3]) -> &mut Cell {
        let b = k.map(|v| v / BRICK);
        let code = morton_encode(b[0], b[1], b[2]);
        let slot = match self.last {
            Some((c, slot)) if c == code => slot,
            _ => {
                let next = self.cells.len();
                let slot = *self.index.entry(code).or_insert(next as u32) as usize;
                if slot == next {
                    self.cells.push(EMPTY_BRICK);
                    self.bricks.push(b);
                }
                self.last = Some((code, slot));
                slot
            }
        };
        let local =
            ((k[2] % BRICK) * BRICK * BRICK + (k[1] % BRICK) * BRICK + k[0] % BRICK) as usize;
        // `slot` indexes a brick pushed above; `local` < BRICK_CELLS.
        &mut self.cells[slot][local]
    }

    /// Every voxel some update touched, with its coordinates.
    fn touched(&self) -> impl Iterator<Item = ([u32; 3], Cell)> + '_ {
        self.bricks
            .iter()
            .zip(&self.cells)
            .flat_map(|(b, cells)| {
                cells.iter().enumerate().map(move |(i, c)| {
                    let i = i as u32;
                    let k = [
                        b[0] * BRICK + i % BRICK,
                        b[1] * BRICK + (i / BRICK) % BRICK,
                        b[2] * BRICK + i / (BRICK * BRICK),
                    ];
                    (k, *c)
                })
            })
            .filter(|(_, c)| c.scan != 0)
    }
}

/// The grid in voxel units: `(p - origin) / size`, in f64.
fn to_grid(grid: &Grid, p: [f64; 3]) -> [f64; 3] {
    [
        (p[0] - grid.origin_enu_m[0]) / grid.voxel_size_m,
        (p[1] - grid.origin_enu_m[1]) / grid.voxel_size_m,
        (p[2] - grid.origin_enu_m[2]) / grid.voxel_size_m,
    ]
}

/// Visits, in order from `a` to `b`, every voxel of a grid of `dims` voxels that the segment
/// `a -> b` crosses over a positive length, with the interval `[t0, t1]` of the segment
/// parameter (0 at `a`, 1 at `b`) inside it. Coordinates are in voxel units: voxel `k` spans
/// `[k, k + 1)` on each axis. Parts of the segment outside the grid are skipped. This is
/// Amanatides and Woo's 3D DDA; each plane crossing is computed directly from `a` (no
/// accumulated error), and each step moves one axis monotonically, so the walk ends after at
/// most `dims[0] + dims[1] + dims[2]` voxels whatever the input. `visit` returns `false` to
/// stop early. A zero-length or non-finite segment visits nothing.
pub fn traverse_voxels(
    a: [f64; 3],
    b: [f64; 3],
    dims: [u32; 3],
    visit: &mut dyn FnMut([u32; 3], f64, f64) -> bool,
) {
    let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    if d == [0.0; 3] || !a.iter().chain(&b).chain(&d).all(|v| v.is_finite()) {
        // No length, or no meaning: nothing is crossed.
        return;
    }
    // Clip the parameter range to the grid box.
    let (mut t_lo, mut t_hi) = (0.0f64, 1.0f64);
    for i in 0..3 {
        let hi = f64::from(dims[i]);
        if d[i] == 0.0 {
            if !(a[i] >= 0.0 && a[i] < hi) {
                return;
            }
        } else {
            let t0 = (0.0 - a[i]) / d[i];
            let t1 = (hi - a[i]) / d[i];
            let (t0, t1) = if t0 <= t1 { (t0, t1) } else { (t1, t0) };
            t_lo = t_lo.max(t0);
            t_hi = t_hi.min(t1);
        }
    }
    if t_lo >= t_hi {
        return;
    }
    let mut v = [0i64; 3];
    let mut step = [0i64; 3];
    let mut t_max = [f64::INFINITY; 3];
    for i in 0..3 {
        let p = a[i] + d[i] * t_lo;
        let max_k = i64::from(dims[i]) - 1;
        v[i] = (p.floor() as i64).clamp(0, max_k);
        if d[i] > 0.0 {
            step[i] = 1;
        } else if d[i] < 0.0 {
            step[i] = -1;
        }
    }
    let plane_t = |axis: usize, k: i64, s: i64| -> f64 {
        if s == 0 {
            return f64::INFINITY;
        }
        let plane = if s > 0 { k + 1 } else { k };
        (plane as f64 - a[axis]) / d[axis]
    };
    for i in 0..3 {
        t_max[i] = plane_t(i, v[i], step[i]);
    }
    let mut t = t_lo;
    loop {
        let axis = if t_max[0] <= t_max[1] && t_max[0] <= t_max[2] {
            0
        } else if t_max[1] <= t_max[2] {
            1
        } else {
            2
        };
        let t_next = t_max[axis];
        let t_exit = t_next.min(t_hi);
        if t_exit > t {
            // v is within the grid: checked on every step below, clamped at the start.
            let key = [v[0] as u32, v[1] as u32, v[2] as u32];
            if !visit(key, t, t_exit) {
                return;
            }
        }
        if t_next >= t_hi {
            return;
        }
        v[axis] += step[axis];
        if v[axis] < 0 || v[axis] >= i64::from(dims[axis]) {
            return;
        }
        t = t.max(t_next);
        t_max[axis] = plane_t(axis, v[axis], step[axis]);
    }
}

/// The free-space grid for a set of cameras and points: their bounding box, padded by one
/// voxel on each side.
fn free_space_grid(
    positions: &[[f32; 3]],
    centers: &[[f64; 3]],
    used_camera: &[bool],
    voxel_size_m: f64,
) -> Result<Grid, MapError> {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut add = |p: [f64; 3]| {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    };
    for p in positions {
        add(p.map(f64::from));
    }
    for (c, _) in centers.iter().zip(used_camera).filter(|(_, &u)| u) {
        add(*c);
    }
    if !lo.iter().all(|v| v.is_finite()) {
        lo = [0.0; 3];
        hi = [0.0; 3];
    }
    let pad = GRID_PAD_VOXELS * voxel_size_m;
    let origin = lo.map(|v| v - pad);
    let mut dims = [1u32; 3];
    for a in 0..3 {
        let n = ((hi[a] + pad - origin[a]) / voxel_size_m).floor() + 1.0;
        if !(n.is_finite() && n <= f64::from(FREE_SPACE_MAX_DIM)) {
            return Err(MapError::InvalidInput {
                message: format!(
                    "the free-space grid of {voxel_size_m} m voxels would need {n} voxels along axis {a} \
                     (cameras and points span {:.1} m; the limit is {FREE_SPACE_MAX_DIM}): choose larger voxels",
                    hi[a] - lo[a]
                ),
            });
        }
        dims[a] = n as u32;
    }
    Ok(Grid {
        origin_enu_m: origin,
        voxel_size_m,
        dims,
    })
}

fn quantize(log_odds: f32) -> i16 {
    let q = (log_odds / FREE_SPACE_LOG_ODDS_QUANTUM).round();
    q.clamp(f32::from(i16::MIN), f32::from(i16::MAX)) as i16
}

/// Integrates every observation ray into a free-space map.
pub(crate) fn build_free_space(
    positions: &[[f32; 3]],
    obs: &Observations,
    opts: &FreeSpaceOptions,
) -> Result<BuiltFreeSpace, MapError> {
    obs.check(positions.len())?;
    let size = opts.voxel_size_m;
    if !(size.is_finite() && size > 0.0) {
        return Err(MapError::InvalidInput {
            message: format!("free-space voxel size {size} m is not positive"),
        });
    }
    let margin = opts
        .surface_margin_m
        .unwrap_or(DEFAULT_SURFACE_MARGIN_VOXELS * size);
    if !(margin.is_finite() && margin >= 0.0) {
        return Err(MapError::InvalidInput {
            message: format!("free-space surface margin {margin} m is not >= 0"),
        });
    }
    let n_cams = obs.camera_centers_enu_m.len();
    let mut used = vec![false; n_cams];
    for &c in &obs.track_cameras {
        if let Some(u) = used.get_mut(c as usize) {
            *u = true;
        }
    }
    let grid = free_space_grid(positions, &obs.camera_centers_enu_m, &used, size)?;
    // Points seen by each camera (one scan per camera).
    let mut per_cam_start = vec![0usize; n_cams + 1];
    for &c in &obs.track_cameras {
        per_cam_start[c as usize + 1] += 1;
    }
    for i in 0..n_cams {
        per_cam_start[i + 1] += per_cam_start[i];
    }
    let mut fill = per_cam_start.clone();
    let mut per_cam_points = vec![0u32; obs.track_cameras.len()];
    for i in 0..positions.len() {
        for &c in obs.track(i) {
            let slot = &mut fill[c as usize];
            per_cam_points[*slot] = i as u32;
            *slot += 1;
        }
    }
    // The point's voxel (None cannot happen: the grid holds every point).
    let point_voxels: Vec<Option<[u32; 3]>> = positions.iter().map(|p| grid.voxel_of(p)).collect();

    let mut cells = Bricks::default();
    let update = |cells: &mut Bricks, key: [u32; 3], scan: u32, delta: f32| {
        let cell = cells.cell_mut(key);
        if cell.scan != scan {
            cell.scan = scan;
            cell.log_odds = (cell.log_odds + delta).clamp(LOG_ODDS_MIN, LOG_ODDS_MAX);
        }
    };
    for cam in 0..n_cams {
        let scan = cam as u32 + 1;
        let pts = per_cam_points
            .get(per_cam_start[cam]..per_cam_start[cam + 1])
            .unwrap_or(&[]);
        if pts.is_empty() {
            continue;
        }
        // Hits first, so a voxel both hit and crossed by this scan counts as hit.
        for &i in pts {
            if let Some(Some(k)) = point_voxels.get(i as usize) {
                update(&mut cells, *k, scan, LOG_ODDS_HIT);
            }
        }
        let c = obs.camera_centers_enu_m[cam];
        let cg = to_grid(&grid, c);
        for &i in pts {
            let i = i as usize;
            let (Some(p), Some(Some(pk))) = (positions.get(i), point_voxels.get(i)) else {
                continue;
            };
            let p = p.map(f64::from);
            let dir = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            let len = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
            if len <= margin {
                continue;
            }
            let f = (len - margin) / len;
            let end = [c[0] + dir[0] * f, c[1] + dir[1] * f, c[2] + dir[2] * f];
            let eg = to_grid(&grid, end);
            traverse_voxels(cg, eg, grid.dims, &mut |k, _, _| {
                if k != *pk {
                    update(&mut cells, k, scan, LOG_ODDS_MISS);
                }
                true
            });
        }
    }
    let mut voxels: Vec<FreeSpaceVoxel> = cells
        .touched()
        .map(|(k, c)| FreeSpaceVoxel::new(morton_encode(k[0], k[1], k[2]), quantize(c.log_odds)))
        .collect();
    voxels.sort_unstable_by_key(FreeSpaceVoxel::morton);
    let free_count = voxels
        .iter()
        .filter(|v| classify(v.log_odds_milli) == Occupancy::Free)
        .count() as u64;
    let occupied_count = voxels
        .iter()
        .filter(|v| classify(v.log_odds_milli) == Occupancy::Occupied)
        .count() as u64;
    Ok(BuiltFreeSpace {
        params: FreeSpaceParams {
            origin_enu_m: grid.origin_enu_m,
            voxel_size_m: grid.voxel_size_m,
            surface_margin_m: margin,
            voxel_count: voxels.len() as u64,
            free_count,
            occupied_count,
            ray_count: obs.ray_count() as u64,
            dims: grid.dims,
            log_odds_hit: LOG_ODDS_HIT,
            log_odds_miss: LOG_ODDS_MISS,
            log_odds_min: LOG_ODDS_MIN,
            log_odds_max: LOG_ODDS_MAX,
            reserved: 0,
        },
        voxels,
    })
}

/// Checks the parameters of a stored free-space map (O(1)); `Err(message)` names the problem.
pub(crate) fn check_params(p: &FreeSpaceParams, section_len: u64) -> Result<(), String> {
    if !p.origin_enu_m.iter().all(|v| v.is_finite()) {
        return Err(format!("grid origin {:?} is not finite", p.origin_enu_m));
    }
    if !(p.voxel_size_m.is_finite() && p.voxel_size_m > 0.0) {
        return Err(format!("voxel size {} m is not positive", p.voxel_size_m));
    }
    if !p
        .dims
        .iter()
        .all(|&d| (1..=FREE_SPACE_MAX_DIM).contains(&d))
    {
        return Err(format!(
            "grid dims {:?}: each must be in 1..={FREE_SPACE_MAX_DIM}",
            p.dims
        ));
    }
    if !(p.surface_margin_m.is_finite() && p.surface_margin_m >= 0.0) {
        return Err(format!(
            "surface margin {} m is not >= 0",
            p.surface_margin_m
        ));
    }
    let lim = f32::from(i16::MAX) * FREE_SPACE_LOG_ODDS_QUANTUM;
    let model_ok = p.log_odds_hit.is_finite()
        && p.log_odds_hit > 0.0
        && p.log_odds_miss.is_finite()
        && p.log_odds_miss < 0.0
        && p.log_odds_min.is_finite()
        && p.log_odds_max.is_finite()
        && -lim <= p.log_odds_min
        && p.log_odds_min < 0.0
        && 0.0 < p.log_odds_max
        && p.log_odds_max <= lim;
    if !model_ok {
        return Err(format!(
            "sensor model hit {} miss {} clamp {}..{} is not hit > 0 > miss, -32.767 <= min < 0 < max <= 32.767",
            p.log_odds_hit, p.log_odds_miss, p.log_odds_min, p.log_odds_max
        ));
    }
    if p.reserved != 0 {
        return Err(format!("reserved field is {} (must be 0)", p.reserved));
    }
    let cells = p.dims.iter().map(|&d| u64::from(d)).product::<u64>();
    if p.voxel_count > cells {
        return Err(format!(
            "{} voxels do not fit a grid of {cells}",
            p.voxel_count
        ));
    }
    if p.free_count
        .checked_add(p.occupied_count)
        .is_none_or(|s| s > p.voxel_count)
    {
        return Err(format!(
            "{} free + {} occupied voxels exceed the {} stored",
            p.free_count, p.occupied_count, p.voxel_count
        ));
    }
    let expected = p
        .voxel_count
        .checked_mul(std::mem::size_of::<FreeSpaceVoxel>() as u64);
    if expected != Some(section_len) {
        return Err(format!(
            "voxel_count {} does not match the free_space section of {section_len} bytes ({} per voxel)",
            p.voxel_count,
            std::mem::size_of::<FreeSpaceVoxel>()
        ));
    }
    Ok(())
}

/// Smallest and largest stored log-odds the parameters allow, thousandths.
fn clamp_milli(p: &FreeSpaceParams) -> (i16, i16) {
    (quantize(p.log_odds_min), quantize(p.log_odds_max))
}

/// The fractions of a segment's length by [`Occupancy`] (they sum to 1).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SegmentOccupancy {
    /// Fraction through [`Occupancy::Free`] voxels.
    pub free: f32,
    /// Fraction through [`Occupancy::Occupied`] voxels.
    pub occupied: f32,
    /// Fraction through unknown voxels or outside the grid.
    pub unknown: f32,
}

/// A validated, zero-copy view of a map's free-space sections ([`crate::Map::free_space`]).
///
/// Lookups binary-search the Morton-sorted entries: O(log n), no allocation. On a file whose
/// entries are hostile (unsorted, out of the grid) lookups still never panic, they may answer
/// wrongly; [`crate::Map::verify_free_space`] reports such files.
#[derive(Debug, Clone, Copy)]
pub struct FreeSpace<'a> {
    params: FreeSpaceParams,
    grid: Grid,
    voxels: &'a [FreeSpaceVoxel],
}

impl<'a> FreeSpace<'a> {
    pub(crate) fn new(params: FreeSpaceParams, voxels: &'a [FreeSpaceVoxel]) -> Self {
        Self {
            params,
            grid: Grid {
                origin_enu_m: params.origin_enu_m,
                voxel_size_m: params.voxel_size_m,
                dims: params.dims,
            },
            voxels,
        }
    }

    /// Voxel edge length, metres.
    pub fn voxel_size_m(&self) -> f32 {
        self.params.voxel_size_m as f32
    }

    /// The free-space grid (its own origin, voxel size and dims, not the spatial index's).
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The stored parameters (grid, counts, sensor model).
    pub fn params(&self) -> &FreeSpaceParams {
        &self.params
    }

    /// Counts and size of the map.
    pub fn stats(&self) -> FreeSpaceStats {
        FreeSpaceStats::of(&self.params)
    }

    /// The stored entries, sorted by Morton code.
    pub fn voxels(&self) -> &'a [FreeSpaceVoxel] {
        self.voxels
    }

    /// Stored log-odds (thousandths) of a voxel, `None` if no ray touched it.
    fn milli_at_key(&self, key: [u32; 3]) -> Option<i16> {
        let m = morton_encode(key[0], key[1], key[2]);
        self.voxels
            .binary_search_by_key(&m, FreeSpaceVoxel::morton)
            .ok()
            .and_then(|i| self.voxels.get(i))
            .map(|v| v.log_odds_milli)
    }

    /// Log-odds of occupancy of the voxel holding `p_enu_m` (ENU metres); `None` if no
    /// observation ray touched it (never observed), it lies outside the grid, or `p_enu_m` is
    /// not finite.
    pub fn log_odds_at(&self, p_enu_m: [f32; 3]) -> Option<f32> {
        let key = self.grid.voxel_of(&p_enu_m)?;
        self.milli_at_key(key)
            .map(|q| f32::from(q) * FREE_SPACE_LOG_ODDS_QUANTUM)
    }

    /// Occupancy of the voxel holding `p_enu_m`: [`Occupancy::Free`] at log-odds <=
    /// [`FREE_MAX_LOG_ODDS`] (-0.8), [`Occupancy::Occupied`] above [`OCCUPIED_MIN_LOG_ODDS`]
    /// (0), otherwise (and when never observed) [`Occupancy::Unknown`].
    pub fn occupancy_at(&self, p_enu_m: [f32; 3]) -> Occupancy {
        self.grid
            .voxel_of(&p_enu_m)
            .and_then(|k| self.milli_at_key(k))
            .map_or(Occupancy::Unknown, classify)
    }

    /// Fractions of the straight segment `a -> b` (ENU metres) whose length lies in Free,
    /// Occupied and Unknown voxels (parts outside the grid count as Unknown), walking the
    /// voxels with an exact 3D DDA: one lookup per voxel crossed, about `|b - a| / voxel`.
    /// A zero-length segment counts wholly as the occupancy of its point; a non-finite one as
    /// Unknown.
    pub fn segment_occupancy(&self, a: [f32; 3], b: [f32; 3]) -> SegmentOccupancy {
        if a == b {
            let mut s = SegmentOccupancy::default();
            match self.occupancy_at(a) {
                Occupancy::Free => s.free = 1.0,
                Occupancy::Occupied => s.occupied = 1.0,
                Occupancy::Unknown => s.unknown = 1.0,
            }
            return s;
        }
        let ag = to_grid(&self.grid, a.map(f64::from));
        let bg = to_grid(&self.grid, b.map(f64::from));
        let (mut free, mut occ) = (0.0f64, 0.0f64);
        traverse_voxels(ag, bg, self.grid.dims, &mut |k, t0, t1| {
            match self.milli_at_key(k).map(classify) {
                Some(Occupancy::Free) => free += t1 - t0,
                Some(Occupancy::Occupied) => occ += t1 - t0,
                _ => {}
            }
            true
        });
        let free = free.clamp(0.0, 1.0) as f32;
        let occupied = occ.clamp(0.0, 1.0 - f64::from(free)) as f32;
        SegmentOccupancy {
            free,
            occupied,
            unknown: (1.0 - free - occupied).max(0.0),
        }
    }

    /// Checks every entry (O(n)): Morton codes strictly increasing and inside the grid,
    /// log-odds within the stored clamp, and the stored free / occupied counts.
    pub(crate) fn verify(&self) -> Result<(), MapError> {
        let (lo, hi) = clamp_milli(&self.params);
        let mut prev: Option<u64> = None;
        let (mut free, mut occ) = (0u64, 0u64);
        for (entry, v) in self.voxels.iter().enumerate() {
            let bad = |message: String| MapError::InvalidFreeSpace { entry, message };
            let m = v.morton();
            if prev.is_some_and(|p| p >= m) {
                return Err(bad(format!(
                    "Morton code {m} is not above the previous entry's"
                )));
            }
            prev = Some(m);
            let key = morton_decode(m);
            if key.iter().zip(self.grid.dims.iter()).any(|(k, d)| k >= d) {
                return Err(bad(format!(
                    "voxel {key:?} lies outside the grid {:?}",
                    self.grid.dims
                )));
            }
            if !(lo..=hi).contains(&v.log_odds_milli) {
                return Err(bad(format!(
                    "log-odds {} is outside the clamp {}..={}",
                    v.log_odds(),
                    self.params.log_odds_min,
                    self.params.log_odds_max
                )));
            }
            match classify(v.log_odds_milli) {
                Occupancy::Free => free += 1,
                Occupancy::Occupied => occ += 1,
                Occupancy::Unknown => {}
            }
        }
        if (free, occ) != (self.params.free_count, self.params.occupied_count) {
            return Err(MapError::InvalidFreeSpace {
                entry: self.voxels.len(),
                message: format!(
                    "the entries hold {free} free and {occ} occupied voxels, the parameters say {} and {}",
                    self.params.free_count, self.params.occupied_count
                ),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::synth::SplitMix64;

    /// Exact parameter interval of the segment inside voxel `k` (slab test), if any.
    fn slab(a: [f64; 3], b: [f64; 3], k: [u32; 3]) -> Option<(f64, f64)> {
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for i in 0..3 {
            let d = b[i] - a[i];
            let (lo, hi) = (f64::from(k[i]), f64::from(k[i]) + 1.0);
            if d == 0.0 {
                if !(a[i] >= lo && a[i] < hi) {
                    return None;
                }
            } else {
                let (u, v) = ((lo - a[i]) / d, (hi - a[i]) / d);
                t0 = t0.max(u.min(v));
                t1 = t1.min(u.max(v));
            }
        }
        (t0 < t1).then_some((t0, t1))
    }

    fn walk(a: [f64; 3], b: [f64; 3], dims: [u32; 3]) -> Vec<([u32; 3], f64, f64)> {
        let mut out = Vec::new();
        traverse_voxels(a, b, dims, &mut |k, t0, t1| {
            out.push((k, t0, t1));
            true
        });
        out
    }

    #[test]
    fn dda_walks_exactly_the_voxels_a_brute_force_search_finds() {
        let mut rng = SplitMix64::new(42);
        let dims = [20u32, 15, 10];
        let mut u = |lo: f64, hi: f64| rng.range(lo, hi);
        for case in 0..3000 {
            // Mostly inside the grid; some reach outside; some axis-aligned or on planes.
            let mut a = [u(-3.0, 23.0), u(-3.0, 18.0), u(-3.0, 13.0)];
            let mut b = [u(-3.0, 23.0), u(-3.0, 18.0), u(-3.0, 13.0)];
            if case % 7 == 0 {
                b[1] = a[1];
            }
            if case % 11 == 0 {
                a[0] = a[0].round();
                b[2] = b[2].round();
            }
            if case % 13 == 0 {
                b = [a[0] + 0.3, a[1], a[2]];
            }
            let got = walk(a, b, dims);
            // Ordered, contiguous, 6-connected, each interval exact.
            for w in got.windows(2) {
                let (k0, _, e0) = w[0];
                let (k1, s1, _) = w[1];
                assert!((s1 - e0).abs() < 1e-12, "case {case}: gap {e0} -> {s1}");
                let manhattan: i64 = (0..3)
                    .map(|i| (i64::from(k0[i]) - i64::from(k1[i])).abs())
                    .sum();
                assert!(manhattan >= 1, "case {case}: repeated voxel {k0:?}");
            }
            for &(k, t0, t1) in &got {
                let (s0, s1) =
                    slab(a, b, k).unwrap_or_else(|| panic!("case {case}: {k:?} not crossed"));
                assert!(
                    (s0 - t0).abs() < 1e-9 && (s1 - t1).abs() < 1e-9,
                    "case {case}: {k:?}"
                );
            }
            // Brute force: every voxel of the grid the segment crosses over more than a
            // rounding error is visited, and nothing else.
            let mut expected = Vec::new();
            for x in 0..dims[0] {
                for y in 0..dims[1] {
                    for z in 0..dims[2] {
                        if let Some((t0, t1)) = slab(a, b, [x, y, z]) {
                            expected.push(([x, y, z], t1 - t0));
                        }
                    }
                }
            }
            let visited: std::collections::HashSet<[u32; 3]> = got.iter().map(|g| g.0).collect();
            assert_eq!(
                visited.len(),
                got.len(),
                "case {case}: a voxel visited twice"
            );
            for (k, len) in &expected {
                if *len > 1e-9 {
                    assert!(
                        visited.contains(k),
                        "case {case}: {a:?}->{b:?} misses {k:?} ({len})"
                    );
                }
            }
            for (k, _, _) in &got {
                assert!(
                    expected.iter().any(|(e, _)| e == k),
                    "case {case}: extra {k:?}"
                );
            }
            // And a dense sampler: every sample's voxel is visited.
            for s in 0..=2000 {
                let t = f64::from(s) / 2000.0;
                let p = [0, 1, 2].map(|i| a[i] + (b[i] - a[i]) * t);
                if (0..3).all(|i| p[i] >= 0.0 && p[i] < f64::from(dims[i])) {
                    let k = p.map(|v| v.floor() as u32);
                    let on_plane = (0..3).any(|i| (p[i] - p[i].round()).abs() < 1e-9);
                    assert!(
                        on_plane || visited.contains(&k),
                        "case {case}: sample {p:?} in {k:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn dda_handles_degenerate_input() {
        let dims = [4, 4, 4];
        assert!(walk([1.5; 3], [1.5; 3], dims).is_empty(), "zero length");
        assert!(walk([f64::NAN, 0.0, 0.0], [1.0; 3], dims).is_empty());
        assert!(walk([-5.0; 3], [-1.0; 3], dims).is_empty(), "outside");
        assert_eq!(walk([-1e6, 0.5, 0.5], [1e6, 0.5, 0.5], dims).len(), 4);
        // Exactly along a plane between voxels: lands on one side, never both.
        let w = walk([0.5, 1.0, 0.5], [3.5, 1.0, 0.5], dims);
        assert_eq!(
            w.iter().map(|v| v.0).collect::<Vec<_>>(),
            vec![[0, 1, 0], [1, 1, 0], [2, 1, 0], [3, 1, 0]]
        );
        // Through an edge: the two voxels that only touch the edge are not crossed.
        let w = walk([0.5, 0.5, 0.5], [1.5, 1.5, 0.5], dims);
        assert_eq!(
            w.iter().map(|v| v.0).collect::<Vec<_>>(),
            vec![[0, 0, 0], [1, 1, 0]]
        );
    }
}
