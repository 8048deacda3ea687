//! The map-update decision (thesis step 12): is a detected change worth updating the map for?
//!
//! Classes are put in named groups (people, vehicles, animals: transient; structures, furniture,
//! containers: static). A change is judged on the *summed* softmax probability of each group, so
//! a cat split over "tabby" / "tiger cat" / "Egyptian cat" still counts as one confident animal.
//! Rules, in order: too few features or too small a region -> no update; the most probable group
//! is transient -> no update; it is static, or nothing is confident and the region is large ->
//! an update candidate, which becomes an update once seen in enough frames. The default policy is
//! `config/map_update_policy.toml`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::ClassifyError;
use crate::model::Classification;

/// What a label group means for the map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroupAction {
    /// Things that move or leave (people, vehicles, animals): never a map update.
    Transient,
    /// Things that stay (structures, furniture, containers): an update candidate.
    Update,
}

/// A named set of classes with one action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelGroup {
    /// Group name, reported in decisions.
    pub name: String,
    /// What the group means.
    pub action: GroupAction,
    /// The group's summed probability must reach this for the change to count as this group.
    pub min_probability: f32,
    /// Inclusive class-index ranges `[first, last]`.
    #[serde(default)]
    pub ranges: Vec<[usize; 2]>,
    /// Single class indices.
    #[serde(default)]
    pub indices: Vec<usize>,
}

/// The configurable policy (serde form of `config/map_update_policy.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapUpdatePolicy {
    /// Fewer unmatched features than this in the change region: no update (noise).
    pub min_feature_count: usize,
    /// Region extent `sqrt(width * height)` below this: no update.
    pub min_region_extent_px: f64,
    /// An update candidate must have been observed in at least this many frames.
    pub min_frames_observed: u32,
    /// No group confident enough: update candidate only if the region extent is at least this.
    pub unknown_min_region_extent_px: f64,
    /// The label groups (TOML `[[group]]` tables).
    #[serde(rename = "group")]
    pub groups: Vec<LabelGroup>,
}

/// Default policy file, relative to the workspace root.
pub const DEFAULT_POLICY_FILE: &str = "config/map_update_policy.toml";

impl MapUpdatePolicy {
    /// Parses a policy from TOML text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &Path) -> Result<Self, ClassifyError> {
        Ok(mapdelta_config::parse(text, origin, Ok)?)
    }

    /// Reads a policy file.
    pub fn from_toml_file(path: &Path) -> Result<Self, ClassifyError> {
        Ok(mapdelta_config::load(path, Ok)?)
    }

    /// The workspace's default policy file (as seen from this crate's sources).
    pub fn workspace_default_path() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join("..")
            .join(DEFAULT_POLICY_FILE)
    }

    /// Validates the policy for a model with `num_classes` outputs and builds the class -> group
    /// table. Errors name the field (`group[i].ranges`, ...) and, for a class in two groups, both.
    pub fn compile(
        &self,
        num_classes: usize,
        origin: &Path,
    ) -> Result<CompiledPolicy, ClassifyError> {
        let bad = |field: String, message: String| ClassifyError::ConfigInvalid {
            path: origin.to_path_buf(),
            field,
            message,
        };
        for (field, v) in [
            ("min_region_extent_px", self.min_region_extent_px),
            (
                "unknown_min_region_extent_px",
                self.unknown_min_region_extent_px,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(field.into(), format!("{v} must be finite and >= 0")));
            }
        }
        let mut group_of: Vec<Option<usize>> = vec![None; num_classes];
        for (g, group) in self.groups.iter().enumerate() {
            if group.name.trim().is_empty() {
                return Err(bad(format!("group[{g}].name"), "must not be empty".into()));
            }
            if let Some(other) = self.groups[..g].iter().position(|o| o.name == group.name) {
                return Err(bad(
                    format!("group[{g}].name"),
                    format!("{:?} already names group[{other}]", group.name),
                ));
            }
            if !(0.0..=1.0).contains(&group.min_probability) {
                return Err(bad(
                    format!("group[{g}].min_probability"),
                    format!("{} is outside 0..=1", group.min_probability),
                ));
            }
            let mut members = Vec::new();
            for (r, [first, last]) in group.ranges.iter().enumerate() {
                if first > last || *last >= num_classes {
                    return Err(bad(
                        format!("group[{g}].ranges[{r}]"),
                        format!("[{first}, {last}] is not a range inside 0..{num_classes}"),
                    ));
                }
                members.extend(*first..=*last);
            }
            for (i, c) in group.indices.iter().enumerate() {
                if *c >= num_classes {
                    return Err(bad(
                        format!("group[{g}].indices[{i}]"),
                        format!("{c} is outside 0..{num_classes}"),
                    ));
                }
                members.push(*c);
            }
            for c in members {
                if let Some(slot) = group_of.get_mut(c) {
                    match slot {
                        Some(other) if *other != g => {
                            return Err(bad(
                                format!("group[{g}]"),
                                format!(
                                    "class {c} is already in group {:?}",
                                    self.groups[*other].name
                                ),
                            ));
                        }
                        _ => *slot = Some(g),
                    }
                }
            }
        }
        Ok(CompiledPolicy {
            policy: self.clone(),
            group_of,
        })
    }
}

/// A validated policy bound to a model's class count.
#[derive(Debug, Clone)]
pub struct CompiledPolicy {
    policy: MapUpdatePolicy,
    group_of: Vec<Option<usize>>,
}

/// What the evidence on one change is (possibly accumulated over frames, see [`ChangeTrack`]).
#[derive(Debug, Clone, Copy)]
pub struct ChangeEvidence<'a> {
    /// Per-class probabilities (one frame's softmax, or the mean over frames).
    pub probabilities: &'a [f32],
    /// Unmatched features in the change region (largest over frames).
    pub feature_count: usize,
    /// `sqrt(width * height)` of the region in pixels (largest over frames).
    pub region_extent_px: f64,
    /// Frames the change was observed in.
    pub frames_observed: u32,
}

/// The outcome.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MapUpdateAction {
    /// Update the map.
    Update,
    /// Do not update the map for this change.
    NoUpdate,
    /// An update candidate not yet seen in enough frames.
    Pending,
}

/// Why.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum DecisionReason {
    /// Fewer unmatched features than the policy's minimum.
    TooFewFeatures {
        /// Observed.
        feature_count: usize,
        /// Required.
        min_feature_count: usize,
    },
    /// Region smaller than the policy's minimum.
    RegionTooSmall {
        /// Observed.
        region_extent_px: f64,
        /// Required.
        min_region_extent_px: f64,
    },
    /// The most probable group is transient.
    TransientObject {
        /// Group name.
        group: String,
        /// Its summed probability.
        group_probability: f32,
    },
    /// The most probable group is static and confident.
    StaticObject {
        /// Group name.
        group: String,
        /// Its summed probability.
        group_probability: f32,
    },
    /// No group is confident, and the region is large: something unknown changed.
    UnknownLarge {
        /// Observed extent.
        region_extent_px: f64,
        /// Threshold.
        unknown_min_region_extent_px: f64,
    },
    /// No group is confident, and the region is too small to update on an unknown object.
    UnknownSmall {
        /// Observed extent.
        region_extent_px: f64,
        /// Threshold.
        unknown_min_region_extent_px: f64,
    },
}

/// A typed decision with its reason.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MapUpdateDecision {
    /// Update, no update, or pending (candidate awaiting persistence).
    pub action: MapUpdateAction,
    /// The rule that decided.
    pub reason: DecisionReason,
    /// Frames observed so far.
    pub frames_observed: u32,
    /// Frames required for an update.
    pub min_frames_observed: u32,
}

impl CompiledPolicy {
    /// The policy's values.
    pub fn policy(&self) -> &MapUpdatePolicy {
        &self.policy
    }

    /// Name of the group of class `class_index`, if any.
    pub fn group_of(&self, class_index: usize) -> Option<&str> {
        self.group_of
            .get(class_index)
            .copied()
            .flatten()
            .and_then(|g| self.policy.groups.get(g))
            .map(|g| g.name.as_str())
    }

    /// Summed probability per group, in the policy's group order.
    pub fn group_probabilities(&self, probabilities: &[f32]) -> Vec<f32> {
        let mut sums = vec![0f64; self.policy.groups.len()];
        for (p, g) in probabilities.iter().zip(&self.group_of) {
            if let Some(g) = g {
                if let Some(s) = sums.get_mut(*g) {
                    *s += f64::from(*p);
                }
            }
        }
        sums.into_iter().map(|s| s as f32).collect()
    }

    /// Applies the rules (see the module docs) to one change.
    pub fn decide(&self, evidence: &ChangeEvidence<'_>) -> MapUpdateDecision {
        let p = &self.policy;
        let decision = |action, reason| MapUpdateDecision {
            action,
            reason,
            frames_observed: evidence.frames_observed,
            min_frames_observed: p.min_frames_observed,
        };
        if evidence.feature_count < p.min_feature_count {
            return decision(
                MapUpdateAction::NoUpdate,
                DecisionReason::TooFewFeatures {
                    feature_count: evidence.feature_count,
                    min_feature_count: p.min_feature_count,
                },
            );
        }
        // A NaN extent counts as too small, never as an update.
        if evidence.region_extent_px.is_nan() || evidence.region_extent_px < p.min_region_extent_px
        {
            return decision(
                MapUpdateAction::NoUpdate,
                DecisionReason::RegionTooSmall {
                    region_extent_px: evidence.region_extent_px,
                    min_region_extent_px: p.min_region_extent_px,
                },
            );
        }
        let sums = self.group_probabilities(evidence.probabilities);
        let best = sums
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .and_then(|(g, s)| p.groups.get(g).map(|group| (group, *s)))
            .filter(|(group, s)| *s >= group.min_probability);
        let candidate = match best {
            Some((group, s)) if group.action == GroupAction::Transient => {
                return decision(
                    MapUpdateAction::NoUpdate,
                    DecisionReason::TransientObject {
                        group: group.name.clone(),
                        group_probability: s,
                    },
                );
            }
            Some((group, s)) => DecisionReason::StaticObject {
                group: group.name.clone(),
                group_probability: s,
            },
            None if evidence.region_extent_px >= p.unknown_min_region_extent_px => {
                DecisionReason::UnknownLarge {
                    region_extent_px: evidence.region_extent_px,
                    unknown_min_region_extent_px: p.unknown_min_region_extent_px,
                }
            }
            None => {
                return decision(
                    MapUpdateAction::NoUpdate,
                    DecisionReason::UnknownSmall {
                        region_extent_px: evidence.region_extent_px,
                        unknown_min_region_extent_px: p.unknown_min_region_extent_px,
                    },
                );
            }
        };
        if evidence.frames_observed >= p.min_frames_observed {
            decision(MapUpdateAction::Update, candidate)
        } else {
            decision(MapUpdateAction::Pending, candidate)
        }
    }
}

/// Accumulates one change's classifications over the frames it is seen in (persistence):
/// mean probabilities, largest feature count and region extent, number of frames.
#[derive(Debug, Clone, PartialEq)]
pub struct ChangeTrack {
    sum_probabilities: Vec<f64>,
    mean_probabilities: Vec<f32>,
    frames_observed: u32,
    max_feature_count: usize,
    max_region_extent_px: f64,
}

impl ChangeTrack {
    /// An empty track for a model with `num_classes` outputs.
    pub fn new(num_classes: usize) -> Self {
        ChangeTrack {
            sum_probabilities: vec![0.0; num_classes],
            mean_probabilities: vec![0.0; num_classes],
            frames_observed: 0,
            max_feature_count: 0,
            max_region_extent_px: 0.0,
        }
    }

    /// Adds one frame's observation. Probabilities beyond the track's class count are ignored.
    pub fn observe(
        &mut self,
        classification: &Classification,
        feature_count: usize,
        region_extent_px: f64,
    ) {
        for (s, p) in self
            .sum_probabilities
            .iter_mut()
            .zip(&classification.probabilities)
        {
            *s += f64::from(*p);
        }
        self.frames_observed = self.frames_observed.saturating_add(1);
        let n = f64::from(self.frames_observed);
        for (m, s) in self
            .mean_probabilities
            .iter_mut()
            .zip(&self.sum_probabilities)
        {
            *m = (s / n) as f32;
        }
        self.max_feature_count = self.max_feature_count.max(feature_count);
        if region_extent_px.is_finite() {
            self.max_region_extent_px = self.max_region_extent_px.max(region_extent_px);
        }
    }

    /// Frames observed.
    pub fn frames_observed(&self) -> u32 {
        self.frames_observed
    }

    /// Mean per-class probability over the observed frames.
    pub fn mean_probabilities(&self) -> &[f32] {
        &self.mean_probabilities
    }

    /// The accumulated evidence for [`CompiledPolicy::decide`].
    pub fn evidence(&self) -> ChangeEvidence<'_> {
        ChangeEvidence {
            probabilities: &self.mean_probabilities,
            feature_count: self.max_feature_count,
            region_extent_px: self.max_region_extent_px,
            frames_observed: self.frames_observed,
        }
    }
}
