//! Extraction options, with COLMAP's `SiftExtractionOptions` defaults.

use crate::SiftError;

/// How descriptors are normalised before the conversion to bytes (COLMAP's
/// `SiftExtractionOptions::Normalization`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(
    feature = "serde",
    serde(rename_all = "snake_case", deny_unknown_fields)
)]
pub enum Normalization {
    /// RootSIFT: `d <- sqrt(d / |d|_1)` (COLMAP's default).
    L1Root,
    /// `d <- d / |d|_2` (VLFeat's own output, as used by SiftGPU).
    L2,
}

/// Which features survive when more are detected than `max_num_features`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(
    feature = "serde",
    serde(rename_all = "snake_case", deny_unknown_fields)
)]
pub enum FeatureCap {
    /// COLMAP's CPU rule: whole DoG levels are kept from the coarsest scale downwards until
    /// more than `max_num_features` keypoints (counted before orientation assignment) are
    /// kept; the level that crosses the limit is kept whole, so the result may exceed it.
    ColmapLevels,
    /// The strongest features (largest |DoG| response), spread over the image: the image is
    /// cut into `cells_x` x `cells_y` cells, each cell keeps its strongest features up to an
    /// equal share of `max_num_features`, and any remaining budget goes to the strongest of the
    /// rest. Never returns more than `max_num_features` features (descriptor rows).
    Grid {
        /// Cells across the image width.
        cells_x: u32,
        /// Cells across the image height.
        cells_y: u32,
    },
}

/// A rectangle of the image to extract features from; keypoints are returned in full-image
/// coordinates. Pixels outside it are ignored (borders are treated as image borders).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct Roi {
    /// Left column, pixels.
    pub x: usize,
    /// Top row, pixels.
    pub y: usize,
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
}

/// SIFT extraction options. [`Default`] gives COLMAP 3.8's `SiftExtractionOptions` defaults
/// (CPU path, [`SiftOptions::colmap`]); [`SiftOptions::onboard`] is the pipeline's preset.
///
/// With the `serde` feature the options deserialize from a config table whose keys are the
/// field names (unknown keys rejected, missing keys taking the [`Default`] value); `cap` is
/// `"colmap_levels"` or `{ grid = { cells_x = 8, cells_y = 5 } }`.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields, default))]
pub struct SiftOptions {
    /// Images whose larger side exceeds this are downscaled first (bilinear), and keypoints are
    /// scaled back (COLMAP: 3200).
    pub max_image_size: usize,
    /// Feature cap (COLMAP: 8192); see [`FeatureCap`] for how it is applied.
    pub max_num_features: usize,
    /// How the cap is applied.
    pub cap: FeatureCap,
    /// First octave: -1 doubles the image first (COLMAP: -1). Must be >= -1.
    pub first_octave: i32,
    /// Number of octaves (COLMAP: 4).
    pub num_octaves: usize,
    /// Scale levels per octave (COLMAP: 3).
    pub octave_resolution: usize,
    /// DoG peak threshold on pixel values in [0, 1] (COLMAP: 0.02 / octave_resolution).
    pub peak_threshold: f64,
    /// Edge threshold (ratio of principal curvatures, COLMAP: 10).
    pub edge_threshold: f64,
    /// Orientations kept per keypoint, the first local maxima of the histogram in bin order
    /// (COLMAP: 2).
    pub max_num_orientations: usize,
    /// Fix every orientation to 0 (COLMAP: false).
    pub upright: bool,
    /// Descriptor normalisation (COLMAP: L1-root).
    pub normalization: Normalization,
    /// Extract only inside this rectangle.
    pub roi: Option<Roi>,
    /// Worker threads (1 = run on the calling thread).
    pub num_threads: usize,
    /// Scratch memory budget for one octave's scale levels, bytes. Octaves larger than this
    /// are processed in horizontal strips (with overlap), which gives the same features.
    pub strip_budget_bytes: usize,
}

impl Default for SiftOptions {
    fn default() -> Self {
        Self {
            max_image_size: 3200,
            max_num_features: 8192,
            cap: FeatureCap::ColmapLevels,
            first_octave: -1,
            num_octaves: 4,
            octave_resolution: 3,
            peak_threshold: 0.02 / 3.0,
            edge_threshold: 10.0,
            max_num_orientations: 2,
            upright: false,
            normalization: Normalization::L1Root,
            roi: None,
            num_threads: 1,
            strip_budget_bytes: 96 << 20,
        }
    }
}

/// Feature cap of [`SiftOptions::onboard`]: the chimney map was built with 1536.
pub const ONBOARD_MAX_NUM_FEATURES: usize = 1536;
/// SIFT threads per frame of [`SiftOptions::onboard`].
pub const ONBOARD_NUM_THREADS: usize = 2;

/// Largest accepted image side after optional downscaling (keeps every index in range).
pub(crate) const MAX_SIDE: usize = 1 << 15;

impl SiftOptions {
    /// COLMAP 3.8's `SiftExtractionOptions` defaults (the same as [`Default`]): what
    /// `mapdelta features extract` writes, for COLMAP's feature importer.
    pub fn colmap() -> Self {
        Self::default()
    }

    /// The onboard pipeline's preset: COLMAP's options with the chimney map's feature cap
    /// ([`ONBOARD_MAX_NUM_FEATURES`]) and [`ONBOARD_NUM_THREADS`] threads per frame.
    pub fn onboard() -> Self {
        Self {
            max_num_features: ONBOARD_MAX_NUM_FEATURES,
            num_threads: ONBOARD_NUM_THREADS,
            ..Self::default()
        }
    }

    /// COLMAP's defaults with `max_num_features` changed (e.g. 1536 for the chimney map).
    pub fn colmap_with_max_features(max_num_features: usize) -> Self {
        Self {
            max_num_features,
            ..Self::default()
        }
    }

    /// Checks every option (like COLMAP's `SiftExtractionOptions::Check`); the error names
    /// the field.
    pub fn validate(&self) -> Result<(), SiftError> {
        let bad = |name: &'static str, reason: &str| {
            Err(SiftError::InvalidOption {
                name,
                reason: reason.to_string(),
            })
        };
        if self.max_image_size == 0 || self.max_image_size > MAX_SIDE {
            return bad("max_image_size", "must be in 1..=32768");
        }
        if self.max_num_features == 0 {
            return bad("max_num_features", "must be > 0");
        }
        if let FeatureCap::Grid { cells_x, cells_y } = self.cap {
            if cells_x == 0 || cells_y == 0 || cells_x > 4096 || cells_y > 4096 {
                return bad("cap", "grid cells must be in 1..=4096 per side");
            }
        }
        if !(-1..=12).contains(&self.first_octave) {
            return bad("first_octave", "must be in -1..=12");
        }
        if self.num_octaves == 0 || self.num_octaves > 16 {
            return bad("num_octaves", "must be in 1..=16");
        }
        if self.octave_resolution == 0 || self.octave_resolution > 32 {
            return bad("octave_resolution", "must be in 1..=32");
        }
        if !(self.peak_threshold.is_finite() && self.peak_threshold > 0.0) {
            return bad("peak_threshold", "must be finite and > 0");
        }
        if !(self.edge_threshold.is_finite() && self.edge_threshold > 0.0) {
            return bad("edge_threshold", "must be finite and > 0");
        }
        if !(1..=4).contains(&self.max_num_orientations) {
            return bad("max_num_orientations", "must be in 1..=4");
        }
        if self.num_threads == 0 || self.num_threads > 256 {
            return bad("num_threads", "must be in 1..=256");
        }
        if self.strip_budget_bytes < (1 << 20) {
            return bad("strip_budget_bytes", "must be at least 1 MiB");
        }
        Ok(())
    }
}
