//! The onboard service behind `mapdelta run` (see [`run`] for its life cycle).
//!
//! - [`camera`]: the watched camera folder (inotify), frames paired by trigger sequence;
//! - [`journal_sink`]: every frame's outcome and records into the journal, then JSON lines;
//! - [`systemd`]: readiness, the watchdog fed only by a moving pipeline, status;
//! - [`run`]: start (every input checked first), run, orderly stop within the grace period.
//!
//! The pipeline code is the same as `replay`'s (`mapdelta_pipeline::runner::run_pipeline`):
//! only the sources (live MAVLink and camera instead of a recorded flight) and the clock (the
//! wall clock) differ.

pub mod camera;
pub mod journal_sink;
pub mod run;
pub mod systemd;

pub use run::{run_service, ServiceError, ServicePaths, ServiceSummary};
