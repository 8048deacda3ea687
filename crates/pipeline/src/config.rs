//! The pipeline configuration file (TOML, unknown keys rejected): queue sizes, the overload
//! policy, pairing, SIFT, projection, matching, refinement and region parameters.
//!
//! The commented default is `config/mapdelta.toml`; a test parses it. Every section has a
//! `check()`/conversion that names the offending field.

use std::path::{Path, PathBuf};

use mapdelta_detect::parallax::ParallaxConfig;
use mapdelta_detect::projection::{ProjectionConfig, RadiusMode};
use mapdelta_detect::regions::RegionConfig;
use mapdelta_detect::{FrameConfig, MatchConfig, RefineConfig};
use mapdelta_mav::IngestConfig;
use mapdelta_sift::{FeatureCap, SiftOptions};
use serde::{Deserialize, Serialize};

/// An unreadable or invalid configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// TOML syntax error or an unknown / mistyped key (the message carries line and column).
    #[error("{path}: {message}")]
    Parse {
        /// File.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// A value is out of range.
    #[error("{path}: {field}: {reason}")]
    Invalid {
        /// File (or `<default>`).
        path: PathBuf,
        /// Dotted field path, e.g. `pipeline.frame_queue`.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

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

/// How SIFT keeps features when it finds more than `max_num_features`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SiftCap {
    /// COLMAP's rule (whole DoG levels, coarsest first).
    ColmapLevels,
    /// Strongest per cell of a grid ([`SiftSection::grid_cells`]).
    Grid,
}

/// SIFT extraction ([`mapdelta_sift::SiftOptions`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SiftSection {
    /// Feature cap (the chimney map used 1536).
    pub max_num_features: usize,
    /// How the cap is applied.
    pub cap: SiftCap,
    /// Grid cells (x, y) for `cap = "grid"`.
    pub grid_cells: [u32; 2],
    /// First octave (-1 upsamples the image first, as COLMAP).
    pub first_octave: i32,
    /// Octaves.
    pub num_octaves: usize,
    /// DoG peak threshold (COLMAP: 0.02 / 3).
    pub peak_threshold: f64,
    /// Edge threshold (COLMAP: 10).
    pub edge_threshold: f64,
    /// Orientations per keypoint (COLMAP: 2).
    pub max_num_orientations: usize,
    /// SIFT threads per frame.
    pub num_threads: usize,
}

impl Default for SiftSection {
    fn default() -> Self {
        let d = SiftOptions::default();
        Self {
            max_num_features: 1536,
            cap: SiftCap::ColmapLevels,
            grid_cells: [8, 5],
            first_octave: d.first_octave,
            num_octaves: d.num_octaves,
            peak_threshold: d.peak_threshold,
            edge_threshold: d.edge_threshold,
            max_num_orientations: d.max_num_orientations,
            num_threads: 2,
        }
    }
}

impl SiftSection {
    /// The extractor options.
    pub fn options(&self) -> SiftOptions {
        SiftOptions {
            max_num_features: self.max_num_features,
            cap: match self.cap {
                SiftCap::ColmapLevels => FeatureCap::ColmapLevels,
                SiftCap::Grid => FeatureCap::Grid {
                    cells_x: self.grid_cells[0],
                    cells_y: self.grid_cells[1],
                },
            },
            first_octave: self.first_octave,
            num_octaves: self.num_octaves,
            peak_threshold: self.peak_threshold,
            edge_threshold: self.edge_threshold,
            max_num_orientations: self.max_num_orientations,
            num_threads: self.num_threads,
            ..SiftOptions::default()
        }
    }
}

/// Search-radius rule of the projection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RadiusRule {
    /// From the pose covariance (`sigma_factor` σ of the projected pixel, floored, clamped).
    Covariance,
    /// The same radius for every point (`fixed_radius_px`).
    Fixed,
}

/// Projection of the map into the frame ([`ProjectionConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProjectionSection {
    /// Near plane, metres.
    pub near_m: f64,
    /// Far plane, metres.
    pub far_m: f64,
    /// Keep points up to this far outside the image, pixels.
    pub margin_px: f64,
    /// Search-radius rule.
    pub radius: RadiusRule,
    /// Multiple of the projected pixel σ (covariance rule).
    pub sigma_factor: f64,
    /// Radius floor, pixels (covariance rule).
    pub min_radius_px: f64,
    /// Radius clamp, pixels (covariance rule).
    pub max_radius_px: f64,
    /// Keypoint localisation noise, pixels (covariance rule).
    pub keypoint_sigma_px: f64,
    /// Radius of the fixed rule, pixels.
    pub fixed_radius_px: f32,
    /// Use each point's viewing cone and distance range.
    pub use_visibility: bool,
    /// Extra angle beyond the observed viewing cone, degrees.
    pub view_angle_slack_deg: f64,
    /// Distance range widened by this ratio.
    pub distance_slack_ratio: f64,
}

impl Default for ProjectionSection {
    fn default() -> Self {
        let d = ProjectionConfig::default();
        let (sigma_factor, min_radius_px, max_radius_px, keypoint_sigma_px) = match d.radius {
            RadiusMode::FromCovariance {
                sigma_factor,
                min_radius_px,
                max_radius_px,
                keypoint_sigma_px,
            } => (
                sigma_factor,
                min_radius_px,
                max_radius_px,
                keypoint_sigma_px,
            ),
            RadiusMode::Fixed { .. } => (3.0, 4.0, 48.0, 1.0),
        };
        Self {
            near_m: d.near_m,
            far_m: d.far_m,
            margin_px: d.margin_px,
            radius: RadiusRule::Covariance,
            sigma_factor,
            min_radius_px,
            max_radius_px,
            keypoint_sigma_px,
            fixed_radius_px: 16.0,
            use_visibility: d.use_visibility,
            // The detect default (20 degrees), written in degrees so the file round-trips exactly.
            view_angle_slack_deg: 20.0,
            distance_slack_ratio: d.distance_slack_ratio,
        }
    }
}

impl ProjectionSection {
    /// The detect crate's projection config.
    pub fn to_detect(&self) -> ProjectionConfig {
        ProjectionConfig {
            near_m: self.near_m,
            far_m: self.far_m,
            margin_px: self.margin_px,
            radius: match self.radius {
                RadiusRule::Covariance => RadiusMode::FromCovariance {
                    sigma_factor: self.sigma_factor,
                    min_radius_px: self.min_radius_px,
                    max_radius_px: self.max_radius_px,
                    keypoint_sigma_px: self.keypoint_sigma_px,
                },
                RadiusRule::Fixed => RadiusMode::Fixed {
                    radius_px: self.fixed_radius_px,
                },
            },
            use_visibility: self.use_visibility,
            view_angle_slack_rad: self.view_angle_slack_deg.to_radians(),
            distance_slack_ratio: self.distance_slack_ratio,
        }
    }
}

/// Directed-search matching ([`MatchConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MatchingSection {
    /// Lowe ratio on plain distances, (0, 1].
    pub ratio: f32,
    /// Largest accepted descriptor distance (u8 units, not squared; COLMAP 0.7 · 512 = 358).
    pub max_distance: u32,
    /// Grid cell size, pixels (speed only).
    pub cell_size_px: f32,
    /// Radius clamp of the matcher, pixels.
    pub max_radius_px: f32,
}

impl Default for MatchingSection {
    fn default() -> Self {
        let d = MatchConfig::default();
        Self {
            ratio: d.ratio,
            max_distance: (f64::from(d.max_distance_sq)).sqrt().round() as u32,
            cell_size_px: d.cell_size_px,
            max_radius_px: d.max_radius_px,
        }
    }
}

impl MatchingSection {
    /// The detect crate's match config.
    // `..Default` keeps this compiling while the detect crate grows fields.
    #[allow(clippy::needless_update)]
    pub fn to_detect(&self) -> MatchConfig {
        MatchConfig {
            ratio: self.ratio,
            max_distance_sq: self.max_distance.saturating_mul(self.max_distance),
            cell_size_px: self.cell_size_px,
            max_radius_px: self.max_radius_px,
            // Parameters added to the detect crate later keep its defaults.
            ..MatchConfig::default()
        }
    }
}

/// Pose refinement from the first matching pass, then a second, tighter pass
/// ([`RefineConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RefineSection {
    /// Refine at all (off: one matching pass with the reported pose).
    pub enabled: bool,
    /// Inlier threshold, pixels.
    pub inlier_threshold_px: f64,
    /// RANSAC hypotheses at most.
    pub max_iterations: u32,
    /// RANSAC confidence.
    pub confidence: f64,
    /// Fewest inliers to accept the refined pose.
    pub min_inliers: usize,
    /// Largest accepted camera-centre change, metres.
    pub max_translation_change_m: f64,
    /// Largest accepted rotation change, degrees.
    pub max_rotation_change_deg: f64,
    /// Gauss-Newton iterations.
    pub gauss_newton_iterations: u32,
    /// RANSAC seed.
    pub seed: u64,
    /// Second pass: multiple of the projected pixel σ from the refined pose's covariance.
    pub second_pass_sigma_factor: f64,
    /// Second pass: radius floor, pixels.
    pub second_pass_min_radius_px: f64,
    /// Second pass: radius clamp, pixels.
    pub second_pass_max_radius_px: f64,
    /// The refined covariance is optimistic; it is multiplied by this before the second pass.
    pub second_pass_covariance_scale: f64,
    /// The first (wide) pass uses at most this many features (in four windows, see
    /// `mapdelta_detect::FirstPassPlan`), only to feed the refinement; 0 = all.
    pub first_pass_max_features: usize,
}

impl Default for RefineSection {
    fn default() -> Self {
        let d = RefineConfig::default();
        Self {
            enabled: true,
            inlier_threshold_px: d.inlier_threshold_px,
            max_iterations: d.max_iterations,
            confidence: d.confidence,
            min_inliers: d.min_inliers,
            max_translation_change_m: d.max_translation_change_m,
            // The detect default (5 degrees).
            max_rotation_change_deg: 5.0,
            gauss_newton_iterations: d.gauss_newton_iterations,
            seed: d.seed,
            second_pass_sigma_factor: 3.0,
            second_pass_min_radius_px: 4.0,
            second_pass_max_radius_px: 16.0,
            second_pass_covariance_scale: 4.0,
            first_pass_max_features: FrameConfig::default().first_pass_max_features,
        }
    }
}

impl RefineSection {
    /// Radius rule of the second pass.
    pub fn second_pass_radius(&self) -> RadiusMode {
        RadiusMode::FromCovariance {
            sigma_factor: self.second_pass_sigma_factor,
            min_radius_px: self.second_pass_min_radius_px,
            max_radius_px: self.second_pass_max_radius_px,
            keypoint_sigma_px: 1.0,
        }
    }

    /// The detect crate's refine config.
    pub fn to_detect(&self) -> RefineConfig {
        RefineConfig {
            inlier_threshold_px: self.inlier_threshold_px,
            max_iterations: self.max_iterations,
            confidence: self.confidence,
            min_inliers: self.min_inliers,
            max_translation_change_m: self.max_translation_change_m,
            max_rotation_change_rad: self.max_rotation_change_deg.to_radians(),
            gauss_newton_iterations: self.gauss_newton_iterations,
            seed: self.seed,
        }
    }
}

/// Clustering of unmatched features into change regions ([`RegionConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegionsSection {
    /// DBSCAN radius, pixels.
    pub eps_px: f64,
    /// DBSCAN min_samples.
    pub min_points: usize,
    /// Smallest reported cluster, features.
    pub min_features: usize,
    /// Lowest reported score, [0, 1].
    pub min_score: f32,
    /// Box padding, pixels.
    pub bbox_padding_px: f32,
    /// Box around the cluster's core points only (false: all members).
    pub bbox_from_core_points: bool,
    /// Accepted regions closer than this are merged, pixels (negative: no merging).
    pub merge_gap_px: f32,
    /// Inset of the occlusion test box, [0, 0.5).
    pub inner_inset: f32,
    /// Relative depth tolerance of the occlusion test.
    pub depth_tolerance: f32,
    /// Share of map points behind a new object still matched, (0, 1).
    pub occluder_seen_rate: f32,
    /// Match rate of features on a new object, (0, 1).
    pub new_object_match_rate: f32,
}

impl Default for RegionsSection {
    fn default() -> Self {
        let d = RegionConfig::default();
        Self {
            eps_px: d.eps_px,
            min_points: d.min_points,
            min_features: d.min_features,
            min_score: d.min_score,
            bbox_padding_px: d.bbox_padding_px,
            bbox_from_core_points: d.bbox_from_core_points,
            merge_gap_px: d.merge_gap_px,
            inner_inset: d.inner_inset,
            depth_tolerance: d.depth_tolerance,
            occluder_seen_rate: d.occluder_seen_rate,
            new_object_match_rate: d.new_object_match_rate,
        }
    }
}

impl RegionsSection {
    /// The detect crate's region config.
    // `..Default` keeps this compiling while the detect crate grows fields.
    #[allow(clippy::needless_update)]
    pub fn to_detect(&self) -> RegionConfig {
        RegionConfig {
            eps_px: self.eps_px,
            min_points: self.min_points,
            min_features: self.min_features,
            min_score: self.min_score,
            bbox_padding_px: self.bbox_padding_px,
            bbox_from_core_points: self.bbox_from_core_points,
            merge_gap_px: self.merge_gap_px,
            inner_inset: self.inner_inset,
            depth_tolerance: self.depth_tolerance,
            occluder_seen_rate: self.occluder_seen_rate,
            new_object_match_rate: self.new_object_match_rate,
            // Parameters added to the detect crate later keep its defaults.
            ..RegionConfig::default()
        }
    }
}

/// Multi-view change test ([`ParallaxConfig`], `docs/change-score.md`): unmatched features
/// triangulated against the previous and the next processed frame, objects where they lie in
/// front of the map. When enabled, its objects are the frame's detections, and each frame's
/// result leaves the compute stage once the next frame has been processed (one frame of
/// latency; the last frame of a run uses its previous frame only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ParallaxSection {
    /// Use the multi-view test (false: the single-frame DBSCAN regions are the detections).
    pub enabled: bool,
    /// Frames further apart in exposure time are not neighbours, microseconds.
    pub max_neighbour_gap_us: u64,
    /// Largest distance of a candidate from the epipolar line, pixels.
    pub epipolar_px: f64,
    /// Lowe ratio between the two frames' descriptors.
    pub ratio: f32,
    /// Largest accepted descriptor distance (not squared), uint8 units.
    pub max_distance: u32,
    /// Smallest angle between the two rays of a triangulated feature, degrees.
    pub min_parallax_deg: f64,
    /// Neighbouring frames closer than this are not used, metres.
    pub min_baseline_m: f64,
    /// Triangulated depths below this are discarded, metres.
    pub min_depth_m: f64,
    /// Triangulated depths above this are discarded, metres.
    pub max_depth_m: f64,
    /// Map points projected within this radius give the surface depth, pixels.
    pub surface_radius_px: f32,
    /// The surface depth is this percentile (0-1) of their depths.
    pub surface_percentile: f32,
    /// Radius of the hidden-map-point test, pixels.
    pub occlusion_radius_px: f32,
    /// A map point is hidden when a neighbour is nearer by this share of its depth.
    pub occlusion_ratio: f32,
    /// In front of the map: depth / surface depth below this.
    pub front_ratio_max: f64,
    /// Ratios below this are mismatches.
    pub front_ratio_min: f64,
    /// DBSCAN radius over the seeds' 3D positions, metres.
    pub cluster_eps_m: f64,
    /// DBSCAN min_samples; also the fewest seeds of an object.
    pub cluster_min_points: usize,
    /// Map points within this horizontal distance give an object's ground height, metres.
    pub ground_radius_m: f64,
    /// The ground height is this percentile (0-1) of their heights.
    pub ground_percentile: f64,
    /// Object boxes overlapping by more than this IoU are merged.
    pub merge_iou: f32,
}

impl Default for ParallaxSection {
    fn default() -> Self {
        let d = ParallaxConfig::default();
        Self {
            enabled: true,
            max_neighbour_gap_us: 10_000_000,
            epipolar_px: d.epipolar_px,
            ratio: d.ratio,
            max_distance: d.max_distance,
            min_parallax_deg: d.min_parallax_deg,
            min_baseline_m: d.min_baseline_m,
            min_depth_m: d.min_depth_m,
            max_depth_m: d.max_depth_m,
            surface_radius_px: d.surface_radius_px,
            surface_percentile: d.surface_percentile,
            occlusion_radius_px: d.occlusion_radius_px,
            occlusion_ratio: d.occlusion_ratio,
            front_ratio_max: d.front_ratio_max,
            front_ratio_min: d.front_ratio_min,
            cluster_eps_m: d.cluster_eps_m,
            cluster_min_points: d.cluster_min_points,
            ground_radius_m: d.ground_radius_m,
            ground_percentile: d.ground_percentile,
            merge_iou: d.merge_iou,
        }
    }
}

impl ParallaxSection {
    /// The detect crate's config.
    pub fn to_detect(&self) -> ParallaxConfig {
        ParallaxConfig {
            epipolar_px: self.epipolar_px,
            ratio: self.ratio,
            max_distance: self.max_distance,
            min_parallax_deg: self.min_parallax_deg,
            min_baseline_m: self.min_baseline_m,
            min_depth_m: self.min_depth_m,
            max_depth_m: self.max_depth_m,
            surface_radius_px: self.surface_radius_px,
            surface_percentile: self.surface_percentile,
            occlusion_radius_px: self.occlusion_radius_px,
            occlusion_ratio: self.occlusion_ratio,
            front_ratio_max: self.front_ratio_max,
            front_ratio_min: self.front_ratio_min,
            cluster_eps_m: self.cluster_eps_m,
            cluster_min_points: self.cluster_min_points,
            ground_radius_m: self.ground_radius_m,
            ground_percentile: self.ground_percentile,
            merge_iou: self.merge_iou,
        }
    }
}

/// The whole file.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Queues, workers, overload policy, pairing.
    pub pipeline: PipelineSection,
    /// MAVLink ingest: clock, pose buffer (tolerances, gap, extrapolation), fix gate.
    pub ingest: IngestConfig,
    /// SIFT.
    pub sift: SiftSection,
    /// Map projection.
    pub projection: ProjectionSection,
    /// Matching.
    pub matching: MatchingSection,
    /// Pose refinement and second pass.
    pub refine: RefineSection,
    /// Change regions.
    pub regions: RegionsSection,
    /// Multi-view change test.
    pub parallax: ParallaxSection,
    /// Classification and the map-update decision.
    pub classify: crate::labels::ClassifySection,
}

impl PipelineConfig {
    /// The detect crate's per-frame chain config.
    // `..Default` keeps this compiling while the detect crate grows fields.
    #[allow(clippy::needless_update)]
    pub fn frame_config(&self) -> FrameConfig {
        FrameConfig {
            projection: self.projection.to_detect(),
            matching: self.matching.to_detect(),
            refine_enabled: self.refine.enabled,
            refine: self.refine.to_detect(),
            second_pass_radius: self.refine.second_pass_radius(),
            second_pass_covariance_scale: self.refine.second_pass_covariance_scale,
            regions: self.regions.to_detect(),
            first_pass_max_features: self.refine.first_pass_max_features,
            // Parameters added to the detect crate later keep its defaults.
            ..FrameConfig::default()
        }
    }

    /// Reads, parses and checks a config file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and checks TOML text; `path` names it in errors.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let cfg: PipelineConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        cfg.check(path)?;
        Ok(cfg)
    }

    /// Checks every section (bounds of the pipeline section here, the others through the
    /// owning crates' validators).
    pub fn check(&self, path: &Path) -> Result<(), ConfigError> {
        let invalid = |field: &str, reason: String| ConfigError::Invalid {
            path: path.to_path_buf(),
            field: field.to_string(),
            reason,
        };
        let p = &self.pipeline;
        for (field, v) in [
            ("pipeline.frame_queue", p.frame_queue),
            ("pipeline.compute_queue", p.compute_queue),
            ("pipeline.result_queue", p.result_queue),
            ("pipeline.compute_workers", p.compute_workers),
        ] {
            if v == 0 {
                return Err(invalid(field, "must be at least 1".into()));
            }
        }
        if p.compute_workers > 64 {
            return Err(invalid(
                "pipeline.compute_workers",
                format!("{} is more than 64", p.compute_workers),
            ));
        }
        self.ingest
            .validate()
            .map_err(|e| invalid("ingest", e.to_string()))?;
        self.sift
            .options()
            .check()
            .map_err(|e| invalid("sift", e.to_string()))?;
        if self.sift.cap == SiftCap::Grid && self.sift.grid_cells.contains(&0) {
            return Err(invalid("sift.grid_cells", "must be at least 1 each".into()));
        }
        self.projection
            .to_detect()
            .validate()
            .map_err(|e| invalid("projection", e.to_string()))?;
        self.matching
            .to_detect()
            .validate()
            .map_err(|e| invalid("matching", e.to_string()))?;
        if self.refine.enabled {
            self.refine
                .to_detect()
                .validate()
                .map_err(|e| invalid("refine", e.to_string()))?;
        }
        self.refine
            .second_pass_radius()
            .validate()
            .map_err(|e| invalid("refine", e.to_string()))?;
        let scale = self.refine.second_pass_covariance_scale;
        if !(scale.is_finite() && scale > 0.0) {
            return Err(invalid(
                "refine.second_pass_covariance_scale",
                format!("{scale} must be finite and > 0"),
            ));
        }
        self.regions
            .to_detect()
            .validate()
            .map_err(|e| invalid("regions", e.to_string()))?;
        self.parallax
            .to_detect()
            .validate()
            .map_err(|e| invalid("parallax", e.to_string()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        cfg.check(&path).expect("valid");
        // Every key of the pipeline's own sections appears in the file (so the file documents
        // them all); `ingest` shows only a subset (see docs/mavlink.md for the rest).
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
        // Where the file departs from the built-in defaults it is deliberate (tuned on the
        // fixture): list them so a change shows up in review.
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
        eprintln!("config/mapdelta.toml differs from the defaults in: {differ:?}");
    }

    #[test]
    fn unknown_keys_are_errors_naming_the_line() {
        let err = PipelineConfig::from_toml_str(
            "[pipeline]\nframe_queue = 4\nframe_queu = 3\n",
            Path::new("x.toml"),
        )
        .expect_err("typo must be refused");
        let msg = err.to_string();
        assert!(
            msg.contains("x.toml") && msg.contains("frame_queu"),
            "{msg}"
        );
        assert!(msg.contains("line 3"), "{msg}");
    }

    #[test]
    fn out_of_range_values_name_the_field() {
        let err =
            PipelineConfig::from_toml_str("[pipeline]\ncompute_queue = 0\n", Path::new("c.toml"))
                .expect_err("zero queue");
        assert!(err.to_string().contains("pipeline.compute_queue"), "{err}");
        let err = PipelineConfig::from_toml_str("[matching]\nratio = 1.5\n", Path::new("c.toml"))
            .expect_err("ratio > 1");
        assert!(err.to_string().contains("ratio"), "{err}");
        let err = PipelineConfig::from_toml_str(
            "[ingest.pose_buffer]\ncapacity = 1\n",
            Path::new("c.toml"),
        )
        .expect_err("capacity 1");
        assert!(err.to_string().contains("capacity"), "{err}");
    }

    #[test]
    fn sections_convert_to_the_detect_configs() {
        let cfg = PipelineConfig::from_toml_str(
            "[projection]\nradius = \"fixed\"\nfixed_radius_px = 7.5\n[matching]\nmax_distance = 300\n[pipeline]\noverload = \"block\"\n",
            Path::new("c.toml"),
        )
        .expect("valid");
        assert_eq!(
            cfg.projection.to_detect().radius,
            RadiusMode::Fixed { radius_px: 7.5 }
        );
        assert_eq!(cfg.matching.to_detect().max_distance_sq, 90_000);
        assert_eq!(cfg.pipeline.overload, OverloadPolicy::Block);
        // Defaults round-trip to the detect crate's defaults.
        let d = PipelineConfig::default();
        assert_eq!(d.projection.to_detect(), ProjectionConfig::default());
        assert_eq!(d.regions.to_detect(), RegionConfig::default());
        assert_eq!(d.refine.to_detect(), RefineConfig::default());
        assert_eq!(d.matching.to_detect(), MatchConfig::default());
        assert_eq!(d.frame_config(), FrameConfig::default());
    }
}
