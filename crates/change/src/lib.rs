//! Which unexplained features are a new object.
//!
//! [`mapdelta_detect`] decides which frame features the map explains; this crate takes the
//! rest. Two tests, one per evidence level (see `docs/change-score.md`):
//! - [`regions`]: single frame. DBSCAN clusters the unmatched features in the image; a cluster
//!   is scored by how much more often its features fail to match than the frame's background
//!   rate ([`ChangeRegion`]).
//! - [`parallax`]: several frames. Unmatched features are triangulated against neighbouring
//!   frames; those that lie in front of the mapped surface are clustered in 3D
//!   ([`ObjectRegion`]).
//! - [`track`]: over a flight. Objects of successive frames join change tracks by their 3D
//!   centres; a track fuses every frame's seeds into one centre and uncertainty
//!   ([`ChangeTracker`]).
//!
//! Boundary: inputs are a frame's [`FrameFeatures`](mapdelta_detect::FrameFeatures), its final
//! projection and match result; outputs are pixel boxes with scores (and, for the multi-view
//! test, world positions in the map's ENU frame, metres). Nothing here reads files or images.

mod check;
mod error;
pub mod parallax;
pub mod regions;
pub mod track;

pub use error::ChangeError;
pub use parallax::{find_objects, ObjectRegion, ParallaxConfig, ParallaxResult, View};
pub use regions::{change_regions, ChangeRegion, RegionConfig};
pub use track::{ChangeTracker, Observation, TrackConfig, TrackEstimate};
