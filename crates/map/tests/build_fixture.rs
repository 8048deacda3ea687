//! Building maps from the real COLMAP fixtures, checked against independent computations.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use mapdelta_colmap::{Database, Reconstruction};
use mapdelta_geom::geodesy::Geodetic;
use mapdelta_map::build::{
    build_from_colmap, build_from_colmap_with_observations, build_map_input, default_database_path,
    BuildError, Descriptor,
};
use mapdelta_map::{
    encode_map_to_bytes, encode_map_to_bytes_with_free_space, Map, Occupancy, WriteOptions,
};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn small_dir() -> PathBuf {
    repo_root().join("tests/fixtures/colmap/chimney-small")
}

fn origin() -> Geodetic {
    Geodetic {
        lat_deg: 30.2862,
        lon_deg: -97.7365,
        h_ellipsoid_m: 180.0,
    }
}

/// Rotation matrix of a Hamilton (w, x, y, z) quaternion, written out (independent of geom).
fn rot_from_wxyz(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

fn brute_medoid(descs: &[[u8; 128]]) -> [u8; 128] {
    let mut best = (f64::INFINITY, 0);
    for (i, a) in descs.iter().enumerate() {
        let s: f64 = descs
            .iter()
            .map(|b| {
                let d2: i64 = a
                    .iter()
                    .zip(b)
                    .map(|(&x, &y)| (i64::from(x) - i64::from(y)).pow(2))
                    .sum();
                (d2 as f64).sqrt()
            })
            .sum();
        if s < best.0 {
            best = (s, i);
        }
    }
    descs[best.1]
}

/// Checks every point of a built map against the model and the database.
fn check_against_model<D: AsRef<[u8]>>(map: &Map<D>, recon: &Reconstruction, db: &Database) {
    assert_eq!(map.len(), recon.points3d.len());
    let tracks = db.track_descriptors(recon).unwrap();
    let centers: HashMap<u32, [f64; 3]> = recon
        .images
        .values()
        .map(|img| {
            let r = rot_from_wxyz(img.q_cam_from_world_wxyz);
            let t = img.t_cam_from_world_m;
            let c = [0, 1, 2].map(|j| -(r[0][j] * t[0] + r[1][j] * t[1] + r[2][j] * t[2]));
            (img.image_id, c)
        })
        .collect();
    for (k, &id) in map.point_ids().iter().enumerate() {
        let p = &recon.points3d[&id];
        let pos = map.positions_enu_m()[k];
        for a in 0..3 {
            assert_eq!(pos[a], p.xyz_world_m[a] as f32);
        }
        let descs = tracks.get(id).unwrap();
        assert_eq!(descs.len(), p.track.len());
        if descs.len() <= mapdelta_map::build::MEDOID_MAX_CANDIDATES {
            assert_eq!(map.descriptors()[k], brute_medoid(descs), "point {id}");
        }
        let v = map.visibility()[k];
        assert_eq!(usize::from(v.track_len), p.track.len());
        assert_eq!(v.reproj_error_px, p.error_px as f32);
        let dirs: Vec<[f64; 3]> = p
            .track
            .iter()
            .map(|t| {
                let c = centers[&t.image_id];
                let d = [0, 1, 2].map(|a| c[a] - p.xyz_world_m[a]);
                let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                d.map(|x| x / n)
            })
            .collect();
        let dists: Vec<f64> = p
            .track
            .iter()
            .map(|t| {
                let c = centers[&t.image_id];
                ((c[0] - p.xyz_world_m[0]).powi(2)
                    + (c[1] - p.xyz_world_m[1]).powi(2)
                    + (c[2] - p.xyz_world_m[2]).powi(2))
                .sqrt()
            })
            .collect();
        let mut mean = [0.0; 3];
        for d in &dirs {
            for a in 0..3 {
                mean[a] += d[a];
            }
        }
        let n = (mean[0] * mean[0] + mean[1] * mean[1] + mean[2] * mean[2]).sqrt();
        let mean = mean.map(|x| x / n);
        for a in 0..3 {
            assert!(
                (f64::from(v.mean_view_dir_enu[a]) - mean[a]).abs() < 1e-5,
                "point {id}"
            );
        }
        let cos_max = dirs
            .iter()
            .map(|d| d[0] * mean[0] + d[1] * mean[1] + d[2] * mean[2])
            .fold(1.0, f64::min);
        assert!(
            (f64::from(v.cos_max_view_angle) - cos_max).abs() < 1e-5,
            "point {id}"
        );
        let dmin = dists.iter().copied().fold(f64::INFINITY, f64::min);
        let dmax = dists.iter().copied().fold(0.0, f64::max);
        assert!((f64::from(v.min_distance_m) - dmin).abs() < 1e-4);
        assert!((f64::from(v.max_distance_m) - dmax).abs() < 1e-4);
        // Every observing camera lies inside the stored cone and distance range.
        for (d, dist) in dirs.iter().zip(&dists) {
            let c = d[0] * f64::from(v.mean_view_dir_enu[0])
                + d[1] * f64::from(v.mean_view_dir_enu[1])
                + d[2] * f64::from(v.mean_view_dir_enu[2]);
            assert!(c >= f64::from(v.cos_max_view_angle) - 1e-5);
            assert!(
                *dist >= f64::from(v.min_distance_m) - 1e-3
                    && *dist <= f64::from(v.max_distance_m) + 1e-3
            );
        }
    }
}

#[test]
fn bundled_small_fixture_builds_and_matches_the_model() {
    let sparse = small_dir().join("sparse");
    let db_path = default_database_path(&sparse).unwrap();
    assert_eq!(
        db_path.canonicalize().unwrap(),
        small_dir().join("database.db").canonicalize().unwrap()
    );
    let input = build_from_colmap(&sparse, &db_path, origin(), &mut |_, _, _| {}).unwrap();
    let (bytes, _) = encode_map_to_bytes(&input, &WriteOptions::default()).unwrap();
    let map = Map::from_bytes(bytes).unwrap();
    map.verify().unwrap();
    assert_eq!(map.len(), 2410);
    assert_eq!(map.cameras().len(), 1);
    let recon = mapdelta_colmap::read_model(&sparse).unwrap();
    let db = Database::open(&db_path).unwrap();
    check_against_model(&map, &recon, &db);
}

#[test]
fn bundled_small_fixture_observations_and_free_space() {
    let sparse = small_dir().join("sparse");
    let db_path = small_dir().join("database.db");
    let (input, obs) =
        build_from_colmap_with_observations(&sparse, &db_path, origin(), &mut |_, _, _| {})
            .unwrap();
    let recon = mapdelta_colmap::read_model(&sparse).unwrap();
    // Aligned with the input's points; cameras are the images by id, centres -R^T t.
    assert_eq!(obs.point_count(), input.positions_enu_m.len());
    let images: Vec<_> = recon.images.values().collect();
    assert_eq!(obs.camera_centers_enu_m.len(), images.len());
    for (img, c) in images.iter().zip(&obs.camera_centers_enu_m) {
        let r = rot_from_wxyz(img.q_cam_from_world_wxyz);
        let t = img.t_cam_from_world_m;
        for j in 0..3 {
            let e = -(r[0][j] * t[0] + r[1][j] * t[1] + r[2][j] * t[2]);
            assert!((c[j] - e).abs() < 1e-9);
        }
    }
    for (i, p) in recon.points3d.values().enumerate() {
        assert_eq!(input.point_ids[i], p.point3d_id);
        let mut want: Vec<u32> = p.track.iter().map(|t| t.image_id).collect();
        want.sort_unstable();
        want.dedup();
        let got: Vec<u32> = obs
            .track(i)
            .iter()
            .map(|&c| images[c as usize].image_id)
            .collect();
        assert_eq!(got, want);
    }
    let (bytes, summary) =
        encode_map_to_bytes_with_free_space(&input, &obs, &WriteOptions::default()).unwrap();
    let map = Map::from_bytes(bytes).unwrap();
    map.verify().unwrap();
    let fs = map.free_space().unwrap();
    assert_eq!(Some(fs.stats()), summary.free_space);
    // Map points lie on surfaces: most of their voxels are Occupied. Midway along a ray
    // between a camera and a point it saw, space is mostly Free.
    let pts = &input.positions_enu_m;
    let occupied = pts
        .iter()
        .filter(|p| fs.occupancy_at(**p) == Occupancy::Occupied)
        .count();
    let (mut free, mut rays) = (0usize, 0usize);
    for (i, p) in pts.iter().enumerate() {
        for &c in obs.track(i) {
            let c = obs.camera_centers_enu_m[c as usize];
            let mid = [0, 1, 2].map(|a| ((c[a] + f64::from(p[a])) / 2.0) as f32);
            rays += 1;
            free += usize::from(fs.occupancy_at(mid) == Occupancy::Free);
        }
    }
    let (occ_frac, free_frac) = (
        occupied as f64 / pts.len() as f64,
        free as f64 / rays as f64,
    );
    eprintln!("occupied point voxels {occ_frac:.3}, free ray midpoints {free_frac:.3}");
    assert!(occ_frac > 0.9, "{occ_frac}");
    assert!(free_frac > 0.85, "{free_frac}");
}

#[test]
fn missing_keypoint_and_missing_image_are_errors() {
    let sparse = small_dir().join("sparse");
    let recon = mapdelta_colmap::read_model(&sparse).unwrap();
    let db = Database::open(&small_dir().join("database.db")).unwrap();
    let descs = |id: u32| db.descriptors(id).map(|d| d.data);
    let mut bad = recon.clone();
    let (&pid, p) = bad.points3d.iter_mut().next().unwrap();
    p.track[0].point2d_idx = 1_000_000;
    match build_map_input(&bad, origin(), descs, &mut |_, _, _| {}) {
        Err(BuildError::MissingKeypoint {
            point3d_id,
            point2d_idx: 1_000_000,
            ..
        }) => assert_eq!(point3d_id, pid),
        other => panic!("{other:?}"),
    }
    let mut bad = recon.clone();
    bad.points3d.values_mut().nth(3).unwrap().track[1].image_id = 9999;
    assert!(matches!(
        build_map_input(&bad, origin(), descs, &mut |_, _, _| {}),
        Err(BuildError::MissingImage { image_id: 9999, .. })
    ));
    let mut bad = recon.clone();
    bad.points3d.values_mut().nth(5).unwrap().track.clear();
    assert!(matches!(
        build_map_input(&bad, origin(), descs, &mut |_, _, _| {}),
        Err(BuildError::EmptyTrack { .. })
    ));
    // A database that does not belong to the model.
    let failing =
        |_: u32| -> Result<Vec<Descriptor>, std::io::Error> { Err(std::io::Error::other("boom")) };
    assert!(matches!(
        build_map_input(&recon, origin(), failing, &mut |_, _, _| {}),
        Err(BuildError::Descriptors { .. })
    ));
    assert!(matches!(
        build_from_colmap(
            &small_dir().join("nope"),
            &small_dir().join("database.db"),
            origin(),
            &mut |_, _, _| {}
        ),
        Err(BuildError::Colmap(_))
    ));
    assert!(matches!(
        default_database_path(&small_dir().join("sparse/x/y")),
        Err(BuildError::NoDatabase { .. })
    ));
}

#[test]
fn full_chimney_fixture_txt_and_bin_build_identical_maps() {
    let dir = mapdelta_testdata::require_shared!("fixtures/chimney/map");
    let mut stages = Vec::new();
    let input = build_from_colmap(
        &dir.join("sparse"),
        &dir.join("database.db"),
        origin(),
        &mut |s, d, t| stages.push((s, d, t)),
    )
    .unwrap();
    assert!(stages.last().is_some_and(|&(_, d, t)| d == t));
    let (bytes, _) = encode_map_to_bytes(&input, &WriteOptions::default()).unwrap();
    let input_txt = build_from_colmap(
        &dir.join("sparse_txt"),
        &dir.join("database.db"),
        origin(),
        &mut |_, _, _| {},
    )
    .unwrap();
    let (bytes_txt, _) = encode_map_to_bytes(&input_txt, &WriteOptions::default()).unwrap();
    assert!(
        bytes.as_ref() == bytes_txt.as_ref(),
        "TXT and BIN models must give the same map file"
    );
    let map = Map::from_bytes(bytes).unwrap();
    map.verify().unwrap();
    assert_eq!(map.len(), 11347);
    let recon = mapdelta_colmap::read_model(&dir.join("sparse")).unwrap();
    let db = Database::open(&dir.join("database.db")).unwrap();
    check_against_model(&map, &recon, &db);
    let total_track: u64 = map
        .visibility()
        .iter()
        .map(|v| u64::from(v.track_len))
        .sum();
    assert_eq!(total_track, 78967, "observations (fixture README)");
}
