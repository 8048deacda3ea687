//! The bounded per-frame pipeline of mapdelta: frame sources, pairing with MAVLink poses,
//! SIFT, directed matching against the projected map (with pose refinement), change regions,
//! sinks; the replay of a recorded flight; and the evaluation against ground truth.
//!
//! Layout (see `docs/pipeline.md`); I/O happens only in the sources and the sinks:
//! - [`source`]: recorded flight directories and watched camera directories; the source
//!   stage reads each image's bytes.
//! - [`stages`]: the compute stages as plain functions (decode, extract, project + match,
//!   regions, draw boxes).
//! - [`mailbox`]: the hand-off with the overload policy (newest frame wins).
//! - [`worker`]: a compute worker, owning its scratch state (SIFT extractor, frame detector).
//! - [`finish`]: the ordered stage after compute: multi-view test, classify, draw boxes.
//! - [`multiview`]: holds each frame until its successor is processed, then replaces its
//!   regions by the multi-view test's objects.
//! - [`labels`]: the classify stage (MobileNet on tract), change tracks and the map-update
//!   decision.
//! - [`runner`]: `run_pipeline` composing the stage tasks, bounded channels, the named
//!   compute pool, telemetry sharing, replay.
//! - [`counters`]: typed drop reasons, counters, stage times.
//! - [`sink`]: detection records, the [`sink::DetectionSink`] trait, JSONL; the
//!   [`sink::ImageSink`] trait and its PNG directory sink.
//! - [`eval`]: precision / recall / false regions against `ground_truth.json`.
//! - [`config`]: the TOML configuration (`config/mapdelta.toml`).

pub mod config;
pub mod counters;
pub mod eval;
pub mod finish;
pub mod labels;
pub mod mailbox;
pub mod multiview;
pub mod runner;
pub mod service_config;
pub mod sink;
pub mod source;
pub mod stages;
pub mod timeline;
pub mod worker;

pub use config::{OverloadPolicy, PipelineConfig};
pub use counters::{CounterSnapshot, Counters, DropReason, Stage, StageTimes};
pub use runner::{
    replay_flight, replay_flight_until, run_pipeline, PipelineParts, RunStats, RunSummary, Speed,
};
pub use sink::{DetectionRecord, DetectionSink, FrameResult, ImageSink, JsonlSink, PngDirSink};
pub use source::{FlightDir, FrameBytes, FrameData, FrameTime, SourceFrame};
pub use stages::Detector;
