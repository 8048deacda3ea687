//! Writes, for every frame of the three chimney fixture flights, the evidence the region stage
//! sees as one JSON file: keypoints with their match status, the projected map points of the
//! final pass with their seen flag and depth, the final pose and the ground-truth boxes. For
//! offline study of the change score (e.g. in Python).
//!
//! `cargo run --release -p mapdelta-tools --bin dump_evidence -- OUT_DIR [CONFIG] [MAP]`
//! (MAP as left by the `eval_fixture` tool).

use std::path::PathBuf;

use mapdelta_map::Map;
use mapdelta_mav::tlog::TlogReaderConfig;
use mapdelta_mav::{RigConfig, TelemetryState};
use mapdelta_pipeline::eval::GroundTruth;
use mapdelta_pipeline::stages::{decode_frame, extract_features};
use mapdelta_pipeline::{FlightDir, PipelineConfig};
use serde_json::json;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let fx = mapdelta_tools::chimney_fixture();
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(
        args.next()
            .ok_or("usage: dump_evidence OUT_DIR [CONFIG] [MAP]")?,
    );
    let (cfg_path, map_path) = mapdelta_tools::config_and_map(&mut args);
    std::fs::create_dir_all(&out)?;
    let cfg = PipelineConfig::from_file(&cfg_path)?;
    let rig = RigConfig::from_file(&fx.join("rig.toml"))?;
    let map = Map::open(&map_path)?;
    let meta = map.visibility();
    let mut ex = mapdelta_sift::Extractor::new(cfg.sift.clone())?;
    let fc = cfg.detect.clone();
    for flight in ["change", "nochange", "lighting"] {
        let dir = fx.join("flights").join(flight);
        let f = FlightDir::open(&dir)?;
        let (msgs, _) = f.read_telemetry(TlogReaderConfig::default())?;
        let mut tel = TelemetryState::new(cfg.ingest.clone(), map.origin());
        for m in &msgs {
            tel.handle(m);
        }
        let gt = GroundTruth::from_file(&dir.join("ground_truth.json"))?;
        for row in &f.frames {
            let paired = tel
                .pair_frame(row.seq, row.time_usec, &rig)
                .map_err(|e| e.to_string())?;
            let bytes = std::fs::read(dir.join(&row.filename))?;
            let decoded = decode_frame(&bytes, None).map_err(|e| e.to_string())?;
            let features = extract_features(&mut ex, &decoded.grey).map_err(|e| e.to_string())?;
            let unc = mapdelta_detect::PoseUncertainty {
                sigma_position_enu_m: paired.camera.sigma_center_enu_m.into(),
                sigma_attitude_rad: paired.camera.sigma_attitude_rad,
            };
            let d = mapdelta_detect::detect_frame(
                &map,
                &rig.camera,
                &paired.camera.cam_from_world,
                &unc,
                &features,
                &fc,
            )?;
            let mut matched_to = vec![-1i64; features.len()];
            for m in &d.matches.matches {
                if let Some(slot) = matched_to.get_mut(m.feature_index as usize) {
                    *slot = i64::from(m.map_index);
                }
            }
            let mut reason = vec![String::new(); features.len()];
            for (fi, r) in d
                .matches
                .unmatched_features
                .iter()
                .zip(&d.matches.unmatched_reasons)
            {
                if let Some(slot) = reason.get_mut(*fi as usize) {
                    *slot = format!("{r:?}");
                }
            }
            let mut seen = vec![true; d.projection.points.len()];
            for &u in &d.matches.unseen_points {
                if let Some(s) = seen.get_mut(u as usize) {
                    *s = false;
                }
            }
            let kps: Vec<_> = features
                .keypoints
                .iter()
                .enumerate()
                .map(|(i, k)| {
                    json!([
                        k.x_px,
                        k.y_px,
                        k.scale_px,
                        k.orientation_rad,
                        matched_to[i],
                        reason[i]
                    ])
                })
                .collect();
            let cam_centre = d.pose.center_in_a();
            let proj: Vec<_> = d
                .projection
                .points
                .iter()
                .zip(&seen)
                .map(|(p, s)| {
                    let m = meta.get(p.map_index as usize);
                    json!([
                        p.map_index,
                        p.pixel_px[0],
                        p.pixel_px[1],
                        p.depth_m,
                        p.radius_px,
                        s,
                        m.map(|m| m.min_distance_m),
                        m.map(|m| m.max_distance_m),
                        m.map(|m| m.track_len),
                    ])
                })
                .collect();
            let boxes: Vec<_> = gt
                .frames
                .iter()
                .find(|g| g.seq == row.seq)
                .map(|g| {
                    g.objects
                        .iter()
                        .map(|o| json!({"bbox": o.bbox, "ignore": o.ignore}))
                        .collect()
                })
                .unwrap_or_default();
            let q = d.pose.rotation;
            let tr = d.pose.translation;
            let desc_hex: Vec<String> = features
                .descriptors
                .iter()
                .map(|dsc| dsc.iter().map(|b| format!("{b:02x}")).collect())
                .collect();
            let doc = json!({
                "cam_from_world_qvec_wxyz": [q.w, q.i, q.j, q.k],
                "cam_from_world_tvec": [tr.x, tr.y, tr.z],
                "descriptors_hex": desc_hex,
                "flight": flight,
                "seq": row.seq,
                "camera_center_enu_m": [cam_centre.x, cam_centre.y, cam_centre.z],
                "second_pass": d.second_pass,
                "keypoints": kps,
                "projected": proj,
                "gt": boxes,
            });
            let path = out.join(format!("{flight}-{:04}.json", row.seq));
            std::fs::write(&path, serde_json::to_vec(&doc)?)?;
            println!(
                "{}: {} features, {} matched, {} projected",
                path.display(),
                features.len(),
                d.matches.matches.len(),
                d.projection.points.len()
            );
        }
    }
    Ok(())
}
