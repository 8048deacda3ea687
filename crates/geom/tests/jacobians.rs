//! Analytic Jacobians d(pixel)/d(point_in_cam) of every camera model against central finite
//! differences, including the FOV model's Taylor branches and points near the optical axis.

mod common;

use nalgebra::{Matrix2x3, Vector3};

fn finite_difference(cam: &mapdelta_geom::camera::Camera, p: &Vector3<f64>) -> Matrix2x3<f64> {
    let mut j = Matrix2x3::zeros();
    for k in 0..3 {
        let h = 1e-6 * p.norm().max(1e-3);
        let mut a = *p;
        let mut b = *p;
        a[k] += h;
        b[k] -= h;
        let pa = cam.project(&a).unwrap_or_else(|| panic!("{a}"));
        let pb = cam.project(&b).unwrap_or_else(|| panic!("{b}"));
        j.set_column(k, &((pa - pb) / (2.0 * h)));
    }
    j
}

#[test]
fn jacobians_match_central_differences_for_all_models() {
    let mut models = std::collections::BTreeSet::new();
    for (cam, max_r) in common::test_cameras() {
        models.insert(cam.model().colmap_id());
        let mut worst: f64 = 0.0;
        let mut n = 0;
        // Polar grid of normalised radii (includes tiny radii and, for FOV, both r2 branches).
        let radii = [
            0.0, 1e-7, 1e-3, 5e-3, 0.0099, 0.0101, 0.05, 0.2, 0.5, 0.8, 1.0, 1.5, 3.0,
        ];
        for &r in radii.iter().filter(|&&r| r <= max_r) {
            for i in 0..8 {
                let phi = 0.3 + f64::from(i) * std::f64::consts::TAU / 8.0;
                for depth in [0.7, 4.0] {
                    let p = Vector3::new(r * phi.cos() * depth, r * phi.sin() * depth, depth);
                    let (_, j) = cam
                        .project_with_jacobian(&p)
                        .unwrap_or_else(|| panic!("{} {p}", cam.model()));
                    let fd = finite_difference(&cam, &p);
                    let scale = fd.abs().max().max(1.0);
                    let err = (j - fd).abs().max() / scale;
                    assert!(
                        err < 2e-6,
                        "{} params {:?} at {p}: analytic {j} vs finite difference {fd}",
                        cam.model(),
                        cam.params()
                    );
                    worst = worst.max(err);
                    n += 1;
                }
            }
        }
        eprintln!(
            "{}: {n} points, worst relative Jacobian error {worst:.2e}",
            cam.model()
        );
    }
    assert_eq!(models.len(), 11);
}
