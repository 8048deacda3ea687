//! The spatial index: a voxel grid whose non-empty voxels are stored sorted by Morton code,
//! read as an implicit octree, and the view frustum that queries it.

use std::ops::Range;

use mapdelta_geom::camera::Camera;
use mapdelta_geom::pose::{Camera as CameraFrame, Pose, World};
use nalgebra::{UnitQuaternion, Vector2, Vector3};

use crate::error::MapError;
use crate::format::{morton_decode, VoxelEntry, MAX_GRID_DIM};

/// The voxel grid of a map (see [`crate::format::GridRecord`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    /// ENU position of the grid's minimum corner, metres.
    pub origin_enu_m: [f64; 3],
    /// Edge length of a voxel, metres.
    pub voxel_size_m: f64,
    /// Number of voxels along East, North, Up.
    pub dims: [u32; 3],
}

impl Grid {
    /// The voxel holding a stored (f32) position, or `None` if it lies outside the grid or is
    /// not finite. The writer assigns points with this same function.
    pub fn voxel_of(&self, p_enu_m: &[f32; 3]) -> Option<[u32; 3]> {
        let mut key = [0u32; 3];
        for axis in 0..3 {
            let t = (f64::from(p_enu_m[axis]) - self.origin_enu_m[axis]) / self.voxel_size_m;
            if !(t >= 0.0 && t < f64::from(self.dims[axis])) {
                return None;
            }
            key[axis] = t.floor() as u32;
        }
        Some(key)
    }

    /// Axis-aligned box of the voxel cells `base .. base + size` (clipped to the grid), ENU
    /// metres, padded by a small margin that covers floating-point rounding of `voxel_of`.
    pub fn cell_box_enu_m(&self, base: [u32; 3], size: u32) -> ([f64; 3], [f64; 3]) {
        let mut lo = [0.0; 3];
        let mut hi = [0.0; 3];
        for axis in 0..3 {
            let b = u64::from(base[axis]);
            let e = (b + u64::from(size)).min(u64::from(self.dims[axis]));
            let o = self.origin_enu_m[axis];
            let a = o + b as f64 * self.voxel_size_m;
            let z = o + e as f64 * self.voxel_size_m;
            let pad = 1e-6 + 1e-9 * (a.abs() + z.abs());
            lo[axis] = a - pad;
            hi[axis] = z + pad;
        }
        (lo, hi)
    }

    /// Octree depth whose root cell covers the whole grid: the smallest `l` with
    /// `2^l >= max(dims)`.
    pub fn root_level(&self) -> u32 {
        let m = self
            .dims
            .iter()
            .copied()
            .max()
            .unwrap_or(1)
            .clamp(1, MAX_GRID_DIM);
        m.next_power_of_two().trailing_zeros()
    }
}

/// Where an axis-aligned box lies relative to a frustum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoxClass {
    /// Entirely outside at least one plane.
    Outside,
    /// May cross the frustum boundary.
    Intersecting,
    /// Entirely inside every plane.
    Inside,
}

/// A plane `normal . x + offset = 0` in ENU; `normal` is unit length and points into the
/// frustum.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    /// Unit normal, pointing inside, ENU.
    pub normal_enu: Vector3<f64>,
    /// Signed offset, metres.
    pub offset_m: f64,
}

impl Plane {
    /// Signed distance of a point to the plane, metres (positive inside).
    pub fn distance_m(&self, p_enu_m: &Vector3<f64>) -> f64 {
        self.normal_enu.dot(p_enu_m) + self.offset_m
    }
}

/// A convex view volume in the map's ENU frame: four side planes through the camera centre,
/// a near and a far plane.
#[derive(Debug, Clone, PartialEq)]
pub struct Frustum {
    planes: [Plane; 6],
}

/// Samples per image edge when tracing the image boundary through the lens model.
const EDGE_SAMPLES: usize = 64;
/// Relative widening of the traced tangent bounds, covering the curve between samples.
const TAN_BOUND_MARGIN: f64 = 0.01;

impl Frustum {
    /// The frustum of a camera with intrinsics `camera` at pose `cam_from_world` (world = the
    /// map's ENU frame), between `near_m` and `far_m` along the optical axis.
    ///
    /// The image boundary is traced through the lens model (unprojecting points along every
    /// edge) and enclosed in a rectangular pyramid, widened by 1 %, so distorted images are
    /// covered. Fails if a boundary pixel cannot be unprojected (e.g. a fisheye wider than
    /// 180 degrees) or the distances are not `0 < near_m < far_m`.
    pub fn new(
        camera: &Camera,
        cam_from_world: &Pose<CameraFrame, World>,
        near_m: f64,
        far_m: f64,
    ) -> Result<Self, MapError> {
        let w = f64::from(camera.width_px());
        let h = f64::from(camera.height_px());
        let mut tx = [f64::INFINITY, f64::NEG_INFINITY];
        let mut ty = [f64::INFINITY, f64::NEG_INFINITY];
        for i in 0..=EDGE_SAMPLES {
            let f = i as f64 / EDGE_SAMPLES as f64;
            for px in [
                Vector2::new(f * w, 0.0),
                Vector2::new(f * w, h),
                Vector2::new(0.0, f * h),
                Vector2::new(w, f * h),
            ] {
                let ray = camera
                    .unproject(&px)
                    .filter(|r| r.x.is_finite() && r.y.is_finite())
                    .ok_or_else(|| MapError::InvalidFrustum {
                        message: format!(
                            "boundary pixel ({:.1}, {:.1}) of the {}x{} image cannot be unprojected",
                            px.x,
                            px.y,
                            camera.width_px(),
                            camera.height_px()
                        ),
                    })?;
                tx = [tx[0].min(ray.x), tx[1].max(ray.x)];
                ty = [ty[0].min(ray.y), ty[1].max(ray.y)];
            }
        }
        let mx = (tx[1] - tx[0]) * TAN_BOUND_MARGIN;
        let my = (ty[1] - ty[0]) * TAN_BOUND_MARGIN;
        Self::from_tan_bounds(
            &cam_from_world.rotation,
            &cam_from_world.translation,
            [tx[0] - mx, tx[1] + mx],
            [ty[0] - my, ty[1] + my],
            near_m,
            far_m,
        )
    }

    /// A frustum from the camera pose (`x_cam = rot_cam_from_world * x_world +
    /// t_cam_from_world_m`) and the tangents of its half-angles: a point is inside when
    /// `tan_x[0] <= x/z <= tan_x[1]`, `tan_y[0] <= y/z <= tan_y[1]` and `near_m <= z <= far_m`
    /// in the camera frame (x right, y down, z forward).
    pub fn from_tan_bounds(
        rot_cam_from_world: &UnitQuaternion<f64>,
        t_cam_from_world_m: &Vector3<f64>,
        tan_x: [f64; 2],
        tan_y: [f64; 2],
        near_m: f64,
        far_m: f64,
    ) -> Result<Self, MapError> {
        let finite = tan_x.iter().chain(tan_y.iter()).all(|v| v.is_finite())
            && t_cam_from_world_m.iter().all(|v| v.is_finite())
            && rot_cam_from_world.coords.iter().all(|v| v.is_finite());
        if !finite {
            return Err(MapError::InvalidFrustum {
                message: "non-finite pose or bounds".to_string(),
            });
        }
        if !(tan_x[0] < tan_x[1] && tan_y[0] < tan_y[1]) {
            return Err(MapError::InvalidFrustum {
                message: format!("empty tangent bounds x {tan_x:?}, y {tan_y:?}"),
            });
        }
        if !(near_m.is_finite() && far_m.is_finite() && near_m > 0.0 && near_m < far_m) {
            return Err(MapError::InvalidFrustum {
                message: format!("need 0 < near < far, got near {near_m} m, far {far_m} m"),
            });
        }
        // Planes in the camera frame: n . x_cam + d >= 0 inside.
        let cam_planes = [
            (Vector3::new(1.0, 0.0, -tan_x[0]), 0.0),
            (Vector3::new(-1.0, 0.0, tan_x[1]), 0.0),
            (Vector3::new(0.0, 1.0, -tan_y[0]), 0.0),
            (Vector3::new(0.0, -1.0, tan_y[1]), 0.0),
            (Vector3::new(0.0, 0.0, 1.0), -near_m),
            (Vector3::new(0.0, 0.0, -1.0), far_m),
        ];
        // n . (R x_w + t) + d = (R^T n) . x_w + (n . t + d)
        let rot_world_from_cam = rot_cam_from_world.inverse();
        let planes = cam_planes.map(|(n, d): (Vector3<f64>, f64)| {
            let norm = n.norm();
            let n_world = rot_world_from_cam * (n / norm);
            Plane {
                normal_enu: n_world,
                offset_m: (n.dot(t_cam_from_world_m) + d) / norm,
            }
        });
        Ok(Self { planes })
    }

    /// The six planes (left, right, top, bottom, near, far).
    pub fn planes(&self) -> &[Plane; 6] {
        &self.planes
    }

    /// The frustum with every plane moved outwards by `margin_m` (e.g. to cover pose
    /// uncertainty). A negative margin shrinks it.
    pub fn expanded(&self, margin_m: f64) -> Self {
        let mut planes = self.planes;
        for p in &mut planes {
            p.offset_m += margin_m;
        }
        Self { planes }
    }

    /// Whether an ENU point is inside (or on) every plane.
    pub fn contains_point_enu(&self, p_enu_m: &Vector3<f64>) -> bool {
        self.planes.iter().all(|pl| pl.distance_m(p_enu_m) >= 0.0)
    }

    /// Classifies an axis-aligned box (conservative: `Outside` only when the box is certainly
    /// outside one plane).
    pub fn classify_box(&self, lo: &[f64; 3], hi: &[f64; 3]) -> BoxClass {
        let mut inside = true;
        for pl in &self.planes {
            let n = &pl.normal_enu;
            // Corner furthest along the normal (p) and the opposite one (q).
            let mut p = Vector3::zeros();
            let mut q = Vector3::zeros();
            for axis in 0..3 {
                if n[axis] >= 0.0 {
                    p[axis] = hi[axis];
                    q[axis] = lo[axis];
                } else {
                    p[axis] = lo[axis];
                    q[axis] = hi[axis];
                }
            }
            if pl.distance_m(&p) < 0.0 {
                return BoxClass::Outside;
            }
            if pl.distance_m(&q) < 0.0 {
                inside = false;
            }
        }
        if inside {
            BoxClass::Inside
        } else {
            BoxClass::Intersecting
        }
    }
}

/// One octree cell to visit: the Morton codes `code .. code + 8^level` and the voxel table
/// entries `lo .. hi` that fall in it.
#[derive(Debug, Clone, Copy)]
struct Node {
    level: u32,
    code: u64,
    lo: usize,
    hi: usize,
}

/// Iterator over the point ranges of the voxels a frustum may see (see
/// [`crate::Map::query_frustum`]).
#[derive(Debug)]
pub struct FrustumQuery<'a> {
    voxels: &'a [VoxelEntry],
    grid: Grid,
    frustum: Frustum,
    point_count: u64,
    stack: Vec<Node>,
    pending: Option<Range<u32>>,
    cells_visited: usize,
}

impl<'a> FrustumQuery<'a> {
    /// Starts a query over a voxel table.
    pub fn new(voxels: &'a [VoxelEntry], grid: Grid, frustum: Frustum, point_count: u64) -> Self {
        let mut stack = Vec::with_capacity(64);
        if !voxels.is_empty() {
            stack.push(Node {
                level: grid.root_level(),
                code: 0,
                lo: 0,
                hi: voxels.len(),
            });
        }
        Self {
            voxels,
            grid,
            frustum,
            point_count,
            stack,
            pending: None,
            cells_visited: 0,
        }
    }

    /// Number of octree cells tested so far (for benchmarks and tests of the culling).
    pub fn cells_visited(&self) -> usize {
        self.cells_visited
    }

    /// Point range of voxel table entries `lo .. hi`, clamped to the point count.
    fn points_of(&self, lo: usize, hi: usize) -> Option<Range<u32>> {
        let first = self.voxels.get(lo)?;
        let last = self.voxels.get(hi.checked_sub(1)?)?;
        let n = self.point_count;
        let start = u64::from(first.first_point).min(n);
        let end = (u64::from(last.first_point) + u64::from(last.point_count)).min(n);
        // Both are <= point_count <= u32::MAX.
        (start < end).then_some(start as u32..end as u32)
    }

    /// Tests one cell; returns a range to emit or pushes its children.
    fn visit(&mut self, node: Node) -> Option<Range<u32>> {
        if node.lo >= node.hi {
            return None;
        }
        self.cells_visited += 1;
        if node.hi - node.lo == 1 {
            // A single voxel left: test its own (smaller) box.
            let v = self.voxels.get(node.lo)?;
            let (lo, hi) = self.grid.cell_box_enu_m(morton_decode(v.morton), 1);
            return match self.frustum.classify_box(&lo, &hi) {
                BoxClass::Outside => None,
                _ => self.points_of(node.lo, node.hi),
            };
        }
        let size = 1u32 << node.level.min(21);
        let (lo, hi) = self.grid.cell_box_enu_m(morton_decode(node.code), size);
        match self.frustum.classify_box(&lo, &hi) {
            BoxClass::Outside => None,
            BoxClass::Inside => self.points_of(node.lo, node.hi),
            BoxClass::Intersecting if node.level == 0 => self.points_of(node.lo, node.hi),
            BoxClass::Intersecting => {
                let child_level = node.level - 1;
                let span = 1u64 << (3 * child_level);
                let slice = self.voxels.get(node.lo..node.hi).unwrap_or(&[]);
                let mut bounds = [node.hi; 9];
                bounds[0] = node.lo;
                for c in 1..8u64 {
                    let limit = node.code + c * span;
                    let b = node.lo + slice.partition_point(|v| v.morton < limit);
                    // Monotone even for a hostile (unsorted) table, so children partition the
                    // parent's entries and the work stays O(entries x depth).
                    bounds[c as usize] = b.clamp(bounds[c as usize - 1], node.hi);
                }
                for c in (0..8u64).rev() {
                    let (lo, hi) = (bounds[c as usize], bounds[c as usize + 1]);
                    if lo < hi {
                        self.stack.push(Node {
                            level: child_level,
                            code: node.code + c * span,
                            lo,
                            hi,
                        });
                    }
                }
                None
            }
        }
    }
}

impl Iterator for FrustumQuery<'_> {
    type Item = Range<u32>;

    fn next(&mut self) -> Option<Range<u32>> {
        loop {
            let Some(node) = self.stack.pop() else {
                return self.pending.take();
            };
            if let Some(r) = self.visit(node) {
                match &mut self.pending {
                    Some(p) if p.end == r.start => p.end = r.end,
                    Some(_) => return self.pending.replace(r),
                    None => self.pending = Some(r),
                }
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn look_down_frustum() -> Frustum {
        // Camera at (0, 0, 10) looking down -z (ENU): camera z = -world z, x = world x,
        // y = -world y. R_cam_from_world = diag(1, -1, -1): a rotation of pi about x.
        let r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let c = Vector3::new(0.0, 0.0, 10.0);
        let t = -(r * c);
        Frustum::from_tan_bounds(&r, &t, [-0.5, 0.5], [-0.5, 0.5], 1.0, 20.0).unwrap()
    }

    #[test]
    fn frustum_contains_what_the_camera_sees() {
        let f = look_down_frustum();
        assert!(f.contains_point_enu(&Vector3::new(0.0, 0.0, 0.0)));
        assert!(f.contains_point_enu(&Vector3::new(4.9, -4.9, 0.0)));
        assert!(!f.contains_point_enu(&Vector3::new(5.1, 0.0, 0.0)));
        assert!(
            !f.contains_point_enu(&Vector3::new(0.0, 0.0, 9.5)),
            "nearer than near"
        );
        assert!(
            !f.contains_point_enu(&Vector3::new(0.0, 0.0, 11.0)),
            "behind"
        );
        assert!(
            !f.contains_point_enu(&Vector3::new(0.0, 0.0, -10.5)),
            "beyond far"
        );
        assert!(f
            .expanded(0.2)
            .contains_point_enu(&Vector3::new(5.05, 0.0, 0.0)));
    }

    #[test]
    fn box_classification() {
        let f = look_down_frustum();
        assert_eq!(
            f.classify_box(&[-1.0, -1.0, -1.0], &[1.0, 1.0, 1.0]),
            BoxClass::Inside
        );
        assert_eq!(
            f.classify_box(&[4.0, -1.0, -1.0], &[6.0, 1.0, 1.0]),
            BoxClass::Intersecting
        );
        assert_eq!(
            f.classify_box(&[20.0, 20.0, 0.0], &[21.0, 21.0, 1.0]),
            BoxClass::Outside
        );
        assert_eq!(
            f.classify_box(&[-1.0, -1.0, 12.0], &[1.0, 1.0, 13.0]),
            BoxClass::Outside
        );
    }

    #[test]
    fn rejects_bad_bounds() {
        let r = UnitQuaternion::identity();
        let t = Vector3::zeros();
        assert!(Frustum::from_tan_bounds(&r, &t, [0.5, -0.5], [-0.5, 0.5], 1.0, 2.0).is_err());
        assert!(Frustum::from_tan_bounds(&r, &t, [-0.5, 0.5], [-0.5, 0.5], 0.0, 2.0).is_err());
        assert!(Frustum::from_tan_bounds(&r, &t, [-0.5, 0.5], [-0.5, 0.5], 3.0, 2.0).is_err());
        assert!(Frustum::from_tan_bounds(&r, &t, [f64::NAN, 0.5], [-0.5, 0.5], 1.0, 2.0).is_err());
    }

    #[test]
    fn grid_voxel_of_and_boxes_agree() {
        let g = Grid {
            origin_enu_m: [-3.0, 2.0, 0.5],
            voxel_size_m: 0.25,
            dims: [40, 10, 3],
        };
        assert_eq!(g.voxel_of(&[-3.0, 2.0, 0.5]), Some([0, 0, 0]));
        assert_eq!(g.voxel_of(&[-2.76, 2.26, 0.76]), Some([0, 1, 1]));
        assert_eq!(
            g.voxel_of(&[7.0, 2.0, 0.5]),
            None,
            "x = 10 m is past 40 voxels"
        );
        assert_eq!(g.voxel_of(&[f32::NAN, 2.0, 0.5]), None);
        assert_eq!(g.root_level(), 6);
        let (lo, hi) = g.cell_box_enu_m([1, 2, 0], 1);
        assert!((lo[0] + 2.75).abs() < 1e-5 && (hi[0] + 2.5).abs() < 1e-5);
        assert!((lo[1] - 2.5).abs() < 1e-5 && (hi[1] - 2.75).abs() < 1e-5);
        let (_, hi) = g.cell_box_enu_m([0, 0, 0], 64);
        assert!(
            (hi[2] - 1.25).abs() < 1e-5,
            "clipped to the grid's 3 voxels"
        );
    }
}
