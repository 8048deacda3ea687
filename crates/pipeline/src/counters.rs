//! Counters: every frame that enters the pipeline is either processed or dropped with a typed
//! reason, and the counters add up (`frames_in = processed + dropped + in flight`).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use mapdelta_mav::PoseReject;
use serde::Serialize;

/// Why a frame was dropped (one counter each).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DropReason {
    /// The pose buffer has no attitude or position samples.
    NoPose,
    /// The bracketing telemetry samples are too far apart.
    Gap,
    /// The frame lies too far before the first / after the last telemetry sample.
    TooFarExtrapolation,
    /// No GNSS fix report near the exposure.
    NoFixInfo,
    /// The GNSS fix is worse than required.
    FixTooPoor,
    /// Boot-time stamp and no vehicle clock offset yet.
    NoClock,
    /// No CAMERA_TRIGGER / CAMERA_IMAGE_CAPTURED for the image's sequence number.
    TriggerNotSeen,
    /// A newer frame replaced it while it waited for the compute stage.
    Overload,
    /// The frame source could not be kept up with (its queue to pairing was full).
    SourceQueueFull,
    /// The image file could not be read.
    Read,
    /// The image could not be decoded.
    Decode,
    /// The image size differs from the rig camera's.
    ImageSize,
    /// Feature extraction failed.
    Features,
    /// Projection, matching or region detection failed.
    Detect,
    /// The pipeline shut down before the frame was processed.
    Shutdown,
}

impl DropReason {
    /// Every reason, in summary order.
    pub const ALL: [DropReason; 15] = [
        DropReason::NoPose,
        DropReason::Gap,
        DropReason::TooFarExtrapolation,
        DropReason::NoFixInfo,
        DropReason::FixTooPoor,
        DropReason::NoClock,
        DropReason::TriggerNotSeen,
        DropReason::Overload,
        DropReason::SourceQueueFull,
        DropReason::Read,
        DropReason::Decode,
        DropReason::ImageSize,
        DropReason::Features,
        DropReason::Detect,
        DropReason::Shutdown,
    ];

    /// Stable snake_case name (counters, logs, JSON).
    pub fn as_str(self) -> &'static str {
        match self {
            DropReason::NoPose => "no_pose",
            DropReason::Gap => "gap",
            DropReason::TooFarExtrapolation => "too_far_extrapolation",
            DropReason::NoFixInfo => "no_fix_info",
            DropReason::FixTooPoor => "fix_too_poor",
            DropReason::NoClock => "no_clock",
            DropReason::TriggerNotSeen => "trigger_not_seen",
            DropReason::Overload => "overload",
            DropReason::SourceQueueFull => "source_queue_full",
            DropReason::Read => "read",
            DropReason::Decode => "decode",
            DropReason::ImageSize => "image_size",
            DropReason::Features => "features",
            DropReason::Detect => "detect",
            DropReason::Shutdown => "shutdown",
        }
    }

    fn index(self) -> usize {
        // ALL lists every variant once, in declaration order.
        self as usize
    }
}

impl From<&PoseReject> for DropReason {
    fn from(r: &PoseReject) -> Self {
        match r {
            PoseReject::NoData { .. } => DropReason::NoPose,
            PoseReject::Gap { .. } => DropReason::Gap,
            PoseReject::TooFarExtrapolation { .. } => DropReason::TooFarExtrapolation,
            PoseReject::NoFixInfo { .. } => DropReason::NoFixInfo,
            PoseReject::FixTooPoor { .. } => DropReason::FixTooPoor,
            PoseReject::NoClock => DropReason::NoClock,
            PoseReject::TriggerNotSeen { .. } => DropReason::TriggerNotSeen,
        }
    }
}

/// Lock-free counters shared by all stages.
#[derive(Debug, Default)]
pub struct Counters {
    frames_in: AtomicU64,
    paired: AtomicU64,
    processed: AtomicU64,
    detections: AtomicU64,
    telemetry_messages: AtomicU64,
    dropped: [AtomicU64; DropReason::ALL.len()],
}

impl Counters {
    /// A frame entered the pipeline.
    pub fn frame_in(&self) {
        self.frames_in.fetch_add(1, Ordering::Relaxed);
    }
    /// A frame got a pose.
    pub fn paired(&self) {
        self.paired.fetch_add(1, Ordering::Relaxed);
    }
    /// A frame went through every stage; `detections` regions were reported.
    pub fn processed(&self, detections: usize) {
        self.processed.fetch_add(1, Ordering::Relaxed);
        self.detections
            .fetch_add(detections as u64, Ordering::Relaxed);
    }
    /// A telemetry message was ingested.
    pub fn telemetry_message(&self) {
        self.telemetry_messages.fetch_add(1, Ordering::Relaxed);
    }
    /// A frame was dropped.
    pub fn dropped(&self, reason: DropReason) {
        if let Some(c) = self.dropped.get(reason.index()) {
            c.fetch_add(1, Ordering::Relaxed);
        }
    }
    /// A consistent-enough copy (each counter read once).
    pub fn snapshot(&self) -> CounterSnapshot {
        let dropped = DropReason::ALL
            .iter()
            .zip(self.dropped.iter())
            .map(|(r, c)| (*r, c.load(Ordering::Relaxed)))
            .filter(|(_, n)| *n > 0)
            .collect();
        CounterSnapshot {
            frames_in: self.frames_in.load(Ordering::Relaxed),
            paired: self.paired.load(Ordering::Relaxed),
            processed: self.processed.load(Ordering::Relaxed),
            detections: self.detections.load(Ordering::Relaxed),
            telemetry_messages: self.telemetry_messages.load(Ordering::Relaxed),
            dropped,
        }
    }
}

/// A copy of the counters.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
pub struct CounterSnapshot {
    /// Frames that entered the pipeline.
    pub frames_in: u64,
    /// Frames paired with a pose.
    pub paired: u64,
    /// Frames that went through every stage.
    pub processed: u64,
    /// Change regions reported.
    pub detections: u64,
    /// Telemetry messages ingested.
    pub telemetry_messages: u64,
    /// Dropped frames by reason (reasons with zero omitted).
    pub dropped: BTreeMap<DropReason, u64>,
}

impl CounterSnapshot {
    /// All dropped frames.
    pub fn dropped_total(&self) -> u64 {
        self.dropped.values().sum()
    }
    /// Frames dropped for `reason`.
    pub fn dropped_for(&self, reason: DropReason) -> u64 {
        self.dropped.get(&reason).copied().unwrap_or(0)
    }
}

pub use mapdelta_types::{micros, Stage, StageTimes};

/// Collects stage times of many frames and gives medians.
#[derive(Debug, Default)]
pub struct StageStats {
    samples: Mutex<BTreeMap<Stage, Vec<u64>>>,
}

impl StageStats {
    /// Records one frame's times.
    pub fn record(&self, times: &StageTimes) {
        if let Ok(mut s) = self.samples.lock() {
            for (stage, us) in &times.0 {
                s.entry(*stage).or_default().push(*us);
            }
        }
    }
    /// Median (lower middle for even counts) and count per stage, microseconds.
    pub fn medians(&self) -> BTreeMap<Stage, (u64, usize)> {
        let Ok(s) = self.samples.lock() else {
            return BTreeMap::new();
        };
        s.iter()
            .filter_map(|(stage, v)| median(v).map(|m| (*stage, (m, v.len()))))
            .collect()
    }
}

/// Median of `v` (the lower of the two middle values for an even count); `None` when empty.
pub fn median(v: &[u64]) -> Option<u64> {
    let mut s = v.to_vec();
    s.sort_unstable();
    let n = s.len();
    if n == 0 {
        return None;
    }
    s.get((n - 1) / 2).copied()
}

#[cfg(test)]
mod tests {
    use super::*;
    use mapdelta_mav::buffer::Stream;

    #[test]
    fn reasons_are_indexed_in_declaration_order() {
        for (i, r) in DropReason::ALL.iter().enumerate() {
            assert_eq!(r.index(), i, "{r:?}");
        }
        let names: std::collections::BTreeSet<_> =
            DropReason::ALL.iter().map(|r| r.as_str()).collect();
        assert_eq!(names.len(), DropReason::ALL.len());
    }

    #[test]
    fn pose_rejects_map_to_their_reasons() {
        let gap = PoseReject::Gap {
            stream: Stream::Position,
            gap_us: 400_000,
            max_gap_us: 250_000,
        };
        assert_eq!(DropReason::from(&gap), DropReason::Gap);
        assert_eq!(gap.reason(), DropReason::Gap.as_str());
        let none = PoseReject::NoData {
            stream: Stream::Attitude,
        };
        assert_eq!(DropReason::from(&none), DropReason::NoPose);
        assert_eq!(
            DropReason::from(&PoseReject::TriggerNotSeen { seq: 3 }).as_str(),
            PoseReject::TriggerNotSeen { seq: 3 }.reason()
        );
    }

    #[test]
    fn counters_add_up() {
        let c = Counters::default();
        for _ in 0..5 {
            c.frame_in();
        }
        c.paired();
        c.paired();
        c.processed(3);
        c.dropped(DropReason::Overload);
        c.dropped(DropReason::Gap);
        c.dropped(DropReason::Gap);
        let s = c.snapshot();
        assert_eq!(
            (s.frames_in, s.paired, s.processed, s.detections),
            (5, 2, 1, 3)
        );
        assert_eq!(s.dropped_for(DropReason::Gap), 2);
        assert_eq!(s.dropped_for(DropReason::Decode), 0);
        assert_eq!(s.dropped_total(), 3);
        assert_eq!(s.frames_in, s.processed + s.dropped_total() + 1);
        let json = serde_json::to_string(&s).expect("json");
        assert!(json.contains("\"gap\":2"), "{json}");
    }

    #[test]
    fn medians() {
        assert_eq!(median(&[]), None);
        assert_eq!(median(&[7]), Some(7));
        assert_eq!(median(&[9, 1, 5]), Some(5));
        assert_eq!(median(&[4, 1, 3, 2]), Some(2));
        let st = StageStats::default();
        for us in [30, 10, 20] {
            let mut t = StageTimes::default();
            t.add(Stage::Extract, us);
            t.add(Stage::Extract, 1);
            st.record(&t);
        }
        assert_eq!(st.medians().get(&Stage::Extract), Some(&(21, 3)));
        assert_eq!(st.medians().get(&Stage::Decode), None);
    }
}
