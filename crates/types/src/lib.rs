//! Shared value types: what one stage hands to the next.
//!
//! - [`Keypoint`] and [`Descriptor`]: SIFT emits them, detection and change take them;
//! - [`PixelBox`]: an axis-aligned box in image pixels, finite and not inverted by construction,
//!   with the one [`PixelBox::iou`] of the workspace;
//! - [`PoseUncertainty`]: the navigation system's 1-σ on the camera pose;
//! - [`Stage`] and [`StageTimes`]: per-frame stage durations, filled by detection and the
//!   pipeline alike.

mod pixel_box;
mod pose;
mod stage;

pub use pixel_box::{BoxError, PixelBox};
pub use pose::PoseUncertainty;
pub use stage::{micros, Stage, StageTimes};

/// Length of a SIFT descriptor, bytes.
pub const DESCRIPTOR_LEN: usize = 128;

/// A SIFT descriptor: 128 unsigned bytes, COLMAP's layout and scaling (Lowe's bin order).
pub type Descriptor = [u8; DESCRIPTOR_LEN];

/// A keypoint in COLMAP's convention: pixel coordinates with the origin at the top-left image
/// corner (centre of the first pixel at (0.5, 0.5)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Column, pixels.
    pub x_px: f32,
    /// Row, pixels.
    pub y_px: f32,
    /// Scale (SIFT sigma as COLMAP reports it, `sqrt(|det A|)` of the affine shape), pixels.
    pub scale_px: f32,
    /// Orientation, radians (angle of the dominant gradient, y axis down).
    pub orientation_rad: f32,
}
