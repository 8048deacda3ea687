//! Projection of the map into a frame (the "virtual photo") with per-point search radii.
//!
//! The search radius comes from the pose uncertainty, propagated to each point's pixel through
//! the projection Jacobian (`docs/detect.md` derives it):
//!
//! * Pose perturbation, in the camera frame: `p_cam' = Exp(ω) p_cam + δt`, parameters
//!   `ξ = (δt, ω)` with a 6x6 covariance [`PoseCovariance`]. From a [`PoseUncertainty`]
//!   (camera-centre σ per ENU axis, isotropic attitude σ): `δt = -R_cam_from_world δC`, so
//!   `Σ_δt = R diag(σ²) Rᵀ`, and `Σ_ω = σ_att² I` (isotropic, hence the same in any frame).
//! * `∂p_cam/∂ξ = [I₃ | -[p_cam]×]`, `∂pixel/∂p_cam = J` (camera model, 2x3), so
//!   `Σ_pixel = J [I | -[p]×] Σ_ξ [I | -[p]×]ᵀ Jᵀ + σ_kp² I₂` (σ_kp: keypoint localisation noise).
//! * `radius = k · sqrt(λ_max(Σ_pixel))` (k = 3 by default: a 2D Gaussian lies inside the
//!   circle of 3 σ_max with probability >= 98.9 %), floored by `min_radius_px`, clamped by
//!   `max_radius_px`.

use mapdelta_geom::camera::Camera;
use mapdelta_map::{Frustum, Map};
use nalgebra::{Matrix2, Matrix2x3, Matrix3, Matrix3x6, Matrix6, Rotation3, Vector2, Vector3};

use crate::error::DetectError;
use crate::refine::CamFromWorld;
pub use mapdelta_types::PoseUncertainty;

/// A map point as the frame should see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProjectedPoint {
    /// Index of the map point (into the map's arrays).
    pub map_index: u32,
    /// Expected pixel position (COLMAP convention).
    pub pixel_px: [f32; 2],
    /// Depth along the optical axis (camera z), metres.
    pub depth_m: f32,
    /// Search radius around `pixel_px`, pixels. NaN when no radius was computed (outside the
    /// windows of [`project_map_in_windows`]): matching then never pairs the point.
    pub radius_px: f32,
}

/// Full 6x6 covariance of a pose perturbation `ξ = (δt, ω)` in the camera frame:
/// `p_cam' = Exp(ω) p_cam + δt` (metres, radians). Rows/cols 0..3 are δt, 3..6 are ω.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseCovariance {
    /// The covariance matrix (symmetric positive semi-definite).
    pub cov: Matrix6<f64>,
}

impl PoseCovariance {
    /// Converts a navigation uncertainty, given the rotation camera <- world of the pose.
    pub fn from_uncertainty(
        unc: &PoseUncertainty,
        rot_cam_from_world: &Rotation3<f64>,
    ) -> Result<PoseCovariance, DetectError> {
        let s = unc.sigma_position_enu_m;
        if !(s.iter().all(|v| v.is_finite() && *v >= 0.0)
            && unc.sigma_attitude_rad.is_finite()
            && unc.sigma_attitude_rad >= 0.0)
        {
            return Err(DetectError::InvalidConfig {
                field: "PoseUncertainty",
                value: format!("{unc:?}"),
                reason: "sigmas must be finite and >= 0",
            });
        }
        let r = rot_cam_from_world.matrix();
        let sigma_c = Matrix3::from_diagonal(&Vector3::new(s[0] * s[0], s[1] * s[1], s[2] * s[2]));
        let sigma_t = r * sigma_c * r.transpose();
        let mut cov = Matrix6::zeros();
        cov.fixed_view_mut::<3, 3>(0, 0).copy_from(&sigma_t);
        let va = unc.sigma_attitude_rad * unc.sigma_attitude_rad;
        cov.fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(Matrix3::identity() * va));
        Ok(PoseCovariance { cov })
    }
}

/// `[v]×`, the cross-product matrix.
pub(crate) fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// 2x2 pixel covariance of a point at `point_in_cam` (camera frame, metres) whose projection
/// Jacobian is `j_pixel_from_cam`, under pose covariance `cov`, plus keypoint noise.
pub fn pixel_covariance(
    point_in_cam: &Vector3<f64>,
    j_pixel_from_cam: &Matrix2x3<f64>,
    cov: &PoseCovariance,
    keypoint_sigma_px: f64,
) -> Matrix2<f64> {
    let mut a = Matrix3x6::zeros();
    a.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&Matrix3::identity());
    a.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(-skew(point_in_cam)));
    let j = j_pixel_from_cam * a; // 2x6: d pixel / d ξ
    j * cov.cov * j.transpose() + Matrix2::identity() * (keypoint_sigma_px * keypoint_sigma_px)
}

/// [`pixel_covariance`] from the 3x3 blocks of the pose covariance (`Σtt`, `Σtω`, `Σωω`):
/// `Σ_pc = Σtt - Σtω[p]×ᵀ - [p]×Σωt + [p]×Σωω[p]×ᵀ`. The form the projection used until
/// [`RadiusRule`]'s factored product replaced it; tests compare the two.
#[cfg(test)]
fn pixel_covariance_blocks(
    pc: &Vector3<f64>,
    jac: &Matrix2x3<f64>,
    cov: &PoseCovariance,
    kp_var: f64,
) -> Matrix2<f64> {
    let s_tt: Matrix3<f64> = cov.cov.fixed_view::<3, 3>(0, 0).into_owned();
    let s_tw: Matrix3<f64> = cov.cov.fixed_view::<3, 3>(0, 3).into_owned();
    let s_ww: Matrix3<f64> = cov.cov.fixed_view::<3, 3>(3, 3).into_owned();
    let sk = skew(pc);
    let s_pc = s_tt - s_tw * sk.transpose() - sk * s_tw.transpose() + sk * s_ww * sk.transpose();
    jac * s_pc * jac.transpose() + Matrix2::identity() * kp_var
}

/// The search radius of a point from its camera-frame position and projection Jacobian.
struct RadiusRule {
    mode: RadiusMode,
    kp_var: f64,
    /// How [`RadiusRule::pixel_covariance`] reduces the pose covariance.
    factor: CovFactor,
}

/// The pose covariance as [`RadiusRule::pixel_covariance`] uses it, symmetrised as the block
/// formula reads it (`Σtt`, `Σtω`, `Σtωᵀ`, `Σωω`), in the order `(t, ω)`.
#[derive(Debug, Clone, Copy)]
enum CovFactor {
    /// Row-major lower Cholesky factor `L` (`Σ = L Lᵀ`) of a positive-definite covariance:
    /// `J Σ Jᵀ = (Lᵀ Bᵀ)ᵀ (Lᵀ Bᵀ)`, 2 x 21 products for `Lᵀ Bᵀ`; and `L` in single precision,
    /// as [`CholeskyLanes`] uses it.
    Cholesky {
        l: [[f64; 6]; 6],
        l32: [[f32; 6]; 6],
    },
    /// The symmetrised matrix itself (semi-definite, indefinite or not finite).
    Full([[f64; 6]; 6]),
}

impl RadiusRule {
    fn new(mode: &RadiusMode, cov: &PoseCovariance) -> RadiusRule {
        let s_tt: Matrix3<f64> = cov.cov.fixed_view::<3, 3>(0, 0).into_owned();
        let s_tw: Matrix3<f64> = cov.cov.fixed_view::<3, 3>(0, 3).into_owned();
        let s_ww: Matrix3<f64> = cov.cov.fixed_view::<3, 3>(3, 3).into_owned();
        let kp_var = mode.keypoint_sigma_px().powi(2);
        let mut sym = Matrix6::zeros();
        sym.fixed_view_mut::<3, 3>(0, 0).copy_from(&s_tt);
        sym.fixed_view_mut::<3, 3>(0, 3).copy_from(&s_tw);
        sym.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&s_tw.transpose());
        sym.fixed_view_mut::<3, 3>(3, 3).copy_from(&s_ww);
        let rows = |m: &Matrix6<f64>| -> [[f64; 6]; 6] {
            std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
        };
        // Symmetrise Σtt and Σωω too (the block formula's products are symmetric in them only
        // up to rounding; Cholesky reads the lower triangle).
        let sym = (sym + sym.transpose()) * 0.5;
        let factor = match sym.cholesky() {
            Some(ch) if sym.iter().all(|v| v.is_finite()) => {
                let l = rows(&ch.l());
                let l32 = std::array::from_fn(|i| std::array::from_fn(|j| l[i][j] as f32));
                CovFactor::Cholesky { l, l32 }
            }
            _ => CovFactor::Full(rows(&sym)),
        };
        RadiusRule {
            mode: *mode,
            kp_var,
            factor,
        }
    }

    /// The 2x2 pixel covariance `J A Σ Aᵀ Jᵀ + σ_kp² I` with `A = [I, -[p]×]` (the block
    /// formula `Σ_pc = Σtt - Σtω[p]×ᵀ - [p]×Σωt + [p]×Σωω[p]×ᵀ`, equal up to rounding), in
    /// about half its operations: the rows of `J A` are `(j_a, p × j_a)`, and with a Cholesky factor the
    /// product is three dot products of `Lᵀ (J A)ᵀ`'s columns.
    #[inline]
    fn pixel_covariance(&self, pc: &Vector3<f64>, jac: &Matrix2x3<f64>) -> Matrix2<f64> {
        let (b0, b1) = (pose_jacobian_row(pc, jac, 0), pose_jacobian_row(pc, jac, 1));
        let (c00, c01, c11) = match &self.factor {
            CovFactor::Cholesky { l, .. } => {
                // w_a = Lᵀ b_a: w_a[k] = sum over i >= k of L[i][k] b_a[i].
                let mut w0 = [0.0; 6];
                let mut w1 = [0.0; 6];
                for k in 0..6 {
                    let (mut s0, mut s1) = (0.0, 0.0);
                    for i in k..6 {
                        s0 += l[i][k] * b0[i];
                        s1 += l[i][k] * b1[i];
                    }
                    w0[k] = s0;
                    w1[k] = s1;
                }
                (dot6(&w0, &w0), dot6(&w0, &w1), dot6(&w1, &w1))
            }
            CovFactor::Full(m) => {
                // t_a = Σ b_a, then b_a · t_b.
                let mut t0 = [0.0; 6];
                let mut t1 = [0.0; 6];
                for (i, mi) in m.iter().enumerate() {
                    let (mut s0, mut s1) = (0.0, 0.0);
                    for (&mij, (&x0, &x1)) in mi.iter().zip(b0.iter().zip(&b1)) {
                        s0 += mij * x0;
                        s1 += mij * x1;
                    }
                    t0[i] = s0;
                    t1[i] = s1;
                }
                (dot6(&b0, &t0), dot6(&b0, &t1), dot6(&b1, &t1))
            }
        };
        Matrix2::new(c00 + self.kp_var, c01, c01, c11 + self.kp_var)
    }

    /// The radius of one point: [`CholeskyLanes`] (single precision) for a Cholesky rule, else
    /// `mode.radius_px(|| pixel covariance)`.
    #[inline]
    fn radius_px(&self, pc: &Vector3<f64>, jac: &Matrix2x3<f64>) -> f32 {
        if let Some(lanes) = self.lanes() {
            let pcs = [[pc.x], [pc.y], [pc.z]];
            let jacs = [
                [jac[(0, 0)]],
                [jac[(0, 1)]],
                [jac[(0, 2)]],
                [jac[(1, 0)]],
                [jac[(1, 1)]],
                [jac[(1, 2)]],
            ];
            let [r] = lanes.radii::<1>(&pcs, &jacs);
            return r;
        }
        self.mode.radius_px(|| self.pixel_covariance(pc, jac))
    }

    /// The radius rule as [`CholeskyLanes`], when it is a covariance rule with a Cholesky
    /// factor (the common case); `None` otherwise.
    #[inline]
    fn lanes(&self) -> Option<CholeskyLanes<'_>> {
        match (&self.factor, self.mode) {
            (
                CovFactor::Cholesky { l32, .. },
                RadiusMode::FromCovariance {
                    sigma_factor,
                    min_radius_px,
                    max_radius_px,
                    ..
                },
            ) => Some(CholeskyLanes {
                l: l32,
                kp_var: self.kp_var as f32,
                sigma_factor: sigma_factor as f32,
                min_radius_px: min_radius_px as f32,
                max_radius_px: max_radius_px as f32,
            }),
            _ => None,
        }
    }
}

/// Row `a` (0: x, 1: y) of a pixel's Jacobian with respect to the pose perturbation
/// `ξ = (δt, ω)` of a point at `pc` (camera frame) whose projection Jacobian is `jac`: the row
/// of `J [I | -[p]×]`, `(j_a, p × j_a)` (`-j_aᵀ[p]× = (p × j_a)ᵀ`).
#[inline]
pub(crate) fn pose_jacobian_row(pc: &Vector3<f64>, jac: &Matrix2x3<f64>, a: usize) -> [f64; 6] {
    let (jx, jy, jz) = (jac[(a, 0)], jac[(a, 1)], jac[(a, 2)]);
    [
        jx,
        jy,
        jz,
        pc.y * jz - pc.z * jy,
        pc.z * jx - pc.x * jz,
        pc.x * jy - pc.y * jx,
    ]
}

/// `a · b`, summed in index order.
#[inline]
fn dot6(a: &[f64; 6], b: &[f64; 6]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The full radius computation for a Cholesky-factored covariance, in single precision,
/// written for `N` points at once ("lanes"): the pixel covariance `B L Lᵀ Bᵀ + σ_kp² I`
/// (rows `b_a` of `B`, `w_a = Lᵀ b_a` summed from `i = k` up, three dot products summed over
/// `k`), its largest eigenvalue, the square root and the clamp, every lane performing the
/// same operations in the same order, so any `N` gives the same bits; with `N = 8` inside an
/// AVX2 function the compiler turns the lane loops into 8-wide vector instructions (IEEE
/// multiply, add, subtract and square root, never fused). Single precision keeps the radius
/// to ~1e-6 of the double-precision formula ([`RadiusRule::pixel_covariance`]; the tests
/// compare them), far finer than a search circle needs, at twice the lanes.
struct CholeskyLanes<'a> {
    l: &'a [[f32; 6]; 6],
    kp_var: f32,
    sigma_factor: f32,
    min_radius_px: f32,
    max_radius_px: f32,
}

impl CholeskyLanes<'_> {
    /// The radii of `N` points from their camera-frame positions `pc[axis][lane]` and
    /// projection Jacobians `jac[entry][lane]` (row-major, as `ProjectedLanes::jacobian` holds them).
    #[inline(always)]
    fn radii<const N: usize>(&self, pc: &[[f64; N]; 3], jac: &[[f64; N]; 6]) -> [f32; N] {
        let mut b0 = [[0.0f32; N]; 6];
        let mut b1 = [[0.0f32; N]; 6];
        for n in 0..N {
            let (px, py, pz) = (pc[0][n] as f32, pc[1][n] as f32, pc[2][n] as f32);
            for (a, b) in [(0usize, &mut b0), (3, &mut b1)] {
                let (jx, jy, jz) = (jac[a][n] as f32, jac[a + 1][n] as f32, jac[a + 2][n] as f32);
                b[0][n] = jx;
                b[1][n] = jy;
                b[2][n] = jz;
                b[3][n] = py * jz - pz * jy;
                b[4][n] = pz * jx - px * jz;
                b[5][n] = px * jy - py * jx;
            }
        }
        let mut c00 = [0.0f32; N];
        let mut c01 = [0.0f32; N];
        let mut c11 = [0.0f32; N];
        for k in 0..6 {
            let mut w0 = [0.0f32; N];
            let mut w1 = [0.0f32; N];
            for i in k..6 {
                let lik = self.l[i][k];
                for n in 0..N {
                    w0[n] += lik * b0[i][n];
                    w1[n] += lik * b1[i][n];
                }
            }
            for n in 0..N {
                c00[n] += w0[n] * w0[n];
                c01[n] += w0[n] * w1[n];
                c11[n] += w1[n] * w1[n];
            }
        }
        let mut out = [0.0f32; N];
        for n in 0..N {
            // The 2x2 matrix's largest eigenvalue (as `largest_eigenvalue_sym2`), then
            // `RadiusMode::radius_px`'s root, fallback and clamp.
            let a = c00[n] + self.kp_var;
            let d = c11[n] + self.kp_var;
            let b = c01[n];
            let half_tr = 0.5 * (a + d);
            let half_diff = 0.5 * (a - d);
            let lambda = half_tr + (half_diff * half_diff + b * b).sqrt();
            let lambda = if lambda.is_nan() {
                lambda
            } else {
                lambda.max(0.0)
            };
            let r = self.sigma_factor * lambda.sqrt();
            let r = if r.is_finite() { r } else { self.max_radius_px };
            out[n] = r.clamp(self.min_radius_px, self.max_radius_px);
        }
        out
    }
}

/// Points per [`LensBatch`].
const LENS_LANES: usize = 8;

/// Points of a projection pass that passed the depth (and visibility) tests, waiting for the
/// lens model and their radius: [`LENS_LANES`] at a time, projected by
/// `Camera::project_with_jacobian_lanes` (the same bits as the scalar function) and given
/// their radii by [`CholeskyLanes`] straight from the projected lanes (for other radius rules,
/// point by point by [`RadiusRule::radius_px`]), the whole batch compiled for AVX2 when the
/// CPU has it; then tested against the image bounds and appended, in their order, to the
/// projection.
struct LensBatch<'c> {
    camera: &'c Camera,
    rule: &'c RadiusRule,
    /// `[-m, w + m] x [-m, h + m]`, pixels.
    bounds: [f64; 4],
    /// Only points inside one of these `[x_min, y_min, x_max, y_max]` rectangles (pixels,
    /// inclusive) get a radius; `None`: every point.
    windows: Option<&'c [[f64; 4]]>,
    map_index: [u32; LENS_LANES],
    pc: [Vector3<f64>; LENS_LANES],
    len: usize,
    /// Whether the AVX2 copy runs (x86-64 only).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    avx2: bool,
}

impl<'c> LensBatch<'c> {
    fn new(
        camera: &'c Camera,
        rule: &'c RadiusRule,
        margin_px: f64,
        windows: Option<&'c [[f64; 4]]>,
    ) -> LensBatch<'c> {
        let (w, h) = (f64::from(camera.width_px()), f64::from(camera.height_px()));
        LensBatch {
            camera,
            rule,
            bounds: [-margin_px, w + margin_px, -margin_px, h + margin_px],
            windows,
            map_index: [0; LENS_LANES],
            pc: [Vector3::zeros(); LENS_LANES],
            len: 0,
            avx2: crate::distance::Kernel::best_available() == crate::distance::Kernel::Avx2,
        }
    }

    /// Queues map point `map_index` at camera-frame position `pc`.
    #[inline]
    fn push(&mut self, map_index: u32, pc: Vector3<f64>, out: &mut Projection) {
        if let (Some(i), Some(p)) = (self.map_index.get_mut(self.len), self.pc.get_mut(self.len)) {
            *i = map_index;
            *p = pc;
            self.len += 1;
        }
        if self.len == LENS_LANES {
            self.flush(out);
        }
    }

    /// Projects the queued points and appends those inside the image (with margin).
    #[allow(unsafe_code)]
    fn flush(&mut self, out: &mut Projection) {
        if self.len == 0 {
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: AVX2 support was verified at run time (`Kernel::best_available`).
            unsafe { self.flush_avx2(out) };
            return;
        }
        self.flush_lanes(out);
    }

    /// [`LensBatch::flush_lanes`] compiled for AVX2.
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    #[target_feature(enable = "avx2")]
    unsafe fn flush_avx2(&mut self, out: &mut Projection) {
        self.flush_lanes(out);
    }

    #[inline(always)]
    fn flush_lanes(&mut self, out: &mut Projection) {
        // With fewer than LENS_LANES queued (the end of a pass), the other lanes hold earlier
        // points; they are projected again and not read.
        let projected = self.camera.project_with_jacobian_lanes(&self.pc);
        let [x_lo, x_hi, y_lo, y_hi] = self.bounds;
        let mut keep = [false; LENS_LANES];
        let mut searched = [false; LENS_LANES];
        for n in 0..LENS_LANES {
            let (x, y) = (projected.pixel[0][n], projected.pixel[1][n]);
            keep[n] = projected.valid[n] && x >= x_lo && x <= x_hi && y >= y_lo && y <= y_hi;
            // Every window tested (no early exit).
            searched[n] = keep[n]
                && self.windows.is_none_or(|ws| {
                    ws.iter().fold(false, |acc, w| {
                        acc | ((x >= w[0]) & (y >= w[1]) & (x <= w[2]) & (y <= w[3]))
                    })
                });
        }
        let mut radii = [f32::NAN; LENS_LANES];
        if searched.iter().take(self.len).any(|&s| s) {
            match self.rule.lanes() {
                Some(lanes) => {
                    let pc: [[f64; LENS_LANES]; 3] =
                        std::array::from_fn(|a| std::array::from_fn(|n| self.pc[n][a]));
                    radii = lanes.radii(&pc, &projected.jacobian);
                }
                None => {
                    for (n, r) in radii.iter_mut().enumerate().take(self.len) {
                        if let (true, Some((_, jac))) = (searched[n], projected.lane(n)) {
                            *r = self.rule.radius_px(&self.pc[n], &jac);
                        }
                    }
                }
            }
        }
        for n in 0..self.len {
            if !keep[n] {
                out.stats.outside_image += 1;
                continue;
            }
            if !searched[n] {
                out.stats.without_radius += 1;
            }
            out.points.push(ProjectedPoint {
                map_index: self.map_index[n],
                pixel_px: [projected.pixel[0][n] as f32, projected.pixel[1][n] as f32],
                depth_m: self.pc[n].z as f32,
                radius_px: if searched[n] { radii[n] } else { f32::NAN },
            });
        }
        self.len = 0;
    }
}

/// Largest eigenvalue of a symmetric 2x2 matrix (clamped at 0; NaN for NaN input).
pub fn largest_eigenvalue_sym2(m: &Matrix2<f64>) -> f64 {
    let a = m[(0, 0)];
    let d = m[(1, 1)];
    let b = 0.5 * (m[(0, 1)] + m[(1, 0)]);
    let half_tr = 0.5 * (a + d);
    let half_diff = 0.5 * (a - d);
    let l = half_tr + (half_diff * half_diff + b * b).sqrt();
    // Keep NaN visible (f64::max would turn it into 0).
    if l.is_nan() {
        l
    } else {
        l.max(0.0)
    }
}

/// How the search radius of a projected point is chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(
    feature = "serde",
    serde(rename_all = "snake_case", deny_unknown_fields)
)]
pub enum RadiusMode {
    /// The same radius for every point (the thesis' fixed small circle), pixels.
    Fixed {
        /// Radius, pixels.
        radius_px: f32,
    },
    /// `sigma_factor · sqrt(λ_max(Σ_pixel))`, floored and clamped.
    FromCovariance {
        /// Multiple of the largest pixel σ (3 by default).
        sigma_factor: f64,
        /// Floor, pixels.
        min_radius_px: f64,
        /// Clamp, pixels.
        max_radius_px: f64,
        /// Keypoint localisation noise added in quadrature, pixels (1-σ).
        keypoint_sigma_px: f64,
    },
}

/// Default radius rule: 3 σ, floored at 4 px (the fixture generator's true-pose radius),
/// clamped at 48 px, 1 px keypoint noise.
pub const DEFAULT_RADIUS: RadiusMode = RadiusMode::FromCovariance {
    sigma_factor: 3.0,
    min_radius_px: 4.0,
    max_radius_px: 48.0,
    keypoint_sigma_px: 1.0,
};

impl RadiusMode {
    /// Radius for a pixel covariance (ignored in fixed mode).
    pub fn radius_px(&self, pixel_cov: impl FnOnce() -> Matrix2<f64>) -> f32 {
        match *self {
            RadiusMode::Fixed { radius_px } => radius_px,
            RadiusMode::FromCovariance {
                sigma_factor,
                min_radius_px,
                max_radius_px,
                ..
            } => {
                let r = sigma_factor * largest_eigenvalue_sym2(&pixel_cov()).sqrt();
                // NaN compares false: fall back to the clamp, a safe, wide circle.
                let r = if r.is_finite() { r } else { max_radius_px };
                r.clamp(min_radius_px, max_radius_px) as f32
            }
        }
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<(), DetectError> {
        let bad = |field, value: f64, reason| DetectError::InvalidConfig {
            field,
            value: value.to_string(),
            reason,
        };
        match *self {
            RadiusMode::Fixed { radius_px } => {
                if !(radius_px.is_finite() && radius_px >= 0.0) {
                    return Err(bad(
                        "RadiusMode::Fixed::radius_px",
                        f64::from(radius_px),
                        "must be finite and >= 0",
                    ));
                }
            }
            RadiusMode::FromCovariance {
                sigma_factor,
                min_radius_px,
                max_radius_px,
                keypoint_sigma_px,
            } => {
                if !(sigma_factor.is_finite() && sigma_factor > 0.0) {
                    return Err(bad("RadiusMode::sigma_factor", sigma_factor, "must be > 0"));
                }
                if !(min_radius_px.is_finite() && min_radius_px >= 0.0) {
                    return Err(bad(
                        "RadiusMode::min_radius_px",
                        min_radius_px,
                        "must be >= 0",
                    ));
                }
                if !(max_radius_px.is_finite() && max_radius_px >= min_radius_px) {
                    return Err(bad(
                        "RadiusMode::max_radius_px",
                        max_radius_px,
                        "must be finite and >= min_radius_px",
                    ));
                }
                if !(keypoint_sigma_px.is_finite() && keypoint_sigma_px >= 0.0) {
                    return Err(bad(
                        "RadiusMode::keypoint_sigma_px",
                        keypoint_sigma_px,
                        "must be >= 0",
                    ));
                }
            }
        }
        Ok(())
    }

    /// The same rule with the keypoint noise set to `keypoint_sigma_px` (a fixed radius has
    /// none and is returned as it is).
    pub fn with_keypoint_sigma_px(self, keypoint_sigma_px: f64) -> Self {
        match self {
            RadiusMode::Fixed { .. } => self,
            RadiusMode::FromCovariance {
                sigma_factor,
                min_radius_px,
                max_radius_px,
                ..
            } => RadiusMode::FromCovariance {
                sigma_factor,
                min_radius_px,
                max_radius_px,
                keypoint_sigma_px,
            },
        }
    }

    /// The same rule with the clamp set to `max_radius_px` (a fixed radius has no clamp and
    /// is returned as it is).
    pub fn with_max_radius_px(self, max_radius_px: f64) -> Self {
        match self {
            RadiusMode::Fixed { .. } => self,
            RadiusMode::FromCovariance {
                sigma_factor,
                min_radius_px,
                keypoint_sigma_px,
                ..
            } => RadiusMode::FromCovariance {
                sigma_factor,
                min_radius_px,
                max_radius_px,
                keypoint_sigma_px,
            },
        }
    }

    /// Keypoint noise added in quadrature (0 in fixed mode).
    pub fn keypoint_sigma_px(&self) -> f64 {
        match *self {
            RadiusMode::Fixed { .. } => 0.0,
            RadiusMode::FromCovariance {
                keypoint_sigma_px, ..
            } => keypoint_sigma_px,
        }
    }
}

/// Projection parameters.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields, default))]
pub struct ProjectionConfig {
    /// Points closer than this along the optical axis are dropped, metres (> 0).
    pub near_m: f64,
    /// Points farther than this are dropped, metres (> `near_m`).
    pub far_m: f64,
    /// Keep points whose pixel lies up to this far outside the image (negative: require this
    /// far inside), pixels. 0 keeps exactly the points that land in the image.
    pub margin_px: f64,
    /// Search radius rule.
    pub radius: RadiusMode,
    /// Apply the per-point visibility (viewing cone and distance range).
    pub use_visibility: bool,
    /// Extra angle allowed beyond the point's observed viewing cone, radians.
    pub view_angle_slack_rad: f64,
    /// Distance range widened to `[min / (1 + s), max · (1 + s)]`.
    pub distance_slack_ratio: f64,
}

impl Default for ProjectionConfig {
    fn default() -> Self {
        ProjectionConfig {
            near_m: 0.1,
            far_m: 1000.0,
            margin_px: 0.0,
            radius: DEFAULT_RADIUS,
            use_visibility: true,
            view_angle_slack_rad: 20f64.to_radians(),
            distance_slack_ratio: 0.5,
        }
    }
}

impl ProjectionConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), DetectError> {
        let bad = |field, value: f64, reason| DetectError::InvalidConfig {
            field,
            value: value.to_string(),
            reason,
        };
        if !(self.near_m.is_finite() && self.near_m > 0.0) {
            return Err(bad("ProjectionConfig::near_m", self.near_m, "must be > 0"));
        }
        if !(self.far_m.is_finite() && self.far_m > self.near_m) {
            return Err(bad(
                "ProjectionConfig::far_m",
                self.far_m,
                "must be > near_m",
            ));
        }
        if !self.margin_px.is_finite() {
            return Err(bad(
                "ProjectionConfig::margin_px",
                self.margin_px,
                "must be finite",
            ));
        }
        if !(self.view_angle_slack_rad.is_finite() && self.view_angle_slack_rad >= 0.0) {
            return Err(bad(
                "ProjectionConfig::view_angle_slack_rad",
                self.view_angle_slack_rad,
                "must be >= 0",
            ));
        }
        if !(self.distance_slack_ratio.is_finite() && self.distance_slack_ratio >= 0.0) {
            return Err(bad(
                "ProjectionConfig::distance_slack_ratio",
                self.distance_slack_ratio,
                "must be >= 0",
            ));
        }
        self.radius.validate()
    }
}

/// Counts of what projection kept and dropped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ProjectionStats {
    /// Points returned by the frustum query (candidates).
    pub candidates: u32,
    /// Dropped: nearer than `near_m` or farther than `far_m` (or behind the camera).
    pub depth_rejected: u32,
    /// Dropped: pixel outside the image (with margin) or not projectable.
    pub outside_image: u32,
    /// Dropped: viewpoint outside the point's viewing cone (with slack).
    pub view_angle_rejected: u32,
    /// Dropped: viewpoint outside the point's distance range (with slack).
    pub distance_rejected: u32,
    /// Kept.
    pub projected: u32,
    /// Kept without a search radius (outside the windows of [`project_map_in_windows`]).
    pub without_radius: u32,
}

/// Projected points and counters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Projection {
    /// The kept points, in map index order within each frustum range.
    pub points: Vec<ProjectedPoint>,
    /// Counters.
    pub stats: ProjectionStats,
}

impl Projection {
    /// The points that have a search radius (all of them except, after
    /// [`project_map_in_windows`], those outside its windows), in order.
    pub fn with_radius(&self) -> Vec<ProjectedPoint> {
        self.points
            .iter()
            .filter(|p| !p.radius_px.is_nan())
            .copied()
            .collect()
    }
}

#[cfg(test)]
/// `cos(a + b)` from `cos a` (a in [0, π]) and `b >= 0`; `-1` once `a + b >= π` (so every
/// direction passes the `cos θ >= cos(a + b)` test).
fn cos_widened(cos_a: f64, b: f64) -> f64 {
    let cos_a = cos_a.clamp(-1.0, 1.0);
    if cos_a <= -b.cos() || b >= std::f64::consts::PI {
        return -1.0;
    }
    let sin_a = (1.0 - cos_a * cos_a).max(0.0).sqrt();
    cos_a * b.cos() - sin_a * b.sin()
}

/// `cos(a + b)` from `cos a` and `b` like `cos_widened` (the reference in the tests), with
/// `cos b` and `sin b` given (the same value, without the trigonometry).
#[inline]
fn cos_widened_with(cos_a: f64, b: f64, cos_b: f64, sin_b: f64) -> f64 {
    let cos_a = cos_a.clamp(-1.0, 1.0);
    if cos_a <= -cos_b || b >= std::f64::consts::PI {
        return -1.0;
    }
    let sin_a = (1.0 - cos_a * cos_a).max(0.0).sqrt();
    cos_a * cos_b - sin_a * sin_b
}

/// Projects the map into a frame taken at `cam_from_world` with the given pose uncertainty.
/// See [`project_map_with_covariance`].
pub fn project_map<D: AsRef<[u8]>>(
    map: &Map<D>,
    camera: &Camera,
    cam_from_world: &CamFromWorld,
    uncertainty: &PoseUncertainty,
    cfg: &ProjectionConfig,
) -> Result<Vec<ProjectedPoint>, DetectError> {
    let cov = PoseCovariance::from_uncertainty(uncertainty, &cam_from_world.rotation_matrix())?;
    Ok(project_map_with_covariance(map, camera, cam_from_world, &cov, cfg)?.points)
}

/// The checks every projection entry point makes before touching the map: a valid config, and a
/// finite pose and covariance.
fn validate_inputs(
    cam_from_world: &CamFromWorld,
    cov: &PoseCovariance,
    cfg: &ProjectionConfig,
) -> Result<(), DetectError> {
    cfg.validate()?;
    if !(cam_from_world.translation.iter().all(|v| v.is_finite())
        && cam_from_world.rotation.coords.iter().all(|v| v.is_finite()))
    {
        return Err(DetectError::NonFinite {
            what: "camera pose",
        });
    }
    if !cov.cov.iter().all(|v| v.is_finite()) {
        return Err(DetectError::NonFinite {
            what: "pose covariance",
        });
    }
    Ok(())
}

/// Projects the map: frustum query on the map's index, then per point depth in
/// `[near_m, far_m]`, pixel inside the image (with `margin_px`), viewpoint inside the point's
/// viewing cone and distance range (with slack), and the search radius from `cov` (or fixed).
pub fn project_map_with_covariance<D: AsRef<[u8]>>(
    map: &Map<D>,
    camera: &Camera,
    cam_from_world: &CamFromWorld,
    cov: &PoseCovariance,
    cfg: &ProjectionConfig,
) -> Result<Projection, DetectError> {
    project(map, camera, cam_from_world, cov, cfg, None)
}

/// [`project_map_with_covariance`] (the same points, pixels, depths and counters), except that
/// only points whose pixel lies inside one of `windows_px` (`[x_min, y_min, x_max, y_max]`,
/// inclusive) get their search radius; the others keep a NaN radius (counted in
/// [`ProjectionStats::without_radius`]), which matching never pairs. The radius is the costly
/// part of projecting a point; a first pass that only looks at features inside some windows
/// needs it only near them, while [`reproject`] still takes every kept point. Errors as
/// [`project_map_with_covariance`], and a non-finite window bound.
pub fn project_map_in_windows<D: AsRef<[u8]>>(
    map: &Map<D>,
    camera: &Camera,
    cam_from_world: &CamFromWorld,
    cov: &PoseCovariance,
    cfg: &ProjectionConfig,
    windows_px: &[[f64; 4]],
) -> Result<Projection, DetectError> {
    if windows_px.iter().flatten().any(|v| !v.is_finite()) {
        return Err(DetectError::NonFinite {
            what: "projection window",
        });
    }
    project(map, camera, cam_from_world, cov, cfg, Some(windows_px))
}

/// The body of [`project_map_with_covariance`] and [`project_map_in_windows`].
fn project<D: AsRef<[u8]>>(
    map: &Map<D>,
    camera: &Camera,
    cam_from_world: &CamFromWorld,
    cov: &PoseCovariance,
    cfg: &ProjectionConfig,
    windows: Option<&[[f64; 4]]>,
) -> Result<Projection, DetectError> {
    validate_inputs(cam_from_world, cov, cfg)?;
    let frustum = Frustum::new(camera, cam_from_world, cfg.near_m, cfg.far_m).map_err(|e| {
        DetectError::Frustum {
            message: e.to_string(),
        }
    })?;
    let positions = map.positions_enu_m();
    let visibility = map.visibility();
    let r = cam_from_world.rotation_matrix();
    let r = r.matrix();
    let t = cam_from_world.translation;
    let center = cam_from_world.center_in_a();
    let slack = cfg.view_angle_slack_rad;
    let (dmin_scale, dmax_scale) = (
        1.0 / (1.0 + cfg.distance_slack_ratio),
        1.0 + cfg.distance_slack_ratio,
    );
    let radius_rule = RadiusRule::new(&cfg.radius, cov);
    let mut lenses = LensBatch::new(camera, &radius_rule, cfg.margin_px, windows);
    // `cos(slack)` and `sin(slack)` once, not per point.
    let (cos_slack, sin_slack) = (slack.cos(), slack.sin());
    // Room for every candidate up front (growing the list would copy it several times).
    let ranges: Vec<_> = map.query_frustum(&frustum).collect();
    let mut out = Projection::default();
    out.points
        .reserve(ranges.iter().map(|r| r.len()).sum::<usize>());
    for range in ranges {
        for i in range {
            let (Some(p), Some(vis)) = (positions.get(i as usize), visibility.get(i as usize))
            else {
                continue;
            };
            out.stats.candidates += 1;
            let pw = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let pc = r * pw + t;
            if !(pc.z >= cfg.near_m && pc.z <= cfg.far_m) {
                out.stats.depth_rejected += 1;
                continue;
            }
            if cfg.use_visibility {
                let to_cam = center - pw;
                let dist = to_cam.norm();
                if !(dist >= f64::from(vis.min_distance_m) * dmin_scale
                    && dist <= f64::from(vis.max_distance_m) * dmax_scale)
                {
                    out.stats.distance_rejected += 1;
                    continue;
                }
                let dir = Vector3::new(
                    f64::from(vis.mean_view_dir_enu[0]),
                    f64::from(vis.mean_view_dir_enu[1]),
                    f64::from(vis.mean_view_dir_enu[2]),
                );
                let cos_theta = dir.dot(&to_cam) / dist;
                let cos_min = cos_widened_with(
                    f64::from(vis.cos_max_view_angle),
                    slack,
                    cos_slack,
                    sin_slack,
                );
                if cos_theta.is_nan() || cos_theta < cos_min {
                    out.stats.view_angle_rejected += 1;
                    continue;
                }
            }
            lenses.push(i, pc, &mut out);
        }
    }
    lenses.flush(&mut out);
    out.stats.projected = out.points.len() as u32;
    Ok(out)
}

/// Re-projects the points of an earlier projection of the same map with a corrected pose and
/// covariance (the second, tighter pass after refinement). The frustum query and visibility
/// tests are not repeated: a pose correction of centimetres does not change which points are
/// candidates; depth and image bounds are re-checked, and points that fail them are dropped.
pub fn reproject<D: AsRef<[u8]>>(
    previous: &Projection,
    map: &Map<D>,
    camera: &Camera,
    cam_from_world: &CamFromWorld,
    cov: &PoseCovariance,
    cfg: &ProjectionConfig,
) -> Result<Projection, DetectError> {
    validate_inputs(cam_from_world, cov, cfg)?;
    let positions = map.positions_enu_m();
    let r = cam_from_world.rotation_matrix();
    let r = r.matrix();
    let t = cam_from_world.translation;
    let radius_rule = RadiusRule::new(&cfg.radius, cov);
    let mut lenses = LensBatch::new(camera, &radius_rule, cfg.margin_px, None);
    let mut out = Projection {
        points: Vec::with_capacity(previous.points.len()),
        stats: ProjectionStats {
            candidates: previous.points.len() as u32,
            ..ProjectionStats::default()
        },
    };
    for prev in &previous.points {
        let Some(p) = positions.get(prev.map_index as usize) else {
            return Err(DetectError::MapIndexOutOfRange {
                projected_index: out.points.len(),
                map_index: prev.map_index,
                map_len: positions.len(),
            });
        };
        let pw = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let pc = r * pw + t;
        if !(pc.z >= cfg.near_m && pc.z <= cfg.far_m) {
            out.stats.depth_rejected += 1;
            continue;
        }
        lenses.push(prev.map_index, pc, &mut out);
    }
    lenses.flush(&mut out);
    out.stats.projected = out.points.len() as u32;
    Ok(out)
}

/// Pixel of a world point under `cam_from_world`, if it projects (a convenience for tests and
/// tools).
pub fn project_point(
    camera: &Camera,
    cam_from_world: &CamFromWorld,
    point_in_world: &Vector3<f64>,
) -> Option<Vector2<f64>> {
    camera.project(&cam_from_world.transform_point(point_in_world))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::refine::perturb_left;
    use mapdelta_geom::camera::CameraModel;
    use nalgebra::{UnitQuaternion, Vector6};

    fn fixture_camera() -> Camera {
        Camera::new(
            CameraModel::SimpleRadial,
            1280,
            720,
            vec![1000.0, 641.3, 358.7, -0.035],
        )
        .expect("camera")
    }

    struct Gauss(u64);
    impl Gauss {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
        fn normal(&mut self) -> f64 {
            let u1 = self.uniform().max(1e-300);
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * self.uniform()).cos()
        }
    }

    /// Monte Carlo: perturb the camera centre in ENU and the attitude in the camera frame the
    /// way the fixture's CDGNSS error is drawn, project with the camera model only, and compare
    /// the sample pixel covariance with the linearised one.
    #[test]
    fn pixel_covariance_matches_monte_carlo() {
        let cam = fixture_camera();
        let pose = CamFromWorld::new(
            UnitQuaternion::from_euler_angles(-2.1, 0.3, 0.8),
            Vector3::new(0.4, -0.2, 3.0),
        );
        let center = pose.center_in_a();
        let unc = PoseUncertainty {
            sigma_position_enu_m: [0.02, 0.03, 0.01],
            sigma_attitude_rad: 0.2f64.to_radians(),
        };
        let cov = PoseCovariance::from_uncertainty(&unc, &pose.rotation_matrix()).expect("cov");
        let mut g = Gauss(3);
        // Points at 2-6 m depth, centre and corner of the image.
        for pixel in [[640.0, 360.0], [60.0, 50.0], [1200.0, 650.0]] {
            for depth in [2.0, 6.0] {
                let ray = cam
                    .unproject(&Vector2::new(pixel[0], pixel[1]))
                    .expect("ray");
                let pc = ray * depth;
                let pw = pose.inverse().transform_point(&pc);
                let (px0, jac) = cam.project_with_jacobian(&pc).expect("proj");
                let want = pixel_covariance(&pc, &jac, &cov, 0.0);
                let n = 20_000;
                let mut sum = Matrix2::zeros();
                for _ in 0..n {
                    let dc = Vector3::new(
                        g.normal() * unc.sigma_position_enu_m[0],
                        g.normal() * unc.sigma_position_enu_m[1],
                        g.normal() * unc.sigma_position_enu_m[2],
                    );
                    let w =
                        Vector3::new(g.normal(), g.normal(), g.normal()) * unc.sigma_attitude_rad;
                    let rot = UnitQuaternion::from_scaled_axis(w) * pose.rotation;
                    let p = CamFromWorld::new(rot, -(rot * (center + dc)));
                    let d = cam.project(&p.transform_point(&pw)).expect("proj") - px0;
                    sum += d * d.transpose();
                }
                let got = sum / n as f64;
                let lam_want = largest_eigenvalue_sym2(&want);
                let lam_got = largest_eigenvalue_sym2(&got);
                assert!(
                    (lam_got / lam_want - 1.0).abs() < 0.05,
                    "pixel {pixel:?} depth {depth}: MC {lam_got} vs linear {lam_want}"
                );
                for k in 0..4 {
                    assert!(
                        (got[k] - want[k]).abs() < 0.06 * lam_want,
                        "{got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn lane_radii_equal_the_point_by_point_radius() {
        // Through a projection's lens batches (as the projection loops use them) and through
        // the lane code directly, for covariances that are positive definite (lanes) and
        // singular (no Cholesky factor: point by point); every lane form gives the one-point
        // bits, and those are the double-precision formula to 1e-5.
        let cam = fixture_camera();
        let mut g = Gauss(23);
        let mut lane_rules = 0;
        for trial in 0..14 {
            let scale = [3e-3, 1e-2, 3e-4, 1e-4, 4e-5, 2e-4, 1.5e-4][trial % 7];
            let a = Matrix6::from_fn(|_, _| g.normal() * scale);
            let mut cov = a * a.transpose();
            if trial % 4 == 3 {
                cov.fixed_view_mut::<3, 3>(3, 3).fill(0.0);
                cov.fixed_view_mut::<3, 3>(0, 3).fill(0.0);
                cov.fixed_view_mut::<3, 3>(3, 0).fill(0.0);
            }
            let cov = PoseCovariance { cov };
            let mode = DEFAULT_RADIUS;
            let rule = RadiusRule::new(&mode, &cov);
            lane_rules += usize::from(rule.lanes().is_some());
            let inputs: Vec<(Vector3<f64>, Matrix2x3<f64>)> = (0..1001)
                .map(|_| {
                    let ray = cam
                        .unproject(&Vector2::new(g.uniform() * 1280.0, g.uniform() * 720.0))
                        .expect("ray");
                    let pc = ray * (0.5 + 19.5 * g.uniform());
                    let (_, jac) = cam.project_with_jacobian(&pc).expect("proj");
                    (pc, jac)
                })
                .collect();
            let want: Vec<f32> = inputs
                .iter()
                .map(|(pc, jac)| rule.radius_px(pc, jac))
                .collect();
            for (k, ((pc, jac), w)) in inputs.iter().zip(&want).enumerate() {
                let double = rule.mode.radius_px(|| rule.pixel_covariance(pc, jac));
                assert!(
                    (f64::from(*w) - f64::from(double)).abs() <= 1e-5 * f64::from(double),
                    "trial {trial}, point {k}: single {w} vs double {double}"
                );
            }
            // The lens batches, both compiled forms where the CPU has them.
            for avx2 in [false, true] {
                let mut batch = LensBatch::new(&cam, &rule, 0.0, None);
                if avx2 && !batch.avx2 {
                    continue;
                }
                batch.avx2 = avx2;
                let mut out = Projection::default();
                for (k, (pc, _)) in inputs.iter().enumerate() {
                    batch.push(k as u32, *pc, &mut out);
                }
                batch.flush(&mut out);
                assert_eq!(out.points.len() as u32 + out.stats.outside_image, 1001);
                for p in &out.points {
                    assert_eq!(
                        p.radius_px.to_bits(),
                        want[p.map_index as usize].to_bits(),
                        "trial {trial}, point {}, avx2 {avx2}",
                        p.map_index
                    );
                }
            }
            if let Some(lanes) = rule.lanes() {
                for chunk in inputs.chunks_exact(8) {
                    let pc: [[f64; 8]; 3] =
                        std::array::from_fn(|a| std::array::from_fn(|n| chunk[n].0[a]));
                    let jac: [[f64; 8]; 6] = std::array::from_fn(|e| {
                        std::array::from_fn(|n| chunk[n].1[(e / 3, e % 3)])
                    });
                    let r = lanes.radii(&pc, &jac);
                    for (n, (p, j)) in chunk.iter().enumerate() {
                        assert_eq!(r[n].to_bits(), rule.radius_px(p, j).to_bits());
                    }
                }
            }
        }
        assert!((6..14).contains(&lane_rules), "{lane_rules} lane rules");
    }

    #[test]
    fn block_formula_equals_full_product_for_a_correlated_covariance() {
        let mut g = Gauss(8);
        let a = Matrix6::from_fn(|_, _| g.normal() * 0.01);
        let cov = PoseCovariance {
            cov: a * a.transpose(),
        };
        let cam = fixture_camera();
        let pc = Vector3::new(0.7, -0.4, 3.2);
        let (_, jac) = cam.project_with_jacobian(&pc).expect("proj");
        let full = pixel_covariance(&pc, &jac, &cov, 1.5);
        let blocks = pixel_covariance_blocks(&pc, &jac, &cov, 2.25);
        assert!(
            (full - blocks).norm() < 1e-9 * full.norm(),
            "{full} vs {blocks}"
        );
        // And the covariance parameterisation agrees with `perturb_left` to first order.
        let pose = CamFromWorld::new(UnitQuaternion::identity(), Vector3::zeros());
        let xi = Vector6::new(1e-6, -2e-6, 3e-6, 1e-6, 2e-6, -1e-6);
        let moved = perturb_left(&pose, &xi).transform_point(&pc);
        let lin =
            pc + Vector3::new(xi[0], xi[1], xi[2]) - skew(&pc) * Vector3::new(xi[3], xi[4], xi[5]);
        assert!((moved - lin).norm() < 1e-11);
    }

    #[test]
    fn widened_cone_and_radius_rules() {
        // 30 deg cone + 20 deg slack = 50 deg.
        let c = cos_widened(30f64.to_radians().cos(), 20f64.to_radians());
        assert!((c - 50f64.to_radians().cos()).abs() < 1e-12);
        assert_eq!(
            cos_widened(170f64.to_radians().cos(), 20f64.to_radians()),
            -1.0
        );
        let m = DEFAULT_RADIUS;
        assert_eq!(m.radius_px(|| Matrix2::identity() * 0.01), 4.0, "floor");
        assert_eq!(m.radius_px(|| Matrix2::identity() * 1e6), 48.0, "clamp");
        assert_eq!(
            m.radius_px(|| Matrix2::identity() * f64::NAN),
            48.0,
            "NaN -> wide"
        );
        assert!((m.radius_px(|| Matrix2::new(25.0, 0.0, 0.0, 4.0)) - 15.0).abs() < 1e-6);
        assert_eq!(
            RadiusMode::Fixed { radius_px: 2.5 }.radius_px(Matrix2::identity),
            2.5
        );
    }

    #[test]
    fn radius_forms_agree_on_any_covariance() {
        // Covariances from tiny (everything at the floor) to large (everything at the clamp),
        // correlated, some not PSD, some singular; points all over the image and at 0.5-20 m.
        // The factored product equals the block formula, and the radius (single precision
        // for a Cholesky factor) the double-precision formula to 1e-5.
        let cam = fixture_camera();
        let mut g = Gauss(17);
        let (mut factored, mut unfactored) = (0, 0);
        let (mut floored, mut between) = (0, 0);
        for trial in 0..200 {
            let scale = 10f64.powf(-5.0 + 4.0 * g.uniform());
            let a = Matrix6::from_fn(|_, _| g.normal() * scale);
            let mut cov = a * a.transpose();
            if trial % 10 == 0 {
                cov[(0, 4)] += scale * scale * 3.0; // not symmetric / not PSD
            }
            if trial % 10 == 5 {
                // Singular (no attitude error, as a fixed-attitude prior): no Cholesky factor.
                cov.fixed_view_mut::<3, 3>(3, 3).fill(0.0);
                cov.fixed_view_mut::<3, 3>(0, 3).fill(0.0);
                cov.fixed_view_mut::<3, 3>(3, 0).fill(0.0);
            }
            let cov = PoseCovariance { cov };
            let mode = RadiusMode::FromCovariance {
                sigma_factor: 3.0,
                min_radius_px: 4.0,
                max_radius_px: 16.0,
                keypoint_sigma_px: if trial % 3 == 0 { 0.0 } else { 1.0 },
            };
            let rule = RadiusRule::new(&mode, &cov);
            match rule.factor {
                CovFactor::Cholesky { .. } => factored += 1,
                CovFactor::Full(_) => unfactored += 1,
            }
            for _ in 0..300 {
                let ray = cam
                    .unproject(&Vector2::new(g.uniform() * 1280.0, g.uniform() * 720.0))
                    .expect("ray");
                let pc = ray * (0.5 + 19.5 * g.uniform());
                let (_, jac) = cam.project_with_jacobian(&pc).expect("proj");
                let blocks =
                    pixel_covariance_blocks(&pc, &jac, &cov, mode.keypoint_sigma_px().powi(2));
                let fast = rule.pixel_covariance(&pc, &jac);
                assert!(
                    (fast - blocks).norm() <= 1e-9 * blocks.norm(),
                    "trial {trial}: {fast} vs {blocks}"
                );
                let got = rule.radius_px(&pc, &jac);
                let double = mode.radius_px(|| fast);
                assert!(
                    (f64::from(got) - f64::from(double)).abs() <= 1e-5 * f64::from(double),
                    "trial {trial}: {got} vs {double}"
                );
                floored += usize::from(got == 4.0);
                between += usize::from(got > 4.0 && got < 16.0);
            }
        }
        assert!(
            floored > 1000 && between > 1000,
            "{floored} floored, {between} between"
        );
        assert!(
            factored > 100 && unfactored >= 20,
            "both products: {factored} factored, {unfactored} not"
        );
        // The precomputed trigonometry is the same function.
        for k in 0..100 {
            let ca = -1.0 + 0.02 * f64::from(k);
            for b in [0.0, 0.1, 0.35, 1.0, 3.0, 3.2] {
                assert_eq!(
                    cos_widened(ca, b).to_bits(),
                    cos_widened_with(ca, b, b.cos(), b.sin()).to_bits()
                );
            }
        }
    }

    #[test]
    fn eigenvalue_matches_closed_forms() {
        let m = Matrix2::new(4.0, 0.0, 0.0, 9.0);
        assert!((largest_eigenvalue_sym2(&m) - 9.0).abs() < 1e-12);
        // [[2,1],[1,2]] has eigenvalues 1 and 3.
        let m = Matrix2::new(2.0, 1.0, 1.0, 2.0);
        assert!((largest_eigenvalue_sym2(&m) - 3.0).abs() < 1e-12);
        let m = Matrix2::new(5.0, -2.0, -2.0, 1.0);
        let e = m.symmetric_eigen();
        let want = e.eigenvalues.max();
        assert!((largest_eigenvalue_sym2(&m) - want).abs() < 1e-12);
    }
}
