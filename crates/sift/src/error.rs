//! Errors of the SIFT extractor.

use std::path::PathBuf;

/// Everything that can go wrong while extracting or reading features.
#[derive(Debug, thiserror::Error)]
pub enum SiftError {
    /// An option is out of its valid range.
    #[error("invalid SIFT option `{name}`: {reason}")]
    InvalidOption {
        /// Option name (as in [`crate::SiftOptions`]).
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The pixel buffer does not have `width * height * channels` bytes.
    #[error("image buffer has {got} bytes, expected {expected} ({width}x{height}x{channels})")]
    BufferSize {
        /// Image width, pixels.
        width: usize,
        /// Image height, pixels.
        height: usize,
        /// Channels per pixel.
        channels: usize,
        /// Expected byte count.
        expected: usize,
        /// Actual byte count.
        got: usize,
    },
    /// The image has zero width or height.
    #[error("image is empty ({width}x{height})")]
    EmptyImage {
        /// Width, pixels.
        width: usize,
        /// Height, pixels.
        height: usize,
    },
    /// The image is larger than the extractor accepts.
    #[error("image {width}x{height} exceeds the limit of {limit} pixels per side")]
    TooLarge {
        /// Width, pixels.
        width: usize,
        /// Height, pixels.
        height: usize,
        /// Accepted maximum side, pixels.
        limit: usize,
    },
    /// The region of interest does not lie inside the image.
    #[error("region of interest {x},{y} {width}x{height} is not inside the {image_width}x{image_height} image")]
    RoiOutside {
        /// Left column, pixels.
        x: usize,
        /// Top row, pixels.
        y: usize,
        /// Width, pixels.
        width: usize,
        /// Height, pixels.
        height: usize,
        /// Image width, pixels.
        image_width: usize,
        /// Image height, pixels.
        image_height: usize,
    },
    /// The image file could not be read or is not an acceptable image (truncated, over the
    /// pixel budget, not JPEG or PNG); the error names the file.
    #[error(transparent)]
    Image(#[from] mapdelta_imageio::ReadImageError),
    /// A file could not be read or written.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// File path.
        path: PathBuf,
        /// OS error.
        #[source]
        source: std::io::Error,
    },
    /// A COLMAP text feature file is malformed.
    #[error("{path}:{line}: {reason}")]
    TextFormat {
        /// File path (or `<memory>`).
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// The thread pool could not be created.
    #[error("cannot create a thread pool of {threads} threads: {reason}")]
    ThreadPool {
        /// Requested threads.
        threads: usize,
        /// Rayon's message.
        reason: String,
    },
}
