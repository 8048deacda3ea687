//! The pipeline configuration file (TOML, unknown keys rejected): the pipeline's own section
//! (queues, the overload policy, pairing) and the libraries' own option structs, as they are:
//! `[ingest]` is [`IngestConfig`], `[sift]` [`SiftOptions`] (missing keys from
//! [`SiftOptions::onboard`]), `[detect]` [`FrameConfig`] (projection, matching, refinement),
//! `[change]` the change tests: [`RegionConfig`] (single frame) and [`ParallaxConfig`]
//! (multi-view), `[classify]` the classify stage. A field added to a library struct is a key of this file with no other edit.
//!
//! The commented default is `config/mapdelta.toml`; a test parses it. Errors are one
//! [`ConfigFileError`] naming the file, the dotted key and the reason.

use std::path::Path;

pub use crate::service_config::{
    CameraSection, CameraSource, JournalSection, MavlinkSection, OutputSection, ServiceSection,
};
use mapdelta_change::{ChangeError, ParallaxConfig, RegionConfig, TrackConfig};
use mapdelta_config::ConfigFileError;
use mapdelta_config::InvalidKey;
use mapdelta_detect::{DetectError, FrameConfig};
use mapdelta_mav::IngestConfig;
use mapdelta_sift::{SiftError, SiftOptions};
use serde::{Deserialize, Serialize};

/// What happens when frames arrive faster than the compute stage can take them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OverloadPolicy {
    /// The newest frame wins: a frame waiting for compute is replaced (dropped and counted
    /// as `overload`) when a newer one is paired. The onboard default.
    NewestWins,
    /// Wait for the compute stage (back-pressure; no frame is dropped). For evaluation only:
    /// a live camera does not wait.
    Block,
}

/// Deepest queue accepted by [`PipelineConfig::validate`], frames.
pub const MAX_QUEUE_FRAMES: usize = 1024;

/// Queues, workers and pairing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineSection {
    /// Capacity of the channel from the frame source to the pairing stage (frames).
    pub frame_queue: usize,
    /// Frames that may wait for the compute stage (1 = a one-slot "latest" mailbox).
    pub compute_queue: usize,
    /// Capacity of the channel from the compute stage to the sink (frame results).
    pub result_queue: usize,
    /// Overload policy in front of the compute stage.
    pub overload: OverloadPolicy,
    /// Frames processed concurrently (each on its own thread of the compute pool).
    pub compute_workers: usize,
    /// How long pairing waits for telemetry newer than a frame's exposure before it pairs
    /// with what it has (and usually fails as `too_far_extrapolation`), milliseconds.
    pub max_pair_wait_ms: u64,
    /// Refuse a frame whose decoded size differs from the rig camera's.
    pub require_camera_size: bool,
}

impl Default for PipelineSection {
    fn default() -> Self {
        Self {
            frame_queue: 8,
            compute_queue: 1,
            result_queue: 16,
            overload: OverloadPolicy::NewestWins,
            compute_workers: 1,
            max_pair_wait_ms: 500,
            require_camera_size: true,
        }
    }
}

/// The change tests (`docs/change-score.md`): the single-frame regions ([`RegionConfig`]) and
/// the multi-view test ([`ParallaxConfig`]): unmatched features triangulated against the
/// previous and the next processed frame, objects where they lie in front of the map. When
/// the multi-view test is enabled, its objects are the frame's detections, and each frame's
/// result leaves the compute stage once the next frame has been processed (one frame of
/// latency; the last frame of a run uses its previous frame only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChangeSection {
    /// Use the multi-view test (false: the single-frame DBSCAN regions are the detections).
    pub multi_view: bool,
    /// Frames further apart in exposure time are not neighbours, microseconds.
    pub max_neighbour_gap_us: u64,
    /// The single-frame change regions (DBSCAN over the unmatched features, change score).
    pub regions: RegionConfig,
    /// The multi-view test's parameters.
    pub parallax: ParallaxConfig,
    /// The change tracks over a flight (one per physical change, fused 3D centre).
    pub track: TrackConfig,
}

impl Default for ChangeSection {
    fn default() -> Self {
        Self {
            multi_view: true,
            max_neighbour_gap_us: 10_000_000,
            regions: RegionConfig::default(),
            parallax: ParallaxConfig::default(),
            track: TrackConfig::default(),
        }
    }
}

/// The whole file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Queues, workers, overload policy, pairing.
    pub pipeline: PipelineSection,
    /// MAVLink ingest: clock, pose buffer (tolerances, gap, extrapolation), fix gate.
    pub ingest: IngestConfig,
    /// SIFT; keys missing from `[sift]` take [`SiftOptions::onboard`]'s values.
    #[serde(deserialize_with = "onboard_sift")]
    pub sift: SiftOptions,
    /// The per-frame detection chain: projection, matching, pose refinement and second pass.
    pub detect: FrameConfig,
    /// The change tests: single-frame regions and the multi-view test.
    pub change: ChangeSection,
    /// Classification and the map-update decision.
    pub classify: crate::labels::ClassifySection,
    /// The onboard service (`mapdelta run`): map, rig, vehicle, folders, shutdown.
    pub service: ServiceSection,
    /// The live MAVLink link.
    pub mavlink: MavlinkSection,
    /// The live frame source.
    pub camera: CameraSection,
    /// Extra outputs.
    pub output: OutputSection,
    /// The on-disk journal.
    pub journal: JournalSection,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            pipeline: PipelineSection::default(),
            ingest: IngestConfig::default(),
            sift: SiftOptions::onboard(),
            detect: FrameConfig::default(),
            change: ChangeSection::default(),
            classify: crate::labels::ClassifySection::default(),
            service: ServiceSection::default(),
            mavlink: MavlinkSection::default(),
            camera: CameraSection::default(),
            output: OutputSection::default(),
            journal: JournalSection::default(),
        }
    }
}

/// `[sift]` over [`SiftOptions::onboard`].
fn onboard_sift<'de, D: serde::Deserializer<'de>>(d: D) -> Result<SiftOptions, D::Error> {
    mapdelta_config::deserialize_over(&SiftOptions::onboard(), d)
}

/// A validation error's `field` (`MatchConfig::ratio`) as a TOML key: `prefix` is the table
/// of the validated struct (`detect`, `change.regions`), `radius` the key of the radius rule
/// being checked. The owner names the sub-table (`detect.matching.ratio`).
fn field_key(prefix: &str, radius: &str, field: Option<&str>) -> String {
    let Some(field) = field else {
        return prefix.to_string();
    };
    let owner = field.split("::").next().unwrap_or_default();
    let name = field.rsplit("::").next().unwrap_or_default();
    let table = match owner {
        "ProjectionConfig" => "projection.",
        "MatchConfig" => "matching.",
        "RefineConfig" => "refine.",
        _ => "",
    };
    if owner == "RadiusMode" {
        format!("{prefix}.{radius}")
    } else {
        format!("{prefix}.{table}{name}")
    }
}

/// A detect validation error as a TOML key (see [`field_key`]).
fn detect_key(prefix: &str, radius: &str, e: &DetectError) -> InvalidKey {
    let field = match e {
        DetectError::InvalidConfig { field, .. } => Some(*field),
        _ => None,
    };
    InvalidKey::new(field_key(prefix, radius, field), e.to_string())
}

/// A change validation error as a TOML key under `prefix` (`change.regions`).
fn change_key(prefix: &str, e: &ChangeError) -> InvalidKey {
    let field = match e {
        ChangeError::InvalidConfig { field, .. } => Some(*field),
        ChangeError::Detect(DetectError::InvalidConfig { field, .. }) => Some(*field),
        ChangeError::Detect(_) => None,
    };
    InvalidKey::new(field_key(prefix, "", field), e.to_string())
}

impl PipelineConfig {
    /// Reads, parses and validates a config file, with the environment's
    /// `MAPDELTA_<SECTION>__<KEY>` overrides applied ([`mapdelta_config::env_overrides`]).
    pub fn from_file(path: &Path) -> Result<Self, ConfigFileError> {
        let text = mapdelta_config::read(path)?;
        Self::from_toml_str_with_env(&text, path, std::env::vars())
    }

    /// [`PipelineConfig::from_toml_str`] with overrides from `vars`.
    pub fn from_toml_str_with_env(
        text: &str,
        path: &Path,
        vars: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, ConfigFileError> {
        mapdelta_config::parse_with_env(text, path, vars, |cfg: Self| cfg.validate().map(|()| cfg))
    }

    /// Parses and validates TOML text; `path` names it in errors.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ConfigFileError> {
        mapdelta_config::parse(text, path, |cfg: Self| cfg.validate().map(|()| cfg))
    }

    /// Checks every section: the pipeline section's bounds here, the others with the owning
    /// crates' `validate()`. The error's key is the dotted TOML key.
    pub fn validate(&self) -> Result<(), InvalidKey> {
        let p = &self.pipeline;
        for (field, v) in [
            ("pipeline.frame_queue", p.frame_queue),
            ("pipeline.compute_queue", p.compute_queue),
            ("pipeline.result_queue", p.result_queue),
            ("pipeline.compute_workers", p.compute_workers),
        ] {
            if v == 0 {
                return Err(InvalidKey::new(field, "must be at least 1"));
            }
        }
        // A queue holds whole frames (encoded, then decoded at several MB each): a bound far
        // above any useful depth, and far below what the channel implementation accepts.
        for (field, v) in [
            ("pipeline.frame_queue", p.frame_queue),
            ("pipeline.compute_queue", p.compute_queue),
            ("pipeline.result_queue", p.result_queue),
        ] {
            if v > MAX_QUEUE_FRAMES {
                return Err(InvalidKey::new(
                    field,
                    format!("{v} is more than {MAX_QUEUE_FRAMES} frames"),
                ));
            }
        }
        if p.compute_workers > 64 {
            return Err(InvalidKey::new(
                "pipeline.compute_workers",
                format!("{} is more than 64", p.compute_workers),
            ));
        }
        crate::service_config::validate(&self.service, &self.mavlink, &self.camera, &self.journal)?;
        self.ingest
            .validate()
            .map_err(|e| InvalidKey::new("ingest", e.to_string()))?;
        self.sift.validate().map_err(|e| match &e {
            SiftError::InvalidOption { name, .. } => {
                InvalidKey::new(format!("sift.{name}"), e.to_string())
            }
            _ => InvalidKey::new("sift", e.to_string()),
        })?;
        // The projection first, so that a radius-rule error in what follows is the second
        // pass's.
        self.detect
            .projection
            .validate()
            .map_err(|e| detect_key("detect", "projection.radius", &e))?;
        self.detect
            .validate()
            .map_err(|e| detect_key("detect", "second_pass_radius", &e))?;
        self.change
            .regions
            .validate()
            .map_err(|e| change_key("change.regions", &e))?;
        self.change
            .parallax
            .validate()
            .map_err(|e| change_key("change.parallax", &e))?;
        self.change
            .track
            .validate()
            .map_err(|e| change_key("change.track", &e))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mapdelta_detect::projection::RadiusMode;
    use std::path::PathBuf;

    fn config_file() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/mapdelta.toml")
    }

    fn keys(v: &toml::Value, prefix: &str, out: &mut std::collections::BTreeSet<String>) {
        if let toml::Value::Table(t) = v {
            for (k, v) in t {
                let path = format!("{prefix}{k}");
                if v.is_table() {
                    keys(v, &format!("{path}."), out);
                } else {
                    out.insert(path);
                }
            }
        }
    }

    #[test]
    fn the_shipped_config_parses_and_documents_every_pipeline_key() {
        let path = config_file();
        let cfg = PipelineConfig::from_file(&path).expect("config/mapdelta.toml");
        cfg.validate().expect("valid");
        // Every key of the sections appears in the file (so the file documents them all);
        // `ingest` shows only a subset (see docs/mavlink.md for the rest).
        let text = std::fs::read_to_string(&path).expect("read");
        let file: toml::Value = toml::from_str(&text).expect("toml");
        let mut in_file = std::collections::BTreeSet::new();
        keys(&file, "", &mut in_file);
        let defaults = toml::Value::try_from(PipelineConfig::default()).expect("serialise");
        let mut all = std::collections::BTreeSet::new();
        keys(&defaults, "", &mut all);
        let missing: Vec<_> = all
            .iter()
            .filter(|k| !k.starts_with("ingest.") && !in_file.contains(*k))
            .collect();
        assert!(
            missing.is_empty(),
            "keys not in config/mapdelta.toml: {missing:?}"
        );
        // The file says every value it shows is the built-in default: hold it to that, so a
        // default changed in a library cannot leave the shipped file stale.
        let reparsed: toml::Value = toml::Value::try_from(&cfg).expect("serialise");
        let mut differ = Vec::new();
        for k in &all {
            let get = |v: &toml::Value| {
                k.split('.')
                    .try_fold(v.clone(), |v, p| v.get(p).cloned())
                    .map(|v| v.to_string())
            };
            if get(&reparsed) != get(&defaults) {
                differ.push(k.clone());
            }
        }
        assert!(
            differ.is_empty(),
            "config/mapdelta.toml differs from the built-in defaults in: {differ:?}"
        );
    }

    #[test]
    fn queue_depths_are_bounded_before_any_channel_is_made() {
        for key in ["frame_queue", "compute_queue", "result_queue"] {
            let text = format!("[pipeline]\n{key} = 2305843009213693952\n");
            let err =
                PipelineConfig::from_toml_str(&text, Path::new("x.toml")).expect_err("2^61 frames");
            assert_eq!(err.key, format!("pipeline.{key}"));
            assert!(err.reason.contains("more than 1024 frames"), "{err}");
        }
        let ok = format!("[pipeline]\nframe_queue = {MAX_QUEUE_FRAMES}\n");
        PipelineConfig::from_toml_str(&ok, Path::new("x.toml")).expect("at the bound");
    }

    #[test]
    fn unknown_keys_are_errors_naming_key_and_line() {
        let err = PipelineConfig::from_toml_str(
            "[pipeline]\nframe_queue = 4\nframe_queu = 3\n",
            Path::new("x.toml"),
        )
        .expect_err("typo must be refused");
        assert_eq!(err.path, Path::new("x.toml"));
        assert_eq!(err.key, "pipeline.frame_queu");
        assert!(err.reason.contains("line 3"), "{err}");
        let err = PipelineConfig::from_toml_str(
            "[detect.matching]\nratio = 0.7\nratoi = 0.8\n",
            Path::new("x.toml"),
        )
        .expect_err("typo in a library section");
        assert_eq!(err.key, "detect.matching.ratoi");
        // `[sift]` is read over its preset: the error names the table and the key.
        let err = PipelineConfig::from_toml_str("[sift]\nnum_octave = 3\n", Path::new("x.toml"))
            .expect_err("typo in [sift]");
        assert!(err.key.starts_with("sift"), "{err}");
        assert!(err.reason.contains("num_octave"), "{err}");
    }

    #[test]
    fn out_of_range_values_name_the_key() {
        let bad = |text: &str| {
            PipelineConfig::from_toml_str(text, Path::new("c.toml")).expect_err("invalid")
        };
        assert_eq!(
            bad("[pipeline]\ncompute_queue = 0\n").key,
            "pipeline.compute_queue"
        );
        assert_eq!(
            bad("[detect.matching]\nratio = 1.5\n").key,
            "detect.matching.ratio"
        );
        assert_eq!(
            bad("[detect.refine]\nconfidence = 1.5\n").key,
            "detect.refine.confidence"
        );
        assert_eq!(
            bad("[detect.projection.radius.fixed]\nradius_px = -1.0\n").key,
            "detect.projection.radius"
        );
        assert_eq!(
            bad("[change.parallax]\nratio = 2.0\n").key,
            "change.parallax.ratio"
        );
        assert_eq!(bad("[sift]\nnum_octaves = 0\n").key, "sift.num_octaves");
        let err = bad("[ingest.pose_buffer]\ncapacity = 1\n");
        assert_eq!(err.key, "ingest");
        assert!(err.reason.contains("capacity"), "{err}");
    }

    #[test]
    fn defaults_are_the_library_defaults() {
        let d = PipelineConfig::default();
        assert_eq!(d.sift, SiftOptions::onboard());
        assert_eq!(d.detect, FrameConfig::default());
        assert_eq!(d.change.parallax, ParallaxConfig::default());
        assert_eq!(d.ingest, IngestConfig::default());
        assert_eq!(
            PipelineConfig::from_toml_str("", Path::new("empty.toml")).expect("empty"),
            d
        );
        // A partial `[sift]` keeps the preset's other values.
        let cfg = PipelineConfig::from_toml_str(
            "[sift]\ncap = { grid = { cells_x = 8, cells_y = 5 } }\n",
            Path::new("c.toml"),
        )
        .expect("valid");
        assert_eq!(
            cfg.sift,
            SiftOptions {
                cap: mapdelta_sift::FeatureCap::Grid {
                    cells_x: 8,
                    cells_y: 5
                },
                ..SiftOptions::onboard()
            }
        );
        let cfg = PipelineConfig::from_toml_str(
            "[detect.projection.radius.fixed]\nradius_px = 7.5\n[pipeline]\noverload = \"block\"\n",
            Path::new("c.toml"),
        )
        .expect("valid");
        assert_eq!(
            cfg.detect.projection.radius,
            RadiusMode::Fixed { radius_px: 7.5 }
        );
        assert_eq!(cfg.pipeline.overload, OverloadPolicy::Block);
    }
}
