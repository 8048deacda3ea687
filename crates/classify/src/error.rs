//! The crate's typed errors.

use std::path::PathBuf;

/// Everything that can go wrong while loading a classifier, preparing an image or running it.
///
/// Load-time variants (`Io`, `ChecksumMismatch`, `ModelParse`, `Input*`, `Output*`, `Label*`,
/// `Optimise`) are raised by [`crate::Classifier::load`], so a bad model stops the service at
/// start, not at the first frame.
#[derive(Debug, thiserror::Error)]
pub enum ClassifyError {
    /// A file could not be read.
    #[error("cannot read {what} file {path}: {source}")]
    Io {
        /// What the file is ("model", "labels", "config", "image").
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The model file's sha256 is not the one the configuration expects.
    #[error("model file {path} ({size_bytes} bytes) has sha256 {got}, the config expects {expected}: wrong or damaged file")]
    ChecksumMismatch {
        /// The model file.
        path: PathBuf,
        /// Its size.
        size_bytes: u64,
        /// Expected hex digest (lower case).
        expected: String,
        /// Digest of the file as read.
        got: String,
    },
    /// The model file is not a loadable ONNX model (truncated, corrupt, or an unsupported op).
    #[error("model file {path} ({size_bytes} bytes) is not a loadable ONNX model (truncated or corrupt?): {message}")]
    ModelParse {
        /// The model file.
        path: PathBuf,
        /// Its size.
        size_bytes: u64,
        /// tract's message, with its causes.
        message: String,
    },
    /// The model has no input of the configured name.
    #[error("model file {path}: no input named {name:?}; the model's inputs are {available:?}")]
    InputNotFound {
        /// The model file.
        path: PathBuf,
        /// The configured input name.
        name: String,
        /// The input names the model has.
        available: Vec<String>,
    },
    /// The model's input has another rank, type or shape than the configuration says.
    #[error("model file {path}: input {name:?} is {got}, the config expects f32 {expected}")]
    InputShape {
        /// The model file.
        path: PathBuf,
        /// The input name.
        name: String,
        /// The shape the configuration implies, e.g. `[batch, 3, 224, 224]`.
        expected: String,
        /// The model's declared type and shape.
        got: String,
    },
    /// The optimised model's output is not `[batch, classes]` f32.
    #[error("model file {path}: output 0 is {got}, expected f32 [{batch}, classes]")]
    OutputShape {
        /// The model file.
        path: PathBuf,
        /// The batch size the plan was built for.
        batch: usize,
        /// The output fact as tract reports it.
        got: String,
    },
    /// The labels file has another number of labels than the model has classes.
    #[error(
        "labels file {path} has {got} labels, but model file {model} outputs {expected} classes"
    )]
    LabelCount {
        /// The labels file.
        path: PathBuf,
        /// The model file.
        model: PathBuf,
        /// Classes in the model's output.
        expected: usize,
        /// Non-empty lines in the labels file.
        got: usize,
    },
    /// A line of the labels file is empty.
    #[error("labels file {path} line {line}: empty label")]
    LabelEmpty {
        /// The labels file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
    },
    /// tract could not type, optimise or plan the model.
    #[error("model file {path}: tract cannot build a plan for batch {batch}: {message}")]
    Optimise {
        /// The model file.
        path: PathBuf,
        /// The batch size the plan was built for.
        batch: usize,
        /// tract's message, with its causes.
        message: String,
    },
    /// tract failed while running a batch.
    #[error("inference failed on a batch of {batch}: {message}")]
    Inference {
        /// Number of images in the failed batch.
        batch: usize,
        /// tract's message, with its causes.
        message: String,
    },
    /// An input image handed to [`crate::Classifier::classify`] does not have the model's size.
    #[error("input {index}: image is {width_px}x{height_px} px, the model needs {expected_width_px}x{expected_height_px} (prepare it first)")]
    InputImageSize {
        /// Index of the image in the call.
        index: usize,
        /// Its width.
        width_px: u32,
        /// Its height.
        height_px: u32,
        /// The model's input width.
        expected_width_px: u32,
        /// The model's input height.
        expected_height_px: u32,
    },
    /// A TOML configuration file cannot be read or does not parse (unknown or mistyped key:
    /// the error names the key, line and column).
    #[error("config file {0}")]
    Config(#[from] mapdelta_config::ConfigFileError),
    /// A configuration value is out of range or inconsistent.
    #[error("config {path}: {field}: {message}")]
    ConfigInvalid {
        /// The file (or `<default>` / `<string>`).
        path: PathBuf,
        /// The offending field, e.g. `group[2].ranges`.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// An image file cannot be read or is not an acceptable image (truncated, over the pixel
    /// budget, not JPEG or PNG); the error names the file.
    #[error(transparent)]
    Image(#[from] mapdelta_imageio::ReadImageError),
    /// An image so elongated that resizing its shorter side to the model's would exceed the
    /// resize budget ([`crate::preprocess::MAX_RESIZED_PIXELS`]).
    #[error("a {width_px}x{height_px} px image would resize to {resized_width_px}x{resized_height_px} px, more than {max_pixels} pixels: too elongated to classify")]
    TooElongated {
        /// Width, pixels.
        width_px: u32,
        /// Height, pixels.
        height_px: u32,
        /// Width after the resize, pixels.
        resized_width_px: u64,
        /// Height after the resize, pixels.
        resized_height_px: u64,
        /// The budget.
        max_pixels: u64,
    },
    /// A region to crop is empty, not finite, or outside the image.
    #[error("region [{x_min_px}, {y_min_px}, {x_max_px}, {y_max_px}] px is empty, not finite or outside the {width_px}x{height_px} image")]
    RegionInvalid {
        /// Left edge.
        x_min_px: f64,
        /// Top edge.
        y_min_px: f64,
        /// Right edge (exclusive).
        x_max_px: f64,
        /// Bottom edge (exclusive).
        y_max_px: f64,
        /// Image width.
        width_px: u32,
        /// Image height.
        height_px: u32,
    },
    /// An image is too small (zero-sized) to resample.
    #[error("image is {width_px}x{height_px} px: cannot resample an empty image")]
    EmptyImage {
        /// Width.
        width_px: u32,
        /// Height.
        height_px: u32,
    },
}

/// Formats a tract (anyhow) error with its chain of causes on one line.
pub(crate) fn tract_message(err: &tract_onnx::prelude::TractError) -> String {
    format!("{err:#}")
}
