//! The goals on a few seeds of each trial (the 20-seed figures are in
//! docs/benchmarks.md, made with `crates/tools/src/bin/sim_sweep.rs`): recall 1 and precision 1 at
//! IoU >= 0.5, mean IoU >= 0.7, no false region in change-free views.

use mapdelta_sim::scene::default_fixture_dir;
use mapdelta_sim::{run_simulation, Scene, SimConfig};

#[test]
fn trials_meet_the_goals_on_the_chimney_fixture() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let scene = Scene::from_fixture(&default_fixture_dir()).expect("fixture map");
    assert_eq!(scene.map.len(), 11347);
    for trial in 1..=3u8 {
        for seed in [101u64, 202] {
            let mut cfg = SimConfig::new(trial, seed).expect("config");
            cfg.frames = 9;
            let run = run_simulation(&scene, &cfg).expect("simulation");
            let m = run.metrics;
            let ctx = format!("trial {trial} seed {seed}: {m:?}");
            assert_eq!(m.ground_truth_objects, 6, "{ctx}");
            assert_eq!(m.clean_frames, 3, "{ctx}");
            assert_eq!(m.recall, 1.0, "{ctx}");
            assert_eq!(m.precision, 1.0, "{ctx}");
            assert!(m.mean_iou >= 0.7, "{ctx}");
            assert_eq!(m.clean_false_regions, 0, "{ctx}");
            // The trial noise really is applied: features in view vs map points in view.
            for f in &run.frames {
                let map_feats = f
                    .origins
                    .iter()
                    .filter(|o| matches!(o, mapdelta_sim::FeatureOrigin::Map { .. }))
                    .count() as f64;
                let kept = map_feats / f.map_points_in_view as f64;
                assert!(
                    kept < 1.0 - cfg.trial.delete_share + 0.02,
                    "{ctx}: frame {} keeps {kept}",
                    f.seq
                );
            }
        }
    }
}

#[test]
fn outputs_follow_the_fixture_schema() {
    mapdelta_testdata::require_shared!("fixtures/chimney");
    let scene = Scene::from_fixture(&default_fixture_dir()).expect("fixture map");
    let mut cfg = SimConfig::new(2, 7).expect("config");
    cfg.frames = 3;
    let run = run_simulation(&scene, &cfg).expect("simulation");
    let dets = mapdelta_sim::output::detection_records(&run);
    assert!(!dets.is_empty());
    for d in &dets {
        for key in [
            "frame",
            "time_usec",
            "bbox",
            "features",
            "score",
            "label",
            "label_confidence",
        ] {
            assert!(d.get(key).is_some(), "missing {key} in {d}");
        }
        assert_eq!(d["bbox"].as_array().map(Vec::len), Some(4));
        assert!(d["label"].is_null());
    }
    let gt = mapdelta_sim::output::ground_truth(&run, &scene, &cfg);
    for key in [
        "scene",
        "flight",
        "seed",
        "geo_origin",
        "camera",
        "change_present",
        "pose_noise",
        "objects",
        "frames",
    ] {
        assert!(gt.get(key).is_some(), "missing {key}");
    }
    let frames = gt["frames"].as_array().expect("frames");
    assert_eq!(frames.len(), 3);
    for f in frames {
        for key in ["seq", "time_usec", "pose_true", "pose_reported", "objects"] {
            assert!(f.get(key).is_some(), "missing frames[].{key}");
        }
        for key in [
            "camera_center_enu",
            "q_world_from_camera_wxyz",
            "colmap_qvec_wxyz",
            "colmap_tvec",
        ] {
            assert!(f["pose_true"].get(key).is_some(), "missing pose_true.{key}");
        }
    }
    // Frame 2 is change-free, frames 0 and 1 show the sphere.
    assert_eq!(frames[2]["objects"].as_array().map(Vec::len), Some(0));
    assert_eq!(frames[0]["objects"].as_array().map(Vec::len), Some(1));
    // The annotated picture renders at the camera size.
    let img = mapdelta_sim::annotate::render(&run.frames[0], 1280, 720);
    assert_eq!((img.width(), img.height()), (1280, 720));
}
