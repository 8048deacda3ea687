//! Replays the three chimney fixture flights at `--speed max` through the library pipeline
//! and prints per-frame diagnostics and the score (precision / recall / false regions).
//!
//! `cargo run --release -p mapdelta-tools --bin eval_fixture -- [CONFIG] [MAP]`
//! (MAP is built from the fixture's COLMAP model when it does not exist yet).

use std::path::Path;
use std::sync::Arc;

use mapdelta_map::Map;
use mapdelta_mav::RigConfig;
use mapdelta_pipeline::eval::{score, GroundTruth, Score};
use mapdelta_pipeline::runner::{replay_flight, PipelineParts, RunStats, Speed};
use mapdelta_pipeline::sink::MemorySink;
use mapdelta_pipeline::{Detector, FlightDir, PipelineConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let fx = mapdelta_tools::chimney_fixture();
    let mut args = std::env::args().skip(1);
    let (cfg_path, map_path) = mapdelta_tools::config_and_map(&mut args);
    if !map_path.is_file() {
        let origin = mapdelta_geom::geodesy::Geodetic {
            lat_deg: 30.2862,
            lon_deg: -97.7365,
            h_ellipsoid_m: 180.0,
        };
        let input = mapdelta_map::build::build_from_colmap(
            &fx.join("map/sparse"),
            &fx.join("map/database.db"),
            origin,
            &mut |_, _, _| {},
        )?;
        mapdelta_map::write_map_file(&input, &mapdelta_map::WriteOptions::default(), &map_path)?;
    }
    let cfg = PipelineConfig::from_file(&cfg_path)?;
    let rig = Arc::new(RigConfig::from_file(&fx.join("rig.toml"))?);
    let detector = Arc::new(Detector::new(
        Map::open(&map_path)?,
        rig.camera.clone(),
        &cfg,
    ));
    let cfg_dir = cfg_path.parent().unwrap_or(Path::new(".")).to_path_buf();
    let labeller =
        mapdelta_pipeline::labels::LabellerSetup::load(&cfg.classify, &cfg_dir)?.map(Arc::new);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let mut total = Score::default();
    for flight in ["change", "nochange", "lighting"] {
        let dir = fx.join("flights").join(flight);
        let f = FlightDir::open(&dir)?;
        let sink = MemorySink::default();
        let frames = sink.frames.clone();
        let parts = PipelineParts {
            detector: detector.clone(),
            rig: rig.clone(),
            cfg: cfg.clone(),
            annotate_dir: None,
            labeller: labeller.clone(),
        };
        let summary = rt.block_on(replay_flight(
            &f,
            parts,
            Speed::Max,
            Box::new(sink),
            Arc::new(RunStats::default()),
        ))?;
        println!("== {flight}\n{summary}");
        let gt = GroundTruth::from_file(&dir.join("ground_truth.json"))?;
        let results = frames.lock().map(|v| v.clone()).unwrap_or_default();
        let records: Vec<_> = results.iter().flat_map(|r| r.records()).collect();
        let s = score(&gt, &records, 0.5);
        for r in &results {
            let g = gt.frames.iter().find(|g| g.seq == r.seq);
            let fs = s.frames.iter().find(|x| x.seq == r.seq);
            println!(
                "  frame {:2}: features {:4} projected {:4} matches {:4} (first {:4}) {:?} inl {:?} rmse {:?} | regions {:?} | gt {:?} | {:?}",
                r.seq,
                r.frame_features,
                r.projected_points,
                r.matches,
                r.first_pass_matches,
                r.pose_source,
                r.refine_inliers,
                r.refine_rmse_px.map(|v| (v * 100.0).round() / 100.0),
                r.regions
                    .iter()
                    .map(|x| {
                        (
                            x.bbox_px.map(|v| v.round() as i32),
                            x.features,
                            (x.score * 1000.0).round() / 1000.0,
                            x.label.clone().unwrap_or_default(),
                            x.label_confidence.map(|c| (c * 100.0).round() / 100.0),
                            x.track_id,
                            x.map_update.as_ref().map(|d| d.action),
                        )
                    })
                    .collect::<Vec<_>>(),
                g.map(|g| g.objects.iter().map(|o| (o.bbox, o.ignore)).collect::<Vec<_>>()),
                fs.map(|x| (x.tp, x.fp, x.fn_, x.best_iou.clone())),
            );
        }
        println!("  score: {s}");
        total.merge(s);
    }
    println!("ALL: {total}");
    Ok(())
}
