//! The thesis change-detection simulator: simulated views of a map with a new object, under
//! trial noise levels.
//!
//! A simulated frame is built from the prior map the way the thesis built it: the map points the
//! camera sees from its *true* pose become the frame's features (their 3D positions jittered by
//! the trial's position noise, their descriptors by the trial's uniform descriptor noise), a
//! share of them is deleted, random clutter features are added, and a new object - a sphere of
//! feature points with their own descriptors - is inserted; it hides the map points behind it.
//! The detector then sees the frame through the *reported* pose (true pose plus CDGNSS-like
//! error) and runs the real chain: [`mapdelta_detect::detect_frame`] (projection, matching,
//! refinement, second pass), then [`mapdelta_change::change_regions`] over what it left
//! unmatched.
//! Every third frame is change-free (the same kind of view without the sphere).
//!
//! Trial noise, as shares of the map points in view (the issue's counts over a 35,000-point
//! map): Trial 1 adds 5.7 % and deletes 28.6 %, N(0, 1 cm), descriptor noise U[-20, 20];
//! Trial 2 adds 14.3 %, deletes 50 %, 2 cm, U[-25, 25]; Trial 3 adds 28.6 %, deletes 71 %,
//! 3 cm, U[-35, 35].

pub mod annotate;
pub mod output;
pub mod rng;
pub mod scene;
mod view;

use std::path::PathBuf;

use mapdelta_change::RegionConfig;
use mapdelta_detect::frame::FrameConfig;
use mapdelta_detect::projection::ProjectionConfig;
use mapdelta_detect::PoseUncertainty;

pub use scene::Scene;
pub use view::{run_simulation, FeatureOrigin, Metrics, SimFrame, SimRun};

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The trial number is not 1, 2 or 3.
    #[error("unknown trial {trial} (expected 1, 2 or 3)")]
    UnknownTrial {
        /// The rejected number.
        trial: u8,
    },
    /// A configuration value is out of range.
    #[error("invalid sim config: {field} = {value} ({reason})")]
    InvalidConfig {
        /// Field name.
        field: &'static str,
        /// The rejected value.
        value: String,
        /// Valid range.
        reason: &'static str,
    },
    /// The map could not be loaded or built.
    #[error("map {path}: {message}")]
    Map {
        /// File or folder.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The detection chain rejected its input.
    #[error("frame {seq}: detection failed: {source}")]
    Detect {
        /// Frame sequence number.
        seq: u32,
        /// The detector's error.
        source: mapdelta_detect::DetectError,
    },
    /// The change regions rejected their input.
    #[error("frame {seq}: change regions failed: {source}")]
    Change {
        /// Frame sequence number.
        seq: u32,
        /// The change test's error.
        source: mapdelta_change::ChangeError,
    },
    /// Writing an output file failed.
    #[error("{path}: {action}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// Encoding an annotation image failed.
    #[error("{path}: encoding PNG: {message}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
}

/// Noise levels of one trial.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrialParams {
    /// Trial number (1, 2, 3).
    pub trial: u8,
    /// Random clutter features added, as a share of the map points in view.
    pub add_share: f64,
    /// Share of the map points in view deleted from the frame.
    pub delete_share: f64,
    /// 1-σ of the 3D position noise per axis, metres.
    pub position_sigma_m: f64,
    /// Uniform descriptor noise per element, in [-a, a] (result clamped to 0..=255).
    pub descriptor_noise: u32,
}

impl TrialParams {
    /// The issue's trial levels.
    pub fn from_trial(trial: u8) -> Result<Self, SimError> {
        // Shares of a 35,000-point map: 2000 / 10000, 5000 / 17500, 10000 / 25000.
        let (add, delete, sigma, noise) = match trial {
            1 => (2000.0, 10000.0, 0.01, 20),
            2 => (5000.0, 17500.0, 0.02, 25),
            3 => (10000.0, 25000.0, 0.03, 35),
            _ => return Err(SimError::UnknownTrial { trial }),
        };
        Ok(TrialParams {
            trial,
            add_share: add / THESIS_MAP_POINTS,
            delete_share: delete / THESIS_MAP_POINTS,
            position_sigma_m: sigma,
            descriptor_noise: noise,
        })
    }
}

/// Size of the thesis's map, the base of the trial shares.
pub const THESIS_MAP_POINTS: f64 = 35_000.0;

/// The new object and the views.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneConfig {
    /// Centre of the inserted sphere, ENU metres (default: where the fixture's change box
    /// stands, resting on the ground).
    pub sphere_center_enu_m: [f64; 3],
    /// Sphere radius, metres.
    pub sphere_radius_m: f64,
    /// Feature points on the sphere surface (about half are visible from any view).
    pub sphere_points: usize,
    /// Every `clean_every`-th frame (seq % clean_every == clean_every - 1) is change-free;
    /// 0 = none.
    pub clean_every: usize,
    /// Point the cameras look at (jittered per frame), ENU metres.
    pub look_at_enu_m: [f64; 3],
    /// Look-at jitter 1-σ per axis, metres.
    pub look_at_jitter_m: f64,
    /// Orbit radius range around the ENU origin, metres.
    pub orbit_radius_m: [f64; 2],
    /// Camera height range, metres.
    pub orbit_height_m: [f64; 2],
    /// Azimuth of the orbit's middle (counter-clockwise from East), degrees.
    pub orbit_center_azimuth_deg: f64,
    /// Azimuth span of the orbit, degrees.
    pub orbit_span_deg: f64,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            sphere_center_enu_m: [0.95, -0.55, 0.25],
            sphere_radius_m: 0.25,
            sphere_points: 800,
            clean_every: 3,
            look_at_enu_m: [0.45, -0.25, 0.35],
            look_at_jitter_m: 0.12,
            orbit_radius_m: [3.0, 3.8],
            orbit_height_m: [1.8, 2.8],
            orbit_center_azimuth_deg: -30.0,
            orbit_span_deg: 120.0,
        }
    }
}

/// Everything one simulation run needs.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Noise levels.
    pub trial: TrialParams,
    /// Seed of every random draw.
    pub seed: u64,
    /// Number of frames.
    pub frames: usize,
    /// Object and views.
    pub scene: SceneConfig,
    /// Reported-pose error: 1-σ of the camera centre per ENU axis, metres.
    pub pose_sigma_position_m: f64,
    /// Reported-pose error: 1-σ of the attitude per camera axis, radians.
    pub pose_sigma_attitude_rad: f64,
    /// The uncertainty the detector assumes for the reported pose.
    pub uncertainty: PoseUncertainty,
    /// The detector's per-frame chain (projection, matching, refinement).
    pub detector: FrameConfig,
    /// The change regions over what the chain left unmatched.
    pub regions: RegionConfig,
    /// Minimum IoU of a true positive.
    pub iou_threshold: f64,
}

/// Keypoint noise the simulator's detector assumes (1-σ, pixels): covers the trials' few
/// centimetres of point noise at 3-4 m (1 cm ~ 3 px).
pub const SIM_KEYPOINT_SIGMA_PX: f64 = 4.0;

/// Search-radius clamp of the simulator's second pass, pixels (the library default is 16; the
/// simulator's larger keypoint noise needs more room).
pub const SIM_SECOND_PASS_MAX_RADIUS_PX: f64 = 32.0;

/// The detector settings the simulator uses for every trial (one detector for all noise
/// levels): [`FrameConfig::default`] with [`SIM_KEYPOINT_SIGMA_PX`] in both passes' radii and
/// the second pass clamped at [`SIM_SECOND_PASS_MAX_RADIUS_PX`].
pub fn default_detector_config() -> FrameConfig {
    let base = FrameConfig::default();
    FrameConfig {
        projection: ProjectionConfig {
            radius: base
                .projection
                .radius
                .with_keypoint_sigma_px(SIM_KEYPOINT_SIGMA_PX),
            ..base.projection.clone()
        },
        second_pass_radius: base
            .second_pass_radius
            .with_keypoint_sigma_px(SIM_KEYPOINT_SIGMA_PX)
            .with_max_radius_px(SIM_SECOND_PASS_MAX_RADIUS_PX),
        ..base
    }
}

impl SimConfig {
    /// The defaults for a trial and seed: 12 frames, CDGNSS pose error (2 cm, 0.2 deg).
    pub fn new(trial: u8, seed: u64) -> Result<Self, SimError> {
        Ok(SimConfig {
            trial: TrialParams::from_trial(trial)?,
            seed,
            frames: 12,
            scene: SceneConfig::default(),
            pose_sigma_position_m: 0.02,
            pose_sigma_attitude_rad: 0.2f64.to_radians(),
            uncertainty: PoseUncertainty::CDGNSS,
            detector: default_detector_config(),
            regions: RegionConfig::default(),
            iou_threshold: 0.5,
        })
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |field, value: f64, reason| {
            Err(SimError::InvalidConfig {
                field,
                value: value.to_string(),
                reason,
            })
        };
        let s = &self.scene;
        if !(s.sphere_radius_m.is_finite() && s.sphere_radius_m > 0.0) {
            return bad("scene.sphere_radius_m", s.sphere_radius_m, "must be > 0");
        }
        if !s.sphere_center_enu_m.iter().all(|v| v.is_finite()) {
            return bad("scene.sphere_center_enu_m", f64::NAN, "must be finite");
        }
        if !(s.orbit_radius_m[0] > s.sphere_radius_m && s.orbit_radius_m[1] >= s.orbit_radius_m[0])
        {
            return bad(
                "scene.orbit_radius_m",
                s.orbit_radius_m[0],
                "must be an increasing range",
            );
        }
        if !(s.orbit_height_m[1] >= s.orbit_height_m[0] && s.orbit_height_m[0].is_finite()) {
            return bad(
                "scene.orbit_height_m",
                s.orbit_height_m[0],
                "must be an increasing range",
            );
        }
        if !(self.pose_sigma_position_m >= 0.0 && self.pose_sigma_attitude_rad >= 0.0) {
            return bad("pose_sigma", self.pose_sigma_position_m, "must be >= 0");
        }
        if !(self.iou_threshold > 0.0 && self.iou_threshold <= 1.0) {
            return bad("iou_threshold", self.iou_threshold, "must be in (0, 1]");
        }
        if self.frames == 0 || self.frames > 100_000 {
            return bad("frames", self.frames as f64, "must be in 1..=100000");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trial_shares_follow_the_issue() {
        let t1 = TrialParams::from_trial(1).unwrap_or_else(|e| panic!("{e}"));
        assert!((t1.add_share - 0.057).abs() < 0.001);
        assert!((t1.delete_share - 0.286).abs() < 0.001);
        let t2 = TrialParams::from_trial(2).unwrap_or_else(|e| panic!("{e}"));
        assert!((t2.add_share - 0.143).abs() < 0.001);
        assert!((t2.delete_share - 0.5).abs() < 0.001);
        let t3 = TrialParams::from_trial(3).unwrap_or_else(|e| panic!("{e}"));
        assert!((t3.add_share - 0.286).abs() < 0.001);
        assert!((t3.delete_share - 0.714).abs() < 0.001);
        assert_eq!(t3.descriptor_noise, 35);
        assert!(matches!(
            TrialParams::from_trial(4),
            Err(SimError::UnknownTrial { trial: 4 })
        ));
    }
}
