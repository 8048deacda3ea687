//! Writes the seed corpora of the fuzz harnesses (`fuzz/corpus/<target>/`): small valid inputs
//! of every format, made with the project's own writers, so the fuzzer starts from inputs
//! that pass every check. Run from the repository root:
//! `cargo run -p mapdelta-tools --bin make_fuzz_seeds [OUT_DIR]` (default `fuzz/corpus`).
//! The seeds are committed; re-run after a format change.

use std::io::Cursor;
use std::path::{Path, PathBuf};

/// A boxed error is enough for a development bin.
type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

const CAMERAS_TXT: &str = "# Camera list\n1 SIMPLE_RADIAL 1280 720 1000 640 360 0.01\n";
const IMAGES_TXT: &str = "# Image list\n\
1 1 0 0 0 0 0 0 1 a.jpg\n\
100.5 200.5 1 300.5 400.5 -1\n\
2 0.9998 0 0.02 0 1 0 0 1 b.jpg\n\
110.5 210.5 1\n";
const POINTS3D_TXT: &str = "# 3D point list\n1 0.5 0.2 5.0 128 128 128 0.5 1 0 2 0\n";
const FRAMES_CSV: &str = "seq,time_usec,filename\n\
0,1717254601936598,frames/0000.jpg\n\
1,1717254604236598,frames/0001.jpg\n\
2,1717254606536598,frames/0002.jpg\n";

fn write(dir: &Path, name: &str, bytes: &[u8]) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join(name), bytes)?;
    println!("{} ({} bytes)", dir.join(name).display(), bytes.len());
    Ok(())
}

fn encoded(img: image::DynamicImage, format: image::ImageFormat) -> Result<Vec<u8>> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, format)?;
    Ok(out.into_inner())
}

fn database(path: &Path) -> Result<()> {
    let _ = std::fs::remove_file(path);
    let db = rusqlite::Connection::open(path)?;
    db.execute_batch(
        "CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, model INTEGER NOT NULL,
           width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB, prior_focal_length INTEGER NOT NULL);
         CREATE TABLE images (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, name TEXT NOT NULL UNIQUE,
           camera_id INTEGER NOT NULL);
         CREATE TABLE keypoints (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB);
         CREATE TABLE descriptors (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB);",
    )?;
    let params: Vec<u8> = [1000.0f64, 640.0, 360.0, 0.01]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    db.execute(
        "INSERT INTO cameras VALUES (1, 2, 1280, 720, ?1, 0)",
        [params],
    )?;
    for (id, name) in [(1, "a.jpg"), (2, "b.jpg")] {
        db.execute(
            "INSERT INTO images VALUES (?1, ?2, 1)",
            rusqlite::params![id, name],
        )?;
        let kp: Vec<u8> = [
            100.5f32, 200.5, 2.0, 0.0, 0.0, 2.0, 300.5, 400.5, 3.0, 0.0, 0.0, 3.0,
        ]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
        db.execute(
            "INSERT INTO keypoints VALUES (?1, 2, 6, ?2)",
            rusqlite::params![id, kp],
        )?;
        let desc: Vec<u8> = (0..256).map(|k| (k * 7 + id * 13) as u8).collect();
        db.execute(
            "INSERT INTO descriptors VALUES (?1, 2, 128, ?2)",
            rusqlite::params![id, desc],
        )?;
    }
    Ok(())
}

fn main() -> Result<()> {
    let out = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("fuzz/corpus"));
    let root = mapdelta_tools::repo_root();

    let input = mapdelta_map::synth::synthetic_map_input(40, 1);
    let (bytes, _) =
        mapdelta_map::encode_map_to_bytes(&input, &mapdelta_map::WriteOptions::default())?;
    write(&out.join("map"), "synth40.mdm", bytes.as_ref())?;

    let mut text = Vec::new();
    for (i, part) in [CAMERAS_TXT, IMAGES_TXT, POINTS3D_TXT].iter().enumerate() {
        if i > 0 {
            text.push(0xFF);
        }
        text.extend_from_slice(part.as_bytes());
    }
    write(&out.join("colmap_text"), "two_images.txt", &text)?;

    let model = mapdelta_colmap::parse_text_model(CAMERAS_TXT, IMAGES_TXT, POINTS3D_TXT)?;
    let bin = mapdelta_colmap::binary::encode_binary_model(&model)?;
    let mut packed = Vec::new();
    for part in [&bin.cameras, &bin.images] {
        packed.extend_from_slice(&(part.len() as u32).to_le_bytes());
        packed.extend_from_slice(part);
    }
    packed.extend_from_slice(&bin.points3d);
    write(&out.join("colmap_bin"), "two_images.bin", &packed)?;

    let db_dir = out.join("colmap_db");
    std::fs::create_dir_all(&db_dir)?;
    database(&db_dir.join("two_images.db"))?;
    println!("{}", db_dir.join("two_images.db").display());

    let tlog = std::fs::read(root.join("tests/fixtures/mav/pymavlink_mixed.tlog"))?;
    write(&out.join("tlog_ingest"), "pymavlink_mixed.tlog", &tlog)?;
    let flight = root.join("../shared/fixtures/chimney/flights/change/flight.tlog");
    if let Ok(bytes) = std::fs::read(&flight) {
        // The first 16 KiB of a real PX4 flight log (the records up to there).
        write(
            &out.join("tlog_ingest"),
            "chimney_change_head.tlog",
            &bytes[..bytes.len().min(16 << 10)],
        )?;
    }

    let rig = std::fs::read(root.join("config/rig.toml"))?;
    write(&out.join("rig_config"), "rig.toml", &rig)?;
    write(&out.join("frames_csv"), "frames.csv", FRAMES_CSV.as_bytes())?;
    let service = std::fs::read(root.join("config/mapdelta.toml"))?;
    write(&out.join("service_config"), "mapdelta.toml", &service)?;
    write(
        &out.join("service_config"),
        "env_override.toml",
        b"MAPDELTA_MAVLINK__URL=udpin://0.0.0.0:14550\n[pipeline]\ncompute_workers = 2\n[camera]\nsource = \"dir:/run/mapdelta/frames\"\n",
    )?;

    let rgb = image::RgbImage::from_fn(16, 12, |x, y| {
        image::Rgb([(x * 16) as u8, (y * 20) as u8, 90])
    });
    let img = image::DynamicImage::ImageRgb8(rgb);
    write(
        &out.join("image"),
        "16x12.jpg",
        &encoded(img.clone(), image::ImageFormat::Jpeg)?,
    )?;
    write(
        &out.join("image"),
        "16x12.png",
        &encoded(img.clone(), image::ImageFormat::Png)?,
    )?;
    write(
        &out.join("image"),
        "16x12_grey.png",
        &encoded(
            image::DynamicImage::ImageLuma8(img.to_luma8()),
            image::ImageFormat::Png,
        )?,
    )?;
    Ok(())
}
