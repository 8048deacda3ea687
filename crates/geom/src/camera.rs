//! COLMAP 3.8 camera models: projection with distortion, iterative unprojection and analytic
//! Jacobians of the pixel with respect to the 3D point.
//!
//! Parameter order and distortion formulas are COLMAP's (`src/base/camera_models.h`, 3.8):
//!
//! | id | name | parameters |
//! | --- | --- | --- |
//! | 0 | `SIMPLE_PINHOLE` | f, cx, cy |
//! | 1 | `PINHOLE` | fx, fy, cx, cy |
//! | 2 | `SIMPLE_RADIAL` | f, cx, cy, k |
//! | 3 | `RADIAL` | f, cx, cy, k1, k2 |
//! | 4 | `OPENCV` | fx, fy, cx, cy, k1, k2, p1, p2 |
//! | 5 | `OPENCV_FISHEYE` | fx, fy, cx, cy, k1, k2, k3, k4 |
//! | 6 | `FULL_OPENCV` | fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 |
//! | 7 | `FOV` | fx, fy, cx, cy, omega |
//! | 8 | `SIMPLE_RADIAL_FISHEYE` | f, cx, cy, k |
//! | 9 | `RADIAL_FISHEYE` | f, cx, cy, k1, k2 |
//! | 10 | `THIN_PRISM_FISHEYE` | fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1 |
//!
//! A point in the camera frame (x right, y down, z forward, metres) is divided by its depth,
//! `(u, v) = (x / z, y / z)`, distorted in normalised coordinates to `(u_d, v_d)`, then mapped to
//! pixels `(fx u_d + cx, fy v_d + cy)`. Pixels follow COLMAP: the image's top-left corner is
//! `(0, 0)` and the centre of the first pixel is `(0.5, 0.5)`; `cx, cy` already include this.
//!
//! **Fold-over guard.** Polynomial distortion stops being monotonic at some radius (for
//! `SIMPLE_RADIAL` with `k < 0` at `r = 1 / sqrt(-3 k)`); beyond it, points far outside the
//! field of view would "fold back" into the image. [`Camera::new`] finds the first radius at
//! which the radial part of the distortion stops increasing ([`Camera::max_normalized_radius`])
//! and [`Camera::project`] returns `None` beyond it. Inside that radius the results are exactly
//! COLMAP's formulas.

use nalgebra::{Matrix2, Matrix2x3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::GeomError;

/// The camera models COLMAP 3.8 writes, with COLMAP's numeric ids.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum CameraModel {
    /// `SIMPLE_PINHOLE` (0): f, cx, cy.
    #[serde(rename = "SIMPLE_PINHOLE")]
    SimplePinhole = 0,
    /// `PINHOLE` (1): fx, fy, cx, cy.
    #[serde(rename = "PINHOLE")]
    Pinhole = 1,
    /// `SIMPLE_RADIAL` (2): f, cx, cy, k.
    #[serde(rename = "SIMPLE_RADIAL")]
    SimpleRadial = 2,
    /// `RADIAL` (3): f, cx, cy, k1, k2.
    #[serde(rename = "RADIAL")]
    Radial = 3,
    /// `OPENCV` (4): fx, fy, cx, cy, k1, k2, p1, p2.
    #[serde(rename = "OPENCV")]
    OpenCv = 4,
    /// `OPENCV_FISHEYE` (5): fx, fy, cx, cy, k1, k2, k3, k4.
    #[serde(rename = "OPENCV_FISHEYE")]
    OpenCvFisheye = 5,
    /// `FULL_OPENCV` (6): fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6.
    #[serde(rename = "FULL_OPENCV")]
    FullOpenCv = 6,
    /// `FOV` (7): fx, fy, cx, cy, omega.
    #[serde(rename = "FOV")]
    Fov = 7,
    /// `SIMPLE_RADIAL_FISHEYE` (8): f, cx, cy, k.
    #[serde(rename = "SIMPLE_RADIAL_FISHEYE")]
    SimpleRadialFisheye = 8,
    /// `RADIAL_FISHEYE` (9): f, cx, cy, k1, k2.
    #[serde(rename = "RADIAL_FISHEYE")]
    RadialFisheye = 9,
    /// `THIN_PRISM_FISHEYE` (10): fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1.
    #[serde(rename = "THIN_PRISM_FISHEYE")]
    ThinPrismFisheye = 10,
}

impl CameraModel {
    /// All models, in id order.
    pub const ALL: [CameraModel; 11] = [
        CameraModel::SimplePinhole,
        CameraModel::Pinhole,
        CameraModel::SimpleRadial,
        CameraModel::Radial,
        CameraModel::OpenCv,
        CameraModel::OpenCvFisheye,
        CameraModel::FullOpenCv,
        CameraModel::Fov,
        CameraModel::SimpleRadialFisheye,
        CameraModel::RadialFisheye,
        CameraModel::ThinPrismFisheye,
    ];

    /// The model with COLMAP id `id` (0..=10).
    pub fn from_colmap_id(id: i32) -> Result<Self, GeomError> {
        usize::try_from(id)
            .ok()
            .and_then(|i| Self::ALL.get(i).copied())
            .ok_or(GeomError::UnknownCameraModelId { id })
    }

    /// COLMAP's numeric id.
    pub fn colmap_id(self) -> i32 {
        self as i32
    }

    /// The model named `name` as COLMAP writes it (`"SIMPLE_RADIAL"`; exact, upper case).
    pub fn from_name(name: &str) -> Result<Self, GeomError> {
        Self::ALL
            .iter()
            .copied()
            .find(|m| m.name() == name)
            .ok_or_else(|| GeomError::UnknownCameraModelName {
                name: name.to_owned(),
            })
    }

    /// COLMAP's name (`"SIMPLE_RADIAL"`).
    pub fn name(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "SIMPLE_PINHOLE",
            CameraModel::Pinhole => "PINHOLE",
            CameraModel::SimpleRadial => "SIMPLE_RADIAL",
            CameraModel::Radial => "RADIAL",
            CameraModel::OpenCv => "OPENCV",
            CameraModel::OpenCvFisheye => "OPENCV_FISHEYE",
            CameraModel::FullOpenCv => "FULL_OPENCV",
            CameraModel::Fov => "FOV",
            CameraModel::SimpleRadialFisheye => "SIMPLE_RADIAL_FISHEYE",
            CameraModel::RadialFisheye => "RADIAL_FISHEYE",
            CameraModel::ThinPrismFisheye => "THIN_PRISM_FISHEYE",
        }
    }

    /// Number of parameters.
    pub fn num_params(self) -> usize {
        self.param_names().len()
    }

    /// Parameter names in COLMAP's order.
    pub fn param_names(self) -> &'static [&'static str] {
        match self {
            CameraModel::SimplePinhole => &["f", "cx", "cy"],
            CameraModel::Pinhole => &["fx", "fy", "cx", "cy"],
            CameraModel::SimpleRadial | CameraModel::SimpleRadialFisheye => &["f", "cx", "cy", "k"],
            CameraModel::Radial | CameraModel::RadialFisheye => &["f", "cx", "cy", "k1", "k2"],
            CameraModel::OpenCv => &["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"],
            CameraModel::OpenCvFisheye => &["fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"],
            CameraModel::FullOpenCv => &[
                "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
            ],
            CameraModel::Fov => &["fx", "fy", "cx", "cy", "omega"],
            CameraModel::ThinPrismFisheye => &[
                "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1",
            ],
        }
    }

    /// COLMAP's parameter-order string (`"f, cx, cy, k"`).
    pub fn params_info(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "f, cx, cy",
            CameraModel::Pinhole => "fx, fy, cx, cy",
            CameraModel::SimpleRadial | CameraModel::SimpleRadialFisheye => "f, cx, cy, k",
            CameraModel::Radial | CameraModel::RadialFisheye => "f, cx, cy, k1, k2",
            CameraModel::OpenCv => "fx, fy, cx, cy, k1, k2, p1, p2",
            CameraModel::OpenCvFisheye => "fx, fy, cx, cy, k1, k2, k3, k4",
            CameraModel::FullOpenCv => "fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6",
            CameraModel::Fov => "fx, fy, cx, cy, omega",
            CameraModel::ThinPrismFisheye => "fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1",
        }
    }

    /// Indices of the focal-length parameters.
    pub fn focal_length_idxs(self) -> &'static [usize] {
        if self.has_single_focal() {
            &[0]
        } else {
            &[0, 1]
        }
    }

    /// Indices of the principal-point parameters (cx, cy).
    pub fn principal_point_idxs(self) -> [usize; 2] {
        if self.has_single_focal() {
            [1, 2]
        } else {
            [2, 3]
        }
    }

    fn has_single_focal(self) -> bool {
        matches!(
            self,
            CameraModel::SimplePinhole
                | CameraModel::SimpleRadial
                | CameraModel::Radial
                | CameraModel::SimpleRadialFisheye
                | CameraModel::RadialFisheye
        )
    }

    /// True for the models that use the equidistant (theta) fisheye mapping.
    pub fn is_fisheye(self) -> bool {
        matches!(
            self,
            CameraModel::OpenCvFisheye
                | CameraModel::SimpleRadialFisheye
                | CameraModel::RadialFisheye
                | CameraModel::ThinPrismFisheye
        )
    }
}

impl std::fmt::Display for CameraModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for CameraModel {
    type Err = GeomError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::from_name(s)
    }
}

/// Distortion of one model with its coefficients unpacked (validated at construction, so the
/// hot paths never index into the parameter vector).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Lens {
    /// No distortion.
    Pinhole,
    /// Pinhole-type radial/tangential distortion:
    /// `s = (1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6)`,
    /// `u_d = u s + 2 p1 u v + p2 (r2 + 2 u^2)`, `v_d = v s + 2 p2 u v + p1 (r2 + 2 v^2)`.
    /// SIMPLE_RADIAL, RADIAL and OPENCV are special cases with the other coefficients zero;
    /// `rational` is false for those, so the formula evaluated is exactly COLMAP's.
    Brown {
        k: [f64; 6],
        p1: f64,
        p2: f64,
        rational: bool,
    },
    /// Equidistant fisheye: `theta = atan(r)`, `theta_d = theta (1 + k1 theta^2 + ... + k4
    /// theta^8)`, `(u_d, v_d) = theta_d / r (u, v)`.
    Fisheye { k: [f64; 4] },
    /// THIN_PRISM_FISHEYE: equidistant mapping `(uu, vv) = theta / r (u, v)`, then radial up to
    /// `r^8`, tangential and thin-prism terms on `(uu, vv)`.
    ThinPrism {
        k: [f64; 4],
        p1: f64,
        p2: f64,
        sx1: f64,
        sy1: f64,
    },
    /// FOV (Devernay-Faugeras): `r_d = atan(2 r tan(omega / 2)) / omega`, with COLMAP's Taylor
    /// branches for small omega or radius.
    Fov { omega: f64 },
}

/// COLMAP's switch-over threshold (on omega^2 and r^2) for the FOV model's Taylor branches.
const FOV_EPSILON: f64 = 1e-4;
/// Largest Newton iteration count in unprojection (COLMAP uses 100 too).
const MAX_UNDISTORT_ITERATIONS: usize = 100;
/// Newton stops when the squared step (normalised units) falls below this (the error after a
/// step of 1e-12 is ~1e-24 with quadratic convergence).
const UNDISTORT_STEP_SQ_TOL: f64 = 1e-24;
/// Newton stops when the residual (normalised units; 1e-15 is 1e-12 px at f = 1000 px) is below
/// this.
const UNDISTORT_RESIDUAL_TOL: f64 = 1e-15;
/// An unprojected ray is accepted only if it re-projects to the input pixel within this.
const UNPROJECT_RESIDUAL_TOL_PX: f64 = 1e-6;

/// The serialised form of a [`Camera`] (for config files); converted through [`Camera::new`],
/// so deserialising validates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// Camera model (COLMAP name, e.g. `"SIMPLE_RADIAL"`).
    pub model: CameraModel,
    /// Image width, pixels.
    pub width_px: u32,
    /// Image height, pixels.
    pub height_px: u32,
    /// Parameters in COLMAP's order for the model.
    pub params: Vec<f64>,
}

/// [`Camera::project_with_jacobian_lanes`] of `N` points, lane by lane (structure of arrays).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProjectedLanes<const N: usize> {
    /// Whether lane `n` projects (the scalar function returns `Some`).
    pub valid: [bool; N],
    /// Pixel x and y per lane (meaningless where not valid).
    pub pixel: [[f64; N]; 2],
    /// Jacobian entries per lane, row-major: `d(x, y)/d(X, Y, Z)` as
    /// `[dx/dX, dx/dY, dx/dZ, dy/dX, dy/dY, dy/dZ]`.
    pub jacobian: [[f64; N]; 6],
}

impl<const N: usize> ProjectedLanes<N> {
    /// Lane `n` as [`Camera::project_with_jacobian`] returns it (`None` if not valid or out of
    /// range).
    #[inline]
    pub fn lane(&self, n: usize) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        if !self.valid.get(n).copied().unwrap_or(false) {
            return None;
        }
        let j = |r: usize| self.jacobian.get(r).and_then(|row| row.get(n)).copied();
        let px = Vector2::new(
            self.pixel[0].get(n).copied()?,
            self.pixel[1].get(n).copied()?,
        );
        #[rustfmt::skip]
        let jac = Matrix2x3::new(
            j(0)?, j(1)?, j(2)?,
            j(3)?, j(4)?, j(5)?,
        );
        Some((px, jac))
    }
}

/// A validated COLMAP camera: model, image size and parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CameraSpec", into = "CameraSpec")]
pub struct Camera {
    model: CameraModel,
    width_px: u32,
    height_px: u32,
    params: Vec<f64>,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    lens: Lens,
    /// Largest normalised undistorted radius `sqrt(u^2 + v^2)` up to which the radial
    /// distortion is monotonic (infinite if everywhere).
    max_radius: f64,
}

impl TryFrom<CameraSpec> for Camera {
    type Error = GeomError;
    fn try_from(spec: CameraSpec) -> Result<Self, Self::Error> {
        Camera::new(spec.model, spec.width_px, spec.height_px, spec.params)
    }
}

impl From<Camera> for CameraSpec {
    fn from(c: Camera) -> Self {
        CameraSpec {
            model: c.model,
            width_px: c.width_px,
            height_px: c.height_px,
            params: c.params,
        }
    }
}

impl Camera {
    /// A camera from COLMAP's model, image size and parameter vector (COLMAP order).
    ///
    /// Rejects a wrong parameter count, non-finite parameters, focal lengths `<= 0` and an empty
    /// image. A principal point outside the image is accepted (COLMAP only flags it as bogus).
    pub fn new(
        model: CameraModel,
        width_px: u32,
        height_px: u32,
        params: Vec<f64>,
    ) -> Result<Self, GeomError> {
        let names = model.param_names();
        if params.len() != names.len() {
            return Err(GeomError::WrongParamCount {
                model: model.name(),
                expected: names.len(),
                got: params.len(),
                order: model.params_info(),
            });
        }
        for (index, (&value, &name)) in params.iter().zip(names).enumerate() {
            if !value.is_finite() {
                return Err(GeomError::NonFiniteParam {
                    model: model.name(),
                    index,
                    name,
                    value,
                });
            }
        }
        for &index in model.focal_length_idxs() {
            let value = params.get(index).copied().unwrap_or(f64::NAN);
            if value.is_nan() || value <= 0.0 {
                return Err(GeomError::NonPositiveFocalLength {
                    model: model.name(),
                    index,
                    name: names.get(index).copied().unwrap_or("f"),
                    value,
                });
            }
        }
        if width_px == 0 || height_px == 0 {
            return Err(GeomError::EmptyImage {
                width_px,
                height_px,
            });
        }
        let (fx, fy, cx, cy, lens) = unpack(model, &params).ok_or(GeomError::WrongParamCount {
            model: model.name(),
            expected: names.len(),
            got: params.len(),
            order: model.params_info(),
        })?;
        let max_radius = monotonic_radius_limit(&lens);
        Ok(Self {
            model,
            width_px,
            height_px,
            params,
            fx,
            fy,
            cx,
            cy,
            lens,
            max_radius,
        })
    }

    /// The camera model.
    pub fn model(&self) -> CameraModel {
        self.model
    }

    /// Image width, pixels.
    pub fn width_px(&self) -> u32 {
        self.width_px
    }

    /// Image height, pixels.
    pub fn height_px(&self) -> u32 {
        self.height_px
    }

    /// Parameters in COLMAP's order.
    pub fn params(&self) -> &[f64] {
        &self.params
    }

    /// Focal lengths `(fx, fy)`, pixels (equal for single-focal models).
    pub fn focal_lengths_px(&self) -> (f64, f64) {
        (self.fx, self.fy)
    }

    /// Mean focal length, pixels (COLMAP's `ImageToWorldThreshold` divisor).
    pub fn mean_focal_length_px(&self) -> f64 {
        if self.model.has_single_focal() {
            self.fx
        } else {
            0.5 * (self.fx + self.fy)
        }
    }

    /// Principal point `(cx, cy)`, pixels, COLMAP convention.
    pub fn principal_point_px(&self) -> (f64, f64) {
        (self.cx, self.cy)
    }

    /// Largest normalised radius `sqrt((x/z)^2 + (y/z)^2)` that [`Camera::project`] accepts: the
    /// first radius at which the radial distortion stops increasing (infinite if it never does).
    pub fn max_normalized_radius(&self) -> f64 {
        self.max_radius
    }

    /// True if `pixel` lies inside the image rectangle `[0, width] x [0, height]`.
    pub fn contains_pixel(&self, pixel: &Vector2<f64>) -> bool {
        pixel.x >= 0.0
            && pixel.y >= 0.0
            && pixel.x <= f64::from(self.width_px)
            && pixel.y <= f64::from(self.height_px)
    }

    /// Point in the camera frame (x right, y down, z forward, metres) to pixel (COLMAP
    /// convention, first pixel centre at (0.5, 0.5)). `None` if `z <= 0`, any input is
    /// non-finite, or the point lies beyond [`Camera::max_normalized_radius`]. The pixel may lie
    /// outside the image.
    pub fn project(&self, point_in_cam: &Vector3<f64>) -> Option<Vector2<f64>> {
        let (u, v) = normalize(point_in_cam, self.max_radius)?;
        let (ud, vd) = distort_value(&self.lens, u, v);
        let px = Vector2::new(self.fx * ud + self.cx, self.fy * vd + self.cy);
        (px.x.is_finite() && px.y.is_finite()).then_some(px)
    }

    /// Pixel and its Jacobian `d(pixel)/d(point_in_cam)` (2x3, pixels per metre). Same domain as
    /// [`Camera::project`].
    pub fn project_with_jacobian(
        &self,
        point_in_cam: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        let (u, v) = normalize(point_in_cam, self.max_radius)?;
        let (ud, vd, j_dist) = distort_with_jacobian(&self.lens, u, v);
        let (px, j) = self.pixel_and_jacobian(ud, vd, &j_dist, u, v, point_in_cam.z);
        let px = Vector2::new(px[0], px[1]);
        #[rustfmt::skip]
        let jac = Matrix2x3::new(
            j[0], j[1], j[2],
            j[3], j[4], j[5],
        );
        (px.iter().chain(jac.iter()).all(|c| c.is_finite())).then_some((px, jac))
    }

    /// The pixel of the distorted normalised point `(ud, vd)` and the Jacobian
    /// `diag(fx, fy) * J_dist * d(u, v)/d(x, y, z)` (row-major), with
    /// `d(u, v)/d(x, y, z) = [[1/z, 0, -u/z], [0, 1/z, -v/z]]` multiplied out: the last step
    /// of [`Camera::project_with_jacobian`] and of its lane form.
    #[inline(always)]
    fn pixel_and_jacobian(
        &self,
        ud: f64,
        vd: f64,
        j_dist: &Matrix2<f64>,
        u: f64,
        v: f64,
        z: f64,
    ) -> ([f64; 2], [f64; 6]) {
        let px = [self.fx * ud + self.cx, self.fy * vd + self.cy];
        let inv_z = 1.0 / z;
        let (a, b) = (self.fx * inv_z, self.fy * inv_z);
        let (j00, j01, j10, j11) = (
            j_dist[(0, 0)],
            j_dist[(0, 1)],
            j_dist[(1, 0)],
            j_dist[(1, 1)],
        );
        let jac = [
            a * j00,
            a * j01,
            -a * (j00 * u + j01 * v),
            b * j10,
            b * j11,
            -b * (j10 * u + j11 * v),
        ];
        (px, jac)
    }

    /// [`Camera::project_with_jacobian`] of `N` points at once, each lane with exactly the
    /// operations of the scalar function in the same order (so the same bits), written as
    /// loops over the lanes that the compiler can turn into vector instructions (call it from
    /// a function compiled with wider vectors, e.g. AVX2, to get them). The lane form covers
    /// the non-rational Brown lenses (`SIMPLE_RADIAL`, `RADIAL`, `OPENCV`); for any other lens
    /// each lane calls the scalar function. [`ProjectedLanes::lane`] gives lane `n` as the
    /// scalar function's result.
    #[inline(always)]
    pub fn project_with_jacobian_lanes<const N: usize>(
        &self,
        points_in_cam: &[Vector3<f64>; N],
    ) -> ProjectedLanes<N> {
        let mut out = ProjectedLanes {
            valid: [false; N],
            pixel: [[0.0; N]; 2],
            jacobian: [[0.0; N]; 6],
        };
        let Lens::Brown {
            ref k,
            p1,
            p2,
            rational: false,
        } = self.lens
        else {
            for (n, p) in points_in_cam.iter().enumerate() {
                if let Some((px, j)) = self.project_with_jacobian(p) {
                    out.valid[n] = true;
                    out.pixel[0][n] = px.x;
                    out.pixel[1][n] = px.y;
                    for (r, row) in out.jacobian.chunks_exact_mut(3).enumerate() {
                        for (c, v) in row.iter_mut().enumerate() {
                            v[n] = j[(r, c)];
                        }
                    }
                }
            }
            return out;
        };
        for n in 0..N {
            let p = &points_in_cam[n];
            let (in_domain, u, v, r2) = normalize_lane(p, self.max_radius);
            // `distort::<true>` for a non-rational Brown lens: the same helpers.
            let (s, ds) = brown_radial(k, false, r2);
            let (ud, vd) = brown_colmap_value(u, v, r2, s, p1, p2);
            let j = brown_apply(u, v, s, ds, p1, p2).2;
            let (px, jac) = self.pixel_and_jacobian(ud, vd, &j, u, v, p.z);
            let finite = px[0].is_finite()
                && px[1].is_finite()
                && jac[0].is_finite()
                && jac[1].is_finite()
                && jac[2].is_finite()
                && jac[3].is_finite()
                && jac[4].is_finite()
                && jac[5].is_finite();
            out.valid[n] = in_domain && finite;
            out.pixel[0][n] = px[0];
            out.pixel[1][n] = px[1];
            for (dst, v) in out.jacobian.iter_mut().zip(jac) {
                dst[n] = v;
            }
        }
        out
    }

    /// Pixel (COLMAP convention) to the ray in the camera frame with `z = 1` (iterative
    /// undistortion). `None` for non-finite input, a pixel whose distortion cannot be inverted
    /// within [`Camera::max_normalized_radius`] (or, for fisheye models, at or beyond 90 degrees
    /// off-axis), or when Newton's method does not converge to within 1e-6 px.
    pub fn unproject(&self, pixel: &Vector2<f64>) -> Option<Vector3<f64>> {
        if !(pixel.x.is_finite() && pixel.y.is_finite()) {
            return None;
        }
        let ud = (pixel.x - self.cx) / self.fx;
        let vd = (pixel.y - self.cy) / self.fy;
        let (u, v) = match self.lens {
            Lens::Pinhole => (ud, vd),
            Lens::Brown { .. } => newton_undistort(&self.lens, ud, vd, ud, vd)?,
            Lens::Fov { omega } => {
                let (u0, v0) = fov_undistort(omega, ud, vd);
                newton_undistort(&self.lens, ud, vd, u0, v0)?
            }
            Lens::Fisheye { k } => fisheye_undistort(&k, ud, vd, self.max_radius)?,
            Lens::ThinPrism {
                k,
                p1,
                p2,
                sx1,
                sy1,
            } => {
                // COLMAP: undistort in the equidistant plane, then theta -> tan(theta).
                let (uu, vv) = newton_undistort_thin_prism(&k, p1, p2, sx1, sy1, ud, vd, ud, vd)?;
                let theta = (uu * uu + vv * vv).sqrt();
                if theta >= std::f64::consts::FRAC_PI_2 {
                    return None;
                }
                let theta_cos_theta = theta * theta.cos();
                if theta_cos_theta > f64::EPSILON {
                    let scale = theta.sin() / theta_cos_theta;
                    (uu * scale, vv * scale)
                } else {
                    (uu, vv)
                }
            }
        };
        if !(u.is_finite() && v.is_finite())
            || (u * u + v * v).sqrt() > self.max_radius * (1.0 + 1e-9)
        {
            return None;
        }
        // Accept only a true inverse of `project`.
        let (ud2, vd2) = distort_value(&self.lens, u, v);
        let (ex, ey) = (self.fx * (ud2 - ud), self.fy * (vd2 - vd));
        let err_px = (ex * ex + ey * ey).sqrt();
        (err_px <= UNPROJECT_RESIDUAL_TOL_PX).then(|| Vector3::new(u, v, 1.0))
    }
}

/// Splits the validated parameter vector into intrinsics and lens coefficients.
fn unpack(model: CameraModel, p: &[f64]) -> Option<(f64, f64, f64, f64, Lens)> {
    let brown = |k1: f64, k2: f64, p1: f64, p2: f64| Lens::Brown {
        k: [k1, k2, 0.0, 0.0, 0.0, 0.0],
        p1,
        p2,
        rational: false,
    };
    Some(match (model, p) {
        (CameraModel::SimplePinhole, &[f, cx, cy]) => (f, f, cx, cy, Lens::Pinhole),
        (CameraModel::Pinhole, &[fx, fy, cx, cy]) => (fx, fy, cx, cy, Lens::Pinhole),
        (CameraModel::SimpleRadial, &[f, cx, cy, k]) => (f, f, cx, cy, brown(k, 0.0, 0.0, 0.0)),
        (CameraModel::Radial, &[f, cx, cy, k1, k2]) => (f, f, cx, cy, brown(k1, k2, 0.0, 0.0)),
        (CameraModel::OpenCv, &[fx, fy, cx, cy, k1, k2, p1, p2]) => {
            (fx, fy, cx, cy, brown(k1, k2, p1, p2))
        }
        (CameraModel::FullOpenCv, &[fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6]) => (
            fx,
            fy,
            cx,
            cy,
            Lens::Brown {
                k: [k1, k2, k3, k4, k5, k6],
                p1,
                p2,
                rational: true,
            },
        ),
        (CameraModel::OpenCvFisheye, &[fx, fy, cx, cy, k1, k2, k3, k4]) => (
            fx,
            fy,
            cx,
            cy,
            Lens::Fisheye {
                k: [k1, k2, k3, k4],
            },
        ),
        (CameraModel::SimpleRadialFisheye, &[f, cx, cy, k]) => (
            f,
            f,
            cx,
            cy,
            Lens::Fisheye {
                k: [k, 0.0, 0.0, 0.0],
            },
        ),
        (CameraModel::RadialFisheye, &[f, cx, cy, k1, k2]) => (
            f,
            f,
            cx,
            cy,
            Lens::Fisheye {
                k: [k1, k2, 0.0, 0.0],
            },
        ),
        (CameraModel::Fov, &[fx, fy, cx, cy, omega]) => (fx, fy, cx, cy, Lens::Fov { omega }),
        (CameraModel::ThinPrismFisheye, &[fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1]) => (
            fx,
            fy,
            cx,
            cy,
            Lens::ThinPrism {
                k: [k1, k2, k3, k4],
                p1,
                p2,
                sx1,
                sy1,
            },
        ),
        _ => return None,
    })
}

/// `(x / z, y / z)` if the point is finite, in front of the camera and within `max_radius`.
#[inline]
fn normalize(p: &Vector3<f64>, max_radius: f64) -> Option<(f64, f64)> {
    let (in_domain, u, v, _) = normalize_lane(p, max_radius);
    in_domain.then_some((u, v))
}

/// [`normalize`] without branches: `(in domain, u, v, u² + v²)`, the values computed whether
/// or not the point is in the domain (finite, `z > 0`, `u² + v²` finite and within
/// `max_radius²`).
#[inline(always)]
fn normalize_lane(p: &Vector3<f64>, max_radius: f64) -> (bool, f64, f64, f64) {
    let u = p.x / p.z;
    let v = p.y / p.z;
    let r2 = u * u + v * v;
    let in_domain = p.x.is_finite()
        && p.y.is_finite()
        && p.z.is_finite()
        && p.z > 0.0
        && r2.is_finite()
        && r2 <= max_radius * max_radius;
    (in_domain, u, v, r2)
}

#[inline]
fn distort_value(lens: &Lens, u: f64, v: f64) -> (f64, f64) {
    let (ud, vd, _) = distort::<false>(lens, u, v);
    (ud, vd)
}

#[inline]
fn distort_with_jacobian(lens: &Lens, u: f64, v: f64) -> (f64, f64, Matrix2<f64>) {
    distort::<true>(lens, u, v)
}

/// Radial factor `s(r2)` and `ds/d(r2)` of the Brown model.
#[inline(always)]
fn brown_radial(k: &[f64; 6], rational: bool, r2: f64) -> (f64, f64) {
    let [k1, k2, k3, k4, k5, k6] = *k;
    if rational {
        let r4 = r2 * r2;
        let r6 = r4 * r2;
        let num = 1.0 + k1 * r2 + k2 * r4 + k3 * r6;
        let den = 1.0 + k4 * r2 + k5 * r4 + k6 * r6;
        let dnum = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4;
        let dden = k4 + 2.0 * k5 * r2 + 3.0 * k6 * r4;
        (num / den, (dnum * den - num * dden) / (den * den))
    } else {
        // COLMAP: radial = k1 r2 + k2 r2^2, u_d = u + u radial.
        (1.0 + k1 * r2 + k2 * r2 * r2, k1 + 2.0 * k2 * r2)
    }
}

/// The distorted point of a non-rational Brown lens (`s = 1 + radial`), evaluated exactly as
/// COLMAP does: `u + (u radial + tangential)`.
#[inline(always)]
fn brown_colmap_value(u: f64, v: f64, r2: f64, s: f64, p1: f64, p2: f64) -> (f64, f64) {
    let u2 = u * u;
    let v2 = v * v;
    let uv = u * v;
    let radial = s - 1.0;
    let ud = u + (u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2));
    let vd = v + (v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2));
    (ud, vd)
}

/// Brown-type distortion with radial factor `s`, `s' = ds/dr2`, tangential `p1, p2`.
#[inline(always)]
fn brown_apply(u: f64, v: f64, s: f64, ds: f64, p1: f64, p2: f64) -> (f64, f64, Matrix2<f64>) {
    let u2 = u * u;
    let v2 = v * v;
    let uv = u * v;
    let r2 = u2 + v2;
    let ud = u * s + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2);
    let vd = v * s + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2);
    let j = Matrix2::new(
        s + 2.0 * u2 * ds + 2.0 * p1 * v + 6.0 * p2 * u,
        2.0 * uv * ds + 2.0 * p1 * u + 2.0 * p2 * v,
        2.0 * uv * ds + 2.0 * p2 * v + 2.0 * p1 * u,
        s + 2.0 * v2 * ds + 2.0 * p2 * u + 6.0 * p1 * v,
    );
    (ud, vd, j)
}

/// `theta_d(theta) = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)` and its
/// derivative.
#[inline]
fn fisheye_theta_d(k: &[f64; 4], theta: f64) -> (f64, f64) {
    let [k1, k2, k3, k4] = *k;
    let t2 = theta * theta;
    let t4 = t2 * t2;
    let t6 = t4 * t2;
    let t8 = t4 * t4;
    let theta_d = theta * (1.0 + k1 * t2 + k2 * t4 + k3 * t6 + k4 * t8);
    let dtheta_d = 1.0 + 3.0 * k1 * t2 + 5.0 * k2 * t4 + 7.0 * k3 * t6 + 9.0 * k4 * t8;
    (theta_d, dtheta_d)
}

/// Radially symmetric map `(u, v) -> g(r) (u, v)` given `g` and `h = g'(r) / r`; Jacobian
/// `g I + h (u, v) (u, v)^T`.
#[inline]
fn radial_scale_jacobian(u: f64, v: f64, g: f64, h: f64) -> Matrix2<f64> {
    Matrix2::new(g + h * u * u, h * u * v, h * u * v, g + h * v * v)
}

/// Equidistant map `(u, v) -> atan(r) / r (u, v)` and its Jacobian (identity for `r <= eps`,
/// as in COLMAP).
#[inline]
fn equidistant<const JAC: bool>(u: f64, v: f64) -> (f64, f64, Matrix2<f64>) {
    let r2 = u * u + v * v;
    let r = r2.sqrt();
    if r > f64::EPSILON {
        let theta = r.atan();
        let g = theta / r;
        let j = if JAC {
            let h = (1.0 / (1.0 + r2) - g) / r2;
            radial_scale_jacobian(u, v, g, h)
        } else {
            Matrix2::identity()
        };
        (u * g, v * g, j)
    } else {
        (u, v, Matrix2::identity())
    }
}

/// COLMAP FOV distortion factor `f(r2)` (so `(u_d, v_d) = f (u, v)`) and `df/d(r2)`.
#[inline]
fn fov_factor(omega: f64, r2: f64) -> (f64, f64) {
    let omega2 = omega * omega;
    if omega2 < FOV_EPSILON {
        // COLMAP's Taylor branch, reproduced as written there (3.8 and later): its omega^2
        // terms carry the signs of the *undistortion* expansion (the true expansion of
        // atan(2 r tan(omega/2)) / (r omega) is 1 + omega^2/12 - omega^2 r^2/3). Kept because
        // COLMAP optimised the map with it; it only matters for omega < 0.01 (relative error
        // < 1e-4 at r = 1). `unproject` inverts this function exactly (Newton polish).
        (omega2 * r2 / 3.0 - omega2 / 12.0 + 1.0, omega2 / 3.0)
    } else if r2 < FOV_EPSILON {
        let t = (omega / 2.0).tan();
        (
            -2.0 * t * (4.0 * r2 * t * t - 3.0) / (3.0 * omega),
            -8.0 * t * t * t / (3.0 * omega),
        )
    } else {
        let r = r2.sqrt();
        let t2 = 2.0 * (omega / 2.0).tan();
        let a = (r * t2).atan();
        let da_dr = t2 / (1.0 + r2 * t2 * t2);
        let f = a / (r * omega);
        let df_dr = (da_dr * r - a) / (r2 * omega);
        (f, df_dr / (2.0 * r))
    }
}

/// COLMAP's analytic FOV undistortion (initial guess for the Newton polish).
fn fov_undistort(omega: f64, ud: f64, vd: f64) -> (f64, f64) {
    let omega2 = omega * omega;
    let r2 = ud * ud + vd * vd;
    let factor = if omega2 < FOV_EPSILON {
        omega2 * r2 / 3.0 - omega2 / 12.0 + 1.0
    } else if r2 < FOV_EPSILON {
        omega * (omega * omega * r2 + 3.0) / (6.0 * (omega / 2.0).tan())
    } else {
        let r = r2.sqrt();
        (r * omega).tan() / (r * 2.0 * (omega / 2.0).tan())
    };
    (ud * factor, vd * factor)
}

/// Thin-prism stage on the equidistant coordinates `(uu, vv)`.
#[inline]
#[allow(clippy::too_many_arguments)]
fn thin_prism_stage(
    k: &[f64; 4],
    p1: f64,
    p2: f64,
    sx1: f64,
    sy1: f64,
    uu: f64,
    vv: f64,
) -> (f64, f64, Matrix2<f64>) {
    let [k1, k2, k3, k4] = *k;
    let r2 = uu * uu + vv * vv;
    let r4 = r2 * r2;
    let r6 = r4 * r2;
    let s = 1.0 + k1 * r2 + k2 * r4 + k3 * r6 + k4 * r6 * r2;
    let ds = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4 + 4.0 * k4 * r6;
    let (xd, yd, mut j) = brown_apply(uu, vv, s, ds, p1, p2);
    j[(0, 0)] += 2.0 * sx1 * uu;
    j[(0, 1)] += 2.0 * sx1 * vv;
    j[(1, 0)] += 2.0 * sy1 * uu;
    j[(1, 1)] += 2.0 * sy1 * vv;
    (xd + sx1 * r2, yd + sy1 * r2, j)
}

/// Distortion in normalised coordinates, `(u, v) -> (u_d, v_d)`, and (if `JAC`) its 2x2
/// Jacobian (identity otherwise).
#[inline]
fn distort<const JAC: bool>(lens: &Lens, u: f64, v: f64) -> (f64, f64, Matrix2<f64>) {
    match *lens {
        Lens::Pinhole => (u, v, Matrix2::identity()),
        Lens::Brown {
            ref k,
            p1,
            p2,
            rational,
        } => {
            let r2 = u * u + v * v;
            let (s, ds) = brown_radial(k, rational, r2);
            if !rational {
                let (ud, vd) = brown_colmap_value(u, v, r2, s, p1, p2);
                let j = if JAC {
                    brown_apply(u, v, s, ds, p1, p2).2
                } else {
                    Matrix2::identity()
                };
                (ud, vd, j)
            } else {
                brown_apply(u, v, s, ds, p1, p2)
            }
        }
        Lens::Fisheye { ref k } => {
            let r2 = u * u + v * v;
            let r = r2.sqrt();
            if r > f64::EPSILON {
                let theta = r.atan();
                let (theta_d, dtheta_d) = fisheye_theta_d(k, theta);
                let g = theta_d / r;
                let j = if JAC {
                    // g'(r) = (theta_d'(theta) / (1 + r^2) - g) / r; h = g' / r.
                    let h = (dtheta_d / (1.0 + r2) - g) / r2;
                    radial_scale_jacobian(u, v, g, h)
                } else {
                    Matrix2::identity()
                };
                (u * g, v * g, j)
            } else {
                (u, v, Matrix2::identity())
            }
        }
        Lens::ThinPrism {
            ref k,
            p1,
            p2,
            sx1,
            sy1,
        } => {
            let (uu, vv, j_eq) = equidistant::<JAC>(u, v);
            let (ud, vd, j_tp) = thin_prism_stage(k, p1, p2, sx1, sy1, uu, vv);
            (ud, vd, if JAC { j_tp * j_eq } else { j_tp })
        }
        Lens::Fov { omega } => {
            let r2 = u * u + v * v;
            let (f, df) = fov_factor(omega, r2);
            let j = if JAC {
                radial_scale_jacobian(u, v, f, 2.0 * df)
            } else {
                Matrix2::identity()
            };
            (u * f, v * f, j)
        }
    }
}

/// Newton's method for `D(u, v) = (ud, vd)` from `(u0, v0)` with the analytic Jacobian.
fn newton_undistort(lens: &Lens, ud: f64, vd: f64, u0: f64, v0: f64) -> Option<(f64, f64)> {
    newton_2d(ud, vd, u0, v0, |u, v| distort_with_jacobian(lens, u, v))
}

#[allow(clippy::too_many_arguments)]
fn newton_undistort_thin_prism(
    k: &[f64; 4],
    p1: f64,
    p2: f64,
    sx1: f64,
    sy1: f64,
    ud: f64,
    vd: f64,
    u0: f64,
    v0: f64,
) -> Option<(f64, f64)> {
    newton_2d(ud, vd, u0, v0, |u, v| {
        thin_prism_stage(k, p1, p2, sx1, sy1, u, v)
    })
}

fn newton_2d(
    ud: f64,
    vd: f64,
    u0: f64,
    v0: f64,
    f: impl Fn(f64, f64) -> (f64, f64, Matrix2<f64>),
) -> Option<(f64, f64)> {
    let mut u = u0;
    let mut v = v0;
    for _ in 0..MAX_UNDISTORT_ITERATIONS {
        let (du, dv, j) = f(u, v);
        let res = Vector2::new(du - ud, dv - vd);
        if res.amax() < UNDISTORT_RESIDUAL_TOL {
            break;
        }
        let step = j.try_inverse()? * res;
        u -= step.x;
        v -= step.y;
        if !(u.is_finite() && v.is_finite()) {
            return None;
        }
        if step.norm_squared() < UNDISTORT_STEP_SQ_TOL {
            break;
        }
    }
    Some((u, v))
}

/// Fisheye undistortion through the theta mapping: solve `theta_d(theta) = |(ud, vd)|` by
/// Newton's method, then `r = tan(theta)`.
fn fisheye_undistort(k: &[f64; 4], ud: f64, vd: f64, max_radius: f64) -> Option<(f64, f64)> {
    let rd = (ud * ud + vd * vd).sqrt();
    if rd <= f64::EPSILON {
        return Some((ud, vd));
    }
    let theta_max = if max_radius.is_finite() {
        max_radius.atan()
    } else {
        std::f64::consts::FRAC_PI_2
    };
    let mut theta = rd.min(theta_max);
    for _ in 0..MAX_UNDISTORT_ITERATIONS {
        let (theta_d, dtheta_d) = fisheye_theta_d(k, theta);
        if dtheta_d.is_nan() || dtheta_d <= 0.0 {
            return None;
        }
        let step = (theta_d - rd) / dtheta_d;
        theta = (theta - step).clamp(0.0, theta_max);
        if step.abs() < 1e-14 {
            break;
        }
    }
    if theta >= std::f64::consts::FRAC_PI_2 {
        return None;
    }
    let scale = theta.tan() / rd;
    Some((ud * scale, vd * scale))
}

/// Radial profile derivative `d r_d / d r` of the lens at undistorted radius `r` (radial part
/// only: tangential and thin-prism terms are small and ignored here); negative where the
/// profile is not increasing or the radial factor is not positive.
fn radial_derivative(lens: &Lens, r: f64) -> f64 {
    match *lens {
        Lens::Pinhole | Lens::Fov { .. } => 1.0,
        Lens::Brown {
            ref k, rational, ..
        } => {
            let r2 = r * r;
            let (s, ds) = brown_radial(k, rational, r2);
            if s > 0.0 {
                s + 2.0 * r2 * ds
            } else {
                // Past a zero or a pole of the radial factor (FULL_OPENCV's denominator): the
                // derivative may be positive on both sides of a pole, the profile is not.
                -1.0
            }
        }
        Lens::Fisheye { ref k } => {
            let (_, dtheta_d) = fisheye_theta_d(k, r.atan());
            dtheta_d / (1.0 + r * r)
        }
        Lens::ThinPrism { ref k, .. } => {
            let theta = r.atan();
            let t2 = theta * theta;
            let [k1, k2, k3, k4] = *k;
            let s = 1.0 + k1 * t2 + k2 * t2 * t2 + k3 * t2 * t2 * t2 + k4 * t2 * t2 * t2 * t2;
            let ds = k1 + 2.0 * k2 * t2 + 3.0 * k3 * t2 * t2 + 4.0 * k4 * t2 * t2 * t2;
            (s + 2.0 * t2 * ds) / (1.0 + r * r)
        }
    }
}

/// First undistorted radius at which the radial distortion stops increasing (scan on a
/// geometric grid from 1e-4 to 1e4, then bisection); infinite if it increases throughout.
fn monotonic_radius_limit(lens: &Lens) -> f64 {
    if matches!(lens, Lens::Pinhole | Lens::Fov { .. }) {
        return f64::INFINITY;
    }
    const R_MIN: f64 = 1e-4;
    const R_MAX: f64 = 1e4;
    const STEPS: usize = 1600;
    let ratio = (R_MAX / R_MIN).powf(1.0 / STEPS as f64);
    let ok = |r: f64| {
        let d = radial_derivative(lens, r);
        d.is_finite() && d > 0.0
    };
    if !ok(0.0) {
        return 0.0;
    }
    let mut lo = 0.0;
    let mut r = R_MIN;
    for _ in 0..=STEPS {
        if !ok(r) {
            let mut hi = r;
            for _ in 0..80 {
                let mid = 0.5 * (lo + hi);
                if ok(mid) {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            return lo;
        }
        lo = r;
        r *= ratio;
    }
    f64::INFINITY
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_ids_names_and_param_counts_match_colmap() {
        let expected = [
            ("SIMPLE_PINHOLE", 3),
            ("PINHOLE", 4),
            ("SIMPLE_RADIAL", 4),
            ("RADIAL", 5),
            ("OPENCV", 8),
            ("OPENCV_FISHEYE", 8),
            ("FULL_OPENCV", 12),
            ("FOV", 5),
            ("SIMPLE_RADIAL_FISHEYE", 4),
            ("RADIAL_FISHEYE", 5),
            ("THIN_PRISM_FISHEYE", 12),
        ];
        for (id, (name, n)) in expected.iter().enumerate() {
            let id = i32::try_from(id).unwrap_or(-1);
            let m = CameraModel::from_colmap_id(id).unwrap_or(CameraModel::SimplePinhole);
            assert_eq!(m.colmap_id(), id);
            assert_eq!(m.name(), *name);
            assert_eq!(m.num_params(), *n);
            assert_eq!(CameraModel::from_name(name), Ok(m));
            assert_eq!(m.params_info().split(", ").count(), *n);
        }
        assert!(CameraModel::from_colmap_id(11).is_err());
        assert!(CameraModel::from_colmap_id(-1).is_err());
        assert!(CameraModel::from_name("simple_radial").is_err());
    }

    #[test]
    fn lane_projection_equals_the_scalar_one_bit_for_bit() {
        use CameraModel::*;
        let cameras = [
            Camera::new(SimpleRadial, 1280, 720, vec![1000.0, 641.3, 359.7, -0.05]),
            Camera::new(Radial, 1280, 720, vec![900.0, 640.0, 360.0, 0.02, -0.01]),
            Camera::new(
                OpenCv,
                1280,
                720,
                vec![900.0, 910.0, 640.0, 360.0, -0.1, 0.03, 1e-3, -2e-3],
            ),
            // Not a lane lens: the lanes call the scalar function.
            Camera::new(
                OpenCvFisheye,
                1280,
                720,
                vec![500.0, 500.0, 640.0, 360.0, 0.01, 0.0, 0.0, 0.0],
            ),
        ];
        let mut s = 0x1234_5678_u64;
        let mut rnd = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let bits = |r: &Option<(Vector2<f64>, Matrix2x3<f64>)>| {
            r.map(|(p, j)| {
                p.iter()
                    .chain(j.iter())
                    .map(|v| v.to_bits())
                    .collect::<Vec<_>>()
            })
        };
        for cam in cameras.iter().map(|c| c.as_ref().expect("valid camera")) {
            let (mut some, mut none) = (0, 0);
            for k in 0..2000 {
                let pts: [Vector3<f64>; 4] = std::array::from_fn(|n| match (k * 4 + n) % 23 {
                    0 => Vector3::new(0.1, 0.2, -1.0),
                    1 => Vector3::new(f64::NAN, 0.0, 2.0),
                    2 => Vector3::new(5.0, 4.0, 0.1), // far off-axis
                    3 => Vector3::new(0.0, 0.0, 0.0),
                    _ => Vector3::new(rnd() * 8.0 - 4.0, rnd() * 5.0 - 2.5, 0.5 + rnd() * 20.0),
                });
                let lanes = cam.project_with_jacobian_lanes(&pts);
                let one = cam.project_with_jacobian_lanes(&[pts[0]]);
                assert_eq!(bits(&one.lane(0)), bits(&lanes.lane(0)));
                assert_eq!(lanes.lane(4), None);
                for (n, p) in pts.iter().enumerate() {
                    let want = cam.project_with_jacobian(p);
                    let got = lanes.lane(n);
                    assert_eq!(bits(&got), bits(&want), "{:?} {p:?}", cam.model());
                    if want.is_some() {
                        some += 1;
                    } else {
                        none += 1;
                    }
                }
            }
            assert!(some > 5000 && none > 1000, "{some} projected, {none} not");
        }
    }

    #[test]
    fn camera_new_rejects_bad_parameters() {
        use CameraModel::*;
        assert!(matches!(
            Camera::new(SimpleRadial, 10, 10, vec![1.0, 2.0, 3.0]),
            Err(GeomError::WrongParamCount {
                expected: 4,
                got: 3,
                ..
            })
        ));
        assert!(matches!(
            Camera::new(Pinhole, 10, 10, vec![1.0, f64::NAN, 3.0, 4.0]),
            Err(GeomError::NonFiniteParam { index: 1, .. })
        ));
        assert!(matches!(
            Camera::new(Pinhole, 10, 10, vec![1.0, -1.0, 3.0, 4.0]),
            Err(GeomError::NonPositiveFocalLength { index: 1, .. })
        ));
        assert!(matches!(
            Camera::new(SimplePinhole, 0, 10, vec![1.0, 3.0, 4.0]),
            Err(GeomError::EmptyImage { .. })
        ));
        assert!(Camera::new(SimplePinhole, 10, 10, vec![1.0, 3.0, 4.0]).is_ok());
    }

    #[test]
    fn simple_radial_matches_fixture_formula() {
        // camera.json of the chimney fixture: f = 1000, cx = 641.3, cy = 358.7, k = -0.035.
        let cam = Camera::new(
            CameraModel::SimpleRadial,
            1280,
            720,
            vec![1000.0, 641.3, 358.7, -0.035],
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let p = Vector3::new(0.4, -0.25, 2.0);
        let (x, y) = (0.2, -0.125);
        let s = 1.0 - 0.035 * (x * x + y * y);
        let px = cam
            .project(&p)
            .unwrap_or_else(|| Vector2::new(f64::NAN, 0.0));
        assert!((px.x - (1000.0 * s * x + 641.3)).abs() < 1e-9);
        assert!((px.y - (1000.0 * s * y + 358.7)).abs() < 1e-9);
        assert!(cam.project(&Vector3::new(0.0, 0.0, 0.0)).is_none());
        assert!(cam.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        // Fold-over guard at r = 1 / sqrt(3 * 0.035).
        let r_max = 1.0 / (3.0f64 * 0.035).sqrt();
        assert!((cam.max_normalized_radius() - r_max).abs() < 1e-6);
        assert!(cam.project(&Vector3::new(r_max * 1.01, 0.0, 1.0)).is_none());
    }

    #[test]
    fn serde_round_trip_validates() {
        let cam = Camera::new(
            CameraModel::Pinhole,
            640,
            480,
            vec![500.0, 501.0, 320.0, 240.0],
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let s = serde_json::to_string(&cam).unwrap_or_default();
        assert!(s.contains("\"PINHOLE\""), "{s}");
        let back: Camera = serde_json::from_str(&s).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(back, cam);
        let bad = r#"{"model":"PINHOLE","width_px":640,"height_px":480,"params":[1,2,3]}"#;
        assert!(serde_json::from_str::<Camera>(bad).is_err());
    }
}
