//! mapdelta-geom against the real COLMAP 3.8 fixture `../shared/fixtures/chimney`:
//! COLMAP's own model (SIMPLE_RADIAL) reprojected with our camera and poses, the rig chain
//! (vehicle pose -> camera pose) and geodesy against the generator's ground truth.
//!
//! The sparse model is read with a tiny local parser (the colmap crate is separate).

use std::collections::HashMap;
use std::path::PathBuf;

use mapdelta_geom::camera::{Camera, CameraModel};
use mapdelta_geom::geodesy::{Geodetic, LocalTangentFrame};
use mapdelta_geom::pose::{Body, Camera as CameraFrame, CameraMount, Pose, World};
use mapdelta_geom::rotation::{angle_between_deg, quat_from_wxyz};
use nalgebra::{UnitQuaternion, Vector2, Vector3};
use serde_json::Value;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/chimney")
}

fn read(rel: &str) -> String {
    let path = fixture().join(rel);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn num(s: &str) -> f64 {
    s.parse().unwrap_or_else(|e| panic!("{s:?}: {e}"))
}

fn data_lines(text: &str) -> impl Iterator<Item = &str> {
    text.lines().filter(|l| !l.starts_with('#'))
}

struct Image {
    cam_from_world: Pose<CameraFrame, World>,
    points2d: Vec<Vector2<f64>>,
}

/// A 3D point and its track (image id, point2D index).
type TrackedPoint = (Vector3<f64>, Vec<(u32, usize)>);

fn parse_model() -> (Camera, HashMap<u32, Image>, Vec<TrackedPoint>) {
    let cameras = read("map/sparse_txt/cameras.txt");
    let line = data_lines(&cameras)
        .next()
        .unwrap_or_else(|| panic!("no camera"));
    let fields: Vec<&str> = line.split_whitespace().collect();
    let model = CameraModel::from_name(fields[1]).unwrap_or_else(|e| panic!("{e}"));
    let params = fields[4..].iter().map(|s| num(s)).collect();
    let camera = Camera::new(model, num(fields[2]) as u32, num(fields[3]) as u32, params)
        .unwrap_or_else(|e| panic!("{e}"));

    let images_txt = read("map/sparse_txt/images.txt");
    let mut images = HashMap::new();
    let mut lines = data_lines(&images_txt);
    while let Some(header) = lines.next() {
        if header.trim().is_empty() {
            continue;
        }
        let h: Vec<&str> = header.split_whitespace().collect();
        let id: u32 = h[0].parse().unwrap_or_else(|e| panic!("{e}"));
        let q = [num(h[1]), num(h[2]), num(h[3]), num(h[4])];
        let t = [num(h[5]), num(h[6]), num(h[7])];
        let pose = Pose::from_wxyz_translation(q, t).unwrap_or_else(|e| panic!("{e}"));
        let pts = lines.next().unwrap_or_default();
        let v: Vec<f64> = pts.split_whitespace().map(num).collect();
        let points2d = v.chunks(3).map(|c| Vector2::new(c[0], c[1])).collect();
        images.insert(
            id,
            Image {
                cam_from_world: pose,
                points2d,
            },
        );
    }

    let points_txt = read("map/sparse_txt/points3D.txt");
    let mut points = Vec::new();
    for line in data_lines(&points_txt) {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 8 {
            continue;
        }
        let xyz = Vector3::new(num(f[1]), num(f[2]), num(f[3]));
        let track = f[8..]
            .chunks(2)
            .map(|c| {
                (
                    c[0].parse().unwrap_or(0),
                    c[1].parse().unwrap_or(usize::MAX),
                )
            })
            .collect();
        points.push((xyz, track));
    }
    (camera, images, points)
}

#[test]
fn colmap_model_reprojects_like_the_fixture_reports() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let (camera, images, points) = parse_model();
    assert_eq!(camera.model(), CameraModel::SimpleRadial);
    assert_eq!(images.len(), 50);
    assert_eq!(points.len(), 11347);
    let mut errors = Vec::new();
    let mut jac_checked = 0usize;
    for (xyz, track) in &points {
        for &(image_id, idx) in track {
            let image = images
                .get(&image_id)
                .unwrap_or_else(|| panic!("track image {image_id} missing"));
            let observed = image.points2d[idx];
            let in_cam = image.cam_from_world.transform_point(xyz);
            let px = camera
                .project(&in_cam)
                .unwrap_or_else(|| panic!("observed point {xyz} not projectable"));
            errors.push((px - observed).norm());
            // The unprojected ray of the observation passes near the 3D point (angle below
            // 3 px / f).
            let ray = camera
                .unproject(&observed)
                .unwrap_or_else(|| panic!("no ray"));
            let angle = ray
                .normalize()
                .dot(&in_cam.normalize())
                .clamp(-1.0, 1.0)
                .acos();
            assert!(angle < 3e-2, "ray angle {angle} rad");
            if jac_checked < 2000 {
                // d(pixel)/d(point_in_world) = J R: check against a small world-frame step.
                let (_, j) = camera
                    .project_with_jacobian(&in_cam)
                    .unwrap_or_else(|| panic!());
                let r = image.cam_from_world.rotation_matrix();
                let step = Vector3::new(1e-3, -2e-3, 1.5e-3);
                let moved = camera
                    .project(&image.cam_from_world.transform_point(&(xyz + step)))
                    .unwrap_or_else(|| panic!());
                let lin = px + j * (r * step);
                assert!((moved - lin).norm() < 0.05, "{moved} vs {lin}");
                jac_checked += 1;
            }
        }
    }
    assert_eq!(errors.len(), 78967);
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    errors.sort_by(f64::total_cmp);
    let median = 0.5 * (errors[errors.len() / 2 - 1] + errors[errors.len() / 2]);
    eprintln!(
        "chimney reprojection: mean {mean:.4} px, median {median:.4} px, n {}",
        errors.len()
    );
    // README / verification.json: mean 0.5908 px, median 0.4115 px.
    assert!((mean - 0.5908).abs() < 5e-4, "mean {mean}");
    assert!((median - 0.4115).abs() < 5e-4, "median {median}");
}

fn vec3(v: &Value) -> Vector3<f64> {
    let a = |i: usize| v[i].as_f64().unwrap_or(f64::NAN);
    Vector3::new(a(0), a(1), a(2))
}

fn wxyz(v: &Value) -> UnitQuaternion<f64> {
    let a = |i: usize| v[i].as_f64().unwrap_or(f64::NAN);
    quat_from_wxyz([a(0), a(1), a(2), a(3)]).unwrap_or_else(|e| panic!("{e}"))
}

fn rig_mount(gt: &Value) -> CameraMount {
    let r = &gt["rig"]["R_body_camera"];
    let e = |i: usize, j: usize| r[i][j].as_f64().unwrap_or(f64::NAN);
    let rows = [0, 1, 2].map(|i| [e(i, 0), e(i, 1), e(i, 2)]);
    let l = vec3(&gt["rig"]["lever_arm_body_m"]);
    CameraMount::from_rows(rows, [l.x, l.y, l.z]).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn vehicle_pose_to_camera_pose_matches_ground_truth() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let origin_json: Value =
        serde_json::from_str(&read("geo_origin.json")).unwrap_or_else(|e| panic!("{e}"));
    let origin: Geodetic = serde_json::from_value(origin_json).unwrap_or_else(|e| panic!("{e}"));
    let frame = LocalTangentFrame::new(origin);
    let mut n = 0;
    for flight in ["change", "lighting", "nochange"] {
        let gt: Value = serde_json::from_str(&read(&format!("flights/{flight}/ground_truth.json")))
            .unwrap_or_else(|e| panic!("{e}"));
        let mount = rig_mount(&gt);
        for fr in gt["frames"].as_array().unwrap_or_else(|| panic!("frames")) {
            for (body_key, pose_key) in [
                ("body_true", "pose_true"),
                ("body_reported", "pose_reported"),
            ] {
                let body = &fr[body_key];
                let pose = &fr[pose_key];
                let p_enu = vec3(&body["position_enu"]);
                let q_ned_from_body = wxyz(&body["q_ned_from_body_wxyz"]);
                let world_from_body: Pose<World, Body> =
                    Pose::world_from_body(&p_enu, &q_ned_from_body);
                let world_from_cam = mount.world_from_camera(&world_from_body);
                let cam_from_world = world_from_cam.inverse();
                // Camera centre and COLMAP pose.
                let c = vec3(&pose["camera_center_enu"]);
                assert!(
                    (world_from_cam.translation - c).norm() < 2e-6,
                    "{flight}: centre"
                );
                assert!((cam_from_world.center_in_a() - c).norm() < 2e-6);
                let q_colmap = wxyz(&pose["colmap_qvec_wxyz"]);
                assert!(angle_between_deg(&cam_from_world.rotation, &q_colmap) < 1e-6);
                let t = vec3(&pose["colmap_tvec"]);
                assert!(
                    (cam_from_world.translation - t).norm() < 5e-6,
                    "{flight}: tvec"
                );
                let q_wc = wxyz(&pose["q_world_from_camera_wxyz"]);
                assert!(angle_between_deg(&world_from_cam.rotation, &q_wc) < 1e-6);
                // Geodesy: ENU position -> WGS84, as the generator computed it.
                let g = frame.geodetic_from_enu(&p_enu);
                let want: Geodetic = serde_json::from_value(body["position_geodetic"].clone())
                    .unwrap_or_else(|e| panic!("{e}"));
                assert!(
                    (g.lat_deg - want.lat_deg).abs() < 2e-10,
                    "{g:?} vs {want:?}"
                );
                assert!(
                    (g.lon_deg - want.lon_deg).abs() < 2e-10,
                    "{g:?} vs {want:?}"
                );
                assert!(
                    (g.h_ellipsoid_m - want.h_ellipsoid_m).abs() < 2e-5,
                    "{g:?} vs {want:?}"
                );
                n += 1;
            }
        }
        for obj in gt["objects"]
            .as_array()
            .unwrap_or_else(|| panic!("objects"))
        {
            let g = frame.geodetic_from_enu(&vec3(&obj["center_enu"]));
            let want: Geodetic = serde_json::from_value(obj["center_geodetic"].clone())
                .unwrap_or_else(|e| panic!("{e}"));
            assert!(
                (g.lat_deg - want.lat_deg).abs() < 2e-10,
                "{g:?} vs {want:?}"
            );
            assert!(
                (g.lon_deg - want.lon_deg).abs() < 2e-10,
                "{g:?} vs {want:?}"
            );
        }
    }
    assert_eq!(n, 2 * (12 + 4 + 6));
}
