//! The multi-view stage: each processed frame waits (one frame) for its successor, then its
//! detections come from the multi-view test ([`mapdelta_change::parallax`]) against the
//! previous and the next processed frame.
//!
//! Invariants: frames leave in the order they were processed; every frame pushed leaves
//! exactly once (from [`ParallaxWindow::push`] when the next frame arrives, or from
//! [`ParallaxWindow::flush`] at the end of the stream); a neighbour further than
//! `max_neighbour_gap_us` away in exposure time is not used. The window holds at most two
//! frames' features (a few MB) and, when classifying or annotating, one decoded image. It is
//! one ordered stage after the compute workers (`crate::finish`), so with several workers
//! the neighbours are still the previous and the next frame in processing order.

use std::time::Instant;

use image::RgbImage;
use mapdelta_change::parallax::{find_objects, View};
use mapdelta_detect::ProjectedPoint;

use crate::counters::{micros, Stage};
use crate::sink::{FrameResult, RegionOut};
use crate::stages::{Detector, FrameWithImage};

/// A processed frame waiting for its successor.
#[derive(Debug)]
pub struct HeldFrame {
    /// Its result so far (the single-frame regions, replaced when it leaves).
    pub result: FrameResult,
    /// Its features as seen by the multi-view test.
    pub view: View,
    /// Its final projection of the map.
    pub projection: Vec<ProjectedPoint>,
    /// The decoded image, kept when regions are classified or annotated PNGs written.
    pub rgb: Option<RgbImage>,
}

impl HeldFrame {
    fn time_us(&self) -> u64 {
        self.result.exposure_boot_us
    }
}

/// The frames the multi-view test still needs: the last one that left (as a neighbour) and
/// the one waiting for its successor.
#[derive(Debug, Default)]
pub struct ParallaxWindow {
    previous: Option<(View, u64)>,
    pending: Option<HeldFrame>,
}

impl ParallaxWindow {
    /// Adds the newest processed frame; returns the frame before it, now complete.
    pub fn push<D: AsRef<[u8]>>(
        &mut self,
        det: &Detector<D>,
        frame: HeldFrame,
    ) -> Option<FrameWithImage> {
        let out = self.pending.take().map(|held| {
            let next = Some((&frame.view, frame.time_us()));
            self.finish(det, held, next)
        });
        self.pending = Some(frame);
        out
    }

    /// End of stream: the waiting frame, tested against its previous frame only.
    pub fn flush<D: AsRef<[u8]>>(&mut self, det: &Detector<D>) -> Option<FrameWithImage> {
        let held = self.pending.take()?;
        Some(self.finish(det, held, None))
    }

    fn finish<D: AsRef<[u8]>>(
        &mut self,
        det: &Detector<D>,
        held: HeldFrame,
        next: Option<(&View, u64)>,
    ) -> FrameWithImage {
        let HeldFrame {
            mut result,
            view,
            projection,
            rgb,
        } = held;
        let t = Instant::now();
        let now_us = result.exposure_boot_us;
        let max_gap = det.max_neighbour_gap_us;
        let near = |time_us: u64| now_us.abs_diff(time_us) <= max_gap;
        let mut neighbours: Vec<&View> = Vec::with_capacity(2);
        if let Some((v, time_us)) = &self.previous {
            if near(*time_us) {
                neighbours.push(v);
            }
        }
        if let Some((v, time_us)) = next {
            if near(time_us) {
                neighbours.push(v);
            }
        }
        if let Some(cfg) = &det.parallax {
            let free_space = det.map.free_space();
            match find_objects(
                det.map.positions_enu_m(),
                free_space.as_ref(),
                &det.camera,
                &view,
                &projection,
                &neighbours,
                cfg,
            ) {
                Ok(found) => {
                    tracing::debug!(
                        seq = result.seq,
                        neighbours = found.neighbours_used,
                        triangulated = found.triangulated.len(),
                        objects = found.objects.len(),
                        "multi-view test"
                    );
                    result.regions = found
                        .objects
                        .iter()
                        .map(|o| {
                            let b = o.bbox_px;
                            let area = ((b[2] - b[0]) * (b[3] - b[1])).max(1.0);
                            let features = view.unmatched_in(&b);
                            RegionOut {
                                position_enu_m: Some(o.center_world_m),
                                seeds: Some(o.seeds),
                                seed_points_world_m: o.seed_points_world_m.clone(),
                                support_height_m: Some(o.support_height_m),
                                ..RegionOut::new(
                                    b,
                                    features,
                                    o.score,
                                    features as f32 * 1000.0 / area,
                                )
                            }
                        })
                        .collect();
                }
                Err(e) => {
                    // A config error is caught at start; keep the frame, without regions.
                    tracing::warn!(seq = result.seq, error = %e, "multi-view test failed");
                    result.regions.clear();
                }
            }
        }
        result.times.add(Stage::Parallax, micros(t.elapsed()));
        self.previous = Some((view, now_us));
        FrameWithImage { result, rgb }
    }
}
