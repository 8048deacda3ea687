//! The multi-view stage: each processed frame waits (one frame) for its successor, then its
//! detections come from the multi-view test ([`mapdelta_change::parallax`]) against the
//! previous and the next processed frame; its objects join change tracks
//! ([`mapdelta_change::track`]), and established tracks it did not find by clustering are
//! looked for by their 3D boxes.
//!
//! Invariants: frames leave in the order they were processed; every frame pushed leaves
//! exactly once (from [`ParallaxWindow::push`] when the next frame arrives, or from
//! [`ParallaxWindow::flush`] at the end of the stream); a neighbour further than
//! `max_neighbour_gap_us` away in exposure time is not used; the earlier neighbour is the most
//! recent of the last [`HISTORY`] frames that is at least `min_baseline_m` away in pose (a
//! hovering drone's previous frame is too close to triangulate). The window holds at most
//! `HISTORY + 2` frames' features (a few MB) and, when classifying or annotating, one decoded
//! image. It is
//! one ordered stage after the compute workers (`crate::finish`), so with several workers
//! the neighbours are still the previous and the next frame in processing order.

use std::time::Instant;

use image::RgbImage;
use mapdelta_change::parallax::{find_objects, project_box, ParallaxResult, View};
use mapdelta_change::{ChangeError, ChangeTracker, Observation, TrackConfig, TrackEstimate};
use mapdelta_detect::ProjectedPoint;
use nalgebra::Vector3;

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

/// The frames the multi-view test still needs (the last one that left, as a neighbour, and
/// the one waiting for its successor) and the change tracks its objects joined.
#[derive(Debug)]
pub struct ParallaxWindow {
    /// The last frames that left, oldest first, at most [`HISTORY`].
    previous: std::collections::VecDeque<(View, u64)>,
    pending: Option<HeldFrame>,
    tracker: ChangeTracker,
}

/// Frames kept as earlier neighbours: a frame whose previous frame is too close in pose
/// (hovering) uses the most recent of these that is far enough.
pub const HISTORY: usize = 4;

impl ParallaxWindow {
    /// An empty window whose objects join change tracks with `tracks`.
    pub fn new(tracks: TrackConfig) -> Result<Self, ChangeError> {
        Ok(Self {
            previous: std::collections::VecDeque::with_capacity(HISTORY),
            pending: None,
            tracker: ChangeTracker::new(tracks)?,
        })
    }

    /// The change tracks so far.
    pub fn tracker(&self) -> &ChangeTracker {
        &self.tracker
    }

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
        let min_baseline_m = det.parallax.as_ref().map_or(0.0, |c| c.min_baseline_m);
        let mut neighbours: Vec<&View> = Vec::with_capacity(2);
        let earlier = earlier_neighbour(
            self.previous
                .iter()
                .map(|(v, time_us)| (v.center_world_m, *time_us)),
            (view.center_world_m, now_us),
            max_gap,
            min_baseline_m,
        );
        if let Some((v, _)) = earlier.and_then(|i| self.previous.get(i)) {
            neighbours.push(v);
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
                            let mut r = region(&view, o.bbox_px, o.score, o.seeds);
                            r.position_enu_m = Some(o.center_world_m);
                            r.seed_points_world_m = o.seed_points_world_m.clone();
                            r.support_height_m = Some(o.support_height_m);
                            r
                        })
                        .collect();
                    self.track(det, &view, &found, &mut result);
                }
                Err(e) => {
                    // A config error is caught at start; keep the frame, without regions.
                    tracing::warn!(seq = result.seq, error = %e, "multi-view test failed");
                    result.regions.clear();
                }
            }
        }
        result.times.add(Stage::Parallax, micros(t.elapsed()));
        if self.previous.len() >= HISTORY {
            self.previous.pop_front();
        }
        self.previous.push_back((view, now_us));
        FrameWithImage { result, rgb }
    }

    /// Puts the frame's objects into change tracks (sets their `track_id`), then looks for
    /// every established track the clustering did not find: when enough of this frame's
    /// seeds lie inside the track's 3D box, the box's image is a region of the track too
    /// (`[change.track] redetect_*`; `docs/change-score.md`, "Change tracks").
    fn track<D: AsRef<[u8]>>(
        &mut self,
        det: &Detector<D>,
        view: &View,
        found: &ParallaxResult,
        result: &mut FrameResult,
    ) {
        let observations: Vec<Observation<'_>> = result
            .regions
            .iter()
            .map(|r| Observation {
                seeds_world_m: &r.seed_points_world_m,
                support_height_m: r.support_height_m.unwrap_or(f64::NAN),
            })
            .collect();
        let ids = self.tracker.observe(result.seq, &observations);
        for (r, id) in result.regions.iter_mut().zip(&ids) {
            r.track_id = *id;
        }
        let cfg = self.tracker.config().clone();
        if cfg.redetect_min_frames > 0 {
            self.redetect(det, view, found, result, &ids);
        }
        if cfg.boxes_from_tracks {
            self.boxes_from_tracks(det, view, result);
        }
    }

    /// The image box of each region whose track is established (`redetect_min_frames`
    /// frames): the track's fused 3D box, seen from this frame, replaces the box of this
    /// frame's seeds (one side of the object); regions of one track become one.
    fn boxes_from_tracks<D: AsRef<[u8]>>(
        &self,
        det: &Detector<D>,
        view: &View,
        result: &mut FrameResult,
    ) {
        let min_frames = self.tracker.config().redetect_min_frames.max(1);
        let mut out: Vec<RegionOut> = Vec::with_capacity(result.regions.len());
        for mut r in std::mem::take(&mut result.regions) {
            let track = r.track_id.and_then(|id| self.tracker.get(id));
            if let Some(t) = track.filter(|t| t.frames_observed >= min_frames) {
                let (lo, hi) = t.box_world_m();
                if let Some(b) = project_box(
                    &det.camera,
                    &view.cam_from_world,
                    &Vector3::from(lo),
                    &Vector3::from(hi),
                ) {
                    let seeds = r.seeds.unwrap_or(0);
                    let mut merged = region(view, b, r.score, seeds);
                    merged.position_enu_m = r.position_enu_m;
                    merged.track_id = r.track_id;
                    merged.support_height_m = r.support_height_m;
                    merged.seed_points_world_m = std::mem::take(&mut r.seed_points_world_m);
                    r = merged;
                }
            }
            match out
                .iter_mut()
                .find(|o| o.track_id.is_some() && o.track_id == r.track_id)
            {
                Some(o) => {
                    o.seeds = Some(o.seeds.unwrap_or(0) + r.seeds.unwrap_or(0));
                    o.score = o.score.max(r.score);
                    o.seed_points_world_m.extend(r.seed_points_world_m);
                }
                None => out.push(r),
            }
        }
        result.regions = out;
    }

    /// Looks for the established tracks that no object of this frame joined (`joined`).
    fn redetect<D: AsRef<[u8]>>(
        &mut self,
        det: &Detector<D>,
        view: &View,
        found: &ParallaxResult,
        result: &mut FrameResult,
        joined: &[Option<u32>],
    ) {
        let cfg = self.tracker.config().clone();
        let ids = joined;
        let wanted: Vec<TrackEstimate> = self
            .tracker
            .tracks()
            .filter(|t| {
                t.frames_observed >= cfg.redetect_min_frames && !ids.contains(&Some(t.track_id))
            })
            .cloned()
            .collect();
        for track in wanted {
            let (id, centre) = (track.track_id, track.position_enu_m);
            let (lo, hi) = track.box_world_m();
            let m = cfg.redetect_margin_m;
            let inside = |p: &[f64; 3]| {
                (0..2).all(|k| p[k] >= lo[k] - m && p[k] <= hi[k] + m)
                    && p[2] > lo[2]
                    && p[2] <= hi[2] + m
            };
            let seeds: Vec<[f64; 3]> = found
                .triangulated
                .iter()
                .filter(|t| t.seed && inside(&t.point_world_m))
                .map(|t| t.point_world_m)
                .collect();
            if seeds.len() < cfg.redetect_min_seeds {
                continue;
            }
            let (lo_v, hi_v) = (Vector3::from(lo), Vector3::from(hi));
            let Some(bbox) = project_box(&det.camera, &view.cam_from_world, &lo_v, &hi_v) else {
                continue;
            };
            let in_box = found
                .triangulated
                .iter()
                .filter(|t| {
                    t.pixel_px[0] >= bbox[0]
                        && t.pixel_px[0] < bbox[2]
                        && t.pixel_px[1] >= bbox[1]
                        && t.pixel_px[1] < bbox[3]
                })
                .count();
            let score = seeds.len() as f32 / in_box.max(seeds.len()) as f32;
            let support = lo[2];
            let added = self.tracker.extend(
                id,
                result.seq,
                &Observation {
                    seeds_world_m: &seeds,
                    support_height_m: support,
                },
            );
            if !added {
                continue;
            }
            let mut r = region(view, bbox, score, seeds.len());
            r.position_enu_m = Some(centre);
            r.track_id = Some(id);
            r.support_height_m = Some(support);
            r.seed_points_world_m = seeds;
            result.regions.push(r);
        }
    }
}

/// Index (oldest first) of the earlier frame to triangulate against: the most recent of
/// `previous` (camera centre, exposure µs) within `max_gap_us` of `now` and at least
/// `min_baseline_m` from its camera centre.
fn earlier_neighbour(
    previous: impl DoubleEndedIterator<Item = (Vector3<f64>, u64)> + ExactSizeIterator,
    now: (Vector3<f64>, u64),
    max_gap_us: u64,
    min_baseline_m: f64,
) -> Option<usize> {
    let n = previous.len();
    previous
        .rev()
        .position(|(centre, time_us)| {
            now.1.abs_diff(time_us) <= max_gap_us && (centre - now.0).norm() >= min_baseline_m
        })
        .map(|k| n - 1 - k)
}

/// A multi-view region of `view` with box `bbox_px`: its unmatched features and their density.
fn region(view: &View, bbox_px: [f32; 4], score: f32, seeds: usize) -> RegionOut {
    let b = bbox_px;
    let area = ((b[2] - b[0]) * (b[3] - b[1])).max(1.0);
    let features = view.unmatched_in(&b);
    RegionOut {
        seeds: Some(seeds),
        ..RegionOut::new(b, features, score, features as f32 * 1000.0 / area)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_earlier_neighbour_is_the_latest_far_enough_frame_in_the_gap() {
        let at = |x: f64, t: u64| (Vector3::new(x, 0.0, 2.0), t);
        let now = at(1.0, 10_000_000);
        // Moving: the previous frame.
        let moving = [at(-1.0, 7_000_000), at(0.0, 8_000_000)];
        assert_eq!(
            earlier_neighbour(moving.into_iter(), now, 5_000_000, 0.1),
            Some(1)
        );
        // Hovering since the first frame: the last frames are too close, the first is not.
        let hover = [
            at(0.0, 6_000_000),
            at(0.98, 7_000_000),
            at(0.99, 8_000_000),
            at(1.0, 9_000_000),
        ];
        assert_eq!(
            earlier_neighbour(hover.into_iter(), now, 5_000_000, 0.1),
            Some(0)
        );
        // The far one is outside the time gap: no earlier neighbour (a lone frame).
        assert_eq!(
            earlier_neighbour(hover.into_iter(), now, 3_500_000, 0.1),
            None
        );
        assert_eq!(
            earlier_neighbour(std::iter::empty(), now, 5_000_000, 0.1),
            None
        );
    }
}
