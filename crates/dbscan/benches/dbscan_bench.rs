//! Bench binary for `scripts/bench/bench_dbscan.py`: reads points (little-endian f32 x, y pairs) from a
//! file, clusters them `--reps` times, prints the median and minimum wall time per run and writes
//! the labels (little-endian i32) next to the input for the script to compare with scikit-learn.
//!
//! Usage: dbscan_bench POINTS.f32 EPS MIN_POINTS REPS LABELS_OUT.i32

use mapdelta_dbscan::{Clustering, Dbscan, DbscanParams};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 6 {
        return Err("usage: dbscan_bench POINTS.f32 EPS MIN_POINTS REPS LABELS_OUT.i32".into());
    }
    let bytes = std::fs::read(&args[1])?;
    let points: Vec<[f32; 2]> = bytes
        .chunks_exact(8)
        .map(|c| {
            [
                f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
                f32::from_le_bytes([c[4], c[5], c[6], c[7]]),
            ]
        })
        .collect();
    let params = DbscanParams {
        eps: args[2].parse()?,
        min_points: args[3].parse()?,
    };
    let reps: usize = args[4].parse()?;
    let mut runner = Dbscan::new();
    let mut out = Clustering::default();
    runner.run(&points, &params, &mut out)?; // warm-up: scratch buffers sized
    let mut times_us = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        runner.run(&points, &params, &mut out)?;
        times_us.push(t.elapsed().as_secs_f64() * 1e6);
    }
    times_us.sort_by(f64::total_cmp);
    let median = times_us.get(reps / 2).copied().unwrap_or(f64::NAN);
    let min = times_us.first().copied().unwrap_or(f64::NAN);
    let labels: Vec<u8> = out.labels.iter().flat_map(|l| l.to_le_bytes()).collect();
    std::fs::write(&args[5], labels)?;
    println!(
        "n={} clusters={} median_us={median:.1} min_us={min:.1}",
        points.len(),
        out.num_clusters
    );
    Ok(())
}
