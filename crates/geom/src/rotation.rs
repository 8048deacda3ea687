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
