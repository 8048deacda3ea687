//! Telemetry state: feeds [`StampedMessage`]s into the clock, the pose buffer and the trigger
//! table, and pairs frames with poses.
//!
//! Time handling: the pose buffer's axis is the **vehicle boot clock** (µs). Attitude and
//! position carry `time_boot_ms`, so they go in without any clock offset, and a boot-stamped
//! CAMERA_TRIGGER (PX4) is paired without one too: offset estimation errors cannot move a frame
//! relative to its poses. Only UNIX-stamped inputs (a UNIX `time_usec`, `frames.csv` rows, GNSS
//! reports with UNIX time) are mapped with the [`ClockSync`] offset; while none is known they wait
//! in a bounded queue ([`IngestConfig::max_pending`], overflow counted). A vehicle reboot (boot
//! time going backwards) restarts the axis: the buffer, the trigger table (image sequence numbers
//! restart with the autopilot) and the clock estimate are cleared and the reboot is counted.
//!
//! ATTITUDE is a fallback: it is used only when no ATTITUDE_QUATERNION arrived within
//! [`IngestConfig::attitude_quaternion_timeout_us`] (vehicle time).

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};

use mapdelta_geom::geodesy::Geodetic;
use serde::{Deserialize, Serialize};

use crate::buffer::{AltitudeSource, PoseBuffer, PoseBufferConfig, PoseReject, VehiclePose};
use crate::clock::{BootObservation, ClockConfig, ClockSync, TimeSource};
use crate::message::{
    telemetry_from_message, GpsRaw, Heartbeat, SourceFilter, StampedMessage, Telemetry, VehicleTime,
};
use crate::rig::{CameraPose, RigConfig};

/// Which message gives the vehicle position.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PositionSource {
    /// GLOBAL_POSITION_INT (the autopilot's fused estimate; AMSL altitude).
    #[default]
    GlobalPositionInt,
    /// GPS_RAW_INT (the receiver's solution; `alt_ellipsoid` when present).
    GpsRawInt,
}

/// Settings of the telemetry state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// Accept only this sender.
    pub filter: SourceFilter,
    /// Clock offset estimation.
    pub clock: ClockConfig,
    /// Pose buffer.
    pub pose_buffer: PoseBufferConfig,
    /// Position source.
    pub position_source: PositionSource,
    /// Boot-stamped samples held while no clock offset is known.
    pub max_pending: usize,
    /// Triggers remembered (by sequence number).
    pub max_triggers: usize,
    /// ATTITUDE is used when no ATTITUDE_QUATERNION came within this, µs.
    pub attitude_quaternion_timeout_us: u64,
}

impl Default for IngestConfig {
    fn default() -> Self {
        Self {
            filter: SourceFilter {
                system_id: Some(1),
                component_id: Some(1),
            },
            clock: ClockConfig::default(),
            pose_buffer: PoseBufferConfig::default(),
            position_source: PositionSource::GlobalPositionInt,
            max_pending: 1024,
            max_triggers: 4096,
            attitude_quaternion_timeout_us: 500_000,
        }
    }
}

/// Invalid [`IngestConfig`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IngestConfigError {
    /// Clock section.
    #[error(transparent)]
    Clock(#[from] crate::clock::ClockConfigError),
    /// Pose buffer section.
    #[error(transparent)]
    PoseBuffer(#[from] crate::buffer::PoseBufferConfigError),
    /// A bound is zero.
    #[error("ingest.{field} must be at least 1")]
    ZeroBound {
        /// Field.
        field: &'static str,
    },
}

impl IngestConfig {
    /// Check every section.
    pub fn validate(&self) -> Result<(), IngestConfigError> {
        self.clock.validate()?;
        self.pose_buffer.validate()?;
        if self.max_pending == 0 {
            return Err(IngestConfigError::ZeroBound {
                field: "max_pending",
            });
        }
        if self.max_triggers == 0 {
            return Err(IngestConfigError::ZeroBound {
                field: "max_triggers",
            });
        }
        Ok(())
    }
}

/// Counters of the telemetry state.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct IngestStats {
    /// Messages handed in.
    pub messages: u64,
    /// Dropped by the system/component filter.
    pub filtered: u64,
    /// Messages of the dialect mapdelta does not use.
    pub ignored: u64,
    /// Used messages that failed checks (bad quaternion, non-finite value).
    pub invalid: u64,
    /// HEARTBEATs.
    pub heartbeats: u64,
    /// ATTITUDE samples skipped because ATTITUDE_QUATERNION is flowing.
    pub attitude_euler_skipped: u64,
    /// ATTITUDE samples used as the fallback.
    pub attitude_euler_used: u64,
    /// ODOMETRY messages (decoded, not used for the pose).
    pub odometry: u64,
    /// LOCAL_POSITION_NED messages (decoded, not used for the pose).
    pub local_position_ned: u64,
    /// CAMERA_TRIGGERs.
    pub triggers: u64,
    /// CAMERA_IMAGE_CAPTURED messages.
    pub images_captured: u64,
    /// TIMESYNC requests from the vehicle.
    pub timesync_requests: u64,
    /// Samples that waited for a clock offset.
    pub pending_queued: u64,
    /// Waiting samples dropped (queue full).
    pub pending_dropped: u64,
    /// Vehicle reboots.
    pub reboots: u64,
}

/// A UNIX-stamped sample waiting for a clock offset.
#[derive(Debug, Clone)]
struct Pending {
    unix_us: u64,
    telemetry: Telemetry,
}

/// A frame paired with a pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairedFrame {
    /// Image sequence number.
    pub seq: u32,
    /// Exposure time (trigger + rig time offset), UNIX µs; `None` for a boot-stamped trigger
    /// while no clock offset is known (the pose does not need one).
    pub exposure_time_us: Option<u64>,
    /// Exposure time on the vehicle's boot clock (the pose buffer's axis), µs.
    pub exposure_boot_us: u64,
    /// Vehicle pose at exposure.
    pub vehicle: VehiclePose,
    /// Camera pose at exposure.
    pub camera: CameraPose,
    /// Which height the position used (goes into each detection's metadata).
    pub altitude_source: AltitudeSource,
    /// Source of the boot <-> UNIX offset used for this frame.
    pub time_source: Option<TimeSource>,
}

/// Clock, pose buffer and trigger table fed from a message stream.
#[derive(Debug, Clone)]
pub struct TelemetryState {
    cfg: IngestConfig,
    clock: ClockSync,
    buffer: PoseBuffer,
    pending: VecDeque<Pending>,
    /// seq -> exposure time as received (UNIX or boot µs mapped later).
    triggers: BTreeMap<u32, VehicleTime>,
    last_quaternion_boot_us: Option<u64>,
    last_heartbeat: Option<Heartbeat>,
    stats: IngestStats,
}

impl TelemetryState {
    /// New state for a map whose ENU origin is `origin`. Call [`IngestConfig::validate`] first.
    pub fn new(cfg: IngestConfig, origin: Geodetic) -> Self {
        Self {
            clock: ClockSync::new(cfg.clock.clone()),
            buffer: PoseBuffer::new(cfg.pose_buffer.clone(), origin),
            pending: VecDeque::new(),
            triggers: BTreeMap::new(),
            last_quaternion_boot_us: None,
            last_heartbeat: None,
            stats: IngestStats::default(),
            cfg,
        }
    }

    /// Counters.
    pub fn stats(&self) -> IngestStats {
        self.stats
    }

    /// The clock estimator.
    pub fn clock(&self) -> &ClockSync {
        &self.clock
    }

    /// The pose buffer.
    pub fn buffer(&self) -> &PoseBuffer {
        &self.buffer
    }

    /// The last HEARTBEAT.
    pub fn last_heartbeat(&self) -> Option<Heartbeat> {
        self.last_heartbeat
    }

    /// Feed one message.
    pub fn handle(&mut self, m: &StampedMessage) {
        self.stats.messages += 1;
        if !self.cfg.filter.accepts(&m.header) {
            self.stats.filtered += 1;
            return;
        }
        let telemetry = match telemetry_from_message(&m.message) {
            Ok(Some(t)) => t,
            Ok(None) => {
                self.stats.ignored += 1;
                return;
            }
            Err(e) => {
                self.stats.invalid += 1;
                tracing::debug!(error = %e, "invalid telemetry");
                return;
            }
        };
        self.handle_telemetry(m.recv_unix_us, telemetry);
    }

    /// Feed one decoded message received at `recv_unix_us` (companion clock).
    pub fn handle_telemetry(&mut self, recv_unix_us: u64, t: Telemetry) {
        match t {
            Telemetry::SystemTime {
                time_unix_us,
                time_boot_ms,
            } => {
                let obs = self.clock.on_system_time(time_unix_us, time_boot_ms);
                self.after_boot_observation(obs);
                self.flush_pending();
            }
            Telemetry::Timesync { tc1_ns, ts1_ns } => {
                if tc1_ns == 0 {
                    self.stats.timesync_requests += 1;
                } else {
                    let recv_ns = i64::try_from(recv_unix_us)
                        .unwrap_or(i64::MAX)
                        .saturating_mul(1000);
                    let reboots = self.clock.stats().reboots;
                    self.clock.on_timesync_response(tc1_ns, ts1_ns, recv_ns);
                    if self.clock.stats().reboots > reboots {
                        self.after_boot_observation(BootObservation::Reboot);
                    }
                    self.flush_pending();
                }
            }
            Telemetry::Heartbeat(h) => {
                self.stats.heartbeats += 1;
                self.last_heartbeat = Some(h);
            }
            Telemetry::Odometry(_) => self.stats.odometry += 1,
            Telemetry::LocalPositionNed(_) => self.stats.local_position_ned += 1,
            other => self.timed_sample(recv_unix_us, other),
        }
    }

    fn after_boot_observation(&mut self, obs: BootObservation) {
        if obs == BootObservation::Reboot {
            self.stats.reboots += 1;
            self.triggers.clear();
            self.pending.clear();
            self.buffer.clear();
            self.last_quaternion_boot_us = None;
            tracing::warn!("vehicle reboot detected: clock offset, poses and trigger table reset");
        }
    }

    fn sample_time(t: &Telemetry) -> Option<VehicleTime> {
        match t {
            Telemetry::Attitude(a) => Some(a.time),
            Telemetry::GlobalPosition(p) => Some(p.time),
            Telemetry::GpsRaw(g) => Some(g.time),
            Telemetry::CameraTrigger(c) => Some(c.time),
            Telemetry::CameraImageCaptured(c) => Some(c.time),
            _ => None,
        }
    }

    fn carries_message_time(t: &Telemetry) -> bool {
        matches!(
            t,
            Telemetry::Attitude(_)
                | Telemetry::GlobalPosition(_)
                | Telemetry::CameraImageCaptured(_)
        )
    }

    fn timed_sample(&mut self, recv_unix_us: u64, t: Telemetry) {
        let Some(time) = Self::sample_time(&t) else {
            return;
        };
        // Triggers keep their stamp as sent: they are put on the buffer's axis when paired.
        if let Telemetry::CameraTrigger(c) = &t {
            self.stats.triggers += 1;
            self.remember_trigger(c.seq, c.time);
            return;
        }
        match time {
            VehicleTime::BootUs(boot_us) => {
                // Only message times (`time_boot_ms`) drive reboot detection and the receive-stamp
                // fallback: sensor times (exposure, GNSS `time_usec`) may lag the message.
                if Self::carries_message_time(&t) {
                    let obs = self.clock.observe_boot_ms(boot_us / 1000);
                    self.after_boot_observation(obs);
                    self.clock.on_receive_stamp(recv_unix_us, boot_us / 1000);
                }
                self.flush_pending();
                self.apply(boot_us, t);
            }
            VehicleTime::UnixUs(unix_us) => match self.clock.boot_from_unix_us(unix_us) {
                Some(boot_us) => {
                    self.flush_pending();
                    self.apply(boot_us, t);
                }
                None => {
                    self.stats.pending_queued += 1;
                    if self.pending.len() >= self.cfg.max_pending {
                        self.pending.pop_front();
                        self.stats.pending_dropped += 1;
                    }
                    self.pending.push_back(Pending {
                        unix_us,
                        telemetry: t,
                    });
                }
            },
        }
    }

    fn flush_pending(&mut self) {
        if self.pending.is_empty() || self.clock.offset().is_none() {
            return;
        }
        while let Some(p) = self.pending.pop_front() {
            if let Some(boot_us) = self.clock.boot_from_unix_us(p.unix_us) {
                self.apply(boot_us, p.telemetry);
            }
        }
    }

    fn remember_trigger(&mut self, seq: u32, time: VehicleTime) {
        self.triggers.insert(seq, time);
        while self.triggers.len() > self.cfg.max_triggers {
            self.triggers.pop_first();
        }
    }

    /// Apply a sample at vehicle boot time `boot_us` (the buffer's time axis).
    fn apply(&mut self, boot_us: u64, t: Telemetry) {
        match t {
            Telemetry::Attitude(a) => {
                if a.from_euler {
                    let quat_recent = self.last_quaternion_boot_us.is_some_and(|q| {
                        boot_us.abs_diff(q) <= self.cfg.attitude_quaternion_timeout_us
                    });
                    if quat_recent {
                        self.stats.attitude_euler_skipped += 1;
                        return;
                    }
                    self.stats.attitude_euler_used += 1;
                } else {
                    self.last_quaternion_boot_us = Some(
                        self.last_quaternion_boot_us
                            .map_or(boot_us, |q| q.max(boot_us)),
                    );
                }
                self.buffer.push_attitude(boot_us, a.q_ned_from_body);
            }
            Telemetry::GlobalPosition(p)
                if self.cfg.position_source == PositionSource::GlobalPositionInt =>
            {
                self.buffer
                    .push_position_amsl(boot_us, p.lat_deg, p.lon_deg, p.alt_amsl_m);
            }
            Telemetry::GpsRaw(g) => self.apply_gps(boot_us, &g),
            Telemetry::CameraImageCaptured(c) => {
                self.stats.images_captured += 1;
                if c.success {
                    if let Ok(seq) = u32::try_from(c.image_index) {
                        // CAMERA_TRIGGER wins when both report the same image.
                        self.triggers
                            .entry(seq)
                            .or_insert(VehicleTime::BootUs(boot_us));
                    }
                }
            }
            _ => {}
        }
    }

    fn apply_gps(&mut self, boot_us: u64, g: &GpsRaw) {
        let separation = g.alt_ellipsoid_m.map(|e| e - g.alt_amsl_m);
        self.buffer
            .push_fix(boot_us, g.instance, g.fix, g.h_acc_m, g.v_acc_m, separation);
        if self.cfg.position_source == PositionSource::GpsRawInt && g.instance == 0 {
            match g.alt_ellipsoid_m {
                Some(h) => self.buffer.push_position_ellipsoidal(
                    boot_us,
                    g.lat_deg,
                    g.lon_deg,
                    h,
                    AltitudeSource::GnssEllipsoid,
                ),
                None => self
                    .buffer
                    .push_position_amsl(boot_us, g.lat_deg, g.lon_deg, g.alt_amsl_m),
            }
        }
    }

    /// Trigger time of the frame with this image sequence number, from the trigger table
    /// (CAMERA_TRIGGER, else CAMERA_IMAGE_CAPTURED), without the rig offset, as sent.
    pub fn trigger_time(&self, seq: u32) -> Result<VehicleTime, PoseReject> {
        self.triggers
            .get(&seq)
            .copied()
            .ok_or(PoseReject::TriggerNotSeen { seq })
    }

    /// Pair the frame with image sequence `seq` via its trigger.
    pub fn pair_trigger(&self, seq: u32, rig: &RigConfig) -> Result<PairedFrame, PoseReject> {
        let t = self.trigger_time(seq)?;
        self.pair_at(seq, t, rig)
    }

    /// Pair a frame whose trigger time is known (a `frames.csv` row: UNIX µs, or a boot time
    /// below 1e15 µs).
    pub fn pair_frame(
        &self,
        seq: u32,
        time_usec: u64,
        rig: &RigConfig,
    ) -> Result<PairedFrame, PoseReject> {
        self.pair_at(seq, VehicleTime::from_time_usec(time_usec), rig)
    }

    /// Is the pose at this trigger time settled (both streams hold a later sample)? A live
    /// pipeline waits for this so that it interpolates rather than extrapolates.
    pub fn pose_settled(&self, time: VehicleTime) -> bool {
        let boot = match time {
            VehicleTime::BootUs(b) => Some(b),
            VehicleTime::UnixUs(u) => self.clock.boot_from_unix_us(u),
        };
        boot.is_some_and(|b| self.buffer.has_samples_after(b))
    }

    fn pair_at(
        &self,
        seq: u32,
        trigger: VehicleTime,
        rig: &RigConfig,
    ) -> Result<PairedFrame, PoseReject> {
        let offset = self.clock.offset();
        // The buffer's axis is boot time: a boot-stamped trigger needs no clock at all.
        let (trigger_boot_us, time_source) = match trigger {
            VehicleTime::BootUs(b) => (b, None),
            VehicleTime::UnixUs(u) => (
                self.clock.boot_from_unix_us(u).ok_or(PoseReject::NoClock)?,
                offset.map(|o| o.source),
            ),
        };
        let exposure_boot_us = rig
            .exposure_time_us(trigger_boot_us)
            .ok_or(PoseReject::NoClock)?;
        let exposure_time_us = match trigger {
            VehicleTime::UnixUs(u) => rig.exposure_time_us(u),
            VehicleTime::BootUs(_) => self
                .clock
                .unix_from_boot_us(exposure_boot_us)
                .map(|(u, _)| u),
        };
        let vehicle = self.buffer.pose_at(exposure_boot_us)?;
        Ok(PairedFrame {
            seq,
            exposure_time_us,
            exposure_boot_us,
            camera: rig.camera_pose(&vehicle),
            altitude_source: vehicle.altitude_source,
            vehicle,
            time_source: time_source.or(offset.map(|o| o.source)),
        })
    }
}

/// One row of a recorded flight's `frames.csv` (`seq,time_usec,filename`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameRow {
    /// Image sequence number (= CAMERA_TRIGGER seq).
    pub seq: u32,
    /// Exposure (trigger) time, UNIX µs.
    pub time_usec: u64,
    /// Image path relative to the flight directory.
    pub filename: String,
}

/// A malformed `frames.csv`.
#[derive(Debug, thiserror::Error)]
pub enum FramesCsvError {
    /// The path is not a readable regular file (a FIFO or device is refused, never waited
    /// on); the error names the file.
    #[error(transparent)]
    File(#[from] mapdelta_files::FileError),
    /// Reading failed.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// A line is malformed.
    #[error("{path}:{line}: {reason}")]
    Line {
        /// File.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        reason: String,
    },
}

/// Largest `frames.csv` read, bytes (a day of frames at 30 Hz is about 100 MB).
pub const MAX_FRAMES_CSV_BYTES: u64 = 256 << 20;

/// Read `frames.csv` (header `seq,time_usec,filename`).
pub fn read_frames_csv(path: &Path) -> Result<Vec<FrameRow>, FramesCsvError> {
    let bytes = mapdelta_files::read_regular(path, MAX_FRAMES_CSV_BYTES, "frames.csv")?;
    let text = String::from_utf8(bytes).map_err(|e| FramesCsvError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, e.utf8_error()),
    })?;
    parse_frames_csv(&text, path)
}

/// Parse `frames.csv` text; `path` names it in errors.
pub fn parse_frames_csv(text: &str, path: &Path) -> Result<Vec<FrameRow>, FramesCsvError> {
    let err = |line: usize, reason: String| FramesCsvError::Line {
        path: path.to_path_buf(),
        line,
        reason,
    };
    let mut rows = Vec::new();
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h.trim() == "seq,time_usec,filename" => {}
        Some((_, h)) => {
            return Err(err(
                1,
                format!("expected header seq,time_usec,filename, got {h:?}"),
            ))
        }
        None => return Err(err(1, "empty file".into())),
    }
    let mut last_time: Option<(usize, u64)> = None;
    for (i, line) in lines {
        let n = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        let [seq, t, name] = fields[..] else {
            return Err(err(
                n,
                format!(
                    "expected 3 fields seq,time_usec,filename, got {} in {line:?} (a file name cannot hold a comma)",
                    fields.len()
                ),
            ));
        };
        let seq = seq
            .trim()
            .parse::<u32>()
            .map_err(|e| err(n, format!("seq {seq:?}: {e}")))?;
        let time_usec = t
            .trim()
            .parse::<u64>()
            .map_err(|e| err(n, format!("time_usec {t:?}: {e}")))?;
        if let Some((prev_line, prev)) = last_time {
            if time_usec < prev {
                return Err(err(
                    n,
                    format!("time_usec {time_usec} is earlier than line {prev_line}'s {prev}: rows must be in capture order"),
                ));
            }
        }
        last_time = Some((n, time_usec));
        rows.push(FrameRow {
            seq,
            time_usec,
            filename: name.trim().to_string(),
        });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::{
        Attitude, CameraImageCaptured, CameraTrigger, FixQuality, GlobalPosition,
    };
    use nalgebra::{UnitQuaternion, Vector3};

    const OFF_US: u64 = 1_717_000_000_000_000;

    fn origin() -> Geodetic {
        Geodetic {
            lat_deg: 30.2862,
            lon_deg: -97.7365,
            h_ellipsoid_m: 180.0,
        }
    }

    fn rig() -> RigConfig {
        RigConfig::from_toml_str(
            include_str!("../../../config/rig.toml"),
            Path::new("config/rig.toml"),
        )
        .expect("rig")
    }

    fn attitude(boot_ms: u32, yaw: f64, from_euler: bool) -> Telemetry {
        Telemetry::Attitude(Attitude {
            time: VehicleTime::from_boot_ms(boot_ms),
            q_ned_from_body: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            body_rates_rad_s: Vector3::zeros(),
            from_euler,
        })
    }

    fn position(boot_ms: u32) -> Telemetry {
        Telemetry::GlobalPosition(GlobalPosition {
            time: VehicleTime::from_boot_ms(boot_ms),
            lat_deg: 30.2862,
            lon_deg: -97.7365,
            alt_amsl_m: 182.0,
            relative_alt_m: 2.0,
            vel_ned_m_s: Vector3::zeros(),
        })
    }

    fn gps(time: VehicleTime, fix: FixQuality) -> Telemetry {
        Telemetry::GpsRaw(GpsRaw {
            instance: 0,
            time,
            fix,
            lat_deg: 30.2862,
            lon_deg: -97.7365,
            alt_amsl_m: 182.0,
            alt_ellipsoid_m: None,
            h_acc_m: Some(0.02),
            v_acc_m: Some(0.03),
            satellites: Some(20),
        })
    }

    #[test]
    fn attitude_euler_is_only_a_fallback() {
        let mut s = TelemetryState::new(IngestConfig::default(), origin());
        for k in 0..10u32 {
            s.handle_telemetry(0, attitude(1000 + 20 * k, 0.5, false));
            s.handle_telemetry(0, attitude(1010 + 20 * k, 2.0, true));
        }
        assert_eq!(s.stats().attitude_euler_skipped, 10);
        // Quaternions stop: ATTITUDE takes over after the timeout.
        s.handle_telemetry(0, attitude(3000, 2.0, true));
        assert_eq!(s.stats().attitude_euler_used, 1);
    }

    #[test]
    fn image_captured_pairs_and_unix_samples_wait_for_the_clock() {
        let mut s = TelemetryState::new(IngestConfig::default(), origin());
        let r = rig();
        for k in 0..50u32 {
            s.handle_telemetry(0, attitude(1000 + 20 * k, 0.1, false));
            s.handle_telemetry(0, position(1000 + 20 * k));
        }
        // A UNIX-stamped GNSS report before any offset waits.
        s.handle_telemetry(
            0,
            gps(
                VehicleTime::UnixUs(OFF_US + 1_500_000),
                FixQuality::RtkFixed,
            ),
        );
        assert_eq!(s.stats().pending_queued, 1);
        // A UNIX-stamped frame cannot be paired yet.
        assert_eq!(
            s.pair_frame(0, OFF_US + 1_500_000, &r),
            Err(PoseReject::NoClock)
        );
        s.handle_telemetry(
            0,
            Telemetry::CameraImageCaptured(CameraImageCaptured {
                time: VehicleTime::from_boot_ms(1500),
                image_index: 7,
                success: true,
            }),
        );
        // Boot-stamped capture, but no fix report yet (it waits for the clock).
        assert!(matches!(
            s.pair_trigger(7, &r),
            Err(PoseReject::NoFixInfo { .. })
        ));
        s.handle_telemetry(
            0,
            Telemetry::SystemTime {
                time_unix_us: OFF_US + 1_600_000,
                time_boot_ms: 1600,
            },
        );
        let p = s
            .pair_trigger(7, &r)
            .expect("paired after the clock arrived");
        assert_eq!(p.exposure_boot_us, 1_500_000);
        assert_eq!(p.exposure_time_us, Some(OFF_US + 1_500_000));
        assert_eq!(p.time_source, Some(TimeSource::SystemTime));
        assert_eq!(
            s.pair_frame(7, OFF_US + 1_500_000, &r)
                .map(|q| q.exposure_boot_us),
            Ok(1_500_000)
        );
        assert!(s.pose_settled(VehicleTime::BootUs(1_500_000)));
        assert!(!s.pose_settled(VehicleTime::BootUs(2_500_000)));
        // Unknown trigger and a poor fix are typed drops.
        assert_eq!(
            s.pair_trigger(8, &r),
            Err(PoseReject::TriggerNotSeen { seq: 8 })
        );
        s.handle_telemetry(0, gps(VehicleTime::BootUs(1_400_000), FixQuality::Fix3d));
        assert!(matches!(
            s.pair_trigger(7, &r),
            Err(PoseReject::FixTooPoor {
                fix: FixQuality::Fix3d,
                ..
            })
        ));
        assert_eq!(
            s.pair_trigger(7, &r).map_err(|e| e.reason()),
            Err("fix_too_poor")
        );
        s.handle_telemetry(
            0,
            Telemetry::CameraTrigger(CameraTrigger {
                time: VehicleTime::BootUs(9_000_000),
                seq: 9,
            }),
        );
        assert!(matches!(
            s.pair_trigger(9, &r),
            Err(PoseReject::TooFarExtrapolation { .. })
        ));
    }

    #[test]
    fn frames_csv_errors_name_the_line() {
        let p = Path::new("frames.csv");
        let ok = parse_frames_csv(
            "seq,time_usec,filename\n0,1717254601936598,frames/0000.jpg\n",
            p,
        )
        .expect("ok");
        assert_eq!(ok[0].filename, "frames/0000.jpg");
        let bad = parse_frames_csv(
            "seq,time_usec,filename\n0,1717254601936598,a.jpg\nx,1,b.jpg\n",
            p,
        )
        .map(|_| ())
        .expect_err("bad seq");
        assert!(bad.to_string().starts_with("frames.csv:3: seq"), "{bad}");
        assert!(parse_frames_csv("a,b\n", p).is_err());
        let extra = parse_frames_csv(
            "seq,time_usec,filename\n0,1717254601936598,frames/0000.jpg,x\n",
            p,
        )
        .map(|_| ())
        .expect_err("a fourth column is not part of the file name");
        assert!(
            extra
                .to_string()
                .starts_with("frames.csv:2: expected 3 fields"),
            "{extra}"
        );
        let order = parse_frames_csv(
            "seq,time_usec,filename\n0,1717254601936598,a.jpg\n1,1717254600000000,b.jpg\n",
            p,
        )
        .map(|_| ())
        .expect_err("time going backwards");
        assert!(
            order
                .to_string()
                .starts_with("frames.csv:3: time_usec 1717254600000000 is earlier than line 2's"),
            "{order}"
        );
    }
}

#[cfg(test)]
mod config_tests {
    use super::*;

    #[test]
    fn config_from_toml_with_defaults_and_validation() {
        let cfg: IngestConfig = toml::from_str(
            r#"
            position_source = "gps_raw_int"
            [filter]
            system_id = 2
            [pose_buffer]
            max_gap_us = 100000
            geoid_separation_m = -26.5
            [pose_buffer.fix]
            required = "rtk_fixed"
            allow_rtk_float = true
            [clock]
            window = 9
            "#,
        )
        .expect("toml");
        assert_eq!(cfg.filter.system_id, Some(2));
        assert_eq!(cfg.filter.component_id, None);
        assert_eq!(cfg.pose_buffer.max_gap_us, 100_000);
        assert_eq!(cfg.pose_buffer.max_extrapolation_us, 50_000, "default kept");
        assert!(cfg.pose_buffer.fix.allow_rtk_float);
        assert_eq!(cfg.clock.window, 9);
        assert_eq!(cfg.validate(), Ok(()));
        let bad: IngestConfig = toml::from_str("[pose_buffer]\ncapacity = 1\n").expect("toml");
        assert_eq!(
            bad.validate().map_err(|e| e.to_string()),
            Err("pose_buffer.capacity: must be at least 2, got 1".into())
        );
        let unknown = toml::from_str::<IngestConfig>("[pose_buffer]\nmax_gap_ms = 1\n");
        assert!(unknown.is_err());
    }
}
