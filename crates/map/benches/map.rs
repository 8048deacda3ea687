//! Map benchmarks, side by side (see docs/benchmarks.md, "## Map"):
//!
//! * `chimney/*`: building the chimney map from COLMAP BIN + database.db vs just parsing the
//!   COLMAP TXT files, and opening the built map.
//! * `open/*`: `Map::open` (mmap + O(1) validation) of synthetic maps of 50k, 1M and 10M points
//!   (generated once into `$MAPDELTA_BENCH_DIR`, default `/tmp/mapdelta-bench`; sizes from
//!   `$MAPDELTA_BENCH_SIZES`, default `50000,1000000,10000000`), next to `verify_checksums`
//!   (reads every byte) as the O(size) peer, and `verify` (checksums, index, visibility, free
//!   space: what `replay` runs before its first frame).
//! * `query/*`: one frustum query (ranges only) on the same maps.
//!
//! Run: `CARGO_TARGET_DIR=... cargo bench -p mapdelta-map --bench map`.
#![allow(clippy::unwrap_used, missing_docs)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use mapdelta_geom::geodesy::Geodetic;
use mapdelta_map::{Frustum, Map, WriteOptions};
use nalgebra::{UnitQuaternion, Vector3};

fn chimney_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/chimney/map")
}

fn bench_dir() -> PathBuf {
    std::env::var_os("MAPDELTA_BENCH_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/tmp/mapdelta-bench"))
}

fn sizes() -> Vec<usize> {
    std::env::var("MAPDELTA_BENCH_SIZES")
        .unwrap_or_else(|_| "50000,1000000,10000000".to_string())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect()
}

/// The synthetic map of `n` points, generated on first use.
pub fn ensure_map(n: usize) -> PathBuf {
    let dir = bench_dir();
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("synth_{n}.mdm"));
    if Map::open(&path).is_err() {
        eprintln!("generating {} ...", path.display());
        let input = mapdelta_map::synth::synthetic_map_input(n, 1);
        mapdelta_map::write_map_file(&input, &WriteOptions::default(), &path).unwrap();
    }
    path
}

fn origin() -> Geodetic {
    Geodetic {
        lat_deg: 30.2862,
        lon_deg: -97.7365,
        h_ellipsoid_m: 180.0,
    }
}

fn chimney(c: &mut Criterion) {
    let dir = chimney_dir();
    if !dir.join("database.db").exists() {
        eprintln!("skipping chimney benches: {} not found", dir.display());
        return;
    }
    let out = bench_dir().join("chimney.mdm");
    std::fs::create_dir_all(bench_dir()).unwrap();
    let mut g = c.benchmark_group("chimney");
    g.sample_size(10).measurement_time(Duration::from_secs(20));
    g.bench_function("parse_txt_model", |b| {
        b.iter(|| mapdelta_colmap::read_text_model(&dir.join("sparse_txt")).unwrap())
    });
    g.bench_function("build_map_from_bin_and_db", |b| {
        b.iter(|| {
            let input = mapdelta_map::build::build_from_colmap(
                &dir.join("sparse"),
                &dir.join("database.db"),
                origin(),
                &mut |_, _, _| {},
            )
            .unwrap();
            mapdelta_map::write_map_file(&input, &WriteOptions::default(), &out).unwrap()
        })
    });
    g.bench_function("build_map_from_txt_and_db", |b| {
        b.iter(|| {
            let input = mapdelta_map::build::build_from_colmap(
                &dir.join("sparse_txt"),
                &dir.join("database.db"),
                origin(),
                &mut |_, _, _| {},
            )
            .unwrap();
            mapdelta_map::write_map_file(&input, &WriteOptions::default(), &out).unwrap()
        })
    });
    g.bench_function("open_built_map", |b| {
        b.iter(|| Map::open(&out).unwrap().len())
    });
    g.finish();
}

/// A frustum looking north-east over the synthetic block from 30 m up, 60 x 40 degrees,
/// 1..150 m.
fn city_frustum() -> Frustum {
    // Camera axes in ENU: z forward (north-east, 30 degrees down), x right, y down.
    let fwd = Vector3::new(1.0, 1.0, -0.8).normalize();
    let right = fwd.cross(&Vector3::z()).normalize();
    let down = fwd.cross(&right);
    let m = nalgebra::Matrix3::from_rows(&[right.transpose(), down.transpose(), fwd.transpose()]);
    let rot = UnitQuaternion::from_matrix(&m);
    let center = Vector3::new(-50.0, -50.0, 30.0);
    let t = -(rot * center);
    let tx = 30f64.to_radians().tan();
    let ty = 20f64.to_radians().tan();
    Frustum::from_tan_bounds(&rot, &t, [-tx, tx], [-ty, ty], 1.0, 150.0).unwrap()
}

fn open_and_query(c: &mut Criterion) {
    let maps: Vec<(usize, PathBuf)> = sizes().into_iter().map(|n| (n, ensure_map(n))).collect();
    let mut g = c.benchmark_group("open");
    for (n, path) in &maps {
        g.bench_with_input(BenchmarkId::new("mmap_open_validate", n), path, |b, p| {
            b.iter(|| Map::open(p).unwrap().len())
        });
    }
    for (n, path) in &maps {
        let map = Map::open(path).unwrap();
        g.sample_size(10);
        g.bench_with_input(BenchmarkId::new("verify_checksums", n), &map, |b, m| {
            b.iter(|| m.verify_checksums().unwrap())
        });
        // What `replay` (and the service) runs before the first frame.
        g.bench_with_input(BenchmarkId::new("verify_whole", n), &map, |b, m| {
            b.iter(|| m.verify().unwrap())
        });
    }
    g.finish();
    let f = city_frustum();
    let mut g = c.benchmark_group("query");
    for (n, path) in &maps {
        let map = Map::open(path).unwrap();
        let returned: u64 = map
            .query_frustum(&f)
            .map(|r| u64::from(r.end - r.start))
            .sum();
        eprintln!("query on {n} points returns {returned} points");
        g.bench_with_input(BenchmarkId::new("frustum_ranges", n), &map, |b, m| {
            b.iter(|| m.query_frustum(&f).count())
        });
    }
    g.finish();
}

criterion_group!(benches, chimney, open_and_query);
criterion_main!(benches);
