//! Scores detections against a flight's `ground_truth.json`.
//!
//! Per frame, detections are matched one-to-one to the required (non-`ignore`) boxes,
//! greedily by decreasing IoU, pairs with IoU >= the threshold only. A matched detection is a
//! true positive; an unmatched required box a false negative; an unmatched detection a false
//! positive unless it overlaps an `ignore` box with IoU >= the threshold (neither required
//! nor penalised). A *change frame* has at least one required box; the others are
//! *change-free*, where each false positive is a false region. Precision and recall are over
//! change frames; false regions are reported per change-free frame.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mapdelta_types::PixelBox;
use serde::{Deserialize, Serialize};

use crate::sink::{ChangeRecord, DetectionRecord};

/// The fields of `ground_truth.json` the evaluation needs (others are ignored).
#[derive(Debug, Clone, Deserialize)]
pub struct GroundTruth {
    /// Flight name.
    #[serde(default)]
    pub flight: String,
    /// Frames.
    pub frames: Vec<GtFrame>,
    /// The flight's change objects with their 3D centres (absent in older files).
    #[serde(default)]
    pub objects: Vec<GtChange>,
}

/// One change object of the flight (`objects[]`).
#[derive(Debug, Clone, Deserialize)]
pub struct GtChange {
    /// Object id (the `id` of its per-frame boxes).
    pub id: u32,
    /// Name.
    #[serde(default)]
    pub name: String,
    /// Centre, ENU metres.
    pub center_enu: [f64; 3],
}

/// One ground-truth frame.
#[derive(Debug, Clone, Deserialize)]
pub struct GtFrame {
    /// Sequence number.
    pub seq: u32,
    /// Lighting differs from the map.
    #[serde(default)]
    pub lighting_changed: bool,
    /// Change objects in view.
    #[serde(default)]
    pub objects: Vec<GtObject>,
}

/// One change object in view.
#[derive(Debug, Clone, Deserialize)]
pub struct GtObject {
    /// Object id.
    pub id: u32,
    /// `[x_min, y_min, x_max, y_max]`, pixels, max exclusive.
    pub bbox: [f64; 4],
    /// Too little visible: neither required nor penalised.
    #[serde(default)]
    pub ignore: bool,
}

/// Why `ground_truth.json` could not be read.
#[derive(Debug, thiserror::Error)]
pub enum GroundTruthError {
    /// The file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The file is not ground truth (the cause names line and column).
    #[error("{}: {source}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: serde_json::Error,
    },
}

impl GroundTruth {
    /// Reads `ground_truth.json`.
    pub fn from_file(path: &Path) -> Result<Self, GroundTruthError> {
        let text = std::fs::read_to_string(path).map_err(|source| GroundTruthError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|source| GroundTruthError::Parse {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Intersection over union of two `[x_min, y_min, x_max, y_max]` boxes ([`PixelBox::iou`]; 0
/// when either is empty, not finite or inverted).
pub fn iou(a: [f64; 4], b: [f64; 4]) -> f64 {
    match (PixelBox::from_array(a), PixelBox::from_array(b)) {
        (Ok(a), Ok(b)) => a.iou(&b),
        _ => 0.0,
    }
}

/// Per-frame outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameScore {
    /// Sequence number.
    pub seq: u32,
    /// Has a required box.
    pub change_frame: bool,
    /// Lighting changed.
    pub lighting_changed: bool,
    /// True positives.
    pub tp: u32,
    /// False positives (false regions).
    pub fp: u32,
    /// Missed required boxes.
    pub fn_: u32,
    /// Detections on ignore boxes (not counted).
    pub ignored: u32,
    /// Best IoU of a detection with each required box.
    pub best_iou: Vec<f64>,
}

/// Totals over frames.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Score {
    /// Frames scored.
    pub frames: Vec<FrameScore>,
    /// Detections whose frame is not in the ground truth.
    pub unknown_frame_detections: u32,
}

impl Score {
    /// Adds another flight's frames.
    pub fn merge(&mut self, other: Score) {
        self.frames.extend(other.frames);
        self.unknown_frame_detections += other.unknown_frame_detections;
    }
    fn sum(&self, change: bool, f: impl Fn(&FrameScore) -> u32) -> u32 {
        self.frames
            .iter()
            .filter(|s| s.change_frame == change)
            .map(f)
            .sum()
    }
    /// True positives on change frames.
    pub fn tp(&self) -> u32 {
        self.sum(true, |s| s.tp)
    }
    /// False positives on change frames.
    pub fn fp_change(&self) -> u32 {
        self.sum(true, |s| s.fp)
    }
    /// Missed boxes.
    pub fn fn_(&self) -> u32 {
        self.sum(true, |s| s.fn_)
    }
    /// Precision on change frames (1 when nothing was detected there).
    pub fn precision(&self) -> f64 {
        let d = self.tp() + self.fp_change();
        if d == 0 {
            1.0
        } else {
            f64::from(self.tp()) / f64::from(d)
        }
    }
    /// Recall on change frames (1 when there is nothing to find).
    pub fn recall(&self) -> f64 {
        let d = self.tp() + self.fn_();
        if d == 0 {
            1.0
        } else {
            f64::from(self.tp()) / f64::from(d)
        }
    }
    /// Change-free frames.
    pub fn change_free_frames(&self) -> usize {
        self.frames.iter().filter(|s| !s.change_frame).count()
    }
    /// Change frames.
    pub fn change_frames(&self) -> usize {
        self.frames.iter().filter(|s| s.change_frame).count()
    }
    /// False regions on change-free frames.
    pub fn false_regions(&self) -> u32 {
        self.sum(false, |s| s.fp)
    }
    /// False regions per change-free frame (0 when there is none).
    pub fn false_regions_per_change_free_frame(&self) -> f64 {
        let n = self.change_free_frames();
        if n == 0 {
            0.0
        } else {
            f64::from(self.false_regions()) / n as f64
        }
    }
}

impl std::fmt::Display for Score {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "change frames {}: TP {} FP {} FN {} -> precision {:.3}, recall {:.3}; change-free frames {}: {} false regions ({:.3} per frame)",
            self.change_frames(),
            self.tp(),
            self.fp_change(),
            self.fn_(),
            self.precision(),
            self.recall(),
            self.change_free_frames(),
            self.false_regions(),
            self.false_regions_per_change_free_frame()
        )
    }
}

/// Scores `detections` against `gt` with the IoU threshold `min_iou` (0.5 for the goals).
/// Every ground-truth frame is scored; a frame without detections (dropped or empty) misses
/// its boxes.
pub fn score(gt: &GroundTruth, detections: &[DetectionRecord], min_iou: f64) -> Score {
    let mut by_frame: BTreeMap<u32, Vec<[f64; 4]>> = BTreeMap::new();
    for d in detections {
        by_frame.entry(d.frame).or_default().push([
            f64::from(d.bbox[0]),
            f64::from(d.bbox[1]),
            f64::from(d.bbox[2]),
            f64::from(d.bbox[3]),
        ]);
    }
    let mut out = Score::default();
    let known: std::collections::BTreeSet<u32> = gt.frames.iter().map(|f| f.seq).collect();
    out.unknown_frame_detections = by_frame
        .iter()
        .filter(|(k, _)| !known.contains(k))
        .map(|(_, v)| v.len() as u32)
        .sum();
    for frame in &gt.frames {
        let dets = by_frame.get(&frame.seq).map(Vec::as_slice).unwrap_or(&[]);
        let required: Vec<[f64; 4]> = frame
            .objects
            .iter()
            .filter(|o| !o.ignore)
            .map(|o| o.bbox)
            .collect();
        let ignore: Vec<[f64; 4]> = frame
            .objects
            .iter()
            .filter(|o| o.ignore)
            .map(|o| o.bbox)
            .collect();
        let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
        for (di, d) in dets.iter().enumerate() {
            for (gi, g) in required.iter().enumerate() {
                let v = iou(*d, *g);
                if v >= min_iou {
                    pairs.push((v, di, gi));
                }
            }
        }
        pairs.sort_by(|a, b| b.0.total_cmp(&a.0));
        let mut det_used = vec![false; dets.len()];
        let mut gt_used = vec![false; required.len()];
        let mut tp = 0;
        for (_, di, gi) in pairs {
            if !det_used[di] && !gt_used[gi] {
                det_used[di] = true;
                gt_used[gi] = true;
                tp += 1;
            }
        }
        let (mut fp, mut ignored) = (0, 0);
        for (di, d) in dets.iter().enumerate() {
            if det_used[di] {
                continue;
            }
            if ignore.iter().any(|g| iou(*d, *g) >= min_iou) {
                ignored += 1;
            } else {
                fp += 1;
            }
        }
        let best_iou = required
            .iter()
            .map(|g| dets.iter().map(|d| iou(*d, *g)).fold(0.0, f64::max))
            .collect();
        out.frames.push(FrameScore {
            seq: frame.seq,
            change_frame: !required.is_empty(),
            lighting_changed: frame.lighting_changed,
            tp,
            fp,
            fn_: gt_used.iter().filter(|u| !**u).count() as u32,
            ignored,
            best_iou,
        });
    }
    out
}

/// How one ground-truth change object was tracked.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ChangeScore {
    /// Object id.
    pub id: u32,
    /// Object name.
    pub name: String,
    /// Final tracks assigned to it (nearest object within the gate).
    pub tracks: u32,
    /// Distance from its centre to the nearest of those tracks' fused centres, metres.
    pub error_m: Option<f64>,
    /// That track's reported sigma, metres.
    pub sigma_m: Option<f64>,
}

/// Per-change scores of a flight's final change records.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ChangesScore {
    /// One per ground-truth object.
    pub objects: Vec<ChangeScore>,
    /// Final tracks further than the gate from every object.
    pub spurious_tracks: u32,
}

/// Scores the final change records (`final: true`) against the flight's objects: each track
/// goes to the nearest object centre within `gate_m` (else it is spurious); an object wants
/// exactly one track, whose centre error is reported.
pub fn score_changes(gt: &GroundTruth, changes: &[ChangeRecord], gate_m: f64) -> ChangesScore {
    let mut out = ChangesScore {
        objects: gt
            .objects
            .iter()
            .map(|o| ChangeScore {
                id: o.id,
                name: o.name.clone(),
                tracks: 0,
                error_m: None,
                sigma_m: None,
            })
            .collect(),
        spurious_tracks: 0,
    };
    for c in changes.iter().filter(|c| c.change.is_final) {
        let p = c.change.position_enu_m;
        let nearest = gt
            .objects
            .iter()
            .enumerate()
            .map(|(i, o)| {
                let d = (0..3)
                    .map(|k| (p[k] - o.center_enu[k]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                (i, d)
            })
            .filter(|(_, d)| d.is_finite() && *d <= gate_m)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match nearest.and_then(|(i, d)| out.objects.get_mut(i).map(|o| (o, d))) {
            Some((o, d)) => {
                o.tracks += 1;
                if o.error_m.is_none_or(|e| d < e) {
                    o.error_m = Some(d);
                    o.sigma_m = Some(c.change.sigma_m);
                }
            }
            None => out.spurious_tracks += 1,
        }
    }
    out
}

impl std::fmt::Display for ChangesScore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for o in &self.objects {
            match o.error_m {
                Some(e) => writeln!(
                    f,
                    "  object {} {}: {} track(s), centre error {:.3} m (sigma {:.3} m)",
                    o.id,
                    o.name,
                    o.tracks,
                    e,
                    o.sigma_m.unwrap_or(f64::NAN)
                )?,
                None => writeln!(f, "  object {} {}: not tracked", o.id, o.name)?,
            }
        }
        write!(f, "  spurious tracks: {}", self.spurious_tracks)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(frame: u32, bbox: [f32; 4]) -> DetectionRecord {
        DetectionRecord {
            kind: "detection".into(),
            frame,
            time_usec: 0,
            time_base: String::new(),
            bbox,
            features: 20,
            score: 1.0,
            label: None,
            label_confidence: None,
            density: 0.0,
            pose_source: String::new(),
            altitude_source: String::new(),
            frame_features: 0,
            matches: 0,
            stage_ms: BTreeMap::new(),
            position_enu_m: None,
            seeds: None,
            track_id: None,
            map_update: None,
        }
    }

    fn gt() -> GroundTruth {
        serde_json::from_str(
            r#"{"flight": "t", "frames": [
              {"seq": 0, "objects": [{"id": 1, "bbox": [0, 0, 100, 100], "ignore": false}]},
              {"seq": 1, "objects": [{"id": 1, "bbox": [0, 0, 100, 100], "ignore": false},
                                     {"id": 2, "bbox": [200, 200, 220, 220], "ignore": true}]},
              {"seq": 2, "objects": []},
              {"seq": 3, "lighting_changed": true, "objects": [{"id": 2, "bbox": [10, 10, 20, 20], "ignore": true}]}
            ]}"#,
        )
        .expect("json")
    }

    #[test]
    fn iou_by_hand() {
        assert_eq!(iou([0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0]), 1.0);
        // 5x10 overlap of two 10x10 boxes: 50 / 150.
        assert!((iou([0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 15.0, 10.0]) - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(iou([0.0, 0.0, 1.0, 1.0], [2.0, 2.0, 3.0, 3.0]), 0.0);
        assert_eq!(iou([0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]), 0.0);
        assert_eq!(iou([f64::NAN, 0.0, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0]), 0.0);
    }

    #[test]
    fn matching_precision_recall_and_false_regions() {
        let dets = vec![
            // frame 0: a hit (IoU 0.81) and a duplicate that cannot match twice (FP).
            det(0, [0.0, 0.0, 90.0, 90.0]),
            det(0, [10.0, 10.0, 100.0, 100.0]),
            // frame 1: a miss (IoU 0.25) -> FP + FN; a detection on the ignore box -> ignored.
            det(1, [0.0, 0.0, 50.0, 50.0]),
            det(1, [201.0, 201.0, 219.0, 221.0]),
            // frame 2: change-free, one false region.
            det(2, [300.0, 300.0, 340.0, 340.0]),
            // frame 3: change-free with only an ignore box: detection on it is fine.
            det(3, [10.0, 10.0, 20.0, 21.0]),
            // frame 9: not in the ground truth.
            det(9, [0.0, 0.0, 1.0, 1.0]),
        ];
        let s = score(&gt(), &dets, 0.5);
        assert_eq!(s.change_frames(), 2);
        assert_eq!(s.change_free_frames(), 2);
        assert_eq!((s.tp(), s.fp_change(), s.fn_()), (1, 2, 1));
        assert!((s.precision() - 1.0 / 3.0).abs() < 1e-12);
        assert!((s.recall() - 0.5).abs() < 1e-12);
        assert_eq!(s.false_regions(), 1);
        assert!((s.false_regions_per_change_free_frame() - 0.5).abs() < 1e-12);
        assert_eq!(s.frames[1].ignored, 1);
        assert_eq!(s.frames[3].ignored, 1);
        assert!((s.frames[0].best_iou[0] - 0.81).abs() < 1e-12);
        assert_eq!(s.unknown_frame_detections, 1);
        let text = s.to_string();
        assert!(text.contains("precision 0.333"), "{text}");
    }

    #[test]
    fn no_detections_means_full_misses_and_no_false_regions() {
        let s = score(&gt(), &[], 0.5);
        assert_eq!((s.tp(), s.fn_()), (0, 2));
        assert_eq!(s.recall(), 0.0);
        assert_eq!(s.precision(), 1.0);
        assert_eq!(s.false_regions_per_change_free_frame(), 0.0);
    }

    #[test]
    fn reads_the_fixture_ground_truth() {
        let p =
            mapdelta_testdata::require_shared!("fixtures/chimney/flights/change/ground_truth.json");
        let g = GroundTruth::from_file(&p).expect("ground truth");
        assert_eq!(g.frames.len(), 12);
        let s = score(&g, &[], 0.5);
        assert_eq!(s.change_frames(), 11);
        assert_eq!(s.change_free_frames(), 1);
    }

    fn change(track_id: u32, p: [f64; 3], is_final: bool) -> ChangeRecord {
        ChangeRecord {
            kind: "change".into(),
            frame: 9,
            change: crate::sink::ChangeOut {
                track_id,
                position_enu_m: p,
                lat_deg: 0.0,
                lon_deg: 0.0,
                h_ellipsoid_m: 0.0,
                sigma_m: 0.03,
                extent_m: [0.2; 3],
                frames_observed: 3,
                first_frame: 1,
                last_frame: 9,
                label: None,
                label_confidence: None,
                map_update: None,
                is_final,
            },
        }
    }

    #[test]
    fn changes_score_counts_tracks_per_object_and_spurious_ones() {
        let gt: GroundTruth = serde_json::from_str(
            r#"{"frames": [], "objects": [
                {"id": 1, "name": "box", "center_enu": [1.0, 0.0, 0.1]},
                {"id": 2, "name": "ball", "center_enu": [-2.0, 0.0, 0.1]}]}"#,
        )
        .expect("gt");
        let changes = [
            change(0, [1.03, 0.04, 0.1], true),
            change(1, [1.2, 0.0, 0.1], true),
            change(2, [5.0, 5.0, 0.0], true),
            change(3, [-2.0, 0.0, 0.1], false),
        ];
        let s = score_changes(&gt, &changes, 0.5);
        assert_eq!(s.objects[0].tracks, 2);
        assert!((s.objects[0].error_m.expect("tracked") - 0.05).abs() < 1e-9);
        assert_eq!(s.objects[1].tracks, 0, "only final records count");
        assert_eq!(s.objects[1].error_m, None);
        assert_eq!(s.spurious_tracks, 1);
        assert!(s.to_string().contains("not tracked"), "{s}");
    }
}
