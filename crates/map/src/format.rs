//! The on-disk layout of a map file (`.mdm`), shared by the writer and the reader.
//!
//! See `docs/formats.md` for the byte-by-byte description. In short:
//!
//! ```text
//! [preamble: 32 bytes, fixed little-endian fields]
//! [header: bincode 2 (standard config) encoding of `Header`, `header_len` bytes]
//! [zero padding up to the first section's alignment]
//! [section 0][padding][section 1][padding] ...
//! ```
//!
//! Every bulk section is a packed array of little-endian plain-old-data elements, read zero-copy.

use bytemuck::{Pod, Zeroable};
use serde::{Deserialize, Serialize};

/// First eight bytes of every map file. The high-bit first byte catches 7-bit transfers, the
/// CR LF pair catches line-ending conversion (the PNG trick).
pub const MAGIC: [u8; 8] = [0x89, b'M', b'D', b'M', b'A', b'P', b'\r', b'\n'];

/// The format version this build writes.
pub const FORMAT_VERSION: u32 = 1;
/// Oldest format version this build reads.
pub const MIN_READ_VERSION: u32 = 1;
/// Newest format version this build reads.
pub const MAX_READ_VERSION: u32 = 1;

/// Size of the fixed preamble that precedes the bincode header.
pub const PREAMBLE_LEN: usize = 32;
/// Largest header the reader accepts. Bounds the work `Map::from_bytes` does (O(1) in the
/// number of points) and the memory a hostile header can make it allocate.
pub const MAX_HEADER_LEN: usize = 1 << 20;
/// Largest number of sections the reader accepts.
pub const MAX_SECTIONS: usize = 64;
/// Largest number of cameras the reader accepts.
pub const MAX_CAMERAS: usize = 4096;
/// Largest section alignment the reader accepts (one page).
pub const MAX_ALIGNMENT: u32 = 4096;
/// Alignment the writer gives every section (a cache line; also satisfies every element type).
pub const SECTION_ALIGNMENT: u32 = 64;
/// Largest number of points a map can hold (point indices are `u32`).
pub const MAX_POINTS: u64 = u32::MAX as u64;
/// Bits per axis of a voxel coordinate in the Morton code (3 x 21 = 63 bits).
pub const MORTON_BITS_PER_AXIS: u32 = 21;
/// Largest number of voxels along one axis of the grid.
pub const MAX_GRID_DIM: u32 = 1 << MORTON_BITS_PER_AXIS;
/// Largest absolute ENU coordinate the writer accepts, metres. f32 has a spacing of 7.8 mm at
/// 100 km, still well below the triangulation error of a SIFT point (see `docs/formats.md`).
pub const MAX_ABS_COORD_M: f32 = 100_000.0;

/// Fixed little-endian preamble at byte 0 of the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Preamble {
    /// Format version (bytes 8..12).
    pub format_version: u32,
    /// Length of the bincode header that follows the preamble (bytes 12..16).
    pub header_len: u32,
    /// CRC-32 (IEEE) of the header bytes (bytes 16..20).
    pub header_crc32: u32,
    /// Feature flags, 0 in version 1 (bytes 20..24).
    pub flags: u32,
    /// Total file length in bytes (bytes 24..32); detects truncation and appended bytes at open.
    pub file_len: u64,
}

impl Preamble {
    /// Encodes the preamble (magic included) into its 32 bytes.
    pub fn to_bytes(&self) -> [u8; PREAMBLE_LEN] {
        let mut out = [0u8; PREAMBLE_LEN];
        out[0..8].copy_from_slice(&MAGIC);
        out[8..12].copy_from_slice(&self.format_version.to_le_bytes());
        out[12..16].copy_from_slice(&self.header_len.to_le_bytes());
        out[16..20].copy_from_slice(&self.header_crc32.to_le_bytes());
        out[20..24].copy_from_slice(&self.flags.to_le_bytes());
        out[24..32].copy_from_slice(&self.file_len.to_le_bytes());
        out
    }

    /// Decodes the fields after the magic. The caller has checked the magic.
    pub fn from_bytes(bytes: &[u8; PREAMBLE_LEN]) -> Self {
        let u32_at =
            |i: usize| u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
        let mut len = [0u8; 8];
        len.copy_from_slice(&bytes[24..32]);
        Self {
            format_version: u32_at(8),
            header_len: u32_at(12),
            header_crc32: u32_at(16),
            flags: u32_at(20),
            file_len: u64::from_le_bytes(len),
        }
    }
}

/// WGS84 origin of the map's local East-North-Up frame, as stored in the header.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OriginRecord {
    /// Geodetic latitude, degrees.
    pub lat_deg: f64,
    /// Longitude, degrees (east positive).
    pub lon_deg: f64,
    /// Height above the WGS84 ellipsoid, metres.
    pub h_ellipsoid_m: f64,
}

/// The voxel grid of the spatial index. Voxel `(ix, iy, iz)` covers
/// `origin_enu_m + [ix, iy, iz] * voxel_size_m` to `... + voxel_size_m` on each axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridRecord {
    /// ENU position of the grid's minimum corner, metres.
    pub origin_enu_m: [f64; 3],
    /// Edge length of a voxel (cube), metres.
    pub voxel_size_m: f64,
    /// Number of voxels along East, North, Up (each 1 ..= 2^21).
    pub dims: [u32; 3],
}

/// A camera (intrinsics) as stored in the header, in COLMAP's terms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraRecord {
    /// COLMAP `CAMERA_ID`.
    pub camera_id: u32,
    /// COLMAP camera model id (0 = SIMPLE_PINHOLE, 2 = SIMPLE_RADIAL, ...).
    pub model_id: i32,
    /// Image width, pixels.
    pub width_px: u32,
    /// Image height, pixels.
    pub height_px: u32,
    /// Model parameters in COLMAP's order.
    pub params: Vec<f64>,
}

/// One entry of the section table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SectionEntry {
    /// What the section holds ([`SectionKind`] as a number; unknown kinds are bounds-checked,
    /// checksummed and otherwise ignored).
    pub kind: u32,
    /// Byte offset from the start of the file.
    pub offset: u64,
    /// Length in bytes (= element count x element size for known kinds).
    pub length: u64,
    /// Size of one element in bytes.
    pub element_size: u32,
    /// Alignment of `offset`, bytes (a power of two).
    pub alignment: u32,
    /// CRC-32 (IEEE, as `crc32fast` computes it) of the section's bytes.
    pub crc32: u32,
}

/// The bincode-encoded header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// WGS84 origin of the ENU frame the positions are in.
    pub origin: OriginRecord,
    /// Number of points.
    pub point_count: u64,
    /// Number of non-empty voxels (entries in the voxel table).
    pub voxel_count: u64,
    /// The voxel grid of the spatial index.
    pub grid: GridRecord,
    /// Minimum corner of the points' bounding box, ENU metres.
    pub bounds_min_enu_m: [f32; 3],
    /// Maximum corner of the points' bounding box, ENU metres.
    pub bounds_max_enu_m: [f32; 3],
    /// The cameras (intrinsics) of the source model.
    pub cameras: Vec<CameraRecord>,
    /// The section table.
    pub sections: Vec<SectionEntry>,
    /// Free text naming the program that wrote the file (e.g. `mapdelta-map 0.1.0`).
    pub created_by: String,
}

/// The kinds of section a version-1 map holds. The first five are required, each exactly once;
/// the two free-space kinds are optional (both or neither, see [`SectionKind::required`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SectionKind {
    /// `[f32; 3]` per point: ENU position, metres.
    Positions,
    /// `[u8; 128]` per point: representative (medoid) SIFT descriptor.
    Descriptors,
    /// [`PointVisibility`] per point.
    Visibility,
    /// `u64` per point: COLMAP `POINT3D_ID`.
    PointIds,
    /// [`VoxelEntry`] per non-empty voxel, sorted by Morton code.
    Voxels,
    /// One [`FreeSpaceParams`]: grid and model of the free-space map.
    FreeSpaceParams,
    /// [`FreeSpaceVoxel`] per observed voxel of the free-space map, sorted by Morton code.
    FreeSpace,
}

impl SectionKind {
    /// All kinds, in file order.
    pub const ALL: [SectionKind; 7] = [
        SectionKind::Positions,
        SectionKind::Descriptors,
        SectionKind::Visibility,
        SectionKind::PointIds,
        SectionKind::Voxels,
        SectionKind::FreeSpaceParams,
        SectionKind::FreeSpace,
    ];

    /// Whether every map must hold the section. The free-space sections are optional: maps
    /// written before they existed (or without observations) have neither, and readers that
    /// predate them skip them as unknown kinds.
    pub fn required(self) -> bool {
        !matches!(self, SectionKind::FreeSpaceParams | SectionKind::FreeSpace)
    }

    /// The number stored in [`SectionEntry::kind`].
    pub fn id(self) -> u32 {
        match self {
            SectionKind::Positions => 1,
            SectionKind::Descriptors => 2,
            SectionKind::Visibility => 3,
            SectionKind::PointIds => 4,
            SectionKind::Voxels => 5,
            SectionKind::FreeSpaceParams => 6,
            SectionKind::FreeSpace => 7,
        }
    }

    /// The kind for a stored number, `None` for kinds this build does not know.
    pub fn from_id(id: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.id() == id)
    }

    /// Short name used in messages and `inspect`.
    pub fn name(self) -> &'static str {
        match self {
            SectionKind::Positions => "positions",
            SectionKind::Descriptors => "descriptors",
            SectionKind::Visibility => "visibility",
            SectionKind::PointIds => "point_ids",
            SectionKind::Voxels => "voxels",
            SectionKind::FreeSpaceParams => "free_space_params",
            SectionKind::FreeSpace => "free_space",
        }
    }

    /// Size of one element in bytes.
    pub fn element_size(self) -> u32 {
        match self {
            SectionKind::Positions => 12,
            SectionKind::Descriptors => 128,
            SectionKind::Visibility => std::mem::size_of::<PointVisibility>() as u32,
            SectionKind::PointIds => 8,
            SectionKind::Voxels => std::mem::size_of::<VoxelEntry>() as u32,
            SectionKind::FreeSpaceParams => std::mem::size_of::<FreeSpaceParams>() as u32,
            SectionKind::FreeSpace => std::mem::size_of::<FreeSpaceVoxel>() as u32,
        }
    }

    /// Smallest alignment the section's offset must have.
    pub fn min_alignment(self) -> u32 {
        match self {
            SectionKind::Positions => 4,
            SectionKind::Descriptors => 16,
            SectionKind::Visibility => 4,
            SectionKind::PointIds => 8,
            SectionKind::Voxels => 8,
            SectionKind::FreeSpaceParams => 8,
            SectionKind::FreeSpace => 4,
        }
    }

    /// Whether the section has one element per point (otherwise one per voxel, or for the
    /// free-space kinds a count of their own).
    pub fn per_point(self) -> bool {
        matches!(
            self,
            SectionKind::Positions
                | SectionKind::Descriptors
                | SectionKind::Visibility
                | SectionKind::PointIds
        )
    }
}

impl std::fmt::Display for SectionKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What visibility prediction needs to know about a point: from where it was seen.
///
/// 32 bytes, `repr(C)`, no padding, little-endian on disk.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct PointVisibility {
    /// Mean unit direction from the point towards the cameras that observed it, ENU.
    pub mean_view_dir_enu: [f32; 3],
    /// Cosine of the largest angle between `mean_view_dir_enu` and the direction to any
    /// observing camera (1 = all cameras on one ray, -1 = seen from everywhere).
    pub cos_max_view_angle: f32,
    /// Smallest distance from the point to an observing camera centre, metres.
    pub min_distance_m: f32,
    /// Largest distance from the point to an observing camera centre, metres.
    pub max_distance_m: f32,
    /// COLMAP's mean reprojection error of the point, pixels.
    pub reproj_error_px: f32,
    /// Number of observations in the point's track (saturates at 65535).
    pub track_len: u16,
    /// Zero in format version 1 (reserved for the count of extra per-view descriptors).
    pub reserved: u16,
}

impl PointVisibility {
    /// `Ok(())` when every value is usable: finite, the mean view direction a unit vector
    /// (within 1 %), the cone cosine in [-1, 1], and 0 <= min distance <= max distance.
    pub fn check(&self) -> Result<(), String> {
        let floats = [
            self.mean_view_dir_enu[0],
            self.mean_view_dir_enu[1],
            self.mean_view_dir_enu[2],
            self.cos_max_view_angle,
            self.min_distance_m,
            self.max_distance_m,
            self.reproj_error_px,
        ];
        if !floats.iter().all(|f| f.is_finite()) {
            return Err(format!("visibility {self:?} holds a non-finite value"));
        }
        let d = self.mean_view_dir_enu;
        let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if !(0.99..=1.01).contains(&norm) {
            return Err(format!(
                "mean view direction {d:?} has length {norm}, not 1"
            ));
        }
        if !(-1.0..=1.0).contains(&self.cos_max_view_angle) {
            return Err(format!(
                "view cone cosine {} is outside [-1, 1]",
                self.cos_max_view_angle
            ));
        }
        if !(self.min_distance_m >= 0.0 && self.min_distance_m <= self.max_distance_m) {
            return Err(format!(
                "distance range {}..{} m is not 0 <= min <= max",
                self.min_distance_m, self.max_distance_m
            ));
        }
        if self.reproj_error_px < 0.0 {
            return Err(format!(
                "reprojection error {} px is negative",
                self.reproj_error_px
            ));
        }
        Ok(())
    }
}

/// One non-empty voxel of the spatial index: its Morton code and its points
/// `first_point .. first_point + point_count`. Entries are sorted by `morton` and their point
/// ranges are contiguous and cover `0 .. point_count` in order.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
pub struct VoxelEntry {
    /// Morton code of the voxel coordinates (21 bits per axis, x in the lowest bit).
    pub morton: u64,
    /// Index of the voxel's first point.
    pub first_point: u32,
    /// Number of points in the voxel (at least 1).
    pub point_count: u32,
}

/// Largest number of voxels along one axis of the free-space grid (16 bits per axis, so a
/// Morton code fits the 48 bits of [`FreeSpaceVoxel`]).
pub const FREE_SPACE_MAX_DIM: u32 = 1 << 16;
/// Log-odds per unit of [`FreeSpaceVoxel::log_odds_milli`]: stored values are thousandths.
pub const FREE_SPACE_LOG_ODDS_QUANTUM: f32 = 0.001;

/// Grid and sensor model of the free-space map (section `free_space_params`, one element).
///
/// The free-space grid is independent of the spatial index's grid: voxel `(ix, iy, iz)`
/// covers `origin_enu_m + [ix, iy, iz] * voxel_size_m` to `... + voxel_size_m` on each axis.
/// 104 bytes, `repr(C)`, no padding, little-endian on disk.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct FreeSpaceParams {
    /// ENU position of the grid's minimum corner, metres.
    pub origin_enu_m: [f64; 3],
    /// Edge length of a voxel (cube), metres.
    pub voxel_size_m: f64,
    /// Distance before each map point at which its observation ray stopped clearing space,
    /// metres.
    pub surface_margin_m: f64,
    /// Number of entries of the `free_space` section (voxels touched by at least one ray).
    pub voxel_count: u64,
    /// Entries classified [`crate::Occupancy::Free`].
    pub free_count: u64,
    /// Entries classified [`crate::Occupancy::Occupied`].
    pub occupied_count: u64,
    /// Observation rays (camera centre -> map point) integrated.
    pub ray_count: u64,
    /// Number of voxels along East, North, Up (each 1 ..= 2^16).
    pub dims: [u32; 3],
    /// Log-odds added to the voxel holding a map point per observing image.
    pub log_odds_hit: f32,
    /// Log-odds added (a negative number) to a voxel a ray crosses, per image.
    pub log_odds_miss: f32,
    /// Lower clamp of the log-odds.
    pub log_odds_min: f32,
    /// Upper clamp of the log-odds.
    pub log_odds_max: f32,
    /// Zero.
    pub reserved: u32,
}

/// One observed voxel of the free-space map: a 48-bit Morton code (16 bits per axis, x in the
/// lowest bit, split into a low `u32` and a high `u16`) and its clamped log-odds of being
/// occupied, in thousandths. Entries are sorted by strictly increasing Morton code.
/// 8 bytes, `repr(C)`, no padding.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
pub struct FreeSpaceVoxel {
    /// Bits 0..32 of the Morton code.
    pub morton_lo: u32,
    /// Bits 32..48 of the Morton code.
    pub morton_hi: u16,
    /// Log-odds of occupancy x 1000 (see [`FREE_SPACE_LOG_ODDS_QUANTUM`]).
    pub log_odds_milli: i16,
}

impl FreeSpaceVoxel {
    /// An entry for a Morton code (< 2^48; higher bits are dropped) and a stored log-odds.
    pub fn new(morton: u64, log_odds_milli: i16) -> Self {
        Self {
            morton_lo: morton as u32,
            morton_hi: (morton >> 32) as u16,
            log_odds_milli,
        }
    }

    /// The 48-bit Morton code.
    pub fn morton(&self) -> u64 {
        u64::from(self.morton_lo) | (u64::from(self.morton_hi) << 32)
    }

    /// The log-odds of occupancy.
    pub fn log_odds(&self) -> f32 {
        f32::from(self.log_odds_milli) * FREE_SPACE_LOG_ODDS_QUANTUM
    }
}

/// Spreads the low 21 bits of `v` so that bit i lands at bit 3i.
fn spread_bits(v: u32) -> u64 {
    let mut x = u64::from(v) & 0x1f_ffff;
    x = (x | (x << 32)) & 0x001f_0000_0000_ffff;
    x = (x | (x << 16)) & 0x001f_0000_ff00_00ff;
    x = (x | (x << 8)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x << 4)) & 0x10c3_0c30_c30c_30c3;
    x = (x | (x << 2)) & 0x1249_2492_4924_9249;
    x
}

/// Inverse of [`spread_bits`].
fn compact_bits(v: u64) -> u32 {
    let mut x = v & 0x1249_2492_4924_9249;
    x = (x | (x >> 2)) & 0x10c3_0c30_c30c_30c3;
    x = (x | (x >> 4)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x >> 8)) & 0x001f_0000_ff00_00ff;
    x = (x | (x >> 16)) & 0x001f_0000_0000_ffff;
    x = (x | (x >> 32)) & 0x1f_ffff;
    x as u32
}

/// Morton (Z-order) code of voxel coordinates; each coordinate must be < 2^21 (higher bits are
/// dropped).
pub fn morton_encode(ix: u32, iy: u32, iz: u32) -> u64 {
    spread_bits(ix) | (spread_bits(iy) << 1) | (spread_bits(iz) << 2)
}

/// Voxel coordinates of a Morton code.
pub fn morton_decode(code: u64) -> [u32; 3] {
    [
        compact_bits(code),
        compact_bits(code >> 1),
        compact_bits(code >> 2),
    ]
}

/// Rounds `v` up to a multiple of `align` (a power of two); `None` on overflow.
pub fn align_up(v: u64, align: u64) -> Option<u64> {
    let mask = align.checked_sub(1)?;
    v.checked_add(mask).map(|x| x & !mask)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn morton_round_trips_and_orders_bits() {
        assert_eq!(morton_encode(1, 0, 0), 1);
        assert_eq!(morton_encode(0, 1, 0), 2);
        assert_eq!(morton_encode(0, 0, 1), 4);
        assert_eq!(morton_encode(3, 0, 0), 0b1001);
        let max = MAX_GRID_DIM - 1;
        assert_eq!(morton_encode(max, max, max), (1u64 << 63) - 1);
        let mut s = 0x1234_5678_9abc_def0u64;
        for _ in 0..10_000 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let (x, y, z) = (
                (s >> 1) as u32 & max,
                (s >> 22) as u32 & max,
                (s >> 43) as u32 & max,
            );
            let c = morton_encode(x, y, z);
            assert_eq!(morton_decode(c), [x, y, z]);
            // Reference: interleave bit by bit.
            let mut r = 0u64;
            for b in 0..21 {
                r |= u64::from((x >> b) & 1) << (3 * b);
                r |= u64::from((y >> b) & 1) << (3 * b + 1);
                r |= u64::from((z >> b) & 1) << (3 * b + 2);
            }
            assert_eq!(c, r);
        }
    }

    #[test]
    fn element_sizes_match_the_types() {
        assert_eq!(std::mem::size_of::<PointVisibility>(), 32);
        assert_eq!(std::mem::size_of::<VoxelEntry>(), 16);
        assert_eq!(std::mem::size_of::<FreeSpaceParams>(), 104);
        assert_eq!(std::mem::size_of::<FreeSpaceVoxel>(), 8);
        let v = FreeSpaceVoxel::new(0xabcd_1234_5678, -2000);
        assert_eq!(v.morton(), 0xabcd_1234_5678);
        assert_eq!(v.log_odds(), -2.0);
        for k in SectionKind::ALL {
            assert_eq!(SectionKind::from_id(k.id()), Some(k));
            assert!(k.min_alignment().is_power_of_two());
            assert!(SECTION_ALIGNMENT.is_multiple_of(k.min_alignment()));
        }
        assert_eq!(SectionKind::from_id(0), None);
    }

    #[test]
    fn preamble_round_trips() {
        let p = Preamble {
            format_version: 7,
            header_len: 1234,
            header_crc32: 0xdead_beef,
            flags: 0,
            file_len: 0x0102_0304_0506_0708,
        };
        let b = p.to_bytes();
        assert_eq!(&b[0..8], &MAGIC);
        assert_eq!(b[24], 0x08, "little-endian");
        assert_eq!(Preamble::from_bytes(&b), p);
    }

    #[test]
    fn align_up_works() {
        assert_eq!(align_up(0, 64), Some(0));
        assert_eq!(align_up(1, 64), Some(64));
        assert_eq!(align_up(64, 64), Some(64));
        assert_eq!(align_up(u64::MAX, 64), None);
    }
}
