//! The classify stage: each change region's crop goes through the ImageNet classifier
//! (`mapdelta-classify`, tract), its classification joins the evidence of the region's change
//! track (set before this stage by the change tracker, `mapdelta_change::track`), and the
//! map-update policy decides on the track's accumulated evidence.
//!
//! Invariants: the model and the policy are loaded and checked when the pipeline starts (a
//! missing or wrong model is an error then, not at the first frame); one [`Labeller`] is
//! owned by the ordered stage after compute (`crate::finish`), so the change tracks see every
//! frame in processing order whatever the number of compute workers; a region without a track
//! (no 3D position) is decided on its own frame's evidence only.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbImage;
use mapdelta_classify::{
    ChangeTrack, Classifier, ClassifierConfig, CompiledPolicy, MapUpdatePolicy, PixelBox,
};
use serde::{Deserialize, Serialize};

use crate::sink::RegionOut;

/// `[classify]` of the pipeline config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClassifySection {
    /// Classify each region and decide on map updates (false: `label` stays null).
    pub enabled: bool,
    /// Classifier config (`models/mobilenet_v2_imagenet1k_v1.toml` shape); relative to the
    /// pipeline config's folder. Absent: the checkout's `models/` MobileNetV2.
    pub classifier: Option<PathBuf>,
    /// Map-update policy (`config/map_update_policy.toml` shape); relative to the pipeline
    /// config's folder. Absent: the checkout's `config/map_update_policy.toml`.
    pub policy: Option<PathBuf>,
}

impl Default for ClassifySection {
    fn default() -> Self {
        Self {
            enabled: true,
            classifier: None,
            policy: None,
        }
    }
}

/// Why the classify stage could not start.
#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    /// The classifier config, model, labels or policy were refused.
    #[error(transparent)]
    Classify(#[from] mapdelta_classify::ClassifyError),
}

/// What a [`Labeller`] is built from: the checked classifier config and the compiled
/// policy. Building it loads the model once (so a bad model fails at start); that classifier
/// goes to the first labeller.
#[derive(Debug)]
pub struct LabellerSetup {
    config: ClassifierConfig,
    policy: Arc<CompiledPolicy>,
    first: std::sync::Mutex<Option<Classifier>>,
}

impl LabellerSetup {
    /// Loads the classifier and the policy named by `section` (relative paths from
    /// `config_dir`, the pipeline config file's folder); `Ok(None)` when disabled.
    pub fn load(section: &ClassifySection, config_dir: &Path) -> Result<Option<Self>, LabelError> {
        if !section.enabled {
            return Ok(None);
        }
        // `join` keeps an absolute path as it is.
        let resolve = |p: &PathBuf| config_dir.join(p);
        let config = match &section.classifier {
            Some(p) => ClassifierConfig::from_toml_file(&resolve(p))?,
            None => ClassifierConfig::mobilenet_v2(&ClassifierConfig::workspace_models_dir()),
        };
        let policy_path = section
            .policy
            .as_ref()
            .map(resolve)
            .unwrap_or_else(MapUpdatePolicy::workspace_default_path);
        let classifier = Classifier::load(config.clone())?;
        let policy = MapUpdatePolicy::from_toml_file(&policy_path)?
            .compile(classifier.num_classes(), &policy_path)?;
        Ok(Some(Self {
            config,
            policy: Arc::new(policy),
            first: std::sync::Mutex::new(Some(classifier)),
        }))
    }

    /// A labeller with its own classifier and tracks (the first gets the classifier loaded
    /// at start).
    pub fn labeller(&self) -> Result<Labeller, LabelError> {
        let reuse = self.first.lock().ok().and_then(|mut g| g.take());
        let classifier = match reuse {
            Some(c) => c,
            None => Classifier::load(self.config.clone())?,
        };
        Ok(Labeller {
            classifier,
            policy: self.policy.clone(),
            tracks: Vec::new(),
        })
    }
}

#[derive(Debug)]
struct Track {
    id: u32,
    evidence: ChangeTrack,
}

/// What the classify stage knows of one change track.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackLabel {
    /// Top-1 class of the track's mean probabilities.
    pub label: Option<String>,
    /// Its mean probability.
    pub label_confidence: Option<f32>,
    /// The map-update decision on the track's evidence.
    pub map_update: mapdelta_classify::MapUpdateDecision,
}

/// A classifier, the policy and the change tracks seen so far.
#[derive(Debug)]
pub struct Labeller {
    classifier: Classifier,
    policy: Arc<CompiledPolicy>,
    tracks: Vec<Track>,
}

/// Tracks kept at most (the oldest are forgotten first).
const MAX_TRACKS: usize = 256;

impl Labeller {
    /// Classifies every region of one frame (`rgb`, the decoded frame) and fills `label`,
    /// `label_confidence`, `track_id` and `map_update`. A region whose crop is refused stays
    /// unlabelled and a classifier failure leaves all labels empty; both are logged and the
    /// detections themselves are kept.
    pub fn label(&mut self, rgb: &RgbImage, regions: &mut [RegionOut]) {
        // The crops, and for each the index of its region.
        let mut crops = Vec::with_capacity(regions.len());
        let mut crop_region = Vec::with_capacity(regions.len());
        for (i, r) in regions.iter().enumerate() {
            let b = r.bbox_px;
            let prepared = PixelBox::from_f32(b)
                .map_err(|e| e.to_string())
                .and_then(|region| {
                    (self.classifier.prepare_region(rgb, region)).map_err(|e| e.to_string())
                });
            match prepared {
                Ok(c) => {
                    crops.push(c);
                    crop_region.push(i);
                }
                Err(e) => {
                    tracing::warn!(error = %e, bbox = ?b, "region crop refused; not classified");
                }
            }
        }
        if crops.is_empty() {
            return;
        }
        let classes = match self.classifier.classify(&crops) {
            Ok(c) => c,
            Err(e) => {
                tracing::warn!(error = %e, "classification failed; regions kept unlabelled");
                return;
            }
        };
        let policy = self.policy.clone();
        for (&i, c) in crop_region.iter().zip(&classes) {
            let Some(r) = regions.get_mut(i) else {
                continue;
            };
            if let Some(&top) = c.top_k_indices(1).first() {
                r.label = self.classifier.labels().get(top).cloned();
                r.label_confidence = c.probabilities.get(top).copied();
            }
            let b = r.bbox_px;
            let extent =
                (f64::from((b[2] - b[0]).max(0.0)) * f64::from((b[3] - b[1]).max(0.0))).sqrt();
            match r.track_id {
                Some(id) => {
                    let track = self.track(id);
                    track.evidence.observe(c, r.features, extent);
                    r.map_update = Some(policy.decide(&track.evidence.evidence()));
                }
                None => {
                    let mut alone = ChangeTrack::new(self.classifier.num_classes());
                    alone.observe(c, r.features, extent);
                    r.map_update = Some(policy.decide(&alone.evidence()));
                }
            }
        }
    }

    /// The accumulated label and decision of change track `track_id`, if it was classified.
    pub fn track_label(&self, track_id: u32) -> Option<TrackLabel> {
        let t = self.tracks.iter().find(|t| t.id == track_id)?;
        let probs = t.evidence.mean_probabilities();
        let top = probs
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map(|(i, _)| i);
        Some(TrackLabel {
            label: top.and_then(|i| self.classifier.labels().get(i).cloned()),
            label_confidence: top.and_then(|i| probs.get(i).copied()),
            map_update: self.policy.decide(&t.evidence.evidence()),
        })
    }

    /// The evidence of track `id`, started when first seen.
    fn track(&mut self, id: u32) -> &mut Track {
        let index = match self.tracks.iter().position(|t| t.id == id) {
            Some(i) => i,
            None => {
                if self.tracks.len() >= MAX_TRACKS {
                    self.tracks.remove(0);
                }
                self.tracks.push(Track {
                    id,
                    evidence: ChangeTrack::new(self.classifier.num_classes()),
                });
                self.tracks.len() - 1
            }
        };
        &mut self.tracks[index]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A region whose crop is refused (outside the frame) stays unlabelled; the frame's other
    /// regions are still classified, tracked and decided on.
    #[test]
    fn a_refused_crop_leaves_the_other_regions_labelled() {
        let setup = LabellerSetup::load(&ClassifySection::default(), Path::new("."))
            .expect("default model and policy")
            .expect("enabled by default");
        let mut labeller = setup.labeller().expect("labeller");
        let rgb = RgbImage::from_fn(320, 240, |x, y| {
            image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x * y) % 256) as u8])
        });
        let mut regions = vec![
            RegionOut::new([400.0, 10.0, 450.0, 60.0], 12, 0.9, 1.0),
            RegionOut {
                position_enu_m: Some([1.0, 2.0, 0.5]),
                track_id: Some(4),
                ..RegionOut::new([40.0, 30.0, 120.0, 110.0], 30, 0.8, 2.0)
            },
            RegionOut::new([10.0, 10.0, 90.0, 90.0], 20, 0.8, 2.0),
        ];
        labeller.label(&rgb, &mut regions);
        let (bad, good) = (&regions[0], &regions[1]);
        assert!(bad.label.is_none() && bad.map_update.is_none());
        assert!(
            good.label.as_deref().is_some_and(|l| !l.is_empty()),
            "{good:?}"
        );
        assert!(good.label_confidence.is_some_and(|c| c > 0.0 && c <= 1.0));
        assert!(good.map_update.is_some());
        let track = labeller.track_label(4).expect("track 4 classified");
        assert_eq!(track.label, good.label);
        assert_eq!(labeller.track_label(5), None, "never seen");
        // Without a track, the region is still decided on, on its own evidence.
        assert!(regions[2].map_update.is_some() && regions[2].label.is_some());
    }
}
