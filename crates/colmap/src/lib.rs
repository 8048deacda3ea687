//! Readers for COLMAP sparse models (TXT and BIN) and COLMAP's SQLite feature database.
//!
//! * [`read_model`] / [`read_binary_model`] / [`read_text_model`] load a sparse model into a
//!   [`Reconstruction`]; TXT and BIN of the same model load to equal values.
//! * [`Database`] reads `database.db` read-only: cameras, images, keypoints, descriptors, and
//!   the descriptors of every 3D point's track ([`Database::track_descriptors`]).
//! * [`write_binary_model`] / [`write_text_model`] write a model back (used for test fixtures).
//!
//! Every reader validates what it reads and returns a [`ColmapError`] naming the file and the
//! line (TXT), byte offset (BIN) or table and row (database); no input makes it panic, and no
//! count in a file is trusted before it is checked against the file's size.

pub mod binary;
pub mod camera_models;
pub mod database;
pub mod error;
pub mod model;
pub mod text;
mod validate;

use std::path::Path;

pub use binary::{
    encode_binary_model, parse_binary_model, read_binary_model, write_binary_model, BinaryModel,
};
pub use camera_models::{camera_model_by_id, camera_model_by_name, CameraModelInfo, CAMERA_MODELS};
pub use database::{
    Database, DbCamera, DbImage, Descriptors, Keypoints, TrackDescriptors, DESCRIPTOR_LEN,
};
pub use error::{ColmapError, Location, ModelError};
pub use model::{Camera, Image, Point2D, Point3D, Reconstruction, TrackElement};
pub use text::{encode_text_model, parse_text_model, read_text_model, write_text_model, TextModel};
pub use validate::validate_reconstruction;

/// Reads the model in `dir`: BIN if any of `cameras.bin`, `images.bin`, `points3D.bin` exists
/// (a missing one is then an error), else TXT if any `.txt` file of a model exists.
pub fn read_model(dir: &Path) -> Result<Reconstruction, ColmapError> {
    let any = |names: [&str; 3]| names.iter().any(|n| dir.join(n).exists());
    if any([
        binary::CAMERAS_BIN,
        binary::IMAGES_BIN,
        binary::POINTS3D_BIN,
    ]) {
        read_binary_model(dir)
    } else if any([text::CAMERAS_TXT, text::IMAGES_TXT, text::POINTS3D_TXT]) {
        read_text_model(dir)
    } else {
        Err(ColmapError::NoModel {
            dir: dir.to_path_buf(),
        })
    }
}
