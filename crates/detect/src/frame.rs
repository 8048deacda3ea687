//! The whole per-frame chain: projection -> directed matching -> pose refinement -> second,
//! tighter pass -> change regions, with per-stage timings.

use std::time::Instant;

use mapdelta_geom::camera::Camera;
use mapdelta_map::Map;
use nalgebra::{Vector2, Vector3};

use crate::error::DetectError;
use crate::features::FrameFeatures;
use crate::matching::{MatchConfig, MatchResult, Matcher};
use crate::projection::{
    project_map_with_covariance, reproject, PoseCovariance, PoseUncertainty, Projection,
    ProjectionConfig, RadiusMode,
};
use crate::refine::{refine_pose, CamFromWorld, Correspondence, RefineConfig, Refinement};
use crate::regions::{change_regions, ChangeRegion, RegionConfig};

/// Default of [`FrameConfig::first_pass_max_features`]. Refinement needs far fewer matches
/// than a frame has (at least `RefineConfig::min_inliers`, 15): on the simulator trials (20
/// seeds x 12 frames each, trials 1-3) 120, 250, 500, 1000 and 2000 give the same recall,
/// precision and false-region figures, and on the fixture flights 500 and 2000 the same
/// score (`docs/benchmarks.md`); 500 keeps a wide margin for frames where few features match.
pub const DEFAULT_FIRST_PASS_MAX_FEATURES: usize = 500;

/// Parameters of [`detect_frame`].
#[derive(Debug, Clone, PartialEq)]
pub struct FrameConfig {
    /// First-pass projection (radius from the reported pose's uncertainty).
    pub projection: ProjectionConfig,
    /// Matching (both passes).
    pub matching: MatchConfig,
    /// Run refinement and the second pass.
    pub refine_enabled: bool,
    /// Refinement.
    pub refine: RefineConfig,
    /// Radius rule of the second pass (fed with the refined pose's covariance).
    pub second_pass_radius: RadiusMode,
    /// The refined covariance `σ² (JᵀJ)⁻¹` is optimistic (map-point errors are correlated);
    /// it is multiplied by this before the second pass.
    pub second_pass_covariance_scale: f64,
    /// Change regions.
    pub regions: RegionConfig,
    /// At most this many features (an even stride through them) take part in the first,
    /// wide-radius pass, whose only job is to give refinement enough matches; every feature
    /// takes part in the second pass. 0 = all. If refinement is not accepted, the first pass
    /// is repeated with all features so the result always covers the whole frame.
    pub first_pass_max_features: usize,
}

impl Default for FrameConfig {
    fn default() -> Self {
        FrameConfig {
            projection: ProjectionConfig::default(),
            matching: MatchConfig::default(),
            refine_enabled: true,
            refine: RefineConfig::default(),
            second_pass_radius: RadiusMode::FromCovariance {
                sigma_factor: 3.0,
                min_radius_px: 4.0,
                max_radius_px: 16.0,
                keypoint_sigma_px: 1.0,
            },
            second_pass_covariance_scale: 4.0,
            regions: RegionConfig::default(),
            first_pass_max_features: DEFAULT_FIRST_PASS_MAX_FEATURES,
        }
    }
}

/// Wall-clock time of each stage, microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageTimings {
    /// First projection.
    pub projection_us: u64,
    /// First matching pass.
    pub matching_us: u64,
    /// Pose refinement.
    pub refinement_us: u64,
    /// Second projection + matching (0 if not run).
    pub second_pass_us: u64,
    /// Clustering and scoring.
    pub regions_us: u64,
    /// Everything.
    pub total_us: u64,
}

/// Result of [`detect_frame`].
#[derive(Debug, Clone, PartialEq)]
pub struct FrameDetection {
    /// The pose the final pass used (refined if refinement was accepted, else the reported).
    pub pose: CamFromWorld,
    /// Projection of the final pass.
    pub projection: Projection,
    /// Matches of the final pass (`unseen_points` index `projection.points`).
    pub matches: MatchResult,
    /// Number of matches of the first pass.
    pub first_pass_matches: usize,
    /// The refinement report (None when disabled).
    pub refinement: Option<Refinement>,
    /// Whether the second pass ran (refinement accepted).
    pub second_pass: bool,
    /// Change regions.
    pub regions: Vec<ChangeRegion>,
    /// Stage timings.
    pub timings: StageTimings,
}

fn micros(since: Instant) -> u64 {
    u64::try_from(since.elapsed().as_micros()).unwrap_or(u64::MAX)
}

/// 2D-3D correspondences of matches (map positions, keypoint pixels). Matches naming a
/// feature or map point that does not exist are errors.
pub fn correspondences_of<D: AsRef<[u8]>>(
    map: &Map<D>,
    features: &FrameFeatures,
    result: &MatchResult,
) -> Result<Vec<Correspondence>, DetectError> {
    let positions = map.positions_enu_m();
    result
        .matches
        .iter()
        .enumerate()
        .map(|(k, m)| {
            let p = positions
                .get(m.map_index as usize)
                .ok_or(DetectError::MapIndexOutOfRange {
                    projected_index: m.projected_index as usize,
                    map_index: m.map_index,
                    map_len: positions.len(),
                })?;
            let kp = features.keypoints.get(m.feature_index as usize).ok_or(
                DetectError::FeatureIndexOutOfRange {
                    match_index: k,
                    feature_index: m.feature_index,
                    feature_len: features.len(),
                },
            )?;
            Ok(Correspondence {
                point_in_world: Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])),
                pixel_px: Vector2::new(f64::from(kp.x_px), f64::from(kp.y_px)),
            })
        })
        .collect()
}

/// Runs the per-frame chain on one frame.
///
/// `reported` is the frame's camera pose from telemetry (camera <- world, world = the map's
/// ENU frame) and `uncertainty` its 1-σ error. The first pass projects with radii from that
/// uncertainty; if refinement is enabled and accepted (see [`refine_pose`]), a second pass
/// projects from the refined pose with radii from its (scaled) covariance and replaces the
/// first. Regions are computed from the final pass.
pub fn detect_frame<D: AsRef<[u8]>>(
    map: &Map<D>,
    camera: &Camera,
    reported: &CamFromWorld,
    uncertainty: &PoseUncertainty,
    features: &FrameFeatures,
    cfg: &FrameConfig,
) -> Result<FrameDetection, DetectError> {
    if !(cfg.second_pass_covariance_scale.is_finite() && cfg.second_pass_covariance_scale > 0.0) {
        return Err(DetectError::InvalidConfig {
            field: "FrameConfig::second_pass_covariance_scale",
            value: cfg.second_pass_covariance_scale.to_string(),
            reason: "must be finite and > 0",
        });
    }
    let start = Instant::now();
    let mut timings = StageTimings::default();
    // One matcher for every pass of the frame: its scratch space is allocated once.
    let mut matcher = Matcher::new();

    let t = Instant::now();
    let cov = PoseCovariance::from_uncertainty(uncertainty, &reported.rotation_matrix())?;
    let mut projection = project_map_with_covariance(map, camera, reported, &cov, &cfg.projection)?;
    timings.projection_us = micros(t);

    // First pass: all features, or an even stride of them when refinement will follow.
    let t = Instant::now();
    let n = features.len();
    let subsample =
        cfg.refine_enabled && cfg.first_pass_max_features > 0 && n > cfg.first_pass_max_features;
    let (first_features, first_index): (std::borrow::Cow<'_, FrameFeatures>, Option<Vec<u32>>) =
        if subsample {
            let stride = n.div_ceil(cfg.first_pass_max_features);
            let idx: Vec<u32> = (0..n).step_by(stride).map(|i| i as u32).collect();
            let sub = FrameFeatures {
                keypoints: idx
                    .iter()
                    .filter_map(|&i| features.keypoints.get(i as usize).copied())
                    .collect(),
                descriptors: idx
                    .iter()
                    .filter_map(|&i| features.descriptors.get(i as usize).copied())
                    .collect(),
            };
            (std::borrow::Cow::Owned(sub), Some(idx))
        } else {
            (std::borrow::Cow::Borrowed(features), None)
        };
    let mut matches = matcher.run(
        &projection.points,
        map.descriptors(),
        &first_features,
        &cfg.matching,
    )?;
    // Back to the frame's feature indices.
    if let Some(idx) = &first_index {
        for m in &mut matches.matches {
            m.feature_index = idx
                .get(m.feature_index as usize)
                .copied()
                .unwrap_or(u32::MAX);
        }
    }
    timings.matching_us = micros(t);
    let first_pass_matches = matches.matches.len();

    let mut pose = *reported;
    let mut refinement = None;
    let mut second_pass = false;
    if cfg.refine_enabled {
        let t = Instant::now();
        let corr = correspondences_of(map, features, &matches)?;
        let r = refine_pose(camera, reported, &corr, &cfg.refine)?;
        timings.refinement_us = micros(t);
        if let (true, Some(rcov)) = (r.accepted, r.covariance) {
            let t = Instant::now();
            let scaled = PoseCovariance {
                cov: rcov.cov * cfg.second_pass_covariance_scale,
            };
            let second_cfg = ProjectionConfig {
                radius: cfg.second_pass_radius,
                ..cfg.projection.clone()
            };
            projection = reproject(&projection, map, camera, &r.pose, &scaled, &second_cfg)?;
            matches = matcher.run(
                &projection.points,
                map.descriptors(),
                features,
                &cfg.matching,
            )?;
            timings.second_pass_us = micros(t);
            pose = r.pose;
            second_pass = true;
        }
        refinement = Some(r);
    }
    if first_index.is_some() && !second_pass {
        // Refinement failed: the final result must cover every feature.
        let t = Instant::now();
        matches = matcher.run(
            &projection.points,
            map.descriptors(),
            features,
            &cfg.matching,
        )?;
        timings.matching_us += micros(t);
    }

    let t = Instant::now();
    let regions = change_regions(
        features,
        &projection.points,
        &matches,
        (camera.width_px(), camera.height_px()),
        &cfg.regions,
    )?;
    timings.regions_us = micros(t);
    timings.total_us = micros(start);
    Ok(FrameDetection {
        pose,
        projection,
        matches,
        first_pass_matches,
        refinement,
        second_pass,
        regions,
        timings,
    })
}
