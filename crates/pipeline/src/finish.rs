//! The ordered stage after compute: multi-view test -> change tracks -> classify -> change
//! records -> annotate (draw boxes).
//!
//! Invariants: frames enter in the order the compute workers took them from the mailbox
//! ([`Reorder`] restores it when several workers finish out of order), so the multi-view
//! window's neighbours and the change tracks do not depend on the number of workers; every
//! frame that enters leaves exactly once, with its final regions tracked and classified, the
//! change tracks it updated as [`ChangeOut`]s (the last frame of a stream carries every track,
//! final) and, when annotating, its image with the boxes drawn (written by the image sink,
//! not here).

use std::collections::BTreeMap;
use std::sync::Arc;

use mapdelta_change::{TrackConfig, TrackEstimate};
use mapdelta_geom::geodesy::LocalTangentFrame;
use nalgebra::Vector3;

use crate::counters::Stage;
use crate::labels::Labeller;
use crate::multiview::ParallaxWindow;
use crate::sink::ChangeOut;
use crate::stages::{draw_boxes, Detector, FrameWithImage};
use crate::worker::Computed;

/// The multi-view window, the labeller and the annotation switch (see the module docs; owned
/// like a worker's scratch state, [`crate::worker`]).
#[derive(Debug)]
pub struct Finisher<D: AsRef<[u8]>> {
    det: Arc<Detector<D>>,
    window: ParallaxWindow,
    enu: LocalTangentFrame,
    labeller: Option<Labeller>,
    annotate: bool,
}

impl<D: AsRef<[u8]>> Finisher<D> {
    /// Tracks changes with `tracks` (checked: [`TrackConfig::validate`]), classifies with
    /// `labeller` (if any); draws the boxes when `annotate`.
    pub fn new(
        det: Arc<Detector<D>>,
        tracks: TrackConfig,
        labeller: Option<Labeller>,
        annotate: bool,
    ) -> Result<Self, mapdelta_change::ChangeError> {
        let enu = LocalTangentFrame::new(det.map.origin());
        Ok(Self {
            det,
            window: ParallaxWindow::new(tracks)?,
            enu,
            labeller,
            annotate,
        })
    }

    /// The next computed frame, in processing order; returns the frame that is complete now
    /// (this one with the multi-view test off, else the one before it).
    pub fn push(&mut self, computed: Computed) -> Option<FrameWithImage> {
        let complete = match computed {
            Computed::Done(frame) => Some(frame),
            Computed::Held(held) => self.window.push(&self.det, *held),
        };
        complete.map(|f| self.label_and_annotate(f))
    }

    /// The frame waiting in the multi-view window for a later neighbour, finished against its
    /// earlier ones only: when no frame has come for so long that none would be a neighbour
    /// (a live flight that paused or ended). The window goes on with the next frame.
    pub fn release(&mut self) -> Option<FrameWithImage> {
        let held = self.window.flush(&self.det)?;
        Some(self.label_and_annotate(held))
    }

    /// End of stream: the frame still waiting in the multi-view window, carrying every
    /// change track's final estimate.
    pub fn flush(&mut self) -> Option<FrameWithImage> {
        let last = self.window.flush(&self.det)?;
        let mut last = self.label_and_annotate(last);
        last.result.changes = self
            .window
            .tracker()
            .tracks()
            .filter(|t| t.frames_observed > 0)
            .map(|t| self.change_out(t, true))
            .collect();
        Some(last)
    }

    fn change_out(&self, t: &TrackEstimate, is_final: bool) -> ChangeOut {
        let p = t.position_enu_m;
        let g = self.enu.geodetic_from_enu(&Vector3::new(p[0], p[1], p[2]));
        let label = self
            .labeller
            .as_ref()
            .and_then(|l| l.track_label(t.track_id));
        ChangeOut {
            track_id: t.track_id,
            position_enu_m: p,
            lat_deg: g.lat_deg,
            lon_deg: g.lon_deg,
            h_ellipsoid_m: g.h_ellipsoid_m,
            sigma_m: t.sigma_m,
            extent_m: t.extent_m,
            frames_observed: t.frames_observed,
            first_frame: t.first_frame,
            last_frame: t.last_frame,
            label: label.as_ref().and_then(|l| l.label.clone()),
            label_confidence: label.as_ref().and_then(|l| l.label_confidence),
            map_update: label.and_then(|l| serde_json::to_value(l.map_update).ok()),
            is_final,
        }
    }

    /// Tracks and classifies the final regions, adds the updated tracks' change records and
    /// draws the boxes; the image goes on only when annotating.
    fn label_and_annotate(&mut self, frame: FrameWithImage) -> FrameWithImage {
        let FrameWithImage {
            mut result,
            rgb: image,
        } = frame;
        let mut touched: Vec<u32> = result.regions.iter().filter_map(|r| r.track_id).collect();
        touched.sort_unstable();
        touched.dedup();
        if let (Some(l), Some(rgb)) = (self.labeller.as_mut(), image.as_ref()) {
            result
                .times
                .time(Stage::Classify, || l.label(rgb, &mut result.regions));
        }
        result.changes = touched
            .iter()
            .filter_map(|&id| self.window.tracker().get(id))
            .map(|t| self.change_out(t, false))
            .collect();
        let annotated = match image {
            Some(mut rgb) if self.annotate => {
                let boxes: Vec<[f32; 4]> = result.regions.iter().map(|r| r.bbox_px).collect();
                result.times.time(Stage::Annotate, || {
                    draw_boxes(&mut rgb, &boxes, [255, 0, 0], 3)
                });
                Some(rgb)
            }
            _ => None,
        };
        FrameWithImage {
            result,
            rgb: annotated,
        }
    }
}

/// Puts items numbered 0, 1, 2, ... back in order.
#[derive(Debug)]
pub struct Reorder<T> {
    next: u64,
    waiting: BTreeMap<u64, T>,
}

impl<T> Default for Reorder<T> {
    fn default() -> Self {
        Self {
            next: 0,
            waiting: BTreeMap::new(),
        }
    }
}

impl<T> Reorder<T> {
    /// Adds item `number`.
    pub fn insert(&mut self, number: u64, item: T) {
        self.waiting.insert(number, item);
    }

    /// The next item in order, if it has arrived.
    pub fn pop_next(&mut self) -> Option<T> {
        let item = self.waiting.remove(&self.next)?;
        self.next += 1;
        Some(item)
    }

    /// End of input: the lowest-numbered item left, skipping numbers that never arrived.
    pub fn pop_remaining(&mut self) -> Option<T> {
        let (number, item) = self.waiting.pop_first()?;
        self.next = number + 1;
        Some(item)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reorder_releases_in_number_order() {
        let mut r = Reorder::default();
        r.insert(1, "b");
        assert_eq!(r.pop_next(), None);
        r.insert(0, "a");
        assert_eq!(r.pop_next(), Some("a"));
        assert_eq!(r.pop_next(), Some("b"));
        assert_eq!(r.pop_next(), None);
        r.insert(4, "e");
        r.insert(3, "d");
        assert_eq!(r.pop_next(), None, "2 has not arrived");
        assert_eq!(r.pop_remaining(), Some("d"));
        assert_eq!(r.pop_next(), Some("e"));
        assert_eq!(r.pop_remaining(), None);
    }
}
