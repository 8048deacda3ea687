//! Geodesy (WGS84, ECEF, ENU, NED), rotations and poses with frames in their names, and COLMAP
//! camera models with Jacobians.
//!
//! Conventions (see `docs/frames.md`): the project's world frame is local East-North-Up at the
//! map origin; transforms are named `b_from_a` (`x_b = R_b_from_a * x_a + t_b_from_a`);
//! quaternions are Hamilton, stored as `(w, x, y, z)`; the camera frame is x right, y down,
//! z forward; pixels follow COLMAP (the centre of the first pixel is `(0.5, 0.5)`).

pub mod camera;
mod error;
pub mod geodesy;
pub mod pose;
pub mod rotation;

pub use error::GeomError;

/// Re-export of the nalgebra version used in this crate's API.
pub use nalgebra;
