//! Bad and hostile input: every reader must return a clear error (file + line / byte offset /
//! table + row), never panic, never allocate from an unchecked count. Needs no fixture.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::Path;

use mapdelta_colmap::{
    binary, encode_binary_model, encode_text_model, parse_binary_model, parse_text_model,
    read_binary_model, read_model, read_text_model, validate_reconstruction, write_binary_model,
    write_text_model, BinaryModel, Camera, ColmapError, Database, Image, Location, ModelError,
    Point2D, Point3D, Reconstruction, TrackElement,
};

fn kp(x: f64, y: f64, id: Option<u64>) -> Point2D {
    Point2D {
        xy_px: [x, y],
        point3d_id: id,
    }
}

/// Two cameras of different models, three images (one with a space in its name, one without
/// keypoints), three points.
fn small_model() -> Reconstruction {
    let mut r = Reconstruction::default();
    r.cameras.insert(
        1,
        Camera {
            camera_id: 1,
            model_id: 2,
            width_px: 1280,
            height_px: 720,
            params: vec![1000.0, 641.3, 358.7, -0.035],
        },
    );
    r.cameras.insert(
        7,
        Camera {
            camera_id: 7,
            model_id: 4,
            width_px: 640,
            height_px: 480,
            params: vec![500.0, 501.0, 320.5, 240.5, 0.01, -0.002, 1e-4, -3e-5],
        },
    );
    r.images.insert(
        3,
        Image {
            image_id: 3,
            q_cam_from_world_wxyz: [0.5, 0.5, -0.5, 0.5],
            t_cam_from_world_m: [0.1, -2.0, 4.25],
            camera_id: 1,
            name: "a.jpg".into(),
            points2d: vec![
                kp(10.5, 20.25, Some(100)),
                kp(1.0 / 3.0, 7.0, None),
                kp(600.0, 300.125, Some(200)),
                kp(5.0, 5.0, Some(300)),
            ],
        },
    );
    r.images.insert(
        5,
        Image {
            image_id: 5,
            q_cam_from_world_wxyz: [1.0, 0.0, 0.0, 0.0],
            t_cam_from_world_m: [0.0, 0.0, 1e-17],
            camera_id: 7,
            name: "dir/b c.jpg".into(),
            points2d: vec![
                kp(100.0, 200.0, Some(200)),
                kp(0.5, 0.5, None),
                kp(33.3, 44.4, Some(100)),
                kp(2.0, 3.0, Some(300)),
            ],
        },
    );
    r.images.insert(
        9,
        Image {
            image_id: 9,
            q_cam_from_world_wxyz: [0.0, 1.0, 0.0, 0.0],
            t_cam_from_world_m: [1.0, 2.0, 3.0],
            camera_id: 1,
            name: "c.jpg".into(),
            points2d: vec![],
        },
    );
    let te = |image_id, point2d_idx| TrackElement {
        image_id,
        point2d_idx,
    };
    r.points3d.insert(
        100,
        Point3D {
            point3d_id: 100,
            xyz_world_m: [1.0, 2.0, 3.0],
            rgb: [255, 0, 7],
            error_px: 0.25,
            track: vec![te(3, 0), te(5, 2)],
        },
    );
    r.points3d.insert(
        200,
        Point3D {
            point3d_id: 200,
            xyz_world_m: [-1.5, 0.0, 1e-9],
            rgb: [1, 2, 3],
            error_px: 1.5,
            track: vec![te(5, 0), te(3, 2)],
        },
    );
    r.points3d.insert(
        300,
        Point3D {
            point3d_id: 300,
            xyz_world_m: [0.1, 0.2, 0.3],
            rgb: [9, 9, 9],
            error_px: 0.0,
            track: vec![te(3, 3), te(5, 3)],
        },
    );
    r
}

fn small_bin() -> BinaryModel {
    encode_binary_model(&small_model()).unwrap()
}

fn parse(b: &BinaryModel) -> Result<Reconstruction, ColmapError> {
    parse_binary_model(&b.cameras, &b.images, &b.points3d)
}

#[test]
fn small_model_round_trips_through_bin_txt_and_disk() {
    let recon = small_model();
    validate_reconstruction(&recon).unwrap();
    assert!(parse(&small_bin()).unwrap() == recon);
    let t = encode_text_model(&recon).unwrap();
    assert!(parse_text_model(&t.cameras, &t.images, &t.points3d).unwrap() == recon);
    // Image 9 has no keypoints: its POINTS2D line is empty and must still be consumed.
    assert!(t.images.contains("c.jpg\n\n"), "{}", t.images);

    let dir = tempfile::tempdir().unwrap();
    write_binary_model(dir.path(), &recon).unwrap();
    write_text_model(dir.path(), &recon).unwrap();
    assert!(read_binary_model(dir.path()).unwrap() == recon);
    assert!(read_text_model(dir.path()).unwrap() == recon);
    assert!(read_model(dir.path()).unwrap() == recon);
}

#[test]
fn bin_cut_at_every_byte_is_an_error_naming_file_and_offset() {
    let b = small_bin();
    for cut in 0..b.cameras.len() {
        let err = parse_binary_model(&b.cameras[..cut], &b.images, &b.points3d).unwrap_err();
        assert!(
            matches!(
                err,
                ColmapError::Truncated { .. } | ColmapError::CountTooLarge { .. }
            ),
            "cut {cut}: {err}"
        );
        assert!(
            err.to_string().starts_with("cameras.bin: byte offset "),
            "{err}"
        );
    }
    for cut in 0..b.images.len() {
        let err = parse_binary_model(&b.cameras, &b.images[..cut], &b.points3d).unwrap_err();
        assert!(
            matches!(
                err,
                ColmapError::Truncated { .. } | ColmapError::CountTooLarge { .. }
            ),
            "cut {cut}: {err}"
        );
        assert!(
            err.to_string().starts_with("images.bin: byte offset "),
            "{err}"
        );
    }
    for cut in 0..b.points3d.len() {
        let err = parse_binary_model(&b.cameras, &b.images, &b.points3d[..cut]).unwrap_err();
        assert!(
            matches!(
                err,
                ColmapError::Truncated { .. }
                    | ColmapError::CountTooLarge { .. }
                    | ColmapError::Inconsistent { .. }
            ),
            "cut {cut}: {err}"
        );
        // A cut after a whole point leaves keypoints that observe a missing point.
        assert!(
            err.to_string().starts_with("points3D.bin: byte offset ")
                || err.to_string().starts_with("images.bin: whole file"),
            "{err}"
        );
    }
    // Appending a byte is an error too.
    let mut long = b.clone();
    long.points3d.push(0);
    let err = parse(&long).unwrap_err();
    assert!(
        matches!(err, ColmapError::TrailingBytes { offset, trailing: 1, .. } if offset == b.points3d.len() as u64),
        "{err}"
    );
}

#[test]
fn truncation_error_reports_the_exact_offset() {
    let b = small_bin();
    // cameras.bin: count(8) + camera 1 = 4 + 4 + 8 + 8 + 4*8 = 56; camera 7 starts at 64.
    let err = parse_binary_model(&b.cameras[..70], &b.images, &b.points3d).unwrap_err();
    match err {
        ColmapError::Truncated {
            offset,
            what,
            needed,
            available,
            ..
        } => {
            assert_eq!(
                (offset, what, needed, available),
                (68, "camera model_id", 4, 2)
            );
        }
        other => panic!("unexpected {other}"),
    }
}

fn set_u64(bytes: &mut [u8], offset: usize, v: u64) {
    bytes[offset..offset + 8].copy_from_slice(&v.to_le_bytes());
}

#[test]
fn flipped_counts_fail_fast_without_allocating() {
    let b = small_bin();
    for huge in [u64::MAX, 1 << 62, 1 << 40, 1000] {
        let mut m = b.clone();
        set_u64(&mut m.cameras, 0, huge);
        let err = parse(&m).unwrap_err();
        assert!(
            matches!(err, ColmapError::CountTooLarge { offset: 0, count, .. } if count == huge),
            "{err}"
        );
        let mut m = b.clone();
        set_u64(&mut m.points3d, 0, huge);
        assert!(matches!(
            parse(&m).unwrap_err(),
            ColmapError::CountTooLarge { offset: 0, .. }
        ));
        // num_points2D of image 3: after count 8 + id 4 + pose 56 + camera 4 + "a.jpg\0" 6 = 78.
        let mut m = b.clone();
        set_u64(&mut m.images, 78, huge);
        let err = parse(&m).unwrap_err();
        assert!(
            matches!(
                err,
                ColmapError::CountTooLarge {
                    offset: 78,
                    what: "number of points2D",
                    ..
                }
            ),
            "{err}"
        );
        // Track length of point 100: after count 8 + id 8 + xyz 24 + rgb 3 + error 8 = 51.
        let mut m = b.clone();
        set_u64(&mut m.points3d, 51, huge);
        let err = parse(&m).unwrap_err();
        assert!(
            matches!(
                err,
                ColmapError::CountTooLarge {
                    offset: 51,
                    what: "track length",
                    ..
                }
            ),
            "{err}"
        );
    }
    // A count one too small leaves a whole record behind.
    let mut m = b.clone();
    set_u64(&mut m.images, 0, 2);
    assert!(matches!(
        parse(&m).unwrap_err(),
        ColmapError::TrailingBytes { .. }
    ));
    // One too large runs out of bytes.
    let mut m = b.clone();
    set_u64(&mut m.cameras, 0, 3);
    assert!(matches!(
        parse(&m).unwrap_err(),
        ColmapError::CountTooLarge { .. } | ColmapError::Truncated { .. }
    ));
}

#[test]
fn unknown_camera_model_ids_are_errors() {
    let b = small_bin();
    for bad in [11i32, -1, 1000] {
        let mut m = b.clone();
        m.cameras[12..16].copy_from_slice(&bad.to_le_bytes());
        let err = parse(&m).unwrap_err();
        assert!(
            matches!(&err, ColmapError::UnknownCameraModel { at: Location::ByteOffset { offset: 12 }, model, .. } if model == &format!("id {bad}")),
            "{err}"
        );
    }
    // Changing the model of a camera changes its parameter count: the bytes no longer line up.
    let mut m = b.clone();
    m.cameras[12..16].copy_from_slice(&0i32.to_le_bytes()); // SIMPLE_PINHOLE: 3 params, not 4
    assert!(parse(&m).is_err());
}

#[test]
fn random_byte_flips_never_panic() {
    let b = small_bin();
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let (mut ok, mut err) = (0, 0);
    for _ in 0..3000 {
        let mut m = b.clone();
        let file = match next() % 3 {
            0 => &mut m.cameras,
            1 => &mut m.images,
            _ => &mut m.points3d,
        };
        for _ in 0..1 + next() % 3 {
            let i = (next() as usize) % file.len();
            file[i] ^= 1 << (next() % 8);
        }
        match parse(&m) {
            Ok(r) => {
                // Whatever parses is a consistent model that writes back.
                validate_reconstruction(&r).unwrap();
                ok += 1;
            }
            Err(_) => err += 1,
        }
    }
    assert!(ok > 0 && err > 0, "ok {ok} err {err}");
}

#[test]
fn txt_cut_at_every_byte_never_panics() {
    let t = encode_text_model(&small_model()).unwrap();
    for cut in 0..t.cameras.len() {
        let _ = parse_text_model(&t.cameras[..cut], &t.images, &t.points3d);
    }
    for cut in 0..t.images.len() {
        let _ = parse_text_model(&t.cameras, &t.images[..cut], &t.points3d);
    }
    for cut in 0..t.points3d.len() {
        let _ = parse_text_model(&t.cameras, &t.images, &t.points3d[..cut]);
    }
    // Dropping the last (empty) POINTS2D line of image 9 is detected.
    let images = t.images.trim_end_matches('\n').to_owned() + "\n";
    let err = parse_text_model(&t.cameras, &images, &t.points3d).unwrap_err();
    assert!(
        matches!(err, ColmapError::MissingPoints2DLine { image_id: 9, .. }),
        "{err}"
    );
}

fn text_error(cameras: &str, images: &str, points: &str) -> ColmapError {
    parse_text_model(cameras, images, points).unwrap_err()
}

#[test]
fn txt_errors_name_file_line_and_field() {
    let t = encode_text_model(&small_model()).unwrap();
    // The first point line is line 4 (three header comments).
    let line4: Vec<&str> = t.points3d.lines().collect();
    assert!(line4[3].starts_with("100 "));

    // Wrong field count: drop the last token of point 100 (odd track).
    let mut lines: Vec<String> = t.points3d.lines().map(str::to_owned).collect();
    let trimmed = lines[3].rsplit_once(' ').unwrap().0.to_owned();
    lines[3] = trimmed;
    let points = lines.join("\n");
    let err = text_error(&t.cameras, &t.images, &points);
    assert!(
        matches!(
            err,
            ColmapError::FieldCount {
                line: 4,
                record: "point3D",
                found: 11,
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string()
            .starts_with("points3D.txt: line 4: point3D: expected 8 + 2 per track element"),
        "{err}"
    );

    // Too few fields.
    let err = text_error(&t.cameras, &t.images, "1 2 3\n");
    assert!(
        matches!(
            err,
            ColmapError::FieldCount {
                line: 1,
                found: 3,
                ..
            }
        ),
        "{err}"
    );

    // A bad value names its field.
    let points = t.points3d.replace(
        "100 1.0 2.0 3.0 255 0 7 0.25 3 0 5 2",
        "100 1.0 2.0 3.0 255 0 7 0.25 3 0 5 x2",
    );
    let err = text_error(&t.cameras, &t.images, &points);
    assert!(
        matches!(&err, ColmapError::Field { line: 4, field, value, .. } if field == "TRACK[1].POINT2D_IDX" && value == "x2"),
        "{err}"
    );
    let points = t.points3d.replace("255 0 7", "256 0 7");
    let err = text_error(&t.cameras, &t.images, &points);
    assert!(
        matches!(&err, ColmapError::Field { field, .. } if field == "R"),
        "{err}"
    );
    let points = t.points3d.replace("100 1.0 2.0", "100 nan 2.0");
    let err = text_error(&t.cameras, &t.images, &points);
    assert!(
        matches!(&err, ColmapError::Field { field, reason, .. } if field == "X" && reason == "not finite"),
        "{err}"
    );

    // cameras.txt: unknown model, wrong parameter count.
    let cameras = t.cameras.replace("SIMPLE_RADIAL", "SIMPLE_RADIALX");
    let err = text_error(&cameras, &t.images, &t.points3d);
    assert!(
        matches!(
            err,
            ColmapError::UnknownCameraModel {
                at: Location::Line { line: 4 },
                ..
            }
        ),
        "{err}"
    );
    let cameras = t.cameras.replace(" -0.035", "");
    let err = text_error(&cameras, &t.images, &t.points3d);
    assert!(
        matches!(
            err,
            ColmapError::ParamCount {
                camera_id: 1,
                expected: 4,
                found: 3,
                ..
            }
        ),
        "{err}"
    );

    // images.txt: a POINTS2D line that is not triples; a bad point3D id.
    let images = t.images.replace("10.5 20.25 100", "10.5 20.25");
    let err = text_error(&t.cameras, &images, &t.points3d);
    assert!(
        matches!(
            err,
            ColmapError::FieldCount {
                line: 6,
                record: "POINTS2D",
                ..
            }
        ),
        "{err}"
    );
    let images = t.images.replace("10.5 20.25 100", "10.5 20.25 -2");
    let err = text_error(&t.cameras, &images, &t.points3d);
    assert!(
        matches!(&err, ColmapError::Field { line: 6, field, .. } if field == "POINTS2D[0].POINT3D_ID"),
        "{err}"
    );

    // Not UTF-8: reported with its line.
    let dir = tempfile::tempdir().unwrap();
    write_text_model(dir.path(), &small_model()).unwrap();
    let mut bytes = std::fs::read(dir.path().join("points3D.txt")).unwrap();
    let at = bytes
        .iter()
        .enumerate()
        .filter(|(_, &b)| b == b'\n')
        .nth(4)
        .unwrap()
        .0
        + 2;
    bytes[at] = 0xFF;
    std::fs::write(dir.path().join("points3D.txt"), &bytes).unwrap();
    let err = read_text_model(dir.path()).unwrap_err();
    assert!(
        matches!(&err, ColmapError::NotUtf8 { line: 6, path } if path.ends_with("points3D.txt")),
        "{err}"
    );
}

#[test]
fn inconsistent_tracks_name_both_ids() {
    let t = encode_text_model(&small_model()).unwrap();
    // Point 100 seen in image 4, which does not exist.
    let points = t.points3d.replace("0.25 3 0 5 2", "0.25 3 0 4 2");
    let err = text_error(&t.cameras, &t.images, &points);
    assert!(
        matches!(
            err,
            ColmapError::Inconsistent {
                at: Location::Line { line: 4 },
                source: ModelError::TrackMissingImage {
                    point3d_id: 100,
                    element: 1,
                    image_id: 4
                },
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string().contains("point 100") && err.to_string().contains("image 4"),
        "{err}"
    );
    // Keypoint 9 of image 5, which has 4 keypoints.
    let points = t.points3d.replace("0.25 3 0 5 2", "0.25 3 0 5 9");
    let err = text_error(&t.cameras, &t.images, &points);
    assert!(
        matches!(
            err,
            ColmapError::Inconsistent {
                source: ModelError::TrackPoint2DOutOfRange {
                    point3d_id: 100,
                    image_id: 5,
                    point2d_idx: 9,
                    num_points2d: 4,
                    ..
                },
                ..
            }
        ),
        "{err}"
    );
    // Keypoint 1 of image 5 exists but observes nothing.
    let points = t.points3d.replace("0.25 3 0 5 2", "0.25 3 0 5 1");
    let err = text_error(&t.cameras, &t.images, &points);
    assert!(
        matches!(
            err,
            ColmapError::Inconsistent {
                source: ModelError::TrackObservationMismatch { observed: None, .. },
                ..
            }
        ),
        "{err}"
    );

    // In BIN: a track element's image id rewritten to 4.
    let b = small_bin();
    let mut m = b.clone();
    // point 100: track length at 51, elements at 59: (3, 0), then (5, 2) at 67.
    m.points3d[67..71].copy_from_slice(&4u32.to_le_bytes());
    let err = parse(&m).unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::Inconsistent {
                at: Location::ByteOffset { offset: 8 },
                source: ModelError::TrackMissingImage {
                    point3d_id: 100,
                    image_id: 4,
                    ..
                },
                ..
            }
        ),
        "{err}"
    );

    // A point missing from points3D while keypoints still observe it.
    let mut r = small_model();
    r.points3d.remove(&300);
    let bin = {
        // Encode without validation by building the three files from two valid models.
        let full = encode_binary_model(&small_model()).unwrap();
        let mut no300 = small_model();
        no300.points3d.remove(&300);
        for im in no300.images.values_mut() {
            for p in &mut im.points2d {
                if p.point3d_id == Some(300) {
                    p.point3d_id = None;
                }
            }
        }
        BinaryModel {
            points3d: encode_binary_model(&no300).unwrap().points3d,
            ..full
        }
    };
    let err = parse(&bin).unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::Inconsistent {
                at: Location::File,
                source: ModelError::Point2DMissingPoint3D {
                    image_id: 3,
                    point2d_idx: 3,
                    point3d_id: 300
                },
                ..
            }
        ),
        "{err}"
    );
    assert!(matches!(
        validate_reconstruction(&r),
        Err(ModelError::Point2DMissingPoint3D { .. })
    ));
    assert!(encode_binary_model(&r).is_err() && encode_text_model(&r).is_err());

    // Duplicate track element.
    let mut r = small_model();
    r.points3d.get_mut(&100).unwrap().track.push(TrackElement {
        image_id: 3,
        point2d_idx: 0,
    });
    assert!(matches!(
        validate_reconstruction(&r),
        Err(ModelError::DuplicateTrackElement {
            point3d_id: 100,
            image_id: 3,
            point2d_idx: 0
        })
    ));
    // Image naming a missing camera.
    let mut r = small_model();
    r.images.get_mut(&9).unwrap().camera_id = 2;
    assert!(matches!(
        validate_reconstruction(&r),
        Err(ModelError::ImageMissingCamera {
            image_id: 9,
            camera_id: 2
        })
    ));
    // Duplicate ids in a file.
    let t = encode_text_model(&small_model()).unwrap();
    let cameras = format!("{}{}", t.cameras, t.cameras.lines().nth(3).unwrap());
    assert!(matches!(
        text_error(&cameras, &t.images, &t.points3d),
        ColmapError::DuplicateId {
            kind: "camera",
            id: 1,
            ..
        }
    ));
}

#[test]
fn missing_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    assert!(matches!(
        read_model(dir.path()).unwrap_err(),
        ColmapError::NoModel { .. }
    ));
    let err = read_binary_model(dir.path()).unwrap_err();
    assert!(
        matches!(&err, ColmapError::Io { path, .. } if path.ends_with("cameras.bin")),
        "{err}"
    );
    write_binary_model(dir.path(), &small_model()).unwrap();
    std::fs::remove_file(dir.path().join("points3D.bin")).unwrap();
    let err = read_model(dir.path()).unwrap_err();
    assert!(
        matches!(&err, ColmapError::Io { path, .. } if path.ends_with("points3D.bin")),
        "{err}"
    );
    assert!(err.to_string().contains("points3D.bin"));
    let err = read_text_model(dir.path()).unwrap_err();
    assert!(
        matches!(&err, ColmapError::Io { path, .. } if path.ends_with("cameras.txt")),
        "{err}"
    );
    assert!(matches!(
        Database::open(&dir.path().join("database.db")).unwrap_err(),
        ColmapError::Io { .. }
    ));
}

// ---------------------------------------------------------------- database

const SCHEMA: &str = "
CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, model INTEGER NOT NULL,
  width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB, prior_focal_length INTEGER NOT NULL);
CREATE TABLE images (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, name TEXT NOT NULL UNIQUE,
  camera_id INTEGER NOT NULL, prior_qw REAL, prior_qx REAL, prior_qy REAL, prior_qz REAL,
  prior_tx REAL, prior_ty REAL, prior_tz REAL);
CREATE TABLE keypoints (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB);
CREATE TABLE descriptors (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB);
";

fn f32_blob(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn descriptor(image_id: u32, row: usize) -> [u8; 128] {
    std::array::from_fn(|k| (image_id as usize * 31 + row * 7 + k) as u8)
}

/// A COLMAP database matching `small_model()`: keypoints in 6-col form for image 3, 4-col form
/// for image 5, 2-col for image 9.
fn write_db(path: &Path, recon: &Reconstruction) -> rusqlite::Connection {
    let conn = rusqlite::Connection::open(path).unwrap();
    conn.execute_batch(SCHEMA).unwrap();
    for cam in recon.cameras.values() {
        let params: Vec<u8> = cam.params.iter().flat_map(|p| p.to_le_bytes()).collect();
        conn.execute(
            "INSERT INTO cameras VALUES (?1, ?2, ?3, ?4, ?5, 1)",
            rusqlite::params![
                cam.camera_id,
                cam.model_id,
                cam.width_px as i64,
                cam.height_px as i64,
                params
            ],
        )
        .unwrap();
    }
    for im in recon.images.values() {
        conn.execute(
            "INSERT INTO images (image_id, name, camera_id) VALUES (?1, ?2, ?3)",
            rusqlite::params![im.image_id, im.name, im.camera_id],
        )
        .unwrap();
        let cols = match im.image_id {
            3 => 6,
            5 => 4,
            _ => 2,
        };
        let mut data = Vec::new();
        for (i, p) in im.points2d.iter().enumerate() {
            let (s, o) = (1.5 + i as f32, 0.3 * i as f32 - 1.0);
            data.extend([p.xy_px[0] as f32, p.xy_px[1] as f32]);
            match cols {
                6 => data.extend([s * o.cos(), -s * o.sin(), s * o.sin(), s * o.cos()]),
                4 => data.extend([s, o]),
                _ => {}
            }
        }
        conn.execute(
            "INSERT INTO keypoints VALUES (?1, ?2, ?3, ?4)",
            rusqlite::params![im.image_id, im.points2d.len() as i64, cols, f32_blob(&data)],
        )
        .unwrap();
        let desc: Vec<u8> = (0..im.points2d.len())
            .flat_map(|r| descriptor(im.image_id, r))
            .collect();
        conn.execute(
            "INSERT INTO descriptors VALUES (?1, ?2, 128, ?3)",
            rusqlite::params![im.image_id, im.points2d.len() as i64, desc],
        )
        .unwrap();
    }
    conn
}

#[test]
fn database_reads_tables_and_keypoint_forms() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("database.db");
    let recon = small_model();
    drop(write_db(&path, &recon));
    let db = Database::open(&path).unwrap();
    let cams = db.cameras().unwrap();
    assert_eq!(cams.len(), 2);
    assert_eq!(cams[1].params, recon.cameras[&7].params);
    assert!(cams[0].prior_focal_length);
    let images = db.images().unwrap();
    assert_eq!(
        images
            .iter()
            .map(|i| (i.image_id, i.name.as_str(), i.camera_id))
            .collect::<Vec<_>>(),
        vec![(3, "a.jpg", 1), (5, "dir/b c.jpg", 7), (9, "c.jpg", 1)]
    );

    for image_id in [3, 5] {
        let k = db.keypoints(image_id).unwrap();
        assert_eq!(k.len(), 4);
        for i in 0..4 {
            let (s, o) = (1.5 + i as f32, 0.3 * i as f32 - 1.0);
            assert!(
                (k.scale(i).unwrap() - s).abs() < 1e-5,
                "image {image_id} kp {i}"
            );
            assert!(
                (k.orientation_rad(i).unwrap() - o).abs() < 1e-5,
                "image {image_id} kp {i}"
            );
            let p = recon.images[&image_id].points2d[i].xy_px;
            assert_eq!(k.xy(i).unwrap(), [p[0] as f32, p[1] as f32]);
        }
        assert_eq!(k.xy(4), None);
    }
    let k9 = db.keypoints(9).unwrap();
    assert!(k9.is_empty() && k9.cols == 2);

    let td = db.track_descriptors(&recon).unwrap();
    assert_eq!(td.len(), 3);
    assert_eq!(td.get(100).unwrap(), &[descriptor(3, 0), descriptor(5, 2)]);
    assert_eq!(td.get(200).unwrap(), &[descriptor(5, 0), descriptor(3, 2)]);
    assert_eq!(
        td.iter().map(|(id, d)| (id, d.len())).collect::<Vec<_>>(),
        vec![(100, 2), (200, 2), (300, 2)]
    );

    assert!(matches!(
        db.keypoints(4).unwrap_err(),
        ColmapError::DbMissingRow {
            table: "keypoints",
            image_id: 4,
            ..
        }
    ));
}

#[test]
fn database_rejects_bad_blobs_naming_table_and_image() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("database.db");
    let recon = small_model();
    let conn = write_db(&path, &recon);
    conn.execute(
        "UPDATE keypoints SET data = substr(data, 1, length(data) - 1) WHERE image_id = 3",
        [],
    )
    .unwrap();
    conn.execute("UPDATE descriptors SET rows = 5 WHERE image_id = 5", [])
        .unwrap();
    conn.execute(
        "UPDATE keypoints SET cols = 5, data = zeroblob(4 * 5 * 4) WHERE image_id = 5",
        [],
    )
    .unwrap();
    conn.execute(
        "UPDATE descriptors SET cols = 64, rows = 0, data = x'' WHERE image_id = 9",
        [],
    )
    .unwrap();
    conn.execute(
        "UPDATE cameras SET params = zeroblob(24) WHERE camera_id = 7",
        [],
    )
    .unwrap();
    drop(conn);
    let db = Database::open(&path).unwrap();

    let err = db.keypoints(3).unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::DbBlobSize {
                table: "keypoints",
                row_id: 3,
                rows: 4,
                cols: 6,
                elem_size: 4,
                expected: 96,
                got: 95,
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string().contains("table keypoints, row id 3"),
        "{err}"
    );
    let err = db.descriptors(5).unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::DbBlobSize {
                table: "descriptors",
                row_id: 5,
                expected: 640,
                got: 512,
                ..
            }
        ),
        "{err}"
    );
    let err = db.keypoints(5).unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::DbValue {
                table: "keypoints",
                row_id: 5,
                column: "cols",
                ..
            }
        ),
        "{err}"
    );
    let err = db.descriptors(9).unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::DbValue {
                table: "descriptors",
                row_id: 9,
                column: "cols",
                ..
            }
        ),
        "{err}"
    );
    let err = db.cameras().unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::DbBlobSize {
                table: "cameras",
                row_id: 7,
                column: "params",
                expected: 64,
                got: 24,
                ..
            }
        ),
        "{err}"
    );
    // Track descriptors surface the blob error of image 5.
    let err = db.track_descriptors(&recon).unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::DbBlobSize {
                table: "descriptors",
                row_id: 5,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn database_that_does_not_belong_to_the_model_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("database.db");
    let recon = small_model();
    let conn = write_db(&path, &recon);
    conn.execute(
        "UPDATE images SET name = 'other.jpg' WHERE image_id = 5",
        [],
    )
    .unwrap();
    drop(conn);
    let err = Database::open(&path)
        .unwrap()
        .track_descriptors(&recon)
        .unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::DbModelMismatch {
                table: "images",
                image_id: 5,
                ..
            }
        ),
        "{err}"
    );

    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.execute(
        "UPDATE images SET name = 'dir/b c.jpg' WHERE image_id = 5",
        [],
    )
    .unwrap();
    conn.execute(
        "UPDATE descriptors SET rows = 3, data = substr(data, 1, 384) WHERE image_id = 3",
        [],
    )
    .unwrap();
    drop(conn);
    let err = Database::open(&path)
        .unwrap()
        .track_descriptors(&recon)
        .unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::DbModelMismatch {
                table: "descriptors",
                image_id: 3,
                ..
            }
        ),
        "{err}"
    );

    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.execute("DELETE FROM images WHERE image_id = 3", [])
        .unwrap();
    drop(conn);
    let err = Database::open(&path)
        .unwrap()
        .track_descriptors(&recon)
        .unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::DbModelMismatch {
                table: "images",
                image_id: 3,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn database_open_errors() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.db");
    std::fs::write(
        &junk,
        b"this is not an sqlite file, just some bytes......................................",
    )
    .unwrap();
    let err = Database::open(&junk).unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::Sqlite {
                table: "sqlite_master",
                ..
            }
        ),
        "{err}"
    );
    // An empty SQLite database opens, but has no COLMAP tables.
    let empty = dir.path().join("empty.db");
    rusqlite::Connection::open(&empty)
        .unwrap()
        .execute_batch("CREATE TABLE t(x)")
        .unwrap();
    let err = Database::open(&empty).unwrap().keypoints(1).unwrap_err();
    assert!(
        matches!(
            err,
            ColmapError::Sqlite {
                table: "keypoints",
                ..
            }
        ),
        "{err}"
    );
    assert!(matches!(
        Database::open(dir.path()).unwrap_err(),
        ColmapError::Io { .. }
    ));
}

fn sidecars(path: &Path) -> Vec<bool> {
    ["-wal", "-shm", "-journal"]
        .iter()
        .map(|s| Path::new(&format!("{}{s}", path.display())).exists())
        .collect()
}

#[test]
fn database_opens_read_only_in_wal_mode_and_read_only_directories() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("ro dir?#%");
    std::fs::create_dir(&sub).unwrap();
    let path = sub.join("database.db");
    let recon = small_model();
    let conn = write_db(&path, &recon);
    conn.query_row("PRAGMA journal_mode=WAL", [], |r| r.get::<_, String>(0))
        .unwrap();
    drop(conn); // checkpoints and removes the -wal file
    assert_eq!(sidecars(&path), vec![false, false, false]);
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o444)).unwrap();
    std::fs::set_permissions(&sub, std::fs::Permissions::from_mode(0o555)).unwrap();
    {
        let db = Database::open(&path).unwrap();
        assert_eq!(db.images().unwrap().len(), 3);
        assert_eq!(db.track_descriptors(&recon).unwrap().len(), 3);
        // Read-only really: no journal, WAL or shared-memory file appears (this holds even
        // when the test runs as root, which ignores directory permissions).
        assert_eq!(sidecars(&path), vec![false, false, false]);
    }
    std::fs::set_permissions(&sub, std::fs::Permissions::from_mode(0o755)).unwrap();
}

#[test]
fn database_with_pending_wal_is_read_including_the_wal() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("database.db");
    let recon = small_model();
    let conn = write_db(&path, &recon);
    conn.query_row("PRAGMA journal_mode=WAL", [], |r| r.get::<_, String>(0))
        .unwrap();
    conn.execute_batch("PRAGMA wal_autocheckpoint=0").unwrap();
    conn.execute(
        "UPDATE images SET name = 'renamed.jpg' WHERE image_id = 9",
        [],
    )
    .unwrap();
    assert!(sidecars(&path)[0], "the writer keeps a -wal file");
    let db = Database::open(&path).unwrap();
    let names: BTreeMap<u32, String> = db
        .images()
        .unwrap()
        .into_iter()
        .map(|i| (i.image_id, i.name))
        .collect();
    assert_eq!(names[&9], "renamed.jpg");
    drop(conn);
}

#[test]
fn binary_parsers_per_file_match_the_whole_model() {
    let b = small_bin();
    let cams = binary::parse_cameras(Path::new("c"), &b.cameras).unwrap();
    let ims = binary::parse_images(Path::new("i"), &b.images, &cams).unwrap();
    let pts = binary::parse_points3d(Path::new("p"), &b.points3d, &ims).unwrap();
    assert!(
        Reconstruction {
            cameras: cams,
            images: ims,
            points3d: pts
        } == small_model()
    );
}

#[test]
fn random_txt_mutations_never_panic() {
    let t = encode_text_model(&small_model()).unwrap();
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    const ALPHABET: &[u8] = b"0123456789 -.e#\nxnaNinf";
    let (mut ok, mut err) = (0, 0);
    for _ in 0..3000 {
        let mut files = [
            t.cameras.clone().into_bytes(),
            t.images.clone().into_bytes(),
            t.points3d.clone().into_bytes(),
        ];
        let f = (next() % 3) as usize;
        for _ in 0..1 + next() % 3 {
            let i = (next() as usize) % files[f].len();
            let c = ALPHABET[(next() as usize) % ALPHABET.len()];
            match next() % 3 {
                0 => files[f][i] = c,
                1 => files[f].insert(i, c),
                _ => {
                    files[f].remove(i);
                }
            }
        }
        let [c, i, p] = files.map(|b| String::from_utf8(b).unwrap());
        match parse_text_model(&c, &i, &p) {
            Ok(r) => {
                validate_reconstruction(&r).unwrap();
                ok += 1;
            }
            Err(e) => {
                assert!(e.to_string().contains(".txt: "), "{e}");
                err += 1;
            }
        }
    }
    assert!(ok > 0 && err > 0, "ok {ok} err {err}");
}
