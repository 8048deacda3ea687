//! The ordered stage after compute: multi-view test -> classify -> annotate (draw boxes).
//!
//! Invariants: frames enter in the order the compute workers took them from the mailbox
//! ([`Reorder`] restores it when several workers finish out of order), so the multi-view
//! window's neighbours and the change tracks do not depend on the number of workers; every
//! frame that enters leaves exactly once, with its final regions classified and, when
//! annotating, its image with the boxes drawn (written by the image sink, not here).

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::counters::Stage;
use crate::labels::Labeller;
use crate::multiview::ParallaxWindow;
use crate::stages::{draw_boxes, Detector, FrameWithImage};
use crate::worker::Computed;

/// The multi-view window, the labeller and the annotation switch (see the module docs; owned
/// like a worker's scratch state, [`crate::worker`]).
#[derive(Debug)]
pub struct Finisher<D: AsRef<[u8]>> {
    det: Arc<Detector<D>>,
    window: ParallaxWindow,
    labeller: Option<Labeller>,
    annotate: bool,
}

impl<D: AsRef<[u8]>> Finisher<D> {
    /// Classifies with `labeller` (if any); draws the boxes when `annotate`.
    pub fn new(det: Arc<Detector<D>>, labeller: Option<Labeller>, annotate: bool) -> Self {
        Self {
            det,
            window: ParallaxWindow::default(),
            labeller,
            annotate,
        }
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

    /// End of stream: the frame still waiting in the multi-view window.
    pub fn flush(&mut self) -> Option<FrameWithImage> {
        let last = self.window.flush(&self.det)?;
        Some(self.label_and_annotate(last))
    }

    /// Classifies the final regions and draws them; the image goes on only when annotating.
    fn label_and_annotate(&mut self, frame: FrameWithImage) -> FrameWithImage {
        let FrameWithImage {
            mut result,
            rgb: image,
        } = frame;
        if let (Some(l), Some(rgb)) = (self.labeller.as_mut(), image.as_ref()) {
            result
                .times
                .time(Stage::Classify, || l.label(rgb, &mut result.regions));
        }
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
