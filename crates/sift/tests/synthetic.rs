//! Synthetic-image tests: blob scale, rotation/scale/brightness invariance, band and thread
//! independence, odd sizes.

use mapdelta_sift::{Extractor, Features, GreyImage, Roi, SiftError, SiftOptions};

/// Deterministic LCG in [0, 1).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A textured test image: random Gaussian blobs (bright and dark) on grey.
fn texture(w: usize, h: usize, seed: u64, blobs: usize) -> GreyImage {
    let mut rng = Lcg(seed);
    let mut f = vec![110.0f64; w * h];
    for _ in 0..blobs {
        let cx = rng.next() * w as f64;
        let cy = rng.next() * h as f64;
        let s = 1.5 + rng.next() * 6.0;
        let a = (rng.next() - 0.5) * 160.0;
        let r = (4.0 * s) as isize;
        for y in (cy as isize - r).max(0)..(cy as isize + r).min(h as isize) {
            for x in (cx as isize - r).max(0)..(cx as isize + r).min(w as isize) {
                let d2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
                f[y as usize * w + x as usize] += a * (-d2 / (2.0 * s * s)).exp();
            }
        }
    }
    let px = f
        .iter()
        .map(|v| v.round().clamp(0.0, 255.0) as u8)
        .collect();
    GreyImage::new(w, h, px).expect("sized")
}

fn extract(img: &GreyImage, opts: SiftOptions) -> Features {
    Extractor::new(opts)
        .expect("valid options")
        .extract(img)
        .expect("extraction succeeds")
}

fn angle_diff(a: f32, b: f32) -> f32 {
    let d = (a - b).rem_euclid(std::f32::consts::TAU);
    d.min(std::f32::consts::TAU - d)
}

/// Share of `reference` keypoints (mapped by `map`) that `other` has within `tol_px`, with
/// scale ratio `scale_ratio` +- 15 % and orientation `+ dtheta` within 10 degrees.
fn repeatability(
    reference: &Features,
    other: &Features,
    map: impl Fn(f32, f32) -> (f32, f32),
    scale_ratio: f32,
    dtheta: f32,
    tol_px: f32,
) -> f64 {
    let mut hit = 0;
    for k in &reference.keypoints {
        let (x, y) = map(k.x_px, k.y_px);
        let found = other.keypoints.iter().any(|o| {
            (o.x_px - x).hypot(o.y_px - y) <= tol_px
                && (o.scale_px / (k.scale_px * scale_ratio) - 1.0).abs() <= 0.15
                && angle_diff(o.orientation_rad, k.orientation_rad + dtheta) <= 10f32.to_radians()
        });
        if found {
            hit += 1;
        }
    }
    hit as f64 / reference.len().max(1) as f64
}

#[test]
fn blob_detected_at_its_scale() {
    for s in [3.0f64, 6.0] {
        let (w, h) = (128usize, 128usize);
        let px = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 - 63.5, (i / w) as f64 - 63.5);
                (60.0 + 150.0 * (-(x * x + y * y) / (2.0 * s * s)).exp()).round() as u8
            })
            .collect();
        let img = GreyImage::new(w, h, px).expect("sized");
        let f = extract(&img, SiftOptions::default());
        let best = f
            .keypoints
            .iter()
            .zip(&f.responses)
            .filter(|(k, _)| (k.x_px - 64.0).hypot(k.y_px - 64.0) < 1.0)
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map(|(k, _)| *k);
        let k = best.unwrap_or_else(|| panic!("no keypoint at the centre of blob sigma {s}"));
        // the scale-normalised Laplacian of a Gaussian blob of std s peaks at sigma = s
        assert!(
            (k.scale_px as f64 / s - 1.0).abs() < 0.2,
            "blob sigma {s}: keypoint scale {}",
            k.scale_px
        );
    }
}

#[test]
fn rotation_by_90_degrees_rotates_orientations() {
    let img = texture(200, 160, 7, 500);
    let (w, h) = (img.width(), img.height());
    // rotate 90 degrees clockwise on screen: (x, y) -> (h - 1 - y, x), new size h x w
    let mut rot = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            rot[x * h + (h - 1 - y)] = img.pixels()[y * w + x];
        }
    }
    let rimg = GreyImage::new(h, w, rot).expect("sized");
    let a = extract(&img, SiftOptions::default());
    let b = extract(&rimg, SiftOptions::default());
    assert!(a.len() > 100, "only {} features", a.len());
    // pixel centres: x' = h - y (COLMAP convention), y' = x
    let r = repeatability(
        &a,
        &b,
        |x, y| (h as f32 - y, x),
        1.0,
        std::f32::consts::FRAC_PI_2,
        1.5,
    );
    assert!(r >= 0.7, "rotation repeatability {r:.3}");
}

#[test]
fn half_size_image_halves_scales() {
    let img = texture(320, 240, 11, 220);
    let (w, h) = (img.width(), img.height());
    let mut small = vec![0u8; (w / 2) * (h / 2)];
    for y in 0..h / 2 {
        for x in 0..w / 2 {
            let p = |dx: usize, dy: usize| img.pixels()[(2 * y + dy) * w + 2 * x + dx] as u32;
            small[y * (w / 2) + x] = ((p(0, 0) + p(1, 0) + p(0, 1) + p(1, 1) + 2) / 4) as u8;
        }
    }
    let simg = GreyImage::new(w / 2, h / 2, small).expect("sized");
    let a = extract(&img, SiftOptions::default());
    let b = extract(&simg, SiftOptions::default());
    // keep the reference keypoints that are large enough to survive the reduction
    let big = Features {
        keypoints: a
            .keypoints
            .iter()
            .copied()
            .filter(|k| k.scale_px > 3.0)
            .collect(),
        ..Features::default()
    };
    assert!(big.len() > 30, "only {} large keypoints", big.len());
    let r = repeatability(&big, &b, |x, y| (x / 2.0, y / 2.0), 0.5, 0.0, 1.5);
    assert!(r >= 0.5, "scale repeatability {r:.3}");
}

#[test]
fn brightness_offset_and_gain_keep_features() {
    let img = texture(200, 150, 3, 160);
    let a = extract(&img, SiftOptions::default());
    // darker copy with an offset: DoG responses scale by 0.8, so compare keypoints that are
    // well above the peak threshold
    let px: Vec<u8> = img
        .pixels()
        .iter()
        .map(|&v| (v as f32 * 0.8 + 30.0).round() as u8)
        .collect();
    let b = extract(
        &GreyImage::new(img.width(), img.height(), px).expect("sized"),
        SiftOptions::default(),
    );
    let strong = Features {
        keypoints: a
            .keypoints
            .iter()
            .zip(&a.responses)
            .filter(|(_, &r)| r > 0.02)
            .map(|(k, _)| *k)
            .collect(),
        ..Features::default()
    };
    assert!(strong.len() > 30);
    let r = repeatability(&strong, &b, |x, y| (x, y), 1.0, 0.0, 0.5);
    assert!(r >= 0.9, "brightness repeatability {r:.3}");
    // descriptors of coinciding keypoints stay close
    let mut close = 0;
    let mut total = 0;
    for (k, d) in a.keypoints.iter().zip(&a.descriptors) {
        if let Some(j) = b.keypoints.iter().position(|o| {
            (o.x_px - k.x_px).hypot(o.y_px - k.y_px) < 0.3
                && angle_diff(o.orientation_rad, k.orientation_rad) < 0.05
        }) {
            total += 1;
            let dist: f64 = d
                .iter()
                .zip(&b.descriptors[j])
                .map(|(&p, &q)| (p as f64 - q as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            if dist < 60.0 {
                close += 1;
            }
        }
    }
    assert!(
        total > 30 && close as f64 >= 0.9 * total as f64,
        "{close}/{total}"
    );
}

#[test]
fn bands_and_threads_do_not_change_the_result() {
    let img = texture(300, 220, 5, 200);
    let whole = extract(&img, SiftOptions::default());
    let banded = extract(
        &img,
        SiftOptions {
            strip_budget_bytes: 1 << 20,
            ..SiftOptions::default()
        },
    );
    let threaded = extract(
        &img,
        SiftOptions {
            num_threads: 3,
            strip_budget_bytes: 1 << 20,
            ..SiftOptions::default()
        },
    );
    assert!(whole.len() > 100);
    assert_eq!(whole, banded);
    assert_eq!(whole, threaded);
}

#[test]
fn roi_matches_a_crop() {
    let img = texture(200, 160, 9, 150);
    let roi = Roi {
        x: 40,
        y: 30,
        width: 120,
        height: 100,
    };
    let with_roi = extract(
        &img,
        SiftOptions {
            roi: Some(roi),
            ..SiftOptions::default()
        },
    );
    let crop = img
        .crop(roi.x, roi.y, roi.width, roi.height)
        .expect("inside");
    let on_crop = extract(&crop, SiftOptions::default());
    assert!(!on_crop.is_empty());
    assert_eq!(with_roi.len(), on_crop.len());
    for (a, b) in with_roi.keypoints.iter().zip(&on_crop.keypoints) {
        assert_eq!(a.x_px, b.x_px + 40.0);
        assert_eq!(a.y_px, b.y_px + 30.0);
    }
    let bad = Extractor::new(SiftOptions {
        roi: Some(Roi {
            x: 190,
            y: 0,
            width: 20,
            height: 10,
        }),
        ..SiftOptions::default()
    })
    .expect("valid")
    .extract(&img);
    assert!(matches!(bad, Err(SiftError::RoiOutside { .. })));
}

#[test]
fn caps_limit_the_count() {
    let img = texture(320, 240, 13, 1200);
    let all = extract(&img, SiftOptions::default());
    assert!(all.len() > 300, "{}", all.len());
    let colmap = extract(&img, SiftOptions::colmap_with_max_features(100));
    // whole levels from the coarsest down until more than 100 keypoints: the largest scales
    assert!(colmap.len() >= 100 && colmap.len() < all.len());
    let min_kept = colmap
        .keypoints
        .iter()
        .map(|k| k.scale_px)
        .fold(f32::MAX, f32::min);
    let larger = all
        .keypoints
        .iter()
        .filter(|k| k.scale_px > min_kept * 1.3)
        .count();
    assert!(larger <= colmap.len());
    let grid = extract(
        &img,
        SiftOptions {
            max_num_features: 100,
            cap: mapdelta_sift::FeatureCap::Grid {
                cells_x: 4,
                cells_y: 3,
            },
            ..SiftOptions::default()
        },
    );
    assert_eq!(grid.len(), 100);
    // every cell of the 4x3 grid that has features in `all` gets some
    let cell = |x: f32, y: f32| ((x / 80.0) as usize).min(3) + 4 * ((y / 80.0) as usize).min(2);
    let mut seen_all = [false; 12];
    let mut seen_grid = [false; 12];
    for k in &all.keypoints {
        seen_all[cell(k.x_px, k.y_px)] = true;
    }
    for k in &grid.keypoints {
        seen_grid[cell(k.x_px, k.y_px)] = true;
    }
    assert_eq!(seen_all, seen_grid);
}

#[test]
fn odd_sizes_never_panic() {
    let mut ex = Extractor::new(SiftOptions::default()).expect("valid");
    let empty = GreyImage::new(0, 0, vec![]).expect("sized");
    assert!(matches!(
        ex.extract(&empty),
        Err(SiftError::EmptyImage { .. })
    ));
    let empty_row = GreyImage::new(5, 0, vec![]).expect("sized");
    assert!(matches!(
        ex.extract(&empty_row),
        Err(SiftError::EmptyImage { .. })
    ));
    for (w, h) in [
        (1, 1),
        (7, 3),
        (2, 2),
        (3, 7),
        (4000, 2),
        (2, 3000),
        (1, 500),
    ] {
        let px: Vec<u8> = (0..w * h).map(|i| ((i * 37) % 256) as u8).collect();
        let img = GreyImage::new(w, h, px).expect("sized");
        let f = ex.extract(&img).expect("odd size is not an error");
        assert_eq!(f.keypoints.len(), f.descriptors.len());
    }
    // a flat image has no features
    let flat = GreyImage::new(64, 48, vec![128; 64 * 48]).expect("sized");
    assert!(ex.extract(&flat).expect("flat").is_empty());
    // a wide strip with texture works
    let strip = texture(1500, 9, 1, 300);
    let f = ex.extract(&strip).expect("strip");
    assert_eq!(f.keypoints.len(), f.descriptors.len());
}

#[test]
fn bad_options_are_rejected() {
    for opts in [
        SiftOptions {
            num_octaves: 0,
            ..SiftOptions::default()
        },
        SiftOptions {
            first_octave: -2,
            ..SiftOptions::default()
        },
        SiftOptions {
            peak_threshold: f64::NAN,
            ..SiftOptions::default()
        },
        SiftOptions {
            num_threads: 0,
            ..SiftOptions::default()
        },
    ] {
        assert!(matches!(
            Extractor::new(opts),
            Err(SiftError::InvalidOption { .. })
        ));
    }
}
