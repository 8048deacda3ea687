//! A bounded, time-indexed buffer of vehicle attitude, position and GNSS fix samples, queried
//! with [`PoseBuffer::pose_at`].
//!
//! * Times are microseconds on one monotonic axis; [`crate::ingest::TelemetryState`] uses the
//!   vehicle's boot clock, so boot-stamped samples and triggers need no clock offset at all.
//! * Position: interpolated linearly in the map's local ENU frame (converted from WGS84 at
//!   insertion through `mapdelta_geom::geodesy`); ellipsoidal height = `alt_amsl + N`, where `N`
//!   is the geoid separation measured by the GNSS receiver (`alt_ellipsoid - alt` of the latest
//!   GPS_RAW_INT / GPS2_RAW that carried `alt_ellipsoid`) or else the configured
//!   [`PoseBufferConfig::geoid_separation_m`]; each sample records which ([`AltitudeSource`]).
//! * Attitude: slerp between the two neighbouring samples (shortest arc).
//! * Outside the sampled span a pose is extrapolated at most
//!   [`PoseBufferConfig::max_extrapolation_us`] (position with the last velocity, attitude held);
//!   between two samples further apart than [`PoseBufferConfig::max_gap_us`] it is refused.
//! * Fix gate: the worst GNSS fix within [`FixGateConfig::max_fix_age_us`] of the query (best of
//!   the receivers) must satisfy [`FixGateConfig`]; its `h_acc`/`v_acc` give the position sigma.
//!
//! A query that cannot give a trustworthy pose returns a typed [`PoseReject`]: it is never answered
//! with a wrong pose.

use std::collections::VecDeque;

use mapdelta_geom::geodesy::{Geodetic, LocalTangentFrame};
use mapdelta_geom::pose::{Body, Pose, World};
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::message::FixQuality;

/// Which height went into a position.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AltitudeSource {
    /// Ellipsoidal height from the receiver (`alt_ellipsoid`, directly or as a measured geoid
    /// separation applied to the AMSL altitude).
    GnssEllipsoid,
    /// AMSL altitude plus the configured geoid separation.
    ConfiguredGeoidSeparation,
}

/// The sample streams of the buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stream {
    /// Attitude samples.
    Attitude,
    /// Position samples.
    Position,
}

/// Why no pose is given for a time (one counter per variant in the pipeline).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum PoseReject {
    /// The stream has no samples at all.
    #[error("no {stream:?} samples")]
    NoData {
        /// Stream.
        stream: Stream,
    },
    /// The query falls between two samples too far apart.
    #[error("{stream:?} gap of {gap_us} us around the query (max {max_gap_us} us)")]
    Gap {
        /// Stream.
        stream: Stream,
        /// Spacing of the bracketing samples.
        gap_us: u64,
        /// Configured maximum.
        max_gap_us: u64,
    },
    /// The query is too far before the first or after the last sample.
    #[error("{stream:?} would be extrapolated {by_us} us (limit {limit_us} us)")]
    TooFarExtrapolation {
        /// Stream.
        stream: Stream,
        /// Distance to the nearest sample.
        by_us: u64,
        /// Configured limit.
        limit_us: u64,
    },
    /// No GNSS fix report near the query time.
    #[error("no GNSS fix report within {max_age_us} us")]
    NoFixInfo {
        /// Configured maximum age.
        max_age_us: u64,
    },
    /// The fix is worse than required.
    #[error("GNSS fix {fix:?} is worse than required ({required:?})")]
    FixTooPoor {
        /// Fix near the query.
        fix: FixQuality,
        /// Required fix.
        required: FixQuality,
    },
    /// The frame's time stamp is a boot time and no boot -> UNIX offset is known yet.
    #[error("no vehicle clock offset yet")]
    NoClock,
    /// No CAMERA_TRIGGER / CAMERA_IMAGE_CAPTURED was seen for this sequence number.
    #[error("no trigger seen for image sequence {seq}")]
    TriggerNotSeen {
        /// Sequence number.
        seq: u32,
    },
}

impl PoseReject {
    /// Stable snake_case name for counters and logs.
    pub fn reason(&self) -> &'static str {
        match self {
            PoseReject::NoData { .. } => "no_data",
            PoseReject::Gap { .. } => "gap",
            PoseReject::TooFarExtrapolation { .. } => "too_far_extrapolation",
            PoseReject::NoFixInfo { .. } => "no_fix_info",
            PoseReject::FixTooPoor { .. } => "fix_too_poor",
            PoseReject::NoClock => "no_clock",
            PoseReject::TriggerNotSeen { .. } => "trigger_not_seen",
        }
    }
}

/// GNSS fix requirements and the sigmas they imply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FixGateConfig {
    /// Minimum fix accepted (default RTK fixed).
    pub required: FixQuality,
    /// Also accept RTK float (with at least the float sigmas below).
    pub allow_rtk_float: bool,
    /// Horizontal sigma floor for RTK float, metres.
    pub rtk_float_min_sigma_h_m: f64,
    /// Vertical sigma floor for RTK float, metres.
    pub rtk_float_min_sigma_v_m: f64,
    /// Fix reports further than this from the query do not count.
    pub max_fix_age_us: u64,
    /// Horizontal sigma floor for any fix, metres.
    pub min_sigma_h_m: f64,
    /// Vertical sigma floor for any fix, metres.
    pub min_sigma_v_m: f64,
    /// Horizontal sigma when the receiver reports no `h_acc`, metres.
    pub default_sigma_h_m: f64,
    /// Vertical sigma when the receiver reports no `v_acc`, metres.
    pub default_sigma_v_m: f64,
    /// Give poses without any GNSS report (indoor tests). Off by default.
    pub allow_without_fix_info: bool,
}

impl Default for FixGateConfig {
    fn default() -> Self {
        Self {
            required: FixQuality::RtkFixed,
            allow_rtk_float: false,
            rtk_float_min_sigma_h_m: 0.25,
            rtk_float_min_sigma_v_m: 0.5,
            max_fix_age_us: 1_000_000,
            min_sigma_h_m: 0.005,
            min_sigma_v_m: 0.005,
            default_sigma_h_m: 0.05,
            default_sigma_v_m: 0.1,
            allow_without_fix_info: false,
        }
    }
}

/// Settings of the pose buffer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PoseBufferConfig {
    /// Samples kept per stream (oldest dropped first). At least 2.
    pub capacity: usize,
    /// Maximum spacing of the two samples a query is interpolated between.
    pub max_gap_us: u64,
    /// Maximum extrapolation before the first / after the last sample.
    pub max_extrapolation_us: u64,
    /// Attitude sigma (per axis) given to every pose, degrees.
    pub attitude_sigma_deg: f64,
    /// Geoid separation N (ellipsoid height = AMSL + N) used when the receiver gives no
    /// `alt_ellipsoid`, metres.
    pub geoid_separation_m: f64,
    /// Fix gate.
    pub fix: FixGateConfig,
}

impl Default for PoseBufferConfig {
    fn default() -> Self {
        Self {
            capacity: 4096,
            max_gap_us: 250_000,
            max_extrapolation_us: 50_000,
            attitude_sigma_deg: 0.2,
            geoid_separation_m: 0.0,
            fix: FixGateConfig::default(),
        }
    }
}

/// Invalid [`PoseBufferConfig`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("pose_buffer.{field}: {reason}")]
pub struct PoseBufferConfigError {
    /// Field path.
    pub field: &'static str,
    /// What is wrong.
    pub reason: String,
}

impl PoseBufferConfig {
    /// Check the settings.
    pub fn validate(&self) -> Result<(), PoseBufferConfigError> {
        let err =
            |field: &'static str, reason: String| Err(PoseBufferConfigError { field, reason });
        if self.capacity < 2 {
            return err(
                "capacity",
                format!("must be at least 2, got {}", self.capacity),
            );
        }
        if self.max_gap_us == 0 {
            return err("max_gap_us", "must be > 0".into());
        }
        if !(self.attitude_sigma_deg.is_finite() && self.attitude_sigma_deg >= 0.0) {
            return err(
                "attitude_sigma_deg",
                format!("must be finite and >= 0, got {}", self.attitude_sigma_deg),
            );
        }
        if !self.geoid_separation_m.is_finite() || self.geoid_separation_m.abs() > 150.0 {
            return err(
                "geoid_separation_m",
                format!("must be within +-150 m, got {}", self.geoid_separation_m),
            );
        }
        let f = &self.fix;
        for (field, v) in [
            ("fix.rtk_float_min_sigma_h_m", f.rtk_float_min_sigma_h_m),
            ("fix.rtk_float_min_sigma_v_m", f.rtk_float_min_sigma_v_m),
            ("fix.min_sigma_h_m", f.min_sigma_h_m),
            ("fix.min_sigma_v_m", f.min_sigma_v_m),
            ("fix.default_sigma_h_m", f.default_sigma_h_m),
            ("fix.default_sigma_v_m", f.default_sigma_v_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return err(field, format!("must be finite and > 0, got {v}"));
            }
        }
        Ok(())
    }
}

/// Vehicle pose at a time, with its uncertainty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehiclePose {
    /// Query time on the buffer's axis (vehicle boot µs in [`crate::ingest::TelemetryState`]).
    pub time_us: u64,
    /// Body origin in the map's ENU frame, metres.
    pub position_enu_m: Vector3<f64>,
    /// Attitude body FRD -> NED.
    pub q_ned_from_body: UnitQuaternion<f64>,
    /// Position sigma per ENU axis (east, north, up), metres.
    pub sigma_position_enu_m: Vector3<f64>,
    /// Attitude sigma per axis, radians.
    pub sigma_attitude_rad: f64,
    /// GNSS fix the sigma is based on (None when poses without fix info are allowed).
    pub fix: Option<FixQuality>,
    /// Height source of the position samples used.
    pub altitude_source: AltitudeSource,
    /// How far outside the sampled span the pose was extrapolated (0 = interpolated), µs.
    pub extrapolated_us: u64,
}

impl VehiclePose {
    /// The vehicle pose as a transform `World(ENU) <- Body(FRD)`.
    pub fn world_from_body(&self) -> Pose<World, Body> {
        Pose::world_from_body(&self.position_enu_m, &self.q_ned_from_body)
    }

    /// Position covariance (diagonal, ENU), m^2.
    pub fn position_covariance_enu_m2(&self) -> nalgebra::Matrix3<f64> {
        nalgebra::Matrix3::from_diagonal(
            &self
                .sigma_position_enu_m
                .component_mul(&self.sigma_position_enu_m),
        )
    }
}

/// Counters of the buffer.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct PoseBufferStats {
    /// Attitude samples inserted.
    pub attitude_samples: u64,
    /// Position samples inserted.
    pub position_samples: u64,
    /// Fix reports inserted.
    pub fix_samples: u64,
    /// Samples that arrived older than the newest of their stream (inserted in order).
    pub out_of_order: u64,
    /// Samples with the same time as one already held (the newer replaces it).
    pub duplicates: u64,
    /// Samples dropped because the ring was full (oldest first) or they were older than it all.
    pub evicted: u64,
}

#[derive(Debug, Clone, Copy)]
struct Timed<T> {
    t_us: u64,
    v: T,
}

#[derive(Debug, Clone, Copy)]
struct PositionValue {
    p_enu_m: Vector3<f64>,
    altitude: AltitudeSource,
}

#[derive(Debug, Clone, Copy)]
struct FixValue {
    instance: u8,
    fix: FixQuality,
    h_acc_m: Option<f64>,
    v_acc_m: Option<f64>,
}

/// Where a query time falls in a sorted ring.
enum Bracket {
    Empty,
    Exact(usize),
    Between(usize, usize),
    Before,
    After,
}

fn bracket<T>(ring: &VecDeque<Timed<T>>, t: u64) -> Bracket {
    let (Some(first), Some(last)) = (ring.front(), ring.back()) else {
        return Bracket::Empty;
    };
    if t < first.t_us {
        return Bracket::Before;
    }
    if t > last.t_us {
        return Bracket::After;
    }
    // First index with t_us >= t.
    let i = ring.partition_point(|s| s.t_us < t);
    match ring.get(i) {
        Some(s) if s.t_us == t => Bracket::Exact(i),
        Some(_) if i > 0 => Bracket::Between(i - 1, i),
        _ => Bracket::Empty,
    }
}

/// Insert keeping time order; returns (out_of_order, duplicate, evicted).
fn insert_sorted<T>(ring: &mut VecDeque<Timed<T>>, cap: usize, s: Timed<T>) -> (bool, bool, bool) {
    let newest = ring.back().map(|b| b.t_us);
    let mut evicted = false;
    let (ooo, dup) = match newest {
        None => {
            ring.push_back(s);
            (false, false)
        }
        Some(n) if s.t_us > n => {
            ring.push_back(s);
            (false, false)
        }
        Some(_) => {
            let i = ring.partition_point(|x| x.t_us < s.t_us);
            match ring.get_mut(i) {
                Some(x) if x.t_us == s.t_us => {
                    *x = s;
                    (false, true)
                }
                _ => {
                    if ring.len() >= cap && i == 0 {
                        // Older than everything in a full ring: nothing to make room for it.
                        return (true, false, true);
                    }
                    ring.insert(i, s);
                    (true, false)
                }
            }
        }
    };
    while ring.len() > cap {
        ring.pop_front();
        evicted = true;
    }
    (ooo, dup, evicted)
}

/// The pose buffer (see the module docs).
#[derive(Debug, Clone)]
pub struct PoseBuffer {
    cfg: PoseBufferConfig,
    frame: LocalTangentFrame,
    attitude: VecDeque<Timed<UnitQuaternion<f64>>>,
    position: VecDeque<Timed<PositionValue>>,
    fixes: VecDeque<Timed<FixValue>>,
    /// Latest geoid separation measured by a receiver (alt_ellipsoid - alt), metres.
    measured_geoid_separation_m: Option<f64>,
    stats: PoseBufferStats,
}

impl PoseBuffer {
    /// A buffer whose ENU frame is tangent at `origin` (the map's origin). Call
    /// [`PoseBufferConfig::validate`] first; a capacity below 2 is raised to 2.
    pub fn new(mut cfg: PoseBufferConfig, origin: Geodetic) -> Self {
        cfg.capacity = cfg.capacity.max(2);
        let cap = cfg.capacity;
        Self {
            cfg,
            frame: LocalTangentFrame::new(origin),
            attitude: VecDeque::with_capacity(cap),
            position: VecDeque::with_capacity(cap),
            fixes: VecDeque::with_capacity(cap),
            measured_geoid_separation_m: None,
            stats: PoseBufferStats::default(),
        }
    }

    /// Settings.
    pub fn config(&self) -> &PoseBufferConfig {
        &self.cfg
    }

    /// The ENU frame positions are expressed in.
    pub fn frame(&self) -> &LocalTangentFrame {
        &self.frame
    }

    /// Counters.
    pub fn stats(&self) -> PoseBufferStats {
        self.stats
    }

    fn count(&mut self, (ooo, dup, evicted): (bool, bool, bool)) {
        self.stats.out_of_order += u64::from(ooo);
        self.stats.duplicates += u64::from(dup);
        self.stats.evicted += u64::from(evicted);
    }

    /// Add an attitude sample (body FRD -> NED) at `t_us`.
    pub fn push_attitude(&mut self, t_us: u64, q_ned_from_body: UnitQuaternion<f64>) {
        self.stats.attitude_samples += 1;
        let r = insert_sorted(
            &mut self.attitude,
            self.cfg.capacity,
            Timed {
                t_us,
                v: q_ned_from_body,
            },
        );
        self.count(r);
    }

    /// Add a position sample from latitude/longitude and the AMSL altitude (GLOBAL_POSITION_INT):
    /// the height is made ellipsoidal with the measured or configured geoid separation.
    pub fn push_position_amsl(&mut self, t_us: u64, lat_deg: f64, lon_deg: f64, alt_amsl_m: f64) {
        let (n, altitude) = match self.measured_geoid_separation_m {
            Some(n) => (n, AltitudeSource::GnssEllipsoid),
            None => (
                self.cfg.geoid_separation_m,
                AltitudeSource::ConfiguredGeoidSeparation,
            ),
        };
        self.push_position_ellipsoidal(t_us, lat_deg, lon_deg, alt_amsl_m + n, altitude);
    }

    /// Add a position sample with an ellipsoidal height already known.
    pub fn push_position_ellipsoidal(
        &mut self,
        t_us: u64,
        lat_deg: f64,
        lon_deg: f64,
        h_ellipsoid_m: f64,
        altitude: AltitudeSource,
    ) {
        if !(lat_deg.is_finite() && lon_deg.is_finite() && h_ellipsoid_m.is_finite()) {
            return;
        }
        self.stats.position_samples += 1;
        let p_enu_m = self.frame.enu_from_geodetic(&Geodetic {
            lat_deg,
            lon_deg,
            h_ellipsoid_m,
        });
        let r = insert_sorted(
            &mut self.position,
            self.cfg.capacity,
            Timed {
                t_us,
                v: PositionValue { p_enu_m, altitude },
            },
        );
        self.count(r);
    }

    /// Add a GNSS fix report (GPS_RAW_INT: instance 0, GPS2_RAW: 1). `geoid_separation_m`
    /// (`alt_ellipsoid - alt`) is remembered for later AMSL positions when given.
    pub fn push_fix(
        &mut self,
        t_us: u64,
        instance: u8,
        fix: FixQuality,
        h_acc_m: Option<f64>,
        v_acc_m: Option<f64>,
        geoid_separation_m: Option<f64>,
    ) {
        self.stats.fix_samples += 1;
        if let Some(n) = geoid_separation_m.filter(|n| n.is_finite() && n.abs() <= 150.0) {
            self.measured_geoid_separation_m = Some(n);
        }
        let r = insert_sorted(
            &mut self.fixes,
            self.cfg.capacity,
            Timed {
                t_us,
                v: FixValue {
                    instance,
                    fix,
                    h_acc_m,
                    v_acc_m,
                },
            },
        );
        self.count(r);
    }

    /// Latest sample time over attitude and position (the buffer's "now").
    pub fn newest_us(&self) -> Option<u64> {
        match (self.attitude.back(), self.position.back()) {
            (Some(a), Some(p)) => Some(a.t_us.min(p.t_us)),
            _ => None,
        }
    }

    /// Do both streams hold a sample after `t_us`? (A live pipeline waits for this before
    /// querying, so that it interpolates instead of extrapolating.)
    pub fn has_samples_after(&self, t_us: u64) -> bool {
        self.newest_us().is_some_and(|n| n > t_us)
    }

    fn attitude_at(&self, t: u64) -> Result<(UnitQuaternion<f64>, u64), PoseReject> {
        let stream = Stream::Attitude;
        let ring = &self.attitude;
        match bracket(ring, t) {
            Bracket::Empty => Err(PoseReject::NoData { stream }),
            Bracket::Exact(i) => ring
                .get(i)
                .map(|s| (s.v, 0))
                .ok_or(PoseReject::NoData { stream }),
            Bracket::Between(i, j) => {
                let (Some(a), Some(b)) = (ring.get(i), ring.get(j)) else {
                    return Err(PoseReject::NoData { stream });
                };
                self.check_gap(stream, a.t_us, b.t_us)?;
                let s = (t - a.t_us) as f64 / (b.t_us - a.t_us) as f64;
                // Shortest arc: q and -q are the same rotation.
                let qb = if a.v.coords.dot(&b.v.coords) < 0.0 {
                    UnitQuaternion::new_unchecked(-b.v.into_inner())
                } else {
                    b.v
                };
                Ok((a.v.slerp(&qb, s), 0))
            }
            Bracket::Before => {
                let first = ring.front().ok_or(PoseReject::NoData { stream })?;
                let by = first.t_us - t;
                self.check_extrapolation(stream, by)?;
                Ok((first.v, by))
            }
            Bracket::After => {
                let last = ring.back().ok_or(PoseReject::NoData { stream })?;
                let by = t - last.t_us;
                self.check_extrapolation(stream, by)?;
                Ok((last.v, by))
            }
        }
    }

    fn position_at(&self, t: u64) -> Result<(PositionValue, u64), PoseReject> {
        let stream = Stream::Position;
        let ring = &self.position;
        let worse = |a: AltitudeSource, b: AltitudeSource| a.max(b);
        match bracket(ring, t) {
            Bracket::Empty => Err(PoseReject::NoData { stream }),
            Bracket::Exact(i) => ring
                .get(i)
                .map(|s| (s.v, 0))
                .ok_or(PoseReject::NoData { stream }),
            Bracket::Between(i, j) => {
                let (Some(a), Some(b)) = (ring.get(i), ring.get(j)) else {
                    return Err(PoseReject::NoData { stream });
                };
                self.check_gap(stream, a.t_us, b.t_us)?;
                let s = (t - a.t_us) as f64 / (b.t_us - a.t_us) as f64;
                Ok((
                    PositionValue {
                        p_enu_m: a.v.p_enu_m.lerp(&b.v.p_enu_m, s),
                        altitude: worse(a.v.altitude, b.v.altitude),
                    },
                    0,
                ))
            }
            Bracket::Before | Bracket::After => {
                let before = t < ring.front().map_or(0, |f| f.t_us);
                let n = ring.len();
                let (edge, inner) = if before {
                    (ring.front(), ring.get(1))
                } else {
                    (ring.back(), n.checked_sub(2).and_then(|k| ring.get(k)))
                };
                let edge = edge.ok_or(PoseReject::NoData { stream })?;
                let by = t.abs_diff(edge.t_us);
                self.check_extrapolation(stream, by)?;
                // Constant velocity from the two edge samples when they are close enough.
                let p = match inner {
                    Some(inner) if inner.t_us.abs_diff(edge.t_us) <= self.cfg.max_gap_us => {
                        let dt = edge.t_us as f64 - inner.t_us as f64;
                        let v = (edge.v.p_enu_m - inner.v.p_enu_m) / dt;
                        edge.v.p_enu_m + v * (t as f64 - edge.t_us as f64)
                    }
                    _ => edge.v.p_enu_m,
                };
                Ok((
                    PositionValue {
                        p_enu_m: p,
                        altitude: edge.v.altitude,
                    },
                    by,
                ))
            }
        }
    }

    fn check_gap(&self, stream: Stream, a: u64, b: u64) -> Result<(), PoseReject> {
        let gap_us = b - a;
        if gap_us > self.cfg.max_gap_us {
            return Err(PoseReject::Gap {
                stream,
                gap_us,
                max_gap_us: self.cfg.max_gap_us,
            });
        }
        Ok(())
    }

    fn check_extrapolation(&self, stream: Stream, by_us: u64) -> Result<(), PoseReject> {
        if by_us > self.cfg.max_extrapolation_us {
            return Err(PoseReject::TooFarExtrapolation {
                stream,
                by_us,
                limit_us: self.cfg.max_extrapolation_us,
            });
        }
        Ok(())
    }

    /// The fix state near `t`: per receiver, the worst fix (and largest accuracies) reported
    /// within the age window; then the best receiver.
    fn fix_at(&self, t: u64) -> Option<FixValue> {
        let age = self.cfg.fix.max_fix_age_us;
        let lo = t.saturating_sub(age);
        let hi = t.saturating_add(age);
        let start = self.fixes.partition_point(|s| s.t_us < lo);
        let mut per_instance: [Option<FixValue>; 2] = [None, None];
        for s in self.fixes.range(start..).take_while(|s| s.t_us <= hi) {
            let slot = &mut per_instance[usize::from(s.v.instance.min(1))];
            *slot = Some(match *slot {
                None => s.v,
                Some(w) => FixValue {
                    instance: w.instance,
                    fix: w.fix.min(s.v.fix),
                    h_acc_m: max_opt(w.h_acc_m, s.v.h_acc_m),
                    v_acc_m: max_opt(w.v_acc_m, s.v.v_acc_m),
                },
            });
        }
        per_instance.into_iter().flatten().max_by(|a, b| {
            a.fix
                .cmp(&b.fix)
                .then_with(|| cmp_acc(b.h_acc_m, a.h_acc_m))
        })
    }

    /// Forget every sample (the vehicle rebooted: its time axis restarted).
    pub fn clear(&mut self) {
        self.attitude.clear();
        self.position.clear();
        self.fixes.clear();
    }

    /// The vehicle pose at `t_us` (buffer axis), or why there is none.
    pub fn pose_at(&self, t_us: u64) -> Result<VehiclePose, PoseReject> {
        let (q, ext_q) = self.attitude_at(t_us)?;
        let (p, ext_p) = self.position_at(t_us)?;
        let gate = &self.cfg.fix;
        let (fix, sigma_h, sigma_v) = match self.fix_at(t_us) {
            None if gate.allow_without_fix_info => {
                (None, gate.default_sigma_h_m, gate.default_sigma_v_m)
            }
            None => {
                return Err(PoseReject::NoFixInfo {
                    max_age_us: gate.max_fix_age_us,
                })
            }
            Some(f) => {
                let float_ok = gate.allow_rtk_float && f.fix == FixQuality::RtkFloat;
                if f.fix < gate.required && !float_ok {
                    return Err(PoseReject::FixTooPoor {
                        fix: f.fix,
                        required: gate.required,
                    });
                }
                let mut h = f
                    .h_acc_m
                    .unwrap_or(gate.default_sigma_h_m)
                    .max(gate.min_sigma_h_m);
                let mut v = f
                    .v_acc_m
                    .unwrap_or(gate.default_sigma_v_m)
                    .max(gate.min_sigma_v_m);
                if f.fix == FixQuality::RtkFloat {
                    h = h.max(gate.rtk_float_min_sigma_h_m);
                    v = v.max(gate.rtk_float_min_sigma_v_m);
                }
                (Some(f.fix), h, v)
            }
        };
        Ok(VehiclePose {
            time_us: t_us,
            position_enu_m: p.p_enu_m,
            q_ned_from_body: q,
            sigma_position_enu_m: Vector3::new(sigma_h, sigma_h, sigma_v),
            sigma_attitude_rad: self.cfg.attitude_sigma_deg.to_radians(),
            fix,
            altitude_source: p.altitude,
            extrapolated_us: ext_q.max(ext_p),
        })
    }
}

fn max_opt(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(x), Some(y)) => Some(x.max(y)),
        (x, None) => x,
        (None, y) => y,
    }
}

/// Order accuracies, a missing one counting as worse than any reported.
fn cmp_acc(a: Option<f64>, b: Option<f64>) -> std::cmp::Ordering {
    let key = |x: Option<f64>| x.unwrap_or(f64::INFINITY);
    key(a).total_cmp(&key(b))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn origin() -> Geodetic {
        Geodetic {
            lat_deg: 30.2862,
            lon_deg: -97.7365,
            h_ellipsoid_m: 180.0,
        }
    }

    fn buffer_with_track() -> PoseBuffer {
        let mut b = PoseBuffer::new(PoseBufferConfig::default(), origin());
        for k in 0..=10u64 {
            let t = 1_000_000 + k * 100_000;
            let yaw = 0.1 * k as f64;
            b.push_attitude(t, UnitQuaternion::from_euler_angles(0.0, 0.0, yaw));
            // 1e-6 deg north per step.
            b.push_position_amsl(
                t,
                30.2862 + 1e-6 * k as f64,
                -97.7365,
                180.0 + 0.01 * k as f64,
            );
            b.push_fix(t, 0, FixQuality::RtkFixed, Some(0.02), Some(0.03), None);
        }
        b
    }

    #[test]
    fn interpolates_position_and_slerps_attitude() {
        let b = buffer_with_track();
        let p = b.pose_at(1_150_000).expect("pose");
        let p1 = b.frame().enu_from_geodetic(&Geodetic {
            lat_deg: 30.2862 + 1e-6,
            lon_deg: -97.7365,
            h_ellipsoid_m: 180.01,
        });
        let p2 = b.frame().enu_from_geodetic(&Geodetic {
            lat_deg: 30.2862 + 2e-6,
            lon_deg: -97.7365,
            h_ellipsoid_m: 180.02,
        });
        assert!((p.position_enu_m - (p1 + p2) / 2.0).norm() < 1e-9);
        let yaw = p.q_ned_from_body.euler_angles().2;
        assert!((yaw - 0.15).abs() < 1e-12, "yaw {yaw}");
        assert_eq!(p.extrapolated_us, 0);
        assert_eq!(p.fix, Some(FixQuality::RtkFixed));
        assert_eq!(p.altitude_source, AltitudeSource::ConfiguredGeoidSeparation);
        assert!((p.sigma_position_enu_m - Vector3::new(0.02, 0.02, 0.03)).norm() < 1e-12);
    }

    #[test]
    fn extrapolation_limit_and_gap() {
        let mut b = buffer_with_track();
        let last = 2_000_000;
        let p = b
            .pose_at(last + 40_000)
            .expect("within the extrapolation limit");
        assert_eq!(p.extrapolated_us, 40_000);
        assert!(matches!(
            b.pose_at(last + 60_000),
            Err(PoseReject::TooFarExtrapolation { by_us: 60_000, .. })
        ));
        assert!(matches!(
            b.pose_at(1_000_000 - 60_000),
            Err(PoseReject::TooFarExtrapolation { .. })
        ));
        // A 1 s hole in the attitude stream.
        b.push_attitude(3_000_000, UnitQuaternion::identity());
        b.push_position_amsl(3_000_000, 30.2862, -97.7365, 180.0);
        b.push_fix(
            2_500_000,
            0,
            FixQuality::RtkFixed,
            Some(0.02),
            Some(0.03),
            None,
        );
        assert!(matches!(
            b.pose_at(2_500_000),
            Err(PoseReject::Gap {
                stream: Stream::Attitude,
                gap_us: 1_000_000,
                ..
            })
        ));
    }

    #[test]
    fn fix_gate() {
        let mut b = buffer_with_track();
        b.push_fix(
            1_500_000,
            0,
            FixQuality::RtkFloat,
            Some(0.1),
            Some(0.2),
            None,
        );
        assert_eq!(
            b.pose_at(1_500_000),
            Err(PoseReject::FixTooPoor {
                fix: FixQuality::RtkFloat,
                required: FixQuality::RtkFixed
            })
        );
        let mut cfg = PoseBufferConfig::default();
        cfg.fix.allow_rtk_float = true;
        let mut f = PoseBuffer::new(cfg, origin());
        f.push_attitude(0, UnitQuaternion::identity());
        f.push_position_amsl(0, 30.2862, -97.7365, 180.0);
        assert_eq!(
            f.pose_at(0),
            Err(PoseReject::NoFixInfo {
                max_age_us: 1_000_000
            })
        );
        f.push_fix(0, 0, FixQuality::RtkFloat, Some(0.1), Some(0.2), None);
        let p = f.pose_at(0).expect("float allowed");
        assert!((p.sigma_position_enu_m - Vector3::new(0.25, 0.25, 0.5)).norm() < 1e-12);
        // A second receiver with RTK fixed wins.
        f.push_fix(0, 1, FixQuality::RtkFixed, Some(0.02), Some(0.03), None);
        assert_eq!(f.pose_at(0).expect("pose").fix, Some(FixQuality::RtkFixed));
        f.push_fix(10, 0, FixQuality::Fix3d, None, None, None);
        f.push_fix(10, 1, FixQuality::Fix3d, None, None, None);
        assert!(matches!(f.pose_at(0), Err(PoseReject::FixTooPoor { .. })));
    }

    #[test]
    fn geoid_separation_measured_then_used() {
        let mut b = PoseBuffer::new(PoseBufferConfig::default(), origin());
        b.push_fix(
            0,
            0,
            FixQuality::RtkFixed,
            Some(0.02),
            Some(0.02),
            Some(-25.0),
        );
        b.push_attitude(0, UnitQuaternion::identity());
        b.push_position_amsl(0, 30.2862, -97.7365, 205.0);
        let p = b.pose_at(0).expect("pose");
        assert_eq!(p.altitude_source, AltitudeSource::GnssEllipsoid);
        assert!(p.position_enu_m.norm() < 1e-6, "{:?}", p.position_enu_m);
    }

    #[test]
    fn out_of_order_duplicates_and_capacity() {
        let cfg = PoseBufferConfig {
            capacity: 4,
            ..PoseBufferConfig::default()
        };
        let mut b = PoseBuffer::new(cfg, origin());
        for t in [30, 10, 20, 20, 40, 50, 5] {
            b.push_attitude(t, UnitQuaternion::identity());
        }
        let s = b.stats();
        assert_eq!(s.out_of_order, 3); // 10, 20 (first), 5
        assert_eq!(s.duplicates, 1);
        assert_eq!(s.evicted, 2); // 10 evicted by 50, 5 older than a full ring
        let times: Vec<u64> = b.attitude.iter().map(|s| s.t_us).collect();
        assert_eq!(times, vec![20, 30, 40, 50]);
    }
}
