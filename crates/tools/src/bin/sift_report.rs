//! Prints how our SIFT features compare with COLMAP's on the chimney fixture.
//!
//! `cargo run --release -p mapdelta-tools --bin sift_report -- [--grey-dir DIR] [--threads N]`
//!
//! `--grey-dir DIR` reads `DIR/<image>.pgm` (binary P5) instead of decoding the JPEG, e.g. a
//! decode made like COLMAP's (see `scripts/vectors/sift_decode_like_colmap.py`).

#[path = "../../../sift/tests/support/compare.rs"]
mod compare;

use std::path::{Path, PathBuf};
use std::time::Instant;

use mapdelta_sift::{Extractor, GreyImage, SiftOptions};

fn read_pgm(path: &Path) -> Result<GreyImage, String> {
    let b = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut fields = Vec::new();
    let mut i = 0;
    while fields.len() < 4 && i < b.len() {
        while i < b.len() && b[i].is_ascii_whitespace() {
            i += 1;
        }
        let s = i;
        while i < b.len() && !b[i].is_ascii_whitespace() {
            i += 1;
        }
        fields.push(String::from_utf8_lossy(&b[s..i]).to_string());
    }
    if fields.len() < 4 || fields[0] != "P5" {
        return Err(format!("{}: not a binary PGM", path.display()));
    }
    let w: usize = fields[1].parse().map_err(|e| format!("{e}"))?;
    let h: usize = fields[2].parse().map_err(|e| format!("{e}"))?;
    let data = b.get(i + 1..i + 1 + w * h).ok_or("short PGM")?.to_vec();
    GreyImage::new(w, h, data).map_err(|e| e.to_string())
}

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut grey_dir: Option<PathBuf> = None;
    let mut threads = 1;
    let mut i = 0;
    while i < args.len() {
        match args[i].as_str() {
            "--grey-dir" => {
                grey_dir = args.get(i + 1).map(PathBuf::from);
                i += 1;
            }
            "--threads" => {
                threads = args.get(i + 1).and_then(|v| v.parse().ok()).unwrap_or(1);
                i += 1;
            }
            other => return Err(format!("unknown argument {other}")),
        }
        i += 1;
    }
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/chimney");
    let db = rusqlite::Connection::open_with_flags(
        fx.join("map/database.db"),
        rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY,
    )
    .map_err(|e| e.to_string())?;
    let poses = compare::read_poses(&fx.join("map/sparse_txt/images.txt"))?;
    let opts = SiftOptions {
        num_threads: threads,
        ..SiftOptions::colmap_with_max_features(1536)
    };
    let mut ex = Extractor::new(opts).map_err(|e| e.to_string())?;
    let names = [
        "map_0000.jpg",
        "map_0016.jpg",
        "map_0033.jpg",
        "map_0049.jpg",
    ];
    println!("image         ours colmap kp_agree pos_agree ident  d_med  d_p95 d_noncorr same_img");
    let mut sums = [0f64; 3];
    let mut cross = (0usize, 0usize);
    for name in names {
        let img = match &grey_dir {
            Some(d) => read_pgm(&d.join(name.replace(".jpg", ".pgm")))?,
            None => {
                GreyImage::open(&fx.join("map/images").join(name)).map_err(|e| e.to_string())?
            }
        };
        let t = Instant::now();
        let ours = ex.extract(&img).map_err(|e| e.to_string())?;
        let dt = t.elapsed();
        let col = compare::colmap_features(&db, name)?;
        let a = compare::agreement(&ours, &col);
        println!(
            "{name} {:6} {:6} {:8.3} {:9.3} {:5.3} {:6.1} {:6.1} {:9.1} {:8.3}   ({:.0} ms)",
            a.ours,
            a.colmap,
            a.keypoint_agreement,
            a.position_agreement,
            a.identical_descriptors,
            a.desc_median,
            a.desc_p95,
            a.desc_noncorr_median,
            a.same_image_matchability,
            dt.as_secs_f64() * 1e3
        );
        sums[0] += a.keypoint_agreement;
        sums[1] += a.same_image_matchability;
        sums[2] += a.position_agreement;
        let (Some(pa), true) = (poses.get(name), true) else {
            continue;
        };
        for nb in compare::neighbours(&poses, name, 2) {
            let Some(pb) = poses.get(&nb) else { continue };
            let colb = compare::colmap_features(&db, &nb)?;
            let cam = compare::SimpleRadial::CHIMNEY;
            let (n_ours, v_ours) = compare::verified_matches(&ours, &colb, pa, pb, &cam, 4.0);
            let (n_col, v_col) = compare::verified_matches(&col, &colb, pa, pb, &cam, 4.0);
            println!(
                "   cross {name} -> {nb}: ours-vs-colmap {v_ours}/{n_ours} verified, colmap-vs-colmap {v_col}/{n_col} verified, ratio {:.3}",
                v_ours as f64 / v_col.max(1) as f64
            );
            cross.0 += v_ours;
            cross.1 += v_col;
        }
    }
    let n = names.len() as f64;
    println!(
        "mean keypoint agreement {:.3}, position agreement {:.3}, same-image matchability {:.3}, cross-view verified ratio {:.3} ({}/{})",
        sums[0] / n,
        sums[2] / n,
        sums[1] / n,
        cross.0 as f64 / cross.1.max(1) as f64,
        cross.0,
        cross.1
    );
    Ok(())
}
