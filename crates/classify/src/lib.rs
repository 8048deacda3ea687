//! Classify change-region crops with an ONNX image classifier (MobileNetV2 by default) on
//! `tract-onnx`, and decide whether a change is worth a map update.
//!
//! * [`ClassifierConfig`]: which model and how to feed it (input name, size, layout, channel
//!   order, scaling, labels file, expected sha256, batch sizes, threads).
//! * [`Classifier::load`]: read + sha256 check + shape checks + one optimised plan per batch size,
//!   all at start; [`Classifier::prepare_image`] / [`Classifier::prepare_region`] make model
//!   inputs exactly like the training pipeline (Pillow's antialiased bilinear, bit for bit);
//!   [`Classifier::classify`] runs a frame's crops together; [`Classifier::top_k`].
//! * [`MapUpdatePolicy`] / [`CompiledPolicy::decide`]: the map-update decision with its reason;
//!   [`ChangeTrack`] accumulates a change over frames (persistence).
//!
//! See `docs/classify.md`.

mod config;
mod error;
mod model;
mod policy;
mod preprocess;

pub use config::{
    ChannelOrder, ClassifierConfig, InputLayout, PixelScaling, DEFAULT_LABELS_FILE,
    DEFAULT_MODEL_FILE, DEFAULT_MODEL_SHA256, MAX_BATCH, MAX_INPUT_SIDE_PX, MAX_THREADS,
};
pub use error::ClassifyError;
pub use model::{Classification, Classifier, LabelScore, LoadReport};
pub use policy::{
    ChangeEvidence, ChangeTrack, CompiledPolicy, DecisionReason, GroupAction, LabelGroup,
    MapUpdateAction, MapUpdateDecision, MapUpdatePolicy, DEFAULT_POLICY_FILE,
};
pub use preprocess::{
    context_window, resample_bilinear, resize_shorter_then_centre_crop, PixelBox,
};

/// Decodes an image file (PNG or JPEG) to 8-bit RGB: a regular file and a whole image within
/// [`mapdelta_imageio::ImageLimits::DEFAULT`].
pub fn load_rgb_image(path: &std::path::Path) -> Result<image::RgbImage, ClassifyError> {
    let img = mapdelta_imageio::read_image(path, &mapdelta_imageio::ImageLimits::DEFAULT)?;
    Ok(img.to_rgb8())
}
