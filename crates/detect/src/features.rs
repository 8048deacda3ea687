//! The features seen in one frame (the input of matching).

use crate::distance::Descriptor;
use crate::error::DetectError;
pub use mapdelta_types::Keypoint;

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
