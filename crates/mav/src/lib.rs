//! MAVLink ingest: connections, QGroundControl .tlog files, time sync, and a time-indexed vehicle
//! pose buffer.
//!
//! Data path: bytes ([`tlog::TlogReader`] or a [`live::LiveLink`]) -> [`message::StampedMessage`]
//! -> [`ingest::TelemetryState`] (clock sync, pose buffer, trigger table) ->
//! [`ingest::TelemetryState::pair_frame`] / [`ingest::TelemetryState::pair_trigger`] -> a
//! camera pose with its uncertainty ([`ingest::PairedFrame`]), or a typed
//! [`buffer::PoseReject`] that the pipeline counts by [`buffer::PoseReject::reason`].
//! See `docs/mavlink.md`.

pub mod buffer;
pub mod clock;
pub mod frame;
pub mod ingest;
pub mod live;
pub mod message;
pub mod rig;
pub mod source;
pub mod tlog;

pub use buffer::{PoseBuffer, PoseBufferConfig, PoseReject, VehiclePose};
pub use ingest::{IngestConfig, PairedFrame, TelemetryState};
/// The MAVLink dialect used throughout (`common`).
pub use mavlink::dialects::common as dialect;
pub use rig::{CameraPose, RigConfig};
