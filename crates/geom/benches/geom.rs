//! Throughput of projection, unprojection and geodesy, side by side with a hand-inlined peer
//! (the bare SIMPLE_RADIAL formula, no validation, no Jacobian) in the same process.
//!
//! Run: `CARGO_TARGET_DIR=... cargo bench -p mapdelta-geom --bench geom`
//! (release profile; prints ns per call and the ratio to the peer).

use std::hint::black_box;
use std::time::Instant;

use mapdelta_geom::camera::{Camera, CameraModel};
use mapdelta_geom::geodesy::{ecef_from_geodetic, geodetic_from_ecef, Geodetic, LocalTangentFrame};
use nalgebra::{Vector2, Vector3};

const N: usize = 200_000;
const REPEATS: usize = 7;

/// Deterministic points in front of the camera (normalised radius up to ~0.7).
fn points() -> Vec<Vector3<f64>> {
    let mut s: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..N)
        .map(|_| {
            let z = 1.0 + 20.0 * next();
            Vector3::new((next() - 0.5) * 1.2 * z, (next() - 0.5) * 0.7 * z, z)
        })
        .collect()
}

/// Best-of-`REPEATS` nanoseconds per element of `f` over `n` elements.
fn time_ns(n: usize, mut f: impl FnMut() -> f64) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..REPEATS {
        let t = Instant::now();
        black_box(f());
        best = best.min(t.elapsed().as_secs_f64() * 1e9 / n as f64);
    }
    best
}

fn main() {
    let pts = points();
    let (f, cx, cy, k) = (1000.0, 641.3, 358.7, -0.035);
    let peer_ns = time_ns(N, || {
        let mut acc = 0.0;
        for p in &pts {
            let (x, y) = (p.x / p.z, p.y / p.z);
            let s = 1.0 + k * (x * x + y * y);
            acc += (f * s * x + cx) + (f * s * y + cy);
        }
        acc
    });
    println!("peer: inline SIMPLE_RADIAL formula             {peer_ns:7.2} ns/point (1.00x)");

    let fisheye_params = vec![300.0, 301.0, 640.0, 360.0, 0.05, -0.01, 0.002, -3e-4];
    let thin_prism = vec![
        300.0, 301.0, 640.0, 360.0, 0.05, -0.01, 1e-3, -1e-3, 0.002, -3e-4, 1e-3, -5e-4,
    ];
    let cams = [
        (CameraModel::SimpleRadial, vec![f, cx, cy, k]),
        (CameraModel::Pinhole, vec![f, f, cx, cy]),
        (
            CameraModel::OpenCv,
            vec![f, f, cx, cy, -0.2, 0.05, 1e-3, -2e-3],
        ),
        (
            CameraModel::FullOpenCv,
            vec![
                f, f, cx, cy, -0.3, 0.1, 1e-3, -1e-3, -0.02, 0.05, 0.01, 0.002,
            ],
        ),
        (CameraModel::OpenCvFisheye, fisheye_params),
        (CameraModel::ThinPrismFisheye, thin_prism),
        (CameraModel::Fov, vec![f, f, cx, cy, 0.9]),
    ];
    for (model, params) in cams {
        let cam = match Camera::new(model, 1280, 720, params) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("{model}: {e}");
                continue;
            }
        };
        let proj_ns = time_ns(N, || {
            let mut acc = 0.0;
            for p in &pts {
                if let Some(px) = cam.project(p) {
                    acc += px.x + px.y;
                }
            }
            acc
        });
        let jac_ns = time_ns(N, || {
            let mut acc = 0.0;
            for p in &pts {
                if let Some((px, j)) = cam.project_with_jacobian(p) {
                    acc += px.x + j[(0, 0)];
                }
            }
            acc
        });
        let pixels: Vec<Vector2<f64>> = pts.iter().filter_map(|p| cam.project(p)).collect();
        let unproj_ns = time_ns(pixels.len(), || {
            let mut acc = 0.0;
            for px in &pixels {
                if let Some(r) = cam.unproject(px) {
                    acc += r.x;
                }
            }
            acc
        });
        println!(
            "{:<22} project {proj_ns:7.2} ns ({:5.2}x)  +jacobian {jac_ns:7.2} ns ({:5.2}x)  unproject {unproj_ns:8.2} ns ({:6.2}x)",
            model.name(),
            proj_ns / peer_ns,
            jac_ns / peer_ns,
            unproj_ns / peer_ns
        );
    }

    let frame = LocalTangentFrame::new(Geodetic::new(30.2862, -97.7365, 180.0));
    let geo: Vec<Geodetic> = pts
        .iter()
        .map(|p| frame.geodetic_from_enu(&(p * 100.0)))
        .collect();
    let ecef: Vec<Vector3<f64>> = geo.iter().map(ecef_from_geodetic).collect();
    let fwd_ns = time_ns(N, || {
        ecef.iter().map(|e| e.x).sum::<f64>() * 0.0 + {
            geo.iter().map(|g| ecef_from_geodetic(g).x).sum::<f64>()
        }
    });
    let inv_ns = time_ns(N, || {
        ecef.iter()
            .map(|e| geodetic_from_ecef(e).lat_deg)
            .sum::<f64>()
    });
    let enu_ns = time_ns(N, || {
        geo.iter()
            .map(|g| frame.enu_from_geodetic(g).x)
            .sum::<f64>()
    });
    println!("geodesy: ecef_from_geodetic {fwd_ns:6.2} ns, geodetic_from_ecef {inv_ns:6.2} ns ({:4.2}x forward), enu_from_geodetic {enu_ns:6.2} ns", inv_ns / fwd_ns);
}
