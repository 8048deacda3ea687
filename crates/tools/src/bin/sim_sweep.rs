//! Runs the simulator over several seeds of each trial and prints per-trial figures (the
//! numbers recorded in docs/benchmarks.md). Usage:
//! `sim_sweep [SEEDS] [FRAMES] [TRIALS...]` (defaults: 20 seeds, 12 frames, trials 1 2 3).
//! Detector overrides from the environment: `SIM_SPHERE` (sphere points), `SIM_EPS`,
//! `SIM_MINPTS`, `SIM_MINSCORE`, `SIM_MINFEAT` (regions), `SIM_FIRST_PASS_MAX` (first-pass
//! feature count).

use mapdelta_sim::scene::default_fixture_dir;
use mapdelta_sim::{run_simulation, Scene, SimConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seeds: u64 = args.first().map_or(Ok(20), |s| s.parse())?;
    let frames: usize = args.get(1).map_or(Ok(12), |s| s.parse())?;
    let trials: Vec<u8> = if args.len() > 2 {
        args[2..]
            .iter()
            .map(|s| s.parse())
            .collect::<Result<_, _>>()?
    } else {
        vec![1, 2, 3]
    };
    let verbose = std::env::var_os("SIM_VERBOSE").is_some();
    let t0 = std::time::Instant::now();
    let scene = Scene::from_fixture(&default_fixture_dir())?;
    println!(
        "map: {} points, built in {:.2} s",
        scene.map.len(),
        t0.elapsed().as_secs_f64()
    );
    for trial in trials {
        let (mut tp, mut fp, mut gt, mut clean, mut clean_fp) = (0, 0, 0, 0, 0);
        let mut iou_sum = 0.0;
        let mut min_iou = f64::INFINITY;
        let t = std::time::Instant::now();
        for seed in 1..=seeds {
            let mut cfg = SimConfig::new(trial, seed)?;
            cfg.frames = frames;
            if let Some(v) = env_f64("SIM_SPHERE") {
                cfg.scene.sphere_points = v as usize;
            }
            if let Some(v) = env_f64("SIM_EPS") {
                cfg.regions.eps_px = v;
            }
            if let Some(v) = env_f64("SIM_MINPTS") {
                cfg.regions.min_points = v as usize;
            }
            if let Some(v) = env_f64("SIM_MINSCORE") {
                cfg.regions.min_score = v as f32;
            }
            if let Some(v) = env_f64("SIM_MINFEAT") {
                cfg.regions.min_features = v as usize;
            }
            if let Some(v) = env_f64("SIM_FIRST_PASS_MAX") {
                cfg.detector.first_pass_max_features = v as usize;
            }
            let run = run_simulation(&scene, &cfg)?;
            if let (Some(dir), 1) = (std::env::var_os("SIM_PNG_DIR"), seed) {
                let dir = std::path::PathBuf::from(dir);
                std::fs::create_dir_all(&dir)?;
                for f in &run.frames {
                    let path = dir.join(format!("trial{trial}_{:04}.png", f.seq));
                    mapdelta_sim::annotate::write_png(f, 1280, 720, &path)?;
                }
            }
            let m = run.metrics;
            tp += m.true_positives;
            fp += m.false_positives;
            gt += m.ground_truth_objects;
            clean += m.clean_frames;
            clean_fp += m.clean_false_regions;
            iou_sum += m.mean_iou * m.ground_truth_objects as f64;
            for f in &run.frames {
                for (r, iou) in f.detections() {
                    if !f.is_change_free() && iou >= 0.5 && iou < min_iou {
                        min_iou = iou;
                    }
                    if f.is_change_free() || iou < 0.5 {
                        let mut counts = [0usize; 3];
                        for &fi in &r.feature_indices {
                            match f.origins.get(fi as usize) {
                                Some(mapdelta_sim::FeatureOrigin::Map { .. }) => counts[0] += 1,
                                Some(mapdelta_sim::FeatureOrigin::Clutter) => counts[1] += 1,
                                _ => counts[2] += 1,
                            }
                        }
                        println!(
                            "  seed {seed} frame {} FP iou={iou:.3} bbox {:?} n={} [map,clutter,obj]={counts:?} score={:.4} {:?}",
                            f.seq, r.bbox_px, r.feature_count, r.score, r.components
                        );
                    }
                }
                if verbose {
                    let best = f
                        .candidates
                        .iter()
                        .zip(&f.candidate_iou)
                        .max_by(|a, b| a.1.total_cmp(b.1));
                    let nm = f.matches.matches.len();
                    println!(
                        "  seed {seed} frame {} clean={} feats={} matched={} proj={} cands={} best={:?}",
                        f.seq,
                        f.is_change_free(),
                        f.features.len(),
                        nm,
                        f.projected.len(),
                        f.candidates.len(),
                        best.map(|(r, iou)| (r.feature_count, r.score, *iou, r.accepted))
                    );
                    let top_other = f
                        .candidates
                        .iter()
                        .zip(&f.candidate_iou)
                        .filter(|(_, &iou)| iou < 0.3)
                        .max_by(|a, b| a.0.score.total_cmp(&b.0.score));
                    if let Some((r, _)) = top_other {
                        println!(
                            "     top non-object: n={} score={:.4} {:?}",
                            r.feature_count, r.score, r.components
                        );
                    }
                    if let Some((r, _)) = best {
                        println!("     object: {:?}", r.components);
                    }
                }
            }
            if m.recall < 1.0 {
                println!(
                    "  seed {seed}: missed objects: {}",
                    m.ground_truth_objects - m.true_positives
                );
            }
        }
        let precision = if tp + fp == 0 {
            1.0
        } else {
            tp as f64 / (tp + fp) as f64
        };
        let recall = if gt == 0 { 1.0 } else { tp as f64 / gt as f64 };
        println!(
            "trial {trial}: seeds={seeds} frames/seed={frames} objects={gt} tp={tp} fp={fp} \
             precision={precision:.4} recall={recall:.4} mean_iou={:.4} min_tp_iou={min_iou:.4} \
             clean_frames={clean} fp_per_clean_frame={:.4} time={:.1}s",
            iou_sum / gt.max(1) as f64,
            clean_fp as f64 / clean.max(1) as f64,
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

fn env_f64(name: &str) -> Option<f64> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}
