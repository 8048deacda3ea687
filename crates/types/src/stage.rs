//! [`Stage`] and [`StageTimes`]: per-frame stage durations.

use std::collections::BTreeMap;

use serde::Serialize;

/// The pipeline stages whose time is measured per frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Waiting for telemetry past the exposure, then pairing.
    Pair,
    /// Waiting in the mailbox for a compute worker.
    Queue,
    /// Image decode (and grey conversion).
    Decode,
    /// SIFT.
    Extract,
    /// Map projection (first pass).
    Project,
    /// Directed matching (first pass).
    Match,
    /// Pose refinement.
    Refine,
    /// Second projection + matching from the refined pose.
    SecondPass,
    /// Clustering and region scoring.
    Regions,
    /// Multi-view test against the neighbouring frames (triangulation, objects).
    Parallax,
    /// Classification of the regions' crops and the map-update decision.
    Classify,
    /// Annotated PNG.
    Annotate,
    /// Whole compute job.
    Compute,
}

impl Stage {
    /// Every stage, in pipeline order.
    pub const ALL: [Stage; 13] = [
        Stage::Pair,
        Stage::Queue,
        Stage::Decode,
        Stage::Extract,
        Stage::Project,
        Stage::Match,
        Stage::Refine,
        Stage::SecondPass,
        Stage::Regions,
        Stage::Parallax,
        Stage::Classify,
        Stage::Annotate,
        Stage::Compute,
    ];

    /// Stable snake_case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Stage::Pair => "pair",
            Stage::Queue => "queue",
            Stage::Decode => "decode",
            Stage::Extract => "extract",
            Stage::Project => "project",
            Stage::Match => "match",
            Stage::Refine => "refine",
            Stage::SecondPass => "second_pass",
            Stage::Regions => "regions",
            Stage::Parallax => "parallax",
            Stage::Classify => "classify",
            Stage::Annotate => "annotate",
            Stage::Compute => "compute",
        }
    }
}

/// Per-frame stage durations, microseconds (absent = stage not run).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StageTimes(pub BTreeMap<Stage, u64>);

impl StageTimes {
    /// Adds `us` to a stage.
    pub fn add(&mut self, stage: Stage, us: u64) {
        *self.0.entry(stage).or_insert(0) += us;
    }
    /// Runs `f`, adding its duration to `stage`.
    pub fn time<R>(&mut self, stage: Stage, f: impl FnOnce() -> R) -> R {
        let start = std::time::Instant::now();
        let r = f();
        self.add(stage, micros(start.elapsed()));
        r
    }
    /// Adds every stage time of `other`.
    pub fn add_all(&mut self, other: &StageTimes) {
        for (&stage, &us) in &other.0 {
            self.add(stage, us);
        }
    }
    /// Duration of a stage, if it ran.
    pub fn get(&self, stage: Stage) -> Option<u64> {
        self.0.get(&stage).copied()
    }
}

/// Duration in whole microseconds (saturating).
pub fn micros(d: std::time::Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX)
}
