//! The running pipeline: stages as tasks connected by bounded channels, heavy compute on a
//! dedicated, named thread pool, the overload policy in front of the compute stage, and the
//! replay of a recorded flight.
//!
//! ```text
//!  frame source ──(bounded mpsc)──► pair ──► Mailbox (newest wins) ──► compute workers ──(bounded mpsc)──► sink
//!                                    ▲                                 (rayon pool "mapdelta-compute-N":
//!  MAVLink ingest ──► Telemetry (mutex, brief locks; watch of progress)   read, decode, SIFT, project,
//!                                                                         match, refine, regions, annotate)
//! ```
//!
//! The ingest task only takes the telemetry lock for one message at a time and never waits on
//! any other stage, so MAVLink ingest is never blocked by frames. Each frame carries a
//! `tracing` span (created at the source) through every stage; stage durations are recorded
//! per frame ([`StageTimes`]) and summarised as medians ([`StageStats`]).

use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mapdelta_geom::geodesy::Geodetic;
use mapdelta_mav::clock::MIN_UNIX_US;
use mapdelta_mav::ingest::IngestStats;
use mapdelta_mav::message::{StampedMessage, VehicleTime};
use mapdelta_mav::tlog::{TlogReaderConfig, TlogStats};
use mapdelta_mav::{IngestConfig, PairedFrame, PoseReject, RigConfig, TelemetryState};
use mapdelta_sift::Extractor;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::Instant;
use tracing::Instrument as _;

use crate::config::{OverloadPolicy, PipelineConfig};
use crate::counters::{
    micros, CounterSnapshot, Counters, DropReason, Stage, StageStats, StageTimes,
};
use crate::labels::{Labeller, LabellerSetup};
use crate::mailbox::{Mailbox, PutOutcome};
use crate::multiview::{HeldFrame, ParallaxWindow};
use crate::sink::{DetectionSink, FrameResult, RegionOut, SinkError};
use crate::source::{FlightDir, FrameData, FrameTime, SourceError, SourceFrame};
use crate::stages::{
    decode_frame, detect, draw_boxes, extract_features, Detector, FrameDrop, PoseSource,
};
use mapdelta_detect::parallax::View;

/// A pipeline failure (not a per-frame drop: those are counted).
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The frame or telemetry source failed.
    #[error(transparent)]
    Source(#[from] SourceError),
    /// The sink failed.
    #[error(transparent)]
    Sink(#[from] SinkError),
    /// A compute thread pool could not be created.
    #[error("cannot create the compute thread pool: {0}")]
    Pool(String),
    /// SIFT options were refused.
    #[error("SIFT: {0}")]
    Sift(String),
    /// The classifier or the map-update policy could not be loaded.
    #[error("classifier: {0}")]
    Classify(String),
    /// A compute job panicked (a bug: reported, the pipeline stops).
    #[error("a compute job panicked on frame {seq}")]
    Panicked {
        /// Frame.
        seq: u32,
    },
    /// A stage task failed to join.
    #[error("pipeline task failed: {0}")]
    Join(String),
}

/// A dedicated, named thread pool for heavy compute, awaited from async code without blocking
/// the reactor.
#[derive(Debug)]
pub struct ComputePool {
    pool: rayon::ThreadPool,
}

impl ComputePool {
    /// `threads` threads named `{prefix}-{i}`.
    pub fn new(threads: usize, prefix: &str) -> Result<Self, PipelineError> {
        let prefix = prefix.to_string();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .thread_name(move |i| format!("{prefix}-{i}"))
            .build()
            .map_err(|e| PipelineError::Pool(e.to_string()))?;
        Ok(Self { pool })
    }

    /// Runs `f` on the pool; `None` if it panicked.
    pub async fn run<R: Send + 'static>(
        &self,
        f: impl FnOnce() -> R + Send + 'static,
    ) -> Option<R> {
        let (tx, rx) = oneshot::channel();
        self.pool.spawn(move || {
            let r = std::panic::catch_unwind(AssertUnwindSafe(f));
            let _ = tx.send(r.ok());
        });
        rx.await.ok().flatten()
    }
}

/// What the pairing stage knows about the telemetry stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TelemetryProgress {
    /// Messages ingested.
    pub messages: u64,
    /// The stream ended (no newer samples will come).
    pub finished: bool,
}

/// The telemetry state shared between the ingest task and the pairing stage. Every access
/// holds the lock for one message or one pairing only.
#[derive(Debug)]
pub struct Telemetry {
    state: Mutex<TelemetryState>,
    progress: watch::Sender<TelemetryProgress>,
}

impl Telemetry {
    /// New state for a map whose ENU origin is `origin`.
    pub fn new(cfg: IngestConfig, origin: Geodetic) -> Self {
        Self {
            state: Mutex::new(TelemetryState::new(cfg, origin)),
            progress: watch::channel(TelemetryProgress::default()).0,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, TelemetryState> {
        // TelemetryState methods do not panic on input; a poisoned lock is still consistent
        // enough to pair (worst case a frame is dropped with a reason).
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Feeds one message (never waits on other stages).
    pub fn ingest(&self, m: &StampedMessage) {
        self.lock().handle(m);
        self.progress.send_modify(|p| p.messages += 1);
    }

    /// The stream ended.
    pub fn finish(&self) {
        self.progress.send_modify(|p| p.finished = true);
    }

    /// Ingest counters.
    pub fn stats(&self) -> IngestStats {
        self.lock().stats()
    }

    fn ready_for(&self, frame: &SourceFrame, rig: &RigConfig) -> bool {
        let s = self.lock();
        let trigger = match frame.time {
            FrameTime::Stamped(t) => VehicleTime::from_time_usec(t),
            FrameTime::Trigger => match s.trigger_time(frame.seq) {
                Ok(t) => t,
                Err(_) => return false,
            },
        };
        // The exposure is the trigger plus the rig's offset, on the same clock.
        let exposure = match trigger {
            VehicleTime::UnixUs(u) => rig.exposure_time_us(u).map(VehicleTime::UnixUs),
            VehicleTime::BootUs(b) => rig.exposure_time_us(b).map(VehicleTime::BootUs),
        };
        exposure.is_some_and(|e| s.pose_settled(e))
    }

    /// Pairs a frame with a pose: waits (up to `max_wait`) until telemetry newer than the
    /// exposure has arrived, so the pose is interpolated, then pairs or rejects with a reason.
    pub async fn pair(
        &self,
        frame: &SourceFrame,
        rig: &RigConfig,
        max_wait: Duration,
    ) -> Result<PairedFrame, PoseReject> {
        let deadline = Instant::now() + max_wait;
        let mut rx = self.progress.subscribe();
        loop {
            if self.ready_for(frame, rig) || rx.borrow_and_update().finished {
                break;
            }
            match tokio::time::timeout_at(deadline, rx.changed()).await {
                Ok(Ok(())) => continue,
                _ => break,
            }
        }
        let s = self.lock();
        match frame.time {
            FrameTime::Stamped(t) => s.pair_frame(frame.seq, t, rig),
            FrameTime::Trigger => s.pair_trigger(frame.seq, rig),
        }
    }
}

/// A frame entering the pipeline, with its span.
#[derive(Debug)]
pub struct Incoming {
    /// The frame.
    pub frame: SourceFrame,
    /// Its span (carried through every stage).
    pub span: tracing::Span,
}

impl Incoming {
    /// Wraps a source frame, creating its span.
    pub fn new(frame: SourceFrame) -> Self {
        let time_usec = match frame.time {
            FrameTime::Stamped(t) => t,
            FrameTime::Trigger => 0,
        };
        let span = tracing::info_span!("frame", seq = frame.seq, time_usec);
        Self { frame, span }
    }
}

/// A paired frame waiting for compute.
#[derive(Debug)]
struct Job {
    frame: SourceFrame,
    paired: PairedFrame,
    span: tracing::Span,
    times: StageTimes,
    enqueued: Instant,
}

/// Everything the stages share.
#[derive(Debug)]
pub struct PipelineParts<D: AsRef<[u8]>> {
    /// Map and detection parameters.
    pub detector: Arc<Detector<D>>,
    /// Camera and mount.
    pub rig: Arc<RigConfig>,
    /// Configuration (checked).
    pub cfg: PipelineConfig,
    /// Write annotated PNGs here.
    pub annotate_dir: Option<PathBuf>,
    /// The classify stage (`None`: regions stay unlabelled). Load it with
    /// [`LabellerSetup::load`] before starting, so a bad model fails at start.
    pub labeller: Option<Arc<LabellerSetup>>,
}

/// Counters and stage times of a run (shared, readable while it runs).
#[derive(Debug, Default)]
pub struct RunStats {
    /// Frame counters.
    pub counters: Counters,
    /// Stage times.
    pub stages: StageStats,
}

fn compute_job<D: AsRef<[u8]>>(
    det: &Detector<D>,
    extractor: &mut Extractor,
    job: Job,
    labeller: Option<&mut Labeller>,
    annotate_dir: Option<&std::path::Path>,
    require_size: bool,
) -> Result<Computed, FrameDrop> {
    let Job {
        frame,
        paired,
        mut times,
        ..
    } = job;
    let start = std::time::Instant::now();
    let decoded = times.time(Stage::Decode, || {
        let bytes = match &frame.data {
            FrameData::File(p) => std::fs::read(p)
                .map_err(|e| FrameDrop::new(DropReason::Read, format!("{}: {e}", p.display())))?,
            FrameData::Encoded(b) => b.clone(),
        };
        let size = require_size.then(|| (det.camera.width_px(), det.camera.height_px()));
        decode_frame(&bytes, size)
    })?;
    let features = times.time(Stage::Extract, || {
        extract_features(extractor, &decoded.grey)
    })?;
    let uncertainty = mapdelta_detect::PoseUncertainty {
        sigma_position_enu_m: paired.camera.sigma_center_enu_m.into(),
        sigma_attitude_rad: paired.camera.sigma_attitude_rad,
    };
    let outcome = detect(
        det,
        &paired.camera.cam_from_world,
        &uncertainty,
        &features,
        &mut times,
    )?;
    let hold = det.parallax.is_some();
    let mut regions: Vec<RegionOut> = outcome
        .regions
        .iter()
        .map(|r| RegionOut::new(r.bbox_px, r.feature_count, r.score, r.density))
        .collect();
    let mut annotated = None;
    let mut keep_rgb = None;
    if hold {
        // Classified and drawn when the multi-view stage has the final regions.
        if annotate_dir.is_some() || labeller.is_some() {
            keep_rgb = Some(decoded.rgb);
        }
    } else {
        if let Some(l) = labeller {
            times.time(Stage::Classify, || l.label(&decoded.rgb, &mut regions));
        }
        if let Some(dir) = annotate_dir {
            let boxes: Vec<[f32; 4]> = regions.iter().map(|r| r.bbox_px).collect();
            let path = dir.join(format!("{:04}.png", frame.seq));
            let mut rgb = decoded.rgb;
            let r = times.time(Stage::Annotate, || {
                draw_boxes(&mut rgb, &boxes, [255, 0, 0], 3);
                rgb.save(&path)
            });
            match r {
                Ok(()) => annotated = Some(path),
                Err(e) => {
                    tracing::warn!(path = %path.display(), error = %e, "annotated image not written")
                }
            }
        }
    }
    times.add(Stage::Compute, micros(start.elapsed()));
    let center = outcome.pose.center_in_a();
    let result = FrameResult {
        seq: frame.seq,
        exposure_time_us: paired.exposure_time_us,
        exposure_boot_us: paired.exposure_boot_us,
        frame_features: features.len(),
        projected_points: outcome.projection.points.len(),
        first_pass_matches: outcome.first_pass_matches,
        matches: outcome.matches.matches.len(),
        pose_source: if outcome.second_pass {
            PoseSource::Refined
        } else {
            PoseSource::Mavlink
        },
        altitude_source: paired.altitude_source,
        refine_inliers: outcome.refinement.as_ref().map(|r| r.inliers.len()),
        refine_rmse_px: outcome
            .refinement
            .as_ref()
            .map(|r| r.reprojection_rmse_px)
            .filter(|v| v.is_finite()),
        camera_center_enu_m: [center.x, center.y, center.z],
        regions,
        times,
        annotated,
    };
    if !hold {
        return Ok(Computed::Done(result));
    }
    let view = View::new(&det.camera, outcome.pose, &features, &outcome.matches)
        .map_err(|e| FrameDrop::new(DropReason::Detect, e.to_string()))?;
    Ok(Computed::Held(Box::new(HeldFrame {
        result,
        view,
        projection: outcome.projection.points,
        rgb: keep_rgb,
    })))
}

/// What a compute job produced: a finished frame, or one that waits for its successor.
#[derive(Debug)]
enum Computed {
    Done(FrameResult),
    Held(Box<HeldFrame>),
}

/// Runs the stages from `frames` to `sink` until the frame channel closes and every frame is
/// accounted for. Frames must already be counted as `frame_in` by the source.
pub async fn run_pipeline<D: AsRef<[u8]> + Send + Sync + 'static>(
    mut frames: mpsc::Receiver<Incoming>,
    telemetry: Arc<Telemetry>,
    parts: PipelineParts<D>,
    mut sink: Box<dyn DetectionSink>,
    stats: Arc<RunStats>,
) -> Result<(), PipelineError> {
    let p = &parts.cfg.pipeline;
    let workers = p.compute_workers;
    let pool = Arc::new(ComputePool::new(workers, "mapdelta-compute")?);
    let mut extractors = Vec::with_capacity(workers);
    for _ in 0..workers {
        extractors.push(
            Extractor::new(parts.cfg.sift.options())
                .map_err(|e| PipelineError::Sift(e.to_string()))?,
        );
    }
    let mailbox: Arc<Mailbox<Job>> = Arc::new(Mailbox::new(p.compute_queue, p.overload));
    let (result_tx, mut result_rx) =
        mpsc::channel::<(tracing::Span, Result<FrameResult, FrameDrop>)>(p.result_queue);

    // Pair stage.
    let pair_task = {
        let mailbox = mailbox.clone();
        let stats = stats.clone();
        let rig = parts.rig.clone();
        let max_wait = Duration::from_millis(p.max_pair_wait_ms);
        tokio::spawn(async move {
            while let Some(inc) = frames.recv().await {
                let Incoming { frame, span } = inc;
                let start = Instant::now();
                let paired = telemetry
                    .pair(&frame, &rig, max_wait)
                    .instrument(span.clone())
                    .await;
                let mut times = StageTimes::default();
                times.add(Stage::Pair, micros(start.elapsed()));
                match paired {
                    Err(reject) => {
                        stats.counters.dropped(DropReason::from(&reject));
                        span.in_scope(|| tracing::debug!(reason = reject.reason(), %reject, "frame dropped: no pose"));
                    }
                    Ok(paired) => {
                        stats.counters.paired();
                        let job = Job {
                            frame,
                            paired,
                            span,
                            times,
                            enqueued: Instant::now(),
                        };
                        match mailbox.put(job).await {
                            PutOutcome::Stored => {}
                            PutOutcome::Displaced(old) => {
                                stats.counters.dropped(DropReason::Overload);
                                old.span.in_scope(|| {
                                    tracing::debug!(
                                        "frame dropped: overload (a newer frame replaced it)"
                                    )
                                });
                            }
                            PutOutcome::Closed(j) => {
                                stats.counters.dropped(DropReason::Shutdown);
                                drop(j);
                            }
                        }
                    }
                }
            }
            mailbox.close();
        })
    };

    // Compute workers.
    let mut labellers = Vec::with_capacity(workers);
    for _ in 0..workers {
        labellers.push(match &parts.labeller {
            Some(setup) => Some(
                setup
                    .labeller()
                    .map_err(|e| PipelineError::Classify(e.to_string()))?,
            ),
            None => None,
        });
    }
    let mut worker_tasks = Vec::new();
    for (mut extractor, mut labeller) in extractors.into_iter().zip(labellers) {
        let mailbox = mailbox.clone();
        let pool = pool.clone();
        let det = parts.detector.clone();
        let tx = result_tx.clone();
        let annotate = parts.annotate_dir.clone();
        let require_size = p.require_camera_size;
        worker_tasks.push(tokio::spawn(async move {
            let mut window = ParallaxWindow::default();
            while let Some(mut job) = mailbox.take().await {
                job.times.add(Stage::Queue, micros(job.enqueued.elapsed()));
                let span = job.span.clone();
                let seq = job.frame.seq;
                let det = det.clone();
                let annotate = annotate.clone();
                let job_span = span.clone();
                let out = pool
                    .run(move || {
                        let r = job_span.in_scope(|| {
                            match compute_job(
                                &det,
                                &mut extractor,
                                job,
                                labeller.as_mut(),
                                annotate.as_deref(),
                                require_size,
                            ) {
                                Err(d) => Some(Err(d)),
                                Ok(Computed::Done(res)) => Some(Ok(res)),
                                Ok(Computed::Held(held)) => window
                                    .push(&det, *held, labeller.as_mut(), annotate.as_deref())
                                    .map(Ok),
                            }
                        });
                        (extractor, window, labeller, r)
                    })
                    .await;
                let Some((ex, w, l, r)) = out else {
                    return Err(PipelineError::Panicked { seq });
                };
                extractor = ex;
                window = w;
                labeller = l;
                if let Some(r) = r {
                    // A held frame leaves with the next frame's job: give it its own span.
                    let span = match &r {
                        Ok(res) if res.seq != seq => tracing::info_span!("frame", seq = res.seq),
                        _ => span,
                    };
                    if tx.send((span, r)).await.is_err() {
                        return Ok(());
                    }
                }
            }
            // End of stream: the last held frame, against its previous frame only.
            let out = pool
                .run(move || window.flush(&det, labeller.as_mut(), annotate.as_deref()))
                .await;
            if let Some(Some(res)) = out {
                let span = tracing::info_span!("frame", seq = res.seq);
                let _ = tx.send((span, Ok(res))).await;
            }
            Ok(())
        }));
    }
    drop(result_tx);

    // Sink stage (this task).
    let mut sink_result = Ok(());
    while let Some((span, r)) = result_rx.recv().await {
        match r {
            Ok(res) => {
                if sink_result.is_ok() {
                    sink_result = sink.frame(&res);
                }
                stats.stages.record(&res.times);
                stats.counters.processed(res.regions.len());
                span.in_scope(|| {
                    tracing::debug!(
                        features = res.frame_features,
                        matches = res.matches,
                        regions = res.regions.len(),
                        times_us = ?res.times.0,
                        "frame processed"
                    )
                });
            }
            Err(d) => {
                stats.counters.dropped(d.reason);
                span.in_scope(|| tracing::debug!(reason = d.reason.as_str(), message = %d.message, "frame dropped"));
            }
        }
    }
    let finish = sink.finish();
    pair_task
        .await
        .map_err(|e| PipelineError::Join(e.to_string()))?;
    for w in worker_tasks {
        w.await.map_err(|e| PipelineError::Join(e.to_string()))??;
    }
    sink_result?;
    finish?;
    Ok(())
}

/// Replay speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Speed {
    /// As fast as possible, every frame processed (back-pressure instead of drops).
    Max,
    /// Recorded timing scaled by this factor (1.0 = as flown); the overload policy applies.
    Factor(f64),
}

impl std::str::FromStr for Speed {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "max" {
            return Ok(Speed::Max);
        }
        match s.parse::<f64>() {
            Ok(f) if f.is_finite() && f > 0.0 => Ok(Speed::Factor(f)),
            _ => Err(format!(
                "speed must be `max` or a positive factor like 1.0, got {s:?}"
            )),
        }
    }
}

/// Result of a replay.
#[derive(Debug, Clone)]
pub struct RunSummary {
    /// Frame counters.
    pub counters: CounterSnapshot,
    /// Median and count per stage, µs.
    pub stage_medians_us: std::collections::BTreeMap<Stage, (u64, usize)>,
    /// Telemetry log reader counters.
    pub tlog: TlogStats,
    /// Telemetry ingest counters.
    pub ingest: IngestStats,
    /// Wall time, seconds.
    pub wall_s: f64,
}

impl std::fmt::Display for RunSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let c = &self.counters;
        writeln!(
            f,
            "frames in {}, paired {}, processed {}, dropped {}, detections {} ({:.1} s)",
            c.frames_in,
            c.paired,
            c.processed,
            c.dropped_total(),
            c.detections,
            self.wall_s
        )?;
        if !c.dropped.is_empty() {
            let parts: Vec<String> = c
                .dropped
                .iter()
                .map(|(r, n)| format!("{} {n}", r.as_str()))
                .collect();
            writeln!(f, "dropped by reason: {}", parts.join(", "))?;
        }
        writeln!(
            f,
            "telemetry: {} messages (bad crc {}, truncated {}, unknown {}), triggers {}",
            self.tlog.messages,
            self.tlog.bad_crc,
            self.tlog.truncated,
            self.tlog.unknown_message,
            self.ingest.triggers
        )?;
        let parts: Vec<String> = Stage::ALL
            .iter()
            .filter_map(|s| {
                self.stage_medians_us
                    .get(s)
                    .map(|(m, _)| format!("{} {:.1}", s.as_str(), *m as f64 / 1000.0))
            })
            .collect();
        write!(f, "median stage times (ms): {}", parts.join(", "))
    }
}

/// Replays a recorded flight through the pipeline. With [`Speed::Max`] the overload policy is
/// forced to [`OverloadPolicy::Block`] so that every frame is processed.
pub async fn replay_flight<D: AsRef<[u8]> + Send + Sync + 'static>(
    flight: &FlightDir,
    mut parts: PipelineParts<D>,
    speed: Speed,
    sink: Box<dyn DetectionSink>,
    stats: Arc<RunStats>,
) -> Result<RunSummary, PipelineError> {
    let wall = std::time::Instant::now();
    let tlog_cfg = TlogReaderConfig {
        filter: parts.cfg.ingest.filter,
        ..TlogReaderConfig::default()
    };
    let (messages, tlog_stats) = flight.read_telemetry(tlog_cfg)?;
    let frames = flight.source_frames();
    if speed == Speed::Max {
        parts.cfg.pipeline.overload = OverloadPolicy::Block;
    }
    let origin = parts.detector.map.origin();
    let telemetry = Arc::new(Telemetry::new(parts.cfg.ingest.clone(), origin));

    // Common time base of the recording: the earliest tlog stamp or frame time.
    let t0_us = messages
        .iter()
        .map(|m| m.recv_unix_us)
        .chain(frames.iter().filter_map(|f| match f.time {
            FrameTime::Stamped(t) if t >= MIN_UNIX_US => Some(t),
            _ => None,
        }))
        .min()
        .unwrap_or(0);
    let start = Instant::now();
    let at = move |t_us: u64, factor: f64| -> Instant {
        let rel_s = t_us.saturating_sub(t0_us) as f64 / 1e6 / factor;
        start + Duration::from_secs_f64(rel_s)
    };

    let ingest_task = {
        let telemetry = telemetry.clone();
        let stats = stats.clone();
        tokio::spawn(
            async move {
                for (i, m) in messages.iter().enumerate() {
                    match speed {
                        Speed::Factor(k) => tokio::time::sleep_until(at(m.recv_unix_us, k)).await,
                        Speed::Max => {
                            if i % 256 == 255 {
                                tokio::task::yield_now().await;
                            }
                        }
                    }
                    telemetry.ingest(m);
                    stats.counters.telemetry_message();
                }
                telemetry.finish();
            }
            .instrument(tracing::info_span!("mavlink_ingest")),
        )
    };

    let (frame_tx, frame_rx) = mpsc::channel::<Incoming>(parts.cfg.pipeline.frame_queue);
    let source_task = {
        let stats = stats.clone();
        tokio::spawn(async move {
            for f in frames {
                if let (Speed::Factor(k), FrameTime::Stamped(t)) = (speed, f.time) {
                    tokio::time::sleep_until(at(t, k)).await;
                }
                stats.counters.frame_in();
                let inc = Incoming::new(f);
                match speed {
                    Speed::Max => {
                        if frame_tx.send(inc).await.is_err() {
                            break;
                        }
                    }
                    Speed::Factor(_) => match frame_tx.try_send(inc) {
                        Ok(()) => {}
                        Err(mpsc::error::TrySendError::Full(inc)) => {
                            stats.counters.dropped(DropReason::SourceQueueFull);
                            inc.span
                                .in_scope(|| tracing::debug!("frame dropped: source queue full"));
                        }
                        Err(mpsc::error::TrySendError::Closed(_)) => break,
                    },
                }
            }
        })
    };

    let run = run_pipeline(frame_rx, telemetry.clone(), parts, sink, stats.clone()).await;
    source_task
        .await
        .map_err(|e| PipelineError::Join(e.to_string()))?;
    ingest_task.abort();
    let _ = ingest_task.await;
    run?;
    Ok(RunSummary {
        counters: stats.counters.snapshot(),
        stage_medians_us: stats.stages.medians(),
        tlog: tlog_stats,
        ingest: telemetry.stats(),
        wall_s: wall.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "multi_thread", worker_threads = 1)]
    async fn compute_pool_runs_on_named_threads_without_blocking_the_reactor() {
        let pool = ComputePool::new(1, "mapdelta-compute").expect("pool");
        let ticker = tokio::spawn(async {
            let mut ticks = 0u32;
            let start = std::time::Instant::now();
            while start.elapsed() < Duration::from_millis(150) {
                tokio::time::sleep(Duration::from_millis(10)).await;
                ticks += 1;
            }
            ticks
        });
        let name = tokio::time::timeout(
            Duration::from_secs(10),
            pool.run(|| {
                std::thread::sleep(Duration::from_millis(200));
                std::thread::current().name().map(str::to_string)
            }),
        )
        .await
        .expect("within 10 s");
        assert_eq!(name, Some(Some("mapdelta-compute-0".to_string())));
        let ticks = ticker.await.expect("join");
        assert!(ticks >= 5, "reactor starved: {ticks} ticks");
        let panicked = tokio::time::timeout(Duration::from_secs(10), pool.run(|| panic!("boom")))
            .await
            .expect("within 10 s");
        assert_eq!(panicked, None::<()>);
        // The pool survives a panicking job.
        let ok = tokio::time::timeout(Duration::from_secs(10), pool.run(|| 5))
            .await
            .expect("within 10 s");
        assert_eq!(ok, Some(5));
    }

    fn fixture() -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures/chimney")
    }

    #[tokio::test(start_paused = true)]
    async fn pairing_waits_for_telemetry_past_the_exposure_then_times_out() {
        let fx = fixture();
        if !fx.is_dir() {
            eprintln!("skipping: {} not present", fx.display());
            return;
        }
        let flight = FlightDir::open(&fx.join("flights/change")).expect("flight");
        let rig = Arc::new(RigConfig::from_file(&fx.join("rig.toml")).expect("rig"));
        let (msgs, _) = flight
            .read_telemetry(TlogReaderConfig::default())
            .expect("tlog");
        let origin = Geodetic {
            lat_deg: 30.2862,
            lon_deg: -97.7365,
            h_ellipsoid_m: 180.0,
        };
        let tel = Arc::new(Telemetry::new(IngestConfig::default(), origin));
        let frame = flight.source_frames()[3].clone();
        let FrameTime::Stamped(exposure) = frame.time else {
            panic!("stamped frame expected");
        };
        let split = msgs.partition_point(|m| m.recv_unix_us <= exposure);
        for m in &msgs[..split] {
            tel.ingest(m);
        }
        let (tel2, rig2, frame2) = (tel.clone(), rig.clone(), frame.clone());
        let waiting =
            tokio::spawn(async move { tel2.pair(&frame2, &rig2, Duration::from_secs(2)).await });
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert!(
            !waiting.is_finished(),
            "must wait for samples after the exposure"
        );
        for m in msgs.get(split..split + 100).unwrap_or(&[]) {
            tel.ingest(m);
        }
        let paired = tokio::time::timeout(Duration::from_secs(5), waiting)
            .await
            .expect("no timeout")
            .expect("join")
            .expect("paired");
        assert_eq!(paired.seq, 3);
        // Against the fixture's reported camera centre.
        let gt: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(fx.join("flights/change/ground_truth.json")).expect("gt"),
        )
        .expect("json");
        let c = &gt["frames"][3]["pose_reported"]["camera_center_enu"];
        let want = nalgebra::Vector3::new(
            c[0].as_f64().expect("x"),
            c[1].as_f64().expect("y"),
            c[2].as_f64().expect("z"),
        );
        let err_m = (paired.camera.center_enu_m - want).norm();
        assert!(err_m < 0.02, "camera centre off by {err_m} m");

        // The same frame by its trigger sequence number.
        let by_trigger = SourceFrame {
            time: FrameTime::Trigger,
            ..frame.clone()
        };
        let p2 = tokio::time::timeout(
            Duration::from_secs(5),
            tel.pair(&by_trigger, &rig, Duration::from_secs(1)),
        )
        .await
        .expect("no timeout")
        .expect("paired by trigger");
        assert_eq!(p2.exposure_time_us, paired.exposure_time_us);

        // A frame 10 s past the ingested telemetry: waits max_wait, then is rejected.
        let late = SourceFrame {
            seq: 99,
            time: FrameTime::Stamped(exposure + 10_000_000),
            data: FrameData::Encoded(Vec::new()),
        };
        let start = Instant::now();
        let r = tokio::time::timeout(
            Duration::from_secs(5),
            tel.pair(&late, &rig, Duration::from_millis(300)),
        )
        .await
        .expect("no timeout");
        assert_eq!(start.elapsed(), Duration::from_millis(300));
        let reject = r.expect_err("no pose 10 s after the last sample");
        assert_eq!(DropReason::from(&reject), DropReason::TooFarExtrapolation);
        // After the stream ends, pairing does not wait.
        tel.finish();
        let start = Instant::now();
        let r = tel.pair(&late, &rig, Duration::from_secs(3)).await;
        assert!(r.is_err());
        assert_eq!(start.elapsed(), Duration::ZERO);
        // Unknown trigger.
        let unknown = SourceFrame {
            seq: 4000,
            time: FrameTime::Trigger,
            data: FrameData::Encoded(Vec::new()),
        };
        let r = tel.pair(&unknown, &rig, Duration::from_secs(1)).await;
        assert_eq!(
            r.map(|p| p.seq).map_err(|e| DropReason::from(&e)),
            Err(DropReason::TriggerNotSeen)
        );
    }

    #[test]
    fn speed_parses() {
        assert_eq!("max".parse::<Speed>(), Ok(Speed::Max));
        assert_eq!("1.0".parse::<Speed>(), Ok(Speed::Factor(1.0)));
        assert_eq!("2".parse::<Speed>(), Ok(Speed::Factor(2.0)));
        assert!("0".parse::<Speed>().is_err());
        assert!("fast".parse::<Speed>().is_err());
        assert!("-1".parse::<Speed>().is_err());
    }
}
