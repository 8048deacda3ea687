//! The whole per-frame chain: projection -> directed matching -> pose refinement -> second,
//! tighter pass, with per-stage timings.

use std::time::Instant;

use mapdelta_geom::camera::Camera;
use mapdelta_map::Map;
use mapdelta_types::{micros, Stage, StageTimes};
use nalgebra::{Vector2, Vector3};

use crate::error::DetectError;
use crate::features::{FrameFeatures, Keypoint};
use crate::matching::{MatchConfig, MatchResult, Matcher};
use crate::projection::{
    project_map_in_windows, project_map_with_covariance, reproject, PoseCovariance,
    PoseUncertainty, ProjectedPoint, Projection, ProjectionConfig, ProjectionStats, RadiusMode,
};
use crate::refine::{refine_pose, CamFromWorld, Correspondence, RefineConfig, Refinement};

/// Default of [`FrameConfig::first_pass_max_features`]. Refinement needs far fewer matches
/// than a frame has (at least `RefineConfig::min_inliers`, 15): on the simulator trials (20
/// seeds x 12 frames each, trials 1-3) 120, 250, 500, 1000 and 2000 give the same recall,
/// precision and false-region figures, and on the fixture flights 500 and 2000 the same
/// score (`docs/benchmarks.md`); 500 keeps a wide margin for frames where few features match.
pub const DEFAULT_FIRST_PASS_MAX_FEATURES: usize = 500;

/// Parameters of [`detect_frame`].
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields, default))]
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
    /// At most this many features take part in the first, wide-radius pass, whose only job is
    /// to give refinement enough matches; every feature takes part in the second pass. 0 =
    /// all. They are an even spread of the features inside four windows, one around the
    /// centre of each image quadrant, grown until they hold enough features (see
    /// [`FirstPassPlan`]); only map points within reach of the windows get a first-pass
    /// search radius and take part. If refinement is not accepted, every projected
    /// point gets its radius and the frame is matched again with every feature, so the result
    /// always covers it.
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
            first_pass_max_features: DEFAULT_FIRST_PASS_MAX_FEATURES,
        }
    }
}

impl FrameConfig {
    /// Checks every part (the refinement only when enabled, as [`detect_frame`] uses it only
    /// then); the error names the field, e.g. `MatchConfig::ratio`.
    pub fn validate(&self) -> Result<(), DetectError> {
        self.projection.validate()?;
        self.matching.validate()?;
        if self.refine_enabled {
            self.refine.validate()?;
        }
        self.second_pass_radius.validate()?;
        if !(self.second_pass_covariance_scale.is_finite()
            && self.second_pass_covariance_scale > 0.0)
        {
            return Err(DetectError::InvalidConfig {
                field: "FrameConfig::second_pass_covariance_scale",
                value: self.second_pass_covariance_scale.to_string(),
                reason: "must be finite and > 0",
            });
        }
        Ok(())
    }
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
    /// Wall-clock time of each stage that ran: [`Stage::Project`] (first projection, plus the
    /// fallback re-projection), [`Stage::Match`] (first pass, plus the fallback pass),
    /// [`Stage::Refine`] (when enabled) and [`Stage::SecondPass`] (projection + matching, when
    /// it ran).
    pub timings: StageTimes,
    /// Wall-clock time of the whole chain, microseconds.
    pub total_us: u64,
}

/// How the first pass is restricted when the frame has more than
/// [`FrameConfig::first_pass_max_features`] features.
///
/// Four windows, centred on the centres of the image quadrants, each `a·w/2 x a·h/2` pixels
/// (all four together cover a fraction `a²` of the image). `a` starts where the windows would
/// hold 1.5 times the wanted count at uniform density and grows by a quarter until they hold
/// it (at `a = 1` they tile the image). The first pass takes an even spread of the features
/// inside (in index order), and the projection gives a search radius only to map points whose
/// pixel lies within the widest reach a point's circle can have (the radius rule's clamp, the
/// matcher's clamp, the ratio-test radius, plus 1 px for rounding) of a window: every map point
/// whose circle can contain one of those features takes part, so the first pass's matches are
/// exactly those of a pass over every map point with the same features.
#[derive(Debug, Clone, PartialEq)]
pub struct FirstPassPlan {
    /// The four windows, `[x_min, y_min, x_max, y_max]`, pixels.
    pub windows_px: Vec<[f64; 4]>,
    /// The windows widened by the reach of a point's circle: the points that get a radius.
    pub searched_px: Vec<[f64; 4]>,
    /// The features of the first pass (indices into the frame's features, ascending).
    pub features: Vec<u32>,
}

/// Widest circle a projected point can bring to matching under `projection` and `matching`:
/// its radius (at most the rule's clamp, and the matcher's), or the ratio-test radius.
fn reach_px(projection: &ProjectionConfig, matching: &MatchConfig) -> f64 {
    let rule_max = match projection.radius {
        RadiusMode::Fixed { radius_px } => f64::from(radius_px),
        RadiusMode::FromCovariance { max_radius_px, .. } => max_radius_px,
    };
    rule_max
        .min(f64::from(matching.max_radius_px))
        .max(f64::from(matching.ratio_radius_px))
}

impl FirstPassPlan {
    /// The plan [`detect_frame`] follows for these features under `cfg`: `None` when every
    /// feature takes part in the first pass (refinement disabled, `first_pass_max_features`
    /// 0, or no more features than it).
    pub fn for_frame(
        camera: &Camera,
        features: &FrameFeatures,
        cfg: &FrameConfig,
    ) -> Option<FirstPassPlan> {
        let n = features.len();
        let restrict = cfg.refine_enabled
            && cfg.first_pass_max_features > 0
            && n > cfg.first_pass_max_features;
        restrict.then(|| {
            FirstPassPlan::new(
                camera.width_px(),
                camera.height_px(),
                &features.keypoints,
                cfg.first_pass_max_features,
                reach_px(&cfg.projection, &cfg.matching),
            )
        })
    }

    /// The plan for a frame of `width_px x height_px` with these keypoints, taking at most
    /// `max_features` (> 0) of them; `reach` as in [`FirstPassPlan`]. Keypoints with a
    /// non-finite position are never chosen.
    pub fn new(
        width_px: u32,
        height_px: u32,
        keypoints: &[Keypoint],
        max_features: usize,
        reach_px: f64,
    ) -> FirstPassPlan {
        let (w, h) = (f64::from(width_px), f64::from(height_px));
        let windows = |a: f64| -> Vec<[f64; 4]> {
            let (hw, hh) = (a * w / 4.0, a * h / 4.0);
            [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)]
                .iter()
                .map(|&(fx, fy)| {
                    let (cx, cy) = (fx * w, fy * h);
                    [cx - hw, cy - hh, cx + hw, cy + hh]
                })
                .collect()
        };
        let inside = |ws: &[[f64; 4]], k: &Keypoint| {
            let (x, y) = (f64::from(k.x_px), f64::from(k.y_px));
            ws.iter()
                .any(|b| x >= b[0] && y >= b[1] && x <= b[2] && y <= b[3])
        };
        let n = keypoints.len().max(1) as f64;
        let mut a = (1.5 * max_features as f64 / n).sqrt().clamp(0.0, 1.0);
        let (windows_px, chosen) = loop {
            let ws = windows(a);
            let chosen: Vec<u32> = keypoints
                .iter()
                .enumerate()
                .filter(|(_, k)| inside(&ws, k))
                .map(|(i, _)| i as u32)
                .collect();
            if chosen.len() >= max_features || a >= 1.0 {
                break (ws, chosen);
            }
            a = (a * 1.25).min(1.0);
        };
        // An even spread of `max_features` of them: positions `⌊k·len / max⌋`.
        let features = if chosen.len() <= max_features {
            chosen
        } else {
            (0..max_features)
                .filter_map(|k| chosen.get(k * chosen.len() / max_features).copied())
                .collect()
        };
        let r = reach_px + 1.0;
        let searched_px = windows_px
            .iter()
            .map(|b| [b[0] - r, b[1] - r, b[2] + r, b[3] + r])
            .collect();
        FirstPassPlan {
            windows_px,
            searched_px,
            features,
        }
    }

    /// The first pass's features out of the frame's `features` (those the plan was made for;
    /// an index past their end is left out).
    pub fn select(&self, features: &FrameFeatures) -> FrameFeatures {
        let pick = |i: &u32| {
            let i = *i as usize;
            features
                .keypoints
                .get(i)
                .copied()
                .zip(features.descriptors.get(i).copied())
        };
        let (keypoints, descriptors) = self.features.iter().filter_map(pick).unzip();
        FrameFeatures {
            keypoints,
            descriptors,
        }
    }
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

/// Runs the per-frame chain on one frame: [`FrameDetector::detect`] with a fresh detector.
pub fn detect_frame<D: AsRef<[u8]>>(
    map: &Map<D>,
    camera: &Camera,
    reported: &CamFromWorld,
    uncertainty: &PoseUncertainty,
    features: &FrameFeatures,
    cfg: &FrameConfig,
) -> Result<FrameDetection, DetectError> {
    FrameDetector::new().detect(map, camera, reported, uncertainty, features, cfg)
}

/// The per-frame chain, keeping the matcher's scratch space (its point grid, lanes and
/// per-feature buffers, sized for the largest frame so far) from frame to frame. The same
/// results as [`detect_frame`].
#[derive(Debug, Default)]
pub struct FrameDetector {
    /// Every matching pass of every frame runs on this one.
    matcher: Matcher,
}

impl FrameDetector {
    /// A detector with empty scratch space.
    pub fn new() -> FrameDetector {
        FrameDetector {
            matcher: Matcher::new(),
        }
    }

    /// Runs the per-frame chain on one frame.
    ///
    /// `reported` is the frame's camera pose from telemetry (camera <- world, world = the
    /// map's ENU frame) and `uncertainty` its 1-σ error. The first pass projects with radii
    /// from that uncertainty; if refinement is enabled and accepted (see [`refine_pose`]), a
    /// second pass projects from the refined pose with radii from its (scaled) covariance and
    /// replaces the first.
    pub fn detect<D: AsRef<[u8]>>(
        &mut self,
        map: &Map<D>,
        camera: &Camera,
        reported: &CamFromWorld,
        uncertainty: &PoseUncertainty,
        features: &FrameFeatures,
        cfg: &FrameConfig,
    ) -> Result<FrameDetection, DetectError> {
        let matcher = &mut self.matcher;
        if !(cfg.second_pass_covariance_scale.is_finite() && cfg.second_pass_covariance_scale > 0.0)
        {
            return Err(DetectError::InvalidConfig {
                field: "FrameConfig::second_pass_covariance_scale",
                value: cfg.second_pass_covariance_scale.to_string(),
                reason: "must be finite and > 0",
            });
        }
        let start = Instant::now();
        let mut timings = StageTimes::default();

        let plan = FirstPassPlan::for_frame(camera, features, cfg);

        let t = Instant::now();
        let cov = PoseCovariance::from_uncertainty(uncertainty, &reported.rotation_matrix())?;
        // With a plan, only the points near its windows get a radius (the costly part); the
        // first pass takes those, re-projection takes every point.
        let (mut projection, first_points): (Projection, Option<Vec<ProjectedPoint>>) = match &plan
        {
            Some(plan) => {
                let p = project_map_in_windows(
                    map,
                    camera,
                    reported,
                    &cov,
                    &cfg.projection,
                    &plan.searched_px,
                )?;
                let searched = p.with_radius();
                (p, Some(searched))
            }
            None => (
                project_map_with_covariance(map, camera, reported, &cov, &cfg.projection)?,
                None,
            ),
        };
        timings.add(Stage::Project, micros(t.elapsed()));

        // First pass: all features, or the plan's.
        let t = Instant::now();
        let (first_features, first_index): (std::borrow::Cow<'_, FrameFeatures>, Option<&[u32]>) =
            if let Some(plan) = &plan {
                (
                    std::borrow::Cow::Owned(plan.select(features)),
                    Some(plan.features.as_slice()),
                )
            } else {
                (std::borrow::Cow::Borrowed(features), None)
            };
        let mut matches = matcher.run(
            first_points.as_deref().unwrap_or(&projection.points),
            map.descriptors(),
            &first_features,
            &cfg.matching,
        )?;
        // Back to the frame's feature indices (the projected indices of a planned pass index its
        // searched points; only the map and feature indices are used below).
        if let Some(idx) = first_index {
            for m in &mut matches.matches {
                m.feature_index = idx
                    .get(m.feature_index as usize)
                    .copied()
                    .unwrap_or(u32::MAX);
            }
        }
        timings.add(Stage::Match, micros(t.elapsed()));
        let first_pass_matches = matches.matches.len();

        let mut pose = *reported;
        let mut refinement = None;
        let mut second_pass = false;
        if cfg.refine_enabled {
            let t = Instant::now();
            let corr = correspondences_of(map, features, &matches)?;
            let r = refine_pose(camera, reported, &corr, &cfg.refine)?;
            timings.add(Stage::Refine, micros(t.elapsed()));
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
                timings.add(Stage::SecondPass, micros(t.elapsed()));
                pose = r.pose;
                second_pass = true;
            }
            refinement = Some(r);
        }
        if plan.is_some() && !second_pass {
            // Refinement failed: the final result must cover every feature and every point.
            // The windowed projection already holds every point that passed the frustum,
            // visibility and image tests; re-projecting it from the same pose gives each its
            // radius (the same points, pixels and radii as a full projection), and the
            // counters stay those of the frustum walk.
            let t = Instant::now();
            let stats = ProjectionStats {
                without_radius: 0,
                ..projection.stats
            };
            projection = reproject(&projection, map, camera, reported, &cov, &cfg.projection)?;
            projection.stats = stats;
            timings.add(Stage::Project, micros(t.elapsed()));
            let t = Instant::now();
            matches = matcher.run(
                &projection.points,
                map.descriptors(),
                features,
                &cfg.matching,
            )?;
            timings.add(Stage::Match, micros(t.elapsed()));
        }

        let total_us = micros(start.elapsed());
        Ok(FrameDetection {
            pose,
            projection,
            matches,
            first_pass_matches,
            refinement,
            second_pass,
            timings,
            total_us,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::kp;

    fn inside(ws: &[[f64; 4]], k: &Keypoint) -> bool {
        let (x, y) = (f64::from(k.x_px), f64::from(k.y_px));
        ws.iter()
            .any(|b| x >= b[0] && y >= b[1] && x <= b[2] && y <= b[3])
    }

    #[test]
    fn plan_takes_an_even_spread_inside_windows_on_quadrant_centres() {
        // A uniform 100 x 50 lattice over 1000 x 500 px.
        let kps: Vec<Keypoint> = (0..50)
            .flat_map(|r| (0..100).map(move |c| kp(c as f32 * 10.0 + 5.0, r as f32 * 10.0 + 5.0)))
            .collect();
        let plan = FirstPassPlan::new(1000, 500, &kps, 200, 30.0);
        assert_eq!(plan.features.len(), 200);
        assert!(plan.features.windows(2).all(|w| w[0] < w[1]));
        for &f in &plan.features {
            assert!(inside(&plan.windows_px, &kps[f as usize]));
        }
        // Every window holds a share of them, and the windows cover much less than the image.
        for w in &plan.windows_px {
            let n = plan
                .features
                .iter()
                .filter(|&&f| inside(std::slice::from_ref(w), &kps[f as usize]))
                .count();
            assert!((40..=60).contains(&n), "{n}");
            assert!((w[2] - w[0]) * (w[3] - w[1]) < 0.05 * 1000.0 * 500.0);
        }
        // Centred on the quadrant centres, and widened by reach + 1 px.
        let w = plan.windows_px[3];
        assert!(((w[0] + w[2]) / 2.0 - 750.0).abs() < 1e-9);
        assert!(((w[1] + w[3]) / 2.0 - 375.0).abs() < 1e-9);
        for (w, s) in plan.windows_px.iter().zip(&plan.searched_px) {
            assert_eq!(*s, [w[0] - 31.0, w[1] - 31.0, w[2] + 31.0, w[3] + 31.0]);
        }
    }

    #[test]
    fn plan_windows_grow_until_they_hold_enough_features() {
        // Features only around the image centre, which small quadrant windows miss; and some
        // that are not finite.
        let mut kps: Vec<Keypoint> = (0..400)
            .map(|i| kp(480.0 + (i % 20) as f32 * 2.0, 230.0 + (i / 20) as f32 * 2.0))
            .collect();
        kps.push(kp(f32::NAN, 100.0));
        kps.push(kp(250.0, f32::INFINITY));
        let plan = FirstPassPlan::new(1000, 500, &kps, 100, 10.0);
        assert_eq!(plan.features.len(), 100);
        for &f in &plan.features {
            assert!(kps[f as usize].x_px.is_finite() && kps[f as usize].y_px.is_finite());
            assert!(inside(&plan.windows_px, &kps[f as usize]));
        }
        // Too few anywhere: the windows end as the four quadrants, with every finite feature.
        let plan = FirstPassPlan::new(1000, 500, &kps, 1000, 10.0);
        assert_eq!(plan.features.len(), 400);
        assert_eq!(plan.windows_px[0], [0.0, 0.0, 500.0, 250.0]);
        assert_eq!(plan.windows_px[3], [500.0, 250.0, 1000.0, 500.0]);
    }

    #[test]
    fn reach_is_the_widest_circle_matching_can_see() {
        let mut cfg = FrameConfig::default();
        // Covariance rule clamped at 48 px, matcher at 64, ratio radius 8.
        assert_eq!(reach_px(&cfg.projection, &cfg.matching), 48.0);
        cfg.matching.max_radius_px = 20.0;
        assert_eq!(reach_px(&cfg.projection, &cfg.matching), 20.0);
        cfg.projection.radius = RadiusMode::Fixed { radius_px: 5.0 };
        assert_eq!(reach_px(&cfg.projection, &cfg.matching), 8.0);
    }
}
