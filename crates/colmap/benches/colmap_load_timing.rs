//! Times loading a COLMAP model (TXT and BIN) and its database's track descriptors.
//!
//! `colmap_load_timing MAP_DIR [REPEATS]` (built by `cargo bench --no-run -p mapdelta-colmap
//! --bench colmap_load_timing`)
//! where `MAP_DIR` holds `sparse/`, `sparse_txt/` and `database.db` (the chimney fixture
//! layout). Prints one JSON object per line: `{"step": .., "best_s": .., "items": ..}`, the
//! best of `REPEATS` (default 5) runs. `scripts/bench/gen_colmap_bench.py` runs it side by side with
//! a Python peer.

use std::path::PathBuf;
use std::time::Instant;

use mapdelta_colmap::{read_binary_model, read_text_model, ColmapError, Database};

fn best<T>(
    repeats: usize,
    mut f: impl FnMut() -> Result<T, ColmapError>,
) -> Result<(f64, T), ColmapError> {
    let mut best_s = f64::INFINITY;
    let mut last = None;
    for _ in 0..repeats.max(1) {
        let t0 = Instant::now();
        let v = f()?;
        best_s = best_s.min(t0.elapsed().as_secs_f64());
        last = Some(v);
    }
    match last {
        Some(v) => Ok((best_s, v)),
        None => unreachable!("repeats >= 1"),
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(
        args.next()
            .ok_or("usage: colmap_load_timing MAP_DIR [REPEATS]")?,
    );
    let repeats: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(5);

    let (t_txt, txt) = best(repeats, || read_text_model(&dir.join("sparse_txt")))?;
    println!(
        r#"{{"step": "read_text_model", "best_s": {t_txt:.6}, "items": {}}}"#,
        txt.points3d.len()
    );
    let (t_bin, bin) = best(repeats, || read_binary_model(&dir.join("sparse")))?;
    println!(
        r#"{{"step": "read_binary_model", "best_s": {t_bin:.6}, "items": {}}}"#,
        bin.points3d.len()
    );
    if txt != bin {
        return Err("TXT and BIN models differ".into());
    }
    let (t_db, td) = best(repeats, || {
        Database::open(&dir.join("database.db"))?.track_descriptors(&bin)
    })?;
    println!(
        r#"{{"step": "track_descriptors", "best_s": {t_db:.6}, "items": {}}}"#,
        td.all().len()
    );
    Ok(())
}
