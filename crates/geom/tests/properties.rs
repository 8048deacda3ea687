//! Property tests: geodesy and camera round trips, pose algebra.

mod common;

use mapdelta_geom::camera::Camera;
use mapdelta_geom::geodesy::{ecef_from_geodetic, geodetic_from_ecef, Geodetic, LocalTangentFrame};
use mapdelta_geom::pose::{Body, Camera as CameraFrame, Pose, World};
use mapdelta_geom::rotation::{angle_between_deg, quat_from_wxyz, wxyz_from_quat};
use nalgebra::{UnitQuaternion, Vector2, Vector3};
use proptest::prelude::*;

fn dlon(a: f64, b: f64) -> f64 {
    (a - b + 540.0).rem_euclid(360.0) - 180.0
}

fn quat() -> impl Strategy<Value = UnitQuaternion<f64>> {
    (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64)
        .prop_filter("non-zero", |(w, x, y, z)| {
            w * w + x * x + y * y + z * z > 1e-3
        })
        .prop_map(|(w, x, y, z)| quat_from_wxyz([w, x, y, z]).unwrap_or_else(|e| panic!("{e}")))
}

fn vec3(range: f64) -> impl Strategy<Value = Vector3<f64>> {
    (-range..range, -range..range, -range..range).prop_map(|(x, y, z)| Vector3::new(x, y, z))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn geodetic_ecef_geodetic(lat in -90.0..=90.0f64, lon in -180.0..180.0f64, h in -1.0e4..4.0e7f64) {
        let g = Geodetic::new(lat, lon, h);
        let back = geodetic_from_ecef(&ecef_from_geodetic(&g));
        prop_assert!((back.lat_deg - lat).abs() < 1e-10, "{g:?} -> {back:?}");
        if lat.abs() < 89.99999 {
            prop_assert!(dlon(back.lon_deg, lon).abs() < 1e-10, "{g:?} -> {back:?}");
        }
        prop_assert!((back.h_ellipsoid_m - h).abs() < 1e-4, "{g:?} -> {back:?}");
    }

    #[test]
    fn ecef_geodetic_ecef(p in vec3(4.3e7).prop_filter("away from centre", |p| p.norm() > 1e6)) {
        let back = ecef_from_geodetic(&geodetic_from_ecef(&p));
        prop_assert!((back - p).norm() < 1e-4, "{p} -> {back}");
    }

    #[test]
    fn enu_round_trip(lat in -89.0..89.0f64, lon in -180.0..180.0f64, h in -100.0..3000.0f64, p in vec3(20000.0)) {
        let frame = LocalTangentFrame::new(Geodetic::new(lat, lon, h));
        let g = frame.geodetic_from_enu(&p);
        let back = frame.enu_from_geodetic(&g);
        prop_assert!((back - p).norm() < 1e-6, "{p} -> {g:?} -> {back}");
        let ned = frame.ned_from_geodetic(&g);
        prop_assert!((ned - Vector3::new(p.y, p.x, -p.z)).norm() < 1e-6);
        let g2 = frame.geodetic_from_ned(&ned);
        prop_assert!((g2.lat_deg - g.lat_deg).abs() < 1e-11);
    }

    #[test]
    fn pose_algebra(q1 in quat(), t1 in vec3(100.0), q2 in quat(), t2 in vec3(100.0), x in vec3(50.0)) {
        let world_from_body: Pose<World, Body> = Pose::new(q1, t1);
        let body_from_cam: Pose<Body, CameraFrame> = Pose::new(q2, t2);
        let world_from_cam = world_from_body.compose(&body_from_cam);
        let direct = world_from_body.transform_point(&body_from_cam.transform_point(&x));
        prop_assert!((world_from_cam.transform_point(&x) - direct).norm() < 1e-9);
        let cam_from_world = world_from_cam.inverse();
        prop_assert!((cam_from_world.transform_point(&direct) - x).norm() < 1e-9);
        // centre of the camera in the world = origin of the camera frame mapped to the world
        prop_assert!((cam_from_world.center_in_a() - world_from_cam.translation).norm() < 1e-9);
        prop_assert!(cam_from_world.transform_point(&cam_from_world.center_in_a()).norm() < 1e-9);
        let id = world_from_cam.compose(&cam_from_world);
        prop_assert!(angle_between_deg(&id.rotation, &UnitQuaternion::identity()) < 1e-6);
        prop_assert!(id.translation.norm() < 1e-9);
        let w = wxyz_from_quat(&q1);
        let q1b = quat_from_wxyz(w).unwrap_or_else(|e| panic!("{e}"));
        prop_assert!(angle_between_deg(&q1, &q1b) < 1e-9);
    }

    #[test]
    fn project_unproject_round_trip(idx in 0usize..13, rho in 0.0..1.0f64, phi in -3.2..3.2f64, z in 0.05..100.0f64) {
        let cams = common::test_cameras();
        let (cam, max_r) = &cams[idx % cams.len()];
        let r = rho.sqrt() * max_r;
        let p = Vector3::new(r * phi.cos() * z, r * phi.sin() * z, z);
        let px = cam.project(&p);
        prop_assert!(px.is_some(), "{} {p}", cam.model());
        let px = px.unwrap_or_else(Vector2::zeros);
        let ray = cam.unproject(&px);
        prop_assert!(ray.is_some(), "{} {p} -> {px}: no ray", cam.model());
        let ray = ray.unwrap_or_else(Vector3::zeros);
        let dir = p / z;
        prop_assert!((ray - dir).norm() < 1e-9 * dir.norm().max(1.0), "{} {dir} -> {px} -> {ray}", cam.model());
    }

    #[test]
    fn unproject_project_round_trip(idx in 0usize..13, x in 0.0..640.0f64, y in 0.0..480.0f64) {
        let cams = common::test_cameras();
        let (cam, _) = &cams[idx % cams.len()];
        let px = Vector2::new(x, y);
        if let Some(ray) = cam.unproject(&px) {
            prop_assert!((ray.z - 1.0).abs() < 1e-15);
            let back = cam.project(&ray);
            prop_assert!(back.is_some());
            let back = back.unwrap_or_else(Vector2::zeros);
            prop_assert!((back - px).norm() < 1e-6, "{} {px} -> {ray} -> {back}", cam.model());
        } else {
            // Only lenses that fold over may fail to invert inside the image.
            prop_assert!(cam.max_normalized_radius().is_finite(), "{} {px}", cam.model());
        }
    }

    #[test]
    fn camera_never_panics_on_garbage(idx in 0usize..13, x in proptest::num::f64::ANY, y in proptest::num::f64::ANY, z in proptest::num::f64::ANY) {
        let cams = common::test_cameras();
        let (cam, _) = &cams[idx % cams.len()];
        let p = Vector3::new(x, y, z);
        if let Some(px) = cam.project(&p) {
            prop_assert!(px.x.is_finite() && px.y.is_finite());
            prop_assert!(z > 0.0);
        }
        if let Some((px, j)) = cam.project_with_jacobian(&p) {
            prop_assert!(px.iter().chain(j.iter()).all(|c| c.is_finite()));
        }
        if let Some(ray) = cam.unproject(&Vector2::new(x, y)) {
            prop_assert!(ray.iter().all(|c| c.is_finite()));
        }
        let _ = geodetic_from_ecef(&p);
    }

    #[test]
    fn camera_new_never_panics(model in 0i32..11, n in 0usize..14, vals in proptest::collection::vec(proptest::num::f64::ANY, 14), w in 0u32..5000, h in 0u32..5000) {
        let m = mapdelta_geom::camera::CameraModel::from_colmap_id(model).unwrap_or_else(|e| panic!("{e}"));
        if let Ok(cam) = Camera::new(m, w, h, vals[..n].to_vec()) {
            prop_assert_eq!(cam.params().len(), m.num_params());
            let _ = cam.project(&Vector3::new(0.1, 0.2, 1.0));
            let _ = cam.unproject(&Vector2::new(10.0, 10.0));
        }
    }
}

#[test]
fn quat_from_wxyz_rejects_bad_input() {
    assert!(quat_from_wxyz([0.0, 0.0, 0.0, 0.0]).is_err());
    assert!(quat_from_wxyz([f64::NAN, 0.0, 0.0, 1.0]).is_err());
    assert!(quat_from_wxyz([1.0, f64::INFINITY, 0.0, 0.0]).is_err());
    let q = quat_from_wxyz([2.0, 0.0, 0.0, 0.0]).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(wxyz_from_quat(&q), [1.0, 0.0, 0.0, 0.0]);
    // 90 deg about z
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let qz = quat_from_wxyz([h, 0.0, 0.0, h]).unwrap_or_else(|e| panic!("{e}"));
    assert!((qz * Vector3::x() - Vector3::y()).norm() < 1e-15);
    assert!((angle_between_deg(&q, &qz) - 90.0).abs() < 1e-12);
    // sign invariance
    let qzn = quat_from_wxyz([-h, 0.0, 0.0, -h]).unwrap_or_else(|e| panic!("{e}"));
    assert!(angle_between_deg(&qz, &qzn) < 1e-12);
}

#[test]
fn enu_ned_rotation_and_known_geodesy() {
    let r = mapdelta_geom::rotation::rot_enu_from_ned();
    assert_eq!(
        r * Vector3::new(1.0, 2.0, 3.0),
        Vector3::new(2.0, 1.0, -3.0)
    );
    assert!((r * r).matrix().is_identity(0.0));
    // Equator / prime meridian, 0 m: ECEF = (a, 0, 0); north pole: (0, 0, b).
    let e = ecef_from_geodetic(&Geodetic::new(0.0, 0.0, 0.0));
    assert!((e - Vector3::new(6_378_137.0, 0.0, 0.0)).norm() < 1e-9);
    let n = ecef_from_geodetic(&Geodetic::new(90.0, 0.0, 0.0));
    assert!((n - Vector3::new(0.0, 0.0, 6_356_752.314_245_179)).norm() < 1e-6);
    let g = geodetic_from_ecef(&Vector3::new(0.0, 0.0, 6_356_752.314_245_179 + 10.0));
    assert!(
        (g.lat_deg - 90.0).abs() < 1e-12 && (g.h_ellipsoid_m - 10.0).abs() < 1e-6,
        "{g:?}"
    );
    let g = geodetic_from_ecef(&Vector3::zeros());
    assert!(g.lat_deg.is_finite() && g.h_ellipsoid_m.is_finite());
    // ENU at the origin: up is up.
    let frame = LocalTangentFrame::new(Geodetic::new(30.2862, -97.7365, 180.0));
    let up = frame.enu_from_geodetic(&Geodetic::new(30.2862, -97.7365, 190.0));
    assert!((up - Vector3::new(0.0, 0.0, 10.0)).norm() < 1e-8, "{up}");
}

#[test]
fn rotation_matrix_validation() {
    use mapdelta_geom::rotation::rot_from_rows;
    // rig.toml's R_body_camera (12 digits)
    let rows = [
        [0.0, -0.573576436351, 0.819152044289],
        [1.0, 0.0, 0.0],
        [0.0, 0.819152044289, 0.573576436351],
    ];
    let r = rot_from_rows(rows, "R_body_camera").unwrap_or_else(|e| panic!("{e}"));
    // camera z (optical axis) in body: forward and 35 deg down (FRD: +z is down)
    let axis = r * Vector3::z();
    assert!((axis - Vector3::new(0.819152044289, 0.0, 0.573576436351)).norm() < 1e-11);
    assert!((axis.z.asin().to_degrees() - 35.0).abs() < 1e-9);
    let reflection = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]];
    assert!(rot_from_rows(reflection, "m").is_err());
    let sheared = [[1.0, 0.01, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    assert!(rot_from_rows(sheared, "m").is_err());
    let nan = [[f64::NAN, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    assert!(rot_from_rows(nan, "m").is_err());
    assert!(mapdelta_geom::pose::CameraMount::from_rows(rows, [0.1, f64::NAN, 0.0]).is_err());
}

#[test]
fn fold_over_guard_rejects_points_and_pixels_beyond_the_monotonic_radius() {
    use mapdelta_geom::camera::CameraModel;
    // SIMPLE_RADIAL k = -0.2: r_d(r) = r (1 - 0.2 r^2) peaks at r = 1/sqrt(0.6) = 1.29,
    // r_d = 0.861 (f = 500 -> 430 px from the centre).
    let cam = Camera::new(
        CameraModel::SimpleRadial,
        1280,
        1280,
        vec![500.0, 640.0, 640.0, -0.2],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let r_max = 1.0 / 0.6f64.sqrt();
    assert!((cam.max_normalized_radius() - r_max).abs() < 1e-9);
    // A point at r = 2.0 would land at r_d = 2 (1 - 0.8) = 0.4, well inside the image: rejected.
    assert!(cam.project(&Vector3::new(2.0, 0.0, 1.0)).is_none());
    assert!(cam.project(&Vector3::new(1.2, 0.0, 1.0)).is_some());
    // A pixel beyond the largest distorted radius has no ray.
    assert!(cam
        .unproject(&Vector2::new(640.0 + 500.0 * 0.87, 640.0))
        .is_none());
    let ray = cam
        .unproject(&Vector2::new(640.0 + 500.0 * 0.4, 640.0))
        .unwrap_or_else(|| panic!());
    // the ray on the monotonic branch, not the folded one at r = 2
    assert!(ray.x < r_max && (ray.x * (1.0 - 0.2 * ray.x * ray.x) - 0.4).abs() < 1e-12);
    // FULL_OPENCV with a pole of the rational factor at r = 1 (k4 = -1: s = 1 / (1 - r^2)).
    let pole = Camera::new(
        CameraModel::FullOpenCv,
        1280,
        1280,
        vec![
            500.0, 500.0, 640.0, 640.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0,
        ],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        (pole.max_normalized_radius() - 1.0).abs() < 1e-9,
        "{}",
        pole.max_normalized_radius()
    );
    assert!(pole.project(&Vector3::new(1.5, 0.0, 1.0)).is_none());
    assert!(pole.project(&Vector3::new(0.5, 0.0, 1.0)).is_some());
    // Fisheye: beyond 90 degrees there is no ray.
    let fish = Camera::new(
        CameraModel::OpenCvFisheye,
        1000,
        1000,
        vec![200.0, 200.0, 500.0, 500.0, 0.0, 0.0, 0.0, 0.0],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    // equidistant: r_px = f theta; theta = 95 deg
    assert!(fish
        .unproject(&Vector2::new(500.0 + 200.0 * 95f64.to_radians(), 500.0))
        .is_none());
    let r = fish
        .unproject(&Vector2::new(500.0 + 200.0 * 80f64.to_radians(), 500.0))
        .unwrap_or_else(|| panic!());
    assert!((r.x.atan().to_degrees() - 80.0).abs() < 1e-9);
}
