//! Our features against COLMAP 3.8's own (the chimney fixture's `database.db`).
//!
//! * Exact check: `tests/fixtures/sift/map_0000_colmap_grey.png` is map_0000.jpg decoded the way
//!   COLMAP decodes it (FreeImage/libjpeg fast IDCT, no fancy upsampling, Rec.709 grey; made by
//!   `scripts/vectors/sift_decode_like_colmap.py`). From those pixels our extractor must reproduce
//!   COLMAP's keypoints and descriptors.
//! * JPEG path: decoding the JPEG with the `image` crate changes pixels by a level or two; the
//!   issue's agreement metrics must still meet their goals.
//!
//! The full report over all four fixture images is `crates/tools/src/bin/sift_report.rs`.

mod support;

use std::path::Path;

use mapdelta_sift::{Extractor, Features, GreyImage, SiftOptions};
use support::compare;

fn db() -> rusqlite::Connection {
    rusqlite::Connection::open_with_flags(
        compare::fixture_dir().join("map/database.db"),
        rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY,
    )
    .expect("fixture database opens")
}

/// The map was extracted with max_num_features 1536.
fn extractor() -> Extractor {
    Extractor::new(SiftOptions::colmap_with_max_features(1536)).expect("valid options")
}

#[test]
fn bit_exact_from_colmap_decoded_pixels() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let png = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/sift/map_0000_colmap_grey.png");
    let img = GreyImage::open(&png).expect("fixture png decodes");
    let ours = extractor().extract(&img).expect("extracts");
    let colmap = compare::colmap_features(&db(), "map_0000.jpg").expect("colmap features");
    assert_eq!(ours.len(), colmap.len(), "feature count");
    let mut same_desc = 0;
    let mut max_pos = 0f32;
    for (i, (a, b)) in ours.keypoints.iter().zip(&colmap.keypoints).enumerate() {
        let d = (a.x_px - b.x_px).hypot(a.y_px - b.y_px);
        max_pos = max_pos.max(d);
        assert!(d < 1e-3, "feature {i}: position {a:?} vs {b:?}");
        assert!(
            (a.scale_px / b.scale_px - 1.0).abs() < 1e-4,
            "feature {i}: scale"
        );
        let da = (a.orientation_rad - b.orientation_rad).rem_euclid(std::f32::consts::TAU);
        assert!(
            da.min(std::f32::consts::TAU - da) < 1e-3,
            "feature {i}: orientation"
        );
        if ours.descriptors[i] == colmap.descriptors[i] {
            same_desc += 1;
        }
    }
    assert!(
        same_desc as f64 >= 0.99 * ours.len() as f64,
        "identical descriptors: {same_desc}/{}",
        ours.len()
    );
}

/// Every `step`-th feature.
fn subsample(f: &Features, step: usize) -> Features {
    let idx: Vec<usize> = (0..f.len()).step_by(step).collect();
    Features {
        keypoints: idx.iter().map(|&i| f.keypoints[i]).collect(),
        descriptors: idx.iter().map(|&i| f.descriptors[i]).collect(),
        responses: idx.iter().map(|&i| f.responses[i]).collect(),
    }
}

#[test]
fn jpeg_path_meets_the_agreement_goals() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let fx = compare::fixture_dir();
    let db = db();
    let name = "map_0016.jpg";
    let img = GreyImage::open(&fx.join("map/images").join(name)).expect("jpeg decodes");
    let ours = extractor().extract(&img).expect("extracts");
    let colmap = compare::colmap_features(&db, name).expect("colmap features");

    // keypoint agreement (1 px, 10 % scale, 5 deg) and same-image matchability on a
    // subsample of our features (the full figures are in docs/benchmarks.md)
    let a = compare::agreement(&subsample(&ours, 4), &colmap);
    let full = compare::agreement(&ours, &colmap);
    assert!(
        full.keypoint_agreement >= 0.90,
        "keypoint agreement {:.3}",
        full.keypoint_agreement
    );
    assert!(
        a.same_image_matchability >= 0.80,
        "same-image matchability {:.3}",
        a.same_image_matchability
    );
    assert!(
        full.desc_median * 10.0 < full.desc_noncorr_median,
        "descriptor distance {:.1} vs non-corresponding {:.1}",
        full.desc_median,
        full.desc_noncorr_median
    );

    // cross-view: ours(A) vs COLMAP(B) against COLMAP(A) vs COLMAP(B), verified with the known
    // relative pose
    let poses = compare::read_poses(&fx.join("map/sparse_txt/images.txt")).expect("poses");
    let nb = "map_0017.jpg";
    let colmap_b = subsample(&compare::colmap_features(&db, nb).expect("colmap b"), 2);
    let (pa, pb) = (&poses[name], &poses[nb]);
    let cam = compare::SimpleRadial::CHIMNEY;
    let (_, ours_v) = compare::verified_matches(&subsample(&ours, 2), &colmap_b, pa, pb, &cam, 4.0);
    let (_, col_v) =
        compare::verified_matches(&subsample(&colmap, 2), &colmap_b, pa, pb, &cam, 4.0);
    assert!(col_v > 100, "COLMAP-vs-COLMAP verified matches {col_v}");
    assert!(
        ours_v as f64 >= 0.9 * col_v as f64,
        "cross-view verified matches {ours_v} vs COLMAP's {col_v}"
    );
}
