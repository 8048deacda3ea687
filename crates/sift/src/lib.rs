//! A pure-Rust SIFT extractor whose keypoints and descriptors match COLMAP 3.8's CPU SIFT
//! (VLFeat 0.9.21's `vl_sift` plus COLMAP's post-processing).
//!
//! ```no_run
//! use mapdelta_sift::{Extractor, GreyImage, SiftOptions};
//! # fn main() -> Result<(), mapdelta_sift::SiftError> {
//! let img = GreyImage::open(std::path::Path::new("frame.jpg"))?;
//! let mut extractor = Extractor::new(SiftOptions::default())?;
//! let features = extractor.extract(&img)?;
//! println!("{} features", features.len());
//! # Ok(()) }
//! ```
//!
//! What is reproduced (see `docs/sift.md`): the Gaussian scale space with VLFeat's kernels and
//! first-octave upsampling, DoG extrema and quadratic refinement, the 36-bin orientation
//! histogram (first `max_num_orientations` peaks in bin order), the 4x4x8 descriptor with
//! VLFeat's fast approximations, COLMAP's L1-root normalisation, `round(512 d)` byte
//! conversion, VLFeat-to-Lowe bin transposition, the +0.5 pixel shift and the level-wise
//! `max_num_features` cap. Large octaves are processed in overlapping bands of rows to bound
//! memory; the result does not depend on the band size.

mod descriptor;
mod error;
mod extractor;
mod fastmath;
mod gauss;
mod image;
mod octave;
mod options;
mod simd;
pub mod text;

pub use error::SiftError;
pub use extractor::{Extractor, Features};
pub use image::{grey_from_rgb_pixel, GreyImage};
pub use mapdelta_types::{Descriptor, Keypoint};
pub use options::{
    FeatureCap, Normalization, Roi, SiftOptions, ONBOARD_MAX_NUM_FEATURES, ONBOARD_NUM_THREADS,
};
