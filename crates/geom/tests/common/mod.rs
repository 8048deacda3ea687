//! Shared test cameras: every COLMAP model with realistic parameters.

#![allow(dead_code)]

use mapdelta_geom::camera::{Camera, CameraModel};

/// (camera, largest normalised radius the tests use for it).
pub fn test_cameras() -> Vec<(Camera, f64)> {
    use CameraModel::*;
    let fisheye_r = 75f64.to_radians().tan();
    let specs: Vec<(CameraModel, Vec<f64>, f64)> = vec![
        (SimplePinhole, vec![500.0, 320.5, 240.5], 1.2),
        (Pinhole, vec![500.0, 510.0, 320.0, 240.0], 1.2),
        (SimpleRadial, vec![500.0, 320.0, 240.0, -0.1], 1.2),
        (SimpleRadial, vec![1000.0, 641.3, 358.7, -0.035], 1.2),
        (Radial, vec![500.0, 320.0, 240.0, -0.2, 0.05], 1.0),
        (
            OpenCv,
            vec![500.0, 510.0, 320.0, 240.0, -0.2, 0.05, 1e-3, -2e-3],
            1.0,
        ),
        (
            FullOpenCv,
            vec![
                500.0, 510.0, 320.0, 240.0, -0.3, 0.1, 1e-3, -1e-3, -0.02, 0.05, 0.01, 0.002,
            ],
            1.0,
        ),
        (
            OpenCvFisheye,
            vec![300.0, 301.0, 320.0, 240.0, 0.05, -0.01, 0.002, -3e-4],
            fisheye_r,
        ),
        (Fov, vec![500.0, 510.0, 320.0, 240.0, 0.9], 1.2),
        (Fov, vec![500.0, 510.0, 320.0, 240.0, 0.005], 1.2),
        (
            SimpleRadialFisheye,
            vec![300.0, 320.0, 240.0, 0.05],
            fisheye_r,
        ),
        (
            RadialFisheye,
            vec![300.0, 320.0, 240.0, 0.05, -0.01],
            fisheye_r,
        ),
        (
            ThinPrismFisheye,
            vec![
                300.0, 301.0, 320.0, 240.0, 0.05, -0.01, 1e-3, -1e-3, 0.002, -3e-4, 1e-3, -5e-4,
            ],
            fisheye_r,
        ),
    ];
    specs
        .into_iter()
        .map(|(m, p, r)| {
            let cam = Camera::new(m, 640, 480, p).unwrap_or_else(|e| panic!("{m}: {e}"));
            (cam, r)
        })
        .collect()
}
