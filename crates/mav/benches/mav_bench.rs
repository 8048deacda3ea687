//! Throughput of the `.tlog` reader, the full ingest and the frame pairing on a `.tlog`
//! (used by scripts/bench/mav_bench.py, which runs pymavlink on the same file beside it).
//!
//! usage: mav_bench TLOG RIG_TOML FRAMES_CSV LAT,LON,H
//! Prints one JSON line.

use std::path::Path;
use std::time::Instant;

use mapdelta_geom::geodesy::Geodetic;
use mapdelta_mav::ingest::{read_frames_csv, IngestConfig, TelemetryState};
use mapdelta_mav::tlog::{TlogReader, TlogReaderConfig};
use mapdelta_mav::RigConfig;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, tlog, rig, frames, origin] = args.as_slice() else {
        return Err("usage: mav_bench TLOG RIG_TOML FRAMES_CSV LAT,LON,H".into());
    };
    let o: Vec<f64> = origin
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let [lat_deg, lon_deg, h_ellipsoid_m] = o.as_slice() else {
        return Err("origin must be LAT,LON,H".into());
    };
    let origin = Geodetic {
        lat_deg: *lat_deg,
        lon_deg: *lon_deg,
        h_ellipsoid_m: *h_ellipsoid_m,
    };
    let bytes = std::fs::read(tlog)?;
    let rig = RigConfig::from_file(Path::new(rig))?;
    let rows = read_frames_csv(Path::new(frames))?;

    // 1. Read + CRC + decode only (best of 3).
    let mut read_s = f64::INFINITY;
    let mut n = 0u64;
    for _ in 0..3 {
        let t = Instant::now();
        let mut r = TlogReader::with_name(
            bytes.as_slice(),
            Path::new(tlog),
            TlogReaderConfig::default(),
        );
        n = r.by_ref().filter(|m| m.is_ok()).count() as u64;
        read_s = read_s.min(t.elapsed().as_secs_f64());
    }
    // 2. Read + full ingest (clock, pose buffer, triggers).
    let mut ingest_s = f64::INFINITY;
    let mut state = TelemetryState::new(IngestConfig::default(), origin);
    for _ in 0..3 {
        let t = Instant::now();
        state = TelemetryState::new(IngestConfig::default(), origin);
        let r = TlogReader::with_name(
            bytes.as_slice(),
            Path::new(tlog),
            TlogReaderConfig::default(),
        );
        for m in r.flatten() {
            state.handle(&m);
        }
        ingest_s = ingest_s.min(t.elapsed().as_secs_f64());
    }
    // 3. Pairing (repeated over the frames).
    let reps = 2000;
    let t = Instant::now();
    let mut paired = 0u64;
    for _ in 0..reps {
        for row in &rows {
            paired += u64::from(state.pair_frame(row.seq, row.time_usec, &rig).is_ok());
        }
    }
    let pair_s = t.elapsed().as_secs_f64();
    println!(
        "{{\"messages\": {n}, \"bytes\": {}, \"read_s\": {read_s:.6}, \"read_msgs_per_s\": {:.0}, \"ingest_s\": {ingest_s:.6}, \"ingest_msgs_per_s\": {:.0}, \"pairings\": {paired}, \"pair_us_each\": {:.3}}}",
        bytes.len(),
        n as f64 / read_s,
        n as f64 / ingest_s,
        pair_s * 1e6 / (reps as f64 * rows.len() as f64)
    );
    Ok(())
}
