//! Rotation helpers. Quaternions are Hamilton, stored `(w, x, y, z)`; a rotation named
//! `rot_b_from_a` / `q_b_from_a` maps coordinates in frame `a` to frame `b` (`v_b = R v_a`).

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion};

use crate::GeomError;

/// Rotation NED -> ENU: `v_enu = [[0,1,0],[1,0,0],[0,0,-1]] v_ned`. It is its own inverse, so it
/// is also `rot_ned_from_enu`.
pub fn rot_enu_from_ned() -> Rotation3<f64> {
    #[rustfmt::skip]
    let m = Matrix3::new(
        0.0, 1.0, 0.0,
        1.0, 0.0, 0.0,
        0.0, 0.0, -1.0,
    );
    Rotation3::from_matrix_unchecked(m)
}

/// [`rot_enu_from_ned`] as a unit quaternion.
pub fn quat_enu_from_ned() -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&rot_enu_from_ned())
}

/// Largest accepted `max |R^T R - I|` for a matrix given as a rotation (config files carry 12
/// significant digits; 1e-6 also accepts hand-typed 6-digit matrices).
pub const ROTATION_MATRIX_TOLERANCE: f64 = 1e-6;

/// A rotation from a row-major 3x3 matrix (e.g. `R_body_camera` in `rig.toml`), re-orthonormalised
/// to the nearest rotation. Rejects non-finite entries, matrices that are not orthonormal within
/// [`ROTATION_MATRIX_TOLERANCE`], and reflections (`det < 0`). `what` names the matrix in the error.
pub fn rot_from_rows(rows: [[f64; 3]; 3], what: &'static str) -> Result<Rotation3<f64>, GeomError> {
    let m = Matrix3::from_fn(|i, j| rows[i][j]);
    let err = (m.transpose() * m - Matrix3::identity()).abs().max();
    let det = m.determinant();
    let bad_err = err.is_nan() || err > ROTATION_MATRIX_TOLERANCE;
    if bad_err || det.is_nan() || det <= 0.0 {
        return Err(GeomError::NotARotation {
            what,
            orthonormality_error: err,
            det,
        });
    }
    // Nearest rotation (polar decomposition through the quaternion fit).
    Ok(UnitQuaternion::from_matrix(&m).to_rotation_matrix())
}

/// Smallest accepted quaternion norm before normalisation.
const MIN_QUAT_NORM: f64 = 1e-9;

/// A unit quaternion from Hamilton `(w, x, y, z)` components, normalised. Rejects non-finite
/// components and norms below 1e-9.
pub fn quat_from_wxyz(q: [f64; 4]) -> Result<UnitQuaternion<f64>, GeomError> {
    if q.iter().any(|c| !c.is_finite()) {
        return Err(GeomError::InvalidQuaternion {
            wxyz: q,
            reason: "non-finite component",
        });
    }
    let quat = Quaternion::new(q[0], q[1], q[2], q[3]);
    if quat.norm() < MIN_QUAT_NORM {
        return Err(GeomError::InvalidQuaternion {
            wxyz: q,
            reason: "zero norm",
        });
    }
    Ok(UnitQuaternion::from_quaternion(quat))
}

/// Hamilton `(w, x, y, z)` components of a unit quaternion.
pub fn wxyz_from_quat(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// Angle of the rotation taking `a` to `b` (`b a^-1`), degrees in [0, 180]; sign-invariant
/// (`q` and `-q` are the same rotation).
pub fn angle_between_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    // |<a, b>| = cos(angle / 2); atan2 form is accurate for small angles too.
    let d = b * a.inverse();
    let v = d.imag().norm();
    let w = d.w.abs();
    (2.0 * v.atan2(w)).to_degrees()
}
