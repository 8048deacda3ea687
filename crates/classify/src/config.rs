//! Which ONNX classifier to run and how to feed it ([`ClassifierConfig`]).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::ClassifyError;

/// File name of the default model in the workspace's `models/` folder.
pub const DEFAULT_MODEL_FILE: &str = "mobilenet_v2_imagenet1k_v1.onnx";
/// sha256 of [`DEFAULT_MODEL_FILE`] (see `models/README.md`).
pub const DEFAULT_MODEL_SHA256: &str =
    "42e9ebd1173f4ab55109043b9f37a2c0bf065578a705eb3668435dead759f055";
/// File name of the default labels list (1000 ImageNet classes, line i = class i).
pub const DEFAULT_LABELS_FILE: &str = "imagenet1k_labels.txt";
/// Largest accepted model input side, in pixels.
pub const MAX_INPUT_SIDE_PX: u32 = 4096;
/// Largest accepted plan batch size.
pub const MAX_BATCH: usize = 64;
/// Largest accepted number of tract worker threads.
pub const MAX_THREADS: usize = 64;

/// Memory layout of the model's input tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InputLayout {
    /// `[batch, channels, height, width]` (PyTorch exports).
    Nchw,
    /// `[batch, height, width, channels]` (TensorFlow exports).
    Nhwc,
}

/// Order of the colour channels the model was trained on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChannelOrder {
    /// Red, green, blue (torchvision, Keras).
    Rgb,
    /// Blue, green, red (Caffe / OpenCV-trained models).
    Bgr,
}

/// How a pixel value `v` in 0..=255 becomes the model's input number.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum PixelScaling {
    /// `(v / 255 - mean[c]) / std[c]`, with `mean` and `std` in the model's channel order.
    MeanStd {
        /// Per-channel mean on the 0..1 scale.
        mean: [f32; 3],
        /// Per-channel standard deviation on the 0..1 scale (non-zero).
        std: [f32; 3],
    },
    /// `v / 127.5 - 1`, i.e. [-1, 1] (MobileNet from Keras / TF-slim).
    MinusOneToOne,
    /// `v / 255`, i.e. [0, 1].
    UnitRange,
}

impl PixelScaling {
    /// Maps one 8-bit value of channel `channel` (0..3, in the model's order) to the model input,
    /// with the same f32 operations in the same order as the numpy reference (`x / 255`, then
    /// `(x - mean) / std`), so results are bit-equal to it.
    #[inline]
    pub fn apply(&self, value: u8, channel: usize) -> f32 {
        let v = f32::from(value);
        match self {
            PixelScaling::MeanStd { mean, std } => {
                let c = channel.min(2);
                (v / 255.0 - mean[c]) / std[c]
            }
            PixelScaling::MinusOneToOne => v / 127.5 - 1.0,
            PixelScaling::UnitRange => v / 255.0,
        }
    }
}

/// Everything needed to load an ONNX image classifier and feed it like it was trained.
///
/// Read from TOML with [`ClassifierConfig::from_toml_file`] (relative paths are relative to the
/// TOML file's folder); `models/mobilenet_v2_imagenet1k_v1.toml` is the documented example and
/// [`ClassifierConfig::mobilenet_v2`] the same values in code.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassifierConfig {
    /// The `.onnx` file.
    pub model_path: PathBuf,
    /// Expected sha256 of the model file (64 hex digits); checked at load. `None` skips the check.
    #[serde(default)]
    pub model_sha256: Option<String>,
    /// Class names, one per line, line i = output index i.
    pub labels_path: PathBuf,
    /// Name of the model's image input.
    pub input_name: String,
    /// Layout of that input.
    pub input_layout: InputLayout,
    /// Input width in pixels.
    pub input_width_px: u32,
    /// Input height in pixels.
    pub input_height_px: u32,
    /// Colour order the model expects.
    pub channel_order: ChannelOrder,
    /// Pixel normalisation.
    pub scaling: PixelScaling,
    /// Whole images: the shorter side is resized to this before the centre crop to the input
    /// size (torchvision: 256 for a 224 input).
    pub resize_shorter_side_px: u32,
    /// Region crops: context added on every side, as a fraction of the region's longer side.
    pub crop_context_fraction: f64,
    /// Region crops: smallest square window side in source pixels (tiny regions get context).
    pub crop_min_side_px: f64,
    /// Batch sizes to build a plan for (one optimised plan each; must contain 1). A call with n
    /// images runs the largest plans first, then smaller ones: no padding.
    pub batch_sizes: Vec<usize>,
    /// tract worker threads for matrix products (1 = run on the calling thread only).
    pub threads: usize,
    /// Rewrite every float convolution to run channel-last (tract's `conv_nhwc` model
    /// transform, applied to the decluttered graph before optimisation). The model file and
    /// its input layout are unchanged; only tract's internal layout differs. Depthwise
    /// convolutions are the ones that gain (see `docs/benchmarks.md`, "Classification").
    /// [`ClassifierConfig::mobilenet_v2`] turns it on; a TOML file without the key gets the
    /// plain NCHW plan (`false`). Measured on x86-64 only.
    #[serde(default)]
    pub channels_last_convs: bool,
}

impl ClassifierConfig {
    /// The torchvision ImageNet MobileNetV2 in `models_dir` (default model of the project).
    pub fn mobilenet_v2(models_dir: &Path) -> Self {
        ClassifierConfig {
            model_path: models_dir.join(DEFAULT_MODEL_FILE),
            model_sha256: Some(DEFAULT_MODEL_SHA256.to_string()),
            labels_path: models_dir.join(DEFAULT_LABELS_FILE),
            input_name: "input".to_string(),
            input_layout: InputLayout::Nchw,
            input_width_px: 224,
            input_height_px: 224,
            channel_order: ChannelOrder::Rgb,
            scaling: PixelScaling::MeanStd {
                mean: [0.485, 0.456, 0.406],
                std: [0.229, 0.224, 0.225],
            },
            resize_shorter_side_px: 256,
            crop_context_fraction: 0.25,
            crop_min_side_px: 64.0,
            batch_sizes: vec![1],
            threads: 1,
            channels_last_convs: true,
        }
    }

    /// The workspace's `models/` folder as seen from this crate's sources (tests, benches, and
    /// the CLI's default when run from a checkout).
    pub fn workspace_models_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join("..")
            .join("models")
    }

    /// Parses a TOML configuration; relative paths in it are taken relative to `base_dir`.
    /// `origin` names the text in error messages.
    pub fn from_toml_str(
        text: &str,
        base_dir: &Path,
        origin: &Path,
    ) -> Result<Self, ClassifyError> {
        let mut config: ClassifierConfig = mapdelta_config::parse(text, origin, Ok)?;
        if config.model_path.is_relative() {
            config.model_path = base_dir.join(&config.model_path);
        }
        if config.labels_path.is_relative() {
            config.labels_path = base_dir.join(&config.labels_path);
        }
        config.validate(origin)?;
        Ok(config)
    }

    /// Reads and validates a TOML configuration file.
    pub fn from_toml_file(path: &Path) -> Result<Self, ClassifyError> {
        let text = mapdelta_config::read(path)?;
        let base = path.parent().unwrap_or_else(|| Path::new("."));
        Self::from_toml_str(&text, base, path)
    }

    /// Checks every value; `origin` names the configuration in the error.
    pub fn validate(&self, origin: &Path) -> Result<(), ClassifyError> {
        let bad = |field: &str, message: String| ClassifyError::ConfigInvalid {
            path: origin.to_path_buf(),
            field: field.to_string(),
            message,
        };
        if let Some(sha) = &self.model_sha256 {
            if sha.len() != 64 || !sha.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(bad("model_sha256", format!("{sha:?} is not 64 hex digits")));
            }
        }
        if self.input_name.is_empty() {
            return Err(bad("input_name", "must not be empty".into()));
        }
        for (field, side) in [
            ("input_width_px", self.input_width_px),
            ("input_height_px", self.input_height_px),
        ] {
            if side == 0 || side > MAX_INPUT_SIDE_PX {
                return Err(bad(
                    field,
                    format!("{side} is outside 1..={MAX_INPUT_SIDE_PX}"),
                ));
            }
        }
        let largest = self.input_width_px.max(self.input_height_px);
        if self.resize_shorter_side_px < largest
            || self.resize_shorter_side_px > 4 * MAX_INPUT_SIDE_PX
        {
            return Err(bad(
                "resize_shorter_side_px",
                format!(
                    "{} must be at least the input's larger side ({largest}) and at most {}",
                    self.resize_shorter_side_px,
                    4 * MAX_INPUT_SIDE_PX
                ),
            ));
        }
        if let PixelScaling::MeanStd { mean, std } = &self.scaling {
            if mean.iter().any(|m| !m.is_finite()) {
                return Err(bad("scaling.mean", format!("{mean:?} is not finite")));
            }
            if std.iter().any(|s| !s.is_finite() || *s <= 0.0) {
                return Err(bad(
                    "scaling.std",
                    format!("{std:?} must be finite and > 0"),
                ));
            }
        }
        if !(self.crop_context_fraction.is_finite()
            && (0.0..=4.0).contains(&self.crop_context_fraction))
        {
            return Err(bad(
                "crop_context_fraction",
                format!("{} is outside 0..=4", self.crop_context_fraction),
            ));
        }
        if !(self.crop_min_side_px.is_finite() && self.crop_min_side_px >= 1.0) {
            return Err(bad(
                "crop_min_side_px",
                format!("{} must be >= 1", self.crop_min_side_px),
            ));
        }
        if !self.batch_sizes.contains(&1) {
            return Err(bad(
                "batch_sizes",
                format!("{:?} must contain 1", self.batch_sizes),
            ));
        }
        if let Some(b) = self
            .batch_sizes
            .iter()
            .find(|b| **b == 0 || **b > MAX_BATCH)
        {
            return Err(bad(
                "batch_sizes",
                format!("{b} is outside 1..={MAX_BATCH}"),
            ));
        }
        if self.threads == 0 || self.threads > MAX_THREADS {
            return Err(bad(
                "threads",
                format!("{} is outside 1..={MAX_THREADS}", self.threads),
            ));
        }
        Ok(())
    }
}
