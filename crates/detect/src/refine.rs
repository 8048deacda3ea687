//! Robust pose refinement from 2D-3D matches.
//!
//! A prior pose is always available (the vehicle's CDGNSS/attitude solution), so instead of a
//! closed-form minimal solver this uses RANSAC over minimal sets of [`SAMPLE_SIZE`] matches,
//! each solved by Levenberg-Marquardt on SE(3) started at the prior (the prior is within a few
//! centimetres and tenths of a degree, deep inside the convergence basin), the prior itself
//! scored as hypothesis zero, then Gauss-Newton on the inliers of the best hypothesis with
//! inlier re-selection. The pose is updated by a left perturbation in the camera frame,
//! `p_cam' = Exp(ω) p_cam + δt` (the parameterisation of [`PoseCovariance`]), and the covariance
//! of the result is `σ² (JᵀJ)⁻¹` with σ² the residual variance.
//!
//! Guard: the refined pose replaces the prior only if it has at least as many inliers AND no
//! larger reprojection error than the prior, at least `min_inliers` inliers, and moves the
//! pose by no more than `max_translation_change_m` / `max_rotation_change_rad`. Otherwise the
//! prior is kept and [`Refinement::outcome`] says why. The error compared is the truncated
//! quadratic (MSAC) cost over all correspondences, `Σ min(e², τ²)`, not the RMSE over each
//! pose's own inliers: those sets differ, and a prior that explains a single point by chance
//! would otherwise "win" with a tiny RMSE (this happened on the fixture).

use mapdelta_geom::pose::{Camera as CameraFrame, Pose, World};
use nalgebra::{Matrix2x3, Matrix6, UnitQuaternion, Vector2, Vector3, Vector6};

use crate::error::DetectError;
use crate::projection::{pose_jacobian_row, PoseCovariance};

/// Anything that projects camera-frame points to pixels with a Jacobian (the camera models of
/// `mapdelta-geom` implement it).
pub trait CameraProjection {
    /// Pixel of `point_in_cam` (x right, y down, z forward, metres) and `∂pixel/∂point_in_cam`;
    /// `None` behind the camera or when not finite.
    fn project_with_jacobian(
        &self,
        point_in_cam: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)>;
}

/// A camera pose, camera <- world (world = the map's ENU frame): `p_cam = R p_world + t`.
pub type CamFromWorld = Pose<CameraFrame, World>;

/// Applies the left perturbation `ξ = (δt, ω)` in the camera frame: `R' = Exp(ω) R`,
/// `t' = Exp(ω) t + δt`, so `p_cam' = Exp(ω) p_cam + δt`.
pub fn perturb_left(pose: &CamFromWorld, xi: &Vector6<f64>) -> CamFromWorld {
    let dt = Vector3::new(xi[0], xi[1], xi[2]);
    let w = Vector3::new(xi[3], xi[4], xi[5]);
    let exp_w = UnitQuaternion::from_scaled_axis(w);
    CamFromWorld::new(exp_w * pose.rotation, exp_w * pose.translation + dt)
}

impl CameraProjection for mapdelta_geom::camera::Camera {
    fn project_with_jacobian(
        &self,
        point_in_cam: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        mapdelta_geom::camera::Camera::project_with_jacobian(self, point_in_cam)
    }
}

/// A 2D-3D correspondence for refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    /// Map point, world (ENU) metres.
    pub point_in_world: Vector3<f64>,
    /// Observed keypoint, pixels.
    pub pixel_px: Vector2<f64>,
}

/// Number of matches per RANSAC hypothesis (4: one more than minimal, for a stable LM solve).
pub const SAMPLE_SIZE: usize = 4;

/// Refinement parameters.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields, default))]
pub struct RefineConfig {
    /// Reprojection error below which a match is an inlier, pixels.
    pub inlier_threshold_px: f64,
    /// Upper bound on RANSAC hypotheses.
    pub max_iterations: u32,
    /// Stop sampling when an all-inlier sample was drawn with this probability.
    pub confidence: f64,
    /// Fewest inliers for the refined pose to be accepted.
    pub min_inliers: usize,
    /// Largest accepted camera-centre change from the prior, metres.
    pub max_translation_change_m: f64,
    /// Largest accepted rotation change from the prior, radians.
    pub max_rotation_change_rad: f64,
    /// Gauss-Newton iterations of the final fit.
    pub gauss_newton_iterations: u32,
    /// RANSAC sampling seed (results are deterministic for a seed).
    pub seed: u64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            inlier_threshold_px: 4.0,
            max_iterations: 300,
            confidence: 0.999,
            min_inliers: 15,
            max_translation_change_m: 0.5,
            max_rotation_change_rad: 5f64.to_radians(),
            gauss_newton_iterations: 10,
            seed: 0x5eed,
        }
    }
}

impl RefineConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), DetectError> {
        let check = |ok: bool, field, value: f64, reason| {
            if ok {
                Ok(())
            } else {
                Err(DetectError::InvalidConfig {
                    field,
                    value: value.to_string(),
                    reason,
                })
            }
        };
        check(
            self.inlier_threshold_px.is_finite() && self.inlier_threshold_px > 0.0,
            "RefineConfig::inlier_threshold_px",
            self.inlier_threshold_px,
            "must be finite and > 0",
        )?;
        check(
            self.confidence > 0.0 && self.confidence < 1.0,
            "RefineConfig::confidence",
            self.confidence,
            "must be in (0, 1)",
        )?;
        check(
            self.max_translation_change_m >= 0.0,
            "RefineConfig::max_translation_change_m",
            self.max_translation_change_m,
            "must be >= 0",
        )?;
        check(
            self.max_rotation_change_rad >= 0.0,
            "RefineConfig::max_rotation_change_rad",
            self.max_rotation_change_rad,
            "must be >= 0",
        )?;
        Ok(())
    }
}

/// Why the refinement was or was not accepted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RefineOutcome {
    /// The refined pose has at least as many inliers and no larger truncated reprojection
    /// cost than the prior.
    Accepted,
    /// Fewer matches than needed to even try.
    TooFewMatches {
        /// Matches given.
        matches: usize,
        /// Needed (`min_inliers`, at least the sample size).
        needed: usize,
    },
    /// The best hypothesis has fewer inliers than `min_inliers`.
    TooFewInliers {
        /// Inliers found.
        inliers: usize,
        /// Needed.
        needed: usize,
    },
    /// The refined pose is not better than the prior.
    NotBetter {
        /// Inliers of the prior.
        prior_inliers: usize,
        /// Inliers of the refined pose.
        refined_inliers: usize,
        /// Truncated quadratic cost of the prior over all correspondences, pixels².
        prior_cost_px2: f64,
        /// The same for the refined pose.
        refined_cost_px2: f64,
    },
    /// The refined pose moved implausibly far from the prior.
    TooLargeChange {
        /// Camera-centre change, metres.
        translation_m: f64,
        /// Rotation change, radians.
        rotation_rad: f64,
    },
    /// The normal equations were singular (degenerate geometry).
    Degenerate,
}

/// Result of [`refine_pose`].
#[derive(Debug, Clone, PartialEq)]
pub struct Refinement {
    /// The pose to use: the refined one if accepted, else the prior.
    pub pose: CamFromWorld,
    /// The refined estimate (equal to the prior when nothing could be estimated).
    pub refined_pose: CamFromWorld,
    /// Whether `pose` is the refined estimate.
    pub accepted: bool,
    /// Why.
    pub outcome: RefineOutcome,
    /// Indices (into the correspondences) of the refined pose's inliers.
    pub inliers: Vec<u32>,
    /// RMSE of the refined pose over its inliers, pixels (NaN if none).
    pub reprojection_rmse_px: f64,
    /// Inliers of the prior at the same threshold.
    pub prior_inliers: usize,
    /// RMSE of the prior over its inliers, pixels (NaN if none).
    pub prior_rmse_px: f64,
    /// Truncated quadratic cost `Σ min(e², τ²)` of the refined pose over all correspondences.
    pub cost_px2: f64,
    /// The same for the prior.
    pub prior_cost_px2: f64,
    /// Covariance of the refined pose (`σ² (JᵀJ)⁻¹`), when it could be computed.
    pub covariance: Option<PoseCovariance>,
    /// RANSAC hypotheses evaluated (the prior included).
    pub hypotheses: u32,
}

/// Squared reprojection error, `None` if the point does not project.
fn residual_sq<C: CameraProjection>(
    camera: &C,
    pose: &CamFromWorld,
    c: &Correspondence,
) -> Option<f64> {
    let p = pose.transform_point(&c.point_in_world);
    camera
        .project_with_jacobian(&p)
        .map(|(px, _)| (c.pixel_px - px).norm_squared())
}

/// Inlier indices and their RMSE (NaN if none) at threshold `thr_sq`, and the MSAC cost.
fn score<C: CameraProjection>(
    camera: &C,
    pose: &CamFromWorld,
    corr: &[Correspondence],
    thr_sq: f64,
) -> (Vec<u32>, f64, f64) {
    let mut inliers = Vec::new();
    let mut sum = 0.0;
    let mut cost = 0.0;
    for (i, c) in corr.iter().enumerate() {
        match residual_sq(camera, pose, c) {
            Some(e2) if e2 < thr_sq => {
                inliers.push(i as u32);
                sum += e2;
                cost += e2;
            }
            _ => cost += thr_sq,
        }
    }
    let rmse = if inliers.is_empty() {
        f64::NAN
    } else {
        (sum / inliers.len() as f64).sqrt()
    };
    (inliers, rmse, cost)
}

/// Normal equations over `idx`: `H = Σ JᵀJ`, `g = Σ Jᵀ r`, and `Σ r²`.
fn normal_equations<C: CameraProjection>(
    camera: &C,
    pose: &CamFromWorld,
    corr: &[Correspondence],
    idx: impl Iterator<Item = usize>,
) -> (Matrix6<f64>, Vector6<f64>, f64, usize) {
    // H's upper triangle, row-major (21 entries), and g.
    let mut hu = [0.0f64; 21];
    let mut g = [0.0f64; 6];
    let mut sse = 0.0;
    let mut n = 0;
    for i in idx {
        let Some(c) = corr.get(i) else { continue };
        let p = pose.transform_point(&c.point_in_world);
        let Some((px, jp)) = camera.project_with_jacobian(&p) else {
            continue;
        };
        let r = c.pixel_px - px;
        for (a, ra) in [(0usize, r.x), (1, r.y)] {
            let row = pose_jacobian_row(&p, &jp, a);
            let mut k = 0;
            for (u, &ru) in row.iter().enumerate() {
                for &rv in &row[u..] {
                    hu[k] += ru * rv;
                    k += 1;
                }
                g[u] += ru * ra;
            }
        }
        sse += r.norm_squared();
        n += 1;
    }
    let mut h = Matrix6::zeros();
    let mut k = 0;
    for u in 0..6 {
        for v in u..6 {
            h[(u, v)] = hu[k];
            h[(v, u)] = hu[k];
            k += 1;
        }
    }
    (h, Vector6::from(g), sse, n)
}

/// Norm of the pose step (metres and radians) below which Levenberg-Marquardt stops.
const LM_MIN_STEP: f64 = 1e-9;

/// Levenberg-Marquardt over the correspondences `idx`, from `start`.
fn levenberg_marquardt<C: CameraProjection>(
    camera: &C,
    start: &CamFromWorld,
    corr: &[Correspondence],
    idx: &[usize],
    iterations: u32,
) -> Option<CamFromWorld> {
    let mut pose = *start;
    let mut lambda = 1e-3;
    let (mut h, mut g, mut sse, _) = normal_equations(camera, &pose, corr, idx.iter().copied());
    for _ in 0..iterations {
        let mut damped = h;
        for k in 0..6 {
            damped[(k, k)] += lambda * (h[(k, k)] + 1e-9);
        }
        let step = damped.cholesky()?.solve(&g);
        // Converged: a step this small (a nanometre, a nanoradian: 1e-6 px at 1000 px focal
        // length and 1 km) changes nothing a pixel can show; evaluating it would only meet
        // rounding, and a rejected one would go on raising λ.
        if step.norm() < LM_MIN_STEP {
            break;
        }
        let candidate = perturb_left(&pose, &step);
        let (h2, g2, sse2, n2) = normal_equations(camera, &candidate, corr, idx.iter().copied());
        if n2 == idx.len() && sse2 <= sse {
            pose = candidate;
            (h, g, sse) = (h2, g2, sse2);
            lambda = (lambda * 0.3).max(1e-9);
        } else {
            lambda *= 10.0;
            if lambda > 1e8 {
                break;
            }
        }
    }
    Some(pose)
}

/// Deterministic SplitMix64.
struct SplitMix(u64);
impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        // Multiply-shift: unbiased enough for sampling (n << 2^32).
        (((self.next() >> 32) * n as u64) >> 32) as usize
    }
}

/// Refines `prior` from correspondences (RANSAC + Gauss-Newton), guarded (see module docs).
pub fn refine_pose<C: CameraProjection>(
    camera: &C,
    prior: &CamFromWorld,
    corr: &[Correspondence],
    cfg: &RefineConfig,
) -> Result<Refinement, DetectError> {
    cfg.validate()?;
    if !(prior.translation.iter().all(|v| v.is_finite())
        && prior.rotation.coords.iter().all(|v| v.is_finite()))
    {
        return Err(DetectError::NonFinite { what: "prior pose" });
    }
    let thr_sq = cfg.inlier_threshold_px * cfg.inlier_threshold_px;
    let (prior_inl, prior_rmse, prior_cost) = score(camera, prior, corr, thr_sq);
    let mut out = Refinement {
        pose: *prior,
        refined_pose: *prior,
        accepted: false,
        outcome: RefineOutcome::Degenerate,
        inliers: Vec::new(),
        reprojection_rmse_px: f64::NAN,
        prior_inliers: prior_inl.len(),
        prior_rmse_px: prior_rmse,
        cost_px2: prior_cost,
        prior_cost_px2: prior_cost,
        covariance: None,
        hypotheses: 1,
    };
    let needed = cfg.min_inliers.max(SAMPLE_SIZE);
    if corr.len() < needed {
        out.outcome = RefineOutcome::TooFewMatches {
            matches: corr.len(),
            needed,
        };
        return Ok(out);
    }

    // RANSAC; hypothesis 0 is the prior.
    let mut best = (*prior, prior_inl.len(), prior_cost);
    let mut rng = SplitMix(cfg.seed ^ corr.len() as u64);
    let mut max_iter = cfg.max_iterations;
    let mut it = 0;
    let mut sample = [0usize; SAMPLE_SIZE];
    while it < max_iter {
        it += 1;
        let mut k = 0;
        while k < SAMPLE_SIZE {
            let s = rng.below(corr.len());
            if !sample[..k].contains(&s) {
                sample[k] = s;
                k += 1;
            }
        }
        let Some(h) = levenberg_marquardt(camera, prior, corr, &sample, 8) else {
            continue;
        };
        let (inl, _, cost) = score(camera, &h, corr, thr_sq);
        if inl.len() > best.1 || (inl.len() == best.1 && cost < best.2) {
            best = (h, inl.len(), cost);
            let w = inl.len() as f64 / corr.len() as f64;
            let p_good = w.powi(SAMPLE_SIZE as i32);
            if p_good >= 1.0 - 1e-12 {
                max_iter = it;
            } else if p_good > 0.0 {
                let n = ((1.0 - cfg.confidence).ln() / (1.0 - p_good).ln()).ceil();
                if n.is_finite() && n >= 0.0 {
                    max_iter = max_iter.min((n as u32).max(it));
                }
            }
        }
    }
    out.hypotheses = it + 1;

    // Gauss-Newton on the inliers, re-selecting them.
    let mut pose = best.0;
    let (mut inl, _, _) = score(camera, &pose, corr, thr_sq);
    for _ in 0..3 {
        if inl.len() < SAMPLE_SIZE {
            break;
        }
        let idx: Vec<usize> = inl.iter().map(|&i| i as usize).collect();
        let Some(p) = levenberg_marquardt(camera, &pose, corr, &idx, cfg.gauss_newton_iterations)
        else {
            out.outcome = RefineOutcome::Degenerate;
            return Ok(out);
        };
        pose = p;
        let (new_inl, _, _) = score(camera, &pose, corr, thr_sq);
        let stable = new_inl == inl;
        inl = new_inl;
        if stable {
            break;
        }
    }
    let (inl, rmse, ref_cost) = score(camera, &pose, corr, thr_sq);
    out.refined_pose = pose;
    out.reprojection_rmse_px = rmse;
    out.cost_px2 = ref_cost;
    // Covariance sigma^2 (J^T J)^-1 over the final inliers.
    let (h, _, sse, n) = normal_equations(camera, &pose, corr, inl.iter().map(|&i| i as usize));
    if n > 3 {
        let dof = (2 * n).saturating_sub(6).max(1) as f64;
        let sigma2 = sse / dof;
        out.covariance = h
            .try_inverse()
            .map(|inv| PoseCovariance { cov: inv * sigma2 });
    }
    out.inliers = inl;

    let n_ref = out.inliers.len();
    if n_ref < cfg.min_inliers {
        out.outcome = RefineOutcome::TooFewInliers {
            inliers: n_ref,
            needed: cfg.min_inliers,
        };
        return Ok(out);
    }
    let dc = (pose.center_in_a() - prior.center_in_a()).norm();
    let drot = pose.rotation.angle_to(&prior.rotation);
    if !(dc <= cfg.max_translation_change_m && drot <= cfg.max_rotation_change_rad) {
        out.outcome = RefineOutcome::TooLargeChange {
            translation_m: dc,
            rotation_rad: drot,
        };
        return Ok(out);
    }
    // The RMSEs over the two inlier sets are not comparable (a prior that explains one point
    // by chance has a tiny RMSE), so the error criterion is the truncated quadratic (MSAC)
    // cost over ALL correspondences, sum(min(e², τ²)): it only drops if the errors do.
    let cost_ok = ref_cost <= prior_cost;
    if n_ref < prior_inl.len() || !cost_ok {
        out.outcome = RefineOutcome::NotBetter {
            prior_inliers: prior_inl.len(),
            refined_inliers: n_ref,
            prior_cost_px2: prior_cost,
            refined_cost_px2: ref_cost,
        };
        return Ok(out);
    }
    out.pose = pose;
    out.accepted = true;
    out.outcome = RefineOutcome::Accepted;
    Ok(out)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::Rotation3;

    /// Ideal pinhole, for tests independent of `mapdelta-geom`.
    pub(crate) struct Pinhole {
        pub f: f64,
        pub cx: f64,
        pub cy: f64,
    }

    impl CameraProjection for Pinhole {
        fn project_with_jacobian(
            &self,
            p: &Vector3<f64>,
        ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
            if p.z.is_nan() || p.z <= 0.0 {
                return None;
            }
            let iz = 1.0 / p.z;
            let px = Vector2::new(self.f * p.x * iz + self.cx, self.f * p.y * iz + self.cy);
            let j = Matrix2x3::new(
                self.f * iz,
                0.0,
                -self.f * p.x * iz * iz,
                0.0,
                self.f * iz,
                -self.f * p.y * iz * iz,
            );
            Some((px, j))
        }
    }

    /// Test RNG: uniform and normal variates from SplitMix64.
    pub(crate) struct Rng(SplitMix);
    impl Rng {
        pub fn new(seed: u64) -> Rng {
            Rng(SplitMix(seed))
        }
        pub fn uniform(&mut self) -> f64 {
            (self.0.next() >> 11) as f64 / (1u64 << 53) as f64
        }
        pub fn normal(&mut self) -> f64 {
            let u1 = self.uniform().max(1e-300);
            let u2 = self.uniform();
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        }
    }

    fn scene(rng: &mut Rng, n: usize) -> (CamFromWorld, Vec<Vector3<f64>>) {
        // Camera at (0, -5, 2) looking roughly north (+y) and down.
        // face_towards maps camera z to the viewing direction and camera y towards "up" given
        // as world -z, so image rows go down.
        let world_from_cam =
            Rotation3::face_towards(&Vector3::new(0.0, 1.0, -0.4), &Vector3::new(0.0, 0.0, -1.0));
        let r_wc = UnitQuaternion::from_rotation_matrix(&world_from_cam);
        let c = Vector3::new(0.0, -5.0, 2.0);
        let r_cw = r_wc.inverse();
        let pose = CamFromWorld::new(r_cw, -(r_cw * c));
        let pts = (0..n)
            .map(|_| {
                Vector3::new(
                    rng.uniform() * 6.0 - 3.0,
                    rng.uniform() * 4.0 - 1.0,
                    rng.uniform() * 2.0,
                )
            })
            .collect();
        (pose, pts)
    }

    #[test]
    fn recovers_true_pose_from_noisy_prior_with_outliers() {
        let cam = Pinhole {
            f: 1000.0,
            cx: 640.0,
            cy: 360.0,
        };
        let mut rng = Rng::new(42);
        let (truth, pts) = scene(&mut rng, 400);
        let mut corr = Vec::new();
        for (i, p) in pts.iter().enumerate() {
            let Some((px, _)) = cam.project_with_jacobian(&truth.transform_point(p)) else {
                continue;
            };
            let noisy = if i % 3 == 0 {
                // 1/3 outliers: anywhere within 60 px.
                px + Vector2::new(rng.uniform() * 120.0 - 60.0, rng.uniform() * 120.0 - 60.0)
            } else {
                px + Vector2::new(rng.normal() * 0.7, rng.normal() * 0.7)
            };
            corr.push(Correspondence {
                point_in_world: *p,
                pixel_px: noisy,
            });
        }
        assert!(corr.len() > 300);
        let xi = Vector6::new(0.03, -0.02, 0.02, 0.004, -0.003, 0.003);
        let prior = perturb_left(&truth, &xi);
        let r = refine_pose(&cam, &prior, &corr, &RefineConfig::default()).expect("ok");
        assert!(r.accepted, "{:?}", r.outcome);
        let dc = (r.pose.center_in_a() - truth.center_in_a()).norm();
        let da = r.pose.rotation.angle_to(&truth.rotation).to_degrees();
        let dc0 = (prior.center_in_a() - truth.center_in_a()).norm();
        assert!(
            dc < 0.01 && dc < dc0 / 3.0,
            "centre error {dc} m (prior {dc0})"
        );
        assert!(da < 0.05, "rotation error {da} deg");
        assert!(r.inliers.len() >= r.prior_inliers);
        assert!(r.reprojection_rmse_px < 1.2, "{}", r.reprojection_rmse_px);
        // Inliers are the clean ones (allow a few outliers that landed near the truth).
        let clean = r.inliers.iter().filter(|&&i| i % 3 != 0).count();
        assert!(clean as f64 > 0.97 * r.inliers.len() as f64);
        let cov = r.covariance.expect("covariance");
        assert!(cov.cov[(0, 0)] > 0.0 && cov.cov[(0, 0)].sqrt() < 0.01);
    }

    #[test]
    fn a_perfect_prior_is_not_made_worse() {
        let cam = Pinhole {
            f: 1000.0,
            cx: 640.0,
            cy: 360.0,
        };
        let mut rng = Rng::new(7);
        let (truth, pts) = scene(&mut rng, 200);
        let corr: Vec<Correspondence> = pts
            .iter()
            .filter_map(|p| {
                cam.project_with_jacobian(&truth.transform_point(p))
                    .map(|(px, _)| Correspondence {
                        point_in_world: *p,
                        pixel_px: px + Vector2::new(rng.normal() * 0.5, rng.normal() * 0.5),
                    })
            })
            .collect();
        let r = refine_pose(&cam, &truth, &corr, &RefineConfig::default()).expect("ok");
        let dc = (r.pose.center_in_a() - truth.center_in_a()).norm();
        assert!(dc < 0.005, "{dc}");
        assert!(r.cost_px2 <= r.prior_cost_px2 || !r.accepted);
    }

    #[test]
    fn guard_rejects_garbage_and_reports_why() {
        let cam = Pinhole {
            f: 1000.0,
            cx: 640.0,
            cy: 360.0,
        };
        let mut rng = Rng::new(9);
        let (truth, pts) = scene(&mut rng, 100);
        // Pure outliers: random pixels.
        let corr: Vec<Correspondence> = pts
            .iter()
            .map(|p| Correspondence {
                point_in_world: *p,
                pixel_px: Vector2::new(rng.uniform() * 1280.0, rng.uniform() * 720.0),
            })
            .collect();
        let r = refine_pose(&cam, &truth, &corr, &RefineConfig::default()).expect("ok");
        assert!(!r.accepted);
        assert_eq!(r.pose, truth, "the prior is kept");
        assert!(matches!(
            r.outcome,
            RefineOutcome::TooFewInliers { .. }
                | RefineOutcome::NotBetter { .. }
                | RefineOutcome::TooLargeChange { .. }
        ));
        let r = refine_pose(&cam, &truth, &corr[..5], &RefineConfig::default()).expect("ok");
        assert_eq!(
            r.outcome,
            RefineOutcome::TooFewMatches {
                matches: 5,
                needed: 15
            }
        );
    }
}
