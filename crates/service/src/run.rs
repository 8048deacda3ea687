//! `mapdelta run`: the service's life from start to exit.
//!
//! Start: every input is loaded and checked before the first frame (the map opened and
//! verified whole, the rig, the classifier and map-update policy, the journal recovered).
//! Then the MAVLink link, the camera folder watch and the pipeline start; `READY=1` goes to
//! systemd once the first HEARTBEAT has arrived. Frames flow camera → pair (with the live
//! telemetry, by CAMERA_TRIGGER sequence number) → compute → finish → journal (+ JSONL).
//! `WATCHDOG=1` is sent by the health loop only while the pipeline proves it moves (frames in
//! flight reach the journal within `stall_timeout_s`, or none are waiting); `STATUS=` says
//! frames per second, drops and pose quality.
//!
//! Stop (`shutdown` turns true: SIGTERM, SIGINT): the camera watch ends, the frames already
//! read go through every stage and are journaled, the journal is synced, and the service
//! returns within `shutdown_grace_s` (or with [`ServiceError::Grace`], every finished frame
//! still journaled).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mapdelta_map::Map;
use mapdelta_mav::live::{LinkConfig, LiveLink, MessageSink};
use mapdelta_mav::tlog::TlogWriter;
use mapdelta_mav::RigConfig;
use mapdelta_pipeline::config::CameraSource;
use mapdelta_pipeline::counters::CounterSnapshot;
use mapdelta_pipeline::labels::LabellerSetup;
use mapdelta_pipeline::runner::{run_pipeline, Incoming, PipelineParts, RunStats, Telemetry};
use mapdelta_pipeline::service_config::resolve;
use mapdelta_pipeline::{Detector, PipelineConfig};
use tokio::sync::{mpsc, watch};

use crate::camera::{CameraError, DirCamera};
use crate::journal_sink::JournalSink;
use crate::systemd;

/// Why the service could not start or did not stop cleanly.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// A config value cannot work (the key is named).
    #[error("{key}: {reason}")]
    Config {
        /// Dotted key.
        key: String,
        /// Why.
        reason: String,
    },
    /// The map cannot be opened or fails verification.
    #[error("the map {}: {source}", path.display())]
    Map {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: mapdelta_map::MapError,
    },
    /// The rig file.
    #[error(transparent)]
    Rig(#[from] mapdelta_mav::rig::RigError),
    /// The classifier or the map-update policy.
    #[error(transparent)]
    Labels(#[from] mapdelta_pipeline::labels::LabelError),
    /// The journal or the JSON-lines output.
    #[error(transparent)]
    Sink(#[from] mapdelta_pipeline::sink::SinkError),
    /// The MAVLink link could not be opened.
    #[error(transparent)]
    Link(#[from] mapdelta_mav::live::LinkError),
    /// The `.tlog` recording could not be started.
    #[error(transparent)]
    Record(#[from] mapdelta_mav::tlog::TlogError),
    /// The camera folder.
    #[error(transparent)]
    Camera(#[from] CameraError),
    /// The pipeline failed.
    #[error(transparent)]
    Pipeline(#[from] mapdelta_pipeline::runner::PipelineError),
    /// The frames in flight were not finished within `shutdown_grace_s`.
    #[error("the frames in flight did not finish within {grace_s} s of the stop ({in_flight} left); every finished frame is in the journal")]
    Grace {
        /// The grace period, seconds.
        grace_s: f64,
        /// Frames that had entered and were neither processed nor dropped.
        in_flight: u64,
    },
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct ServiceSummary {
    /// Frame counters.
    pub counters: CounterSnapshot,
    /// Time from start to READY (first HEARTBEAT), if it came.
    pub ready_after: Option<Duration>,
    /// The journal's next sequence number at exit.
    pub journal_records: Option<u64>,
}

/// The inputs resolved from the config (relative paths are taken from `config_dir`).
#[derive(Debug, Clone)]
pub struct ServicePaths {
    /// The map file.
    pub map: PathBuf,
    /// The rig file.
    pub rig: PathBuf,
    /// The journal's folder.
    pub journal: PathBuf,
    /// The camera folder.
    pub camera_dir: PathBuf,
    /// Where the classifier and policy paths of `[classify]` are taken from.
    pub config_dir: PathBuf,
    /// `[output] jsonl`.
    pub jsonl: Option<PathBuf>,
    /// `[mavlink] record_dir`.
    pub record_dir: Option<PathBuf>,
}

impl ServicePaths {
    /// Resolves the config's paths against `config_dir`.
    pub fn resolve(cfg: &PipelineConfig, config_dir: &Path) -> Result<Self, ServiceError> {
        let key = |e: mapdelta_config::InvalidKey| ServiceError::Config {
            key: e.key,
            reason: e.reason,
        };
        let camera_dir = match cfg.camera.source().map_err(key)? {
            CameraSource::Dir(d) => resolve(config_dir, &d),
            CameraSource::V4l2(dev) => {
                return Err(ServiceError::Config {
                    key: "camera.source".into(),
                    reason: format!(
                        "v4l2:{}: V4L2 capture is not in this build (see docs/pipeline.md); use dir:FOLDER with the camera driver writing files",
                        dev.display()
                    ),
                })
            }
        };
        Ok(Self {
            map: resolve(config_dir, &cfg.service.map),
            rig: resolve(config_dir, &cfg.service.rig),
            journal: resolve(config_dir, &cfg.service.state_dir).join("journal"),
            camera_dir,
            config_dir: config_dir.to_path_buf(),
            jsonl: cfg.output.jsonl.as_ref().map(|p| resolve(config_dir, p)),
            record_dir: cfg
                .mavlink
                .record_dir
                .as_ref()
                .map(|p| resolve(config_dir, p)),
        })
    }
}

/// Runs the service until `shutdown` turns true (see the module docs).
pub async fn run_service(
    cfg: PipelineConfig,
    paths: ServicePaths,
    mut shutdown: watch::Receiver<bool>,
) -> Result<ServiceSummary, ServiceError> {
    let started = Instant::now();
    let url = cfg
        .mavlink
        .mavlink_url()
        .map_err(|e| ServiceError::Config {
            key: e.key,
            reason: e.reason,
        })?;
    let map = open_map(&paths.map)?;
    let origin = map.origin();
    let rig = RigConfig::from_file(&paths.rig)?;
    let labeller = LabellerSetup::load(&cfg.classify, &paths.config_dir)?.map(Arc::new);
    let (sink, recovery) = JournalSink::open(
        &paths.journal,
        &cfg.journal,
        &cfg.service.vehicle_id,
        paths.jsonl.as_deref(),
    )?;
    tracing::info!(
        journal = %paths.journal.display(),
        records = recovery.records,
        torn_tail_bytes = recovery.torn_tail_bytes,
        damaged_segments = recovery.damaged.len(),
        "journal opened"
    );
    let detector = Detector::new(map, rig.camera.clone(), &cfg);
    let telemetry = Arc::new(Telemetry::new(cfg.ingest.clone(), origin));
    let stats = Arc::new(RunStats::default());

    // The MAVLink link: every message into the telemetry the pairing reads.
    let link_cfg = LinkConfig {
        url: url.clone(),
        system_id: cfg.mavlink.system_id,
        component_id: cfg.mavlink.component_id,
        timesync_interval_ms: cfg.mavlink.timesync_interval_ms,
        answer_timesync: true,
    };
    let link = LiveLink::connect(link_cfg).await?;
    let recorder = match &paths.record_dir {
        Some(dir) => {
            std::fs::create_dir_all(dir).map_err(|source| ServiceError::Config {
                key: "mavlink.record_dir".into(),
                reason: format!("{}: {source}", dir.display()),
            })?;
            Some(TlogWriter::create(&dir.join("flight.tlog"))?)
        }
        None => None,
    };
    tracing::info!(url = %url, "MAVLink link open");
    let (link_stop_tx, link_stop) = watch::channel(false);
    let sink_for_link: Arc<dyn MessageSink> = telemetry.clone();
    let link_task = tokio::spawn(link.run(sink_for_link, recorder, None, link_stop));

    // The camera: complete files in the folder become frames.
    let frame_queue = cfg.pipeline.frame_queue;
    let (src_tx, mut src_rx) = mpsc::channel(frame_queue);
    let camera = DirCamera::start(&paths.camera_dir, src_tx)?;
    tracing::info!(folder = %paths.camera_dir.display(), "watching the camera folder");
    let (frames_tx, frames_rx) = mpsc::channel::<Incoming>(frame_queue);
    let feed_stats = stats.clone();
    let mut feed_shutdown = shutdown.clone();
    let feed = tokio::spawn(async move {
        loop {
            let frame = tokio::select! {
                f = src_rx.recv() => f,
                _ = feed_shutdown.wait_for(|s| *s) => None,
            };
            let Some(frame) = frame else { break };
            feed_stats.counters.frame_in();
            let inc = Incoming::new(frame.load().await);
            if let Err(mpsc::error::TrySendError::Full(_)) = frames_tx.try_send(inc) {
                feed_stats
                    .counters
                    .dropped(mapdelta_pipeline::counters::DropReason::SourceQueueFull);
            }
        }
    });

    // Ready once the first HEARTBEAT is in; the health loop feeds the watchdog.
    let ready_after = Arc::new(std::sync::Mutex::new(None));
    let health = tokio::spawn(systemd::health_loop(
        telemetry.clone(),
        stats.clone(),
        camera.stats(),
        started,
        Duration::from_secs_f64(cfg.service.stall_timeout_s),
        ready_after.clone(),
        shutdown.clone(),
    ));

    let parts = PipelineParts {
        detector: Arc::new(detector),
        rig: Arc::new(rig),
        cfg: cfg.clone(),
        annotate_dir: None,
        labeller,
    };
    let pipeline = tokio::spawn(run_pipeline(
        frames_rx,
        telemetry.clone(),
        parts,
        Box::new(sink),
        stats.clone(),
    ));

    // Until the stop: then stop intake and give the frames in flight the grace period.
    let _ = shutdown.wait_for(|s| *s).await;
    tracing::info!("stopping: no new frames; finishing the frames in flight");
    systemd::notify_stopping();
    drop(camera);
    let grace = Duration::from_secs_f64(cfg.service.shutdown_grace_s);
    let finished = tokio::time::timeout(grace, async {
        let _ = feed.await;
        pipeline.await
    })
    .await;
    let _ = link_stop_tx.send(true);
    let _ = tokio::time::timeout(Duration::from_secs(2), link_task).await;
    health.abort();
    let counters = stats.counters.snapshot();
    let ready_after = ready_after.lock().ok().and_then(|g| *g);
    match finished {
        Err(_) => Err(ServiceError::Grace {
            grace_s: cfg.service.shutdown_grace_s,
            in_flight: in_flight(&counters),
        }),
        Ok(joined) => {
            joined.map_err(mapdelta_pipeline::runner::PipelineError::from)??;
            tracing::info!(
                frames_in = counters.frames_in,
                processed = counters.processed,
                dropped = counters.dropped_total(),
                "stopped"
            );
            Ok(ServiceSummary {
                counters,
                ready_after,
                journal_records: mapdelta_journal::read_records(&paths.journal, 0)
                    .ok()
                    .and_then(|r| r.last().map(|l| l.seq + 1)),
            })
        }
    }
}

/// Frames that entered and are neither processed nor dropped.
pub fn in_flight(c: &CounterSnapshot) -> u64 {
    c.frames_in
        .saturating_sub(c.processed)
        .saturating_sub(c.dropped_total())
}

/// Opens the map and verifies it whole before any frame.
fn open_map(path: &Path) -> Result<Map, ServiceError> {
    let (map, took) = Map::open_verified(path).map_err(|source| ServiceError::Map {
        path: path.to_path_buf(),
        source,
    })?;
    tracing::info!(map = %path.display(), points = map.len(), verify_ms = took.as_secs_f64() * 1e3, "map opened and verified");
    Ok(map)
}
