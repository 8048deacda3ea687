//! The mapdelta binary map: compiled from a COLMAP model, memory-mapped, validated, with a
//! spatial index for frustum queries.
//!
//! A map file (`.mdm`, layout in `docs/formats.md`) holds, per 3D point: its ENU position
//! (f32 metres relative to a WGS84 origin), a representative SIFT descriptor (the track's
//! medoid), its viewing cone and distance range, track length and reprojection error, and its
//! COLMAP id; plus the cameras, a voxel index, and optionally a free-space map (which space the
//! mapping cameras saw to be empty, [`Map::free_space`]). Points are stored sorted by the
//! Morton code of their voxel, so point index `i` is not the COLMAP id (see
//! [`Map::point_ids`]).
//!
//! [`Map::open`] memory-maps a file and validates its structure in O(1); every accessor is a
//! zero-copy slice into the mapping. [`Map::verify_checksums`] checks every byte.
//!
//! The file is little-endian; on a big-endian host opening fails with
//! [`MapError::UnsupportedEndianness`] instead of reading garbage.

pub mod build;
mod error;
pub mod format;
pub mod free_space;
mod index;
mod reader;
pub mod summary;
pub mod synth;
mod writer;

pub use error::MapError;
pub use format::{CameraRecord, FreeSpaceParams, FreeSpaceVoxel, PointVisibility, VoxelEntry};
pub use free_space::{
    FreeSpace, FreeSpaceOptions, FreeSpaceStats, Observations, Occupancy, SegmentOccupancy,
};
pub use index::{BoxClass, Frustum, FrustumQuery, Grid, Plane};
pub use reader::{AlignedBytes, Map, SectionInfo};
pub use writer::{
    encode_map, encode_map_to_bytes, encode_map_to_bytes_with_free_space,
    encode_map_with_free_space, write_map_file, write_map_file_with_free_space, MapInput,
    WriteOptions, WriteSummary, DEFAULT_POINTS_PER_VOXEL, MAX_ORIGIN_HEIGHT_M, MIN_ORIGIN_HEIGHT_M,
};
