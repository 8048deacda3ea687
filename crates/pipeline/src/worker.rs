//! The compute stage's worker: for one frame at a time, on the compute pool, decode the bytes
//! the source read, extract SIFT features and run the detection chain (projection, matching,
//! refinement, a second pass, change regions).
//!
//! Ownership of scratch state, one rule for the whole pipeline: a stage's reusable state is a
//! field of the stage's struct, owned by exactly one async task, moved onto a pool thread for
//! each job and handed back with the result ([`crate::runner::ComputePool::run_with`]).
//! Nothing is shared between workers and nothing is thread-local. A [`Worker`] owns the SIFT
//! [`Extractor`] (pyramid buffers, its own `sift-N` pool) and the [`FrameDetector`] (the
//! matcher's grid, lanes and result buffers, sized for the largest frame so far); the ordered
//! stage after compute ([`crate::finish::Finisher`]) owns the multi-view window and the
//! labeller (classifier plan and change tracks) the same way.

use std::sync::Arc;
use std::time::Instant;

use mapdelta_change::{ChangeRegion, View};
use mapdelta_detect::{FrameDetection, FrameDetector, PoseUncertainty};
use mapdelta_mav::PairedFrame;
use mapdelta_sift::{Extractor, SiftError, SiftOptions};

use crate::counters::{micros, DropReason, Stage, StageTimes};
use crate::multiview::HeldFrame;
use crate::sink::{FrameResult, RegionOut};
use crate::source::FrameBytes;
use crate::stages::{
    decode_frame, detect, extract_features, Detector, FrameDrop, FrameWithImage, PoseSource,
};

/// What a compute job produced: a finished frame (multi-view test off), or one that waits in
/// the multi-view window for its successor.
#[derive(Debug)]
// One value per frame, moved once from the worker to the finish stage: the 232 bytes of a
// finished frame cost nothing worth a second allocation.
#[allow(clippy::large_enum_variant)]
pub enum Computed {
    /// Single-frame regions are the detections.
    Done(FrameWithImage),
    /// Waits for the next frame.
    Held(Box<HeldFrame>),
}

/// One compute worker and all of its scratch state (see the module docs).
#[derive(Debug)]
pub struct Worker<D: AsRef<[u8]>> {
    det: Arc<Detector<D>>,
    /// SIFT, with its buffers and thread pool.
    extractor: Extractor,
    /// The detection chain's scratch space.
    frame_detector: FrameDetector,
    /// A frame whose size differs from the camera's is dropped (`image_size`).
    require_size: bool,
    /// The decoded image goes on with the result (the classify or annotate stage needs it).
    keep_rgb: bool,
}

impl<D: AsRef<[u8]>> Worker<D> {
    /// A worker with fresh scratch state; fails when SIFT refuses its options.
    pub fn new(
        det: Arc<Detector<D>>,
        sift: SiftOptions,
        require_size: bool,
        keep_rgb: bool,
    ) -> Result<Self, SiftError> {
        Ok(Self {
            det,
            extractor: Extractor::new(sift)?,
            frame_detector: FrameDetector::new(),
            require_size,
            keep_rgb,
        })
    }

    /// Decode, SIFT, detect for one paired frame; stage times are added to `times`.
    pub fn compute(
        &mut self,
        frame: FrameBytes,
        paired: &PairedFrame,
        mut times: StageTimes,
    ) -> Result<Computed, FrameDrop> {
        let start = Instant::now();
        let det = &*self.det;
        let size = self
            .require_size
            .then(|| (det.camera.width_px(), det.camera.height_px()));
        let decoded = times.time(Stage::Decode, || {
            let bytes = frame
                .encoded
                .map_err(|e| FrameDrop::new(DropReason::Read, e.to_string()))?;
            decode_frame(&bytes, size)
        })?;
        let features = times.time(Stage::Extract, || {
            extract_features(&mut self.extractor, &decoded.grey)
        })?;
        let uncertainty = PoseUncertainty {
            sigma_position_enu_m: paired.camera.sigma_center_enu_m.into(),
            sigma_attitude_rad: paired.camera.sigma_attitude_rad,
        };
        let (outcome, regions) = detect(
            &mut self.frame_detector,
            det,
            &paired.camera.cam_from_world,
            &uncertainty,
            &features,
            &mut times,
        )?;
        times.add(Stage::Compute, micros(start.elapsed()));
        let rgb = self.keep_rgb.then_some(decoded.rgb);
        let result = frame_result(frame.seq, paired, features.len(), &outcome, &regions, times);
        if det.parallax.is_none() {
            return Ok(Computed::Done(FrameWithImage { result, rgb }));
        }
        let view = View::new(&det.camera, outcome.pose, &features, &outcome.matches)
            .map_err(|e| FrameDrop::new(DropReason::Detect, e.to_string()))?;
        Ok(Computed::Held(Box::new(HeldFrame {
            result,
            view,
            projection: outcome.projection.points,
            rgb,
        })))
    }
}

/// The record of a detected frame, with its single-frame regions.
fn frame_result(
    seq: u32,
    paired: &PairedFrame,
    frame_features: usize,
    outcome: &FrameDetection,
    regions: &[ChangeRegion],
    times: StageTimes,
) -> FrameResult {
    let center = outcome.pose.center_in_a();
    let refinement = outcome.refinement.as_ref();
    FrameResult {
        seq,
        exposure_time_us: paired.exposure_time_us,
        exposure_boot_us: paired.exposure_boot_us,
        frame_features,
        projected_points: outcome.projection.points.len(),
        first_pass_matches: outcome.first_pass_matches,
        matches: outcome.matches.matches.len(),
        pose_source: if outcome.second_pass {
            PoseSource::Refined
        } else {
            PoseSource::Mavlink
        },
        altitude_source: paired.altitude_source,
        refine_inliers: refinement.map(|r| r.inliers.len()),
        refine_rmse_px: refinement
            .map(|r| r.reprojection_rmse_px)
            .filter(|v| v.is_finite()),
        camera_center_enu_m: [center.x, center.y, center.z],
        regions: regions
            .iter()
            .map(|r| RegionOut::new(r.bbox_px, r.feature_count, r.score, r.density))
            .collect(),
        changes: Vec::new(),
        times,
        annotated: None,
    }
}
