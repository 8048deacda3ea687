//! `mapdelta sim`: the thesis change-detection experiment, rebuilt (see `mapdelta-sim`).

use std::path::PathBuf;

use anyhow::Context;
use mapdelta_sim::{annotate, output, run_simulation, Scene, SimConfig};

/// Arguments of `mapdelta sim`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Noise level: 1, 2 or 3.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=3))]
    trial: u8,
    /// Prior map file (.mdm). Default: the chimney fixture's COLMAP model, compiled in memory.
    #[arg(long)]
    map: Option<PathBuf>,
    /// Fixture folder used when no --map is given.
    #[arg(long, default_value = "../shared/fixtures/chimney")]
    fixture: PathBuf,
    /// Seed of every random draw.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Number of frames (every third is change-free).
    #[arg(long, default_value_t = 12)]
    frames: usize,
    /// Output folder (created): detections.jsonl, ground_truth.json, frames/*.png.
    #[arg(long)]
    out: PathBuf,
    /// Write annotated PNGs of every frame to OUT/frames/.
    #[arg(long)]
    annotate: bool,
}

/// Runs `mapdelta sim`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let scene = match &args.map {
        Some(path) => Scene::from_map_file(path)?,
        None => Scene::from_fixture(&args.fixture).with_context(|| {
            format!(
                "building the default map from {} (pass --map FILE or --fixture DIR)",
                args.fixture.display()
            )
        })?,
    };
    let mut cfg = SimConfig::new(args.trial, args.seed)?;
    cfg.frames = args.frames;
    let run = run_simulation(&scene, &cfg)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    output::write_detections(&run, &args.out.join("detections.jsonl"))?;
    output::write_ground_truth(&run, &scene, &cfg, &args.out.join("ground_truth.json"))?;
    if args.annotate {
        let dir = args.out.join("frames");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let (w, h) = (scene.camera.width_px(), scene.camera.height_px());
        for f in &run.frames {
            annotate::write_png(f, w, h, &dir.join(format!("{:04}.png", f.seq)))?;
        }
    }
    let m = &run.metrics;
    outln!(
        "trial={} seed={} frames={} objects={} tp={} fp={} clean_frames={} clean_false_regions={}",
        args.trial,
        args.seed,
        run.frames.len(),
        m.ground_truth_objects,
        m.true_positives,
        m.false_positives,
        m.clean_frames,
        m.clean_false_regions
    );
    outln!("{}", m.summary_line());
    Ok(())
}
