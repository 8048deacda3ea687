//! The telemetry mapdelta uses, decoded from `common` dialect messages into typed values with
//! units in their names.

use mavlink::dialects::common::{GpsFixType, MavMessage, MavModeFlag};
use mavlink::{MavHeader, MavlinkVersion, Message};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::clock::MIN_UNIX_US;

/// A vehicle time stamp: MAVLink `time_usec` fields are either UNIX epoch or time since boot,
/// told apart by magnitude (values below [`MIN_UNIX_US`] are boot times).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum VehicleTime {
    /// UNIX epoch microseconds.
    UnixUs(u64),
    /// Microseconds since the autopilot booted.
    BootUs(u64),
}

impl VehicleTime {
    /// Classify a `time_usec` value by magnitude.
    pub fn from_time_usec(time_usec: u64) -> Self {
        if time_usec >= MIN_UNIX_US {
            VehicleTime::UnixUs(time_usec)
        } else {
            VehicleTime::BootUs(time_usec)
        }
    }

    /// From a `time_boot_ms` field.
    pub fn from_boot_ms(time_boot_ms: u32) -> Self {
        VehicleTime::BootUs(u64::from(time_boot_ms) * 1000)
    }
}

/// GNSS fix quality, ordered from worst to best (for the pose buffer's fix gate).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FixQuality {
    /// No GNSS receiver / no fix.
    NoFix,
    /// 2D fix.
    Fix2d,
    /// 3D fix.
    Fix3d,
    /// DGPS/SBAS-aided 3D fix.
    Dgps,
    /// Precise point positioning.
    Ppp,
    /// RTK with float ambiguities (decimetre class).
    RtkFloat,
    /// RTK with fixed ambiguities (centimetre class); also MAVLink's STATIC.
    RtkFixed,
}

impl FixQuality {
    /// From the dialect's `GPS_FIX_TYPE`.
    pub fn from_gps_fix_type(fix: GpsFixType) -> Self {
        match fix {
            GpsFixType::GPS_FIX_TYPE_NO_GPS | GpsFixType::GPS_FIX_TYPE_NO_FIX => FixQuality::NoFix,
            GpsFixType::GPS_FIX_TYPE_2D_FIX => FixQuality::Fix2d,
            GpsFixType::GPS_FIX_TYPE_3D_FIX => FixQuality::Fix3d,
            GpsFixType::GPS_FIX_TYPE_DGPS => FixQuality::Dgps,
            GpsFixType::GPS_FIX_TYPE_PPP => FixQuality::Ppp,
            GpsFixType::GPS_FIX_TYPE_RTK_FLOAT => FixQuality::RtkFloat,
            GpsFixType::GPS_FIX_TYPE_RTK_FIXED | GpsFixType::GPS_FIX_TYPE_STATIC => {
                FixQuality::RtkFixed
            }
        }
    }
}

/// HEARTBEAT, reduced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Heartbeat {
    /// MAV_TYPE as a number (2 = quadrotor).
    pub mav_type: u32,
    /// MAV_AUTOPILOT as a number (12 = PX4).
    pub autopilot: u32,
    /// Armed flag of `base_mode`.
    pub armed: bool,
    /// Autopilot-specific mode.
    pub custom_mode: u32,
}

/// Vehicle attitude: body FRD -> NED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attitude {
    /// Sample time.
    pub time: VehicleTime,
    /// Rotation body FRD -> local NED (`v_ned = q * v_body`).
    pub q_ned_from_body: UnitQuaternion<f64>,
    /// Body rates (roll, pitch, yaw) in rad/s.
    pub body_rates_rad_s: Vector3<f64>,
    /// From ATTITUDE (Euler angles) rather than ATTITUDE_QUATERNION.
    pub from_euler: bool,
}

/// GLOBAL_POSITION_INT (fused position).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GlobalPosition {
    /// Sample time.
    pub time: VehicleTime,
    /// Latitude, degrees.
    pub lat_deg: f64,
    /// Longitude, degrees.
    pub lon_deg: f64,
    /// Altitude above mean sea level (as documented by MAVLink), metres.
    pub alt_amsl_m: f64,
    /// Altitude above home, metres.
    pub relative_alt_m: f64,
    /// Velocity north, east, down, m/s.
    pub vel_ned_m_s: Vector3<f64>,
}

/// GPS_RAW_INT (instance 0) or GPS2_RAW (instance 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpsRaw {
    /// 0 for GPS_RAW_INT, 1 for GPS2_RAW.
    pub instance: u8,
    /// Sample time.
    pub time: VehicleTime,
    /// Fix quality.
    pub fix: FixQuality,
    /// Latitude, degrees.
    pub lat_deg: f64,
    /// Longitude, degrees.
    pub lon_deg: f64,
    /// Altitude AMSL, metres.
    pub alt_amsl_m: f64,
    /// WGS84 ellipsoidal altitude, metres, when the message carries it (extension field, 0 = absent).
    pub alt_ellipsoid_m: Option<f64>,
    /// Horizontal accuracy (1 sigma), metres, when reported.
    pub h_acc_m: Option<f64>,
    /// Vertical accuracy (1 sigma), metres, when reported.
    pub v_acc_m: Option<f64>,
    /// Satellites visible (None when unknown).
    pub satellites: Option<u8>,
}

/// ODOMETRY, reduced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Odometry {
    /// Sample time.
    pub time: VehicleTime,
    /// Position in the message's frame, metres.
    pub position_m: Vector3<f64>,
    /// Orientation (body -> frame), when the quaternion is valid.
    pub q_frame_from_body: Option<UnitQuaternion<f64>>,
    /// MAV_FRAME of the position as a number.
    pub frame_id: u32,
}

/// LOCAL_POSITION_NED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalPositionNed {
    /// Sample time.
    pub time: VehicleTime,
    /// Position north, east, down from the EKF origin, metres.
    pub position_ned_m: Vector3<f64>,
    /// Velocity north, east, down, m/s.
    pub vel_ned_m_s: Vector3<f64>,
}

/// CAMERA_TRIGGER: one exposure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CameraTrigger {
    /// Exposure time.
    pub time: VehicleTime,
    /// Image sequence number.
    pub seq: u32,
}

/// CAMERA_IMAGE_CAPTURED, reduced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraImageCaptured {
    /// Capture time (UNIX when `time_utc` is set, else boot time).
    pub time: VehicleTime,
    /// Image index (counts up from 0 per capture session).
    pub image_index: i32,
    /// Capture succeeded.
    pub success: bool,
}

/// A decoded message relevant to mapdelta.
#[derive(Debug, Clone, PartialEq)]
pub enum Telemetry {
    /// HEARTBEAT.
    Heartbeat(Heartbeat),
    /// ATTITUDE_QUATERNION or ATTITUDE.
    Attitude(Attitude),
    /// GLOBAL_POSITION_INT.
    GlobalPosition(GlobalPosition),
    /// GPS_RAW_INT or GPS2_RAW.
    GpsRaw(GpsRaw),
    /// ODOMETRY.
    Odometry(Odometry),
    /// LOCAL_POSITION_NED.
    LocalPositionNed(LocalPositionNed),
    /// CAMERA_TRIGGER.
    CameraTrigger(CameraTrigger),
    /// CAMERA_IMAGE_CAPTURED.
    CameraImageCaptured(CameraImageCaptured),
    /// TIMESYNC (`tc1 == 0`: a request; else an answer).
    Timesync {
        /// Responder's time, ns (0 in a request).
        tc1_ns: i64,
        /// Requester's time, ns.
        ts1_ns: i64,
    },
    /// SYSTEM_TIME.
    SystemTime {
        /// Vehicle UNIX time, µs (0 when unknown).
        time_unix_us: u64,
        /// Vehicle boot time, ms.
        time_boot_ms: u32,
    },
}

/// A message that cannot be used (reason for the counters).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TelemetryError {
    /// The attitude quaternion is zero or not finite.
    #[error("{message}: attitude quaternion is zero or not finite")]
    BadQuaternion {
        /// Message name.
        message: &'static str,
    },
    /// A float field is not finite.
    #[error("{message}: field {field} is not finite")]
    NotFinite {
        /// Message name.
        message: &'static str,
        /// Field name.
        field: &'static str,
    },
}

fn unit_quaternion_wxyz(
    message: &'static str,
    w: f32,
    x: f32,
    y: f32,
    z: f32,
) -> Result<UnitQuaternion<f64>, TelemetryError> {
    let q = Quaternion::new(f64::from(w), f64::from(x), f64::from(y), f64::from(z));
    let n = q.norm();
    if !n.is_finite() || n < 1e-6 {
        return Err(TelemetryError::BadQuaternion { message });
    }
    Ok(UnitQuaternion::from_quaternion(q))
}

fn finite3(
    message: &'static str,
    field: &'static str,
    v: [f32; 3],
) -> Result<Vector3<f64>, TelemetryError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(Vector3::new(
            f64::from(v[0]),
            f64::from(v[1]),
            f64::from(v[2]),
        ))
    } else {
        Err(TelemetryError::NotFinite { message, field })
    }
}

fn optional_mm(value: u32) -> Option<f64> {
    // 0 means "not sent" (a truncated v2 payload or a v1 frame); UINT32_MAX means unknown.
    (value != 0 && value != u32::MAX).then(|| f64::from(value) / 1000.0)
}

/// Decode the messages mapdelta uses; `Ok(None)` for any other message.
pub fn telemetry_from_message(msg: &MavMessage) -> Result<Option<Telemetry>, TelemetryError> {
    let t = match msg {
        MavMessage::HEARTBEAT(m) => Telemetry::Heartbeat(Heartbeat {
            mav_type: m.mavtype as u32,
            autopilot: m.autopilot as u32,
            armed: m
                .base_mode
                .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
            custom_mode: m.custom_mode,
        }),
        MavMessage::ATTITUDE_QUATERNION(m) => Telemetry::Attitude(Attitude {
            time: VehicleTime::from_boot_ms(m.time_boot_ms),
            q_ned_from_body: unit_quaternion_wxyz("ATTITUDE_QUATERNION", m.q1, m.q2, m.q3, m.q4)?,
            body_rates_rad_s: finite3(
                "ATTITUDE_QUATERNION",
                "rates",
                [m.rollspeed, m.pitchspeed, m.yawspeed],
            )?,
            from_euler: false,
        }),
        MavMessage::ATTITUDE(m) => {
            let rpy = finite3("ATTITUDE", "roll/pitch/yaw", [m.roll, m.pitch, m.yaw])?;
            Telemetry::Attitude(Attitude {
                time: VehicleTime::from_boot_ms(m.time_boot_ms),
                // Aerospace z-y-x Euler angles: R_ned_body = Rz(yaw) Ry(pitch) Rx(roll).
                q_ned_from_body: UnitQuaternion::from_euler_angles(rpy.x, rpy.y, rpy.z),
                body_rates_rad_s: finite3(
                    "ATTITUDE",
                    "rates",
                    [m.rollspeed, m.pitchspeed, m.yawspeed],
                )?,
                from_euler: true,
            })
        }
        MavMessage::GLOBAL_POSITION_INT(m) => Telemetry::GlobalPosition(GlobalPosition {
            time: VehicleTime::from_boot_ms(m.time_boot_ms),
            lat_deg: f64::from(m.lat) * 1e-7,
            lon_deg: f64::from(m.lon) * 1e-7,
            alt_amsl_m: f64::from(m.alt) * 1e-3,
            relative_alt_m: f64::from(m.relative_alt) * 1e-3,
            vel_ned_m_s: Vector3::new(
                f64::from(m.vx) * 0.01,
                f64::from(m.vy) * 0.01,
                f64::from(m.vz) * 0.01,
            ),
        }),
        MavMessage::GPS_RAW_INT(m) => Telemetry::GpsRaw(GpsRaw {
            instance: 0,
            time: VehicleTime::from_time_usec(m.time_usec),
            fix: FixQuality::from_gps_fix_type(m.fix_type),
            lat_deg: f64::from(m.lat) * 1e-7,
            lon_deg: f64::from(m.lon) * 1e-7,
            alt_amsl_m: f64::from(m.alt) * 1e-3,
            alt_ellipsoid_m: (m.alt_ellipsoid != 0).then(|| f64::from(m.alt_ellipsoid) * 1e-3),
            h_acc_m: optional_mm(m.h_acc),
            v_acc_m: optional_mm(m.v_acc),
            satellites: (m.satellites_visible != u8::MAX).then_some(m.satellites_visible),
        }),
        MavMessage::GPS2_RAW(m) => Telemetry::GpsRaw(GpsRaw {
            instance: 1,
            time: VehicleTime::from_time_usec(m.time_usec),
            fix: FixQuality::from_gps_fix_type(m.fix_type),
            lat_deg: f64::from(m.lat) * 1e-7,
            lon_deg: f64::from(m.lon) * 1e-7,
            alt_amsl_m: f64::from(m.alt) * 1e-3,
            alt_ellipsoid_m: (m.alt_ellipsoid != 0).then(|| f64::from(m.alt_ellipsoid) * 1e-3),
            h_acc_m: optional_mm(m.h_acc),
            v_acc_m: optional_mm(m.v_acc),
            satellites: (m.satellites_visible != u8::MAX).then_some(m.satellites_visible),
        }),
        MavMessage::ODOMETRY(m) => Telemetry::Odometry(Odometry {
            time: VehicleTime::from_time_usec(m.time_usec),
            position_m: finite3("ODOMETRY", "x/y/z", [m.x, m.y, m.z])?,
            q_frame_from_body: unit_quaternion_wxyz("ODOMETRY", m.q[0], m.q[1], m.q[2], m.q[3])
                .ok(),
            frame_id: m.frame_id as u32,
        }),
        MavMessage::LOCAL_POSITION_NED(m) => Telemetry::LocalPositionNed(LocalPositionNed {
            time: VehicleTime::from_boot_ms(m.time_boot_ms),
            position_ned_m: finite3("LOCAL_POSITION_NED", "x/y/z", [m.x, m.y, m.z])?,
            vel_ned_m_s: finite3("LOCAL_POSITION_NED", "vx/vy/vz", [m.vx, m.vy, m.vz])?,
        }),
        MavMessage::CAMERA_TRIGGER(m) => Telemetry::CameraTrigger(CameraTrigger {
            time: VehicleTime::from_time_usec(m.time_usec),
            seq: m.seq,
        }),
        MavMessage::CAMERA_IMAGE_CAPTURED(m) => {
            Telemetry::CameraImageCaptured(CameraImageCaptured {
                time: if m.time_utc >= MIN_UNIX_US {
                    VehicleTime::UnixUs(m.time_utc)
                } else {
                    VehicleTime::from_boot_ms(m.time_boot_ms)
                },
                image_index: m.image_index,
                success: m.capture_result.bits() == 1,
            })
        }
        MavMessage::TIMESYNC(m) => Telemetry::Timesync {
            tc1_ns: m.tc1,
            ts1_ns: m.ts1,
        },
        MavMessage::SYSTEM_TIME(m) => Telemetry::SystemTime {
            time_unix_us: m.time_unix_usec,
            time_boot_ms: m.time_boot_ms,
        },
        _ => return Ok(None),
    };
    Ok(Some(t))
}

/// Where a message came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// A `.tlog` record starting at this byte offset.
    TlogOffset(u64),
    /// A live link.
    Live,
}

/// One received message with its receive stamp: what both the `.tlog` reader and a live link
/// yield.
#[derive(Debug, Clone)]
pub struct StampedMessage {
    /// Receive time on the companion (or ground station) clock, UNIX epoch µs.
    pub recv_unix_us: u64,
    /// Sender and sequence number.
    pub header: MavHeader,
    /// Protocol version of the frame.
    pub version: MavlinkVersion,
    /// The message.
    pub message: MavMessage,
    /// Where it came from.
    pub origin: Origin,
}

impl StampedMessage {
    /// MAVLink message id.
    pub fn message_id(&self) -> u32 {
        self.message.message_id()
    }
}

/// Accept only messages from one system and/or component (`None` = any).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SourceFilter {
    /// Accepted system id.
    pub system_id: Option<u8>,
    /// Accepted component id.
    pub component_id: Option<u8>,
}

impl SourceFilter {
    /// Does a message with this header pass?
    pub fn accepts(&self, header: &MavHeader) -> bool {
        self.system_id
            .is_none_or(|s| u32::from(s) == header.system_id)
            && self.component_id.is_none_or(|c| c == header.component_id)
    }
}
