//! The bounded per-frame pipeline of mapdelta: frame sources, pairing with MAVLink poses,
//! SIFT, directed matching against the projected map (with pose refinement), change regions,
//! sinks; the replay of a recorded flight; and the evaluation against ground truth.
//!
//! Layout (see `docs/pipeline.md`):
//! - [`source`]: recorded flight directories and watched camera directories.
//! - [`stages`]: the compute stages as plain functions (decode, extract, project + match,
//!   regions, annotate).
//! - [`mailbox`]: the hand-off with the overload policy (newest frame wins).
//! - [`labels`]: the classify stage (MobileNet on tract), change tracks and the map-update
//!   decision.
//! - [`multiview`]: holds each frame until its successor is processed, then replaces its
//!   regions by the multi-view test's objects.
//! - [`runner`]: tasks, bounded channels, the named compute pool, telemetry sharing, replay.
//! - [`counters`]: typed drop reasons, counters, stage times.
//! - [`sink`]: detection records, the [`sink::DetectionSink`] trait, JSONL.
//! - [`eval`]: precision / recall / false regions against `ground_truth.json`.
//! - [`config`]: the TOML configuration (`config/mapdelta.toml`).

pub mod config;
pub mod counters;
pub mod eval;
pub mod labels;
pub mod mailbox;
pub mod multiview;
pub mod runner;
pub mod sink;
pub mod source;
pub mod stages;

pub use config::{OverloadPolicy, PipelineConfig};
pub use counters::{CounterSnapshot, Counters, DropReason, Stage, StageTimes};
pub use runner::{replay_flight, run_pipeline, PipelineParts, RunStats, RunSummary, Speed};
pub use sink::{DetectionRecord, DetectionSink, FrameResult, JsonlSink};
pub use source::{FlightDir, FrameData, FrameTime, SourceFrame};
pub use stages::Detector;
