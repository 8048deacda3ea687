//! Multi-view change evidence: is an unmatched feature *in front of* the mapped surface?
//!
//! One frame cannot tell a new object from a place where matching merely failed: on the real
//! fixture flights a quarter to a half of all features stay unmatched everywhere (grass, the
//! chimney's repeated tiles seen from new angles), so their density says little. What a new
//! object changes is the *geometry*: its features lie in front of the surface the map has
//! there. With the refined poses of two frames (millimetre-level after [`mapdelta_detect::refine`]),
//! each unmatched feature of the frame is searched along its epipolar line in a neighbouring
//! frame (ratio test on descriptors), triangulated, and its depth compared with the depth of
//! the map surface around its pixel (a low percentile of the depths of the map points
//! projected near it, after removing map points hidden behind other map points). Features
//! clearly in front (`depth / surface depth` below [`ParallaxConfig::front_ratio_max`]) are
//! *seeds*; seeds that cluster in 3D (DBSCAN, [`ParallaxConfig::cluster_eps_m`]) form an
//! object. Its box is the image of the seeds' 3D bounding box extended down to the map
//! surface under it (objects stand on something), so the box also covers the object's lower
//! part, whose features lie too close to the surface to stand out.
//!
//! `docs/change-score.md` describes the method and its parameters; the caller chooses the
//! neighbouring frames (the pipeline uses the previous and the next processed frame).

use mapdelta_dbscan::{dbscan, DbscanParams};
use mapdelta_geom::camera::Camera;
use mapdelta_map::{FreeSpace, Occupancy};
use mapdelta_types::PixelBox;
use nalgebra::{Matrix3, Vector2, Vector3};

use crate::check;
use crate::error::ChangeError;
use mapdelta_detect::distance::{distance_sq, Descriptor};
use mapdelta_detect::features::FrameFeatures;
use mapdelta_detect::matching::MatchResult;
use mapdelta_detect::projection::ProjectedPoint;
use mapdelta_detect::refine::CamFromWorld;

/// Parameters of the multi-view test.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields, default))]
pub struct ParallaxConfig {
    /// Largest distance of a candidate from the epipolar line, pixels.
    pub epipolar_px: f64,
    /// Lowe ratio on descriptor distances between the two frames.
    pub ratio: f32,
    /// Largest accepted descriptor distance (not squared), uint8 units.
    pub max_distance: u32,
    /// Smallest angle between the two rays of a triangulated feature, degrees.
    pub min_parallax_deg: f64,
    /// Neighbouring frames whose camera centre is closer than this are not used, metres.
    pub min_baseline_m: f64,
    /// Triangulated depths outside this range are discarded, metres.
    pub min_depth_m: f64,
    /// See `min_depth_m`.
    pub max_depth_m: f64,
    /// Map points projected within this radius of a feature give the surface depth, pixels.
    pub surface_radius_px: f32,
    /// The surface depth is this percentile (0-1) of their depths.
    pub surface_percentile: f32,
    /// A projected map point is hidden (left out of the surface) when another one within this
    /// radius is nearer by more than `occlusion_ratio` of its depth, pixels.
    pub occlusion_radius_px: f32,
    /// See `occlusion_radius_px`, share of the depth.
    pub occlusion_ratio: f32,
    /// A feature is in front of the map when `depth / surface depth` is below this.
    pub front_ratio_max: f64,
    /// Ratios below this are treated as mismatches and ignored.
    pub front_ratio_min: f64,
    /// DBSCAN radius over the seeds' 3D positions, metres.
    pub cluster_eps_m: f64,
    /// DBSCAN minimum neighbourhood (the seed included); also the fewest seeds of an object.
    pub cluster_min_points: usize,
    /// Map points within this horizontal distance of an object give its ground height, metres.
    pub ground_radius_m: f64,
    /// The ground height is this percentile (0-1) of their heights.
    pub ground_percentile: f64,
    /// Object boxes overlapping by more than this IoU are merged.
    pub merge_iou: f32,
    /// When the map has a free-space map, a seed must also lie in space the mapping cameras
    /// saw through ([`Occupancy::Free`]): existing structure that merely failed to match lies
    /// on or behind a mapped surface, or where no mapping ray went (`docs/change-score.md`).
    pub require_free_space: bool,
    /// With the free-space test: the space behind a seed, along the viewing ray for this
    /// distance (metres), must also have been seen empty (at least `free_behind_share` of
    /// it). A new object's surface has the object's inside behind it, which the mapping
    /// cameras saw through; an existing surface, mapped or not, has solid matter or unseen
    /// space behind it. 0 tests the seed's own voxel only.
    pub free_behind_m: f64,
    /// Share of the segment behind a seed that must lie in free voxels, in [0, 1].
    pub free_behind_share: f32,
    /// A cluster whose seeds' middle principal standard deviation is below this (metres) is
    /// a line, not an object: an occluding edge triangulated in front of itself.
    pub min_cluster_width_m: f64,
}

impl Default for ParallaxConfig {
    fn default() -> Self {
        ParallaxConfig {
            epipolar_px: 2.0,
            ratio: 0.8,
            max_distance: 358,
            min_parallax_deg: 1.0,
            min_baseline_m: 0.1,
            min_depth_m: 0.3,
            max_depth_m: 100.0,
            surface_radius_px: 12.0,
            surface_percentile: 0.10,
            occlusion_radius_px: 10.0,
            occlusion_ratio: 0.15,
            front_ratio_max: 0.93,
            front_ratio_min: 0.3,
            cluster_eps_m: 0.2,
            cluster_min_points: 5,
            ground_radius_m: 0.5,
            ground_percentile: 0.2,
            merge_iou: 0.2,
            require_free_space: true,
            free_behind_m: 0.1,
            free_behind_share: 0.75,
            min_cluster_width_m: 0.02,
        }
    }
}

impl ParallaxConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), ChangeError> {
        let bad = |field: &'static str, value: String, reason: &'static str| {
            Err(ChangeError::InvalidConfig {
                field,
                value,
                reason,
            })
        };
        let positive = [
            ("ParallaxConfig::epipolar_px", self.epipolar_px),
            ("ParallaxConfig::min_depth_m", self.min_depth_m),
            ("ParallaxConfig::max_depth_m", self.max_depth_m),
            (
                "ParallaxConfig::surface_radius_px",
                f64::from(self.surface_radius_px),
            ),
            (
                "ParallaxConfig::occlusion_radius_px",
                f64::from(self.occlusion_radius_px),
            ),
            ("ParallaxConfig::cluster_eps_m", self.cluster_eps_m),
            ("ParallaxConfig::ground_radius_m", self.ground_radius_m),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, v.to_string(), "must be finite and > 0");
            }
        }
        if self.max_depth_m <= self.min_depth_m {
            return bad(
                "ParallaxConfig::max_depth_m",
                self.max_depth_m.to_string(),
                "must be > min_depth_m",
            );
        }
        let unit = [
            ("ParallaxConfig::ratio", f64::from(self.ratio)),
            (
                "ParallaxConfig::surface_percentile",
                f64::from(self.surface_percentile),
            ),
            (
                "ParallaxConfig::occlusion_ratio",
                f64::from(self.occlusion_ratio),
            ),
            ("ParallaxConfig::ground_percentile", self.ground_percentile),
            ("ParallaxConfig::merge_iou", f64::from(self.merge_iou)),
            (
                "ParallaxConfig::free_behind_share",
                f64::from(self.free_behind_share),
            ),
        ];
        for (field, v) in unit {
            if !(0.0..=1.0).contains(&v) {
                return bad(field, v.to_string(), "must be in [0, 1]");
            }
        }
        if !(self.front_ratio_min.is_finite()
            && self.front_ratio_min >= 0.0
            && self.front_ratio_max.is_finite()
            && self.front_ratio_max > self.front_ratio_min)
        {
            return bad(
                "ParallaxConfig::front_ratio_max",
                self.front_ratio_max.to_string(),
                "must be finite and > front_ratio_min >= 0",
            );
        }
        check::non_negative("ParallaxConfig::min_parallax_deg", self.min_parallax_deg)?;
        check::non_negative("ParallaxConfig::min_baseline_m", self.min_baseline_m)?;
        check::non_negative(
            "ParallaxConfig::min_cluster_width_m",
            self.min_cluster_width_m,
        )?;
        check::non_negative("ParallaxConfig::free_behind_m", self.free_behind_m)?;
        if self.cluster_min_points == 0 {
            return bad(
                "ParallaxConfig::cluster_min_points",
                "0".into(),
                "must be >= 1",
            );
        }
        Ok(())
    }
}

/// What the multi-view test keeps of one processed frame: its (refined) pose, its features as
/// rays, descriptors and match flags.
#[derive(Debug, Clone)]
pub struct View {
    /// Camera <- world (the map's ENU frame).
    pub cam_from_world: CamFromWorld,
    /// Camera centre in the world, metres.
    pub center_world_m: Vector3<f64>,
    /// Undistorted ray (`z = 1`, camera frame) of each feature; `None` where the lens model
    /// cannot be inverted.
    rays_cam: Vec<Option<Vector3<f64>>>,
    pixels_px: Vec<[f32; 2]>,
    descriptors: Vec<Descriptor>,
    matched: Vec<bool>,
}

impl View {
    /// A view from a frame's features, the pose its final matching pass used, and that pass's
    /// result. Errors when features and descriptors are not index-aligned.
    pub fn new(
        camera: &Camera,
        cam_from_world: CamFromWorld,
        features: &FrameFeatures,
        matches: &MatchResult,
    ) -> Result<View, ChangeError> {
        features.validate()?;
        let mut matched = vec![false; features.len()];
        for m in &matches.matches {
            if let Some(flag) = matched.get_mut(m.feature_index as usize) {
                *flag = true;
            }
        }
        let rays_cam = features
            .keypoints
            .iter()
            .map(|k| camera.unproject(&Vector2::new(f64::from(k.x_px), f64::from(k.y_px))))
            .collect();
        Ok(View {
            center_world_m: cam_from_world.center_in_a(),
            cam_from_world,
            rays_cam,
            pixels_px: features
                .keypoints
                .iter()
                .map(|k| [k.x_px, k.y_px])
                .collect(),
            descriptors: features.descriptors.clone(),
            matched,
        })
    }

    /// Number of features.
    pub fn len(&self) -> usize {
        self.pixels_px.len()
    }

    /// Whether the view has no features.
    pub fn is_empty(&self) -> bool {
        self.pixels_px.is_empty()
    }

    /// Number of unmatched features inside `bbox_px` (`[x_min, y_min, x_max, y_max]`, max
    /// exclusive).
    pub fn unmatched_in(&self, bbox_px: &[f32; 4]) -> usize {
        self.pixels_px
            .iter()
            .zip(&self.matched)
            .filter(|(p, &m)| {
                !m && p[0] >= bbox_px[0]
                    && p[0] < bbox_px[2]
                    && p[1] >= bbox_px[1]
                    && p[1] < bbox_px[3]
            })
            .count()
    }
}

/// An unmatched feature triangulated from two views.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangulated {
    /// Index of the feature in its frame.
    pub feature_index: u32,
    /// Its pixel.
    pub pixel_px: [f32; 2],
    /// Triangulated position (mean over the neighbouring views that gave one), world metres.
    pub point_world_m: [f64; 3],
    /// Its depth divided by the map surface's depth at that pixel.
    pub depth_ratio: f64,
    /// Whether it is a seed: in front of the map surface and (with the free-space test) in
    /// space the mapping cameras saw empty, with free space behind it.
    pub seed: bool,
}

/// An object found in front of the map.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectRegion {
    /// `[x_min, y_min, x_max, y_max]`, pixels, clipped to the image.
    pub bbox_px: [f32; 4],
    /// Seeds (features in front of the map) that make it up.
    pub seeds: usize,
    /// Their frame feature indices, ascending.
    pub feature_indices: Vec<u32>,
    /// Their triangulated positions, world (ENU) metres (in cluster order, not aligned with
    /// `feature_indices`).
    pub seed_points_world_m: Vec<[f64; 3]>,
    /// Height of the surface the object stands on (the box's bottom), world metres.
    pub support_height_m: f64,
    /// Share of the triangulated features inside the box that lie in front of the map, in
    /// [0, 1].
    pub score: f32,
    /// Mean of the seeds' positions, world (ENU) metres.
    pub center_world_m: [f64; 3],
    /// Extent of the seeds' 3D box, extended down to the ground, metres (x, y, z).
    pub size_m: [f64; 3],
}

/// Result of [`find_objects`] (with the counts behind it, for logs).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ParallaxResult {
    /// Objects, largest first.
    pub objects: Vec<ObjectRegion>,
    /// Every unmatched feature that triangulated against at least one neighbour.
    pub triangulated: Vec<Triangulated>,
    /// Neighbouring views used (baseline large enough).
    pub neighbours_used: usize,
}

/// Epipolar search and triangulation of `view`'s unmatched features in `other`.
fn triangulate_pair(
    view: &View,
    other: &View,
    cfg: &ParallaxConfig,
    focal_px: f64,
) -> Vec<(u32, Vector3<f64>)> {
    let r_a = view.cam_from_world.rotation_matrix().into_inner();
    let r_b = other.cam_from_world.rotation_matrix().into_inner();
    let t_a = view.cam_from_world.translation;
    let t_b = other.cam_from_world.translation;
    // x_b^T E x_a = 0 with E = [t]x R for the relative pose b <- a.
    let r_rel = r_b * r_a.transpose();
    let t_rel = t_b - r_rel * t_a;
    let e: Matrix3<f64> = t_rel.cross_matrix() * r_rel;
    let (ca, cb) = (view.center_world_m, other.center_world_m);
    let baseline = cb - ca;
    let min_sin = cfg.min_parallax_deg.to_radians().sin();
    let max_d_sq = f64::from(cfg.max_distance).powi(2);
    let ratio_sq = f64::from(cfg.ratio).powi(2);
    let other_rays: Vec<(usize, Vector3<f64>)> = other
        .rays_cam
        .iter()
        .enumerate()
        .filter_map(|(i, r)| r.map(|r| (i, r)))
        .collect();
    let mut out = Vec::new();
    for (ia, (ray_a, &matched)) in view.rays_cam.iter().zip(&view.matched).enumerate() {
        let (Some(xa), false) = (ray_a, matched) else {
            continue;
        };
        let Some(desc_a) = view.descriptors.get(ia) else {
            continue;
        };
        let l = e * xa;
        let norm = (l.x * l.x + l.y * l.y).sqrt();
        if norm.is_nan() || norm <= 0.0 {
            continue;
        }
        let limit = cfg.epipolar_px / focal_px * norm;
        let (mut best, mut second, mut best_j) = (u32::MAX, u32::MAX, usize::MAX);
        for &(j, xb) in &other_rays {
            if (xb.x * l.x + xb.y * l.y + l.z).abs() > limit {
                continue;
            }
            let Some(desc_b) = other.descriptors.get(j) else {
                continue;
            };
            let d = distance_sq(desc_a, desc_b);
            if d < best {
                second = best;
                best = d;
                best_j = j;
            } else if d < second {
                second = d;
            }
        }
        if best_j == usize::MAX || f64::from(best) > max_d_sq {
            continue;
        }
        if second != u32::MAX && f64::from(best) >= ratio_sq * f64::from(second) {
            continue;
        }
        let Some(Some(xb)) = other.rays_cam.get(best_j) else {
            continue;
        };
        // Midpoint of the closest points of the two rays.
        let da = r_a.transpose() * xa;
        let db = r_b.transpose() * xb;
        let (a11, a12, a22) = (da.dot(&da), -da.dot(&db), db.dot(&db));
        let (b1, b2) = (da.dot(&baseline), -db.dot(&baseline));
        let det = a11 * a22 - a12 * a12;
        let sin_parallax = da.cross(&db).norm() / (a11.sqrt() * a22.sqrt());
        if det.is_nan() || det <= 0.0 || sin_parallax.is_nan() || sin_parallax < min_sin {
            continue;
        }
        let sa = (b1 * a22 - a12 * b2) / det;
        let sb = (a11 * b2 - a12 * b1) / det;
        if !(sa > 0.0 && sb > 0.0) {
            continue;
        }
        let x = (ca + da * sa + cb + db * sb) * 0.5;
        let depth = (r_a * x + t_a).z;
        if depth.is_finite() && depth >= cfg.min_depth_m && depth <= cfg.max_depth_m {
            out.push((ia as u32, x));
        }
    }
    out
}

/// Projected map points that are not hidden behind other projected map points.
fn visible_surface(projected: &[ProjectedPoint], cfg: &ParallaxConfig) -> Vec<usize> {
    let grid = PixelGrid::new(
        projected.iter().map(|p| p.pixel_px),
        cfg.occlusion_radius_px,
    );
    let r_sq = cfg.occlusion_radius_px * cfg.occlusion_radius_px;
    let mut out = Vec::with_capacity(projected.len());
    for (i, p) in projected.iter().enumerate() {
        if !p.depth_m.is_finite() {
            continue;
        }
        let limit = p.depth_m * (1.0 - cfg.occlusion_ratio);
        let mut hidden = false;
        grid.for_each_near(p.pixel_px, |j| {
            if let Some(q) = projected.get(j) {
                let (dx, dy) = (q.pixel_px[0] - p.pixel_px[0], q.pixel_px[1] - p.pixel_px[1]);
                if dx * dx + dy * dy <= r_sq && q.depth_m < limit {
                    hidden = true;
                }
            }
        });
        if !hidden {
            out.push(i);
        }
    }
    out
}

/// Finds objects in front of the map in `view` from its unmatched features triangulated
/// against `neighbours` (frames with their own refined poses). `projected` is `view`'s final
/// projection of the map whose point positions (`Map::positions_enu_m`, indexed by
/// `ProjectedPoint::map_index`) are `map_positions_enu_m`; its depths give the surface.
pub fn find_objects(
    map_positions_enu_m: &[[f32; 3]],
    free_space: Option<&FreeSpace<'_>>,
    camera: &Camera,
    view: &View,
    projected: &[ProjectedPoint],
    neighbours: &[&View],
    cfg: &ParallaxConfig,
) -> Result<ParallaxResult, ChangeError> {
    cfg.validate()?;
    let focal_px = camera.mean_focal_length_px();
    let mut result = ParallaxResult::default();

    // Triangulate against each usable neighbour; average per feature.
    let mut sums: Vec<(Vector3<f64>, u32)> = vec![(Vector3::zeros(), 0); view.len()];
    for other in neighbours {
        if (other.center_world_m - view.center_world_m).norm() < cfg.min_baseline_m {
            continue;
        }
        result.neighbours_used += 1;
        for (i, x) in triangulate_pair(view, other, cfg, focal_px) {
            if let Some(s) = sums.get_mut(i as usize) {
                s.0 += x;
                s.1 += 1;
            }
        }
    }
    if result.neighbours_used == 0 {
        return Ok(result);
    }

    // The map surface: visible projected points, bucketed by pixel.
    let surface = visible_surface(projected, cfg);
    let surface_grid = PixelGrid::new(
        surface
            .iter()
            .filter_map(|&i| projected.get(i).map(|p| p.pixel_px)),
        cfg.surface_radius_px,
    );
    let r_sq = cfg.surface_radius_px * cfg.surface_radius_px;
    let r_a = view.cam_from_world.rotation_matrix().into_inner();
    let t_a = view.cam_from_world.translation;
    let mut depths = Vec::new();
    for (i, (sum, n)) in sums.iter().enumerate() {
        if *n == 0 {
            continue;
        }
        let Some(&pixel) = view.pixels_px.get(i) else {
            continue;
        };
        let x = sum / f64::from(*n);
        depths.clear();
        surface_grid.for_each_near(pixel, |k| {
            if let Some(p) = surface.get(k).and_then(|&s| projected.get(s)) {
                let (dx, dy) = (p.pixel_px[0] - pixel[0], p.pixel_px[1] - pixel[1]);
                if dx * dx + dy * dy <= r_sq {
                    depths.push(f64::from(p.depth_m));
                }
            }
        });
        let Some(surface_depth) = percentile(&mut depths, f64::from(cfg.surface_percentile)) else {
            continue;
        };
        let depth = (r_a * x + t_a).z;
        result.triangulated.push(Triangulated {
            feature_index: i as u32,
            pixel_px: pixel,
            point_world_m: [x.x, x.y, x.z],
            depth_ratio: depth / surface_depth,
            seed: false,
        });
    }

    // Seeds, clustered in 3D.
    for t in &mut result.triangulated {
        t.seed = t.depth_ratio > cfg.front_ratio_min
            && t.depth_ratio < cfg.front_ratio_max
            && match (cfg.require_free_space, free_space) {
                (true, Some(fs)) => seen_empty(fs, view.center_world_m, t.point_world_m, cfg),
                _ => true,
            };
    }
    let seeds: Vec<&Triangulated> = result.triangulated.iter().filter(|t| t.seed).collect();
    let seed_points: Vec<[f64; 3]> = seeds.iter().map(|s| s.point_world_m).collect();
    let clustering = dbscan(
        &seed_points,
        &DbscanParams {
            eps: cfg.cluster_eps_m,
            min_points: cfg.cluster_min_points,
        },
    )
    .map_err(|e| ChangeError::InvalidConfig {
        field: "ParallaxConfig (DBSCAN)",
        value: e.to_string(),
        reason: "rejected by DBSCAN",
    })?;

    // Ground heights come from the visible map points' world positions.
    let map_positions = map_positions_enu_m;
    let ground_points: Vec<[f32; 3]> = surface
        .iter()
        .filter_map(|&s| projected.get(s))
        .filter_map(|p| map_positions.get(p.map_index as usize).copied())
        .collect();
    let mut objects = Vec::new();
    for members in clustering.members() {
        let members: Vec<usize> = members.iter().map(|&k| k as usize).collect();
        if members.len() < cfg.cluster_min_points {
            continue;
        }
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        let mut centre = Vector3::zeros();
        for &k in &members {
            let p = Vector3::from(seed_points[k]);
            lo = lo.inf(&p);
            hi = hi.sup(&p);
            centre += p;
        }
        centre /= members.len() as f64;
        if cluster_width_m(&members, &seed_points, &centre) < cfg.min_cluster_width_m {
            // A line of seeds: an occluding edge (features on a silhouette slide along it
            // between views and triangulate in front of it), not a surface.
            continue;
        }
        let ground = support_height(&ground_points, &lo, &hi, &centre, cfg);
        lo.z = lo.z.min(ground);
        let Some(bbox) = project_box(camera, &view.cam_from_world, &lo, &hi) else {
            continue;
        };
        let mut feature_indices: Vec<u32> =
            members.iter().map(|&k| seeds[k].feature_index).collect();
        feature_indices.sort_unstable();
        objects.push(ObjectRegion {
            bbox_px: bbox,
            seeds: members.len(),
            seed_points_world_m: members.iter().map(|&k| seed_points[k]).collect(),
            support_height_m: ground,
            feature_indices,
            score: 0.0,
            center_world_m: [centre.x, centre.y, centre.z],
            size_m: [hi.x - lo.x, hi.y - lo.y, hi.z - lo.z],
        });
    }
    let mut objects = merge_overlapping(objects, cfg.merge_iou);
    for o in &mut objects {
        let inside = |t: &Triangulated| {
            t.pixel_px[0] >= o.bbox_px[0]
                && t.pixel_px[0] < o.bbox_px[2]
                && t.pixel_px[1] >= o.bbox_px[1]
                && t.pixel_px[1] < o.bbox_px[3]
        };
        let all = result.triangulated.iter().filter(|t| inside(t)).count();
        let front = seeds.iter().filter(|t| inside(t)).count();
        o.score = if all == 0 {
            0.0
        } else {
            front as f32 / all as f32
        };
    }
    objects.sort_by_key(|o| std::cmp::Reverse(o.seeds));
    result.objects = objects;
    Ok(result)
}

/// Whether the mapping cameras saw `point` (and, with [`ParallaxConfig::free_behind_m`], the
/// space behind it as seen from `camera_center`) empty.
fn seen_empty(
    fs: &FreeSpace<'_>,
    camera_center: Vector3<f64>,
    point: [f64; 3],
    cfg: &ParallaxConfig,
) -> bool {
    let p = Vector3::from(point);
    let as_f32 = |v: Vector3<f64>| [v.x as f32, v.y as f32, v.z as f32];
    if fs.occupancy_at(as_f32(p)) != Occupancy::Free {
        return false;
    }
    if cfg.free_behind_m <= 0.0 {
        return true;
    }
    let dir = p - camera_center;
    let norm = dir.norm();
    if !(norm.is_finite() && norm > 0.0) {
        return false;
    }
    let behind = p + dir * (cfg.free_behind_m / norm);
    fs.segment_occupancy(as_f32(p), as_f32(behind)).free >= cfg.free_behind_share
}

/// Intersection over union of two `[x_min, y_min, x_max, y_max]` boxes ([`PixelBox::iou`]; 0
/// when either is not finite or inverted).
fn box_iou(a: &[f32; 4], b: &[f32; 4]) -> f64 {
    match (PixelBox::from_f32(*a), PixelBox::from_f32(*b)) {
        (Ok(a), Ok(b)) => a.iou(&b),
        _ => 0.0,
    }
}

fn merge_overlapping(mut objects: Vec<ObjectRegion>, min_iou: f32) -> Vec<ObjectRegion> {
    loop {
        let mut pair = None;
        'outer: for i in 0..objects.len() {
            for j in (i + 1)..objects.len() {
                if box_iou(&objects[i].bbox_px, &objects[j].bbox_px) > f64::from(min_iou) {
                    pair = Some((i, j));
                    break 'outer;
                }
            }
        }
        let Some((i, j)) = pair else {
            return objects;
        };
        let b = objects.swap_remove(j);
        let a = &mut objects[i];
        let total = (a.seeds + b.seeds) as f64;
        for k in 0..3 {
            a.center_world_m[k] = (a.center_world_m[k] * a.seeds as f64
                + b.center_world_m[k] * b.seeds as f64)
                / total;
            a.size_m[k] = a.size_m[k].max(b.size_m[k]);
        }
        a.bbox_px = [
            a.bbox_px[0].min(b.bbox_px[0]),
            a.bbox_px[1].min(b.bbox_px[1]),
            a.bbox_px[2].max(b.bbox_px[2]),
            a.bbox_px[3].max(b.bbox_px[3]),
        ];
        a.seeds += b.seeds;
        a.support_height_m = a.support_height_m.min(b.support_height_m);
        a.seed_points_world_m.extend(b.seed_points_world_m);
        a.feature_indices.extend(b.feature_indices);
        a.feature_indices.sort_unstable();
    }
}

/// The middle principal standard deviation of a cluster's seeds (metres): about a third of
/// the smaller side of the surface they cover; near zero for seeds along a line.
fn cluster_width_m(members: &[usize], points: &[[f64; 3]], centre: &Vector3<f64>) -> f64 {
    let mut cov = Matrix3::zeros();
    for &k in members {
        if let Some(p) = points.get(k) {
            let d = Vector3::from(*p) - centre;
            cov += d * d.transpose();
        }
    }
    cov /= members.len().max(1) as f64;
    let mut eig: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
    eig.sort_by(f64::total_cmp);
    eig.get(1).map_or(0.0, |v| v.max(0.0).sqrt())
}

/// The image box of the world-axis-aligned 3D box `lo..hi` (ENU metres) seen from
/// `cam_from_world`: the hull of its projected corners (corners behind the camera are left
/// out), clipped to the image; `None` when nothing of it is in the image.
pub fn project_box(
    camera: &Camera,
    cam_from_world: &CamFromWorld,
    lo: &Vector3<f64>,
    hi: &Vector3<f64>,
) -> Option<[f32; 4]> {
    let r = cam_from_world.rotation_matrix().into_inner();
    let t = cam_from_world.translation;
    let mut bbox = [
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    ];
    for corner in 0..8u8 {
        let p = Vector3::new(
            if corner & 1 == 0 { lo.x } else { hi.x },
            if corner & 2 == 0 { lo.y } else { hi.y },
            if corner & 4 == 0 { lo.z } else { hi.z },
        );
        if let Some(px) = camera.project(&(r * p + t)) {
            bbox[0] = bbox[0].min(px.x as f32);
            bbox[1] = bbox[1].min(px.y as f32);
            bbox[2] = bbox[2].max(px.x as f32);
            bbox[3] = bbox[3].max(px.y as f32);
        }
    }
    let (w, h) = (camera.width_px() as f32, camera.height_px() as f32);
    let bbox = [
        bbox[0].max(0.0),
        bbox[1].max(0.0),
        bbox[2].min(w),
        bbox[3].min(h),
    ];
    (bbox[2] > bbox[0] && bbox[3] > bbox[1]).then_some(bbox)
}

/// Height of the surface under a cluster of seeds whose 3D box is `lo..hi` (mean `centre`):
/// the map points inside the seeds' horizontal footprint and below their lowest seed (by at
/// most `ground_radius_m`) are what the object stands on, the crate under a box as much as
/// the ground; the highest of them (the `1 - ground_percentile` quantile, against stray
/// points) is the support. With fewer than four such points, the `ground_percentile` of the
/// heights of the map points within `ground_radius_m` of the centre; with fewer than four of
/// those, the lowest seed.
fn support_height(
    map_points: &[[f32; 3]],
    lo: &Vector3<f64>,
    hi: &Vector3<f64>,
    centre: &Vector3<f64>,
    cfg: &ParallaxConfig,
) -> f64 {
    let mut under: Vec<f64> = map_points
        .iter()
        .map(|g| g.map(f64::from))
        .filter(|g| {
            (lo.x..=hi.x).contains(&g[0])
                && (lo.y..=hi.y).contains(&g[1])
                && g[2] < lo.z
                && g[2] > lo.z - cfg.ground_radius_m
        })
        .map(|g| g[2])
        .collect();
    if under.len() > 3 {
        if let Some(h) = percentile(&mut under, 1.0 - cfg.ground_percentile) {
            return h;
        }
    }
    let r_sq = cfg.ground_radius_m * cfg.ground_radius_m;
    let mut heights: Vec<f64> = map_points
        .iter()
        .filter(|g| {
            let (dx, dy) = (f64::from(g[0]) - centre.x, f64::from(g[1]) - centre.y);
            dx * dx + dy * dy < r_sq
        })
        .map(|g| f64::from(g[2]))
        .collect();
    if heights.len() > 3 {
        percentile(&mut heights, cfg.ground_percentile).unwrap_or(lo.z)
    } else {
        lo.z
    }
}

fn percentile(values: &mut [f64], q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (values.len() - 1) as f64;
    let (lo, frac) = (pos.floor() as usize, pos.fract());
    let a = *values.get(lo)?;
    let b = values.get(lo + 1).copied().unwrap_or(a);
    Some(a + (b - a) * frac)
}

/// Points bucketed in square cells of the query radius: a query visits 3x3 cells.
struct PixelGrid {
    cell_px: f32,
    cols: usize,
    rows: usize,
    x0: f32,
    y0: f32,
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl PixelGrid {
    fn new(pixels: impl Iterator<Item = [f32; 2]> + Clone, cell_px: f32) -> Self {
        let finite = |p: &[f32; 2]| p[0].is_finite() && p[1].is_finite();
        let (mut x0, mut y0, mut x1, mut y1) = (
            f32::INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NEG_INFINITY,
        );
        for p in pixels.clone().filter(finite) {
            x0 = x0.min(p[0]);
            y0 = y0.min(p[1]);
            x1 = x1.max(p[0]);
            y1 = y1.max(p[1]);
        }
        if x0 > x1 {
            return PixelGrid {
                cell_px,
                cols: 0,
                rows: 0,
                x0: 0.0,
                y0: 0.0,
                starts: vec![0],
                items: Vec::new(),
            };
        }
        // Bound the grid so that a far-away outlier cannot make it huge.
        let cols = (((x1 - x0) / cell_px) as usize + 1).min(4096);
        let rows = (((y1 - y0) / cell_px) as usize + 1).min(4096);
        let cell_of = |p: &[f32; 2]| {
            let c = (((p[0] - x0) / cell_px) as usize).min(cols - 1);
            let r = (((p[1] - y0) / cell_px) as usize).min(rows - 1);
            r * cols + c
        };
        let mut counts = vec![0u32; cols * rows + 1];
        for p in pixels.clone() {
            if finite(&p) {
                counts[cell_of(&p) + 1] += 1;
            }
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let starts = counts.clone();
        let mut fill = counts;
        let mut items = vec![0u32; starts.last().copied().unwrap_or(0) as usize];
        for (i, p) in pixels.enumerate() {
            if finite(&p) {
                let c = cell_of(&p);
                if let Some(slot) = items.get_mut(fill[c] as usize) {
                    *slot = i as u32;
                }
                fill[c] += 1;
            }
        }
        PixelGrid {
            cell_px,
            cols,
            rows,
            x0,
            y0,
            starts,
            items,
        }
    }

    /// Calls `f` with the index of every point in the 3x3 cells around `p` (a superset of the
    /// points within one cell size).
    fn for_each_near(&self, p: [f32; 2], mut f: impl FnMut(usize)) {
        if self.cols == 0 || !(p[0].is_finite() && p[1].is_finite()) {
            return;
        }
        let cx = ((p[0] - self.x0) / self.cell_px).floor() as i64;
        let cy = ((p[1] - self.y0) / self.cell_px).floor() as i64;
        for r in (cy - 1)..=(cy + 1) {
            if r < 0 || r >= self.rows as i64 {
                continue;
            }
            for c in (cx - 1)..=(cx + 1) {
                if c < 0 || c >= self.cols as i64 {
                    continue;
                }
                let cell = r as usize * self.cols + c as usize;
                let (Some(&a), Some(&b)) = (self.starts.get(cell), self.starts.get(cell + 1))
                else {
                    continue;
                };
                for &i in self.items.get(a as usize..b as usize).unwrap_or(&[]) {
                    f(i as usize);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mapdelta_detect::features::Keypoint;
    use mapdelta_detect::matching::MatchStats;
    use mapdelta_geom::camera::CameraModel;
    use nalgebra::{Rotation3, UnitQuaternion};

    fn camera() -> Camera {
        Camera::new(
            CameraModel::SimpleRadial,
            1280,
            720,
            vec![1000.0, 641.3, 358.7, -0.035],
        )
        .expect("valid camera")
    }

    /// Camera at `c` looking at `target` (x right, y down, z forward; world z up).
    fn look_at(c: Vector3<f64>, target: Vector3<f64>) -> CamFromWorld {
        let z = (target - c).normalize();
        let x = z.cross(&Vector3::z()).normalize();
        let y = z.cross(&x);
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
            x.transpose(),
            y.transpose(),
            z.transpose(),
        ]));
        CamFromWorld::new(UnitQuaternion::from_rotation_matrix(&r), -(r * c))
    }

    /// Deterministic pseudo-random numbers in [0, 1).
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// A random descriptor (distinct features do not match each other).
    fn descriptor(rng: &mut Lcg) -> Descriptor {
        let mut d = [0u8; 128];
        for v in d.iter_mut() {
            *v = (rng.next() * 60.0) as u8;
        }
        d
    }

    struct Scene {
        map: Vec<[f32; 3]>,
        /// 3D points seen as features in both frames, each with its own descriptor.
        features: Vec<(Vector3<f64>, Descriptor)>,
    }

    fn scene(with_object: bool) -> Scene {
        let mut rng = Lcg(7);
        let mut map = Vec::new();
        for i in 0..60 {
            for j in 0..60 {
                map.push([-3.0 + 0.1 * i as f32, -3.0 + 0.1 * j as f32, 0.0]);
            }
        }
        let mut features = Vec::new();
        // Unmatched ground texture (on the mapped surface: must not count as new).
        for _ in 0..400 {
            let p = Vector3::new(rng.next() * 5.0 - 2.5, rng.next() * 5.0 - 2.5, 0.0);
            features.push((p, descriptor(&mut rng)));
        }
        if with_object {
            // A 0.3 m cube standing on the ground at (0.5, 0.5): features on its top and sides.
            for _ in 0..40 {
                let (u, v) = (rng.next() * 0.3 - 0.15, rng.next() * 0.3 - 0.15);
                let side = (rng.next() * 3.0) as u32;
                let p = match side {
                    0 => Vector3::new(0.5 + u, 0.5 + v, 0.3),
                    1 => Vector3::new(0.5 + u, 0.35, 0.15 + v),
                    _ => Vector3::new(0.35, 0.5 + u, 0.15 + v),
                };
                features.push((p, descriptor(&mut rng)));
            }
        }
        Scene { map, features }
    }

    fn view_of(scene: &Scene, cam: &Camera, pose: CamFromWorld) -> (View, Vec<ProjectedPoint>) {
        let r = pose.rotation_matrix();
        let mut ff = FrameFeatures::default();
        for (p, d) in &scene.features {
            if let Some(px) = cam.project(&(r * p + pose.translation)) {
                if cam.contains_pixel(&px) {
                    ff.keypoints.push(Keypoint {
                        x_px: px.x as f32,
                        y_px: px.y as f32,
                        scale_px: 2.0,
                        orientation_rad: 0.0,
                    });
                    ff.descriptors.push(*d);
                }
            }
        }
        let none = MatchResult {
            matches: Vec::new(),
            unmatched_features: (0..ff.len() as u32).collect(),
            unmatched_reasons: Vec::new(),
            unseen_points: Vec::new(),
            stats: MatchStats::default(),
        };
        let mut projected = Vec::new();
        for (i, m) in scene.map.iter().enumerate() {
            let pw = Vector3::new(f64::from(m[0]), f64::from(m[1]), f64::from(m[2]));
            let pc = r * pw + pose.translation;
            if let Some(px) = cam.project(&pc) {
                if pc.z > 0.1 && cam.contains_pixel(&px) {
                    projected.push(ProjectedPoint {
                        map_index: i as u32,
                        pixel_px: [px.x as f32, px.y as f32],
                        depth_m: pc.z as f32,
                        radius_px: 4.0,
                    });
                }
            }
        }
        let view = View::new(cam, pose, &ff, &none).expect("aligned features");
        (view, projected)
    }

    /// `s` seen from two cameras 0.9 m apart at height `height_m`, both looking at `target`;
    /// the multi-view test of the first against the second.
    fn two_views(
        s: &Scene,
        target: Vector3<f64>,
        height_m: f64,
        cfg: &ParallaxConfig,
    ) -> (ParallaxResult, CamFromWorld) {
        let cam = camera();
        let pose_a = look_at(Vector3::new(0.5, -2.5, height_m), target);
        let pose_b = look_at(Vector3::new(1.4, -2.3, height_m), target);
        let (a, projected) = view_of(s, &cam, pose_a);
        let (b, _) = view_of(s, &cam, pose_b);
        let r = find_objects(&s.map, None, &cam, &a, &projected, &[&b], cfg).expect("valid config");
        (r, pose_a)
    }

    fn run(with_object: bool) -> (ParallaxResult, CamFromWorld) {
        two_views(
            &scene(with_object),
            Vector3::new(0.5, 0.5, 0.0),
            2.5,
            &ParallaxConfig::default(),
        )
    }

    #[test]
    fn an_object_in_front_of_the_map_is_found_and_boxed() {
        let (r, pose) = run(true);
        assert_eq!(r.neighbours_used, 1);
        assert_eq!(r.objects.len(), 1, "{:?}", r.objects);
        let o = &r.objects[0];
        assert!(o.seeds >= 10, "{o:?}");
        // Its 3D centre is on the cube, and its box holds the cube's image.
        let c = Vector3::from(o.center_world_m);
        assert!((c - Vector3::new(0.5, 0.5, 0.2)).norm() < 0.15, "{c}");
        let cam = camera();
        let r_cw = pose.rotation_matrix();
        for corner in [
            Vector3::new(0.4, 0.4, 0.25),
            Vector3::new(0.6, 0.6, 0.25),
            Vector3::new(0.5, 0.5, 0.05),
        ] {
            let px = cam
                .project(&(r_cw * corner + pose.translation))
                .expect("in view");
            let b = o.bbox_px;
            assert!(
                px.x as f32 >= b[0]
                    && px.x as f32 <= b[2]
                    && px.y as f32 >= b[1]
                    && px.y as f32 <= b[3],
                "{px} outside {b:?}"
            );
        }
        // The ground texture triangulated onto the surface: ratios near 1.
        let on_surface = r
            .triangulated
            .iter()
            .filter(|t| (t.depth_ratio - 1.0).abs() < 0.05)
            .count();
        assert!(on_surface > 100, "{on_surface}");
    }

    /// A mapped crate (0.8 m square, 0.4 m tall, its top and sides in the map) with a new
    /// 0.3 m cube standing on it: the object's box must reach down to the crate's top, not to
    /// the ground beside the crate (lot_e's box on a crate).
    #[test]
    fn a_box_on_a_mapped_crate_stands_on_the_crate() {
        let mut s = scene(false);
        let mut rng = Lcg(11);
        for i in 0..17 {
            for j in 0..17 {
                let (x, y) = (0.1 + 0.05 * i as f32, 0.1 + 0.05 * j as f32);
                s.map.push([x, y, 0.4]);
            }
            for k in 0..8 {
                let (t, z) = (0.1 + 0.05 * i as f32, 0.05 * k as f32);
                s.map.push([t, 0.1, z]);
                s.map.push([0.1, t, z]);
            }
        }
        for _ in 0..40 {
            let (u, v) = (rng.next() * 0.3 - 0.15, rng.next() * 0.3 - 0.15);
            let p = match (rng.next() * 3.0) as u32 {
                0 => Vector3::new(0.5 + u, 0.5 + v, 0.7),
                1 => Vector3::new(0.5 + u, 0.35, 0.55 + v),
                _ => Vector3::new(0.35, 0.5 + u, 0.55 + v),
            };
            s.features.push((p, descriptor(&mut rng)));
        }
        let cam = camera();
        let (r, pose_a) = two_views(
            &s,
            Vector3::new(0.5, 0.5, 0.3),
            2.8,
            &ParallaxConfig::default(),
        );
        assert_eq!(r.objects.len(), 1, "{:?}", r.objects);
        let o = &r.objects[0];
        assert!((o.support_height_m - 0.4).abs() < 0.03, "{o:?}");
        assert_eq!(o.seed_points_world_m.len(), o.seeds);
        assert!((o.size_m[2] - 0.3).abs() < 0.06, "{o:?}");
        // The box's bottom edge is the cube's foot on the crate, well above the ground's.
        let r_cw = pose_a.rotation_matrix();
        let foot = cam
            .project(&(r_cw * Vector3::new(0.35, 0.35, 0.4) + pose_a.translation))
            .expect("in view");
        let ground = cam
            .project(&(r_cw * Vector3::new(0.35, 0.35, 0.0) + pose_a.translation))
            .expect("in view");
        assert!(
            (o.bbox_px[3] - foot.y as f32).abs() < 15.0 && (o.bbox_px[3] as f64) < ground.y - 30.0,
            "bottom {} foot {} ground {}",
            o.bbox_px[3],
            foot.y,
            ground.y
        );
    }

    /// Features along a vertical line in front of the ground (what an occluding edge gives
    /// when its silhouette features triangulate in front of it) cluster in 3D but are a line,
    /// not an object; the same features spread over a surface are one.
    #[test]
    fn seeds_along_a_line_are_not_an_object() {
        let mut rng = Lcg(5);
        let run = |width_m: f64, rng: &mut Lcg, cfg: &ParallaxConfig| {
            let mut s = scene(false);
            for k in 0..30 {
                let z = 0.05 + 0.45 * f64::from(k) / 29.0;
                let x = 0.5 + width_m * (rng.next() - 0.5);
                s.features.push((Vector3::new(x, 0.5, z), descriptor(rng)));
            }
            two_views(&s, Vector3::new(0.5, 0.5, 0.0), 2.5, cfg).0
        };
        let cfg = ParallaxConfig::default();
        // 1 cm of scatter across the line, as triangulation gives.
        let line = run(0.01, &mut rng, &cfg);
        assert!(
            line.triangulated.iter().filter(|t| t.seed).count() >= 20,
            "the line's features are seeds"
        );
        assert!(line.objects.is_empty(), "{:?}", line.objects);
        let no_width_test = ParallaxConfig {
            min_cluster_width_m: 0.0,
            ..ParallaxConfig::default()
        };
        let mut rng = Lcg(5);
        let line = run(0.01, &mut rng, &no_width_test);
        assert_eq!(
            line.objects.len(),
            1,
            "without the test the line is an object"
        );
        let panel = run(0.3, &mut rng, &cfg);
        assert_eq!(panel.objects.len(), 1, "{:?}", panel.objects);
    }

    #[test]
    fn unmatched_features_on_the_mapped_surface_are_not_objects() {
        let (r, _) = run(false);
        assert!(r.triangulated.len() > 100);
        assert!(r.objects.is_empty(), "{:?}", r.objects);
    }

    #[test]
    fn a_neighbour_without_baseline_is_not_used() {
        let cam = camera();
        let s = scene(true);
        let pose = look_at(Vector3::new(0.5, -2.5, 2.5), Vector3::new(0.5, 0.5, 0.0));
        let (a, projected) = view_of(&s, &cam, pose);
        let r = find_objects(
            &s.map,
            None,
            &cam,
            &a,
            &projected,
            &[&a],
            &ParallaxConfig::default(),
        )
        .expect("valid config");
        assert_eq!(r.neighbours_used, 0);
        assert!(r.objects.is_empty() && r.triangulated.is_empty());
    }

    #[test]
    fn config_ranges_are_checked() {
        assert!(ParallaxConfig::default().validate().is_ok());
        let bad = ParallaxConfig {
            front_ratio_max: 0.2,
            ..ParallaxConfig::default()
        };
        assert!(bad.validate().is_err());
        let bad = ParallaxConfig {
            cluster_min_points: 0,
            ..ParallaxConfig::default()
        };
        assert!(bad.validate().is_err());
    }
}
