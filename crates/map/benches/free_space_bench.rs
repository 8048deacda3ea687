//! Builds a map with a free-space map from a COLMAP model and times it and its queries:
//! `BIN SPARSE DATABASE LAT,LON,H [VOXEL_M]`, BIN built by
//! `cargo bench --no-run -p mapdelta-map --bench free_space_bench`.
//! Prints the build time of each stage, the section sizes with and without free space, and
//! the cost of `occupancy_at` and `segment_occupancy` on random places near the map.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

use mapdelta_geom::geodesy::Geodetic;
use mapdelta_map::synth::SplitMix64;
use mapdelta_map::{FreeSpaceOptions, Map, Occupancy, WriteOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: free_space_bench SPARSE DATABASE LAT,LON,H [VOXEL_M]";
    let sparse = PathBuf::from(args.next().ok_or(usage)?);
    let db = PathBuf::from(args.next().ok_or(usage)?);
    let o: Vec<f64> = args
        .next()
        .ok_or(usage)?
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let [lat_deg, lon_deg, h_ellipsoid_m] = o[..] else {
        return Err(usage.into());
    };
    let voxel: f64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(0.1);
    let origin = Geodetic {
        lat_deg,
        lon_deg,
        h_ellipsoid_m,
    };
    let t = Instant::now();
    let (input, obs) = mapdelta_map::build::build_from_colmap_with_observations(
        &sparse,
        &db,
        origin,
        &mut |_, _, _| {},
    )?;
    let read_s = t.elapsed().as_secs_f64();
    let opts = WriteOptions {
        free_space: FreeSpaceOptions {
            voxel_size_m: voxel,
            surface_margin_m: None,
        },
        ..WriteOptions::default()
    };
    let (plain, _) = mapdelta_map::encode_map_to_bytes(&input, &opts)?;
    let t = Instant::now();
    let (bytes, summary) = mapdelta_map::encode_map_to_bytes_with_free_space(&input, &obs, &opts)?;
    let encode_s = t.elapsed().as_secs_f64();
    let map = Map::from_bytes(bytes)?;
    let t = Instant::now();
    map.verify()?;
    let verify_s = t.elapsed().as_secs_f64();
    let fs = map.free_space().ok_or("no free space")?;
    let st = fs.stats();
    println!(
        "{} points, {} rays; read model+db {read_s:.2} s, free space {:.3} s (encode total {encode_s:.3} s), verify {verify_s:.3} s",
        map.len(),
        st.ray_count,
        summary.free_space_seconds
    );
    println!(
        "file {} bytes without free space, {} with (+{}); free space {} voxels of {} m, grid {:?}: {} free, {} occupied, {} uncertain",
        plain.as_ref().len(),
        map.as_bytes().len(),
        map.as_bytes().len() - plain.as_ref().len(),
        st.voxel_count,
        st.voxel_size_m,
        st.dims,
        st.free_count,
        st.occupied_count,
        st.voxel_count - st.free_count - st.occupied_count
    );
    // Random places: map points moved up to 1 m (where a detector's points fall).
    let pts = map.positions_enu_m();
    let mut rng = SplitMix64::new(7);
    let queries: Vec<[f32; 3]> = (0..1_000_000)
        .map(|_| {
            let p = pts[(rng.next_u64() % pts.len() as u64) as usize];
            [0, 1, 2].map(|a| p[a] + rng.range(-1.0, 1.0) as f32)
        })
        .collect();
    let mut counts = [0usize; 3];
    let t = Instant::now();
    for q in &queries {
        match fs.occupancy_at(black_box(*q)) {
            Occupancy::Free => counts[0] += 1,
            Occupancy::Occupied => counts[1] += 1,
            Occupancy::Unknown => counts[2] += 1,
        }
    }
    let ns = t.elapsed().as_secs_f64() * 1e9 / queries.len() as f64;
    println!(
        "occupancy_at: {ns:.0} ns/query over {} queries (free {}, occupied {}, unknown {})",
        queries.len(),
        counts[0],
        counts[1],
        counts[2]
    );
    // Segments of 1 m from those places.
    let n_seg = 100_000;
    let mut acc = 0.0f32;
    let t = Instant::now();
    for w in queries[..n_seg + 1].windows(2) {
        let (a, b) = (w[0], w[1]);
        let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-6);
        let b = [0, 1, 2].map(|k| a[k] + d[k] / n);
        acc += fs.segment_occupancy(black_box(a), black_box(b)).free;
    }
    let us = t.elapsed().as_secs_f64() * 1e6 / n_seg as f64;
    println!(
        "segment_occupancy: {us:.2} us per 1 m segment (mean free fraction {:.3})",
        acc / n_seg as f32
    );
    Ok(())
}
