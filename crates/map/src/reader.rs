//! The validated, zero-copy map reader.

use std::ops::Range;
use std::path::Path;

use bytemuck::{Pod, Zeroable};
use mapdelta_geom::camera::{Camera, CameraModel};
use mapdelta_geom::geodesy::Geodetic;
use memmap2::Mmap;

use crate::error::MapError;
use crate::format::{
    CameraRecord, FreeSpaceParams, FreeSpaceVoxel, Header, PointVisibility, Preamble, SectionEntry,
    SectionKind, VoxelEntry, MAGIC, MAX_ALIGNMENT, MAX_CAMERAS, MAX_GRID_DIM, MAX_HEADER_LEN,
    MAX_POINTS, MAX_READ_VERSION, MAX_SECTIONS, MIN_READ_VERSION, PREAMBLE_LEN,
};
use crate::free_space::{check_params, FreeSpace};
use crate::index::{Frustum, FrustumQuery, Grid};

/// A block of 16 bytes aligned to 16, the storage unit of [`AlignedBytes`].
#[repr(C, align(16))]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct Block16([u8; 16]);

/// An owned byte buffer whose start is 16-byte aligned, so a map read into memory (rather than
/// memory-mapped) can be opened with [`Map::from_bytes`]. A plain `Vec<u8>` gives no alignment
/// guarantee.
#[derive(Debug, Clone)]
pub struct AlignedBytes {
    blocks: Vec<Block16>,
    len: usize,
}

impl AlignedBytes {
    /// Copies `bytes` into a new aligned buffer.
    pub fn copy_from(bytes: &[u8]) -> Self {
        let mut blocks = vec![Block16([0; 16]); bytes.len().div_ceil(16)];
        let dst: &mut [u8] = bytemuck::cast_slice_mut(&mut blocks);
        if let Some(d) = dst.get_mut(..bytes.len()) {
            d.copy_from_slice(bytes);
        }
        Self {
            blocks,
            len: bytes.len(),
        }
    }

    /// Reads a whole file into an aligned buffer (one allocation of the file's size).
    pub fn read_file(path: &Path) -> Result<Self, MapError> {
        use std::io::Read as _;
        let io = |action: &'static str| {
            move |source| MapError::Io {
                path: path.to_path_buf(),
                action,
                source,
            }
        };
        let mut file = mapdelta_files::open_regular(path)?;
        let len = file.metadata().map_err(io("stat"))?.len();
        let len = usize::try_from(len)
            .map_err(|_| io("read")(std::io::Error::other("file larger than the address space")))?;
        let mut blocks = vec![Block16([0; 16]); len.div_ceil(16)];
        let dst: &mut [u8] = bytemuck::cast_slice_mut(&mut blocks);
        let dst = dst.get_mut(..len).unwrap_or_default();
        file.read_exact(dst).map_err(io("read"))?;
        Ok(Self { blocks, len })
    }

    /// Mutable access to the bytes (for tests that corrupt a map).
    pub fn as_mut_bytes(&mut self) -> &mut [u8] {
        let all: &mut [u8] = bytemuck::cast_slice_mut(&mut self.blocks);
        let len = self.len.min(all.len());
        &mut all[..len]
    }
}

impl AsRef<[u8]> for AlignedBytes {
    fn as_ref(&self) -> &[u8] {
        let all: &[u8] = bytemuck::cast_slice(&self.blocks);
        all.get(..self.len).unwrap_or(all)
    }
}

/// Where each known section lies in the data, after validation.
#[derive(Debug, Clone)]
struct Layout {
    positions: Range<usize>,
    descriptors: Range<usize>,
    visibility: Range<usize>,
    point_ids: Range<usize>,
    voxels: Range<usize>,
    /// The `free_space_params` and `free_space` sections, when the map has them.
    free_space: Option<(Range<usize>, Range<usize>)>,
}

/// Summary of one section, for `inspect`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SectionInfo {
    /// Section name (`kind N` for kinds this build does not know).
    pub name: String,
    /// The table entry.
    pub entry: SectionEntry,
}

/// A validated map over any byte container; [`Map::open`] memory-maps a file.
///
/// Opening checks the structure in O(1) of the number of points (magic, version, length,
/// header checksum, section bounds, sizes, alignment, overlaps); [`Map::verify_checksums`]
/// checks every byte and [`Map::verify_index`] the spatial index, both O(size).
/// No accessor panics or reads out of bounds, whatever the bytes.
///
/// The mmap contract: the file must not change while it is mapped. Deploy map files read-only
/// and replace them by writing a new file and renaming it over the old one.
#[derive(Debug)]
pub struct Map<D: AsRef<[u8]> = Mmap> {
    data: D,
    header: Header,
    cameras: Vec<Camera>,
    layout: Layout,
    grid: Grid,
    format_version: u32,
    free_space_params: Option<FreeSpaceParams>,
}

impl Map<Mmap> {
    /// Memory-maps and validates a map file.
    // The one unsafe operation of the crate: creating the mapping.
    #[allow(unsafe_code)]
    pub fn open(path: &Path) -> Result<Self, MapError> {
        // A regular file only: a FIFO would block the open, a device cannot be validated.
        let file = mapdelta_files::open_regular(path)?;
        // SAFETY: `Mmap::map` is unsafe because another process could modify or truncate the
        // file while it is mapped, which would change bytes behind a `&[u8]` (or raise SIGBUS).
        // The map contract (docs/formats.md) forbids that: map files are deployed read-only and
        // replaced by rename, which leaves an existing mapping of the old inode intact. Every
        // byte read through the mapping is bounds-checked against the length validated here.
        let mmap = unsafe { Mmap::map(&file) }.map_err(|source| MapError::Io {
            path: path.to_path_buf(),
            action: "mmap",
            source,
        })?;
        Self::from_bytes(mmap)
    }
}

impl Map<Mmap> {
    /// [`Map::open`], then [`Map::verify`]: what a consumer runs before it trusts a map (the
    /// service and `replay` before their first frame). Returns the time the verification took.
    pub fn open_verified(path: &Path) -> Result<(Self, std::time::Duration), MapError> {
        let map = Self::open(path)?;
        let start = std::time::Instant::now();
        map.verify()?;
        Ok((map, start.elapsed()))
    }
}

fn truncated(what: &str, from: u64, to: u64, len: u64) -> MapError {
    MapError::Truncated {
        what: what.to_string(),
        needed_from: from,
        needed_to: to,
        len,
    }
}

fn section_name(kind: u32) -> String {
    SectionKind::from_id(kind)
        .map(|k| k.name().to_string())
        .unwrap_or_else(|| format!("kind {kind}"))
}

fn invalid_header(field: &'static str, message: impl Into<String>) -> MapError {
    MapError::InvalidHeader {
        field,
        message: message.into(),
    }
}

/// Converts a stored camera into a validated geometry camera.
pub(crate) fn camera_from_record(rec: &CameraRecord) -> Result<Camera, MapError> {
    let model = CameraModel::from_colmap_id(rec.model_id).map_err(|e| MapError::InvalidCamera {
        camera_id: rec.camera_id,
        message: e.to_string(),
    })?;
    Camera::new(model, rec.width_px, rec.height_px, rec.params.clone()).map_err(|e| {
        MapError::InvalidCamera {
            camera_id: rec.camera_id,
            message: e.to_string(),
        }
    })
}

/// Decodes and checks the preamble and header (no section contents are read).
fn read_header(bytes: &[u8]) -> Result<(Preamble, Header), MapError> {
    let len = bytes.len() as u64;
    let pre_bytes: &[u8; PREAMBLE_LEN] = bytes
        .get(..PREAMBLE_LEN)
        .and_then(|b| b.try_into().ok())
        .ok_or_else(|| truncated("preamble", 0, PREAMBLE_LEN as u64, len))?;
    let mut magic = [0u8; 8];
    magic.copy_from_slice(&pre_bytes[..8]);
    if magic != MAGIC {
        return Err(MapError::BadMagic {
            found: magic,
            expected: MAGIC,
        });
    }
    let pre = Preamble::from_bytes(pre_bytes);
    if !(MIN_READ_VERSION..=MAX_READ_VERSION).contains(&pre.format_version) {
        return Err(MapError::UnsupportedVersion {
            found: pre.format_version,
            min: MIN_READ_VERSION,
            max: MAX_READ_VERSION,
        });
    }
    if pre.file_len != len {
        return Err(MapError::LengthMismatch {
            recorded: pre.file_len,
            actual: len,
        });
    }
    if pre.flags != 0 {
        return Err(MapError::UnsupportedFlags { flags: pre.flags });
    }
    let header_len = pre.header_len as usize;
    if header_len > MAX_HEADER_LEN {
        return Err(MapError::HeaderTooLarge {
            len: header_len as u64,
            max: MAX_HEADER_LEN as u64,
        });
    }
    let h_start = PREAMBLE_LEN as u64;
    let h_end = h_start + header_len as u64;
    let header_bytes = bytes
        .get(PREAMBLE_LEN..PREAMBLE_LEN + header_len)
        .ok_or_else(|| truncated("header", h_start, h_end, len))?;
    let got = crc32fast::hash(header_bytes);
    if got != pre.header_crc32 {
        return Err(MapError::HeaderChecksum {
            offset: h_start,
            end: h_end,
            expected: pre.header_crc32,
            got,
        });
    }
    let config = bincode::config::standard().with_limit::<MAX_HEADER_LEN>();
    let (header, used): (Header, usize) = bincode::serde::decode_from_slice(header_bytes, config)
        .map_err(|e| MapError::HeaderDecode {
        offset: h_start,
        end: h_end,
        message: e.to_string(),
    })?;
    if used != header_len {
        return Err(MapError::HeaderDecode {
            offset: h_start,
            end: h_end,
            message: format!("header decodes to {used} bytes, the preamble says {header_len}"),
        });
    }
    Ok((pre, header))
}

/// Checks the header fields that do not involve sections.
fn check_header_fields(header: &Header) -> Result<Grid, MapError> {
    let o = &header.origin;
    if !(o.lat_deg.is_finite() && (-90.0..=90.0).contains(&o.lat_deg)) {
        return Err(invalid_header(
            "origin.lat_deg",
            format!("{} is not a latitude", o.lat_deg),
        ));
    }
    if !(o.lon_deg.is_finite() && (-180.0..=180.0).contains(&o.lon_deg)) {
        return Err(invalid_header(
            "origin.lon_deg",
            format!("{} is not a longitude", o.lon_deg),
        ));
    }
    if !(o.h_ellipsoid_m.is_finite() && o.h_ellipsoid_m.abs() < 1.0e7) {
        return Err(invalid_header(
            "origin.h_ellipsoid_m",
            format!("{} is not a plausible height", o.h_ellipsoid_m),
        ));
    }
    if header.point_count > MAX_POINTS {
        return Err(invalid_header(
            "point_count",
            format!("{} exceeds the limit {MAX_POINTS}", header.point_count),
        ));
    }
    if header.voxel_count > header.point_count
        || (header.voxel_count == 0) != (header.point_count == 0)
    {
        return Err(invalid_header(
            "voxel_count",
            format!(
                "{} voxels for {} points (every voxel holds at least one point)",
                header.voxel_count, header.point_count
            ),
        ));
    }
    let g = &header.grid;
    if !(g.voxel_size_m.is_finite() && g.voxel_size_m > 0.0) {
        return Err(invalid_header(
            "grid.voxel_size_m",
            format!("{} is not a positive size", g.voxel_size_m),
        ));
    }
    if !g.origin_enu_m.iter().all(|v| v.is_finite()) {
        return Err(invalid_header(
            "grid.origin_enu_m",
            format!("{:?} is not finite", g.origin_enu_m),
        ));
    }
    if !g.dims.iter().all(|&d| (1..=MAX_GRID_DIM).contains(&d)) {
        return Err(invalid_header(
            "grid.dims",
            format!("{:?}: each must be in 1..={MAX_GRID_DIM}", g.dims),
        ));
    }
    let b_ok = header
        .bounds_min_enu_m
        .iter()
        .chain(header.bounds_max_enu_m.iter())
        .all(|v| v.is_finite());
    if !b_ok {
        return Err(invalid_header("bounds_enu_m", "not finite"));
    }
    if header.cameras.len() > MAX_CAMERAS {
        return Err(invalid_header(
            "cameras",
            format!(
                "{} cameras exceed the limit {MAX_CAMERAS}",
                header.cameras.len()
            ),
        ));
    }
    if header.sections.len() > MAX_SECTIONS {
        return Err(invalid_header(
            "sections",
            format!(
                "{} sections exceed the limit {MAX_SECTIONS}",
                header.sections.len()
            ),
        ));
    }
    Ok(Grid {
        origin_enu_m: g.origin_enu_m,
        voxel_size_m: g.voxel_size_m,
        dims: g.dims,
    })
}

/// Checks the section table against the data length and the counts.
fn check_sections(header: &Header, data_len: u64, header_end: u64) -> Result<Layout, MapError> {
    let mut found: [Option<Range<usize>>; SectionKind::ALL.len()] = Default::default();
    for (index, s) in header.sections.iter().enumerate() {
        let bad = |message: String| MapError::InvalidSection {
            section: section_name(s.kind),
            index,
            offset: s.offset,
            length: s.length,
            message,
        };
        if !s.alignment.is_power_of_two() || s.alignment > MAX_ALIGNMENT {
            return Err(bad(format!(
                "alignment {} is not a power of two <= {MAX_ALIGNMENT}",
                s.alignment
            )));
        }
        if !s.offset.is_multiple_of(u64::from(s.alignment)) {
            return Err(bad(format!(
                "offset is not a multiple of its alignment {}",
                s.alignment
            )));
        }
        if s.offset < header_end {
            return Err(bad(format!(
                "starts inside the header (which ends at byte {header_end})"
            )));
        }
        let end = s
            .offset
            .checked_add(s.length)
            .ok_or_else(|| bad("offset + length overflows".to_string()))?;
        if end > data_len {
            return Err(truncated(&section_name(s.kind), s.offset, end, data_len));
        }
        if let Some(kind) = SectionKind::from_id(s.kind) {
            let slot = SectionKind::ALL
                .iter()
                .position(|&k| k == kind)
                .and_then(|i| found.get_mut(i));
            let Some(slot) = slot else {
                return Err(bad("unknown slot".to_string()));
            };
            if slot.is_some() {
                return Err(bad("appears twice in the section table".to_string()));
            }
            if s.element_size != kind.element_size() {
                return Err(bad(format!(
                    "element size {} (expected {})",
                    s.element_size,
                    kind.element_size()
                )));
            }
            if s.alignment < kind.min_alignment() {
                return Err(bad(format!(
                    "alignment {} is below the {} its elements need",
                    s.alignment,
                    kind.min_alignment()
                )));
            }
            let count = match kind {
                _ if kind.per_point() => Some(header.point_count),
                SectionKind::Voxels => Some(header.voxel_count),
                SectionKind::FreeSpaceParams => Some(1),
                // Counted by its parameters, checked with them.
                _ => None,
            };
            let expected = match count {
                Some(count) => count.checked_mul(u64::from(kind.element_size())),
                None => Some(s.length - s.length % u64::from(kind.element_size())),
            };
            if expected != Some(s.length) {
                let count = count.map_or("a whole number".to_string(), |c| c.to_string());
                return Err(bad(format!(
                    "length should be {count} x {} bytes",
                    kind.element_size()
                )));
            }
            // Both ends are <= data_len, which is a usize.
            *slot = Some(s.offset as usize..end as usize);
        }
    }
    // Overlaps, over all entries (known or not).
    let mut spans: Vec<(u64, u64, u32)> = header
        .sections
        .iter()
        .filter(|s| s.length > 0)
        .map(|s| (s.offset, s.offset + s.length, s.kind))
        .collect();
    spans.sort_unstable();
    for w in spans.windows(2) {
        if let [a, b] = w {
            if b.0 < a.1 {
                return Err(MapError::OverlappingSections {
                    first: section_name(a.2),
                    first_offset: a.0,
                    first_end: a.1,
                    second: section_name(b.2),
                    second_offset: b.0,
                });
            }
        }
    }
    let get = |kind: SectionKind| -> Option<Range<usize>> {
        SectionKind::ALL
            .iter()
            .position(|&k| k == kind)
            .and_then(|i| found.get(i).cloned().flatten())
    };
    let take = |kind: SectionKind| -> Result<Range<usize>, MapError> {
        get(kind).ok_or(MapError::MissingSection {
            section: kind.name(),
        })
    };
    let free_space = match (
        get(SectionKind::FreeSpaceParams),
        get(SectionKind::FreeSpace),
    ) {
        (Some(p), Some(v)) => Some((p, v)),
        (None, None) => None,
        // One without the other.
        (Some(_), None) => {
            return Err(MapError::MissingSection {
                section: SectionKind::FreeSpace.name(),
            })
        }
        (None, Some(_)) => {
            return Err(MapError::MissingSection {
                section: SectionKind::FreeSpaceParams.name(),
            })
        }
    };
    Ok(Layout {
        positions: take(SectionKind::Positions)?,
        descriptors: take(SectionKind::Descriptors)?,
        visibility: take(SectionKind::Visibility)?,
        point_ids: take(SectionKind::PointIds)?,
        voxels: take(SectionKind::Voxels)?,
        free_space,
    })
}

/// Reads and checks the free-space parameters against their section table entry.
fn check_free_space(
    bytes: &[u8],
    header: &Header,
    layout: &Layout,
) -> Result<Option<FreeSpaceParams>, MapError> {
    let Some((params_range, voxels_range)) = &layout.free_space else {
        return Ok(None);
    };
    let index = header
        .sections
        .iter()
        .position(|s| s.kind == SectionKind::FreeSpaceParams.id())
        .unwrap_or(0);
    let entry = header.sections.get(index);
    let bad = |message: String| MapError::InvalidSection {
        section: SectionKind::FreeSpaceParams.name().to_string(),
        index,
        offset: entry.map_or(0, |e| e.offset),
        length: entry.map_or(0, |e| e.length),
        message,
    };
    let params = view::<FreeSpaceParams>(bytes, params_range)
        .first()
        .copied()
        .ok_or_else(|| bad("cannot be read as one parameter record".to_string()))?;
    check_params(&params, voxels_range.len() as u64).map_err(bad)?;
    Ok(Some(params))
}

/// Checks that each section can be viewed as its element type at its address in memory.
fn check_alignment(bytes: &[u8], layout: &Layout) -> Result<(), MapError> {
    let mut checks: Vec<(SectionKind, &Range<usize>)> = vec![
        (SectionKind::Positions, &layout.positions),
        (SectionKind::Descriptors, &layout.descriptors),
        (SectionKind::Visibility, &layout.visibility),
        (SectionKind::PointIds, &layout.point_ids),
        (SectionKind::Voxels, &layout.voxels),
    ];
    if let Some((p, v)) = &layout.free_space {
        checks.push((SectionKind::FreeSpaceParams, p));
        checks.push((SectionKind::FreeSpace, v));
    }
    for (kind, range) in checks {
        let slice = bytes.get(range.clone()).unwrap_or(&[]);
        let address = slice.as_ptr() as usize;
        let alignment = kind.min_alignment() as usize;
        if !address.is_multiple_of(alignment) {
            return Err(MapError::Misaligned {
                section: kind.name(),
                offset: range.start as u64,
                address,
                alignment,
            });
        }
    }
    Ok(())
}

/// Views `bytes[range]` as `&[T]`; empty if the range or alignment is wrong (never, after
/// validation, unless the container's `as_ref` returns different bytes each call).
fn view<'a, T: Pod>(bytes: &'a [u8], range: &Range<usize>) -> &'a [T] {
    bytes
        .get(range.clone())
        .and_then(|b| bytemuck::try_cast_slice(b).ok())
        .unwrap_or(&[])
}

impl<D: AsRef<[u8]>> Map<D> {
    /// Validates the structure of a map held in `bytes` (O(1) in the number of points: the
    /// preamble, the header and its checksum, section bounds, sizes, overlaps and alignment).
    /// The container must keep the bytes at a fixed, 16-byte-aligned address (a memory mapping,
    /// an [`AlignedBytes`], a `&[u8]` into either).
    pub fn from_bytes(data: D) -> Result<Self, MapError> {
        if cfg!(target_endian = "big") {
            return Err(MapError::UnsupportedEndianness);
        }
        let bytes = data.as_ref();
        let (pre, header) = read_header(bytes)?;
        let grid = check_header_fields(&header)?;
        let header_end = (PREAMBLE_LEN as u64) + u64::from(pre.header_len);
        let layout = check_sections(&header, bytes.len() as u64, header_end)?;
        check_alignment(bytes, &layout)?;
        let free_space_params = check_free_space(bytes, &header, &layout)?;
        let cameras = header
            .cameras
            .iter()
            .map(camera_from_record)
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            data,
            header,
            cameras,
            layout,
            grid,
            format_version: pre.format_version,
            free_space_params,
        })
    }

    /// The raw bytes of the map.
    pub fn as_bytes(&self) -> &[u8] {
        self.data.as_ref()
    }

    /// Recomputes the CRC-32 of the header and of every section and compares them with the
    /// stored ones. Reads every byte of the file.
    pub fn verify_checksums(&self) -> Result<(), MapError> {
        let bytes = self.data.as_ref();
        let (_, _) = read_header(bytes)?;
        for s in &self.header.sections {
            let start = s.offset as usize;
            let end = start.saturating_add(s.length as usize);
            let slice = bytes.get(start..end).ok_or_else(|| {
                truncated(
                    &section_name(s.kind),
                    s.offset,
                    end as u64,
                    bytes.len() as u64,
                )
            })?;
            let got = crc32fast::hash(slice);
            if got != s.crc32 {
                return Err(MapError::ChecksumMismatch {
                    section: section_name(s.kind),
                    offset: s.offset,
                    end: end as u64,
                    expected: s.crc32,
                    got,
                });
            }
        }
        Ok(())
    }

    /// Checks the spatial index against the points (O(points)): voxel entries strictly sorted
    /// by Morton code and inside the grid, their point ranges non-empty, contiguous and
    /// covering every point, and every point finite and inside its voxel.
    pub fn verify_index(&self) -> Result<(), MapError> {
        let voxels = self.voxels();
        let positions = self.positions_enu_m();
        let mut next_point: u64 = 0;
        let mut prev: Option<u64> = None;
        for (entry, v) in voxels.iter().enumerate() {
            let bad = |message: String| MapError::InvalidIndex { entry, message };
            if prev.is_some_and(|p| p >= v.morton) {
                return Err(bad(format!(
                    "Morton code {} is not above the previous entry's",
                    v.morton
                )));
            }
            prev = Some(v.morton);
            let key = crate::format::morton_decode(v.morton);
            if v.morton >> 63 != 0 || key.iter().zip(self.grid.dims.iter()).any(|(k, d)| k >= d) {
                return Err(bad(format!(
                    "voxel {key:?} lies outside the grid {:?}",
                    self.grid.dims
                )));
            }
            if u64::from(v.first_point) != next_point || v.point_count == 0 {
                return Err(bad(format!(
                    "points {}..+{} do not continue at point {next_point}",
                    v.first_point, v.point_count
                )));
            }
            let start = v.first_point as usize;
            let end = start + v.point_count as usize;
            let pts = positions.get(start..end).ok_or_else(|| {
                bad(format!(
                    "points {start}..{end} exceed the {} points",
                    positions.len()
                ))
            })?;
            for (k, p) in pts.iter().enumerate() {
                if !p.iter().all(|c| c.is_finite()) {
                    return Err(bad(format!(
                        "point {} has a non-finite position {p:?}",
                        start + k
                    )));
                }
                if self.grid.voxel_of(p) != Some(key) {
                    return Err(bad(format!(
                        "point {} at {p:?} is not inside voxel {key:?}",
                        start + k
                    )));
                }
            }
            next_point = end as u64;
        }
        if next_point != positions.len() as u64 {
            return Err(MapError::InvalidIndex {
                entry: voxels.len(),
                message: format!(
                    "the voxel table covers {next_point} of {} points",
                    positions.len()
                ),
            });
        }
        Ok(())
    }

    /// Checks the free-space map, if the map has one (O(entries)): Morton codes strictly
    /// increasing and inside the free-space grid, log-odds within the stored clamp, and the
    /// stored free / occupied counts. Errors are [`MapError::InvalidFreeSpace`].
    pub fn verify_free_space(&self) -> Result<(), MapError> {
        match self.free_space() {
            Some(fs) => fs.verify(),
            None => Ok(()),
        }
    }

    /// Checks every point's visibility record ([`PointVisibility::check`]: finite, a unit
    /// view direction, a cone cosine in [-1, 1], ordered distances). O(points).
    pub fn verify_visibility(&self) -> Result<(), MapError> {
        for (index, v) in self.visibility().iter().enumerate() {
            v.check().map_err(|message| MapError::InvalidPoint {
                index,
                point_id: self.point_ids().get(index).copied().unwrap_or(0),
                message,
            })?;
        }
        Ok(())
    }

    /// Everything a map must pass before it is used: at least one point, then
    /// [`Map::verify_checksums`], [`Map::verify_index`], [`Map::verify_visibility`] and
    /// [`Map::verify_free_space`].
    pub fn verify(&self) -> Result<(), MapError> {
        if self.is_empty() {
            return Err(MapError::Empty);
        }
        self.verify_checksums()?;
        self.verify_index()?;
        self.verify_visibility()?;
        self.verify_free_space()
    }

    /// The free-space map (which space the mapping cameras saw to be empty), or `None` if the
    /// file has none (maps written before it existed, or without observations).
    pub fn free_space(&self) -> Option<FreeSpace<'_>> {
        let params = self.free_space_params?;
        let (_, range) = self.layout.free_space.as_ref()?;
        let voxels: &[FreeSpaceVoxel] = view(self.data.as_ref(), range);
        Some(FreeSpace::new(params, voxels))
    }

    /// WGS84 origin of the local ENU frame of the positions.
    pub fn origin(&self) -> Geodetic {
        let o = &self.header.origin;
        Geodetic {
            lat_deg: o.lat_deg,
            lon_deg: o.lon_deg,
            h_ellipsoid_m: o.h_ellipsoid_m,
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.header.point_count as usize
    }

    /// Whether the map holds no point.
    pub fn is_empty(&self) -> bool {
        self.header.point_count == 0
    }

    /// Position of point i, ENU metres relative to [`Map::origin`].
    pub fn positions_enu_m(&self) -> &[[f32; 3]] {
        view(self.data.as_ref(), &self.layout.positions)
    }

    /// Representative SIFT descriptor of point i (the medoid of its track), 16-byte aligned.
    pub fn descriptors(&self) -> &[[u8; 128]] {
        view(self.data.as_ref(), &self.layout.descriptors)
    }

    /// View cone, distance range, track length and reprojection error of point i.
    pub fn visibility(&self) -> &[PointVisibility] {
        view(self.data.as_ref(), &self.layout.visibility)
    }

    /// COLMAP `POINT3D_ID` of point i (points are ordered by voxel, not by id).
    pub fn point_ids(&self) -> &[u64] {
        view(self.data.as_ref(), &self.layout.point_ids)
    }

    /// The voxel table of the spatial index, sorted by Morton code.
    pub fn voxels(&self) -> &[VoxelEntry] {
        view(self.data.as_ref(), &self.layout.voxels)
    }

    /// The voxel grid of the spatial index.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The cameras (intrinsics) of the source model, in header order.
    pub fn cameras(&self) -> Vec<Camera> {
        self.cameras.clone()
    }

    /// The cameras as stored (with their COLMAP ids).
    pub fn camera_records(&self) -> &[CameraRecord] {
        &self.header.cameras
    }

    /// Bounding box of the points, ENU metres: (min, max).
    pub fn bounds_enu_m(&self) -> ([f32; 3], [f32; 3]) {
        (self.header.bounds_min_enu_m, self.header.bounds_max_enu_m)
    }

    /// Format version of the file.
    pub fn format_version(&self) -> u32 {
        self.format_version
    }

    /// The `created_by` text of the header.
    pub fn created_by(&self) -> &str {
        &self.header.created_by
    }

    /// The section table.
    pub fn sections(&self) -> Vec<SectionInfo> {
        self.header
            .sections
            .iter()
            .map(|s| SectionInfo {
                name: section_name(s.kind),
                entry: *s,
            })
            .collect()
    }

    /// Point index ranges of the voxels that may intersect `frustum` (a conservative test: no
    /// point inside the frustum is left out; points near it may be included). Ranges are
    /// ascending, disjoint, and adjacent ranges are merged. Only voxels whose octree cell
    /// intersects the frustum are visited.
    pub fn query_frustum(&self, frustum: &Frustum) -> FrustumQuery<'_> {
        FrustumQuery::new(
            self.voxels(),
            self.grid,
            frustum.clone(),
            self.header.point_count,
        )
    }
}
