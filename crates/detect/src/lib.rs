//! Which frame features the map explains: project the map into a frame, directed-search
//! matching, pose refinement.
//!
//! Pipeline per frame (see `docs/detect.md`): [`projection`] turns the map and a reported pose
//! with its uncertainty into [`ProjectedPoint`]s with search radii; [`matching::directed_match`]
//! matches frame features only against the points whose search circle contains them;
//! refinement re-estimates the pose from the matches and a second, tighter pass follows
//! ([`frame`] chains them). What stays unmatched is the input of `mapdelta-change`.

pub mod bucket;
pub mod distance;
pub mod error;
pub mod features;
pub mod frame;
pub mod matching;
pub mod projection;
pub mod refine;
#[doc(hidden)]
pub mod testing;

pub use distance::{Descriptor, Kernel};
pub use error::DetectError;
pub use features::{FrameFeatures, Keypoint};
pub use frame::{detect_frame, FirstPassPlan, FrameConfig, FrameDetection, FrameDetector};
pub use mapdelta_types::{Stage, StageTimes};
pub use matching::{directed_match, Match, MatchConfig, MatchResult, UnmatchedReason};
pub use projection::{PoseCovariance, PoseUncertainty, ProjectedPoint};
pub use refine::{
    refine_pose, CamFromWorld, CameraProjection, Correspondence, RefineConfig, RefineOutcome,
    Refinement,
};
