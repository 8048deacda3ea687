//! Change regions: DBSCAN clusters of unmatched features, their boxes, and a change score that
//! tells a genuinely new object from a region where matching merely failed
//! (`docs/change-score.md` explains the score).
//!
//! Per cluster:
//! - `bbox_px`: the tight box around the cluster's core keypoints (or all members, see
//!   [`RegionConfig::bbox_from_core_points`]), padded by [`RegionConfig::bbox_padding_px`] and
//!   clipped to the image;
//! - `feature_count`, `density` (features per pixel² of the unpadded box);
//! - the score: the posterior probability (equal priors) that the cluster is a new object
//!   rather than a matching failure or chance clutter, from two likelihood ratios computed over
//!   the central part of the box (which a compact object covers):
//!   1. *occlusion*: of the map points the frame expects there (minus those in front of what is
//!      hidden there: depth), how many were matched? An object hides the map behind it, so they
//!      are seen at a small leakage rate `occluder_seen_rate`; under "no change" they are seen
//!      at the frame's rate.
//!   2. *local match rate*: of the frame features there, how many matched? A new object's
//!      features match at `new_object_match_rate` at most; under "no change" at the frame's
//!      rate.
//!
//!   `score = 1 / (1 + exp(-(llr_occlusion + llr_match)))`. A region is reported when it has at
//!   least [`RegionConfig::min_features`] features and `score >= min_score`.
//! - [`change_regions`] keeps the accepted regions and merges those whose boxes come within
//!   [`RegionConfig::merge_gap_px`] of each other ([`merge_regions`]): DBSCAN splits a large,
//!   near object whose feature density dips below the core threshold.

use mapdelta_dbscan::{Clustering, Dbscan, DbscanParams};

use crate::check;
use crate::error::ChangeError;
use mapdelta_detect::bucket::bucket_sort_into;
use mapdelta_detect::features::FrameFeatures;
use mapdelta_detect::matching::{MatchResult, UnmatchedReason};
use mapdelta_detect::projection::ProjectedPoint;

/// Default DBSCAN radius, pixels.
pub const DEFAULT_EPS_PX: f64 = 18.0;
/// Default DBSCAN minimum neighbourhood (the point included).
pub const DEFAULT_MIN_POINTS: usize = 10;
/// Default minimum number of features of a reported region.
pub const DEFAULT_MIN_FEATURES: usize = 15;
/// Default minimum score of a reported region.
pub const DEFAULT_MIN_SCORE: f32 = 0.99;
/// Default share of hidden map points still matched inside a new object's box (leakage through
/// gaps, box corners outside a round silhouette).
pub const DEFAULT_OCCLUDER_SEEN_RATE: f32 = 0.1;
/// Default highest match rate of the features on a new object (chance matches).
pub const DEFAULT_NEW_OBJECT_MATCH_RATE: f32 = 0.1;
/// Default share of the box width/height cut from each side to get the central part used by
/// the occlusion test (0.2 keeps the central 60 %, inside the silhouette of a round object).
pub const DEFAULT_INNER_INSET: f32 = 0.2;
/// Default depth tolerance: a matched map point counts as "seen behind the object" when its
/// depth is at least `(1 - tol)` times the median depth of the unseen points it sits among.
pub const DEFAULT_DEPTH_TOLERANCE: f32 = 0.1;

/// Parameters of [`change_regions`].
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields, default))]
pub struct RegionConfig {
    /// DBSCAN radius over unmatched keypoints, pixels.
    pub eps_px: f64,
    /// DBSCAN minimum neighbourhood size (scikit-learn's `min_samples`).
    pub min_points: usize,
    /// Clusters with fewer features are not reported.
    pub min_features: usize,
    /// Clusters scoring lower are not reported. In [0, 1].
    pub min_score: f32,
    /// Padding added on each side of the reported box, pixels (>= 0).
    pub bbox_padding_px: f32,
    /// Box around the cluster's core points only (border points, which DBSCAN attaches from up
    /// to `eps_px` away, often are clutter next to the object); false: around all members.
    pub bbox_from_core_points: bool,
    /// Accepted regions whose boxes come closer than this are merged into one (DBSCAN splits a
    /// large object whose feature density dips below the core threshold), pixels; negative
    /// disables merging.
    pub merge_gap_px: f32,
    /// Share of the box cut from each side for the occlusion test, in [0, 0.5).
    pub inner_inset: f32,
    /// Relative depth tolerance of the occlusion test, in [0, 1).
    pub depth_tolerance: f32,
    /// Share of the map points behind a new object that are still matched, in (0, 1).
    pub occluder_seen_rate: f32,
    /// Match rate of the features on a new object, in (0, 1).
    pub new_object_match_rate: f32,
}

impl Default for RegionConfig {
    fn default() -> Self {
        RegionConfig {
            eps_px: DEFAULT_EPS_PX,
            min_points: DEFAULT_MIN_POINTS,
            min_features: DEFAULT_MIN_FEATURES,
            min_score: DEFAULT_MIN_SCORE,
            bbox_padding_px: 0.0,
            bbox_from_core_points: true,
            merge_gap_px: DEFAULT_EPS_PX as f32,
            inner_inset: DEFAULT_INNER_INSET,
            depth_tolerance: DEFAULT_DEPTH_TOLERANCE,
            occluder_seen_rate: DEFAULT_OCCLUDER_SEEN_RATE,
            new_object_match_rate: DEFAULT_NEW_OBJECT_MATCH_RATE,
        }
    }
}

impl RegionConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), ChangeError> {
        let bad = |field: &'static str, value: String, reason: &'static str| {
            Err(ChangeError::InvalidConfig {
                field,
                value,
                reason,
            })
        };
        if !(self.eps_px.is_finite() && self.eps_px > 0.0) {
            return bad(
                "RegionConfig::eps_px",
                self.eps_px.to_string(),
                "must be finite and > 0",
            );
        }
        if self.min_points == 0 {
            return bad("RegionConfig::min_points", "0".into(), "must be >= 1");
        }
        if !(0.0..=1.0).contains(&self.min_score) {
            return bad(
                "RegionConfig::min_score",
                self.min_score.to_string(),
                "must be in [0, 1]",
            );
        }
        check::non_negative(
            "RegionConfig::bbox_padding_px",
            f64::from(self.bbox_padding_px),
        )?;
        if !(0.0..0.5).contains(&self.inner_inset) {
            return bad(
                "RegionConfig::inner_inset",
                self.inner_inset.to_string(),
                "must be in [0, 0.5)",
            );
        }
        if !(0.0..1.0).contains(&self.depth_tolerance) {
            return bad(
                "RegionConfig::depth_tolerance",
                self.depth_tolerance.to_string(),
                "must be in [0, 1)",
            );
        }
        for (field, v) in [
            ("RegionConfig::occluder_seen_rate", self.occluder_seen_rate),
            (
                "RegionConfig::new_object_match_rate",
                self.new_object_match_rate,
            ),
        ] {
            if !(v > 0.0 && v < 1.0) {
                return bad(field, v.to_string(), "must be in (0, 1)");
            }
        }
        Ok(())
    }
}

/// The numbers behind a region's score (for logs, annotation and `docs/change-score.md`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ScoreComponents {
    /// Projected map points in the central part of the box, not in front of the hidden ones.
    pub expected_inner: u32,
    /// How many of those were matched (seen).
    pub seen_inner: u32,
    /// Projected points in the central part that lie in front of the hidden ones (excluded).
    pub in_front_inner: u32,
    /// Share of all projected points of the frame that were matched.
    pub frame_seen_rate: f32,
    /// Log-likelihood ratio (natural log) new object vs no change from the expected points.
    pub llr_occlusion: f64,
    /// Frame features in the central part of the box.
    pub features_inner: u32,
    /// How many of those were matched.
    pub matched_inner: u32,
    /// Share of all frame features that were matched.
    pub frame_match_rate: f32,
    /// Log-likelihood ratio new object vs no change from the local match rate.
    pub llr_match: f64,
    /// Share of the cluster's features that had a close but ambiguous or conflicting candidate
    /// (the map explains them: a sign of a matching failure; informational, not in the score).
    pub explained_share: f32,
}

/// A region of the frame that looks new.
#[derive(Debug, Clone, PartialEq)]
pub struct ChangeRegion {
    /// Bounding box `[x_min, y_min, x_max, y_max]`, pixels (padded, clipped to the image).
    pub bbox_px: [f32; 4],
    /// Number of features in the cluster.
    pub feature_count: usize,
    /// Features per pixel² of the unpadded box.
    pub density: f32,
    /// Change score in [0, 1] (higher = more likely a genuinely new object).
    pub score: f32,
    /// Indices of the frame features in the cluster, ascending.
    pub feature_indices: Vec<u32>,
    /// DBSCAN label of the cluster (0-based, scikit-learn's numbering).
    pub cluster_label: u32,
    /// Whether the region passes `min_features` and `min_score`.
    pub accepted: bool,
    /// The numbers the score is made of.
    pub components: ScoreComponents,
}

/// Every DBSCAN cluster of the unmatched features with its box and score, accepted or not, in
/// cluster-label order. Clusters with fewer than `min_features` features cannot be reported and
/// are not scored (score 0, default components). `camera_size_px` is (width, height) for clipping the boxes.
///
/// Errors: an invalid config, or features not index-aligned. Unmatched features with
/// non-finite positions or out-of-range indices are skipped.
pub fn candidate_regions(
    features: &FrameFeatures,
    projected: &[ProjectedPoint],
    result: &MatchResult,
    camera_size_px: (u32, u32),
    cfg: &RegionConfig,
) -> Result<Vec<ChangeRegion>, ChangeError> {
    candidate_regions_in_bands(features, projected, result, camera_size_px, cfg, None)
}

/// [`candidate_regions`] with the number of row bands of the box scans chosen (`Some(0)`: no
/// bands, every item scanned per box; `None`: by the number of clusters to score). The result
/// does not depend on it.
fn candidate_regions_in_bands(
    features: &FrameFeatures,
    projected: &[ProjectedPoint],
    result: &MatchResult,
    camera_size_px: (u32, u32),
    cfg: &RegionConfig,
    bands: Option<usize>,
) -> Result<Vec<ChangeRegion>, ChangeError> {
    cfg.validate()?;
    features.validate()?;
    let kps = &features.keypoints;
    let mut feature_ids = Vec::with_capacity(result.unmatched_features.len());
    let mut points = Vec::with_capacity(result.unmatched_features.len());
    for &f in &result.unmatched_features {
        if let Some(kp) = kps.get(f as usize) {
            if kp.x_px.is_finite() && kp.y_px.is_finite() {
                feature_ids.push(f);
                points.push([kp.x_px, kp.y_px]);
            }
        }
    }
    let mut clustering = Clustering::default();
    Dbscan::new()
        .run(
            &points,
            &DbscanParams {
                eps: cfg.eps_px,
                min_points: cfg.min_points,
            },
            &mut clustering,
        )
        .map_err(|e| ChangeError::InvalidConfig {
            field: "RegionConfig (DBSCAN)",
            value: e.to_string(),
            reason: "rejected by DBSCAN",
        })?;

    // Frame-wide rates.
    let mut matched_feature = vec![false; kps.len()];
    for m in &result.matches {
        if let Some(flag) = matched_feature.get_mut(m.feature_index as usize) {
            *flag = true;
        }
    }
    let mut seen_point = vec![true; projected.len()];
    for &u in &result.unseen_points {
        if let Some(flag) = seen_point.get_mut(u as usize) {
            *flag = false;
        }
    }
    // Why each unmatched feature is unmatched, by feature index.
    let mut reason_of: Vec<Option<UnmatchedReason>> = vec![None; kps.len()];
    for (&f, &r) in result
        .unmatched_features
        .iter()
        .zip(&result.unmatched_reasons)
    {
        if let Some(slot) = reason_of.get_mut(f as usize) {
            *slot = Some(r);
        }
    }
    let frame_match_rate = rate(matched_feature.iter().filter(|&&m| m).count(), kps.len());
    let frame_seen_rate = rate(seen_point.iter().filter(|&&s| s).count(), projected.len());

    // With enough boxes to score, their scans visit only the row bands a box overlaps; with
    // few, every item once per box (the same items pass the same exact box test either way).
    let all_members = clustering.members();
    let scored = all_members
        .iter()
        .filter(|m| m.len() >= cfg.min_features)
        .count();
    let bands = bands.unwrap_or(if scored >= BANDED_SCAN_MIN_CLUSTERS {
        (camera_size_px.1 as f32 / SCAN_BAND_PX).ceil().max(1.0) as usize
    } else {
        0
    });
    let feature_bands = (bands > 0).then(|| {
        RowBands::build(
            bands,
            SCAN_BAND_PX,
            kps.iter().zip(&matched_feature).map(|(kp, &m)| BandItem {
                x_px: kp.x_px,
                y_px: kp.y_px,
                depth_m: 0.0,
                flag: m,
            }),
        )
    });
    let point_bands = (bands > 0).then(|| {
        RowBands::build(
            bands,
            SCAN_BAND_PX,
            projected
                .iter()
                .zip(&seen_point)
                .map(|(p, &seen)| BandItem {
                    x_px: p.pixel_px[0],
                    y_px: p.pixel_px[1],
                    depth_m: p.depth_m,
                    flag: seen,
                }),
        )
    });

    // The score of a cluster box (only clusters that can be reported are scored).
    let score_region = |tight: &[f32; 4], indices: &[u32]| -> (f32, ScoreComponents) {
        let inner = inset(tight, cfg.inner_inset);

        // Local match rate over the frame features in the central part.
        let (mut features_inner, mut matched_inner) = (0u32, 0u32);
        let mut count = |x: f32, y: f32, matched: bool| {
            if contains(&inner, x, y) {
                features_inner += 1;
                matched_inner += u32::from(matched);
            }
        };
        match &feature_bands {
            Some(b) => b
                .rows(inner[1], inner[3])
                .iter()
                .for_each(|f| count(f.x_px, f.y_px, f.flag)),
            None => kps
                .iter()
                .zip(&matched_feature)
                .for_each(|(kp, &m)| count(kp.x_px, kp.y_px, m)),
        }
        let llr_match = binomial_llr(
            matched_inner,
            features_inner,
            f64::from(cfg.new_object_match_rate),
            f64::from(frame_match_rate),
        );

        // Occlusion test over the central part, with depth.
        let mut unseen_depths = Vec::new();
        let mut seen_depths = Vec::new();
        let mut collect = |x: f32, y: f32, depth_m: f32, seen: bool| {
            if contains(&inner, x, y) && depth_m.is_finite() {
                if seen {
                    seen_depths.push(depth_m);
                } else {
                    unseen_depths.push(depth_m);
                }
            }
        };
        match &point_bands {
            Some(b) => b
                .rows(inner[1], inner[3])
                .iter()
                .for_each(|p| collect(p.x_px, p.y_px, p.depth_m, p.flag)),
            None => projected
                .iter()
                .zip(&seen_point)
                .for_each(|(p, &seen)| collect(p.pixel_px[0], p.pixel_px[1], p.depth_m, seen)),
        }
        let mut expected_inner = unseen_depths.len() as u32;
        let (mut seen_inner, mut in_front_inner) = (0u32, 0u32);
        match median(&mut unseen_depths) {
            Some(hidden_depth_m) => {
                let behind_limit = hidden_depth_m * (1.0 - cfg.depth_tolerance);
                for &d in &seen_depths {
                    if d >= behind_limit {
                        expected_inner += 1;
                        seen_inner += 1;
                    } else {
                        in_front_inner += 1;
                    }
                }
            }
            None => {
                expected_inner += seen_depths.len() as u32;
                seen_inner += seen_depths.len() as u32;
            }
        }
        let llr_occlusion = binomial_llr(
            seen_inner,
            expected_inner,
            f64::from(cfg.occluder_seen_rate),
            f64::from(frame_seen_rate),
        );
        let llr = llr_occlusion + llr_match;
        let score = (1.0 / (1.0 + (-llr).exp())) as f32;

        let explained = indices
            .iter()
            .filter(|f| {
                matches!(
                    reason_of.get(**f as usize),
                    Some(Some(
                        UnmatchedReason::Ambiguous | UnmatchedReason::LostConflict
                    ))
                )
            })
            .count();
        let explained_share = rate(explained, indices.len());
        (
            score,
            ScoreComponents {
                expected_inner,
                seen_inner,
                in_front_inner,
                frame_seen_rate,
                llr_occlusion,
                features_inner,
                matched_inner,
                frame_match_rate,
                llr_match,
                explained_share,
            },
        )
    };

    let (width, height) = (camera_size_px.0 as f32, camera_size_px.1 as f32);
    let mut regions = Vec::with_capacity(clustering.num_clusters);
    for (label, members) in all_members.iter().enumerate() {
        let mut indices: Vec<u32> = members
            .iter()
            .filter_map(|&m| feature_ids.get(m as usize).copied())
            .collect();
        indices.sort_unstable();
        let box_members = members.iter().filter(|&&m| {
            !cfg.bbox_from_core_points
                || clustering.is_core.get(m as usize).copied().unwrap_or(false)
        });
        let Some(tight) = bbox_of(
            box_members
                .filter_map(|&m| feature_ids.get(m as usize))
                .filter_map(|&f| kps.get(f as usize)),
        ) else {
            continue;
        };
        let area = ((tight[2] - tight[0]) * (tight[3] - tight[1])).max(1.0);
        let density = indices.len() as f32 / area;

        let (score, components) = if indices.len() >= cfg.min_features {
            score_region(&tight, &indices)
        } else {
            (0.0, ScoreComponents::default())
        };

        let pad = cfg.bbox_padding_px;
        let bbox_px = [
            (tight[0] - pad).max(0.0),
            (tight[1] - pad).max(0.0),
            (tight[2] + pad).min(width),
            (tight[3] + pad).min(height),
        ];
        regions.push(ChangeRegion {
            bbox_px,
            feature_count: indices.len(),
            density,
            score,
            accepted: indices.len() >= cfg.min_features && score >= cfg.min_score,
            feature_indices: indices,
            cluster_label: label as u32,
            components,
        });
    }
    Ok(regions)
}

/// The accepted change regions of a frame (see [`candidate_regions`]), in cluster-label order.
pub fn change_regions(
    features: &FrameFeatures,
    projected: &[ProjectedPoint],
    result: &MatchResult,
    camera_size_px: (u32, u32),
    cfg: &RegionConfig,
) -> Result<Vec<ChangeRegion>, ChangeError> {
    let mut regions = candidate_regions(features, projected, result, camera_size_px, cfg)?;
    regions.retain(|r| r.accepted);
    Ok(merge_regions(regions, cfg.merge_gap_px))
}

/// Merges regions whose boxes are closer than `gap_px` (transitively): the union box, the union
/// of the features, the highest score and the score components of the largest part. Keeps the
/// order of the first part of each group. `gap_px < 0` returns the regions unchanged.
pub fn merge_regions(regions: Vec<ChangeRegion>, gap_px: f32) -> Vec<ChangeRegion> {
    if gap_px.is_nan() || gap_px < 0.0 || regions.len() < 2 {
        return regions;
    }
    let n = regions.len();
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for i in 0..n {
        for j in (i + 1)..n {
            let (a, b) = (&regions[i].bbox_px, &regions[j].bbox_px);
            let dx = (a[0].max(b[0]) - a[2].min(b[2])).max(0.0);
            let dy = (a[1].max(b[1]) - a[3].min(b[3])).max(0.0);
            if dx <= gap_px && dy <= gap_px {
                let (ri, rj) = (find(&mut parent, i), find(&mut parent, j));
                if ri != rj {
                    parent[rj.max(ri)] = ri.min(rj);
                }
            }
        }
    }
    let mut out: Vec<ChangeRegion> = Vec::new();
    let mut slot_of_root = vec![usize::MAX; n];
    for (i, r) in regions.into_iter().enumerate() {
        let root = find(&mut parent, i);
        if slot_of_root[root] == usize::MAX {
            slot_of_root[root] = out.len();
            out.push(r);
            continue;
        }
        let Some(m) = out.get_mut(slot_of_root[root]) else {
            continue;
        };
        m.bbox_px = [
            m.bbox_px[0].min(r.bbox_px[0]),
            m.bbox_px[1].min(r.bbox_px[1]),
            m.bbox_px[2].max(r.bbox_px[2]),
            m.bbox_px[3].max(r.bbox_px[3]),
        ];
        if r.feature_count > m.feature_count {
            m.components = r.components;
            m.cluster_label = r.cluster_label;
        }
        m.score = m.score.max(r.score);
        m.feature_indices.extend_from_slice(&r.feature_indices);
        m.feature_indices.sort_unstable();
        m.feature_count = m.feature_indices.len();
        let b = &m.bbox_px;
        m.density = m.feature_count as f32 / ((b[2] - b[0]) * (b[3] - b[1])).max(1.0);
    }
    out
}

/// Height of a row band of the score's box scans, pixels.
const SCAN_BAND_PX: f32 = 8.0;

/// With at least this many clusters to score, the box scans go through row bands (below it,
/// sorting the items into bands costs more than scanning all of them once per cluster).
const BANDED_SCAN_MIN_CLUSTERS: usize = 4;

/// A frame feature (`flag`: matched) or projected map point (`flag`: seen) as the box scans
/// read it.
#[derive(Debug, Clone, Copy)]
struct BandItem {
    x_px: f32,
    y_px: f32,
    depth_m: f32,
    flag: bool,
}

/// Items sorted into horizontal bands of rows (a counting sort by `floor(y / band_px)`, clamped
/// into `[0, bands)`): the items whose y lies in `[y_lo, y_hi]` are all in one contiguous run.
/// Items with a non-finite y are left out (no box contains them).
struct RowBands {
    band_px: f32,
    /// `starts[b]..starts[b + 1]` are band b's items.
    starts: Vec<u32>,
    items: Vec<BandItem>,
}

impl RowBands {
    fn build(
        bands: usize,
        band_px: f32,
        items: impl Iterator<Item = BandItem> + Clone,
    ) -> RowBands {
        let bands = bands.max(1);
        let inv_band = 1.0 / band_px;
        let nan = BandItem {
            x_px: f32::NAN,
            y_px: f32::NAN,
            depth_m: f32::NAN,
            flag: false,
        };
        let (mut starts, mut sorted) = (Vec::new(), Vec::new());
        bucket_sort_into(
            bands,
            items
                .filter(|it| it.y_px.is_finite())
                .map(|it| (band_index(it.y_px, inv_band, bands), it)),
            nan,
            &mut starts,
            &mut sorted,
        );
        RowBands {
            band_px,
            starts,
            items: sorted,
        }
    }

    /// Every item whose y may lie in `[y_lo, y_hi]` (and others of the same bands); empty if
    /// the interval is empty or not a number.
    fn rows(&self, y_lo: f32, y_hi: f32) -> &[BandItem] {
        if y_lo
            .partial_cmp(&y_hi)
            .is_none_or(|o| o == std::cmp::Ordering::Greater)
        {
            return &[];
        }
        let bands = self.starts.len().saturating_sub(1).max(1);
        let inv_band = 1.0 / self.band_px;
        let (lo, hi) = (
            band_index(y_lo, inv_band, bands),
            band_index(y_hi, inv_band, bands),
        );
        let a = self.starts.get(lo).copied().unwrap_or(0) as usize;
        let b = self.starts.get(hi + 1).copied().unwrap_or(0) as usize;
        self.items.get(a..b).unwrap_or(&[])
    }
}

/// Band of a row coordinate: `floor(y / band)` clamped into `[0, bands)`, as a truncating
/// cast (equal to the floor for the non-negative values that matter; negative values, whose
/// band is 0 either way, and NaN convert to 0). Monotone in `y`, which is all the bands need.
#[inline]
fn band_index(y: f32, inv_band: f32, bands: usize) -> usize {
    ((y * inv_band) as usize).min(bands.saturating_sub(1))
}

fn rate(count: usize, total: usize) -> f32 {
    if total == 0 {
        0.0
    } else {
        count as f32 / total as f32
    }
}

fn bbox_of<'a>(
    kps: impl Iterator<Item = &'a mapdelta_detect::features::Keypoint>,
) -> Option<[f32; 4]> {
    let mut b = [
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    ];
    let mut any = false;
    for kp in kps {
        any = true;
        b[0] = b[0].min(kp.x_px);
        b[1] = b[1].min(kp.y_px);
        b[2] = b[2].max(kp.x_px);
        b[3] = b[3].max(kp.y_px);
    }
    any.then_some(b)
}

fn contains(b: &[f32; 4], x: f32, y: f32) -> bool {
    x >= b[0] && x <= b[2] && y >= b[1] && y <= b[3]
}

fn inset(b: &[f32; 4], share: f32) -> [f32; 4] {
    let dx = (b[2] - b[0]) * share;
    let dy = (b[3] - b[1]) * share;
    [b[0] + dx, b[1] + dy, b[2] - dx, b[3] - dy]
}

fn median(values: &mut [f32]) -> Option<f32> {
    if values.is_empty() {
        return None;
    }
    values.sort_unstable_by(f32::total_cmp);
    values.get(values.len() / 2).copied()
}

/// Log-likelihood ratio of `k` successes in `n` trials under success rate `p1` against `p0`:
/// `k ln(p1/p0) + (n-k) ln((1-p1)/(1-p0))`. Zero when the test cannot tell the two apart
/// (`p0 <= p1`: the frame's own rate is already as low as the new-object rate) or `n = 0`.
pub fn binomial_llr(k: u32, n: u32, p1: f64, p0: f64) -> f64 {
    if n == 0 || p0 <= p1 || p0 >= 1.0 || p1 <= 0.0 {
        return 0.0;
    }
    let k = f64::from(k.min(n));
    let rest = f64::from(n) - k;
    k * (p1 / p0).ln() + rest * ((1.0 - p1) / (1.0 - p0)).ln()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use mapdelta_detect::matching::Match;
    use mapdelta_detect::testing::kp;

    #[test]
    fn binomial_llr_values() {
        // 0 of 10 seen, occluder rate 0.1 vs frame 0.5: 10 ln(0.9 / 0.5).
        assert!((binomial_llr(0, 10, 0.1, 0.5) - 10.0 * (0.9f64 / 0.5).ln()).abs() < 1e-12);
        // 5 of 10 at the frame rate: strongly against the new-object hypothesis.
        let v = binomial_llr(5, 10, 0.1, 0.5);
        assert!((v - (5.0 * (0.2f64).ln() + 5.0 * (1.8f64).ln())).abs() < 1e-12);
        assert!(v < -3.0);
        assert_eq!(binomial_llr(0, 0, 0.1, 0.5), 0.0);
        assert_eq!(binomial_llr(0, 10, 0.1, 0.05), 0.0);
    }

    /// A match of feature `f` to map point `f` (projected index `f`), distance 0.
    fn self_match(f: u32) -> Match {
        Match {
            feature_index: f,
            map_index: f,
            projected_index: f,
            distance_sq: 0,
        }
    }

    /// A frame with a lattice of map points (every 10 px) at depth 5 m, each with a feature.
    /// `occluder`: the points in [200, 300]² are hidden and replaced by new features (a new
    /// object at 3 m); `failure`: the same points are present but unmatched.
    fn frame(occluder: bool) -> (FrameFeatures, Vec<ProjectedPoint>, MatchResult) {
        let mut features = FrameFeatures::default();
        let mut projected = Vec::new();
        let mut result = MatchResult::default();
        let mut idx = 0u32;
        for gy in 0..50 {
            for gx in 0..60 {
                let (x, y) = (gx as f32 * 10.0 + 5.0, gy as f32 * 10.0 + 5.0);
                projected.push(ProjectedPoint {
                    map_index: idx,
                    pixel_px: [x, y],
                    depth_m: 5.0,
                    radius_px: 4.0,
                });
                let inside = (200.0..=300.0).contains(&x) && (200.0..=300.0).contains(&y);
                let fi = features.keypoints.len() as u32;
                // Every 7th point elsewhere (isolated, away from the region) is unmatched: the
                // frame's failure rate.
                let near = (180.0..=320.0).contains(&x) && (180.0..=320.0).contains(&y);
                let unmatched = inside || (idx.is_multiple_of(7) && !near);
                if inside && occluder {
                    // New object: feature at an offset position, the map point is hidden.
                    features.keypoints.push(kp(x + 3.0, y + 3.0));
                } else {
                    features.keypoints.push(kp(x, y));
                }
                features.descriptors.push([0u8; 128]);
                if unmatched {
                    result.unmatched_features.push(fi);
                    result.unseen_points.push(idx);
                } else {
                    result.matches.push(Match {
                        feature_index: fi,
                        map_index: idx,
                        projected_index: idx,
                        distance_sq: 0,
                    });
                }
                idx += 1;
            }
        }
        if !occluder {
            // In the failure case half of the region (a checkerboard) still matches: matching
            // "merely failed" there more often than elsewhere, but the map is present.
            let mut keep = Vec::new();
            let mut unseen = Vec::new();
            for &f in &result.unmatched_features {
                let k = features.keypoints[f as usize];
                let inside = (200.0..=300.0).contains(&k.x_px) && (200.0..=300.0).contains(&k.y_px);
                let checker = ((k.x_px as u32 / 10) + (k.y_px as u32 / 10)) % 2 == 1;
                if inside && checker {
                    result.matches.push(self_match(f));
                } else {
                    keep.push(f);
                    unseen.push(f);
                }
            }
            result.unmatched_features = keep;
            result.unseen_points = unseen;
            result.matches.sort_by_key(|m| m.feature_index);
        }
        (features, projected, result)
    }

    #[test]
    fn occluder_scores_high_and_failure_low() {
        let cfg = RegionConfig {
            eps_px: 15.0,
            min_points: 4,
            ..RegionConfig::default()
        };
        let (f, p, r) = frame(true);
        let regions = candidate_regions(&f, &p, &r, (600, 500), &cfg).unwrap();
        let best = regions.iter().max_by_key(|r| r.feature_count).unwrap();
        assert_eq!(best.feature_count, 100);
        assert_eq!(best.bbox_px, [208.0, 208.0, 298.0, 298.0]);
        assert!(best.accepted, "{best:?}");
        assert!(best.score > 0.999, "{best:?}");
        assert_eq!(best.components.seen_inner, 0);

        let (f, p, r) = frame(false);
        let regions = candidate_regions(&f, &p, &r, (600, 500), &cfg).unwrap();
        assert!(!regions.is_empty());
        for region in &regions {
            assert!(!region.accepted, "{region:?}");
        }
    }

    #[test]
    fn depth_excludes_points_in_front() {
        let cfg = RegionConfig {
            eps_px: 15.0,
            min_points: 4,
            ..RegionConfig::default()
        };
        let (f, mut p, mut r) = frame(true);
        // A matched point in front (1 m) inside the region is no contradiction.
        let front = p.len() as u32;
        p.push(ProjectedPoint {
            map_index: front,
            pixel_px: [250.0, 250.0],
            depth_m: 1.0,
            radius_px: 4.0,
        });
        r.matches.push(Match {
            feature_index: 0,
            map_index: front,
            projected_index: front,
            distance_sq: 0,
        });
        let regions = candidate_regions(&f, &p, &r, (600, 500), &cfg).unwrap();
        let best = regions.iter().max_by_key(|r| r.feature_count).unwrap();
        assert_eq!(best.components.in_front_inner, 1);
        assert_eq!(best.components.seen_inner, 0);
        assert!(best.accepted);
    }

    /// Random features and projected points (some outside the image, some not finite), a
    /// random match result, and clusters from a few blobs of unmatched features.
    fn random_frame(seed: u64) -> (FrameFeatures, Vec<ProjectedPoint>, MatchResult) {
        let mut rng =
            mapdelta_detect::testing::XorShift(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
        let mut next = move || (rng.next_u64() >> 11) as f32 / (1u64 << 53) as f32;
        let mut keypoints = Vec::new();
        for _ in 0..6 {
            let (cx, cy) = (next() * 640.0, next() * 480.0);
            for _ in 0..40 {
                keypoints.push(kp(cx + next() * 40.0, cy + next() * 40.0));
            }
        }
        for _ in 0..300 {
            keypoints.push(kp(next() * 700.0 - 30.0, next() * 540.0 - 30.0));
        }
        keypoints.push(kp(f32::NAN, 10.0));
        keypoints.push(kp(10.0, f32::INFINITY));
        let n = keypoints.len();
        let features = FrameFeatures {
            keypoints,
            descriptors: vec![[0u8; 128]; n],
        };
        let mut projected = Vec::new();
        for i in 0..2000u32 {
            let y = if i == 7 {
                f32::NAN
            } else {
                next() * 540.0 - 30.0
            };
            projected.push(ProjectedPoint {
                map_index: i,
                pixel_px: [next() * 700.0 - 30.0, y],
                depth_m: 2.0 + next() * 10.0,
                radius_px: 4.0,
            });
        }
        let mut result = MatchResult::default();
        for f in 0..n as u32 {
            // The blobs stay unmatched; a third of the rest matches.
            if f >= 240 && next() < 0.33 {
                result.matches.push(self_match(f));
            } else {
                result.unmatched_features.push(f);
                result.unmatched_reasons.push(UnmatchedReason::NoCandidate);
            }
        }
        for p in 0..projected.len() as u32 {
            if next() < 0.5 {
                result.unseen_points.push(p);
            }
        }
        (features, projected, result)
    }

    #[test]
    fn banded_box_scans_score_like_full_scans() {
        let cfg = RegionConfig {
            min_score: 0.0,
            ..RegionConfig::default()
        };
        let mut scored = 0;
        for seed in 1..=20 {
            let (features, projected, result) = random_frame(seed);
            let full = candidate_regions_in_bands(
                &features,
                &projected,
                &result,
                (640, 480),
                &cfg,
                Some(0),
            )
            .unwrap();
            scored += full.iter().filter(|r| r.score > 0.0).count();
            for bands in [1, 2, 7, 60, 1000] {
                let banded = candidate_regions_in_bands(
                    &features,
                    &projected,
                    &result,
                    (640, 480),
                    &cfg,
                    Some(bands),
                )
                .unwrap();
                assert_eq!(banded, full, "seed {seed}, {bands} bands");
            }
            let chosen =
                candidate_regions(&features, &projected, &result, (640, 480), &cfg).unwrap();
            assert_eq!(chosen, full, "seed {seed}, chosen bands");
        }
        assert!(
            scored > 20,
            "the test frames must have scored clusters ({scored})"
        );
    }

    #[test]
    fn row_bands_return_every_item_of_the_rows() {
        let items: Vec<BandItem> = (0..500)
            .map(|i| {
                let y = match i % 50 {
                    0 => f32::NAN,
                    1 => -1e9,
                    2 => 1e9,
                    _ => (i as f32 * 7.31) % 520.0 - 10.0,
                };
                BandItem {
                    x_px: i as f32,
                    y_px: y,
                    depth_m: 1.0,
                    flag: i % 3 == 0,
                }
            })
            .collect();
        for bands in [1, 3, 64] {
            let rb = RowBands::build(bands, SCAN_BAND_PX, items.iter().copied());
            for (lo, hi) in [
                (-5.0, 3.0),
                (0.0, 0.0),
                (100.0, 163.5),
                (400.0, 2000.0),
                (-1e10, 1e10),
            ] {
                let got: Vec<f32> = rb.rows(lo, hi).iter().map(|it| it.x_px).collect();
                for it in &items {
                    if it.y_px >= lo && it.y_px <= hi {
                        assert!(
                            got.contains(&it.x_px),
                            "{bands} bands, [{lo}, {hi}]: {}",
                            it.y_px
                        );
                    }
                }
            }
            assert!(rb.rows(5.0, 1.0).is_empty());
            assert!(rb.rows(f32::NAN, 1.0).is_empty());
        }
    }

    #[test]
    fn config_is_validated() {
        let (f, p, r) = frame(true);
        for cfg in [
            RegionConfig {
                eps_px: 0.0,
                ..RegionConfig::default()
            },
            RegionConfig {
                min_score: 1.5,
                ..RegionConfig::default()
            },
            RegionConfig {
                inner_inset: 0.5,
                ..RegionConfig::default()
            },
        ] {
            assert!(matches!(
                candidate_regions(&f, &p, &r, (600, 500), &cfg),
                Err(ChangeError::InvalidConfig { .. })
            ));
        }
    }

    #[test]
    fn touching_regions_merge() {
        let region = |b: [f32; 4], f: Vec<u32>, score: f32| ChangeRegion {
            bbox_px: b,
            feature_count: f.len(),
            density: 0.0,
            score,
            feature_indices: f,
            cluster_label: 0,
            accepted: true,
            components: ScoreComponents::default(),
        };
        let parts = vec![
            region([0.0, 0.0, 10.0, 10.0], vec![1, 5], 0.995),
            region([300.0, 0.0, 310.0, 10.0], vec![2], 0.999),
            region([15.0, 0.0, 30.0, 12.0], vec![0, 3, 4], 0.9999),
        ];
        let merged = merge_regions(parts.clone(), 5.0);
        assert_eq!(merged.len(), 2);
        assert_eq!(merged[0].bbox_px, [0.0, 0.0, 30.0, 12.0]);
        assert_eq!(merged[0].feature_indices, vec![0, 1, 3, 4, 5]);
        assert_eq!(merged[0].feature_count, 5);
        assert_eq!(merged[0].score, 0.9999);
        assert_eq!(merged[1].bbox_px, [300.0, 0.0, 310.0, 10.0]);
        // A 5 px gap is not bridged by a 4 px merge distance; negative disables merging.
        assert_eq!(merge_regions(parts.clone(), 4.0).len(), 3);
        assert_eq!(merge_regions(parts, -1.0).len(), 3);
    }
}
