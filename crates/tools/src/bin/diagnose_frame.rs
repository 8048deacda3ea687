//! Diagnostics for one fixture frame: features inside / outside the ground-truth box, their
//! match status, and every DBSCAN candidate cluster with its score components.
//!
//! `cargo run --release -p mapdelta-tools --bin diagnose_frame -- FLIGHT SEQ [CONFIG] [MAP]`
//! (MAP as left by the `eval_fixture` tool).

use mapdelta_change::regions::candidate_regions;
use mapdelta_map::Map;
use mapdelta_mav::tlog::TlogReaderConfig;
use mapdelta_mav::{RigConfig, TelemetryState};
use mapdelta_pipeline::eval::{iou, GroundTruth};
use mapdelta_pipeline::stages::{decode_frame, extract_features};
use mapdelta_pipeline::{FlightDir, PipelineConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let fx = mapdelta_tools::chimney_fixture();
    let mut args = std::env::args().skip(1);
    let flight = args.next().unwrap_or_else(|| "change".into());
    let seq: u32 = args.next().unwrap_or_else(|| "0".into()).parse()?;
    let (cfg_path, map_path) = mapdelta_tools::config_and_map(&mut args);
    let cfg = PipelineConfig::from_file(&cfg_path)?;
    let rig = RigConfig::from_file(&fx.join("rig.toml"))?;
    let map = Map::open(&map_path)?;
    let dir = fx.join("flights").join(&flight);
    let f = FlightDir::open(&dir)?;
    let (msgs, _) = f.read_telemetry(TlogReaderConfig::default())?;
    let mut tel = TelemetryState::new(cfg.ingest.clone(), map.origin());
    for m in &msgs {
        tel.handle(m);
    }
    let row = f
        .frames
        .iter()
        .find(|r| r.seq == seq)
        .ok_or("no such frame")?;
    let paired = tel
        .pair_frame(seq, row.time_usec, &rig)
        .map_err(|e| e.to_string())?;
    let bytes = std::fs::read(dir.join(&row.filename))?;
    let decoded = decode_frame(&bytes, None).map_err(|e| e.to_string())?;
    let mut ex = mapdelta_sift::Extractor::new(cfg.sift.clone())?;
    let features = extract_features(&mut ex, &decoded.grey).map_err(|e| e.to_string())?;
    let unc = mapdelta_detect::PoseUncertainty {
        sigma_position_enu_m: paired.camera.sigma_center_enu_m.into(),
        sigma_attitude_rad: paired.camera.sigma_attitude_rad,
    };
    let fc = cfg.detect.clone();
    let d = mapdelta_detect::detect_frame(
        &map,
        &rig.camera,
        &paired.camera.cam_from_world,
        &unc,
        &features,
        &fc,
    )?;
    let gt = GroundTruth::from_file(&dir.join("ground_truth.json"))?;
    let boxes: Vec<[f64; 4]> = gt
        .frames
        .iter()
        .find(|g| g.seq == seq)
        .map(|g| g.objects.iter().map(|o| o.bbox).collect())
        .unwrap_or_default();
    println!(
        "frame {seq}: {} features, {} projected, {} matches (first pass {}), second pass {}",
        features.len(),
        d.projection.points.len(),
        d.matches.matches.len(),
        d.first_pass_matches,
        d.second_pass
    );
    let inside = |x: f32, y: f32, b: &[f64; 4]| {
        f64::from(x) >= b[0] && f64::from(x) < b[2] && f64::from(y) >= b[1] && f64::from(y) < b[3]
    };
    for b in &boxes {
        let n_in = features
            .keypoints
            .iter()
            .filter(|k| inside(k.x_px, k.y_px, b))
            .count();
        let matched_in = d
            .matches
            .matches
            .iter()
            .filter(|m| {
                features
                    .keypoints
                    .get(m.feature_index as usize)
                    .is_some_and(|k| inside(k.x_px, k.y_px, b))
            })
            .count();
        let proj_in = d
            .projection
            .points
            .iter()
            .filter(|p| inside(p.pixel_px[0], p.pixel_px[1], b))
            .count();
        let mut reasons = std::collections::BTreeMap::new();
        for (fi, r) in d
            .matches
            .unmatched_features
            .iter()
            .zip(&d.matches.unmatched_reasons)
        {
            if features
                .keypoints
                .get(*fi as usize)
                .is_some_and(|k| inside(k.x_px, k.y_px, b))
            {
                *reasons.entry(format!("{r:?}")).or_insert(0) += 1;
            }
        }
        println!("gt box {b:?}: features {n_in}, matched {matched_in}, projected points {proj_in}, unmatched reasons {reasons:?}");
    }
    let regions = &cfg.change.regions;
    let mut rc = regions.clone();
    rc.min_features = 0;
    rc.min_score = 0.0;
    let cands = candidate_regions(
        &features,
        &d.projection.points,
        &d.matches,
        (rig.camera.width_px(), rig.camera.height_px()),
        &rc,
    )?;
    for c in &cands {
        let b = c.bbox_px.map(f64::from);
        let best = boxes.iter().map(|g| iou(b, *g)).fold(0.0, f64::max);
        println!(
            "  cand {:?} n {:3} score {:.3} acc(default) {} iou {:.2} | exp_in {} seen_in {} front {} seen_rate {:.2} llr_occ {:.1} feat_in {} match_in {} match_rate {:.2} llr_match {:.1} expl {:.2}",
            c.bbox_px.map(|v| v.round() as i32), c.feature_count, c.score,
            c.feature_count >= regions.min_features && c.score >= regions.min_score, best,
            c.components.expected_inner, c.components.seen_inner, c.components.in_front_inner, c.components.frame_seen_rate,
            c.components.llr_occlusion, c.components.features_inner, c.components.matched_inner, c.components.frame_match_rate,
            c.components.llr_match, c.components.explained_share,
        );
    }
    Ok(())
}
