//! `mapdelta replay`: replays a recorded flight (frames + MAVLink log) through the same
//! bounded pipeline the onboard daemon runs, writes detections as JSONL and prints a summary.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context as _;
use mapdelta_map::Map;
use mapdelta_mav::RigConfig;
use mapdelta_pipeline::eval::{score, score_changes, GroundTruth};
use mapdelta_pipeline::labels::LabellerSetup;
use mapdelta_pipeline::runner::{replay_flight_until, PipelineParts, RunStats, Speed};
use mapdelta_pipeline::sink::{read_records, ChangeRecord, JsonlSink};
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
    // Every input is read and checked before any output is touched.
    let cfg = match &args.config {
        Some(p) => PipelineConfig::from_file(p).context("reading the pipeline config")?,
        None => PipelineConfig::default(),
    };
    let rig = RigConfig::from_file(&args.rig).context("reading the rig file")?;
    let flight = FlightDir::open(&args.flight).context("opening the flight")?;
    let map = open_verified_map(&args.map)?;
    check_outputs(&args, &flight)?;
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
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let signal = rt.spawn(stop_on_signal(stop_tx));
    let summary = rt
        .block_on(replay_flight_until(
            &flight,
            parts,
            args.speed,
            Box::new(sink),
            stats,
            stop_rx,
        ))
        .with_context(|| format!("replaying {}", args.flight.display()))?;
    let interrupted = if signal.is_finished() {
        rt.block_on(signal).ok().flatten()
    } else {
        signal.abort();
        None
    };
    outln!("{summary}");
    if let Some(name) = interrupted {
        anyhow::bail!(
            "interrupted by {name} after {} of {} frames: the records of the {} frames done are in {}",
            summary.counters.frames_in,
            flight.frames.len(),
            summary.counters.processed,
            args.out.display()
        );
    }
    let (dets, changes) = read_records(&args.out).context("reading the detections back")?;
    let finals: Vec<&ChangeRecord> = changes.iter().filter(|c| c.change.is_final).collect();
    print_scene_summary(&finals);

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
        let s = score(&gt, &dets, 0.5);
        outln!("score (IoU >= 0.5): {s}");
        let c = score_changes(&gt, &changes, 0.5);
        outln!("changes against the ground truth (tracks within 0.5 m):\n{c}");
        json["changes_score"] = serde_json::to_value(&c)?;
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
    json["changes"] = serde_json::to_value(&finals)?;
    if let Some(p) = &args.summary_json {
        std::fs::write(p, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// Opens the map and verifies it whole (checksums, index, visibility, at least one point)
/// before any frame: a damaged map would give wrong detections without a word.
fn open_verified_map(path: &Path) -> anyhow::Result<Map> {
    let (map, took) = Map::open_verified(path)
        .with_context(|| format!("opening and verifying the map {}", path.display()))?;
    tracing::info!(map = %path.display(), points = map.len(), verify_ms = took.as_secs_f64() * 1e3, "map opened and verified");
    Ok(map)
}

/// Refuses outputs that are inputs (the map, the rig, the config, the flight's files) or
/// that would overwrite one another, before anything is written.
fn check_outputs(args: &Args, flight: &FlightDir) -> anyhow::Result<()> {
    let csv = flight.dir.join("frames.csv");
    let frames: Vec<PathBuf> = flight
        .frames
        .iter()
        .map(|r| flight.dir.join(&r.filename))
        .collect();
    let mut inputs: Vec<&Path> = vec![&args.map, &args.rig, &csv, &flight.tlog];
    if let Some(c) = &args.config {
        inputs.push(c);
    }
    inputs.extend(frames.iter().map(PathBuf::as_path));
    let gt = args.flight.join("ground_truth.json");
    inputs.push(&gt);
    mapdelta_files::check_output_not_input(&args.out, &inputs)?;
    if let Some(summary) = &args.summary_json {
        let mut with_out = inputs.clone();
        with_out.push(&args.out);
        mapdelta_files::check_output_not_input(summary, &with_out)?;
    }
    if let Some(dir) = &args.annotate {
        // Annotated images are `NNNN.png`, as frames may be named: never into their folder.
        let dirs: Vec<&Path> = frames.iter().filter_map(|p| p.parent()).collect();
        mapdelta_files::check_output_not_input(dir, &dirs)
            .context("choose an --annotate folder that holds no frame")?;
    }
    Ok(())
}

/// Turns `stop` on at the first SIGINT or SIGTERM and returns the signal's name; a second
/// one ends the process at once (what was flushed stays in the `.partial` file).
async fn stop_on_signal(stop: tokio::sync::watch::Sender<bool>) -> Option<&'static str> {
    use tokio::signal::unix::{signal, SignalKind};
    let (Ok(mut int), Ok(mut term)) = (
        signal(SignalKind::interrupt()),
        signal(SignalKind::terminate()),
    ) else {
        tracing::warn!("cannot listen for SIGINT/SIGTERM: an interrupted replay keeps only its .partial output");
        return std::future::pending().await;
    };
    let name = tokio::select! {
        _ = int.recv() => "SIGINT",
        _ = term.recv() => "SIGTERM",
    };
    tracing::warn!(signal = name, "stopping: finishing the frames already read");
    let _ = stop.send(true);
    tokio::spawn(async move {
        tokio::select! {
            _ = int.recv() => {}
            _ = term.recv() => {}
        }
        eprintln!("error: second signal: exiting now");
        std::process::exit(130);
    });
    Some(name)
}

/// What changed on the site, at a glance: one line per final change track.
fn print_scene_summary(finals: &[&ChangeRecord]) {
    outln!("changes found: {}", finals.len());
    for c in finals {
        let c = &c.change;
        let p = c.position_enu_m;
        let action = c
            .map_update
            .as_ref()
            .and_then(|m| m.get("action"))
            .and_then(|a| a.as_str())
            .unwrap_or("undecided");
        outln!(
            "  track {}: ENU [{:.2}, {:.2}, {:.2}] m  ({:.7}, {:.7}, {:.2} m)  sigma {:.3} m  \
             size [{:.2}, {:.2}, {:.2}] m  frames {} ({}-{})  label {}  map update: {}",
            c.track_id,
            p[0],
            p[1],
            p[2],
            c.lat_deg,
            c.lon_deg,
            c.h_ellipsoid_m,
            c.sigma_m,
            c.extent_m[0],
            c.extent_m[1],
            c.extent_m[2],
            c.frames_observed,
            c.first_frame,
            c.last_frame,
            c.label.as_deref().unwrap_or("-"),
            action,
        );
    }
}
