//! Peak memory of opening a map and running one frustum query, next to the file size:
//! `map_rss FILE [mmap|read]` (built by
//! `cargo bench --no-run -p mapdelta-map --bench map_rss`).
//!
//! `mmap` (default) opens with `Map::open`; `read` is the peer that reads the whole file into
//! memory first. The query touches the positions and descriptors of every returned point (as
//! projection and matching would). Prints one JSON line; memory from /proc/self/status.

use std::path::PathBuf;
use std::time::Instant;

use mapdelta_map::{AlignedBytes, Frustum, Map};
use nalgebra::{UnitQuaternion, Vector3};

fn status_kib(field: &str) -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(field))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

/// A frustum looking north-east over the synthetic block from 30 m up, 60 x 40 degrees,
/// 1..150 m (the same as the criterion bench).
fn city_frustum() -> Frustum {
    let fwd = Vector3::new(1.0, 1.0, -0.8).normalize();
    let right = fwd.cross(&Vector3::z()).normalize();
    let down = fwd.cross(&right);
    let m = nalgebra::Matrix3::from_rows(&[right.transpose(), down.transpose(), fwd.transpose()]);
    let rot = UnitQuaternion::from_matrix(&m);
    let t = -(rot * Vector3::new(-50.0, -50.0, 30.0));
    let (tx, ty) = (30f64.to_radians().tan(), 20f64.to_radians().tan());
    match Frustum::from_tan_bounds(&rot, &t, [-tx, tx], [-ty, ty], 1.0, 150.0) {
        Ok(f) => f,
        Err(e) => panic!("{e}"),
    }
}

fn query<D: AsRef<[u8]>>(map: &Map<D>) -> (u64, u64, f64) {
    let f = city_frustum();
    let mut points = 0u64;
    let mut checksum = 0u64;
    let mut inside = 0.0;
    for r in map.query_frustum(&f) {
        for i in r.start as usize..r.end as usize {
            let p = map.positions_enu_m()[i];
            let v = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            if f.contains_point_enu(&v) {
                inside += 1.0;
                checksum += u64::from(map.descriptors()[i][0]);
            }
            points += 1;
        }
    }
    (points, checksum, inside)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = PathBuf::from(args.next().ok_or("usage: map_rss FILE [mmap|read]")?);
    let mode = args.next().unwrap_or_else(|| "mmap".to_string());
    let file_len = std::fs::metadata(&path)?.len();
    let hwm_start = status_kib("VmHWM:");
    let t = Instant::now();
    let (open_us, points, inside, checksum) = if mode == "read" {
        let map = Map::from_bytes(AlignedBytes::read_file(&path)?)?;
        let open_us = t.elapsed().as_secs_f64() * 1e6;
        let (p, c, i) = query(&map);
        (open_us, p, i, c)
    } else {
        let map = Map::open(&path)?;
        let open_us = t.elapsed().as_secs_f64() * 1e6;
        let (p, c, i) = query(&map);
        (open_us, p, i, c)
    };
    println!(
        "{{\"file\":\"{}\",\"mode\":\"{mode}\",\"file_bytes\":{file_len},\"open_us\":{open_us:.1},\"query_points\":{points},\"inside\":{inside},\"checksum\":{checksum},\"vm_hwm_start_kib\":{hwm_start},\"vm_hwm_kib\":{},\"file_kib\":{}}}",
        path.display(),
        status_kib("VmHWM:"),
        file_len / 1024
    );
    Ok(())
}
