//! Error type of the crate.

use thiserror::Error;

/// Errors of `mapdelta-geom`: invalid inputs to constructors (never panics).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GeomError {
    /// A COLMAP camera model id outside 0..=10.
    #[error("unknown COLMAP camera model id {id} (valid ids are 0..=10)")]
    UnknownCameraModelId {
        /// The id that was given.
        id: i32,
    },
    /// A COLMAP camera model name that is not one of the 11 COLMAP 3.8 models.
    #[error("unknown COLMAP camera model name {name:?}")]
    UnknownCameraModelName {
        /// The name that was given.
        name: String,
    },
    /// The parameter vector does not have the model's length.
    #[error("camera model {model} takes {expected} parameters ({order}), got {got}")]
    WrongParamCount {
        /// Model name.
        model: &'static str,
        /// Expected number of parameters.
        expected: usize,
        /// Number given.
        got: usize,
        /// COLMAP's parameter order for the model.
        order: &'static str,
    },
    /// A camera parameter is NaN or infinite.
    #[error("camera model {model}: parameter {index} ({name}) is not finite: {value}")]
    NonFiniteParam {
        /// Model name.
        model: &'static str,
        /// Index in the parameter vector.
        index: usize,
        /// Parameter name in COLMAP's order.
        name: &'static str,
        /// The value.
        value: f64,
    },
    /// A focal length is zero or negative.
    #[error(
        "camera model {model}: focal length parameter {index} ({name}) must be > 0, got {value}"
    )]
    NonPositiveFocalLength {
        /// Model name.
        model: &'static str,
        /// Index in the parameter vector.
        index: usize,
        /// Parameter name.
        name: &'static str,
        /// The value.
        value: f64,
    },
    /// Image width or height is zero.
    #[error("camera image size must be non-zero, got {width_px} x {height_px} px")]
    EmptyImage {
        /// Width in pixels.
        width_px: u32,
        /// Height in pixels.
        height_px: u32,
    },
    /// A quaternion with a non-finite component or (near) zero norm.
    #[error("invalid quaternion (w, x, y, z) = {wxyz:?}: {reason}")]
    InvalidQuaternion {
        /// The components as given.
        wxyz: [f64; 4],
        /// Why it was rejected.
        reason: &'static str,
    },
    /// A 3x3 matrix that is not a rotation (not orthonormal within tolerance, or a reflection).
    #[error(
        "{what} is not a rotation matrix: max |R^T R - I| = {orthonormality_error:e}, det = {det}"
    )]
    NotARotation {
        /// What the matrix is.
        what: &'static str,
        /// Largest entry of `|R^T R - I|`.
        orthonormality_error: f64,
        /// Determinant (must be +1).
        det: f64,
    },
    /// A translation or point with a non-finite component.
    #[error("non-finite vector {what}: {value:?}")]
    NonFiniteVector {
        /// What the vector is.
        what: &'static str,
        /// The components.
        value: [f64; 3],
    },
}
