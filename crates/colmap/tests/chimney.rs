//! Tests on the real COLMAP 3.8 chimney model in `../shared/fixtures/chimney` (see its README).
// Literals are copied verbatim from the TXT files (17 significant digits), hence excessive_precision.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::excessive_precision)]

use std::path::{Path, PathBuf};

use mapdelta_colmap::{
    binary, encode_binary_model, encode_text_model, parse_binary_model, parse_text_model,
    read_binary_model, read_model, read_text_model, ColmapError, Database, Reconstruction,
};

fn fixture() -> PathBuf {
    mapdelta_testdata::shared_root().join("fixtures/chimney/map")
}

fn bin_model() -> Reconstruction {
    read_binary_model(&fixture().join("sparse")).expect("chimney BIN model loads")
}

#[test]
fn txt_and_bin_load_to_identical_models_with_readme_counts() {
    mapdelta_testdata::require_shared!("fixtures/chimney/map");
    let bin = bin_model();
    let txt = read_text_model(&fixture().join("sparse_txt")).expect("chimney TXT model loads");
    // COLMAP writes TXT floats with 17 significant digits: f64 round-trips exactly, so the
    // whole structure, floats included, must be equal.
    assert!(bin == txt, "TXT and BIN models differ");

    assert_eq!(bin.cameras.len(), 1);
    let cam = &bin.cameras[&1];
    assert_eq!((cam.model_id, cam.width_px, cam.height_px), (2, 1280, 720));
    assert_eq!(cam.params, vec![1000.0, 641.3, 358.7, -0.035]);
    assert_eq!(bin.images.len(), 50);
    assert_eq!(bin.points3d.len(), 11347);
    let observations: usize = bin.points3d.values().map(|p| p.track.len()).sum();
    assert_eq!(observations, 78967);
    let observing: usize = bin
        .images
        .values()
        .map(|im| {
            im.points2d
                .iter()
                .filter(|p| p.point3d_id.is_some())
                .count()
        })
        .sum();
    assert_eq!(observing, 78967);
    let mean_error =
        bin.points3d.values().map(|p| p.error_px).sum::<f64>() / bin.points3d.len() as f64;
    assert!(
        (mean_error - 0.503198).abs() < 5e-6,
        "mean reprojection error {mean_error}"
    );

    // First image as printed in images.txt.
    let im = &bin.images[&50];
    assert_eq!(im.name, "map_0049.jpg");
    assert_eq!(im.q_cam_from_world_wxyz[0], 0.10770703476059085);
    assert_eq!(
        im.points2d[0].xy_px,
        [697.98211669921875, 5.7566237449645996]
    );
    assert_eq!(im.points2d[0].point3d_id, None);
    // First point of points3D.txt.
    let p = &bin.points3d[&10271];
    assert_eq!(p.rgb, [21, 22, 17]);
    assert_eq!(p.track.len(), 2);
    assert_eq!((p.track[0].image_id, p.track[0].point2d_idx), (28, 620));

    assert!(read_model(&fixture().join("sparse")).unwrap() == bin);
    assert!(read_model(&fixture().join("sparse_txt")).unwrap() == bin);
}

#[test]
fn own_writers_round_trip_the_fixture() {
    mapdelta_testdata::require_shared!("fixtures/chimney/map");
    let bin = bin_model();
    let b = encode_binary_model(&bin).unwrap();
    // Same layout as COLMAP's files: same sizes (COLMAP orders records differently).
    for (name, bytes) in [
        ("cameras.bin", &b.cameras),
        ("images.bin", &b.images),
        ("points3D.bin", &b.points3d),
    ] {
        let len = std::fs::metadata(fixture().join("sparse").join(name))
            .unwrap()
            .len();
        assert_eq!(bytes.len() as u64, len, "{name}");
    }
    assert!(parse_binary_model(&b.cameras, &b.images, &b.points3d).unwrap() == bin);
    let t = encode_text_model(&bin).unwrap();
    assert!(parse_text_model(&t.cameras, &t.images, &t.points3d).unwrap() == bin);
}

#[test]
fn database_matches_the_model_and_every_track_resolves() {
    mapdelta_testdata::require_shared!("fixtures/chimney/map");
    let dir = fixture();
    let recon = bin_model();
    let sidecars =
        || ["-wal", "-shm", "-journal"].map(|s| dir.join(format!("database.db{s}")).exists());
    let before = sidecars();
    let db = Database::open(&dir.join("database.db")).expect("fixture database opens read-only");
    assert_eq!(
        sidecars(),
        before,
        "opening must not create files beside the database"
    );

    let cams = db.cameras().unwrap();
    assert_eq!(cams.len(), 1);
    assert_eq!(cams[0].params, recon.cameras[&1].params);
    assert_eq!(
        (cams[0].model_id, cams[0].width_px, cams[0].height_px),
        (2, 1280, 720)
    );

    let images = db.images().unwrap();
    assert_eq!(images.len(), 50);
    for dbi in &images {
        let im = &recon.images[&dbi.image_id];
        assert_eq!(dbi.name, im.name);
        assert_eq!(dbi.camera_id, im.camera_id);
        let kp = db.keypoints(dbi.image_id).unwrap();
        assert_eq!(kp.cols, 6);
        assert_eq!(kp.len(), im.points2d.len(), "image {}", dbi.image_id);
        // The model's f64 keypoint positions are the database's f32 values.
        for (i, p) in im.points2d.iter().enumerate() {
            let [x, y] = kp.xy(i).unwrap();
            assert_eq!(
                p.xy_px,
                [f64::from(x), f64::from(y)],
                "image {} keypoint {i}",
                dbi.image_id
            );
            let s = kp.scale(i).unwrap();
            assert!(s.is_finite() && s > 0.5 && s < 200.0, "scale {s}");
            assert!(kp.orientation_rad(i).unwrap().abs() <= std::f32::consts::PI);
        }
    }

    let td = db.track_descriptors(&recon).unwrap();
    assert_eq!(td.len(), 11347);
    assert_eq!(td.all().len(), 78967);
    // Compare against a direct per-image lookup for a sample of points.
    for (id, point) in recon.points3d.iter().step_by(97) {
        let got = td.get(*id).unwrap();
        assert_eq!(got.len(), point.track.len());
        for (d, te) in got.iter().zip(&point.track) {
            let direct = db.descriptors(te.image_id).unwrap();
            assert_eq!(d, &direct.data[te.point2d_idx as usize]);
        }
        // Descriptors of one point are similar (same 3D point, SIFT), unlike random ones.
        let l2 = |a: &[u8; 128], b: &[u8; 128]| -> f64 {
            a.iter()
                .zip(b)
                .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        assert!(
            l2(&got[0], &got[1]) < 400.0,
            "point {id}: track descriptors too different"
        );
    }
    assert!(td.get(u64::MAX).is_none());
    let some = db
        .track_descriptors_of(&recon, &[10271, 10269, 10271, 999_999_999])
        .unwrap();
    assert_eq!(some.len(), 2);
    assert_eq!(some.get(10271).unwrap(), td.get(10271).unwrap());
}

#[test]
fn cutting_real_bin_files_always_errors_with_the_offset() {
    mapdelta_testdata::require_shared!("fixtures/chimney/map");
    let dir = fixture().join("sparse");
    let cameras = std::fs::read(dir.join("cameras.bin")).unwrap();
    let images = std::fs::read(dir.join("images.bin")).unwrap();
    let points = std::fs::read(dir.join("points3D.bin")).unwrap();
    for cut in 0..cameras.len() {
        let err = parse_binary_model(&cameras[..cut], &images, &points).unwrap_err();
        assert!(
            matches!(
                err,
                ColmapError::Truncated { .. } | ColmapError::CountTooLarge { .. }
            ),
            "{err}"
        );
        assert!(
            err.to_string().starts_with("cameras.bin: byte offset "),
            "{err}"
        );
    }
    // Every byte of the first records, then a spread over the rest of the files (every byte
    // of a small model is cut in tests/hostile.rs).
    let spread = |len: usize| {
        (0..200)
            .chain((0..100).map(move |k| k * len / 100 + 7))
            .filter(move |&c| c < len)
    };
    let cams = binary::parse_cameras(Path::new("cameras.bin"), &cameras).unwrap();
    for cut in spread(images.len()) {
        let err = binary::parse_images(Path::new("images.bin"), &images[..cut], &cams).unwrap_err();
        assert!(
            matches!(
                err,
                ColmapError::Truncated { .. } | ColmapError::CountTooLarge { .. }
            ),
            "{err}"
        );
        assert!(
            err.to_string().starts_with("images.bin: byte offset "),
            "{err}"
        );
    }
    let ims = binary::parse_images(Path::new("images.bin"), &images, &cams).unwrap();
    for cut in spread(points.len()) {
        let err =
            binary::parse_points3d(Path::new("points3D.bin"), &points[..cut], &ims).unwrap_err();
        assert!(
            matches!(
                err,
                ColmapError::Truncated { .. } | ColmapError::CountTooLarge { .. }
            ),
            "{err}"
        );
        assert!(
            err.to_string().starts_with("points3D.bin: byte offset "),
            "{err}"
        );
    }
    // And through the public whole-model entry point.
    let err = parse_binary_model(&cameras, &images, &points[..points.len() - 1]).unwrap_err();
    assert!(
        err.to_string().starts_with("points3D.bin: byte offset "),
        "{err}"
    );
}
