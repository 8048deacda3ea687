//! Readers for COLMAP sparse models (TXT and BIN) and COLMAP's SQLite feature database.

pub mod model;

pub use model::{Camera, Image, Point2D, Point3D, Reconstruction, TrackElement};
