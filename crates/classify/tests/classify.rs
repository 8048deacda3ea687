//! Integration tests of mapdelta-classify against the committed model, the scikit-image photos
//! and the onnxruntime / Pillow references made by `scripts/vectors/classify_make_fixtures.py`.

use std::path::{Path, PathBuf};

use mapdelta_classify::{
    resample_bilinear, ChangeTrack, Classification, Classifier, ClassifierConfig, ClassifyError,
    DecisionReason, MapUpdateAction, MapUpdatePolicy, PixelBox,
};
use serde_json::Value;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("..")
}

fn fixtures() -> PathBuf {
    workspace().join("tests").join("fixtures").join("classify")
}

fn default_config() -> ClassifierConfig {
    ClassifierConfig::mobilenet_v2(&ClassifierConfig::workspace_models_dir())
}

fn reference() -> Value {
    let text =
        std::fs::read_to_string(fixtures().join("reference_logits.json")).expect("reference json");
    serde_json::from_str(&text).expect("parse reference json")
}

fn image(name: &str) -> image::RgbImage {
    mapdelta_classify::load_rgb_image(&fixtures().join(name)).expect("fixture image")
}

fn max_abs_u8_diff(a: &image::RgbImage, b: &image::RgbImage) -> (u8, usize) {
    assert_eq!(a.dimensions(), b.dimensions());
    let mut max = 0u8;
    let mut count = 0usize;
    for (x, y) in a.as_raw().iter().zip(b.as_raw()) {
        let d = x.abs_diff(*y);
        max = max.max(d);
        count += usize::from(d != 0);
    }
    (max, count)
}

fn ref_logits(rec: &Value) -> Vec<f32> {
    rec["logits"]
        .as_array()
        .expect("logits")
        .iter()
        .map(|v| v.as_f64().expect("f64") as f32)
        .collect()
}

fn ref_top5(rec: &Value) -> Vec<usize> {
    rec["top5"]
        .as_array()
        .expect("top5")
        .iter()
        .map(|t| t["class_index"].as_u64().expect("index") as usize)
        .collect()
}

#[test]
fn same_input_as_onnxruntime_gives_same_top5_and_logits() {
    // The default plan runs its convolutions channel-last; the plain NCHW plan must agree too.
    assert!(default_config().channels_last_convs);
    check_against_onnxruntime(default_config());
    check_against_onnxruntime(ClassifierConfig {
        channels_last_convs: false,
        ..default_config()
    });
}

fn check_against_onnxruntime(config: ClassifierConfig) {
    let reference = reference();
    let layout = if config.channels_last_convs {
        "channels-last"
    } else {
        "nchw"
    };
    let mut classifier = Classifier::load(config).expect("load default model");
    assert_eq!(
        reference["model_sha256"],
        classifier.load_report().model_sha256.as_str()
    );
    let images: Vec<Value> = reference["images"].as_array().expect("images").clone();
    let inputs: Vec<_> = images
        .iter()
        .map(|r| image(r["ref224"].as_str().expect("name")))
        .collect();
    let results = classifier.classify(&inputs).expect("classify");
    for (rec, res) in images.iter().zip(&results) {
        let want = ref_logits(rec);
        assert_eq!(want.len(), res.logits.len());
        let max_diff = want
            .iter()
            .zip(&res.logits)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        eprintln!(
            "{} ({layout}): max |logit tract - onnxruntime| = {max_diff:e}",
            rec["name"]
        );
        assert!(
            max_diff < 1e-3,
            "{}: max |logit diff| {max_diff}",
            rec["name"]
        );
        assert_eq!(res.top_k_indices(5), ref_top5(rec), "{}", rec["name"]);
        let top = classifier.top_k(res, 5);
        for (ours, theirs) in top.iter().zip(rec["top5"].as_array().expect("top5")) {
            assert_eq!(ours.label, theirs["label"].as_str().expect("label"));
            let p = theirs["probability"].as_f64().expect("p") as f32;
            assert!(
                (ours.probability - p).abs() < 1e-4,
                "{} {} vs {p}",
                ours.label,
                ours.probability
            );
        }
    }
    // The shared README's expected top-1.
    assert_eq!(classifier.top_k(&results[0], 1)[0].label, "Egyptian cat");
    assert_eq!(classifier.top_k(&results[1], 1)[0].label, "espresso");
}

#[test]
fn rust_preprocessing_equals_pillow_reference() {
    let reference = reference();
    let classifier_config = default_config();
    for rec in reference["images"].as_array().expect("images") {
        let photo = image(rec["photo"].as_str().expect("photo"));
        // Whole image: resize shorter side to 256 + centre crop 224.
        let ours = mapdelta_classify::resize_shorter_then_centre_crop(
            &photo,
            classifier_config.resize_shorter_side_px,
            224,
            224,
        )
        .expect("prepare");
        // Bit-equal to Pillow: same coefficients, fixed point and pass order.
        let (max, count) = max_abs_u8_diff(&ours, &image(rec["ref224"].as_str().expect("ref")));
        assert!(
            max == 0,
            "{}: max uint8 diff {max} in {count} values",
            rec["name"]
        );
        // Box resample (region crops).
        let b: Vec<f64> = rec["crop_box_ltrb_px"]
            .as_array()
            .expect("box")
            .iter()
            .map(|v| v.as_f64().expect("f"))
            .collect();
        let window = PixelBox::new(b[0], b[1], b[2], b[3]).expect("box");
        let crop = resample_bilinear(&photo, window, 224, 224).expect("crop");
        let (max, count) =
            max_abs_u8_diff(&crop, &image(rec["crop_ref224"].as_str().expect("ref")));
        assert!(
            max == 0,
            "{} crop: max uint8 diff {max} in {count} values",
            rec["name"]
        );
    }
}

#[test]
fn own_preprocessing_of_photos_gives_reference_top5_and_batches_agree() {
    let reference = reference();
    let mut single = Classifier::load(default_config()).expect("load");
    let mut config = default_config();
    config.batch_sizes = vec![4, 2, 1];
    let mut batched = Classifier::load(config).expect("load batched");
    assert_eq!(batched.batch_sizes(), vec![4, 2, 1]);
    let mut inputs = Vec::new();
    for rec in reference["images"].as_array().expect("images") {
        let photo = image(rec["photo"].as_str().expect("photo"));
        let prepared = single.prepare_image(&photo).expect("prepare");
        let res = single
            .classify(std::slice::from_ref(&prepared))
            .expect("classify");
        assert_eq!(res[0].top_k_indices(5), ref_top5(rec), "{}", rec["name"]);
        inputs.push(prepared);
        // Region crops around the middle and a corner of the photo.
        let (w, h) = photo.dimensions();
        let (w, h) = (f64::from(w), f64::from(h));
        for region in [
            PixelBox::new(0.3 * w, 0.2 * h, 0.7 * w, 0.8 * h).expect("box"),
            PixelBox::new(0.0, 0.0, 20.0, 15.0).expect("box"),
        ] {
            inputs.push(single.prepare_region(&photo, region).expect("region"));
        }
    }
    // 6 crops: one batch of 4 then one of 2 vs six single runs.
    assert_eq!(inputs.len(), 6);
    let one_by_one = single.classify(&inputs).expect("singles");
    let together = batched.classify(&inputs).expect("batched");
    assert_eq!(together.len(), 6);
    for (a, b) in one_by_one.iter().zip(&together) {
        let d = a
            .logits
            .iter()
            .zip(&b.logits)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        eprintln!("batch 4/2 vs batch 1: max |logit diff| = {d:e}");
        assert!(d < 1e-3, "batched vs single logits differ by {d}");
    }
    // The centre crop of chelsea is still a cat (classes 281..=285).
    assert!((281..=285).contains(&one_by_one[1].top_k_indices(1)[0]));
    // An input of the wrong size is an error, not a panic.
    let wrong = image::RgbImage::new(100, 224);
    assert!(matches!(
        single.classify(&[wrong]),
        Err(ClassifyError::InputImageSize { index: 0, .. })
    ));
}

fn copy_model_to(dir: &Path, bytes: &[u8]) -> ClassifierConfig {
    let path = dir.join("model.onnx");
    std::fs::write(&path, bytes).expect("write model");
    let mut config = default_config();
    config.model_path = path;
    config
}

#[test]
fn bad_model_files_fail_at_load_with_clear_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let good = std::fs::read(default_config().model_path).expect("read model");

    let mut config = default_config();
    config.model_path = dir.path().join("missing.onnx");
    let err = Classifier::load(config).expect_err("missing");
    assert!(
        matches!(err, ClassifyError::Io { what: "model", .. }),
        "{err}"
    );
    assert!(err.to_string().contains("missing.onnx"));

    // Truncated, with the sha check: caught by the checksum.
    let config = copy_model_to(dir.path(), &good[..good.len() / 2]);
    let err = Classifier::load(config.clone()).expect_err("truncated");
    assert!(
        matches!(err, ClassifyError::ChecksumMismatch { size_bytes, .. } if size_bytes == good.len() as u64 / 2),
        "{err}"
    );
    // Truncated, without a sha: the ONNX parser rejects it.
    let mut config = config;
    config.model_sha256 = None;
    let err = Classifier::load(config).expect_err("truncated, no sha");
    assert!(matches!(err, ClassifyError::ModelParse { .. }), "{err}");
    assert!(err.to_string().contains("model.onnx"), "{err}");

    // Garbage of the right kind of size.
    let mut config = copy_model_to(dir.path(), &vec![0x5au8; 4096]);
    config.model_sha256 = None;
    assert!(matches!(
        Classifier::load(config),
        Err(ClassifyError::ModelParse { .. })
    ));

    // A valid file that is not the one the config names.
    let mut config = default_config();
    config.model_sha256 = Some("0".repeat(64));
    let err = Classifier::load(config).expect_err("wrong sha");
    assert!(
        matches!(err, ClassifyError::ChecksumMismatch { ref got, .. } if got == mapdelta_classify::DEFAULT_MODEL_SHA256),
        "{err}"
    );

    // A valid ONNX classifier with a [1, 3, 64, 64] input.
    let mut config = default_config();
    config.model_path = fixtures().join("wrong_input_shape.onnx");
    config.model_sha256 = None;
    let err = Classifier::load(config.clone()).expect_err("wrong shape");
    assert!(matches!(err, ClassifyError::InputShape { .. }), "{err}");
    assert!(err.to_string().contains("[batch, 3, 224, 224]"), "{err}");
    // The same model is fine when configured for its size.
    config.input_width_px = 64;
    config.input_height_px = 64;
    config.resize_shorter_side_px = 73;
    let mut small = Classifier::load(config.clone()).expect("tiny model loads with its own shape");
    assert_eq!(small.num_classes(), 1000);
    let out = small
        .classify(&[image::RgbImage::from_pixel(
            64,
            64,
            image::Rgb([10, 20, 30]),
        )])
        .expect("run tiny");
    assert_eq!(out[0].logits.len(), 1000);
    // ... but not with a batch plan it cannot take (its batch is fixed to 1).
    config.batch_sizes = vec![4, 1];
    assert!(matches!(
        Classifier::load(config),
        Err(ClassifyError::InputShape { .. })
    ));

    // Wrong input name.
    let mut config = default_config();
    config.input_name = "images".into();
    let err = Classifier::load(config).expect_err("wrong name");
    assert!(
        matches!(err, ClassifyError::InputNotFound { ref available, .. } if available == &["input".to_string()]),
        "{err}"
    );

    // Labels that do not fit the model.
    let labels = std::fs::read_to_string(default_config().labels_path).expect("labels");
    let short: String = labels.lines().take(999).map(|l| format!("{l}\n")).collect();
    let labels_path = dir.path().join("labels.txt");
    std::fs::write(&labels_path, short).expect("write labels");
    let mut config = default_config();
    config.labels_path = labels_path.clone();
    assert!(matches!(
        Classifier::load(config),
        Err(ClassifyError::LabelCount {
            expected: 1000,
            got: 999,
            ..
        })
    ));
    std::fs::write(&labels_path, "a\n\nb\n").expect("write labels");
    let mut config = default_config();
    config.labels_path = labels_path;
    assert!(matches!(
        Classifier::load(config),
        Err(ClassifyError::LabelEmpty { line: 2, .. })
    ));

    // Invalid configuration values.
    let mut config = default_config();
    config.batch_sizes = vec![4];
    assert!(
        matches!(Classifier::load(config), Err(ClassifyError::ConfigInvalid { ref field, .. }) if field == "batch_sizes")
    );
}

#[test]
fn documented_classifier_config_is_the_default() {
    let path = ClassifierConfig::workspace_models_dir().join("mobilenet_v2_imagenet1k_v1.toml");
    let parsed = ClassifierConfig::from_toml_file(&path).expect("parse models/*.toml");
    assert_eq!(parsed, default_config());
    let err = ClassifierConfig::from_toml_str("bogus = 1\n", Path::new("."), Path::new("x.toml"))
        .expect_err("unknown");
    assert!(
        matches!(err, ClassifyError::Config(ref e) if e.key == "bogus"),
        "{err}"
    );
}

fn policy() -> mapdelta_classify::CompiledPolicy {
    let path = MapUpdatePolicy::workspace_default_path();
    let policy =
        MapUpdatePolicy::from_toml_file(&path).expect("parse config/map_update_policy.toml");
    policy.compile(1000, &path).expect("compile policy")
}

fn one_hot(classes: &[(usize, f32)]) -> Classification {
    let mut logits = vec![-20f32; 1000];
    for (c, l) in classes {
        logits[*c] = *l;
    }
    Classification::from_logits(logits)
}

#[test]
fn default_policy_parses_and_decides_with_reasons() {
    let policy = policy();
    assert_eq!(policy.group_of(285), Some("animals"));
    assert_eq!(policy.group_of(817), Some("vehicles"));
    assert_eq!(policy.group_of(981), Some("people"));
    assert_eq!(policy.group_of(825), Some("structures"));
    assert_eq!(policy.group_of(967), None);

    // chelsea, classified for real: a confident animal -> no update.
    let mut classifier = Classifier::load(default_config()).expect("load");
    let cat = classifier
        .classify(&[image("chelsea_ref224.png")])
        .expect("classify")
        .remove(0);
    let mut track = ChangeTrack::new(1000);
    for _ in 0..5 {
        track.observe(&cat, 40, 200.0);
    }
    let d = policy.decide(&track.evidence());
    assert_eq!(d.action, MapUpdateAction::NoUpdate);
    assert!(
        matches!(d.reason, DecisionReason::TransientObject { ref group, group_probability } if group == "animals" && group_probability > 0.99)
    );

    // A stone wall (825): pending until seen in 3 frames, then an update.
    let wall = one_hot(&[(825, 5.0), (489, 4.0)]);
    let mut track = ChangeTrack::new(1000);
    track.observe(&wall, 30, 80.0);
    assert_eq!(
        policy.decide(&track.evidence()).action,
        MapUpdateAction::Pending
    );
    track.observe(&wall, 30, 80.0);
    track.observe(&wall, 30, 80.0);
    let d = policy.decide(&track.evidence());
    assert_eq!(d.action, MapUpdateAction::Update);
    assert!(
        matches!(d.reason, DecisionReason::StaticObject { ref group, .. } if group == "structures")
    );

    // Noise filters.
    let d = policy.decide(&mapdelta_classify::ChangeEvidence {
        probabilities: &wall.probabilities,
        feature_count: 3,
        region_extent_px: 80.0,
        frames_observed: 9,
    });
    assert!(matches!(
        d.reason,
        DecisionReason::TooFewFeatures {
            feature_count: 3,
            ..
        }
    ));
    let d = policy.decide(&mapdelta_classify::ChangeEvidence {
        probabilities: &wall.probabilities,
        feature_count: 30,
        region_extent_px: f64::NAN,
        frames_observed: 9,
    });
    assert!(matches!(d.reason, DecisionReason::RegionTooSmall { .. }));

    // Unknown (espresso, no group): update only when large.
    let coffee = one_hot(&[(967, 5.0)]);
    let small = policy.decide(&mapdelta_classify::ChangeEvidence {
        probabilities: &coffee.probabilities,
        feature_count: 30,
        region_extent_px: 50.0,
        frames_observed: 9,
    });
    assert_eq!(small.action, MapUpdateAction::NoUpdate);
    assert!(matches!(small.reason, DecisionReason::UnknownSmall { .. }));
    let large = policy.decide(&mapdelta_classify::ChangeEvidence {
        probabilities: &coffee.probabilities,
        feature_count: 30,
        region_extent_px: 150.0,
        frames_observed: 9,
    });
    assert_eq!(large.action, MapUpdateAction::Update);
    assert!(matches!(large.reason, DecisionReason::UnknownLarge { .. }));

    // Split over a group: three car classes each below 0.3 but 0.9 together -> vehicles.
    let car = one_hot(&[(817, 3.0), (511, 3.0), (751, 3.0), (967, 2.0)]);
    assert!(car.probabilities[817] < 0.3);
    let d = policy.decide(&mapdelta_classify::ChangeEvidence {
        probabilities: &car.probabilities,
        feature_count: 30,
        region_extent_px: 150.0,
        frames_observed: 9,
    });
    assert!(
        matches!(d.reason, DecisionReason::TransientObject { ref group, .. } if group == "vehicles"),
        "{d:?}"
    );
}

#[test]
fn policy_validation_names_the_field() {
    let path = Path::new("test.toml");
    let base =
        std::fs::read_to_string(MapUpdatePolicy::workspace_default_path()).expect("read policy");
    let unknown = format!("{base}\nmin_featur_count = 3\n");
    assert!(matches!(
        MapUpdatePolicy::from_toml_str(&unknown, path),
        Err(ClassifyError::Config(ref e)) if e.reason.contains("min_featur_count")
    ));
    let policy = MapUpdatePolicy::from_toml_str(&base, path).expect("parse");
    let err = policy
        .compile(300, path)
        .expect_err("index beyond 300 classes");
    assert!(
        matches!(err, ClassifyError::ConfigInvalid { ref field, .. } if field.starts_with("group[0]")),
        "{err}"
    );
    let mut twice = policy.clone();
    twice.groups[3].indices.push(285);
    let err = twice.compile(1000, path).expect_err("overlap");
    assert!(
        err.to_string()
            .contains("class 285 is already in group \"animals\""),
        "{err}"
    );
    let mut bad = policy;
    bad.groups[0].min_probability = 1.5;
    assert!(bad.compile(1000, path).is_err());
}
