//! mapdelta-geom against vectors from independent implementations (pymap3d, OpenCV), generated
//! by `scripts/vectors/gen_geom_vectors.py` into `tests/data/`.

use mapdelta_geom::camera::{Camera, CameraModel};
use mapdelta_geom::geodesy::{ecef_from_geodetic, geodetic_from_ecef, Geodetic, LocalTangentFrame};
use nalgebra::{Vector2, Vector3};
use serde_json::Value;

fn load(name: &str) -> Value {
    let path = format!("{}/tests/data/{name}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"))
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn vec3(v: &Value) -> Vector3<f64> {
    Vector3::new(f(&v[0]), f(&v[1]), f(&v[2]))
}

fn geodetic(v: &Value) -> Geodetic {
    Geodetic::new(f(&v["lat_deg"]), f(&v["lon_deg"]), f(&v["h_ellipsoid_m"]))
}

fn arr(v: &Value) -> &Vec<Value> {
    v.as_array().unwrap_or_else(|| panic!("not an array: {v}"))
}

/// Longitude difference folded into [-180, 180).
fn dlon(a: f64, b: f64) -> f64 {
    (a - b + 540.0).rem_euclid(360.0) - 180.0
}

#[test]
fn geodetic_to_ecef_matches_pymap3d() {
    let data = load("geodesy_pymap3d.json");
    let cases = arr(&data["forward"]);
    assert!(cases.len() >= 70);
    for c in cases {
        let g = geodetic(c);
        let want = vec3(&c["ecef_m"]);
        let got = ecef_from_geodetic(&g);
        // Both are the same closed form in f64: agreement to rounding (1e-9 of 4e7 m).
        assert!((got - want).norm() < 1e-6, "{g:?}: {got} vs {want}");
        // And our inverse recovers the geodetic input.
        let back = geodetic_from_ecef(&want);
        assert!(
            (back.lat_deg - g.lat_deg).abs() < 1e-10,
            "{g:?} -> {back:?}"
        );
        if g.lat_deg.abs() < 89.9999 {
            assert!(
                dlon(back.lon_deg, g.lon_deg).abs() < 1e-10,
                "{g:?} -> {back:?}"
            );
        }
        assert!(
            (back.h_ellipsoid_m - g.h_ellipsoid_m).abs() < 1e-4,
            "{g:?} -> {back:?}"
        );
    }
}

#[test]
fn ecef_to_geodetic_matches_pymap3d() {
    let data = load("geodesy_pymap3d.json");
    for c in arr(&data["inverse"]) {
        let p = vec3(&c["ecef_m"]);
        let want = geodetic(c);
        let got = geodetic_from_ecef(&p);
        assert!(
            (got.lat_deg - want.lat_deg).abs() < 1e-9,
            "{p}: {got:?} vs {want:?}"
        );
        assert!(
            dlon(got.lon_deg, want.lon_deg).abs() < 1e-9,
            "{p}: {got:?} vs {want:?}"
        );
        assert!(
            (got.h_ellipsoid_m - want.h_ellipsoid_m).abs() < 1e-4,
            "{p}: {got:?} vs {want:?}"
        );
    }
}

#[test]
fn local_enu_ned_match_pymap3d() {
    let data = load("geodesy_pymap3d.json");
    let cases = arr(&data["local"]);
    assert!(cases.len() >= 50);
    for c in cases {
        let frame = LocalTangentFrame::new(geodetic(&c["origin"]));
        let g = geodetic(&c["geodetic"]);
        let enu = frame.enu_from_geodetic(&g);
        assert!((enu - vec3(&c["enu_m"])).norm() < 1e-6, "{g:?}: {enu}");
        let ned = frame.ned_from_geodetic(&g);
        assert!((ned - vec3(&c["ned_m"])).norm() < 1e-6, "{g:?}: {ned}");
        let g2 = frame.geodetic_from_enu(&vec3(&c["enu2_m"]));
        let want = geodetic(&c["geodetic2"]);
        assert!(
            (g2.lat_deg - want.lat_deg).abs() < 1e-10,
            "{g2:?} vs {want:?}"
        );
        assert!(
            dlon(g2.lon_deg, want.lon_deg).abs() < 1e-10,
            "{g2:?} vs {want:?}"
        );
        assert!(
            (g2.h_ellipsoid_m - want.h_ellipsoid_m).abs() < 1e-5,
            "{g2:?} vs {want:?}"
        );
    }
}

#[test]
fn camera_models_match_opencv_projection_and_jacobians() {
    let data = load("camera_opencv.json");
    let cases = arr(&data["cases"]);
    let mut models_seen = std::collections::BTreeSet::new();
    for c in cases {
        let name = c["model"].as_str().unwrap_or_default();
        let model = CameraModel::from_name(name).unwrap_or_else(|e| panic!("{e}"));
        models_seen.insert(model.colmap_id());
        let params: Vec<f64> = arr(&c["params"]).iter().map(f).collect();
        let w = u32::try_from(c["width_px"].as_u64().unwrap_or(0)).unwrap_or(0);
        let h = u32::try_from(c["height_px"].as_u64().unwrap_or(0)).unwrap_or(0);
        let cam = Camera::new(model, w, h, params).unwrap_or_else(|e| panic!("{name}: {e}"));
        let points = arr(&c["points_in_cam_m"]);
        let pixels = arr(&c["pixels_px"]);
        assert_eq!(points.len(), pixels.len());
        let mut max_px_err: f64 = 0.0;
        let mut max_jac_rel: f64 = 0.0;
        for (i, (p, q)) in points.iter().zip(pixels).enumerate() {
            let p = vec3(p);
            let want = Vector2::new(f(&q[0]), f(&q[1]));
            let got = cam
                .project(&p)
                .unwrap_or_else(|| panic!("{name} point {i} {p}: None"));
            max_px_err = max_px_err.max((got - want).norm());
            let (got2, jac) = cam
                .project_with_jacobian(&p)
                .unwrap_or_else(|| panic!("{name} point {i}: None"));
            assert!((got2 - got).norm() < 1e-9);
            if let Some(jacs) = c["jacobians"].as_array() {
                let jw = &jacs[i];
                for r in 0..2 {
                    for k in 0..3 {
                        let want = f(&jw[r][k]);
                        let scale = jac.abs().max().max(1.0);
                        max_jac_rel = max_jac_rel.max((jac[(r, k)] - want).abs() / scale);
                    }
                }
            }
            // Unprojection inverts the projection: the ray through the pixel hits the point.
            let ray = cam
                .unproject(&got)
                .unwrap_or_else(|| panic!("{name} point {i}: no ray"));
            let dir = p / p.z;
            assert!(
                (ray - dir).norm() < 1e-9 * dir.norm().max(1.0),
                "{name} {i}: {ray} vs {dir}"
            );
        }
        eprintln!("{name}: max |pixel - OpenCV| = {max_px_err:.3e} px, max Jacobian rel. error = {max_jac_rel:.3e}");
        assert!(
            max_px_err < 1e-8,
            "{name}: max pixel error vs OpenCV {max_px_err} px"
        );
        assert!(
            max_jac_rel < 1e-9,
            "{name}: max Jacobian relative error vs OpenCV {max_jac_rel}"
        );
    }
    // Every model except FOV has an OpenCV peer.
    let want: std::collections::BTreeSet<i32> = [0, 1, 2, 3, 4, 5, 6, 8, 9, 10].into();
    assert_eq!(models_seen, want);
}
