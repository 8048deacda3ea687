//! Geodesy (WGS84, ECEF, ENU, NED), rotations and poses with frames in their names, and COLMAP
//! camera models with Jacobians.
//!
//! Conventions (see `docs/frames.md`): the project's world frame is local East-North-Up at the
//! map origin; transforms are named `b_from_a` (`x_b = R_b_from_a * x_a + t_b_from_a`);
//! quaternions are Hamilton, stored as `(w, x, y, z)`; the camera frame is x right, y down,
//! z forward; pixels follow COLMAP (the centre of the first pixel is `(0.5, 0.5)`).
//!
//! ```
//! use mapdelta_geom::camera::{Camera, CameraModel};
//! use mapdelta_geom::geodesy::{Geodetic, LocalTangentFrame};
//! use mapdelta_geom::pose::{Camera as Cam, Pose, World};
//! use mapdelta_geom::nalgebra::Vector3;
//!
//! // The map's world frame: ENU at its WGS84 origin.
//! let world = LocalTangentFrame::new(Geodetic::new(30.2862, -97.7365, 180.0));
//! let point_in_world = world.enu_from_geodetic(&Geodetic::new(30.28621, -97.73649, 180.5));
//!
//! // A COLMAP image pose (QW QX QY QZ, TX TY TZ) is cam_from_world.
//! let cam_from_world: Pose<Cam, World> =
//!     Pose::from_wxyz_translation([0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 10.0])?; // looking down
//! let camera = Camera::new(CameraModel::SimpleRadial, 1280, 720, vec![1000.0, 641.3, 358.7, -0.035])?;
//! let point_in_cam = cam_from_world.transform_point(&point_in_world);
//! let (pixel, d_pixel_d_point) = camera.project_with_jacobian(&point_in_cam).expect("in front");
//! let ray = camera.unproject(&pixel).expect("invertible");
//! assert!((ray - point_in_cam / point_in_cam.z).norm() < 1e-9);
//! # let _ = d_pixel_d_point;
//! # Ok::<(), mapdelta_geom::GeomError>(())
//! ```

pub mod camera;
mod error;
pub mod geodesy;
pub mod pose;
pub mod rotation;

pub use error::GeomError;

/// Re-export of the nalgebra version used in this crate's API.
pub use nalgebra;
