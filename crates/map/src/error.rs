//! Errors of the map crate.

use std::path::PathBuf;

/// Everything that can go wrong opening, validating, querying or writing a map.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// The map holds no point: every frame would look unchanged.
    #[error("the map holds no point: it cannot tell what changed")]
    Empty,
    /// The path is not a readable regular file (a FIFO or device is refused, never waited
    /// on); the error names the file.
    #[error(transparent)]
    File(#[from] mapdelta_files::FileError),
    /// The file could not be opened, read, mapped or written.
    #[error("{path}: {action}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What was being done (`open`, `mmap`, `write`, ...).
        action: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The buffer ends before a structure that must be there.
    #[error("map is truncated: {what} needs bytes {needed_from}..{needed_to}, but the data is {len} bytes long")]
    Truncated {
        /// The structure (`preamble`, `header`, section name).
        what: String,
        /// First byte needed.
        needed_from: u64,
        /// One past the last byte needed.
        needed_to: u64,
        /// Actual length of the data.
        len: u64,
    },
    /// The file length recorded in the preamble differs from the data length.
    #[error("map length mismatch: the preamble (bytes 24..32) records {recorded} bytes, the data is {actual} bytes (truncated or appended to)")]
    LengthMismatch {
        /// Length written in the preamble.
        recorded: u64,
        /// Length of the data.
        actual: u64,
    },
    /// The first eight bytes are not the map magic.
    #[error("not a mapdelta map: bytes 0..8 are {found:02x?}, expected {expected:02x?}")]
    BadMagic {
        /// Bytes found.
        found: [u8; 8],
        /// The magic.
        expected: [u8; 8],
    },
    /// The format version is outside the range this build reads.
    #[error("unsupported map format version {found} (bytes 8..12); this build reads versions {min}..={max}")]
    UnsupportedVersion {
        /// Version in the file.
        found: u32,
        /// Oldest readable version.
        min: u32,
        /// Newest readable version.
        max: u32,
    },
    /// The preamble's flags field holds bits this build does not know.
    #[error("unsupported map flags {flags:#x} (bytes 20..24)")]
    UnsupportedFlags {
        /// Flags found.
        flags: u32,
    },
    /// The header length is above the limit.
    #[error("map header length {len} (bytes 12..16) exceeds the limit of {max} bytes")]
    HeaderTooLarge {
        /// Length recorded.
        len: u64,
        /// The limit.
        max: u64,
    },
    /// The header bytes do not match their checksum.
    #[error("map header (bytes {offset}..{end}) checksum mismatch: stored {expected:#010x}, computed {got:#010x}")]
    HeaderChecksum {
        /// First header byte.
        offset: u64,
        /// One past the last header byte.
        end: u64,
        /// CRC stored in the preamble.
        expected: u32,
        /// CRC of the bytes.
        got: u32,
    },
    /// The header bytes are not a valid bincode `Header`.
    #[error("cannot decode map header (bytes {offset}..{end}): {message}")]
    HeaderDecode {
        /// First header byte.
        offset: u64,
        /// One past the last header byte.
        end: u64,
        /// The decoder's message.
        message: String,
    },
    /// A header field has an impossible value.
    #[error("invalid map header field `{field}`: {message}")]
    InvalidHeader {
        /// The field.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// A section table entry is inconsistent.
    #[error(
        "invalid section {section} (table entry {index}, bytes {offset}..+{length}): {message}"
    )]
    InvalidSection {
        /// Section name (or `kind N` for unknown kinds).
        section: String,
        /// Index in the section table.
        index: usize,
        /// Offset recorded.
        offset: u64,
        /// Length recorded.
        length: u64,
        /// What is wrong.
        message: String,
    },
    /// A required section is missing.
    #[error("map has no {section} section")]
    MissingSection {
        /// Section name.
        section: &'static str,
    },
    /// Two sections overlap.
    #[error("sections {first} (bytes {first_offset}..{first_end}) and {second} (from byte {second_offset}) overlap")]
    OverlappingSections {
        /// Name of the earlier section.
        first: String,
        /// Its first byte.
        first_offset: u64,
        /// One past its last byte.
        first_end: u64,
        /// Name of the later section.
        second: String,
        /// Its first byte.
        second_offset: u64,
    },
    /// A section's bytes do not match their checksum.
    #[error("section {section} (bytes {offset}..{end}) checksum mismatch: stored {expected:#010x}, computed {got:#010x}")]
    ChecksumMismatch {
        /// Section name.
        section: String,
        /// First byte.
        offset: u64,
        /// One past the last byte.
        end: u64,
        /// CRC stored in the header.
        expected: u32,
        /// CRC of the bytes.
        got: u32,
    },
    /// A section's address in memory is not aligned for its element type.
    #[error("section {section} at byte {offset} is at address {address:#x}, not aligned to {alignment} bytes (hold the map in a page-aligned mapping or an `AlignedBytes`)")]
    Misaligned {
        /// Section name.
        section: &'static str,
        /// Offset in the file.
        offset: u64,
        /// Address in memory.
        address: usize,
        /// Required alignment.
        alignment: usize,
    },
    /// The host is big-endian; map files are little-endian.
    #[error(
        "this host is big-endian; mapdelta map files are little-endian and are not byte-swapped"
    )]
    UnsupportedEndianness,
    /// A header camera is not a valid camera.
    #[error("camera {camera_id} in the map header: {message}")]
    InvalidCamera {
        /// COLMAP camera id.
        camera_id: u32,
        /// What is wrong.
        message: String,
    },
    /// The spatial index contradicts itself or the points (found by [`crate::Map::verify_index`]).
    #[error("spatial index, voxel table entry {entry}: {message}")]
    InvalidIndex {
        /// Index in the voxel table.
        entry: usize,
        /// What is wrong.
        message: String,
    },
    /// The free-space map contradicts itself (found by [`crate::Map::verify_free_space`]).
    #[error("section free_space, entry {entry}: {message}")]
    InvalidFreeSpace {
        /// Index in the free_space section.
        entry: usize,
        /// What is wrong.
        message: String,
    },
    /// Input given to the writer is invalid.
    #[error("map input, point {index} (COLMAP id {point_id}): {message}")]
    InvalidPoint {
        /// Index in the input arrays.
        index: usize,
        /// COLMAP `POINT3D_ID`.
        point_id: u64,
        /// What is wrong.
        message: String,
    },
    /// Writer input arrays disagree in length, or other input-wide problem.
    #[error("map input: {message}")]
    InvalidInput {
        /// What is wrong.
        message: String,
    },
    /// A frustum could not be built.
    #[error("frustum: {message}")]
    InvalidFrustum {
        /// What is wrong.
        message: String,
    },
}
