//! Synthetic maps of any size (for benchmarks and tests), made without COLMAP.
//!
//! The scene is a 400 m x 400 m "city block": a ground plane and the walls and roofs of
//! random box buildings (5-60 m tall). Points lie on those surfaces; each is given a view cone
//! around the surface normal, a distance range and a SIFT-like random descriptor. Everything is
//! deterministic in the seed.

use mapdelta_geom::geodesy::Geodetic;

use crate::format::{CameraRecord, PointVisibility};
use crate::writer::MapInput;

/// SplitMix64: a tiny, fast, deterministic generator (good enough for test data).
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
}

/// Half the side of the synthetic block, metres.
const HALF_EXTENT_M: f64 = 200.0;
/// Number of buildings.
const BUILDINGS: usize = 60;

struct Building {
    center: [f64; 2],
    half: [f64; 2],
    height: f64,
}

/// The camera used for synthetic maps (the chimney fixture's SIMPLE_RADIAL 1280x720).
pub fn synthetic_camera() -> CameraRecord {
    CameraRecord {
        camera_id: 1,
        model_id: 2,
        width_px: 1280,
        height_px: 720,
        params: vec![1000.0, 641.3, 358.7, -0.035],
    }
}

/// A synthetic map of `n_points` points (see the module docs).
pub fn synthetic_map_input(n_points: usize, seed: u64) -> MapInput {
    let mut rng = SplitMix64::new(seed);
    let buildings: Vec<Building> = (0..BUILDINGS)
        .map(|_| Building {
            center: [
                rng.range(-HALF_EXTENT_M + 25.0, HALF_EXTENT_M - 25.0),
                rng.range(-HALF_EXTENT_M + 25.0, HALF_EXTENT_M - 25.0),
            ],
            half: [rng.range(5.0, 20.0), rng.range(5.0, 20.0)],
            height: rng.range(5.0, 60.0),
        })
        .collect();
    let mut positions = Vec::with_capacity(n_points);
    let mut descriptors = Vec::with_capacity(n_points);
    let mut visibility = Vec::with_capacity(n_points);
    let mut point_ids = Vec::with_capacity(n_points);
    for i in 0..n_points {
        let (p, normal) = if rng.unit() < 0.3 {
            (
                [
                    rng.range(-HALF_EXTENT_M, HALF_EXTENT_M),
                    rng.range(-HALF_EXTENT_M, HALF_EXTENT_M),
                    rng.range(-0.05, 0.05),
                ],
                [0.0, 0.0, 1.0],
            )
        } else {
            let b = &buildings[(rng.next_u64() % BUILDINGS as u64) as usize];
            let face = rng.next_u64() % 5;
            let u = rng.range(-1.0, 1.0);
            let z = rng.range(0.0, b.height);
            match face {
                0 => (
                    [b.center[0] + b.half[0], b.center[1] + u * b.half[1], z],
                    [1.0, 0.0, 0.0],
                ),
                1 => (
                    [b.center[0] - b.half[0], b.center[1] + u * b.half[1], z],
                    [-1.0, 0.0, 0.0],
                ),
                2 => (
                    [b.center[0] + u * b.half[0], b.center[1] + b.half[1], z],
                    [0.0, 1.0, 0.0],
                ),
                3 => (
                    [b.center[0] + u * b.half[0], b.center[1] - b.half[1], z],
                    [0.0, -1.0, 0.0],
                ),
                _ => (
                    [
                        b.center[0] + u * b.half[0],
                        b.center[1] + rng.range(-1.0, 1.0) * b.half[1],
                        b.height,
                    ],
                    [0.0, 0.0, 1.0],
                ),
            }
        };
        positions.push([p[0] as f32, p[1] as f32, p[2] as f32]);
        // View direction: the normal tilted by up to ~35 degrees.
        let mut d = [
            normal[0] + rng.range(-0.5, 0.5),
            normal[1] + rng.range(-0.5, 0.5),
            normal[2] + rng.range(-0.5, 0.5),
        ];
        let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-9);
        d = d.map(|v| v / norm);
        let dmin = rng.range(3.0, 40.0);
        visibility.push(PointVisibility {
            mean_view_dir_enu: [d[0] as f32, d[1] as f32, d[2] as f32],
            cos_max_view_angle: rng.range(0.7, 0.99) as f32,
            min_distance_m: dmin as f32,
            max_distance_m: (dmin * rng.range(1.0, 2.5)) as f32,
            reproj_error_px: rng.range(0.1, 1.5) as f32,
            track_len: 2 + (rng.next_u64() % 20) as u16,
            reserved: 0,
        });
        // SIFT-like: mostly small values with a few strong bins.
        let mut desc = [0u8; 128];
        let mut bits = 0u64;
        for (k, v) in desc.iter_mut().enumerate() {
            if k % 8 == 0 {
                bits = rng.next_u64();
            }
            let b = (bits >> ((k % 8) * 8)) as u8;
            *v = if b > 240 { 100 + (b - 240) * 8 } else { b / 6 };
        }
        descriptors.push(desc);
        point_ids.push(i as u64 + 1);
    }
    MapInput {
        origin: Geodetic {
            lat_deg: 30.2862,
            lon_deg: -97.7365,
            h_ellipsoid_m: 180.0,
        },
        cameras: vec![synthetic_camera()],
        positions_enu_m: positions,
        descriptors,
        visibility,
        point_ids,
    }
}
