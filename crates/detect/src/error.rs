//! Errors of the detection core.

/// What can go wrong in projection, matching and refinement. Each variant names the offending
/// value so a log line is enough to find it.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum DetectError {
    /// A configuration value is out of its valid range.
    #[error("invalid config: {field} = {value} ({reason})")]
    InvalidConfig {
        /// Field name, e.g. `MatchConfig::ratio`.
        field: &'static str,
        /// The rejected value, formatted.
        value: String,
        /// What the valid range is.
        reason: &'static str,
    },
    /// Keypoints and descriptors of a frame are not index-aligned.
    #[error("frame features: {keypoints} keypoints but {descriptors} descriptors")]
    FeatureCountMismatch {
        /// Number of keypoints.
        keypoints: usize,
        /// Number of descriptors.
        descriptors: usize,
    },
    /// A count does not fit the `u32` indices used in results.
    #[error("too many {what}: {count} (indices are u32)")]
    TooMany {
        /// What was counted.
        what: &'static str,
        /// How many.
        count: usize,
    },
    /// A projected point refers to a map point that does not exist.
    #[error("projected point {projected_index} refers to map point {map_index}, but the map has {map_len} points")]
    MapIndexOutOfRange {
        /// Index into the projected list.
        projected_index: usize,
        /// The map index it names.
        map_index: u32,
        /// Number of map points (descriptors) given.
        map_len: usize,
    },
    /// Two projected points name the same map point (a map point may match only once).
    #[error("projected points {first} and {second} both refer to map point {map_index}")]
    DuplicateMapIndex {
        /// Map index.
        map_index: u32,
        /// First projected index naming it.
        first: usize,
        /// Second projected index naming it.
        second: usize,
    },
    /// A match refers to a feature that does not exist.
    #[error("match {match_index} refers to feature {feature_index}, but the frame has {feature_len} features")]
    FeatureIndexOutOfRange {
        /// Index into the match list.
        match_index: usize,
        /// The feature index it names.
        feature_index: u32,
        /// Number of features.
        feature_len: usize,
    },
    /// A pose or camera input is not finite.
    #[error("non-finite {what}")]
    NonFinite {
        /// What was non-finite.
        what: &'static str,
    },
    /// The view frustum could not be built (camera model cannot trace its image boundary).
    #[error("frustum: {message}")]
    Frustum {
        /// The map crate's message.
        message: String,
    },
}
