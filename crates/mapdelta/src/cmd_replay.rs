//! `mapdelta replay`: replays a recorded flight (frames + MAVLink log) through the same
//! bounded pipeline the onboard daemon runs, writes detections as JSONL and prints a summary.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context as _;
use mapdelta_map::Map;
use mapdelta_mav::RigConfig;
use mapdelta_pipeline::eval::{score, GroundTruth};
use mapdelta_pipeline::labels::LabellerSetup;
use mapdelta_pipeline::runner::{replay_flight, PipelineParts, RunStats, Speed};
use mapdelta_pipeline::sink::{read_detections, JsonlSink};
use mapdelta_pipeline::{Detector, FlightDir, PipelineConfig};

/// Arguments of `mapdelta replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The binary map (.mdm, from `mapdelta map build`).
    #[arg(long)]
    map: PathBuf,
    /// Flight directory: frames.csv (seq,time_usec,filename), frames/, flight.tlog.
    #[arg(long)]
    flight: PathBuf,
    /// Camera-and-mount file (config/rig.toml shape).
    #[arg(long)]
    rig: PathBuf,
    /// Pipeline configuration (config/mapdelta.toml shape; default: built-in defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Detections output, one JSON record per line.
    #[arg(long)]
    out: PathBuf,
    /// Write annotated PNGs (boxes drawn) into this directory.
    #[arg(long)]
    annotate: Option<PathBuf>,
    /// `max`: every frame, as fast as possible (evaluation). A factor (1.0 = as flown): keeps
    /// the recorded timing, so the overload policy drops frames when compute is slower.
    #[arg(long, default_value = "1.0")]
    speed: Speed,
    /// Also score the detections against FLIGHT/ground_truth.json (IoU >= 0.5).
    #[arg(long)]
    eval: bool,
    /// Also write the summary (counters, stage medians, score) as JSON here.
    #[arg(long)]
    summary_json: Option<PathBuf>,
}

/// Runs `mapdelta replay`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = match &args.config {
        Some(p) => PipelineConfig::from_file(p).context("reading the pipeline config")?,
        None => PipelineConfig::default(),
    };
    let rig = RigConfig::from_file(&args.rig).context("reading the rig file")?;
    let flight = FlightDir::open(&args.flight).context("opening the flight")?;
    let map =
        Map::open(&args.map).with_context(|| format!("opening the map {}", args.map.display()))?;
    if let Some(dir) = &args.annotate {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating the annotation directory {}", dir.display()))?;
    }
    let sink = JsonlSink::create(&args.out).context("creating the detections file")?;
    let config_dir = args
        .config
        .as_deref()
        .and_then(|p| p.parent())
        .map(std::path::Path::to_path_buf)
        .unwrap_or_default();
    let labeller = LabellerSetup::load(&cfg.classify, &config_dir)
        .context("loading the classifier and the map-update policy ([classify])")?
        .map(Arc::new);
    let detector = Detector::new(map, rig.camera.clone(), &cfg);
    let parts = PipelineParts {
        detector: Arc::new(detector),
        rig: Arc::new(rig),
        cfg,
        annotate_dir: args.annotate.clone(),
        labeller,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("mapdelta-rt")
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let stats = Arc::new(RunStats::default());
    let summary = rt
        .block_on(replay_flight(
            &flight,
            parts,
            args.speed,
            Box::new(sink),
            stats,
        ))
        .with_context(|| format!("replaying {}", args.flight.display()))?;
    println!("{summary}");

    let speed = match args.speed {
        Speed::Max => "max".to_string(),
        Speed::Factor(f) => f.to_string(),
    };
    let stage_median_ms: std::collections::BTreeMap<String, f64> = summary
        .stage_medians_us
        .iter()
        .map(|(s, (m, _))| (s.as_str().to_string(), *m as f64 / 1000.0))
        .collect();
    let mut json = serde_json::json!({
        "flight": args.flight.display().to_string(),
        "speed": speed,
        "counters": summary.counters,
        "stage_median_ms": stage_median_ms,
        "wall_s": summary.wall_s,
    });
    if args.eval {
        let gt_path = args.flight.join("ground_truth.json");
        let gt = GroundTruth::from_file(&gt_path).context("reading the ground truth")?;
        let dets = read_detections(&args.out).context("reading the detections back")?;
        let s = score(&gt, &dets, 0.5);
        println!("score (IoU >= 0.5): {s}");
        json["score"] = serde_json::json!({
            "precision": s.precision(),
            "recall": s.recall(),
            "tp": s.tp(),
            "fp_change_frames": s.fp_change(),
            "fn": s.fn_(),
            "change_frames": s.change_frames(),
            "change_free_frames": s.change_free_frames(),
            "false_regions": s.false_regions(),
            "false_regions_per_change_free_frame": s.false_regions_per_change_free_frame(),
            "frames": s.frames,
        });
    }
    if let Some(p) = &args.summary_json {
        std::fs::write(p, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
