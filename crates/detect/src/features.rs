//! The features seen in one frame (the input of matching).

use crate::distance::Descriptor;
use crate::error::DetectError;

/// One keypoint in pixel coordinates (COLMAP convention: origin at the top-left image corner,
/// centre of the first pixel at (0.5, 0.5)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Column, pixels.
    pub x_px: f32,
    /// Row, pixels.
    pub y_px: f32,
    /// Scale (SIFT sigma as COLMAP reports it, `sqrt(|det A|)` of the affine shape), pixels.
    pub scale_px: f32,
    /// Orientation, radians.
    pub orientation_rad: f32,
}

/// Keypoints and descriptors of a frame, index-aligned: `descriptors[i]` describes
/// `keypoints[i]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameFeatures {
    /// Keypoints.
    pub keypoints: Vec<Keypoint>,
    /// Descriptors (SIFT, 128 unsigned bytes, COLMAP's scaling).
    pub descriptors: Vec<Descriptor>,
}

impl FrameFeatures {
    /// Number of features.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// Whether there are no features.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// Checks that keypoints and descriptors are index-aligned and that the count fits `u32`.
    pub fn validate(&self) -> Result<(), DetectError> {
        if self.keypoints.len() != self.descriptors.len() {
            return Err(DetectError::FeatureCountMismatch {
                keypoints: self.keypoints.len(),
                descriptors: self.descriptors.len(),
            });
        }
        if u32::try_from(self.keypoints.len()).is_err() {
            return Err(DetectError::TooMany {
                what: "frame features",
                count: self.keypoints.len(),
            });
        }
        Ok(())
    }
}
