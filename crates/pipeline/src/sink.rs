//! Results of a frame and where they go: the [`DetectionSink`] trait, a JSONL file sink and
//! an in-memory sink (the daemon adds a zenoh sink behind the same trait); the
//! [`ImageSink`] trait for annotated images and its PNG directory sink.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::RgbImage;
use mapdelta_mav::buffer::AltitudeSource;
use serde::{Deserialize, Serialize};

use crate::counters::StageTimes;
use crate::stages::PoseSource;

/// One change region of a frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RegionOut {
    /// `[x_min, y_min, x_max, y_max]`, pixels, origin at the image's top-left corner.
    pub bbox_px: [f32; 4],
    /// Unmatched features in the cluster.
    pub features: usize,
    /// Score in [0, 1].
    pub score: f32,
    /// Features per 1000 px² of the box.
    pub density: f32,
    /// Estimated 3D position of the change (multi-view test), world ENU metres.
    pub position_enu_m: Option<[f64; 3]>,
    /// Features in front of the map that make up the region (multi-view test).
    pub seeds: Option<usize>,
    /// Top-1 class of the region's crop (classify stage).
    pub label: Option<String>,
    /// Its softmax probability.
    pub label_confidence: Option<f32>,
    /// The change track the region belongs to (same object over frames).
    pub track_id: Option<u32>,
    /// The map-update decision on that track's evidence so far.
    pub map_update: Option<mapdelta_classify::MapUpdateDecision>,
    /// World positions of the seeds (multi-view test), ENU metres; for the change tracker,
    /// not written out.
    #[serde(skip)]
    pub seed_points_world_m: Vec<[f64; 3]>,
    /// Height of the surface under the object (multi-view test), ENU metres.
    #[serde(skip)]
    pub support_height_m: Option<f64>,
}

/// One change track's estimate, written as a `{"type": "change", ...}` record when it
/// changed in a frame and, for every track, at the end of the stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChangeOut {
    /// The track id (the `track_id` of its detection records).
    pub track_id: u32,
    /// Fused centre of the object, ENU metres from the map origin.
    pub position_enu_m: [f64; 3],
    /// The same centre, WGS84 latitude, degrees.
    pub lat_deg: f64,
    /// WGS84 longitude, degrees.
    pub lon_deg: f64,
    /// Height above the WGS84 ellipsoid, metres.
    pub h_ellipsoid_m: f64,
    /// One-sigma uncertainty of the centre, metres.
    pub sigma_m: f64,
    /// Robust extent of the object (east, north, up), metres.
    pub extent_m: [f64; 3],
    /// Frames that saw it.
    pub frames_observed: u32,
    /// First frame that saw it.
    pub first_frame: u32,
    /// Last frame that saw it.
    pub last_frame: u32,
    /// Top-1 class of its crops' mean probabilities (classify stage).
    pub label: Option<String>,
    /// That class's mean probability.
    pub label_confidence: Option<f32>,
    /// The map-update decision on the track's evidence.
    pub map_update: Option<serde_json::Value>,
    /// Written at the end of the stream (the track's final estimate).
    #[serde(rename = "final")]
    pub is_final: bool,
}

/// One `{"type": "change", ...}` line of `detections.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChangeRecord {
    /// Always `change`.
    #[serde(rename = "type")]
    pub kind: String,
    /// The frame whose processing produced this estimate.
    pub frame: u32,
    /// The estimate.
    #[serde(flatten)]
    pub change: ChangeOut,
}

impl RegionOut {
    /// A region with only its geometry and counts (no multi-view, no labels yet).
    pub fn new(bbox_px: [f32; 4], features: usize, score: f32, density: f32) -> Self {
        Self {
            bbox_px,
            features,
            score,
            density,
            position_enu_m: None,
            seeds: None,
            label: None,
            label_confidence: None,
            track_id: None,
            map_update: None,
            seed_points_world_m: Vec::new(),
            support_height_m: None,
        }
    }
}

/// Everything the pipeline learned about one processed frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameResult {
    /// Image sequence number.
    pub seq: u32,
    /// Exposure time, UNIX µs (`None` while the vehicle clock offset is unknown).
    pub exposure_time_us: Option<u64>,
    /// Exposure time on the vehicle's boot clock, µs.
    pub exposure_boot_us: u64,
    /// Features extracted.
    pub frame_features: usize,
    /// Map points projected into the frame (final pass).
    pub projected_points: usize,
    /// Matches of the first pass (reported pose).
    pub first_pass_matches: usize,
    /// Matches of the final pass.
    pub matches: usize,
    /// Which pose the final pass used.
    pub pose_source: PoseSource,
    /// Which height the MAVLink position used.
    pub altitude_source: AltitudeSource,
    /// Refinement inliers and RMSE, if refinement ran.
    pub refine_inliers: Option<usize>,
    /// Refinement RMSE over its inliers, pixels.
    pub refine_rmse_px: Option<f64>,
    /// Camera centre of the final pass, ENU metres.
    pub camera_center_enu_m: [f64; 3],
    /// The change regions.
    pub regions: Vec<RegionOut>,
    /// Change tracks whose estimate this frame changed (and, on the last frame of a stream,
    /// every track, final).
    pub changes: Vec<ChangeOut>,
    /// Stage durations, µs.
    pub times: StageTimes,
    /// Annotated image written, if any.
    pub annotated: Option<PathBuf>,
}

/// One `{"type": "detection", ...}` line of `detections.jsonl`: one change region of one
/// frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectionRecord {
    /// Always `detection`.
    #[serde(rename = "type", default = "detection_kind")]
    pub kind: String,
    /// Image sequence number.
    pub frame: u32,
    /// Exposure time, UNIX µs; the vehicle boot time in µs when `time_base` is `boot`.
    pub time_usec: u64,
    /// `unix` or `boot` (no clock offset known yet).
    #[serde(default)]
    pub time_base: String,
    /// `[x_min, y_min, x_max, y_max]`, pixels, origin at the top-left image corner.
    pub bbox: [f32; 4],
    /// Unmatched features in the region.
    pub features: usize,
    /// Region score in [0, 1].
    pub score: f32,
    /// Class label (classification is a later stage).
    pub label: Option<String>,
    /// Label confidence.
    pub label_confidence: Option<f32>,
    /// Features per 1000 px².
    #[serde(default)]
    pub density: f32,
    /// `mavlink` or `refined`.
    #[serde(default)]
    pub pose_source: String,
    /// `gnss_ellipsoid` or `configured_geoid_separation`.
    #[serde(default)]
    pub altitude_source: String,
    /// Features of the whole frame.
    #[serde(default)]
    pub frame_features: usize,
    /// Matches of the final pass.
    #[serde(default)]
    pub matches: usize,
    /// Stage durations of this frame, milliseconds.
    #[serde(default)]
    pub stage_ms: BTreeMap<String, f64>,
    /// Estimated 3D position of the change (multi-view test), world ENU metres relative to
    /// the map origin; absent for single-frame regions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_enu_m: Option<[f64; 3]>,
    /// Features in front of the map behind the region (multi-view test).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seeds: Option<usize>,
    /// Change track id (the same object over frames).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub track_id: Option<u32>,
    /// Map-update decision: `{"action": "update"|"no_update"|"pending", "reason": {"kind":
    /// ..., ...}, "frames_observed": n, "min_frames_observed": m}`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_update: Option<serde_json::Value>,
}

fn detection_kind() -> String {
    "detection".into()
}

fn snake<T: Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => s,
        _ => String::new(),
    }
}

impl FrameResult {
    /// The JSONL records of this frame (one per region).
    pub fn records(&self) -> Vec<DetectionRecord> {
        let stage_ms: BTreeMap<String, f64> = self
            .times
            .0
            .iter()
            .map(|(s, us)| (s.as_str().to_string(), *us as f64 / 1000.0))
            .collect();
        self.regions
            .iter()
            .map(|r| DetectionRecord {
                kind: detection_kind(),
                frame: self.seq,
                time_usec: self.exposure_time_us.unwrap_or(self.exposure_boot_us),
                time_base: if self.exposure_time_us.is_some() {
                    "unix".into()
                } else {
                    "boot".into()
                },
                bbox: r.bbox_px,
                features: r.features,
                score: r.score,
                label: r.label.clone(),
                label_confidence: r.label_confidence,
                density: r.density,
                pose_source: snake(&self.pose_source),
                altitude_source: snake(&self.altitude_source),
                frame_features: self.frame_features,
                matches: self.matches,
                stage_ms: stage_ms.clone(),
                position_enu_m: r.position_enu_m,
                seeds: r.seeds,
                track_id: r.track_id,
                map_update: r
                    .map_update
                    .as_ref()
                    .and_then(|d| serde_json::to_value(d).ok()),
            })
            .collect()
    }

    /// The `{"type": "change"}` records of this frame (one per changed track).
    pub fn change_records(&self) -> Vec<ChangeRecord> {
        self.changes
            .iter()
            .map(|c| ChangeRecord {
                kind: "change".into(),
                frame: self.seq,
                change: c.clone(),
            })
            .collect()
    }
}

/// A sink error.
#[derive(Debug, thiserror::Error)]
pub enum SinkError {
    /// The output file could not be created, written or put in place (the error names it).
    #[error(transparent)]
    File(#[from] mapdelta_files::FileError),
    /// Writing failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// Destination.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Encoding failed.
    #[error("encoding a detection record: {0}")]
    Encode(#[from] serde_json::Error),
    /// An image could not be encoded or written.
    #[error("{}: {source}", path.display())]
    Image {
        /// Destination.
        path: PathBuf,
        /// Cause.
        source: image::ImageError,
    },
}

/// Where processed frames go. Called from the sink stage only (one caller at a time).
pub trait DetectionSink: Send {
    /// One processed frame (with zero or more regions).
    fn frame(&mut self, result: &FrameResult) -> Result<(), SinkError>;
    /// A frame that entered the pipeline and was dropped, with the reason (the service
    /// journals every frame's outcome; the default ignores drops).
    fn dropped(&mut self, seq: u32, drop: &crate::stages::FrameDrop) -> Result<(), SinkError> {
        let _ = (seq, drop);
        Ok(())
    }
    /// End of stream: flush.
    fn finish(&mut self) -> Result<(), SinkError>;
}

/// Writes one [`DetectionRecord`] (and [`ChangeRecord`]) per line.
///
/// The file is written as `NAME.partial` beside `NAME` and renamed over it when the stream
/// finishes ([`mapdelta_files::AtomicFile`]): a run that fails leaves the previous output
/// intact. Each frame's lines are flushed to the operating system as the frame completes, so
/// a killed run leaves every completed frame in `NAME.partial`.
#[derive(Debug)]
pub struct JsonlSink {
    path: PathBuf,
    out: Option<mapdelta_files::AtomicFile>,
    records: u64,
}

impl JsonlSink {
    /// Starts writing `path` (see the type's docs); `path` must be a regular file or absent.
    pub fn create(path: &Path) -> Result<Self, SinkError> {
        let out = mapdelta_files::AtomicFile::create(path)?;
        Ok(Self {
            path: path.to_path_buf(),
            out: Some(out),
            records: 0,
        })
    }

    /// Records written.
    pub fn records(&self) -> u64 {
        self.records
    }

    fn out(&mut self) -> Result<&mut mapdelta_files::AtomicFile, SinkError> {
        let path = self.path.clone();
        self.out.as_mut().ok_or_else(|| SinkError::Io {
            path,
            source: std::io::Error::other("the detections file was already finished"),
        })
    }
}

impl DetectionSink for JsonlSink {
    fn frame(&mut self, result: &FrameResult) -> Result<(), SinkError> {
        let mut text = String::new();
        let mut lines = 0u64;
        for rec in result.records() {
            text.push_str(&serde_json::to_string(&rec)?);
            text.push('\n');
            lines += 1;
        }
        for rec in result.change_records() {
            text.push_str(&serde_json::to_string(&rec)?);
            text.push('\n');
            lines += 1;
        }
        let out = self.out()?;
        out.write_all(text.as_bytes())?;
        out.flush()?;
        self.records += lines;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), SinkError> {
        match self.out.take() {
            Some(out) => {
                out.commit()?;
                Ok(())
            }
            None => Ok(()),
        }
    }
}

/// Where annotated images go (frames with their change regions drawn). Called from the sink
/// stage only, off the async reactor.
pub trait ImageSink: Send {
    /// Writes frame `seq`'s annotated image; returns where it went.
    fn image(&mut self, seq: u32, image: &RgbImage) -> Result<PathBuf, SinkError>;
}

/// Writes each annotated image as `{seq:04}.png` into a directory (which must exist).
#[derive(Debug, Clone)]
pub struct PngDirSink {
    dir: PathBuf,
}

impl PngDirSink {
    /// Writes into `dir`.
    pub fn new(dir: PathBuf) -> Self {
        Self { dir }
    }
}

impl ImageSink for PngDirSink {
    fn image(&mut self, seq: u32, image: &RgbImage) -> Result<PathBuf, SinkError> {
        let path = self.dir.join(format!("{seq:04}.png"));
        match image.save(&path) {
            Ok(()) => Ok(path),
            Err(source) => Err(SinkError::Image { path, source }),
        }
    }
}

/// Keeps every frame result in memory (tests, evaluation).
#[derive(Debug, Default, Clone)]
pub struct MemorySink {
    /// Results in arrival order.
    pub frames: std::sync::Arc<std::sync::Mutex<Vec<FrameResult>>>,
}

impl DetectionSink for MemorySink {
    fn frame(&mut self, result: &FrameResult) -> Result<(), SinkError> {
        if let Ok(mut v) = self.frames.lock() {
            v.push(result.clone());
        }
        Ok(())
    }
    fn finish(&mut self) -> Result<(), SinkError> {
        Ok(())
    }
}

/// Why a detections file could not be read back.
#[derive(Debug, thiserror::Error)]
pub enum ReadDetectionsError {
    /// The file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// A line is not a [`DetectionRecord`] (the cause names the column).
    #[error("{}:{line}: {source}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// Cause.
        source: serde_json::Error,
    },
}

/// Reads a detections file back: its detection records, in file order (blank lines and
/// `{"type": "change"}` records skipped); errors name the line.
pub fn read_detections(path: &Path) -> Result<Vec<DetectionRecord>, ReadDetectionsError> {
    let (detections, _) = read_records(path)?;
    Ok(detections)
}

/// Reads a detections file back: its detection records and its change records, each in file
/// order; errors name the line.
pub fn read_records(
    path: &Path,
) -> Result<(Vec<DetectionRecord>, Vec<ChangeRecord>), ReadDetectionsError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReadDetectionsError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let (mut detections, mut changes) = (Vec::new(), Vec::new());
    for (i, l) in text.lines().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        let err = |source| ReadDetectionsError::Parse {
            path: path.to_path_buf(),
            line: i + 1,
            source,
        };
        let value: serde_json::Value = serde_json::from_str(l).map_err(err)?;
        if value.get("type").and_then(|t| t.as_str()) == Some("change") {
            changes.push(serde_json::from_value(value).map_err(err)?);
        } else {
            detections.push(serde_json::from_value(value).map_err(err)?);
        }
    }
    Ok((detections, changes))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::counters::Stage;

    fn result() -> FrameResult {
        let mut times = StageTimes::default();
        times.add(Stage::Extract, 1500);
        FrameResult {
            seq: 7,
            exposure_time_us: Some(1_717_254_601_936_598),
            exposure_boot_us: 1_936_598,
            frame_features: 1600,
            projected_points: 900,
            first_pass_matches: 400,
            matches: 500,
            pose_source: PoseSource::Refined,
            altitude_source: AltitudeSource::GnssEllipsoid,
            refine_inliers: Some(450),
            refine_rmse_px: Some(1.2),
            camera_center_enu_m: [1.0, 2.0, 3.0],
            regions: vec![RegionOut {
                position_enu_m: Some([0.9, -0.5, 0.2]),
                ..RegionOut::new([10.0, 20.0, 30.5, 40.0], 25, 0.995, 1.5)
            }],
            changes: vec![ChangeOut {
                track_id: 3,
                position_enu_m: [0.9, -0.5, 0.1],
                lat_deg: 47.39769,
                lon_deg: 8.54561,
                h_ellipsoid_m: 488.1,
                sigma_m: 0.02,
                extent_m: [0.2, 0.2, 0.2],
                frames_observed: 4,
                first_frame: 3,
                last_frame: 7,
                label: Some("carton".into()),
                label_confidence: Some(0.4),
                map_update: None,
                is_final: false,
            }],
            times,
            annotated: None,
        }
    }

    #[test]
    fn jsonl_records_have_the_required_fields() {
        let t = tempfile::tempdir().expect("tempdir");
        let p = t.path().join("d.jsonl");
        let mut s = JsonlSink::create(&p).expect("create");
        s.frame(&result()).expect("write");
        let mut empty = result();
        empty.regions.clear();
        empty.changes.clear();
        s.frame(&empty).expect("write");
        s.finish().expect("flush");
        assert_eq!(s.records(), 2);
        let text = std::fs::read_to_string(&p).expect("read");
        let v: serde_json::Value =
            serde_json::from_str(text.lines().next().expect("one line")).expect("json");
        assert_eq!(v["type"], "detection");
        assert_eq!(v["frame"], 7);
        assert_eq!(v["time_usec"], 1_717_254_601_936_598u64);
        assert_eq!(v["time_base"], "unix");
        assert_eq!(v["bbox"], serde_json::json!([10.0, 20.0, 30.5, 40.0]));
        assert_eq!(v["features"], 25);
        assert!((v["score"].as_f64().expect("score") - 0.995).abs() < 1e-6);
        assert!(v["label"].is_null() && v["label_confidence"].is_null());
        assert_eq!(v["pose_source"], "refined");
        assert_eq!(v["altitude_source"], "gnss_ellipsoid");
        assert_eq!(v["stage_ms"]["extract"], 1.5);
        let c: serde_json::Value =
            serde_json::from_str(text.lines().nth(1).expect("two lines")).expect("json");
        assert_eq!(c["type"], "change");
        assert_eq!(c["track_id"], 3);
        assert_eq!(c["position_enu_m"], serde_json::json!([0.9, -0.5, 0.1]));
        for key in [
            "lat_deg",
            "lon_deg",
            "h_ellipsoid_m",
            "sigma_m",
            "frames_observed",
        ] {
            assert!(c[key].is_number(), "{key}: {c}");
        }
        assert_eq!(c["final"], false);
        let back = read_detections(&p).expect("read back");
        assert_eq!(back, result().records());
        let (_, changes) = read_records(&p).expect("read back");
        assert_eq!(changes, result().change_records());
        std::fs::write(&p, "{\"frame\": 1}\n").expect("write");
        let err = read_detections(&p).expect_err("missing fields");
        assert!(err.to_string().contains("d.jsonl:1"), "{err}");
    }

    #[test]
    fn png_sink_writes_numbered_files_and_names_a_failed_path() {
        let t = tempfile::tempdir().expect("tempdir");
        let img = RgbImage::from_fn(6, 4, |x, y| image::Rgb([x as u8 * 40, y as u8 * 60, 9]));
        let mut s = PngDirSink::new(t.path().to_path_buf());
        let path = s.image(12, &img).expect("written");
        assert_eq!(path, t.path().join("0012.png"));
        let back = image::open(&path).expect("png").to_rgb8();
        assert_eq!(back, img);
        let mut missing = PngDirSink::new(t.path().join("nope"));
        let err = missing.image(3, &img).expect_err("no directory");
        assert!(err.to_string().contains("0003.png"), "{err}");
    }
}
