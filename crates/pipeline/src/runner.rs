//! The running pipeline: stages as tasks connected by bounded channels, heavy compute on a
//! dedicated, named thread pool, the overload policy in front of the compute stage, and the
//! replay of a recorded flight. I/O happens only at the ends: the source reads the image
//! bytes, the sinks write records and images.
//!
//! ```text
//!  source (reads bytes) ─(mpsc)─► pair ─► Mailbox (newest wins) ─► compute workers ─(mpsc)─► finish ─(mpsc)─► sinks
//!                                  ▲                               decode, SIFT, project,     multi-view,    records (JSONL),
//!  MAVLink ingest ─► Telemetry ────┘                               match, refine, regions     classify,      annotated PNGs
//!   (mutex, brief locks; watch of progress)                        (pool "mapdelta-compute-N") draw boxes
//!                                                                                              (in order)
//! ```
//!
//! [`run_pipeline`] composes the stage functions: `pair_stage`, `compute_stage` (one per
//! [`Worker`]), `finish_stage` ([`Finisher`], one, in the order the workers took the frames)
//! and `sink_stage`. The ingest task only takes the telemetry lock for one message at a time
//! and never waits on any other stage, so MAVLink ingest is never blocked by frames. Each
//! frame carries a `tracing` span (created at the source) through every stage; stage
//! durations are recorded per frame ([`StageTimes`]) and summarised as medians
//! ([`StageStats`]).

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
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::Instant;
use tracing::Instrument as _;

use crate::config::{OverloadPolicy, PipelineConfig};
use crate::counters::{
    micros, CounterSnapshot, Counters, DropReason, Stage, StageStats, StageTimes,
};
use crate::finish::{Finisher, Reorder};
use crate::labels::{LabelError, LabellerSetup};
use crate::mailbox::{Mailbox, PutOutcome};
use crate::sink::{DetectionSink, FrameResult, ImageSink, PngDirSink, SinkError};
use crate::source::{FlightDir, FrameBytes, FrameTime, SourceError, SourceFrame};
use crate::stages::{Detector, FrameDrop, FrameWithImage};
use crate::worker::{Computed, Worker};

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
    Pool(#[source] rayon::ThreadPoolBuildError),
    /// SIFT options were refused.
    #[error("SIFT: {0}")]
    Sift(#[source] mapdelta_sift::SiftError),
    /// The classifier or the map-update policy could not be loaded.
    #[error("classifier: {0}")]
    Classify(#[from] LabelError),
    /// The change tracker's parameters were refused (`[change.track]`).
    #[error("[change.track]: {0}")]
    Track(#[source] mapdelta_change::ChangeError),
    /// A compute job panicked (a bug: reported, the pipeline stops).
    #[error("a compute job panicked on frame {seq}")]
    Panicked {
        /// Frame.
        seq: u32,
    },
    /// A stage task failed to join.
    #[error("pipeline task failed: {0}")]
    Join(#[from] tokio::task::JoinError),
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
            .map_err(PipelineError::Pool)?;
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

    /// Runs `f` on the pool with `state` moved in, and hands the state back with the result
    /// (how a stage's scratch state travels to the pool thread); `None` if it panicked (the
    /// state is lost).
    pub async fn run_with<S: Send + 'static, R: Send + 'static>(
        &self,
        mut state: S,
        f: impl FnOnce(&mut S) -> R + Send + 'static,
    ) -> Option<(S, R)> {
        self.run(move || {
            let r = f(&mut state);
            (state, r)
        })
        .await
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

    /// Progress of the stream (messages ingested, finished); a receiver sees every change.
    pub fn progress(&self) -> watch::Receiver<TelemetryProgress> {
        self.progress.subscribe()
    }

    fn ready_for(&self, seq: u32, time: FrameTime, rig: &RigConfig) -> bool {
        let s = self.lock();
        let trigger = match time {
            FrameTime::Stamped(t) => VehicleTime::from_time_usec(t),
            FrameTime::Trigger => match s.trigger_time(seq) {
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

    /// Pairs frame `seq` (exposure found by `time`) with a pose: waits (up to `max_wait`)
    /// until telemetry newer than the exposure has arrived, so the pose is interpolated, then
    /// pairs or rejects with a reason.
    pub async fn pair(
        &self,
        seq: u32,
        time: FrameTime,
        rig: &RigConfig,
        max_wait: Duration,
    ) -> Result<PairedFrame, PoseReject> {
        let deadline = Instant::now() + max_wait;
        let mut rx = self.progress.subscribe();
        loop {
            if self.ready_for(seq, time, rig) || rx.borrow_and_update().finished {
                break;
            }
            match tokio::time::timeout_at(deadline, rx.changed()).await {
                Ok(Ok(())) => continue,
                _ => break,
            }
        }
        let s = self.lock();
        match time {
            FrameTime::Stamped(t) => s.pair_frame(seq, t, rig),
            FrameTime::Trigger => s.pair_trigger(seq, rig),
        }
    }
}

impl mapdelta_mav::live::MessageSink for Telemetry {
    fn message(&self, m: &StampedMessage) {
        self.ingest(m);
    }
}

/// A frame entering the pipeline, with its span.
#[derive(Debug)]
pub struct Incoming {
    /// The frame, its image bytes read by the source.
    pub frame: FrameBytes,
    /// Its span (carried through every stage).
    pub span: tracing::Span,
}

impl Incoming {
    /// Wraps a source's frame, creating its span.
    pub fn new(frame: FrameBytes) -> Self {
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
    frame: FrameBytes,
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
    /// Write annotated PNGs here (the image sink, [`PngDirSink`]; the directory must exist).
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

/// A compute worker's output for the job it took `number`-th from the mailbox.
#[derive(Debug)]
struct ComputeOut {
    number: u64,
    seq: u32,
    span: tracing::Span,
    /// `None`: the job panicked (its number is skipped by the ordered stage).
    outcome: Option<Result<Computed, FrameDrop>>,
}

/// What reaches the sink stage for one frame.
/// What reaches the sink stage for one frame: its sequence number, span and outcome.
type SinkItem = (u32, tracing::Span, Result<FrameWithImage, FrameDrop>);

/// Runs the stages from `frames` to `sink` until the frame channel closes and every frame is
/// accounted for: pair -> mailbox -> compute workers (in parallel) -> multi-view, classify,
/// annotate (one ordered stage) -> sinks. Frames must already be counted as `frame_in` by
/// the source.
pub async fn run_pipeline<D: AsRef<[u8]> + Send + Sync + 'static>(
    frames: mpsc::Receiver<Incoming>,
    telemetry: Arc<Telemetry>,
    parts: PipelineParts<D>,
    sink: Box<dyn DetectionSink>,
    stats: Arc<RunStats>,
) -> Result<(), PipelineError> {
    let p = &parts.cfg.pipeline;
    let pool = Arc::new(ComputePool::new(p.compute_workers, "mapdelta-compute")?);
    let workers = new_workers(&parts)?;
    let labeller = match &parts.labeller {
        Some(setup) => Some(setup.labeller()?),
        None => None,
    };
    let annotate = parts.annotate_dir.is_some();
    let finisher = Finisher::new(
        parts.detector.clone(),
        parts.cfg.change.track.clone(),
        labeller,
        annotate,
    )
    .map_err(PipelineError::Track)?;
    let images = parts
        .annotate_dir
        .clone()
        .map(|dir| Box::new(PngDirSink::new(dir)) as Box<dyn ImageSink>);
    let mailbox: Arc<Mailbox<Job>> = Arc::new(Mailbox::new(p.compute_queue, p.overload));
    let (computed_tx, computed_rx) = mpsc::channel::<ComputeOut>(p.result_queue);
    let (result_tx, result_rx) = mpsc::channel::<SinkItem>(p.result_queue);

    let max_wait = Duration::from_millis(p.max_pair_wait_ms);
    let pair = pair_stage(
        frames,
        telemetry,
        parts.rig.clone(),
        max_wait,
        mailbox.clone(),
        result_tx.clone(),
        stats.clone(),
    );
    let pair_task = tokio::spawn(pair);
    let worker_tasks: Vec<_> = workers
        .into_iter()
        .map(|w| {
            let stage = compute_stage(w, mailbox.clone(), pool.clone(), computed_tx.clone());
            tokio::spawn(stage)
        })
        .collect();
    drop(computed_tx);
    let hold = Duration::from_micros(parts.cfg.change.max_neighbour_gap_us);
    let finish_task = tokio::spawn(finish_stage(finisher, computed_rx, pool, result_tx, hold));
    let sunk = sink_stage(result_rx, sink, images, &stats).await;

    pair_task.await?;
    for w in worker_tasks {
        w.await??;
    }
    finish_task.await??;
    sunk
}

/// One [`Worker`] per `compute_workers`.
fn new_workers<D: AsRef<[u8]>>(parts: &PipelineParts<D>) -> Result<Vec<Worker<D>>, PipelineError> {
    let keep_rgb = parts.labeller.is_some() || parts.annotate_dir.is_some();
    (0..parts.cfg.pipeline.compute_workers)
        .map(|_| {
            Worker::new(
                parts.detector.clone(),
                parts.cfg.sift.clone(),
                parts.cfg.pipeline.require_camera_size,
                keep_rgb,
            )
            .map_err(PipelineError::Sift)
        })
        .collect()
}

/// The pair stage: pairs each frame with its pose (or drops it with the reason) and hands it
/// to the mailbox under the overload policy; closes the mailbox at the end of the stream.
/// Its drops (no pose, displaced by the overload policy) go to the sink stage through
/// `drops`, which counts and records them like every other drop.
async fn pair_stage(
    mut frames: mpsc::Receiver<Incoming>,
    telemetry: Arc<Telemetry>,
    rig: Arc<RigConfig>,
    max_wait: Duration,
    mailbox: Arc<Mailbox<Job>>,
    drops: mpsc::Sender<SinkItem>,
    stats: Arc<RunStats>,
) {
    while let Some(Incoming { frame, span }) = frames.recv().await {
        let start = Instant::now();
        let paired = telemetry
            .pair(frame.seq, frame.time, &rig, max_wait)
            .instrument(span.clone())
            .await;
        let mut times = StageTimes::default();
        times.add(Stage::Pair, micros(start.elapsed()));
        match paired {
            Err(reject) => {
                let drop = FrameDrop::new(DropReason::from(&reject), reject.to_string());
                let _ = drops.send((frame.seq, span, Err(drop))).await;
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
                enqueue(&mailbox, job, &drops).await;
            }
        }
    }
    mailbox.close();
}

/// Puts a paired frame into the mailbox; what the policy displaced goes to the sink stage as
/// a drop.
async fn enqueue(mailbox: &Mailbox<Job>, job: Job, drops: &mpsc::Sender<SinkItem>) {
    let (old, reason, message) = match mailbox.put(job).await {
        PutOutcome::Stored => return,
        PutOutcome::Displaced(old) => (old, DropReason::Overload, "a newer frame replaced it"),
        PutOutcome::Closed(j) => (j, DropReason::Shutdown, "the pipeline is stopping"),
    };
    let _ = drops
        .send((
            old.frame.seq,
            old.span,
            Err(FrameDrop::new(reason, message)),
        ))
        .await;
}

/// A compute worker's task: takes jobs from the mailbox and runs them on the pool with the
/// worker's state moved in; ends when the mailbox is closed and empty. A panicking job stops
/// this worker and closes the mailbox (so the pair stage does not wait for room forever).
async fn compute_stage<D: AsRef<[u8]> + Send + Sync + 'static>(
    mut worker: Worker<D>,
    mailbox: Arc<Mailbox<Job>>,
    pool: Arc<ComputePool>,
    tx: mpsc::Sender<ComputeOut>,
) -> Result<(), PipelineError> {
    while let Some((number, job)) = mailbox.take_numbered().await {
        let Job {
            frame,
            paired,
            span,
            mut times,
            enqueued,
        } = job;
        times.add(Stage::Queue, micros(enqueued.elapsed()));
        let seq = frame.seq;
        let job_span = span.clone();
        let ran = pool
            .run_with(worker, move |w| {
                job_span.in_scope(|| w.compute(frame, &paired, times))
            })
            .await;
        let out = |outcome| ComputeOut {
            number,
            seq,
            span,
            outcome,
        };
        let Some((w, r)) = ran else {
            let _ = tx.send(out(None)).await;
            mailbox.close();
            return Err(PipelineError::Panicked { seq });
        };
        worker = w;
        if tx.send(out(Some(r))).await.is_err() {
            return Ok(());
        }
    }
    Ok(())
}

/// The ordered stage: puts the workers' outputs back in take order, then multi-view test,
/// classify and annotate ([`Finisher`], on the pool); drops pass through to the sink. When no
/// output comes for `hold` (the multi-view neighbour gap), the frame waiting for a later
/// neighbour is finished without one: a live stream that pauses or ends does not keep its
/// last frame back.
async fn finish_stage<D: AsRef<[u8]> + Send + Sync + 'static>(
    finisher: Finisher<D>,
    mut rx: mpsc::Receiver<ComputeOut>,
    pool: Arc<ComputePool>,
    tx: mpsc::Sender<SinkItem>,
    hold: Duration,
) -> Result<(), PipelineError> {
    let mut order = Reorder::default();
    let mut finisher = Some(finisher);
    loop {
        let out = match tokio::time::timeout(hold, rx.recv()).await {
            Ok(Some(out)) => out,
            Ok(None) => break,
            Err(_idle) => {
                let Some(f) = finisher else { break };
                let (f, released) = pool
                    .run_with(f, Finisher::release)
                    .await
                    .ok_or(PipelineError::Panicked { seq: 0 })?;
                finisher = Some(f);
                if let Some(frame) = released {
                    let seq = frame.result.seq;
                    tracing::debug!(
                        seq,
                        "no later frame within the neighbour gap: finished without one"
                    );
                    let span = tracing::info_span!("frame", seq);
                    if tx.send((seq, span, Ok(frame))).await.is_err() {
                        finisher = None;
                    }
                }
                continue;
            }
        };
        order.insert(out.number, out);
        while let Some(out) = order.pop_next() {
            finisher = finish_one(finisher, out, &pool, &tx).await?;
        }
    }
    // The workers are done; numbers never sent (a worker gone) are skipped.
    while let Some(out) = order.pop_remaining() {
        finisher = finish_one(finisher, out, &pool, &tx).await?;
    }
    // End of stream: the last held frame, against its previous frame only.
    let Some(finisher) = finisher else {
        return Ok(());
    };
    if let Some((_, Some(last))) = pool.run_with(finisher, Finisher::flush).await {
        let span = tracing::info_span!("frame", seq = last.result.seq);
        let _ = tx.send((last.result.seq, span, Ok(last))).await;
    }
    Ok(())
}

/// One computed frame through the finisher; `None` once the sink is gone (the rest is
/// discarded).
async fn finish_one<D: AsRef<[u8]> + Send + Sync + 'static>(
    finisher: Option<Finisher<D>>,
    out: ComputeOut,
    pool: &ComputePool,
    tx: &mpsc::Sender<SinkItem>,
) -> Result<Option<Finisher<D>>, PipelineError> {
    let Some(finisher) = finisher else {
        return Ok(None);
    };
    let ComputeOut {
        seq, span, outcome, ..
    } = out;
    let computed = match outcome {
        None => return Ok(Some(finisher)),
        Some(Err(dropped)) => {
            let sent = tx.send((seq, span, Err(dropped))).await;
            return Ok(sent.is_ok().then_some(finisher));
        }
        Some(Ok(c)) => c,
    };
    let job_span = span.clone();
    let (finisher, complete) = pool
        .run_with(finisher, move |f| job_span.in_scope(|| f.push(computed)))
        .await
        .ok_or(PipelineError::Panicked { seq })?;
    let Some(frame) = complete else {
        return Ok(Some(finisher));
    };
    // A held frame leaves with the next frame: give it its own span.
    let span = if frame.result.seq == seq {
        span
    } else {
        tracing::info_span!("frame", seq = frame.result.seq)
    };
    let sent = tx.send((frame.result.seq, span, Ok(frame))).await;
    Ok(sent.is_ok().then_some(finisher))
}

/// The sink stage (the pipeline's own task): writes the annotated image, then the frame's
/// records; counts processed frames and drops and records stage times.
async fn sink_stage(
    mut rx: mpsc::Receiver<SinkItem>,
    mut sink: Box<dyn DetectionSink>,
    mut images: Option<Box<dyn ImageSink>>,
    stats: &RunStats,
) -> Result<(), PipelineError> {
    let mut sink_result = Ok(());
    while let Some((seq, span, r)) = rx.recv().await {
        match r {
            Ok(frame) => {
                let res = write_image(&mut images, frame).await;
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
                if sink_result.is_ok() {
                    sink_result = sink.dropped(seq, &d);
                }
                stats.counters.dropped(d.reason);
                span.in_scope(|| tracing::debug!(reason = d.reason.as_str(), message = %d.message, "frame dropped"));
            }
        }
    }
    let finish = sink.finish();
    sink_result?;
    finish?;
    Ok(())
}

/// Hands the frame's annotated image (if any) to the image sink, off the reactor; a failed
/// write is logged and the frame kept.
async fn write_image(
    images: &mut Option<Box<dyn ImageSink>>,
    frame: FrameWithImage,
) -> FrameResult {
    let FrameWithImage { mut result, rgb } = frame;
    let Some(rgb) = rgb else {
        return result;
    };
    let Some(mut sink) = images.take() else {
        return result;
    };
    let seq = result.seq;
    let start = std::time::Instant::now();
    let written = tokio::task::spawn_blocking(move || {
        let r = sink.image(seq, &rgb);
        (sink, r)
    })
    .await;
    result.times.add(Stage::Annotate, micros(start.elapsed()));
    match written {
        Ok((sink, r)) => {
            *images = Some(sink);
            match r {
                Ok(path) => result.annotated = Some(path),
                Err(e) => tracing::warn!(error = %e, "annotated image not written"),
            }
        }
        Err(e) => tracing::warn!(error = %e, "the image sink failed; no more annotated images"),
    }
    result
}

/// Replay speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Speed {
    /// As fast as possible, every frame processed (back-pressure instead of drops).
    Max,
    /// Recorded timing scaled by this factor (1.0 = as flown); the overload policy applies.
    Factor(f64),
}

impl Speed {
    /// Slowest factor accepted (a thousand times slower than flown).
    pub const MIN_FACTOR: f64 = 1e-3;
    /// Fastest factor accepted (use `max` for as fast as possible).
    pub const MAX_FACTOR: f64 = 1e3;
}

/// A replay speed that is neither `max` nor a factor in
/// [[`Speed::MIN_FACTOR`], [`Speed::MAX_FACTOR`]].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("speed must be `max` or a factor from 0.001 to 1000 like 1.0, got {given:?}")]
pub struct SpeedError {
    /// What was given.
    pub given: String,
}

impl std::str::FromStr for Speed {
    type Err = SpeedError;
    fn from_str(s: &str) -> Result<Self, SpeedError> {
        if s == "max" {
            return Ok(Speed::Max);
        }
        match s.parse::<f64>() {
            Ok(f) if (Self::MIN_FACTOR..=Self::MAX_FACTOR).contains(&f) => Ok(Speed::Factor(f)),
            _ => Err(SpeedError {
                given: s.to_string(),
            }),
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
    /// Implausible receive stamps replaced before pacing and ingest.
    pub timeline: crate::timeline::TimelineStats,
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
            "telemetry: {} messages (bad crc {}, truncated {}, unknown {}, {} resyncs skipping {} bytes, {} stamps out of order, {} implausible), triggers {}",
            self.tlog.messages,
            self.tlog.bad_crc,
            self.tlog.truncated,
            self.tlog.unknown_message,
            self.tlog.resyncs,
            self.tlog.bytes_skipped,
            self.timeline.out_of_order,
            self.timeline.outliers,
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

/// When a recorded event is due: the recording's time base mapped onto the run's clock.
#[derive(Debug, Clone, Copy)]
struct Pacing {
    start: Instant,
    /// The earliest tlog stamp or frame time, UNIX µs.
    t0_us: u64,
    /// Events stamped later are due at this time, UNIX µs.
    t_end_us: u64,
}

impl Pacing {
    /// When an event recorded at `t_us` is due at `factor` times the recorded speed (a time
    /// past `t_end_us` counts as `t_end_us`; a factor is at least [`Speed::MIN_FACTOR`]).
    fn at(&self, t_us: u64, factor: f64) -> Instant {
        let rel_s = t_us.min(self.t_end_us).saturating_sub(self.t0_us) as f64
            / 1e6
            / factor.max(Speed::MIN_FACTOR);
        let rel = Duration::try_from_secs_f64(rel_s).unwrap_or(Duration::from_secs(86_400 * 365));
        self.start.checked_add(rel).unwrap_or(self.start)
    }
}

/// Replays a recorded flight through the pipeline. With [`Speed::Max`] the overload policy is
/// forced to [`OverloadPolicy::Block`] so that every frame is processed.
pub async fn replay_flight<D: AsRef<[u8]> + Send + Sync + 'static>(
    flight: &FlightDir,
    parts: PipelineParts<D>,
    speed: Speed,
    sink: Box<dyn DetectionSink>,
    stats: Arc<RunStats>,
) -> Result<RunSummary, PipelineError> {
    // A sender that is never used: the replay is never stopped early.
    let (_never, stop) = tokio::sync::watch::channel(false);
    replay_flight_until(flight, parts, speed, sink, stats, stop).await
}

/// [`replay_flight`] that stops reading frames once `stop` turns `true` (SIGINT, SIGTERM):
/// the frames already read go through every stage and reach the sink, which then finishes as
/// at the end of the flight; [`RunSummary::counters`] tells how many frames were read.
pub async fn replay_flight_until<D: AsRef<[u8]> + Send + Sync + 'static>(
    flight: &FlightDir,
    mut parts: PipelineParts<D>,
    speed: Speed,
    sink: Box<dyn DetectionSink>,
    stats: Arc<RunStats>,
    stop: tokio::sync::watch::Receiver<bool>,
) -> Result<RunSummary, PipelineError> {
    let wall = std::time::Instant::now();
    let tlog_cfg = TlogReaderConfig {
        filter: parts.cfg.ingest.filter,
        ..TlogReaderConfig::default()
    };
    let (mut messages, tlog_stats) = flight.read_telemetry(tlog_cfg)?;
    let timeline = crate::timeline::plausible_timeline(&mut messages);
    if timeline != crate::timeline::TimelineStats::default() {
        tracing::warn!(
            outliers = timeline.outliers,
            out_of_order = timeline.out_of_order,
            "implausible telemetry stamps replaced by the last plausible one"
        );
    }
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
    // A frame is paced no later than a minute after the last telemetry record: a frame time
    // far in the future must not stall the replay.
    let t_end_us = messages
        .iter()
        .map(|m| m.recv_unix_us)
        .max()
        .unwrap_or(t0_us)
        .saturating_add(crate::timeline::MAX_UNCONFIRMED_JUMP_US);
    let pacing = Pacing {
        start: Instant::now(),
        t0_us,
        t_end_us,
    };
    let ingest = replay_telemetry(messages, telemetry.clone(), stats.clone(), speed, pacing);
    let ingest_task = tokio::spawn(ingest.instrument(tracing::info_span!("mavlink_ingest")));
    let (frame_tx, frame_rx) = mpsc::channel::<Incoming>(parts.cfg.pipeline.frame_queue);
    let source_task = tokio::spawn(replay_frames(
        frames,
        frame_tx,
        stats.clone(),
        speed,
        pacing,
        stop,
    ));

    let run = run_pipeline(frame_rx, telemetry.clone(), parts, sink, stats.clone()).await;
    source_task.await?;
    ingest_task.abort();
    let _ = ingest_task.await;
    run?;
    Ok(RunSummary {
        counters: stats.counters.snapshot(),
        stage_medians_us: stats.stages.medians(),
        tlog: tlog_stats,
        ingest: telemetry.stats(),
        timeline,
        wall_s: wall.elapsed().as_secs_f64(),
    })
}

/// The replay's MAVLink ingest: feeds the recorded messages at their recorded time (as fast
/// as possible at [`Speed::Max`], yielding now and then), then marks the stream finished.
async fn replay_telemetry(
    messages: Vec<StampedMessage>,
    telemetry: Arc<Telemetry>,
    stats: Arc<RunStats>,
    speed: Speed,
    pacing: Pacing,
) {
    for (i, m) in messages.iter().enumerate() {
        match speed {
            Speed::Factor(k) => tokio::time::sleep_until(pacing.at(m.recv_unix_us, k)).await,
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

/// The replay's frame source: each frame at its recorded time, its file read here; at
/// [`Speed::Max`] it waits for room in the queue, else a full queue drops the frame
/// (`source_queue_full`).
async fn replay_frames(
    frames: Vec<SourceFrame>,
    tx: mpsc::Sender<Incoming>,
    stats: Arc<RunStats>,
    speed: Speed,
    pacing: Pacing,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    for f in frames {
        if *stop.borrow() {
            break;
        }
        if let (Speed::Factor(k), FrameTime::Stamped(t)) = (speed, f.time) {
            tokio::select! {
                () = tokio::time::sleep_until(pacing.at(t, k)) => {}
                () = stopped(&mut stop) => break,
            }
        }
        stats.counters.frame_in();
        let inc = Incoming::new(f.load().await);
        match speed {
            Speed::Max => {
                tokio::select! {
                    sent = tx.send(inc) => if sent.is_err() { break },
                    () = stopped(&mut stop) => {
                        stats.counters.dropped(DropReason::Shutdown);
                        break;
                    }
                }
            }
            Speed::Factor(_) => match tx.try_send(inc) {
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
}

/// Resolves once `stop` is `true`; never, if its sender is gone while `false`.
async fn stopped(stop: &mut tokio::sync::watch::Receiver<bool>) {
    if stop.wait_for(|s| *s).await.is_err() {
        std::future::pending::<()>().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::FrameData;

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

    #[tokio::test(start_paused = true)]
    async fn pairing_waits_for_telemetry_past_the_exposure_then_times_out() {
        let fx = mapdelta_testdata::require_shared!("fixtures/chimney");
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
        let waiting = tokio::spawn(async move {
            tel2.pair(frame2.seq, frame2.time, &rig2, Duration::from_secs(2))
                .await
        });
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
            tel.pair(
                by_trigger.seq,
                by_trigger.time,
                &rig,
                Duration::from_secs(1),
            ),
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
            tel.pair(late.seq, late.time, &rig, Duration::from_millis(300)),
        )
        .await
        .expect("no timeout");
        assert_eq!(start.elapsed(), Duration::from_millis(300));
        let reject = r.expect_err("no pose 10 s after the last sample");
        assert_eq!(DropReason::from(&reject), DropReason::TooFarExtrapolation);
        // After the stream ends, pairing does not wait.
        tel.finish();
        let start = Instant::now();
        let r = tel
            .pair(late.seq, late.time, &rig, Duration::from_secs(3))
            .await;
        assert!(r.is_err());
        assert_eq!(start.elapsed(), Duration::ZERO);
        // Unknown trigger.
        let unknown = SourceFrame {
            seq: 4000,
            time: FrameTime::Trigger,
            data: FrameData::Encoded(Vec::new()),
        };
        let r = tel
            .pair(unknown.seq, unknown.time, &rig, Duration::from_secs(1))
            .await;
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
        // Would overflow a Duration when pacing.
        assert!("1e-300".parse::<Speed>().is_err());
        assert!("1e300".parse::<Speed>().is_err());
        assert!("NaN".parse::<Speed>().is_err());
    }

    #[test]
    fn the_summary_counts_what_a_resync_skipped() {
        let summary = RunSummary {
            counters: CounterSnapshot::default(),
            stage_medians_us: std::collections::BTreeMap::new(),
            tlog: TlogStats {
                messages: 2101,
                bad_crc: 1,
                resyncs: 1,
                bytes_skipped: 13_650,
                ..TlogStats::default()
            },
            ingest: IngestStats::default(),
            timeline: crate::timeline::TimelineStats {
                outliers: 2,
                out_of_order: 3,
            },
            wall_s: 1.0,
        };
        let text = summary.to_string();
        assert!(
            text.contains("bad crc 1, truncated 0, unknown 0, 1 resyncs skipping 13650 bytes, 3 stamps out of order, 2 implausible"),
            "{text}"
        );
    }

    #[test]
    fn pacing_never_schedules_past_the_end_of_the_recording() {
        let start = Instant::now();
        let p = Pacing {
            start,
            t0_us: 1_000_000,
            t_end_us: 61_000_000,
        };
        assert_eq!(p.at(31_000_000, 1.0), start + Duration::from_secs(30));
        assert_eq!(p.at(u64::MAX, 1.0), start + Duration::from_secs(60));
        assert_eq!(p.at(0, 1.0), start);
        assert_eq!(
            p.at(61_000_000, 1e-300),
            start + Duration::from_secs(60_000)
        );
    }
}
