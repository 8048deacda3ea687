//! WGS84 geodetic coordinates, ECEF, and local East-North-Up / North-East-Down tangent frames.
//!
//! All in `f64`: angles in degrees at the API (`lat_deg`, `lon_deg`), heights above the WGS84
//! ellipsoid in metres (`h_ellipsoid_m`), Cartesian coordinates in metres.

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::rotation::rot_enu_from_ned;

/// WGS84 semi-major axis, metres.
pub const WGS84_A_M: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// WGS84 semi-minor axis, metres (`a (1 - f)`).
pub const WGS84_B_M: f64 = WGS84_A_M * (1.0 - WGS84_F);
/// WGS84 first eccentricity squared (`f (2 - f)`).
pub const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);
/// WGS84 second eccentricity squared (`e^2 / (1 - e^2)`).
pub const WGS84_EP2: f64 = WGS84_E2 / (1.0 - WGS84_E2);

/// A WGS84 geodetic position: latitude and longitude in degrees, height above the ellipsoid in
/// metres (ellipsoidal, not AMSL).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geodetic {
    /// Geodetic latitude, degrees, positive north, in [-90, 90].
    pub lat_deg: f64,
    /// Longitude, degrees, positive east, in (-180, 180].
    pub lon_deg: f64,
    /// Height above the WGS84 ellipsoid, metres.
    pub h_ellipsoid_m: f64,
}

impl Geodetic {
    /// A geodetic position from degrees, degrees, ellipsoidal metres.
    pub fn new(lat_deg: f64, lon_deg: f64, h_ellipsoid_m: f64) -> Self {
        Self {
            lat_deg,
            lon_deg,
            h_ellipsoid_m,
        }
    }

    /// True when all three fields are finite and the latitude is within [-90, 90] degrees.
    pub fn is_valid(&self) -> bool {
        self.lat_deg.is_finite()
            && self.lon_deg.is_finite()
            && self.h_ellipsoid_m.is_finite()
            && (-90.0..=90.0).contains(&self.lat_deg)
    }
}

/// Earth-centred, Earth-fixed coordinates (metres) of a WGS84 geodetic position.
pub fn ecef_from_geodetic(g: &Geodetic) -> Vector3<f64> {
    let lat_rad = g.lat_deg.to_radians();
    let lon_rad = g.lon_deg.to_radians();
    let (sin_lat, cos_lat) = lat_rad.sin_cos();
    let (sin_lon, cos_lon) = lon_rad.sin_cos();
    // Prime vertical radius of curvature.
    let n_m = WGS84_A_M / (1.0 - WGS84_E2 * sin_lat * sin_lat).sqrt();
    Vector3::new(
        (n_m + g.h_ellipsoid_m) * cos_lat * cos_lon,
        (n_m + g.h_ellipsoid_m) * cos_lat * sin_lon,
        (n_m * (1.0 - WGS84_E2) + g.h_ellipsoid_m) * sin_lat,
    )
}

/// WGS84 geodetic position of an ECEF point (metres).
///
/// Bowring's iteration on the parametric latitude, run to convergence (two steps suffice on and
/// near the Earth, at most 8), done on (sin, cos) pairs so the loop needs no trigonometric calls;
/// latitude error below 1e-10 degrees and height error below 0.1 mm from 10 km below the
/// ellipsoid to beyond geostationary orbit, poles and equator included. The height uses the form
/// that stays exact at the poles. A non-finite input gives non-finite fields; the Earth's centre
/// gives latitude 0 and height `-a`.
pub fn geodetic_from_ecef(p_ecef_m: &Vector3<f64>) -> Geodetic {
    let (x, y, z) = (p_ecef_m.x, p_ecef_m.y, p_ecef_m.z);
    let p = (x * x + y * y).sqrt();
    let lon_rad = y.atan2(x);
    // Unit vector (sin, cos) of an angle with tangent a / b; the equator for (0, 0).
    let unit = |a: f64, b: f64| {
        let n = (a * a + b * b).sqrt();
        if n > 0.0 {
            (a / n, b / n)
        } else {
            (0.0, 1.0)
        }
    };
    // Parametric (reduced) latitude start value: tan(beta) = z / ((1 - f) p).
    let (mut sin_b, mut cos_b) = unit(z, (1.0 - WGS84_F) * p);
    let (mut num, mut den) = (z, p);
    let (mut sin_l_prev, mut cos_l_prev) = (f64::NAN, f64::NAN);
    for _ in 0..8 {
        num = z + WGS84_EP2 * WGS84_B_M * sin_b * sin_b * sin_b;
        den = p - WGS84_E2 * WGS84_A_M * cos_b * cos_b * cos_b;
        let (sin_l, cos_l) = unit(num, den);
        (sin_b, cos_b) = unit((1.0 - WGS84_F) * sin_l, cos_l);
        // Converges to ~1e-16 in two steps near the Earth; stop at rounding level (one of sin
        // and cos has slope >= 0.7, so this bounds the latitude update by ~1.5e-15 rad).
        let converged = (sin_l - sin_l_prev).abs().max((cos_l - cos_l_prev).abs()) < 1e-15;
        (sin_l_prev, cos_l_prev) = (sin_l, cos_l);
        if converged {
            break;
        }
    }
    let lat_rad = num.atan2(den);
    let (sin_l, cos_l) = lat_rad.sin_cos();
    let h_m = p * cos_l + z * sin_l - WGS84_A_M * (1.0 - WGS84_E2 * sin_l * sin_l).sqrt();
    Geodetic {
        lat_deg: lat_rad.to_degrees(),
        lon_deg: lon_rad.to_degrees(),
        h_ellipsoid_m: h_m,
    }
}

/// Rotation taking ECEF vectors to the East-North-Up frame at a geodetic position.
pub fn rot_enu_from_ecef_at(g: &Geodetic) -> Rotation3<f64> {
    let (sin_lat, cos_lat) = g.lat_deg.to_radians().sin_cos();
    let (sin_lon, cos_lon) = g.lon_deg.to_radians().sin_cos();
    #[rustfmt::skip]
    let m = Matrix3::new(
        -sin_lon,            cos_lon,           0.0,
        -sin_lat * cos_lon, -sin_lat * sin_lon, cos_lat,
         cos_lat * cos_lon,  cos_lat * sin_lon, sin_lat,
    );
    Rotation3::from_matrix_unchecked(m)
}

/// A local tangent frame (ENU, and NED through [`rot_enu_from_ned`]) at a WGS84 origin.
///
/// The project's `World` frame is the ENU frame of the map origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalTangentFrame {
    origin: Geodetic,
    origin_ecef_m: Vector3<f64>,
    rot_enu_from_ecef: Rotation3<f64>,
}

impl LocalTangentFrame {
    /// The tangent frame at `origin` (exact WGS84 rotation at the origin).
    pub fn new(origin: Geodetic) -> Self {
        Self {
            origin,
            origin_ecef_m: ecef_from_geodetic(&origin),
            rot_enu_from_ecef: rot_enu_from_ecef_at(&origin),
        }
    }

    /// The WGS84 origin.
    pub fn origin(&self) -> Geodetic {
        self.origin
    }

    /// ECEF position of the origin, metres.
    pub fn origin_ecef_m(&self) -> Vector3<f64> {
        self.origin_ecef_m
    }

    /// Rotation ECEF -> ENU (`v_enu = R v_ecef`).
    pub fn rot_enu_from_ecef(&self) -> Rotation3<f64> {
        self.rot_enu_from_ecef
    }

    /// ENU position (metres) of an ECEF point (metres).
    pub fn enu_from_ecef(&self, p_ecef_m: &Vector3<f64>) -> Vector3<f64> {
        self.rot_enu_from_ecef * (p_ecef_m - self.origin_ecef_m)
    }

    /// ECEF position (metres) of an ENU point (metres).
    pub fn ecef_from_enu(&self, p_enu_m: &Vector3<f64>) -> Vector3<f64> {
        self.rot_enu_from_ecef.inverse() * p_enu_m + self.origin_ecef_m
    }

    /// ENU position (metres) of a geodetic position.
    pub fn enu_from_geodetic(&self, g: &Geodetic) -> Vector3<f64> {
        self.enu_from_ecef(&ecef_from_geodetic(g))
    }

    /// Geodetic position of an ENU point (metres).
    pub fn geodetic_from_enu(&self, p_enu_m: &Vector3<f64>) -> Geodetic {
        geodetic_from_ecef(&self.ecef_from_enu(p_enu_m))
    }

    /// NED position (metres) of a geodetic position (same origin, axes north, east, down).
    pub fn ned_from_geodetic(&self, g: &Geodetic) -> Vector3<f64> {
        rot_enu_from_ned().inverse() * self.enu_from_geodetic(g)
    }

    /// Geodetic position of a NED point (metres).
    pub fn geodetic_from_ned(&self, p_ned_m: &Vector3<f64>) -> Geodetic {
        self.geodetic_from_enu(&(rot_enu_from_ned() * p_ned_m))
    }
}
