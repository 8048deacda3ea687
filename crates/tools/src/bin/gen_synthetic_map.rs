//! Writes a synthetic city-block map of N points (for benchmarks):
//! `cargo run --release -p mapdelta-tools --bin gen_synthetic_map -- N OUT.mdm [SEED]`.
//! The same generator backs the hidden `mapdelta map synth` subcommand.

use std::path::PathBuf;
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: gen_synthetic_map N OUT.mdm [SEED]";
    let n: usize = args.next().ok_or(usage)?.parse()?;
    let out = PathBuf::from(args.next().ok_or(usage)?);
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1);
    let t = Instant::now();
    let input = mapdelta_map::synth::synthetic_map_input(n, seed);
    let gen_s = t.elapsed().as_secs_f64();
    let summary =
        mapdelta_map::write_map_file(&input, &mapdelta_map::WriteOptions::default(), &out)?;
    println!(
        "{}: {} points, {} voxels of {:.3} m, {} bytes (generate {:.2} s, write {:.2} s)",
        out.display(),
        summary.point_count,
        summary.voxel_count,
        summary.grid.voxel_size_m,
        summary.file_len,
        gen_s,
        t.elapsed().as_secs_f64() - gen_s
    );
    Ok(())
}
