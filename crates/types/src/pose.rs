//! [`PoseUncertainty`]: how well the navigation system knows the camera pose.

/// Pose uncertainty as a navigation system reports it (CDGNSS + attitude filter).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseUncertainty {
    /// 1-σ of the camera centre per ENU axis, metres.
    pub sigma_position_enu_m: [f64; 3],
    /// 1-σ of the attitude per axis (isotropic), radians.
    pub sigma_attitude_rad: f64,
}

impl PoseUncertainty {
    /// The fixture's CDGNSS-like error: 2 cm per ENU axis, 0.2° per axis.
    pub const CDGNSS: PoseUncertainty = PoseUncertainty {
        sigma_position_enu_m: [0.02, 0.02, 0.02],
        sigma_attitude_rad: 0.2 * std::f64::consts::PI / 180.0,
    };
}
