//! Error types of the COLMAP readers, writers and database access.

use std::fmt;
use std::path::PathBuf;

/// Where in a model file a problem was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Location {
    /// 1-based line number in a TXT file.
    Line {
        /// Line number, counting from 1.
        line: usize,
    },
    /// Byte offset from the start of a BIN file.
    ByteOffset {
        /// Offset in bytes.
        offset: u64,
    },
    /// The file as a whole (a check over all records).
    File,
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Line { line } => write!(f, "line {line}"),
            Location::ByteOffset { offset } => write!(f, "byte offset {offset}"),
            Location::File => write!(f, "whole file"),
        }
    }
}

/// A model that parsed but whose parts do not fit together. Every variant names the ids
/// involved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    /// An image refers to a camera that is not in the model.
    #[error("image {image_id} uses camera {camera_id}, which is not in the model")]
    ImageMissingCamera {
        /// The image.
        image_id: u32,
        /// The camera it names.
        camera_id: u32,
    },
    /// A track element names an image that is not in the model.
    #[error("point {point3d_id}: track element {element} names image {image_id}, which is not in the model")]
    TrackMissingImage {
        /// The 3D point.
        point3d_id: u64,
        /// Index of the element in the point's track.
        element: usize,
        /// The image it names.
        image_id: u32,
    },
    /// A track element names a keypoint beyond the image's keypoint count.
    #[error("point {point3d_id}: track element {element} names keypoint {point2d_idx} of image {image_id}, which has only {num_points2d} keypoints")]
    TrackPoint2DOutOfRange {
        /// The 3D point.
        point3d_id: u64,
        /// Index of the element in the point's track.
        element: usize,
        /// The image.
        image_id: u32,
        /// The keypoint index named by the track.
        point2d_idx: u32,
        /// Number of keypoints (POINTS2D) of the image.
        num_points2d: usize,
    },
    /// A track element names a keypoint that, according to the image, observes another point
    /// (or none).
    #[error("point {point3d_id}: track element {element} names keypoint {point2d_idx} of image {image_id}, but the image says that keypoint observes {observed:?}")]
    TrackObservationMismatch {
        /// The 3D point.
        point3d_id: u64,
        /// Index of the element in the point's track.
        element: usize,
        /// The image.
        image_id: u32,
        /// The keypoint index.
        point2d_idx: u32,
        /// The 3D point id the image stores for that keypoint.
        observed: Option<u64>,
    },
    /// A track lists the same observation twice.
    #[error("point {point3d_id}: track lists keypoint {point2d_idx} of image {image_id} twice")]
    DuplicateTrackElement {
        /// The 3D point.
        point3d_id: u64,
        /// The image.
        image_id: u32,
        /// The keypoint index.
        point2d_idx: u32,
    },
    /// An image keypoint observes a 3D point that is not in the model.
    #[error("keypoint {point2d_idx} of image {image_id} observes point {point3d_id}, which is not in the model")]
    Point2DMissingPoint3D {
        /// The image.
        image_id: u32,
        /// The keypoint index.
        point2d_idx: u32,
        /// The 3D point it names.
        point3d_id: u64,
    },
    /// An image keypoint observes a 3D point whose track does not list that keypoint.
    #[error("keypoint {point2d_idx} of image {image_id} observes point {point3d_id}, whose track does not list it")]
    Point2DNotInTrack {
        /// The image.
        image_id: u32,
        /// The keypoint index.
        point2d_idx: u32,
        /// The 3D point it names.
        point3d_id: u64,
    },
    /// The number of track elements differs from the number of keypoints observing a point.
    #[error("{track_elements} track elements but {observing_keypoints} keypoints observe a point")]
    ObservationCount {
        /// Sum of all track lengths.
        track_elements: usize,
        /// Keypoints with a `POINT3D_ID`.
        observing_keypoints: usize,
    },
    /// A floating-point value is NaN or infinite.
    #[error("{what} is not finite ({value})")]
    NonFinite {
        /// Which value (e.g. `point 7 xyz`).
        what: String,
        /// The value.
        value: f64,
    },
    /// A camera declares a model id COLMAP does not define.
    #[error("camera {camera_id}: unknown camera model id {model_id}")]
    UnknownCameraModel {
        /// The camera.
        camera_id: u32,
        /// The model id.
        model_id: i32,
    },
    /// A camera has the wrong number of parameters for its model.
    #[error("camera {camera_id}: model {model} takes {expected} parameters, found {found}")]
    ParamCount {
        /// The camera.
        camera_id: u32,
        /// Model name.
        model: &'static str,
        /// Parameters the model takes.
        expected: usize,
        /// Parameters found.
        found: usize,
    },
    /// A map key differs from the id stored in its value.
    #[error("{kind} stored under key {key} has id {id}")]
    KeyMismatch {
        /// `camera`, `image` or `point3D`.
        kind: &'static str,
        /// The map key.
        key: u64,
        /// The id inside the value.
        id: u64,
    },
}

/// Every error of this crate. Each variant names the file (or database) and the place in it:
/// line and field for TXT, byte offset for BIN, table and row (image_id) for the database.
#[derive(Debug, thiserror::Error)]
pub enum ColmapError {
    /// The file could not be opened, read or written.
    #[error("{}: {source}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A directory holds neither a BIN nor a TXT model.
    #[error("{}: no COLMAP model here (expected cameras/images/points3D as .bin or .txt)", .dir.display())]
    NoModel {
        /// The directory.
        dir: PathBuf,
    },
    /// A TXT file is not valid UTF-8.
    #[error("{}: line {line}: not valid UTF-8", .path.display())]
    NotUtf8 {
        /// The file.
        path: PathBuf,
        /// Line of the first invalid byte.
        line: usize,
    },
    /// A TXT line has the wrong number of fields.
    #[error("{}: line {line}: {record}: expected {expected} fields, found {found}", .path.display())]
    FieldCount {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What the line describes (`camera`, `image`, `POINTS2D`, `point3D`).
        record: &'static str,
        /// The expected count, in words (e.g. `8 + 2 per track element`).
        expected: &'static str,
        /// Fields found.
        found: usize,
    },
    /// A TXT field does not parse or has a bad value.
    #[error("{}: line {line}: field {field}: {value:?}: {reason}", .path.display())]
    Field {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// Field name as in COLMAP's header comments (e.g. `POINT3D_ID`, `TRACK[3].IMAGE_ID`).
        field: String,
        /// The text of the field.
        value: String,
        /// Why it was rejected.
        reason: String,
    },
    /// An image header line in `images.txt` without the POINTS2D line after it.
    #[error("{}: line {line}: image {image_id}: the POINTS2D line is missing (file truncated?)", .path.display())]
    MissingPoints2DLine {
        /// The file.
        path: PathBuf,
        /// Line of the image header.
        line: usize,
        /// The image.
        image_id: u32,
    },
    /// A BIN file ends inside a record.
    #[error("{}: byte offset {offset}: {what}: need {needed} bytes, only {available} left (file truncated?)", .path.display())]
    Truncated {
        /// The file.
        path: PathBuf,
        /// Offset where the value starts.
        offset: u64,
        /// The value being read.
        what: &'static str,
        /// Bytes needed.
        needed: u64,
        /// Bytes left in the file.
        available: u64,
    },
    /// A BIN count cannot be right: its records would not fit in the rest of the file.
    #[error("{}: byte offset {offset}: {count} {what} need at least {needed} bytes, only {available} left", .path.display())]
    CountTooLarge {
        /// The file.
        path: PathBuf,
        /// Offset of the count.
        offset: u64,
        /// What is counted.
        what: &'static str,
        /// The count read.
        count: u64,
        /// Minimum bytes those records take (saturated at `u64::MAX`).
        needed: u64,
        /// Bytes left after the count.
        available: u64,
    },
    /// A BIN value is out of its domain.
    #[error("{}: byte offset {offset}: {what}: {reason}", .path.display())]
    BinaryValue {
        /// The file.
        path: PathBuf,
        /// Offset of the value.
        offset: u64,
        /// The value.
        what: &'static str,
        /// Why it was rejected.
        reason: String,
    },
    /// A BIN file continues after its last record (its count is too small, or it is not a
    /// COLMAP file).
    #[error("{}: byte offset {offset}: {trailing} bytes after the last record", .path.display())]
    TrailingBytes {
        /// The file.
        path: PathBuf,
        /// End of the last record.
        offset: u64,
        /// Bytes after it.
        trailing: u64,
    },
    /// A camera model name or id COLMAP does not define.
    #[error("{}: {at}: unknown camera model {model}", .path.display())]
    UnknownCameraModel {
        /// The file.
        path: PathBuf,
        /// Where.
        at: Location,
        /// The name or id found.
        model: String,
    },
    /// A camera line with the wrong number of parameters for its model.
    #[error("{}: {at}: camera {camera_id}: model {model} takes {expected} parameters, found {found}", .path.display())]
    ParamCount {
        /// The file.
        path: PathBuf,
        /// Where.
        at: Location,
        /// The camera.
        camera_id: u32,
        /// Model name.
        model: &'static str,
        /// Parameters the model takes.
        expected: usize,
        /// Parameters found.
        found: usize,
    },
    /// The same id appears twice in one file.
    #[error("{}: {at}: duplicate {kind} id {id}", .path.display())]
    DuplicateId {
        /// The file.
        path: PathBuf,
        /// Where the second one starts.
        at: Location,
        /// `camera`, `image` or `point3D`.
        kind: &'static str,
        /// The id.
        id: u64,
    },
    /// Records that parse but contradict each other (see [`ModelError`]).
    #[error("{}: {at}: {source}", .path.display())]
    Inconsistent {
        /// The file whose record fails the check.
        path: PathBuf,
        /// Where.
        at: Location,
        /// What does not fit.
        #[source]
        source: ModelError,
    },
    /// A model cannot be written in the requested format.
    #[error("{}: cannot write: {reason}", .path.display())]
    CannotWrite {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// SQLite failed (cannot open, not a database, missing table or column, wrong column type).
    #[error("{}: table {table}: {source}", .path.display())]
    Sqlite {
        /// The database file.
        path: PathBuf,
        /// The table being read (`sqlite_master` when opening).
        table: &'static str,
        /// The underlying error.
        #[source]
        source: rusqlite::Error,
    },
    /// No row for this image in a table.
    #[error("{}: table {table}: no row with image_id {image_id}", .path.display())]
    DbMissingRow {
        /// The database file.
        path: PathBuf,
        /// The table.
        table: &'static str,
        /// The image.
        image_id: u32,
    },
    /// A database value is out of its domain.
    #[error("{}: table {table}, row id {row_id}: column {column}: {reason}", .path.display())]
    DbValue {
        /// The database file.
        path: PathBuf,
        /// The table.
        table: &'static str,
        /// The row's primary key (`camera_id` or `image_id`).
        row_id: i64,
        /// The column.
        column: &'static str,
        /// Why it was rejected.
        reason: String,
    },
    /// A blob's length is not rows × cols × element size.
    #[error("{}: table {table}, row id {row_id}: blob {column} has {got} bytes, expected {expected} ({rows} rows x {cols} cols x {elem_size} bytes)", .path.display())]
    DbBlobSize {
        /// The database file.
        path: PathBuf,
        /// The table.
        table: &'static str,
        /// The row's primary key (`camera_id` or `image_id`).
        row_id: i64,
        /// The blob column.
        column: &'static str,
        /// `rows` column (or parameter count).
        rows: i64,
        /// `cols` column (1 for camera params).
        cols: i64,
        /// Size of one element in bytes.
        elem_size: usize,
        /// Expected length (saturated at `u64::MAX`).
        expected: u64,
        /// Actual length.
        got: usize,
    },
    /// The database does not belong to the model (names, keypoint counts, track indices).
    #[error("{}: table {table}, image_id {image_id}: {reason}", .path.display())]
    DbModelMismatch {
        /// The database file.
        path: PathBuf,
        /// The table.
        table: &'static str,
        /// The image.
        image_id: u32,
        /// What differs.
        reason: String,
    },
}

/// Result type of this crate.
pub type Result<T, E = ColmapError> = std::result::Result<T, E>;
