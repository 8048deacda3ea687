//! Throughput of projection, unprojection and geodesy, each measured side by side with a peer
//! in the same process: the camera functions against the bare, hand-inlined SIMPLE_RADIAL
//! formula (no validation, no Jacobian); `geodetic_from_ecef` against the textbook Bowring
//! iteration with trigonometric calls in the loop.
//!
//! Peer and subject are timed alternately in 15 rounds and the median of the per-round ratios
//! is reported, so that load from other processes affects both sides alike.
//!
//! Run: `CARGO_TARGET_DIR=... cargo bench -p mapdelta-geom --bench geom`

use std::hint::black_box;
use std::time::Instant;

use mapdelta_geom::camera::{Camera, CameraModel};
use mapdelta_geom::geodesy::{
    ecef_from_geodetic, geodetic_from_ecef, Geodetic, LocalTangentFrame, WGS84_A_M, WGS84_B_M,
    WGS84_E2, WGS84_EP2, WGS84_F,
};
use nalgebra::{Vector2, Vector3};

const N: usize = 100_000;
const ROUNDS: usize = 15;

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

fn ns_per(n: usize, f: &mut impl FnMut() -> f64) -> f64 {
    let t = Instant::now();
    black_box(f());
    t.elapsed().as_secs_f64() * 1e9 / n as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// (median peer ns, median subject ns, median per-round ratio subject / peer).
fn compare(
    n_peer: usize,
    mut peer: impl FnMut() -> f64,
    n: usize,
    mut subject: impl FnMut() -> f64,
) -> (f64, f64, f64) {
    let (mut p, mut s, mut r) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..ROUNDS {
        let a = ns_per(n_peer, &mut peer);
        let b = ns_per(n, &mut subject);
        p.push(a);
        s.push(b);
        r.push(b / a);
    }
    (median(p), median(s), median(r))
}

/// Textbook Bowring iteration (trigonometric calls in the loop), as a peer.
fn bowring_trig(e: &Vector3<f64>) -> f64 {
    let p = e.x.hypot(e.y);
    let mut beta = e.z.atan2((1.0 - WGS84_F) * p);
    let mut lat = 0.0;
    for _ in 0..8 {
        let (sb, cb) = beta.sin_cos();
        let new_lat = (e.z + WGS84_EP2 * WGS84_B_M * sb * sb * sb)
            .atan2(p - WGS84_E2 * WGS84_A_M * cb * cb * cb);
        let (sl, cl) = new_lat.sin_cos();
        beta = ((1.0 - WGS84_F) * sl).atan2(cl);
        let done = (new_lat - lat).abs() < 1e-14;
        lat = new_lat;
        if done {
            break;
        }
    }
    let (sl, cl) = lat.sin_cos();
    let h = p * cl + e.z * sl - WGS84_A_M * (1.0 - WGS84_E2 * sl * sl).sqrt();
    lat + h
}

fn main() {
    let pts = points();
    let (f, cx, cy, k) = (1000.0, 641.3, 358.7, -0.035);
    let peer = || {
        let mut acc = 0.0;
        for p in &pts {
            let (x, y) = (p.x / p.z, p.y / p.z);
            let s = 1.0 + k * (x * x + y * y);
            acc += (f * s * x + cx) + (f * s * y + cy);
        }
        acc
    };
    println!("ns per call (median of {ROUNDS} rounds); ratio = median per-round ratio to the peer");
    println!("peer: inline SIMPLE_RADIAL formula, {N} points");

    let fisheye = vec![300.0, 301.0, 640.0, 360.0, 0.05, -0.01, 0.002, -3e-4];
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
        (CameraModel::OpenCvFisheye, fisheye),
        (CameraModel::ThinPrismFisheye, thin_prism),
        (CameraModel::Fov, vec![f, f, cx, cy, 0.9]),
    ];
    println!(
        "| model | peer ns | project ns (ratio) | project_with_jacobian ns (ratio) | unproject ns (ratio) |"
    );
    println!("| --- | --- | --- | --- | --- |");
    for (model, params) in cams {
        let cam = match Camera::new(model, 1280, 720, params) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("{model}: {e}");
                continue;
            }
        };
        let (peer_ns, proj_ns, proj_r) = compare(N, peer, N, || {
            let mut acc = 0.0;
            for p in &pts {
                if let Some(px) = cam.project(p) {
                    acc += px.x + px.y;
                }
            }
            acc
        });
        let (_, jac_ns, jac_r) = compare(N, peer, N, || {
            let mut acc = 0.0;
            for p in &pts {
                if let Some((px, j)) = cam.project_with_jacobian(p) {
                    acc += px.x + j[(0, 0)];
                }
            }
            acc
        });
        let pixels: Vec<Vector2<f64>> = pts.iter().filter_map(|p| cam.project(p)).collect();
        let (_, unproj_ns, unproj_r) = compare(N, peer, pixels.len(), || {
            let mut acc = 0.0;
            for px in &pixels {
                if let Some(r) = cam.unproject(px) {
                    acc += r.x;
                }
            }
            acc
        });
        println!(
            "| {} | {peer_ns:.2} | {proj_ns:.2} ({proj_r:.2}x) | {jac_ns:.2} ({jac_r:.2}x) | {unproj_ns:.1} ({unproj_r:.1}x) |",
            model.name()
        );
    }

    let frame = LocalTangentFrame::new(Geodetic::new(30.2862, -97.7365, 180.0));
    let geo: Vec<Geodetic> = pts
        .iter()
        .map(|p| frame.geodetic_from_enu(&(p * 100.0)))
        .collect();
    let ecef: Vec<Vector3<f64>> = geo.iter().map(ecef_from_geodetic).collect();
    let (peer_ns, inv_ns, inv_r) = compare(
        N,
        || ecef.iter().map(bowring_trig).sum::<f64>(),
        N,
        || {
            ecef.iter()
                .map(|e| geodetic_from_ecef(e).lat_deg)
                .sum::<f64>()
        },
    );
    println!(
        "geodetic_from_ecef {inv_ns:.1} ns vs textbook Bowring with trig in the loop {peer_ns:.1} ns: {inv_r:.2}x"
    );
    let (fwd_ns, enu_ns, enu_r) = compare(
        N,
        || geo.iter().map(|g| ecef_from_geodetic(g).x).sum::<f64>(),
        N,
        || {
            geo.iter()
                .map(|g| frame.enu_from_geodetic(g).x)
                .sum::<f64>()
        },
    );
    println!(
        "ecef_from_geodetic {fwd_ns:.1} ns; enu_from_geodetic {enu_ns:.1} ns ({enu_r:.2}x of ecef_from_geodetic)"
    );
}
