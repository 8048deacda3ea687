//! Output files of a run: `detections.jsonl` (one detection record per line) and
//! `ground_truth.json` (the fixture flights' schema, where it applies to a simulation).

use std::io::Write;
use std::path::Path;

use mapdelta_geom::geodesy::LocalTangentFrame;
use mapdelta_geom::rotation::wxyz_from_quat;
use serde_json::{json, Value};

use crate::view::SimRun;
use crate::{Scene, SimConfig, SimError};

/// One detection record per accepted region:
/// `{"frame", "time_usec", "bbox", "features", "score", "label": null, "label_confidence":
/// null}` plus diagnostics (`density`, `iou`, `clean`, score components).
pub fn detection_records(run: &SimRun) -> Vec<Value> {
    let mut out = Vec::new();
    for f in &run.frames {
        for (r, iou) in f.detections() {
            let c = &r.components;
            out.push(json!({
                "frame": f.seq,
                "time_usec": f.time_usec,
                "bbox": r.bbox_px.map(round3),
                "features": r.feature_count,
                "score": round6(f64::from(r.score)),
                "label": null,
                "label_confidence": null,
                "density": round6(f64::from(r.density)),
                "iou": round6(iou),
                "llr_occlusion": round6(c.llr_occlusion),
                "llr_match": round6(c.llr_match),
                "expected_inner": c.expected_inner,
                "seen_inner": c.seen_inner,
            }));
        }
    }
    out
}

/// Writes `detections.jsonl`.
pub fn write_detections(run: &SimRun, path: &Path) -> Result<(), SimError> {
    let mut text = String::new();
    for rec in detection_records(run) {
        text.push_str(&rec.to_string());
        text.push('\n');
    }
    write_file(path, text.as_bytes())
}

fn pose_json(pose: &mapdelta_detect::refine::CamFromWorld) -> Value {
    let q_wc = pose.rotation.inverse();
    let c = pose.center_in_a();
    json!({
        "camera_center_enu": [c.x, c.y, c.z],
        "q_world_from_camera_wxyz": wxyz_from_quat(&q_wc),
        "colmap_qvec_wxyz": wxyz_from_quat(&pose.rotation),
        "colmap_tvec": [pose.translation.x, pose.translation.y, pose.translation.z],
    })
}

/// The ground truth document (fixture schema: `scene`, `flight`, `seed`, `geo_origin`,
/// `camera`, `change_present`, `pose_noise`, `objects`, `frames` with `pose_true`,
/// `pose_reported` and per-frame `objects` boxes), plus the simulation's `trial` parameters.
pub fn ground_truth(run: &SimRun, scene: &Scene, cfg: &SimConfig) -> Value {
    let origin = scene.map.origin();
    let ltf = LocalTangentFrame::new(origin);
    let c = nalgebra::Vector3::from(cfg.scene.sphere_center_enu_m);
    let g = ltf.geodetic_from_enu(&c);
    let d = cfg.scene.sphere_radius_m * 2.0;
    let frames: Vec<Value> = run
        .frames
        .iter()
        .map(|f| {
            let objects: Vec<Value> = f
                .gt_bbox_px
                .iter()
                .map(|b| {
                    json!({
                        "id": 1,
                        "bbox": b.map(round3),
                        "ignore": f.gt_ignore,
                        "object_features": f.origins.iter()
                            .filter(|o| matches!(o, crate::FeatureOrigin::Object)).count(),
                    })
                })
                .collect();
            json!({
                "seq": f.seq,
                "time_usec": f.time_usec,
                "filename": format!("frames/{:04}.png", f.seq),
                "lighting_changed": false,
                "clean": f.clean,
                "pose_true": pose_json(&f.pose_true),
                "pose_reported": pose_json(&f.pose_reported),
                "map_points_in_view": f.map_points_in_view,
                "features": f.features.len(),
                "objects": objects,
            })
        })
        .collect();
    let cam = &scene.camera;
    json!({
        "format": "mapdelta-ground-truth/1",
        "scene": "chimney-sim",
        "flight": format!("sim-trial{}", cfg.trial.trial),
        "seed": cfg.seed,
        "map": scene.source,
        "geo_origin": {"lat_deg": origin.lat_deg, "lon_deg": origin.lon_deg,
                       "h_ellipsoid_m": origin.h_ellipsoid_m},
        "camera": {"model": cam.model().name(), "width": cam.width_px(), "height": cam.height_px(),
                   "params": cam.params()},
        "change_present": true,
        "lighting": {"changed": false},
        "pose_noise": {"position_sigma_m": cfg.pose_sigma_position_m,
                       "attitude_sigma_deg": cfg.pose_sigma_attitude_rad.to_degrees()},
        "trial": {"trial": cfg.trial.trial, "add_share": cfg.trial.add_share,
                  "delete_share": cfg.trial.delete_share,
                  "position_sigma_m": cfg.trial.position_sigma_m,
                  "descriptor_noise": cfg.trial.descriptor_noise},
        "bbox_convention": "[x_min, y_min, x_max, y_max] pixels, origin at the image's top-left corner; tight box of the object's projected silhouette, clipped to the image",
        "objects": [{
            "id": 1, "name": "sim_sphere", "type": "sphere",
            "center_enu": [c.x, c.y, c.z],
            "center_geodetic": {"lat_deg": g.lat_deg, "lon_deg": g.lon_deg,
                                "h_ellipsoid_m": g.h_ellipsoid_m},
            "size_m": [d, d, d], "radius_m": cfg.scene.sphere_radius_m, "yaw_deg": 0.0,
            "feature_points": cfg.scene.sphere_points,
        }],
        "frames": frames,
    })
}

/// Writes `ground_truth.json`.
pub fn write_ground_truth(
    run: &SimRun,
    scene: &Scene,
    cfg: &SimConfig,
    path: &Path,
) -> Result<(), SimError> {
    let text =
        serde_json::to_string_pretty(&ground_truth(run, scene, cfg)).map_err(|e| SimError::Io {
            path: path.to_path_buf(),
            action: "encode JSON",
            source: std::io::Error::other(e),
        })?;
    write_file(path, text.as_bytes())
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SimError> {
    let io = |action| {
        let p = path.to_path_buf();
        move |source| SimError::Io {
            path: p,
            action,
            source,
        }
    };
    let mut f = std::fs::File::create(path).map_err(io("create"))?;
    f.write_all(bytes).map_err(io("write"))?;
    Ok(())
}

fn round3(v: impl Into<f64>) -> f64 {
    (v.into() * 1e3).round() / 1e3
}

fn round6(v: f64) -> f64 {
    (v * 1e6).round() / 1e6
}
