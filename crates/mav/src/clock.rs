//! Vehicle boot time -> UNIX time: a robust offset estimate from SYSTEM_TIME and TIMESYNC.
//!
//! The autopilot stamps most messages with `time_boot_ms` (milliseconds since it booted). The
//! pose buffer and the frames are on a UNIX-epoch microsecond axis, so every boot stamp is mapped
//! with `unix_us = boot_us + offset_us`. Offset samples come from three sources, used in this
//! order of preference (the best source that has samples wins):
//!
//! 1. [`TimeSource::SystemTime`]: `SYSTEM_TIME.time_unix_usec - 1000 * time_boot_ms`, the
//!    vehicle's own (GNSS-disciplined) UNIX clock. Samples with `time_unix_usec == 0` (the vehicle
//!    has no UNIX time yet) are ignored and counted.
//! 2. [`TimeSource::Timesync`]: a TIMESYNC round trip started by us (`ts1` = our clock in ns,
//!    `tc1` = vehicle boot time in ns when it answered): `offset = (ts1 + t_recv) / 2 - tc1`,
//!    rejected if the round trip took longer than [`ClockConfig::max_timesync_rtt_us`]. This is
//!    the offset to the *companion computer's* clock.
//! 3. [`TimeSource::ReceiveStamp`]: receive stamp minus boot time (biased late by the link
//!    latency, a few ms); off unless [`ClockConfig::allow_receive_stamp_fallback`].
//!
//! Each source keeps the last [`ClockConfig::window`] samples and reports their median, so single
//! outliers (a delayed SYSTEM_TIME, a TIMESYNC answered late) do not move the estimate; samples
//! further than [`ClockConfig::outlier_threshold_us`] from the current median are counted.
//!
//! A vehicle reboot shows as `time_boot_ms` going backwards by more than
//! [`ClockConfig::reboot_backstep_ms`]: every window is cleared (the old offset is meaningless for
//! the new boot) and the reboot is counted. Until a new sample arrives, boot stamps cannot be
//! mapped ([`ClockSync::unix_from_boot_us`] returns `None`).

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Where the current boot -> UNIX offset comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeSource {
    /// SYSTEM_TIME from the vehicle (its UNIX clock).
    SystemTime,
    /// TIMESYNC round trips (the companion computer's clock).
    Timesync,
    /// Receive stamps (companion clock, biased by the link latency).
    ReceiveStamp,
}

/// Settings of the offset estimator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClockConfig {
    /// Offset samples kept per source (median over them). At least 1.
    pub window: usize,
    /// A sample this far from the current median is counted as an outlier (it still enters the
    /// window; the median keeps it from mattering).
    pub outlier_threshold_us: i64,
    /// `time_boot_ms` going backwards by more than this is a reboot.
    pub reboot_backstep_ms: u64,
    /// TIMESYNC round trips longer than this are rejected.
    pub max_timesync_rtt_us: i64,
    /// Use receive stamps when neither SYSTEM_TIME nor TIMESYNC gave an offset.
    pub allow_receive_stamp_fallback: bool,
}

impl Default for ClockConfig {
    fn default() -> Self {
        Self {
            window: 15,
            outlier_threshold_us: 20_000,
            reboot_backstep_ms: 1_000,
            max_timesync_rtt_us: 50_000,
            allow_receive_stamp_fallback: false,
        }
    }
}

/// Invalid [`ClockConfig`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ClockConfigError {
    /// `window` is 0.
    #[error("clock.window must be at least 1")]
    EmptyWindow,
    /// A threshold is negative.
    #[error("clock.{field} must be positive, got {value}")]
    NotPositive {
        /// Field name.
        field: &'static str,
        /// Value found.
        value: i64,
    },
}

impl ClockConfig {
    /// Check the settings.
    pub fn validate(&self) -> Result<(), ClockConfigError> {
        if self.window == 0 {
            return Err(ClockConfigError::EmptyWindow);
        }
        for (field, value) in [
            ("outlier_threshold_us", self.outlier_threshold_us),
            ("max_timesync_rtt_us", self.max_timesync_rtt_us),
        ] {
            if value <= 0 {
                return Err(ClockConfigError::NotPositive { field, value });
            }
        }
        Ok(())
    }
}

/// Counters of the estimator.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClockStats {
    /// SYSTEM_TIME samples used.
    pub system_time_samples: u64,
    /// SYSTEM_TIME messages without UNIX time (`time_unix_usec == 0`).
    pub system_time_without_unix: u64,
    /// TIMESYNC round trips used.
    pub timesync_samples: u64,
    /// TIMESYNC answers rejected (round trip too long or negative, or not answering our request).
    pub timesync_rejected: u64,
    /// Receive-stamp samples used.
    pub receive_stamp_samples: u64,
    /// Samples further than the outlier threshold from the median.
    pub outliers: u64,
    /// Vehicle reboots detected (`time_boot_ms` went backwards).
    pub reboots: u64,
    /// Boot stamps slightly out of order (backwards, within the reboot threshold).
    pub boot_time_regressions: u64,
}

/// The current offset estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockOffset {
    /// `unix_us - boot_us`.
    pub unix_minus_boot_us: i64,
    /// Where it comes from.
    pub source: TimeSource,
}

/// What a boot-time observation meant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BootObservation {
    /// Normal (monotonic or within the tolerance).
    Normal,
    /// The vehicle rebooted: every offset was forgotten.
    Reboot,
}

#[derive(Debug, Clone, Default)]
struct OffsetWindow {
    samples: VecDeque<i64>,
}

impl OffsetWindow {
    fn median(&self) -> Option<i64> {
        if self.samples.is_empty() {
            return None;
        }
        let mut sorted: Vec<i64> = self.samples.iter().copied().collect();
        sorted.sort_unstable();
        let n = sorted.len();
        let mid = n / 2;
        if n % 2 == 1 {
            sorted.get(mid).copied()
        } else {
            // Mean of the two middle values without overflow.
            let (a, b) = (*sorted.get(mid - 1)?, *sorted.get(mid)?);
            Some(a + (b - a) / 2)
        }
    }

    /// Push a sample; returns true if it was an outlier against the previous median.
    fn push(&mut self, sample: i64, window: usize, outlier_threshold_us: i64) -> bool {
        let outlier = self.samples.len() >= 3
            && self
                .median()
                .is_some_and(|m| sample.abs_diff(m) > outlier_threshold_us.unsigned_abs());
        self.samples.push_back(sample);
        while self.samples.len() > window {
            self.samples.pop_front();
        }
        outlier
    }
}

/// Boot time -> UNIX time offset estimator (see the module docs).
#[derive(Debug, Clone)]
pub struct ClockSync {
    cfg: ClockConfig,
    system_time: OffsetWindow,
    timesync: OffsetWindow,
    receive: OffsetWindow,
    last_boot_ms: Option<u64>,
    stats: ClockStats,
}

/// Plausible UNIX time in µs: after 2001-09-09 (1e15 µs). MAVLink's rule for `time_usec` fields
/// that are "UNIX epoch or time since boot": the magnitude tells which.
pub const MIN_UNIX_US: u64 = 1_000_000_000_000_000;

impl ClockSync {
    /// A new estimator (call [`ClockConfig::validate`] first; a zero window is treated as 1).
    pub fn new(mut cfg: ClockConfig) -> Self {
        cfg.window = cfg.window.max(1);
        Self {
            cfg,
            system_time: OffsetWindow::default(),
            timesync: OffsetWindow::default(),
            receive: OffsetWindow::default(),
            last_boot_ms: None,
            stats: ClockStats::default(),
        }
    }

    /// Counters.
    pub fn stats(&self) -> ClockStats {
        self.stats
    }

    /// Note a `time_boot_ms` seen in any message; detects reboots.
    pub fn observe_boot_ms(&mut self, boot_ms: u64) -> BootObservation {
        match self.last_boot_ms {
            Some(last) if boot_ms + self.cfg.reboot_backstep_ms < last => {
                self.stats.reboots += 1;
                self.system_time = OffsetWindow::default();
                self.timesync = OffsetWindow::default();
                self.receive = OffsetWindow::default();
                self.last_boot_ms = Some(boot_ms);
                BootObservation::Reboot
            }
            Some(last) if boot_ms < last => {
                self.stats.boot_time_regressions += 1;
                BootObservation::Normal
            }
            _ => {
                self.last_boot_ms = Some(boot_ms);
                BootObservation::Normal
            }
        }
    }

    /// Feed a SYSTEM_TIME message. Returns what its boot stamp meant.
    pub fn on_system_time(&mut self, time_unix_us: u64, time_boot_ms: u32) -> BootObservation {
        let obs = self.observe_boot_ms(u64::from(time_boot_ms));
        if time_unix_us < MIN_UNIX_US {
            self.stats.system_time_without_unix += 1;
            return obs;
        }
        let Ok(unix) = i64::try_from(time_unix_us) else {
            self.stats.system_time_without_unix += 1;
            return obs;
        };
        let sample = unix - i64::from(time_boot_ms) * 1000;
        self.stats.system_time_samples += 1;
        if self
            .system_time
            .push(sample, self.cfg.window, self.cfg.outlier_threshold_us)
        {
            self.stats.outliers += 1;
        }
        obs
    }

    /// Feed a TIMESYNC *answer* (`tc1 != 0`) to a request we sent with `ts1` = our clock (UNIX
    /// ns), received at `recv_unix_ns` on the same clock. Answers whose `ts1` is not a UNIX time
    /// (someone else's request) or whose round trip is implausible are rejected and counted.
    pub fn on_timesync_response(&mut self, tc1_ns: i64, ts1_ns: i64, recv_unix_ns: i64) {
        let min_unix_ns = (MIN_UNIX_US as i64).saturating_mul(1000);
        let rtt_ns = recv_unix_ns.saturating_sub(ts1_ns);
        if tc1_ns <= 0
            || ts1_ns < min_unix_ns
            || rtt_ns < 0
            || rtt_ns > self.cfg.max_timesync_rtt_us.saturating_mul(1000)
        {
            self.stats.timesync_rejected += 1;
            return;
        }
        self.observe_boot_ms((tc1_ns / 1_000_000) as u64);
        let midpoint_ns = ts1_ns + rtt_ns / 2;
        let sample_us = (midpoint_ns - tc1_ns) / 1000;
        self.stats.timesync_samples += 1;
        if self
            .timesync
            .push(sample_us, self.cfg.window, self.cfg.outlier_threshold_us)
        {
            self.stats.outliers += 1;
        }
    }

    /// Feed a receive stamp of a message that carried `boot_ms` (fallback source).
    pub fn on_receive_stamp(&mut self, recv_unix_us: u64, boot_ms: u64) {
        if !self.cfg.allow_receive_stamp_fallback || recv_unix_us < MIN_UNIX_US {
            return;
        }
        let (Ok(recv), Ok(boot_us)) = (
            i64::try_from(recv_unix_us),
            i64::try_from(boot_ms.saturating_mul(1000)),
        ) else {
            return;
        };
        self.stats.receive_stamp_samples += 1;
        if self.receive.push(
            recv - boot_us,
            self.cfg.window,
            self.cfg.outlier_threshold_us,
        ) {
            self.stats.outliers += 1;
        }
    }

    /// The best current offset, if any source has samples.
    pub fn offset(&self) -> Option<ClockOffset> {
        [
            (&self.system_time, TimeSource::SystemTime),
            (&self.timesync, TimeSource::Timesync),
            (&self.receive, TimeSource::ReceiveStamp),
        ]
        .into_iter()
        .find_map(|(w, source)| {
            w.median().map(|unix_minus_boot_us| ClockOffset {
                unix_minus_boot_us,
                source,
            })
        })
    }

    /// Map a boot time in µs to UNIX µs with the current offset.
    pub fn unix_from_boot_us(&self, boot_us: u64) -> Option<(u64, TimeSource)> {
        let off = self.offset()?;
        let boot = i64::try_from(boot_us).ok()?;
        let unix = u64::try_from(boot.checked_add(off.unix_minus_boot_us)?).ok()?;
        Some((unix, off.source))
    }

    /// Map a UNIX µs time back to boot µs with the current offset.
    pub fn boot_from_unix_us(&self, unix_us: u64) -> Option<u64> {
        let off = self.offset()?;
        let unix = i64::try_from(unix_us).ok()?;
        u64::try_from(unix.checked_sub(off.unix_minus_boot_us)?).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OFF: i64 = 1_717_254_161_121_000;

    #[test]
    fn system_time_median_ignores_outliers() {
        let mut c = ClockSync::new(ClockConfig::default());
        for k in 0..10u32 {
            let boot_ms = 1000 + k * 1000;
            // One message delayed by 300 ms in the vehicle (an outlier).
            let late = if k == 5 { 300_000 } else { 0 };
            c.on_system_time((OFF + i64::from(boot_ms) * 1000 + late) as u64, boot_ms);
        }
        let off = c.offset().expect("offset");
        assert_eq!(off.source, TimeSource::SystemTime);
        assert_eq!(off.unix_minus_boot_us, OFF);
        assert_eq!(c.stats().outliers, 1);
        assert_eq!(
            c.unix_from_boot_us(2_000_000),
            Some(((OFF + 2_000_000) as u64, TimeSource::SystemTime))
        );
    }

    #[test]
    fn reboot_resets_the_estimate() {
        let mut c = ClockSync::new(ClockConfig::default());
        c.on_system_time((OFF + 500_000_000) as u64, 500_000);
        assert!(c.offset().is_some());
        // Slightly out of order: not a reboot.
        assert_eq!(c.observe_boot_ms(499_990), BootObservation::Normal);
        assert_eq!(c.stats().boot_time_regressions, 1);
        assert_eq!(c.observe_boot_ms(3_000), BootObservation::Reboot);
        assert_eq!(c.stats().reboots, 1);
        assert!(c.offset().is_none());
        assert!(c.unix_from_boot_us(3_000_000).is_none());
        let new_off = OFF + 600_000_000;
        c.on_system_time((new_off + 4_000_000) as u64, 4_000);
        assert_eq!(c.offset().map(|o| o.unix_minus_boot_us), Some(new_off));
    }

    #[test]
    fn timesync_round_trip_midpoint_and_rtt_gate() {
        let mut c = ClockSync::new(ClockConfig::default());
        let off_ns = OFF * 1000;
        // Request sent at ts1, answered 1 ms later (vehicle boot time tc1), received 2 ms later.
        let ts1 = 1_717_254_700_000_000_000i64;
        let tc1 = ts1 + 1_000_000 - off_ns;
        c.on_timesync_response(tc1, ts1, ts1 + 2_000_000);
        assert_eq!(c.offset().map(|o| o.unix_minus_boot_us), Some(OFF));
        assert_eq!(c.offset().map(|o| o.source), Some(TimeSource::Timesync));
        // Round trip of 1 s: rejected.
        c.on_timesync_response(tc1, ts1, ts1 + 1_000_000_000);
        // Someone else's request echoed (ts1 is a boot time): rejected.
        c.on_timesync_response(tc1, 5_000_000, 6_000_000);
        assert_eq!(c.stats().timesync_rejected, 2);
        // SYSTEM_TIME wins once present.
        c.on_system_time((OFF + 10 + 439_000_000) as u64, 439_000);
        assert_eq!(c.offset().map(|o| o.source), Some(TimeSource::SystemTime));
    }

    #[test]
    fn zero_unix_time_is_ignored() {
        let mut c = ClockSync::new(ClockConfig::default());
        c.on_system_time(0, 1000);
        assert!(c.offset().is_none());
        assert_eq!(c.stats().system_time_without_unix, 1);
    }

    #[test]
    fn receive_stamp_fallback_only_when_enabled() {
        let mut c = ClockSync::new(ClockConfig::default());
        c.on_receive_stamp((OFF + 1_003_000) as u64, 1000);
        assert!(c.offset().is_none());
        let mut c = ClockSync::new(ClockConfig {
            allow_receive_stamp_fallback: true,
            ..ClockConfig::default()
        });
        c.on_receive_stamp((OFF + 1_003_000) as u64, 1000);
        assert_eq!(
            c.offset(),
            Some(ClockOffset {
                unix_minus_boot_us: OFF + 3000,
                source: TimeSource::ReceiveStamp
            })
        );
    }
}
