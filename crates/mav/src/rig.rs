//! The camera-and-mount config (`rig.toml`) and the camera pose from a vehicle pose.
//!
//! Shape (the fixture's `rig.toml`; the project's default is `config/rig.toml`):
//!
//! ```toml
//! [camera]
//! model = "SIMPLE_RADIAL"            # COLMAP model name
//! width = 1280
//! height = 720
//! params = [1000, 641.3, 358.7, -0.035]
//!
//! [camera_mount]
//! description = "..."                # optional
//! pitch_down_deg = 35                # optional; if given it must match the rotation
//! R_body_camera = [[..], [..], [..]] # v_body = R_body_camera v_camera (rows)
//! q_body_camera_wxyz = [w, x, y, z]  # the same rotation; at least one of the two, both must agree
//! lever_arm_body_m = [0.1, 0, 0.06]  # camera optical centre in body FRD, metres
//! time_offset_us = 0                 # exposure = trigger time + offset
//! ```
//!
//! Camera pose from the vehicle pose (`p_body_enu`, `R_ned_body`):
//! `R_enu_camera = R_enu_ned R_ned_body R_body_camera`,
//! `C_enu = p_body_enu + R_enu_ned R_ned_body lever_arm`; COLMAP `cam_from_world` is its inverse.

use std::path::Path;

use mapdelta_config::{ConfigFileError, InvalidKey};
use mapdelta_geom::camera::{Camera, CameraModel};
use mapdelta_geom::pose::{CameraMount, Pose, World};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::Deserialize;

use crate::buffer::VehiclePose;

/// Tolerance on `R^T R = I` (max abs element) and `det R = 1`.
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-6;
/// Tolerance on `|q| = 1`.
pub const UNIT_QUATERNION_TOLERANCE: f64 = 1e-6;
/// `R_body_camera` and `q_body_camera_wxyz` must agree within this angle, degrees.
pub const ROTATION_AGREEMENT_DEG: f64 = 1e-3;
/// `pitch_down_deg` must match the rotation's optical axis within this, degrees.
pub const PITCH_AGREEMENT_DEG: f64 = 0.05;

/// A rig file that cannot be used: unreadable, not TOML of the expected shape, or a field
/// with an invalid value (its key, e.g. `camera_mount.R_body_camera`, in
/// [`ConfigFileError::key`]).
pub type RigError = ConfigFileError;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRig {
    camera: RawCamera,
    camera_mount: RawMount,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCamera {
    model: String,
    width: u32,
    height: u32,
    params: Vec<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(non_snake_case)]
struct RawMount {
    #[serde(default)]
    description: Option<String>,
    #[serde(default)]
    pitch_down_deg: Option<f64>,
    #[serde(default)]
    R_body_camera: Option<[[f64; 3]; 3]>,
    #[serde(default)]
    q_body_camera_wxyz: Option<[f64; 4]>,
    lever_arm_body_m: [f64; 3],
    #[serde(default)]
    time_offset_us: i64,
}

/// A validated rig: intrinsics and the camera mount.
#[derive(Debug, Clone)]
pub struct RigConfig {
    /// Camera intrinsics.
    pub camera: Camera,
    /// Mount rotation and lever arm.
    pub mount: CameraMount,
    /// Exposure time = trigger time + this, µs.
    pub time_offset_us: i64,
    /// Free text from the file.
    pub description: Option<String>,
}

/// A camera pose with its uncertainty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose {
    /// COLMAP-style `cam_from_world` (world = map ENU).
    pub cam_from_world: Pose<mapdelta_geom::pose::Camera, World>,
    /// Camera centre in ENU, metres.
    pub center_enu_m: Vector3<f64>,
    /// Sigma of the camera centre per ENU axis, metres (vehicle position sigma combined with
    /// the attitude sigma acting on the lever arm).
    pub sigma_center_enu_m: Vector3<f64>,
    /// Attitude sigma per axis, radians.
    pub sigma_attitude_rad: f64,
}

impl RigConfig {
    /// Read and validate a rig file.
    pub fn from_file(path: &Path) -> Result<Self, RigError> {
        mapdelta_config::load(path, Self::from_raw)
    }

    /// Parse and validate TOML text; `path` names the source in errors.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, RigError> {
        mapdelta_config::parse(text, path, Self::from_raw)
    }

    /// Validates the parsed file.
    fn from_raw(raw: RawRig) -> Result<Self, InvalidKey> {
        let field = |field: &'static str, reason: String| InvalidKey::new(field, reason);
        let model = CameraModel::from_name(&raw.camera.model)
            .map_err(|e| field("camera.model", e.to_string()))?;
        let camera = Camera::new(
            model,
            raw.camera.width,
            raw.camera.height,
            raw.camera.params,
        )
        .map_err(|e| field("camera.params", e.to_string()))?;

        let m = raw.camera_mount;
        let from_matrix = m
            .R_body_camera
            .map(|r| {
                rotation_from_rows(&r).map_err(|reason| field("camera_mount.R_body_camera", reason))
            })
            .transpose()?;
        let from_quat = m
            .q_body_camera_wxyz
            .map(|q| {
                unit_quaternion_strict(q)
                    .map_err(|reason| field("camera_mount.q_body_camera_wxyz", reason))
            })
            .transpose()?;
        let rot_body_from_camera = match (from_matrix, from_quat) {
            (Some(a), Some(b)) => {
                let angle = a.angle_to(&b).to_degrees();
                if angle > ROTATION_AGREEMENT_DEG {
                    return Err(field(
                        "camera_mount.q_body_camera_wxyz",
                        format!(
                            "disagrees with R_body_camera by {angle:.6} deg (max {ROTATION_AGREEMENT_DEG} deg)"
                        ),
                    ));
                }
                a
            }
            (Some(a), None) => a,
            (None, Some(b)) => b,
            (None, None) => {
                return Err(field(
                    "camera_mount.R_body_camera",
                    "give R_body_camera or q_body_camera_wxyz".into(),
                ))
            }
        };
        if m.lever_arm_body_m.iter().any(|v| !v.is_finite()) {
            return Err(field(
                "camera_mount.lever_arm_body_m",
                format!("not finite: {:?}", m.lever_arm_body_m),
            ));
        }
        if let Some(pitch) = m.pitch_down_deg {
            // Optical axis (camera z) in body FRD; pitch down = angle below the body x-y plane.
            let axis = rot_body_from_camera * Vector3::z();
            let actual = axis.z.atan2(axis.x.hypot(axis.y)).to_degrees();
            if !pitch.is_finite() || (actual - pitch).abs() > PITCH_AGREEMENT_DEG {
                return Err(field(
                    "camera_mount.pitch_down_deg",
                    format!("{pitch} deg, but the rotation's optical axis is {actual:.4} deg below the body x-y plane"),
                ));
            }
        }
        Ok(Self {
            camera,
            mount: CameraMount {
                rot_body_from_camera,
                lever_arm_body_m: Vector3::from(m.lever_arm_body_m),
            },
            time_offset_us: m.time_offset_us,
            description: m.description,
        })
    }

    /// Exposure time of a frame triggered at `trigger_us`.
    pub fn exposure_time_us(&self, trigger_us: u64) -> Option<u64> {
        let t = i64::try_from(trigger_us)
            .ok()?
            .checked_add(self.time_offset_us)?;
        u64::try_from(t).ok()
    }

    /// Camera pose and uncertainty from a vehicle pose.
    pub fn camera_pose(&self, vehicle: &VehiclePose) -> CameraPose {
        let world_from_body = vehicle.world_from_body();
        let world_from_camera = self.mount.world_from_camera(&world_from_body);
        let lever_m = self.mount.lever_arm_body_m.norm();
        let lever_sigma = lever_m * vehicle.sigma_attitude_rad;
        let sigma_center_enu_m = vehicle
            .sigma_position_enu_m
            .map(|s| (s * s + lever_sigma * lever_sigma).sqrt());
        CameraPose {
            cam_from_world: world_from_camera.inverse(),
            center_enu_m: world_from_camera.translation,
            sigma_center_enu_m,
            sigma_attitude_rad: vehicle.sigma_attitude_rad,
        }
    }
}

fn rotation_from_rows(r: &[[f64; 3]; 3]) -> Result<UnitQuaternion<f64>, String> {
    if r.iter().flatten().any(|v| !v.is_finite()) {
        return Err("not finite".into());
    }
    let m = Matrix3::from_fn(|i, j| r[i][j]);
    let err = (m.transpose() * m - Matrix3::identity()).abs().max();
    if err > ORTHONORMAL_TOLERANCE {
        return Err(format!(
            "not orthonormal: max |R^T R - I| = {err:.3e} (tolerance {ORTHONORMAL_TOLERANCE:e})"
        ));
    }
    let det = m.determinant();
    if (det - 1.0).abs() > ORTHONORMAL_TOLERANCE {
        return Err(format!(
            "determinant is {det:.6}, must be +1 (a reflection is not a rotation)"
        ));
    }
    Ok(UnitQuaternion::from_rotation_matrix(
        &Rotation3::from_matrix_unchecked(m),
    ))
}

fn unit_quaternion_strict(q: [f64; 4]) -> Result<UnitQuaternion<f64>, String> {
    if q.iter().any(|v| !v.is_finite()) {
        return Err("not finite".into());
    }
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (n - 1.0).abs() > UNIT_QUATERNION_TOLERANCE {
        return Err(format!(
            "norm is {n:.9}, must be 1 (tolerance {UNIT_QUATERNION_TOLERANCE:e})"
        ));
    }
    mapdelta_geom::rotation::quat_from_wxyz(q).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    const FIXTURE: &str = include_str!("../../../config/rig.toml");

    fn parse(text: &str) -> Result<RigConfig, RigError> {
        RigConfig::from_toml_str(text, Path::new("rig.toml"))
    }

    #[test]
    fn project_rig_parses() {
        let rig = parse(FIXTURE).expect("config/rig.toml");
        assert_eq!(rig.camera.width_px(), 1280);
        assert_eq!(rig.camera.params(), &[1000.0, 641.3, 358.7, -0.035]);
        assert_eq!(rig.time_offset_us, 0);
        // Camera z axis (optical axis) in body: forward and 35 deg down.
        let z = rig.mount.rot_body_from_camera * Vector3::z();
        assert!(
            (z - Vector3::new(35f64.to_radians().cos(), 0.0, 35f64.to_radians().sin())).norm()
                < 1e-9
        );
    }

    fn with_mount(mount: &str) -> String {
        format!(
            "[camera]\nmodel = \"SIMPLE_RADIAL\"\nwidth = 1280\nheight = 720\nparams = [1000, 641.3, 358.7, -0.035]\n[camera_mount]\nlever_arm_body_m = [0.1, 0, 0.06]\n{mount}\n"
        )
    }

    fn field_of(r: Result<RigConfig, RigError>) -> String {
        match r {
            Err(e) if !e.key.is_empty() => format!("{}: {}", e.key, e.reason),
            Err(e) => format!("other: {e}"),
            Ok(_) => "ok".into(),
        }
    }

    #[test]
    fn rejects_bad_rotations_naming_the_field() {
        let refl = with_mount("R_body_camera = [[1,0,0],[0,1,0],[0,0,-1]]");
        assert!(field_of(parse(&refl)).starts_with("camera_mount.R_body_camera: determinant"));
        let skew = with_mount("R_body_camera = [[1,0.1,0],[0,1,0],[0,0,1]]");
        assert!(field_of(parse(&skew)).starts_with("camera_mount.R_body_camera: not orthonormal"));
        let nonunit = with_mount("q_body_camera_wxyz = [1, 0, 0, 0.1]");
        assert!(field_of(parse(&nonunit)).starts_with("camera_mount.q_body_camera_wxyz: norm"));
        let disagree = with_mount(
            "R_body_camera = [[1,0,0],[0,1,0],[0,0,1]]\nq_body_camera_wxyz = [0, 1, 0, 0]",
        );
        assert!(field_of(parse(&disagree)).contains("disagrees"));
        let none = with_mount("");
        assert!(field_of(parse(&none)).starts_with("camera_mount.R_body_camera: give"));
        let pitch = with_mount("R_body_camera = [[1,0,0],[0,1,0],[0,0,1]]\npitch_down_deg = 35");
        assert!(field_of(parse(&pitch)).starts_with("camera_mount.pitch_down_deg"));
        let ok = with_mount("q_body_camera_wxyz = [1, 0, 0, 0]");
        assert_eq!(field_of(parse(&ok)), "ok");
    }

    #[test]
    fn rejects_bad_camera_and_unknown_fields() {
        let bad_model = FIXTURE.replace("SIMPLE_RADIAL", "PINHOLE_ISH");
        assert!(field_of(parse(&bad_model)).starts_with("camera.model"));
        let bad_params = FIXTURE.replace(
            "params = [1000, 641.3, 358.7, -0.035]",
            "params = [1000, 641.3]",
        );
        assert!(field_of(parse(&bad_params)).starts_with("camera.params"));
        let unknown = FIXTURE.replace("time_offset_us = 0", "time_offset_us = 0\nlever_arm = 1");
        let msg = parse(&unknown)
            .map(|_| ())
            .expect_err("unknown field")
            .to_string();
        assert!(msg.contains("lever_arm"), "{msg}");
    }
}
