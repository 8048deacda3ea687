//! Real-data tests on the shared chimney fixture: COLMAP database features of the mapping
//! images against a map compiled from the fixture's sparse model.
//!
//! To keep the test honest the map is rebuilt *without* the image under test (leave-one-out):
//! the image is dropped from every track (points left with fewer than two observations are
//! dropped) and from the model, so neither the map descriptors nor the visibility cones have
//! seen it. Ground truth is the image's original track assignment (`points2d[i].point3d_id`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use mapdelta_colmap::{read_model, Database, Reconstruction};
use mapdelta_detect::matching::{directed_match, MatchConfig};
use mapdelta_detect::projection::{
    project_map, project_map_in_windows, project_map_with_covariance, PoseCovariance,
    PoseUncertainty, ProjectionConfig,
};
use mapdelta_detect::refine::{
    perturb_left, refine_pose, CamFromWorld, Correspondence, RefineConfig,
};
use mapdelta_detect::{FrameFeatures, Keypoint, MatchResult, ProjectedPoint, Stage};
use mapdelta_geom::camera::{Camera, CameraModel};
use mapdelta_geom::geodesy::Geodetic;
use mapdelta_map::{encode_map_to_bytes, AlignedBytes, Map, WriteOptions};
use nalgebra::{Vector2, Vector3, Vector6};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/chimney")
}

struct Fixture {
    recon: Reconstruction,
    db: Database,
    camera: Camera,
    origin: Geodetic,
}

fn load() -> Fixture {
    let dir = fixture();
    let recon = read_model(&dir.join("map/sparse")).expect("sparse model");
    let db = Database::open(&dir.join("map/database.db")).expect("database");
    let cam = recon.cameras.values().next().expect("a camera");
    let camera = Camera::new(
        CameraModel::from_colmap_id(cam.model_id).expect("model"),
        cam.width_px as u32,
        cam.height_px as u32,
        cam.params.clone(),
    )
    .expect("camera");
    let origin_json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("geo_origin.json")).expect("geo_origin.json"),
    )
    .expect("json");
    let origin = Geodetic {
        lat_deg: origin_json["lat_deg"].as_f64().expect("lat"),
        lon_deg: origin_json["lon_deg"].as_f64().expect("lon"),
        h_ellipsoid_m: origin_json["h_ellipsoid_m"].as_f64().expect("h"),
    };
    Fixture {
        recon,
        db,
        camera,
        origin,
    }
}

/// The model without `image_id` (see the module docs).
fn leave_one_out(recon: &Reconstruction, image_id: u32) -> Reconstruction {
    let mut r = recon.clone();
    r.images.remove(&image_id);
    let mut dropped = Vec::new();
    for (id, p) in r.points3d.iter_mut() {
        p.track.retain(|t| t.image_id != image_id);
        if p.track.len() < 2 {
            dropped.push(*id);
        }
    }
    for id in &dropped {
        r.points3d.remove(id);
    }
    for img in r.images.values_mut() {
        for p2 in img.points2d.iter_mut() {
            if p2
                .point3d_id
                .is_some_and(|id| !r.points3d.contains_key(&id))
            {
                p2.point3d_id = None;
            }
        }
    }
    r
}

fn build_map(fx: &Fixture, recon: &Reconstruction) -> Map<AlignedBytes> {
    let input = mapdelta_map::build::build_map_input(
        recon,
        fx.origin,
        |id| fx.db.descriptors(id).map(|d| d.data),
        &mut |_, _, _| {},
    )
    .expect("map input");
    let (bytes, _) = encode_map_to_bytes(&input, &WriteOptions::default()).expect("encode");
    Map::from_bytes(bytes).expect("map")
}

fn features_of(fx: &Fixture, image_id: u32) -> FrameFeatures {
    let kps = fx.db.keypoints(image_id).expect("keypoints");
    let descs = fx.db.descriptors(image_id).expect("descriptors");
    let keypoints = (0..kps.len())
        .map(|i| {
            let xy = kps.xy(i).expect("xy");
            Keypoint {
                x_px: xy[0],
                y_px: xy[1],
                scale_px: kps.scale(i).unwrap_or(1.0),
                orientation_rad: kps.orientation_rad(i).unwrap_or(0.0),
            }
        })
        .collect();
    FrameFeatures {
        keypoints,
        descriptors: descs.data,
    }
}

fn true_pose(recon: &Reconstruction, image_id: u32) -> CamFromWorld {
    let img = &recon.images[&image_id];
    CamFromWorld::from_wxyz_translation(img.q_cam_from_world_wxyz, img.t_cam_from_world_m)
        .expect("pose")
}

/// Scores a match result against the image's track assignment.
struct Score {
    /// Features with a track whose point is in the map and projected.
    expected: usize,
    /// Of those, matched to the right map point.
    correct: usize,
    /// Matches of features with a track, to the wrong point.
    wrong: usize,
    /// All matches.
    matches: usize,
}

fn score(
    recon: &Reconstruction,
    image_id: u32,
    map: &Map<AlignedBytes>,
    projected: &[ProjectedPoint],
    result: &MatchResult,
) -> Score {
    let index_of: HashMap<u64, u32> = map
        .point_ids()
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i as u32))
        .collect();
    let projected_set: std::collections::HashSet<u32> =
        projected.iter().map(|p| p.map_index).collect();
    let img = &recon.images[&image_id];
    let truth: Vec<Option<u32>> = img
        .points2d
        .iter()
        .map(|p| p.point3d_id.and_then(|id| index_of.get(&id).copied()))
        .collect();
    let expected = truth
        .iter()
        .filter(|t| t.is_some_and(|m| projected_set.contains(&m)))
        .count();
    let mut correct = 0;
    let mut wrong = 0;
    for m in &result.matches {
        match truth.get(m.feature_index as usize).copied().flatten() {
            Some(t) if t == m.map_index => correct += 1,
            Some(_) => wrong += 1,
            None => {}
        }
    }
    Score {
        expected,
        correct,
        wrong,
        matches: result.matches.len(),
    }
}

/// A deterministic CDGNSS-like error: 2 cm per axis of the centre, 0.2 deg per rotation axis
/// (fixed signs, so the error is exactly 1 sigma per axis: |δC| = 3.5 cm, |ω| = 0.35 deg).
fn cdgnss_error(pose: &CamFromWorld, k: usize) -> CamFromWorld {
    let s = |i: usize| if (k >> i) & 1 == 0 { 1.0 } else { -1.0 };
    let d_center = Vector3::new(0.02 * s(0), 0.02 * s(1), 0.02 * s(2));
    let a = 0.2f64.to_radians();
    // δt = -R δC for a centre shift; ω applied in the camera frame.
    let dt = -(pose.rotation * d_center);
    let xi = Vector6::new(dt.x, dt.y, dt.z, a * s(3), a * s(4), a * s(5));
    perturb_left(pose, &xi)
}

fn correspondences(
    map: &Map<AlignedBytes>,
    features: &FrameFeatures,
    result: &MatchResult,
) -> Vec<Correspondence> {
    result
        .matches
        .iter()
        .map(|m| {
            let p = map.positions_enu_m()[m.map_index as usize];
            let k = features.keypoints[m.feature_index as usize];
            Correspondence {
                point_in_world: Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])),
                pixel_px: Vector2::new(f64::from(k.x_px), f64::from(k.y_px)),
            }
        })
        .collect()
}

const TEST_IMAGES: [u32; 3] = [5, 22, 41];

#[test]
fn true_pose_matches_most_track_observations_leave_one_out() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let fx = load();
    for image_id in TEST_IMAGES {
        let recon = leave_one_out(&fx.recon, image_id);
        let map = build_map(&fx, &recon);
        let features = features_of(&fx, image_id);
        let pose = true_pose(&fx.recon, image_id);
        // True pose: no pose error, 1 px keypoint noise -> the 4 px floor.
        let unc = PoseUncertainty {
            sigma_position_enu_m: [0.0; 3],
            sigma_attitude_rad: 0.0,
        };
        let projected =
            project_map(&map, &fx.camera, &pose, &unc, &ProjectionConfig::default()).expect("p");
        let result = directed_match(
            &projected,
            map.descriptors(),
            &features,
            &MatchConfig::default(),
        )
        .expect("match");
        let s = score(&fx.recon, image_id, &map, &projected, &result);
        let recall = s.correct as f64 / s.expected as f64;
        let precision = s.correct as f64 / (s.correct + s.wrong) as f64;
        eprintln!(
            "image {image_id}: {} features, {} projected, expected {}, matches {}, correct {}, wrong {}, recall {recall:.3}, precision {precision:.3}",
            features.len(), projected.len(), s.expected, s.matches, s.correct, s.wrong
        );
        assert!(s.expected > 300, "the image must see many map points");
        assert!(recall > 0.8, "image {image_id}: recall {recall}");
        assert!(precision > 0.98, "image {image_id}: precision {precision}");
    }
}

#[test]
fn perturbed_pose_radius_still_finds_them_and_refinement_recovers_the_pose() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let fx = load();
    for (k, image_id) in TEST_IMAGES.into_iter().enumerate() {
        let recon = leave_one_out(&fx.recon, image_id);
        let map = build_map(&fx, &recon);
        let features = features_of(&fx, image_id);
        let truth = true_pose(&fx.recon, image_id);
        let reported = cdgnss_error(&truth, 5 + 17 * k);
        let cfg = ProjectionConfig::default();
        let unc = PoseUncertainty::CDGNSS;
        let projected = project_map(&map, &fx.camera, &reported, &unc, &cfg).expect("p");
        let mc = MatchConfig::default();
        let first = directed_match(&projected, map.descriptors(), &features, &mc).expect("m");
        let s1 = score(&fx.recon, image_id, &map, &projected, &first);
        let recall1 = s1.correct as f64 / s1.expected as f64;

        // The same pose with a fixed 4 px circle (the generator's true-pose radius) finds
        // far fewer: the covariance radius is what makes the first pass work.
        let fixed_cfg = ProjectionConfig {
            radius: mapdelta_detect::projection::RadiusMode::Fixed { radius_px: 4.0 },
            ..cfg.clone()
        };
        let fixed = project_map(&map, &fx.camera, &reported, &unc, &fixed_cfg).expect("p");
        let fixed_r = directed_match(&fixed, map.descriptors(), &features, &mc).expect("m");
        let sf = score(&fx.recon, image_id, &map, &fixed, &fixed_r);
        let recall_fixed = sf.correct as f64 / sf.expected as f64;

        let corr = correspondences(&map, &features, &first);
        let refinement =
            refine_pose(&fx.camera, &reported, &corr, &RefineConfig::default()).expect("refine");
        let dc0 = (reported.center_in_a() - truth.center_in_a()).norm();
        let da0 = reported.rotation.angle_to(&truth.rotation).to_degrees();
        let dc = (refinement.pose.center_in_a() - truth.center_in_a()).norm();
        let da = refinement
            .pose
            .rotation
            .angle_to(&truth.rotation)
            .to_degrees();

        // Second, tighter pass from the refined pose and its covariance.
        let cov = refinement.covariance.expect("covariance");
        let second = project_map_with_covariance(&map, &fx.camera, &refinement.pose, &cov, &cfg)
            .expect("p2");
        let mean_r2 = second
            .points
            .iter()
            .map(|p| f64::from(p.radius_px))
            .sum::<f64>()
            / second.points.len() as f64;
        let mean_r1 = projected
            .iter()
            .map(|p| f64::from(p.radius_px))
            .sum::<f64>()
            / projected.len() as f64;
        let res2 = directed_match(&second.points, map.descriptors(), &features, &mc).expect("m2");
        let s2 = score(&fx.recon, image_id, &map, &second.points, &res2);
        let recall2 = s2.correct as f64 / s2.expected as f64;
        eprintln!(
            "image {image_id}: pose error {dc0:.4} m / {da0:.3} deg -> {dc:.4} m / {da:.3} deg ({:?}, {} of {} inliers, rmse {:.2} px, prior {} inliers rmse {:.2}); recall fixed-4px {recall_fixed:.3}, first {recall1:.3} (mean r {mean_r1:.1} px), second {recall2:.3} (mean r {mean_r2:.1} px); wrong {} / {}",
            refinement.outcome, refinement.inliers.len(), corr.len(), refinement.reprojection_rmse_px,
            refinement.prior_inliers, refinement.prior_rmse_px, s1.wrong, s2.wrong
        );
        assert!(recall1 > 0.7, "first pass recall {recall1}");
        assert!(
            recall1 > recall_fixed + 0.2,
            "{recall1} vs fixed {recall_fixed}"
        );
        assert!(refinement.accepted, "{:?}", refinement.outcome);
        assert!(
            dc < 0.25 * dc0 && dc < 0.01,
            "centre error {dc} m (prior {dc0})"
        );
        assert!(
            da < 0.3 * da0 && da < 0.1,
            "rotation error {da} deg (prior {da0})"
        );
        assert!(
            recall2 >= recall1,
            "second pass {recall2} < first {recall1}"
        );
        assert!(
            mean_r2 < 0.6 * mean_r1,
            "second pass radius {mean_r2} vs {mean_r1}"
        );
        let precision2 = s2.correct as f64 / (s2.correct + s2.wrong) as f64;
        assert!(precision2 > 0.98, "{precision2}");
    }
}

#[test]
fn detect_frame_chain_on_an_unchanged_view() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let fx = load();
    let image_id = 30;
    let recon = leave_one_out(&fx.recon, image_id);
    let map = build_map(&fx, &recon);
    let features = features_of(&fx, image_id);
    let truth = true_pose(&fx.recon, image_id);
    let reported = cdgnss_error(&truth, 42);
    let det = mapdelta_detect::detect_frame(
        &map,
        &fx.camera,
        &reported,
        &PoseUncertainty::CDGNSS,
        &features,
        &mapdelta_detect::FrameConfig::default(),
    )
    .expect("detect");
    let r = det.refinement.as_ref().expect("refinement ran");
    let dc = (det.pose.center_in_a() - truth.center_in_a()).norm();
    let regions_of = |det: &mapdelta_detect::FrameDetection| {
        mapdelta_change::change_regions(
            &features,
            &det.projection.points,
            &det.matches,
            (fx.camera.width_px(), fx.camera.height_px()),
            &mapdelta_change::RegionConfig::default(),
        )
        .expect("regions")
    };
    eprintln!(
        "image {image_id}: first {} -> final {} matches, {:?}, centre error {dc:.4} m, {} regions, {:?}",
        det.first_pass_matches,
        det.matches.matches.len(),
        r.outcome,
        regions_of(&det).len(),
        det.timings
    );
    assert!(det.second_pass && r.accepted);
    assert!(dc < 0.01, "{dc}");
    assert!(det.matches.matches.len() >= det.first_pass_matches);
    let s = score(
        &fx.recon,
        image_id,
        &map,
        &det.projection.points,
        &det.matches,
    );
    assert!(
        s.correct as f64 > 0.9 * s.expected as f64,
        "{} of {}",
        s.correct,
        s.expected
    );
    let stage_us = |s: Stage| det.timings.get(s).expect("stage timed");
    assert!(det.total_us >= stage_us(Stage::Project) + stage_us(Stage::Match));
    // Fallback: a subsampled first pass whose refinement is rejected must still match every
    // feature (the first pass is repeated with all of them, from the reported pose).
    let strict = mapdelta_detect::FrameConfig {
        first_pass_max_features: 100,
        refine: RefineConfig {
            min_inliers: 1_000_000,
            ..RefineConfig::default()
        },
        ..mapdelta_detect::FrameConfig::default()
    };
    let fb = mapdelta_detect::detect_frame(
        &map,
        &fx.camera,
        &reported,
        &PoseUncertainty::CDGNSS,
        &features,
        &strict,
    )
    .expect("detect");
    let fr = fb.refinement.as_ref().expect("refinement ran");
    assert!(!fr.accepted && !fb.second_pass, "{:?}", fr.outcome);
    assert_eq!(fb.pose, reported, "the reported pose is kept");
    // The final projection is the full one from the reported pose, counters included.
    let cov =
        PoseCovariance::from_uncertainty(&PoseUncertainty::CDGNSS, &reported.rotation_matrix())
            .expect("cov");
    let full = project_map_with_covariance(&map, &fx.camera, &reported, &cov, &strict.projection)
        .expect("project");
    assert_eq!(
        fb.projection, full,
        "fallback projection = a full projection"
    );
    assert!(fb.first_pass_matches < 100, "{}", fb.first_pass_matches);
    let single = directed_match(
        &fb.projection.points,
        map.descriptors(),
        &features,
        &mapdelta_detect::FrameConfig::default().matching,
    )
    .expect("match");
    assert_eq!(fb.matches, single, "fallback = one full pass");
    assert!(fb.matches.matches.len() > 1000);
    assert_eq!(
        fb.matches.matches.len() + fb.matches.unmatched_features.len(),
        features.len()
    );
    // Leave-one-out removes the points only this image and one other saw, which leaves holes
    // in the map that the real map does not have, so regions are only printed above. With the
    // full map, whatever regions the clustering reports on this unchanged view must not come
    // from matching failures: features COLMAP triangulated (they have a track) are matched, so
    // region features are (almost all) ones COLMAP itself never triangulated.
    let full = build_map(&fx, &fx.recon);
    let det = mapdelta_detect::detect_frame(
        &full,
        &fx.camera,
        &reported,
        &PoseUncertainty::CDGNSS,
        &features,
        &mapdelta_detect::FrameConfig::default(),
    )
    .expect("detect");
    let img = &fx.recon.images[&image_id];
    let regions = regions_of(&det);
    let region_features: Vec<u32> = regions
        .iter()
        .flat_map(|r| r.feature_indices.iter().copied())
        .collect();
    let tracked = region_features
        .iter()
        .filter(|&&f| img.points2d[f as usize].point3d_id.is_some())
        .count();
    eprintln!(
        "full map: {} regions, {} features, {tracked} of them with a COLMAP track",
        regions.len(),
        region_features.len()
    );
    assert!(det.second_pass);
    assert!(
        tracked * 10 <= region_features.len(),
        "{tracked} of {} region features were triangulated by COLMAP",
        region_features.len()
    );
}

/// The first pass `detect_frame` plans on a real frame: a window projection equals the full one
/// except for the radii outside the windows, and matching the plan's features against the
/// points that got a radius pairs them exactly as matching them against every point.
#[test]
fn planned_first_pass_pairs_as_a_pass_over_every_point() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let fx = load();
    let image_id = 22;
    let recon = leave_one_out(&fx.recon, image_id);
    let map = build_map(&fx, &recon);
    let features = features_of(&fx, image_id);
    let truth = true_pose(&fx.recon, image_id);
    let reported = cdgnss_error(&truth, 7);
    let cfg = mapdelta_detect::FrameConfig {
        first_pass_max_features: 300,
        ..mapdelta_detect::FrameConfig::default()
    };
    let plan = mapdelta_detect::FirstPassPlan::for_frame(&fx.camera, &features, &cfg)
        .expect("more features than the first pass takes");
    assert_eq!(plan.features.len(), 300);
    let cov =
        PoseCovariance::from_uncertainty(&PoseUncertainty::CDGNSS, &reported.rotation_matrix())
            .expect("cov");
    let full = project_map_with_covariance(&map, &fx.camera, &reported, &cov, &cfg.projection)
        .expect("project");
    let windowed = project_map_in_windows(
        &map,
        &fx.camera,
        &reported,
        &cov,
        &cfg.projection,
        &plan.searched_px,
    )
    .expect("project");
    assert_eq!(full.points.len(), windowed.points.len());
    let inside = |p: &ProjectedPoint| {
        let (x, y) = (f64::from(p.pixel_px[0]), f64::from(p.pixel_px[1]));
        plan.searched_px
            .iter()
            .any(|w| x >= w[0] && y >= w[1] && x <= w[2] && y <= w[3])
    };
    let mut with_radius = 0;
    for (a, b) in full.points.iter().zip(&windowed.points) {
        assert_eq!(
            (a.map_index, a.pixel_px, a.depth_m),
            (b.map_index, b.pixel_px, b.depth_m)
        );
        if inside(a) {
            assert_eq!(a.radius_px, b.radius_px);
            with_radius += 1;
        } else {
            assert!(b.radius_px.is_nan());
        }
    }
    assert!(with_radius > 0 && with_radius < full.points.len());
    assert_eq!(
        windowed.stats.without_radius as usize,
        full.points.len() - with_radius
    );
    assert_eq!(counters_but_radius(&windowed), counters_but_radius(&full));
    let sub = plan.select(&features);
    let searched: Vec<ProjectedPoint> = windowed.with_radius();
    let pairs = |points: &[ProjectedPoint], r: &MatchResult| -> Vec<(u32, u32, u32)> {
        r.matches
            .iter()
            .map(|m| {
                (
                    m.feature_index,
                    points[m.projected_index as usize].map_index,
                    m.distance_sq,
                )
            })
            .collect()
    };
    let planned = directed_match(&searched, map.descriptors(), &sub, &cfg.matching).expect("m");
    let every = directed_match(&full.points, map.descriptors(), &sub, &cfg.matching).expect("m");
    assert!(planned.matches.len() > 50, "{}", planned.matches.len());
    assert_eq!(pairs(&searched, &planned), pairs(&full.points, &every));
    assert_eq!(planned.unmatched_features, every.unmatched_features);
    assert_eq!(planned.unmatched_reasons, every.unmatched_reasons);
}

/// The counters of a projection other than `without_radius`.
fn counters_but_radius(p: &mapdelta_detect::projection::Projection) -> [u32; 6] {
    let s = p.stats;
    [
        s.candidates,
        s.depth_rejected,
        s.outside_image,
        s.view_angle_rejected,
        s.distance_rejected,
        s.projected,
    ]
}
