//! In-memory COLMAP sparse model, as COLMAP 3.8 writes it.
//!
//! Conventions (see `docs/frames.md`): poses are world-to-camera, `x_cam = R(q) x_world + t`,
//! `q` Hamilton (w, x, y, z). Pixel coordinates have their origin at the top-left image corner,
//! the centre of the first pixel at (0.5, 0.5).

use std::collections::BTreeMap;

/// A COLMAP camera (intrinsics), `cameras.txt` / `cameras.bin`.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// COLMAP `CAMERA_ID`.
    pub camera_id: u32,
    /// COLMAP camera model id (0 = SIMPLE_PINHOLE, 1 = PINHOLE, 2 = SIMPLE_RADIAL, ...).
    pub model_id: i32,
    /// Image width in pixels.
    pub width_px: u64,
    /// Image height in pixels.
    pub height_px: u64,
    /// Model parameters in COLMAP's order for `model_id`.
    pub params: Vec<f64>,
}

/// One 2D observation of an image (`images.txt` second line / `images.bin`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point2D {
    /// Keypoint position in pixels (COLMAP convention: first pixel centre at (0.5, 0.5)).
    pub xy_px: [f64; 2],
    /// The 3D point this keypoint observes, if it was triangulated.
    pub point3d_id: Option<u64>,
}

/// A registered image with its world-to-camera pose.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// COLMAP `IMAGE_ID` (equal to the database's `image_id`).
    pub image_id: u32,
    /// Rotation world → camera as a Hamilton quaternion (w, x, y, z).
    pub q_cam_from_world_wxyz: [f64; 4],
    /// Translation world → camera in metres: `x_cam = R x_world + t`.
    pub t_cam_from_world_m: [f64; 3],
    /// The camera (intrinsics) this image was taken with.
    pub camera_id: u32,
    /// Image file name, relative to the image folder.
    pub name: String,
    /// All keypoints of the image in database order (index = `POINT2D_IDX`).
    pub points2d: Vec<Point2D>,
}

/// One element of a 3D point's track: which image saw it, and which keypoint of that image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct TrackElement {
    /// COLMAP `IMAGE_ID`.
    pub image_id: u32,
    /// Index into that image's keypoints (and rows of its `descriptors` blob).
    pub point2d_idx: u32,
}

/// A triangulated 3D point (`points3D.txt` / `points3D.bin`).
#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    /// COLMAP `POINT3D_ID`.
    pub point3d_id: u64,
    /// Position in the model's world frame, metres.
    pub xyz_world_m: [f64; 3],
    /// Colour (R, G, B).
    pub rgb: [u8; 3],
    /// Mean reprojection error in pixels.
    pub error_px: f64,
    /// The observations that triangulated this point.
    pub track: Vec<TrackElement>,
}

/// A whole sparse model. Maps are keyed by id and ordered, so two loads of the same model
/// (TXT or BIN) compare equal.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reconstruction {
    /// Cameras by `CAMERA_ID`.
    pub cameras: BTreeMap<u32, Camera>,
    /// Images by `IMAGE_ID`.
    pub images: BTreeMap<u32, Image>,
    /// 3D points by `POINT3D_ID`.
    pub points3d: BTreeMap<u64, Point3D>,
}
