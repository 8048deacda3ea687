//! The onboard service's sections of the config file (`[service]`, `[mavlink]`, `[camera]`,
//! `[output]`, `[journal]`): the same file as the pipeline's tuning, read by
//! `mapdelta run` (and ignored by `replay`). Every section is optional in the file; paths are
//! never compiled in.

use std::path::{Path, PathBuf};

use mapdelta_config::InvalidKey;
use serde::{Deserialize, Serialize};

/// `[service]`: what the service loads and where it keeps its state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceSection {
    /// The binary map (`.mdm`); relative paths are taken from the config file's folder.
    pub map: PathBuf,
    /// The camera-and-mount file (`rig.toml`).
    pub rig: PathBuf,
    /// Names this vehicle in records and status.
    pub vehicle_id: String,
    /// Holds `models/` and `config/` as laid out in the repository (the repository root, or
    /// `/usr/share/mapdelta` after install); empty: `$MAPDELTA_DATA_DIR`, then
    /// `<exe>/../share/mapdelta`.
    pub data_dir: PathBuf,
    /// The journal's folder (systemd's `StateDirectory`).
    pub state_dir: PathBuf,
    /// Time allowed after SIGTERM to finish the frames in flight and flush, seconds.
    pub shutdown_grace_s: f64,
    /// Frames must reach the sink at least this often for the watchdog to be fed while
    /// frames arrive, seconds (a stalled pipeline stops feeding it).
    pub stall_timeout_s: f64,
}

impl Default for ServiceSection {
    fn default() -> Self {
        Self {
            map: PathBuf::from("/var/lib/mapdelta/site.mdm"),
            rig: PathBuf::from("/etc/mapdelta/rig.toml"),
            vehicle_id: "mav-1".into(),
            data_dir: PathBuf::new(),
            state_dir: PathBuf::from("/var/lib/mapdelta"),
            shutdown_grace_s: 10.0,
            stall_timeout_s: 30.0,
        }
    }
}

/// `[mavlink]`: the live link to the autopilot.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MavlinkSection {
    /// rust-mavlink's (`udpin:0.0.0.0:14540`) or MAVSDK's (`udpin://0.0.0.0:14540`,
    /// `tcpout://host:5760`, `serial:///dev/ttyS1:921600`) address forms.
    pub url: String,
    /// Our system id.
    pub system_id: u8,
    /// Our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER).
    pub component_id: u8,
    /// Period of our HEARTBEAT and TIMESYNC request, ms; 0 disables both.
    pub timesync_interval_ms: u64,
    /// When set, the live stream is also written here as `flight.tlog` with `frames.csv` and
    /// `frames/`: a replayable flight folder.
    pub record_dir: Option<PathBuf>,
}

impl Default for MavlinkSection {
    fn default() -> Self {
        Self {
            url: "udpin:0.0.0.0:14540".into(),
            system_id: 1,
            component_id: 191,
            timesync_interval_ms: 1000,
            record_dir: None,
        }
    }
}

impl MavlinkSection {
    /// The address in rust-mavlink's form (`udpin:HOST:PORT`); MAVSDK's `scheme://` forms are
    /// accepted. Errors name the key.
    pub fn mavlink_url(&self) -> Result<String, InvalidKey> {
        normalize_mavlink_url(&self.url).map_err(|reason| InvalidKey::new("mavlink.url", reason))
    }
}

/// Converts MAVSDK's URL forms to rust-mavlink's; checks the scheme and that there is an
/// address.
pub fn normalize_mavlink_url(url: &str) -> Result<String, String> {
    const SCHEMES: [&str; 5] = ["udpin", "udpout", "tcpin", "tcpout", "serial"];
    let (scheme, rest) = url.split_once(':').ok_or_else(|| {
        format!("{url:?} has no scheme (udpin:, udpout:, tcpin:, tcpout:, serial:)")
    })?;
    if !SCHEMES.contains(&scheme) {
        return Err(format!(
            "{url:?}: scheme {scheme:?} is none of udpin, udpout, tcpin, tcpout, serial"
        ));
    }
    let rest = rest.strip_prefix("//").unwrap_or(rest);
    if rest.is_empty() || !rest.contains(':') {
        return Err(format!(
            "{url:?} needs an address and a port (or a device and a baud rate)"
        ));
    }
    Ok(format!("{scheme}:{rest}"))
}

/// Where frames come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CameraSource {
    /// A folder a camera driver writes JPEG/PNG files into (a file counts once it is closed
    /// after writing or renamed in).
    Dir(PathBuf),
    /// A V4L2 device (not in this build: see docs/pipeline.md).
    V4l2(PathBuf),
}

/// `[camera]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSection {
    /// `dir:/run/mapdelta/frames` or `v4l2:/dev/video0`.
    pub source: String,
}

impl Default for CameraSection {
    fn default() -> Self {
        Self {
            source: "dir:/run/mapdelta/frames".into(),
        }
    }
}

impl CameraSection {
    /// The parsed source.
    pub fn source(&self) -> Result<CameraSource, InvalidKey> {
        let bad = |reason: String| InvalidKey::new("camera.source", reason);
        match self.source.split_once(':') {
            Some(("dir", p)) if !p.is_empty() => Ok(CameraSource::Dir(PathBuf::from(p))),
            Some(("v4l2", p)) if !p.is_empty() => Ok(CameraSource::V4l2(PathBuf::from(p))),
            _ => Err(bad(format!(
                "{:?} is neither dir:FOLDER nor v4l2:DEVICE",
                self.source
            ))),
        }
    }
}

/// `[output]`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutputSection {
    /// Also append every record as a JSON line here (the records `replay --out` writes),
    /// flushed per frame.
    pub jsonl: Option<PathBuf>,
}

/// `[journal]`: the on-disk journal in `service.state_dir`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JournalSection {
    /// Force every record to the disk before it is published (0), or at most every this many
    /// milliseconds.
    pub fsync_interval_ms: u64,
    /// A segment is closed at this size, MiB.
    pub max_segment_mib: u64,
    /// Segments kept (the oldest beyond are deleted).
    pub max_segments: usize,
}

impl Default for JournalSection {
    fn default() -> Self {
        Self {
            fsync_interval_ms: 0,
            max_segment_mib: 64,
            max_segments: 16,
        }
    }
}

/// Checks the service sections (called by `PipelineConfig::validate`).
pub(crate) fn validate(
    service: &ServiceSection,
    mavlink: &MavlinkSection,
    camera: &CameraSection,
    journal: &JournalSection,
) -> Result<(), InvalidKey> {
    for (key, v) in [
        ("service.shutdown_grace_s", service.shutdown_grace_s),
        ("service.stall_timeout_s", service.stall_timeout_s),
    ] {
        if !(v.is_finite() && (0.1..=3600.0).contains(&v)) {
            return Err(InvalidKey::new(
                key,
                format!("{v} is not within 0.1..3600 s"),
            ));
        }
    }
    if service.vehicle_id.is_empty() || service.vehicle_id.len() > 64 {
        return Err(InvalidKey::new(
            "service.vehicle_id",
            "must be 1 to 64 characters",
        ));
    }
    mavlink.mavlink_url()?;
    if mavlink.timesync_interval_ms > 60_000 {
        return Err(InvalidKey::new(
            "mavlink.timesync_interval_ms",
            format!("{} is more than 60000", mavlink.timesync_interval_ms),
        ));
    }
    camera.source()?;
    if !(1..=4096).contains(&journal.max_segment_mib) {
        return Err(InvalidKey::new(
            "journal.max_segment_mib",
            format!("{} is not within 1..4096", journal.max_segment_mib),
        ));
    }
    if !(1..=100_000).contains(&journal.max_segments) {
        return Err(InvalidKey::new(
            "journal.max_segments",
            format!("{} is not within 1..100000", journal.max_segments),
        ));
    }
    if journal.fsync_interval_ms > 60_000 {
        return Err(InvalidKey::new(
            "journal.fsync_interval_ms",
            format!("{} is more than 60000", journal.fsync_interval_ms),
        ));
    }
    Ok(())
}

/// `path` taken from `base` when relative (the config file's folder).
pub fn resolve(base: &Path, path: &Path) -> PathBuf {
    if path.is_absolute() || base.as_os_str().is_empty() {
        path.to_path_buf()
    } else {
        base.join(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mavsdk_and_rust_mavlink_urls_are_both_accepted() {
        for (given, want) in [
            ("udpin:0.0.0.0:14540", "udpin:0.0.0.0:14540"),
            ("udpin://0.0.0.0:14540", "udpin:0.0.0.0:14540"),
            ("udpout://10.0.0.2:14550", "udpout:10.0.0.2:14550"),
            ("tcpout://host:5760", "tcpout:host:5760"),
            ("tcpin://0.0.0.0:5760", "tcpin:0.0.0.0:5760"),
            ("serial:///dev/ttyS1:921600", "serial:/dev/ttyS1:921600"),
            ("serial:/dev/ttyS1:921600", "serial:/dev/ttyS1:921600"),
        ] {
            assert_eq!(normalize_mavlink_url(given).as_deref(), Ok(want), "{given}");
        }
        for bad in [
            "",
            "udp://x:1",
            "udpin:",
            "udpin://",
            "tcpout:host",
            "14540",
        ] {
            assert!(normalize_mavlink_url(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn camera_sources_parse() {
        let c = |s: &str| CameraSection { source: s.into() }.source();
        assert_eq!(
            c("dir:/run/mapdelta/frames"),
            Ok(CameraSource::Dir("/run/mapdelta/frames".into()))
        );
        assert_eq!(
            c("v4l2:/dev/video0"),
            Ok(CameraSource::V4l2("/dev/video0".into()))
        );
        let e = c("usb:0").expect_err("unknown");
        assert_eq!(e.key, "camera.source");
        assert!(c("dir:").is_err());
    }
}
