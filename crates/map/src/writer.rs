//! Writing map files: sort the points by voxel Morton code, build the voxel table, checksum
//! every section and write the file (to a temporary name, then renamed into place).

use std::io::Write;
use std::path::{Path, PathBuf};

use mapdelta_geom::geodesy::Geodetic;

use crate::error::MapError;
use crate::format::{
    align_up, morton_encode, CameraRecord, GridRecord, Header, OriginRecord, PointVisibility,
    Preamble, SectionEntry, SectionKind, VoxelEntry, FORMAT_VERSION, MAX_ABS_COORD_M, MAX_GRID_DIM,
    MAX_HEADER_LEN, MAX_POINTS, PREAMBLE_LEN, SECTION_ALIGNMENT,
};
use crate::free_space::{
    build_free_space, BuiltFreeSpace, FreeSpaceOptions, FreeSpaceStats, Observations,
};
use crate::index::Grid;
use crate::reader::{camera_from_record, AlignedBytes};

/// Everything a map holds, before it is sorted and written. The four per-point arrays are
/// index-aligned (entry i of each describes the same point), in any order.
#[derive(Debug, Clone, PartialEq)]
pub struct MapInput {
    /// WGS84 origin of the ENU frame the positions are in.
    pub origin: Geodetic,
    /// The cameras (intrinsics) of the source model.
    pub cameras: Vec<CameraRecord>,
    /// Positions, ENU metres relative to `origin` (|coordinate| <= 100 km).
    pub positions_enu_m: Vec<[f32; 3]>,
    /// Representative descriptor of each point.
    pub descriptors: Vec<[u8; 128]>,
    /// Visibility of each point.
    pub visibility: Vec<PointVisibility>,
    /// COLMAP `POINT3D_ID` of each point.
    pub point_ids: Vec<u64>,
}

/// Writer settings.
#[derive(Debug, Clone, PartialEq)]
pub struct WriteOptions {
    /// Voxel edge length of the spatial index, metres; `None` chooses one so that a voxel
    /// holds about [`WriteOptions::target_points_per_voxel`] points on average.
    pub voxel_size_m: Option<f64>,
    /// Mean points per non-empty voxel aimed at when `voxel_size_m` is `None`.
    pub target_points_per_voxel: f64,
    /// Text stored in the header's `created_by`.
    pub created_by: String,
    /// Settings of the free-space map (used by the `*_with_free_space` functions).
    pub free_space: FreeSpaceOptions,
}

impl Default for WriteOptions {
    fn default() -> Self {
        Self {
            voxel_size_m: None,
            target_points_per_voxel: DEFAULT_POINTS_PER_VOXEL,
            created_by: format!("mapdelta-map {}", env!("CARGO_PKG_VERSION")),
            free_space: FreeSpaceOptions::default(),
        }
    }
}

/// Default mean number of points per voxel (a few dozen: fine culling, a small voxel table).
pub const DEFAULT_POINTS_PER_VOXEL: f64 = 32.0;

/// What was written.
#[derive(Debug, Clone, PartialEq)]
pub struct WriteSummary {
    /// Number of points.
    pub point_count: u64,
    /// Number of non-empty voxels.
    pub voxel_count: u64,
    /// The voxel grid.
    pub grid: Grid,
    /// Total file length, bytes.
    pub file_len: u64,
    /// The free-space map written, if any.
    pub free_space: Option<FreeSpaceStats>,
    /// Time spent integrating the observation rays into the free-space map, seconds.
    pub free_space_seconds: f64,
}

/// A map sorted and indexed, ready to be encoded.
struct Prepared {
    /// Input index of the point stored at position i.
    order: Vec<u32>,
    voxels: Vec<VoxelEntry>,
    grid: Grid,
    bounds_min: [f32; 3],
    bounds_max: [f32; 3],
    /// The free-space map, when observations were given.
    free: Option<BuiltFreeSpace>,
    free_seconds: f64,
}

/// Lowest origin height accepted, metres above the WGS84 ellipsoid (the Dead Sea shore is at
/// about -400 m).
pub const MIN_ORIGIN_HEIGHT_M: f64 = -1_000.0;
/// Highest origin height accepted, metres above the WGS84 ellipsoid.
pub const MAX_ORIGIN_HEIGHT_M: f64 = 10_000.0;

fn invalid_input(message: impl Into<String>) -> MapError {
    MapError::InvalidInput {
        message: message.into(),
    }
}

fn check_input(input: &MapInput) -> Result<(), MapError> {
    let n = input.positions_enu_m.len();
    if input.descriptors.len() != n || input.visibility.len() != n || input.point_ids.len() != n {
        return Err(invalid_input(format!(
            "array lengths differ: {} positions, {} descriptors, {} visibility, {} ids",
            n,
            input.descriptors.len(),
            input.visibility.len(),
            input.point_ids.len()
        )));
    }
    if n == 0 {
        return Err(invalid_input(
            "the model has no 3D points: an empty map would report every frame as unchanged",
        ));
    }
    if n as u64 > MAX_POINTS {
        return Err(invalid_input(format!(
            "{n} points exceed the limit {MAX_POINTS}"
        )));
    }
    let o = &input.origin;
    let origin_ok = o.lat_deg.is_finite()
        && (-90.0..=90.0).contains(&o.lat_deg)
        && o.lon_deg.is_finite()
        && (-180.0..=180.0).contains(&o.lon_deg)
        && (MIN_ORIGIN_HEIGHT_M..=MAX_ORIGIN_HEIGHT_M).contains(&o.h_ellipsoid_m);
    if !origin_ok {
        return Err(invalid_input(format!(
            "origin {o:?} is not a valid WGS84 position"
        )));
    }
    for rec in &input.cameras {
        camera_from_record(rec)?;
    }
    for (index, (p, v)) in input
        .positions_enu_m
        .iter()
        .zip(&input.visibility)
        .enumerate()
    {
        let bad = |message: String| MapError::InvalidPoint {
            index,
            point_id: input.point_ids.get(index).copied().unwrap_or(0),
            message,
        };
        if !p
            .iter()
            .all(|c| c.is_finite() && c.abs() <= MAX_ABS_COORD_M)
        {
            return Err(bad(format!(
                "position {p:?} is not finite or further than {MAX_ABS_COORD_M} m from the origin"
            )));
        }
        v.check().map_err(bad)?;
    }
    Ok(())
}

/// Morton codes of every point for a grid (or `None` if a point falls outside it).
fn codes_for(positions: &[[f32; 3]], grid: &Grid) -> Option<Vec<u64>> {
    positions
        .iter()
        .map(|p| grid.voxel_of(p).map(|k| morton_encode(k[0], k[1], k[2])))
        .collect()
}

fn grid_for(bounds_min: &[f32; 3], bounds_max: &[f32; 3], voxel_size_m: f64) -> Option<Grid> {
    let origin = bounds_min.map(f64::from);
    let mut dims = [1u32; 3];
    for axis in 0..3 {
        let extent = f64::from(bounds_max[axis]) - origin[axis];
        let d = (extent / voxel_size_m).floor() + 1.0;
        if !(d.is_finite() && d <= f64::from(MAX_GRID_DIM)) {
            return None;
        }
        dims[axis] = d as u32;
    }
    Some(Grid {
        origin_enu_m: origin,
        voxel_size_m,
        dims,
    })
}

fn occupied_voxels(codes: &mut [u64]) -> usize {
    codes.sort_unstable();
    let mut count = 0;
    let mut prev = None;
    for &c in codes.iter() {
        if prev != Some(c) {
            count += 1;
            prev = Some(c);
        }
    }
    count
}

/// Chooses a voxel size aiming at `target` points per non-empty voxel.
fn auto_voxel_size(positions: &[[f32; 3]], lo: &[f32; 3], hi: &[f32; 3], target: f64) -> f64 {
    let extent: Vec<f64> = (0..3)
        .map(|a| f64::from(hi[a]) - f64::from(lo[a]))
        .collect();
    let max_extent = extent.iter().copied().fold(0.0, f64::max);
    // Smallest size whose grid fits 2^21 voxels per axis.
    let min_size = (max_extent / f64::from(MAX_GRID_DIM - 2)).max(1e-6);
    if positions.len() < 2 || max_extent <= 0.0 {
        return 1.0_f64.max(min_size);
    }
    let n = positions.len() as f64;
    let target = target.max(1.0);
    // Start as if the points filled the bounding box (thin axes count as one tenth of the
    // largest), then correct assuming points lie on surfaces (occupancy ~ 1 / size^2).
    let vol: f64 = extent.iter().map(|e| e.max(max_extent * 0.1)).product();
    let mut size = (vol * target / n).cbrt().max(min_size);
    for _ in 0..5 {
        let Some(grid) = grid_for(lo, hi, size) else {
            size *= 2.0;
            continue;
        };
        let Some(mut codes) = codes_for(positions, &grid) else {
            break;
        };
        let mean = n / occupied_voxels(&mut codes).max(1) as f64;
        if (target / 1.5..=target * 1.5).contains(&mean) {
            break;
        }
        size = (size * (target / mean).sqrt().clamp(0.25, 4.0)).max(min_size);
    }
    size
}

fn prepare(
    input: &MapInput,
    obs: Option<&Observations>,
    opts: &WriteOptions,
) -> Result<Prepared, MapError> {
    check_input(input)?;
    let started = std::time::Instant::now();
    let free = obs
        .map(|o| build_free_space(&input.positions_enu_m, o, &opts.free_space))
        .transpose()?;
    let free_seconds = started.elapsed().as_secs_f64();
    let positions = &input.positions_enu_m;
    let mut lo = [0.0f32; 3];
    let mut hi = [0.0f32; 3];
    if let Some(first) = positions.first() {
        lo = *first;
        hi = *first;
        for p in positions {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
    }
    let voxel_size_m = match opts.voxel_size_m {
        Some(s) if s.is_finite() && s > 0.0 => s,
        Some(s) => return Err(invalid_input(format!("voxel size {s} m is not positive"))),
        None => auto_voxel_size(positions, &lo, &hi, opts.target_points_per_voxel),
    };
    let grid = grid_for(&lo, &hi, voxel_size_m).ok_or_else(|| {
        invalid_input(format!(
            "voxel size {voxel_size_m} m makes more than {MAX_GRID_DIM} voxels along an axis of the bounds {lo:?}..{hi:?}"
        ))
    })?;
    let codes = codes_for(positions, &grid)
        .ok_or_else(|| invalid_input("a point falls outside its own bounding box grid"))?;
    let mut keyed: Vec<(u64, u32)> = codes
        .iter()
        .enumerate()
        .map(|(i, &c)| (c, i as u32))
        .collect();
    keyed.sort_unstable();
    let mut voxels: Vec<VoxelEntry> = Vec::new();
    for (i, &(code, _)) in keyed.iter().enumerate() {
        match voxels.last_mut() {
            Some(v) if v.morton == code => v.point_count += 1,
            _ => voxels.push(VoxelEntry {
                morton: code,
                first_point: i as u32,
                point_count: 1,
            }),
        }
    }
    Ok(Prepared {
        order: keyed.into_iter().map(|(_, i)| i).collect(),
        voxels,
        grid,
        bounds_min: lo,
        bounds_max: hi,
        free,
        free_seconds,
    })
}

/// Streams the bytes of one section (elements in stored order) into `sink`.
fn for_each_chunk(
    input: &MapInput,
    prep: &Prepared,
    kind: SectionKind,
    sink: &mut dyn FnMut(&[u8]) -> std::io::Result<()>,
) -> std::io::Result<()> {
    // Gather into a buffer of a few hundred KiB at a time.
    const CHUNK: usize = 2048;
    let mut buf: Vec<u8> = Vec::with_capacity(CHUNK * 128);
    match kind {
        SectionKind::Voxels => {
            for chunk in prep.voxels.chunks(CHUNK) {
                sink(bytemuck::cast_slice(chunk))?;
            }
            return Ok(());
        }
        SectionKind::FreeSpaceParams => {
            if let Some(f) = &prep.free {
                sink(bytemuck::bytes_of(&f.params))?;
            }
            return Ok(());
        }
        SectionKind::FreeSpace => {
            if let Some(f) = &prep.free {
                for chunk in f.voxels.chunks(CHUNK * 16) {
                    sink(bytemuck::cast_slice(chunk))?;
                }
            }
            return Ok(());
        }
        _ => {}
    }
    for idx in prep.order.chunks(CHUNK) {
        buf.clear();
        for &i in idx {
            let i = i as usize;
            match kind {
                SectionKind::Positions => {
                    buf.extend_from_slice(bytemuck::bytes_of(&input.positions_enu_m[i]));
                }
                SectionKind::Descriptors => buf.extend_from_slice(&input.descriptors[i]),
                SectionKind::Visibility => {
                    buf.extend_from_slice(bytemuck::bytes_of(&input.visibility[i]));
                }
                SectionKind::PointIds => buf.extend_from_slice(&input.point_ids[i].to_le_bytes()),
                SectionKind::Voxels | SectionKind::FreeSpaceParams | SectionKind::FreeSpace => {}
            }
        }
        sink(&buf)?;
    }
    Ok(())
}

fn stream_error(source: std::io::Error) -> MapError {
    MapError::Io {
        path: PathBuf::from("<output stream>"),
        action: "write",
        source,
    }
}

/// Encodes a map without a free-space map into `out` (any `Write`); returns what was
/// written. [`crate::Map::free_space`] of the result is `None`.
pub fn encode_map<W: Write>(
    input: &MapInput,
    opts: &WriteOptions,
    out: W,
) -> Result<WriteSummary, MapError> {
    encode(input, None, opts, out)
}

/// Encodes a map into `out` with a free-space map integrated from `obs` (index-aligned with
/// `input`'s points) with the settings `opts.free_space`; returns what was written.
pub fn encode_map_with_free_space<W: Write>(
    input: &MapInput,
    obs: &Observations,
    opts: &WriteOptions,
    out: W,
) -> Result<WriteSummary, MapError> {
    encode(input, Some(obs), opts, out)
}

fn encode<W: Write>(
    input: &MapInput,
    obs: Option<&Observations>,
    opts: &WriteOptions,
    mut out: W,
) -> Result<WriteSummary, MapError> {
    if cfg!(target_endian = "big") {
        return Err(MapError::UnsupportedEndianness);
    }
    let prep = prepare(input, obs, opts)?;
    let n = prep.order.len() as u64;
    // The sections written: the required ones, and the free-space pair if built.
    let kinds: Vec<SectionKind> = SectionKind::ALL
        .into_iter()
        .filter(|k| k.required() || prep.free.is_some())
        .collect();
    // Pass 1: checksums.
    let mut crcs = Vec::new();
    for &kind in &kinds {
        let mut h = crc32fast::Hasher::new();
        for_each_chunk(input, &prep, kind, &mut |b| {
            h.update(b);
            Ok(())
        })
        .map_err(stream_error)?;
        crcs.push(h.finalize());
    }
    let lengths: Vec<u64> = kinds
        .iter()
        .map(|k| {
            let count = match k {
                _ if k.per_point() => n,
                SectionKind::Voxels => prep.voxels.len() as u64,
                SectionKind::FreeSpaceParams => 1,
                _ => prep.free.as_ref().map_or(0, |f| f.voxels.len() as u64),
            };
            count * u64::from(k.element_size())
        })
        .collect();
    let o = &input.origin;
    let mut header = Header {
        origin: OriginRecord {
            lat_deg: o.lat_deg,
            lon_deg: o.lon_deg,
            h_ellipsoid_m: o.h_ellipsoid_m,
        },
        point_count: n,
        voxel_count: prep.voxels.len() as u64,
        grid: GridRecord {
            origin_enu_m: prep.grid.origin_enu_m,
            voxel_size_m: prep.grid.voxel_size_m,
            dims: prep.grid.dims,
        },
        bounds_min_enu_m: prep.bounds_min,
        bounds_max_enu_m: prep.bounds_max,
        cameras: input.cameras.clone(),
        sections: Vec::new(),
        created_by: opts.created_by.clone(),
    };
    // The header holds the section offsets, which depend on the header's length: iterate
    // until the header fits before the first section.
    let align = u64::from(SECTION_ALIGNMENT);
    let mut data_start = align_up(PREAMBLE_LEN as u64 + 256, align).unwrap_or(align);
    let mut header_bytes = Vec::new();
    let mut file_len = 0;
    for _ in 0..16 {
        let mut offset = data_start;
        header.sections.clear();
        for (i, kind) in kinds.iter().enumerate() {
            offset = align_up(offset, align).ok_or_else(|| invalid_input("file too large"))?;
            header.sections.push(SectionEntry {
                kind: kind.id(),
                offset,
                length: lengths[i],
                element_size: kind.element_size(),
                alignment: SECTION_ALIGNMENT,
                crc32: crcs[i],
            });
            offset += lengths[i];
        }
        file_len = offset;
        header_bytes = bincode::serde::encode_to_vec(&header, bincode::config::standard())
            .map_err(|e| invalid_input(format!("cannot encode the header: {e}")))?;
        let needed = PREAMBLE_LEN as u64 + header_bytes.len() as u64;
        if needed <= data_start {
            break;
        }
        data_start = align_up(needed, align).ok_or_else(|| invalid_input("header too large"))?;
    }
    if header_bytes.len() > MAX_HEADER_LEN {
        return Err(invalid_input(format!(
            "the header is {} bytes, above the limit {MAX_HEADER_LEN} (too many cameras?)",
            header_bytes.len()
        )));
    }
    let preamble = Preamble {
        format_version: FORMAT_VERSION,
        header_len: header_bytes.len() as u32,
        header_crc32: crc32fast::hash(&header_bytes),
        flags: 0,
        file_len,
    };
    // Pass 2: the bytes.
    let mut written: u64 = 0;
    let mut put = |out: &mut W, b: &[u8]| -> std::io::Result<()> {
        out.write_all(b)?;
        written += b.len() as u64;
        Ok(())
    };
    put(&mut out, &preamble.to_bytes()).map_err(stream_error)?;
    put(&mut out, &header_bytes).map_err(stream_error)?;
    let zeros = [0u8; SECTION_ALIGNMENT as usize];
    for (i, kind) in kinds.iter().enumerate() {
        let start = header.sections[i].offset;
        // Pad from the current position up to the section's offset.
        let current = if i == 0 {
            PREAMBLE_LEN as u64 + header_bytes.len() as u64
        } else {
            header.sections[i - 1].offset + header.sections[i - 1].length
        };
        let mut gap = start - current;
        while gap > 0 {
            let k = gap.min(zeros.len() as u64) as usize;
            put(&mut out, &zeros[..k]).map_err(stream_error)?;
            gap -= k as u64;
        }
        for_each_chunk(input, &prep, *kind, &mut |b| put(&mut out, b)).map_err(stream_error)?;
    }
    out.flush().map_err(stream_error)?;
    debug_assert_eq!(written, file_len);
    Ok(WriteSummary {
        point_count: n,
        voxel_count: prep.voxels.len() as u64,
        grid: prep.grid,
        file_len,
        free_space: prep.free.as_ref().map(|f| FreeSpaceStats::of(&f.params)),
        free_space_seconds: prep.free_seconds,
    })
}

/// Encodes a map without a free-space map into an aligned in-memory buffer (ready for
/// [`crate::Map::from_bytes`]).
pub fn encode_map_to_bytes(
    input: &MapInput,
    opts: &WriteOptions,
) -> Result<(AlignedBytes, WriteSummary), MapError> {
    let mut v = Vec::new();
    let summary = encode(input, None, opts, &mut v)?;
    Ok((AlignedBytes::copy_from(&v), summary))
}

/// [`encode_map_to_bytes`] with a free-space map integrated from `obs` (see
/// [`encode_map_with_free_space`]).
pub fn encode_map_to_bytes_with_free_space(
    input: &MapInput,
    obs: &Observations,
    opts: &WriteOptions,
) -> Result<(AlignedBytes, WriteSummary), MapError> {
    let mut v = Vec::new();
    let summary = encode(input, Some(obs), opts, &mut v)?;
    Ok((AlignedBytes::copy_from(&v), summary))
}

/// Writes a map file without a free-space map atomically: to a temporary file beside `path`,
/// synced, then renamed over `path` (an existing mapping of the old file stays valid).
pub fn write_map_file(
    input: &MapInput,
    opts: &WriteOptions,
    path: &Path,
) -> Result<WriteSummary, MapError> {
    write_file(input, None, opts, path)
}

/// [`write_map_file`] with a free-space map integrated from `obs` (see
/// [`encode_map_with_free_space`]).
pub fn write_map_file_with_free_space(
    input: &MapInput,
    obs: &Observations,
    opts: &WriteOptions,
    path: &Path,
) -> Result<WriteSummary, MapError> {
    write_file(input, Some(obs), opts, path)
}

fn write_file(
    input: &MapInput,
    obs: Option<&Observations>,
    opts: &WriteOptions,
    path: &Path,
) -> Result<WriteSummary, MapError> {
    // Never rename over a device node, a directory or a FIFO (`--out /dev/full`).
    mapdelta_files::check_replaceable(path)?;
    let io = |action: &'static str, p: &Path| {
        let p = p.to_path_buf();
        move |source| MapError::Io {
            path: p,
            action,
            source,
        }
    };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .ok_or_else(|| invalid_input(format!("{} has no file name", path.display())))?;
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let file = std::fs::File::create(&tmp).map_err(io("create", &tmp))?;
        let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
        let summary = encode(input, obs, opts, &mut w).map_err(|e| match e {
            MapError::Io { action, source, .. } => MapError::Io {
                path: tmp.clone(),
                action,
                source,
            },
            other => other,
        })?;
        let file = w.into_inner().map_err(|e| MapError::Io {
            path: tmp.clone(),
            action: "write",
            source: e.into_error(),
        })?;
        file.sync_all().map_err(io("sync", &tmp))?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(io("rename into place", path))?;
        // Make the rename durable; not every filesystem supports syncing a directory.
        if let Ok(d) = std::fs::File::open(&dir) {
            let _ = d.sync_all();
        }
        Ok(summary)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
