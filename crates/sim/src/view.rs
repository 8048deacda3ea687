//! Simulated views, the detection chain over them, and the scores.

use mapdelta_change::regions::{candidate_regions, change_regions, ChangeRegion};
use mapdelta_detect::features::{FrameFeatures, Keypoint};
use mapdelta_detect::frame::detect_frame;
use mapdelta_detect::matching::MatchResult;
use mapdelta_detect::projection::{project_map, ProjectedPoint, ProjectionConfig, RadiusMode};
use mapdelta_detect::refine::CamFromWorld;
use mapdelta_detect::PoseUncertainty;
use mapdelta_geom::camera::Camera;
use mapdelta_types::PixelBox;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::rng::SimRng;
use crate::{Scene, SimConfig, SimError};

/// Where a simulated feature came from (for annotation and diagnostics; the detector never
/// sees it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeatureOrigin {
    /// A map point seen again (position and descriptor with trial noise).
    Map {
        /// Index of the map point.
        map_index: u32,
    },
    /// Random clutter.
    Clutter,
    /// A point of the new object.
    Object,
}

/// One simulated frame and what the detector made of it.
#[derive(Debug, Clone)]
pub struct SimFrame {
    /// Sequence number.
    pub seq: u32,
    /// Exposure time, UNIX-epoch microseconds.
    pub time_usec: u64,
    /// Whether the frame was simulated without the new object.
    pub clean: bool,
    /// The pose the view was taken from.
    pub pose_true: CamFromWorld,
    /// The pose the detector was given.
    pub pose_reported: CamFromWorld,
    /// The object's box (tight box of its projected silhouette, clipped to the image) when the
    /// object is in the frame.
    pub gt_bbox_px: Option<[f64; 4]>,
    /// Whether the box is too cut off by the image border to be required (less than half of
    /// it inside the image); such a box is neither required nor penalised.
    pub gt_ignore: bool,
    /// The frame's features.
    pub features: FrameFeatures,
    /// Origin of each feature (index-aligned).
    pub origins: Vec<FeatureOrigin>,
    /// Map points in view before deletion (the share base of the trial).
    pub map_points_in_view: usize,
    /// The map projected with the pose of the detector's final pass (refined when refinement
    /// was accepted, else the reported one).
    pub projected: Vec<ProjectedPoint>,
    /// Whether the detector's pose refinement was accepted.
    pub pose_refined: bool,
    /// Matching result.
    pub matches: MatchResult,
    /// Every cluster with its score (accepted ones are the detections).
    pub candidates: Vec<ChangeRegion>,
    /// IoU of each candidate with the object's box (0 without one).
    pub candidate_iou: Vec<f64>,
    /// The detections: accepted candidates, merged where they touch
    /// ([`mapdelta_change::regions::change_regions`]).
    pub detections: Vec<ChangeRegion>,
    /// IoU of each detection with the object's box (0 without one).
    pub detection_iou: Vec<f64>,
}

impl SimFrame {
    /// The detections with their IoU, in cluster order.
    pub fn detections(&self) -> impl Iterator<Item = (&ChangeRegion, f64)> {
        self.detections
            .iter()
            .zip(self.detection_iou.iter().copied())
    }

    /// Whether the frame counts as change-free for the false-positive rate: no required box.
    pub fn is_change_free(&self) -> bool {
        self.gt_bbox_px.is_none() || self.gt_ignore
    }
}

/// Detection scores over a run.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Metrics {
    /// Required object boxes.
    pub ground_truth_objects: usize,
    /// Detections matched to a required box at IoU >= threshold (one per box).
    pub true_positives: usize,
    /// Detections matched to nothing (detections on ignored boxes are not counted).
    pub false_positives: usize,
    /// TP / (TP + FP); 1 when there is no detection.
    pub precision: f64,
    /// TP / required boxes; 1 when there is none.
    pub recall: f64,
    /// Mean over required boxes of the IoU of their match (0 when missed).
    pub mean_iou: f64,
    /// Frames without a required box.
    pub clean_frames: usize,
    /// Detections in those frames.
    pub clean_false_regions: usize,
    /// clean_false_regions / clean_frames (0 without clean frames).
    pub fp_per_clean_frame: f64,
}

impl Metrics {
    /// The summary line `precision=P recall=R mean_iou=I fp_per_clean_frame=F`.
    pub fn summary_line(&self) -> String {
        format!(
            "precision={:.4} recall={:.4} mean_iou={:.4} fp_per_clean_frame={:.4}",
            self.precision, self.recall, self.mean_iou, self.fp_per_clean_frame
        )
    }
}

/// A whole run.
#[derive(Debug, Clone)]
pub struct SimRun {
    /// The frames.
    pub frames: Vec<SimFrame>,
    /// The scores.
    pub metrics: Metrics,
    /// The object's points (ENU metres), for the ground truth and annotation.
    pub object_points_enu_m: Vec<Vector3<f64>>,
}

/// First frame's exposure time (the fixture flights' epoch), microseconds.
const TIME_START_USEC: u64 = 1_717_254_600_000_000;
/// Frame period, microseconds.
const FRAME_PERIOD_USEC: u64 = 500_000;
/// Keypoint scale given to simulated features, pixels.
const SIM_KEYPOINT_SCALE_PX: f32 = 2.0;
/// Silhouette samples for the object's box.
const SILHOUETTE_SAMPLES: usize = 720;

/// Runs the simulation and the detector over `cfg.frames` frames.
pub fn run_simulation(scene: &Scene, cfg: &SimConfig) -> Result<SimRun, SimError> {
    cfg.validate()?;
    let camera = &scene.camera;
    let (width, height) = (camera.width_px(), camera.height_px());
    let sc = &cfg.scene;
    let sphere_center = Vector3::from(sc.sphere_center_enu_m);
    let radius = sc.sphere_radius_m;

    // The object: points uniform on the sphere, each with its own descriptor.
    let mut obj_rng = SimRng::substream(cfg.seed, 1);
    let object: Vec<(Vector3<f64>, [u8; 128])> = (0..sc.sphere_points)
        .map(|_| {
            let n = loop {
                let v = Vector3::new(obj_rng.normal(), obj_rng.normal(), obj_rng.normal());
                let norm = v.norm();
                if norm > 1e-9 {
                    break v / norm;
                }
            };
            (sphere_center + n * radius, obj_rng.sift_like_descriptor())
        })
        .collect();

    let true_view_cfg = ProjectionConfig {
        radius: RadiusMode::Fixed { radius_px: 1.0 },
        ..cfg.detector.projection.clone()
    };
    let no_uncertainty = PoseUncertainty {
        sigma_position_enu_m: [0.0; 3],
        sigma_attitude_rad: 0.0,
    };
    let positions = scene.map.positions_enu_m();
    let descriptors = scene.map.descriptors();
    let trial = &cfg.trial;

    let mut frames = Vec::with_capacity(cfg.frames);
    for i in 0..cfg.frames {
        let seq = i as u32;
        let mut rng = SimRng::substream(cfg.seed, 1000 + i as u64);
        let clean = sc.clean_every > 0 && i % sc.clean_every == sc.clean_every - 1;

        // Poses.
        let frac = if cfg.frames > 1 {
            i as f64 / (cfg.frames - 1) as f64
        } else {
            0.5
        };
        let step = sc.orbit_span_deg / cfg.frames.max(1) as f64;
        let az = (sc.orbit_center_azimuth_deg
            + sc.orbit_span_deg * (frac - 0.5)
            + rng.uniform(-0.5, 0.5) * step)
            .to_radians();
        let r = rng.uniform(sc.orbit_radius_m[0], sc.orbit_radius_m[1]);
        let h = rng.uniform(sc.orbit_height_m[0], sc.orbit_height_m[1]);
        let center = Vector3::new(r * az.cos(), r * az.sin(), h);
        let target = Vector3::from(sc.look_at_enu_m)
            + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sc.look_at_jitter_m;
        let pose_true = look_at(&center, &target);
        let pose_reported = perturb(
            &pose_true,
            &mut rng,
            cfg.pose_sigma_position_m,
            cfg.pose_sigma_attitude_rad,
        );

        // The map as the true camera sees it.
        let visible = project_map(
            &scene.map,
            camera,
            &pose_true,
            &no_uncertainty,
            &true_view_cfg,
        )
        .map_err(|source| SimError::Detect { seq, source })?;
        let map_points_in_view = visible.len();
        let mut kept: Vec<u32> = visible
            .iter()
            .map(|p| p.map_index)
            .filter(|&m| {
                clean
                    || positions.get(m as usize).is_some_and(|p| {
                        !ray_hits_sphere(&center, &to_v(p), &sphere_center, radius)
                    })
            })
            .collect();
        rng.shuffle(&mut kept);
        let n_delete = (trial.delete_share * map_points_in_view as f64).round() as usize;
        let kept = kept.get(n_delete.min(kept.len())..).unwrap_or(&[]);

        let mut feats: Vec<(Keypoint, [u8; 128], FeatureOrigin)> = Vec::new();
        let in_image = |px: &nalgebra::Vector2<f64>| {
            px.x >= 0.0 && px.y >= 0.0 && px.x < f64::from(width) && px.y < f64::from(height)
        };
        for &m in kept {
            let (Some(p), Some(d)) = (positions.get(m as usize), descriptors.get(m as usize))
            else {
                continue;
            };
            let p = to_v(p) + noise3(&mut rng, trial.position_sigma_m);
            let Some(px) = camera.project(&pose_true.transform_point(&p)) else {
                continue;
            };
            if !in_image(&px) {
                continue;
            }
            let mut desc = *d;
            for v in desc.iter_mut() {
                *v =
                    (i32::from(*v) + rng.symmetric_int(trial.descriptor_noise)).clamp(0, 255) as u8;
            }
            feats.push((keypoint(&px), desc, FeatureOrigin::Map { map_index: m }));
        }
        let n_add = (trial.add_share * map_points_in_view as f64).round() as usize;
        for _ in 0..n_add {
            let px = nalgebra::Vector2::new(
                rng.uniform(0.0, f64::from(width)),
                rng.uniform(0.0, f64::from(height)),
            );
            feats.push((
                keypoint(&px),
                rng.sift_like_descriptor(),
                FeatureOrigin::Clutter,
            ));
        }
        let mut gt_bbox_px = None;
        let mut gt_ignore = false;
        if !clean {
            for (q, d) in &object {
                // Front-facing points only (the sphere hides its own back).
                if (q - sphere_center).dot(&(center - q)) <= 0.0 {
                    continue;
                }
                let q = q + noise3(&mut rng, trial.position_sigma_m);
                let Some(px) = camera.project(&pose_true.transform_point(&q)) else {
                    continue;
                };
                if in_image(&px) {
                    feats.push((keypoint(&px), *d, FeatureOrigin::Object));
                }
            }
            if let Some((full, clipped)) =
                sphere_bbox(camera, &pose_true, &center, &sphere_center, radius)
            {
                let area = |b: &[f64; 4]| (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0);
                if area(&clipped) > 0.0 {
                    gt_ignore = area(&clipped) < 0.5 * area(&full);
                    gt_bbox_px = Some(clipped);
                }
            }
        }
        rng.shuffle(&mut feats);
        let mut features = FrameFeatures::default();
        let mut origins = Vec::with_capacity(feats.len());
        for (k, d, o) in feats {
            features.keypoints.push(k);
            features.descriptors.push(d);
            origins.push(o);
        }

        // The detector: the whole per-frame chain (projection, matching, pose refinement,
        // second pass), then the change regions over what it left unmatched.
        let det = detect_frame(
            &scene.map,
            camera,
            &pose_reported,
            &cfg.uncertainty,
            &features,
            &cfg.detector,
        )
        .map_err(|source| SimError::Detect { seq, source })?;
        let projected = det.projection.points;
        let matches = det.matches;
        let candidates = candidate_regions(
            &features,
            &projected,
            &matches,
            (width, height),
            &cfg.regions,
        )
        .map_err(|source| SimError::Change { seq, source })?;
        let box_iou = |c: &ChangeRegion| gt_bbox_px.map_or(0.0, |g| iou(&c.bbox_px, &g));
        let candidate_iou = candidates.iter().map(box_iou).collect();
        let detections = change_regions(
            &features,
            &projected,
            &matches,
            (width, height),
            &cfg.regions,
        )
        .map_err(|source| SimError::Change { seq, source })?;
        let detection_iou = detections.iter().map(box_iou).collect();
        let pose_refined = det.refinement.as_ref().is_some_and(|r| r.accepted);
        frames.push(SimFrame {
            seq,
            time_usec: TIME_START_USEC + i as u64 * FRAME_PERIOD_USEC,
            clean,
            pose_true,
            pose_reported,
            gt_bbox_px,
            gt_ignore,
            features,
            origins,
            map_points_in_view,
            projected,
            pose_refined,
            matches,
            candidates,
            candidate_iou,
            detections,
            detection_iou,
        });
    }
    let metrics = score(&frames, cfg.iou_threshold);
    Ok(SimRun {
        frames,
        metrics,
        object_points_enu_m: object.into_iter().map(|(p, _)| p).collect(),
    })
}

/// Scores the detections of `frames`: per frame, detections in decreasing score order are
/// matched greedily to the required box at IoU >= `iou_threshold`.
pub fn score(frames: &[SimFrame], iou_threshold: f64) -> Metrics {
    let mut m = Metrics::default();
    let mut iou_sum = 0.0;
    for f in frames {
        let mut dets: Vec<(f32, f64)> = f.detections().map(|(r, iou)| (r.score, iou)).collect();
        dets.sort_by(|a, b| b.0.total_cmp(&a.0));
        if f.is_change_free() {
            m.clean_frames += 1;
            for &(_, iou) in &dets {
                // A detection on an ignored (cut-off) box is neither required nor penalised.
                if !(f.gt_ignore && iou >= iou_threshold) {
                    m.clean_false_regions += 1;
                    m.false_positives += 1;
                }
            }
            continue;
        }
        m.ground_truth_objects += 1;
        let mut matched = false;
        for &(_, iou) in &dets {
            if !matched && iou >= iou_threshold {
                matched = true;
                m.true_positives += 1;
                iou_sum += iou;
            } else {
                m.false_positives += 1;
            }
        }
    }
    let detections = m.true_positives + m.false_positives;
    m.precision = if detections == 0 {
        1.0
    } else {
        m.true_positives as f64 / detections as f64
    };
    m.recall = if m.ground_truth_objects == 0 {
        1.0
    } else {
        m.true_positives as f64 / m.ground_truth_objects as f64
    };
    m.mean_iou = if m.ground_truth_objects == 0 {
        1.0
    } else {
        iou_sum / m.ground_truth_objects as f64
    };
    m.fp_per_clean_frame = if m.clean_frames == 0 {
        0.0
    } else {
        m.clean_false_regions as f64 / m.clean_frames as f64
    };
    m
}

/// Intersection over union of `[x_min, y_min, x_max, y_max]` boxes ([`PixelBox::iou`]; 0 when
/// either is not finite or inverted).
pub fn iou(a: &[f32; 4], b: &[f64; 4]) -> f64 {
    match (PixelBox::from_f32(*a), PixelBox::from_array(*b)) {
        (Ok(a), Ok(b)) => a.iou(&b),
        _ => 0.0,
    }
}

fn to_v(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

fn noise3(rng: &mut SimRng, sigma: f64) -> Vector3<f64> {
    Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sigma
}

fn keypoint(px: &nalgebra::Vector2<f64>) -> Keypoint {
    Keypoint {
        x_px: px.x as f32,
        y_px: px.y as f32,
        scale_px: SIM_KEYPOINT_SCALE_PX,
        orientation_rad: 0.0,
    }
}

/// Camera at `center` looking at `target`, image x to the right and y down, horizon level.
pub fn look_at(center: &Vector3<f64>, target: &Vector3<f64>) -> CamFromWorld {
    let z = (target - center).normalize();
    let up = Vector3::z();
    let x = {
        let x = z.cross(&up);
        if x.norm() < 1e-9 {
            Vector3::x()
        } else {
            x.normalize()
        }
    };
    let y = z.cross(&x);
    let world_from_cam = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    let rot_cam_from_world = UnitQuaternion::from_rotation_matrix(&world_from_cam.inverse());
    CamFromWorld::new(rot_cam_from_world, -(rot_cam_from_world * center))
}

/// The reported pose: camera centre + N(0, σ_p) per ENU axis, `R_world_from_cam' =
/// R_world_from_cam Exp(e)`, e ~ N(0, σ_a) per camera axis.
fn perturb(pose: &CamFromWorld, rng: &mut SimRng, sigma_p: f64, sigma_a: f64) -> CamFromWorld {
    let center = pose.center_in_a() + noise3(rng, sigma_p);
    let e = noise3(rng, sigma_a);
    let world_from_cam = pose.rotation.inverse() * UnitQuaternion::from_scaled_axis(e);
    let rot = world_from_cam.inverse();
    CamFromWorld::new(rot, -(rot * center))
}

/// Whether the segment from `eye` to `point` passes through the sphere before reaching the
/// point (the point is hidden by the object).
fn ray_hits_sphere(eye: &Vector3<f64>, point: &Vector3<f64>, c: &Vector3<f64>, r: f64) -> bool {
    let d = point - eye;
    let len = d.norm();
    if len <= 0.0 {
        return false;
    }
    let d = d / len;
    let oc = eye - c;
    let b = oc.dot(&d);
    let disc = b * b - (oc.norm_squared() - r * r);
    if disc < 0.0 {
        return false;
    }
    let t = -b - disc.sqrt();
    t > 0.0 && t < len
}

/// Box of the sphere's silhouette (the circle where view rays graze it) in the image: the full
/// box and the box clipped to the image. None when the camera is inside the sphere or the
/// silhouette is not entirely in front of the camera.
fn sphere_bbox(
    camera: &Camera,
    pose: &CamFromWorld,
    eye: &Vector3<f64>,
    c: &Vector3<f64>,
    r: f64,
) -> Option<([f64; 4], [f64; 4])> {
    let to_eye = eye - c;
    let dist = to_eye.norm();
    if dist <= r {
        return None;
    }
    let axis = to_eye / dist;
    // Tangent points lie on a circle of radius r sqrt(1 - r²/d²) centred at c + (r²/d) axis.
    let circle_center = c + axis * (r * r / dist);
    let rho = r * (1.0 - (r / dist).powi(2)).sqrt();
    let u = axis.cross(&Vector3::z());
    let u = if u.norm() < 1e-9 {
        Vector3::x()
    } else {
        u.normalize()
    };
    let v = axis.cross(&u);
    let mut b = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for k in 0..SILHOUETTE_SAMPLES {
        let a = k as f64 / SILHOUETTE_SAMPLES as f64 * std::f64::consts::TAU;
        let p = circle_center + (u * a.cos() + v * a.sin()) * rho;
        let px = camera.project(&pose.transform_point(&p))?;
        b[0] = b[0].min(px.x);
        b[1] = b[1].min(px.y);
        b[2] = b[2].max(px.x);
        b[3] = b[3].max(px.y);
    }
    let (w, h) = (f64::from(camera.width_px()), f64::from(camera.height_px()));
    let clipped = [
        b[0].clamp(0.0, w),
        b[1].clamp(0.0, h),
        b[2].clamp(0.0, w),
        b[3].clamp(0.0, h),
    ];
    Some((b, clipped))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_centres_the_target() {
        let eye = Vector3::new(3.0, -1.0, 2.0);
        let target = Vector3::new(0.2, 0.1, 0.4);
        let pose = look_at(&eye, &target);
        let t = pose.transform_point(&target);
        assert!(t.x.abs() < 1e-9 && t.y.abs() < 1e-9 && t.z > 0.0);
        // A point above the target appears above it in the image (y down).
        let above = pose.transform_point(&(target + Vector3::z()));
        assert!(above.y < 0.0);
        assert!((pose.center_in_a() - eye).norm() < 1e-9);
    }

    #[test]
    fn sphere_occlusion_and_iou() {
        let eye = Vector3::new(0.0, 0.0, 0.0);
        let c = Vector3::new(0.0, 0.0, 5.0);
        assert!(ray_hits_sphere(
            &eye,
            &Vector3::new(0.0, 0.0, 10.0),
            &c,
            1.0
        ));
        assert!(!ray_hits_sphere(
            &eye,
            &Vector3::new(0.0, 0.0, 3.0),
            &c,
            1.0
        ));
        assert!(!ray_hits_sphere(
            &eye,
            &Vector3::new(5.0, 0.0, 10.0),
            &c,
            1.0
        ));
        assert!((iou(&[0.0, 0.0, 10.0, 10.0], &[5.0, 0.0, 15.0, 10.0]) - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(iou(&[0.0, 0.0, 1.0, 1.0], &[2.0, 2.0, 3.0, 3.0]), 0.0);
    }
}
