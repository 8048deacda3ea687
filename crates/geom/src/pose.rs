//! Rigid transforms with their frames in the type.
//!
//! `Pose<B, A>` maps coordinates in frame `A` to frame `B`: `x_b = rotation * x_a + translation`
//! (read it "B from A"). Composition only type-checks when the frames line up:
//! `Pose<C, B>::compose(&Pose<B, A>) -> Pose<C, A>`.
//!
//! A COLMAP image pose (`images.txt` QW QX QY QZ TX TY TZ) is `Pose<Camera, World>`
//! (`cam_from_world`); the camera centre in the world is [`Pose::center_in_a`].

use std::fmt;
use std::marker::PhantomData;

use nalgebra::{Rotation3, UnitQuaternion, Vector3};

use crate::rotation::quat_from_wxyz;
use crate::GeomError;

/// Frame marker: the map's world frame = local East-North-Up at the map origin, metres.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct World;
/// Frame marker: camera frame, x right, y down, z forward (optical axis), metres.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Camera;
/// Frame marker: vehicle body frame, PX4 FRD (x forward, y right, z down), metres.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Body;
/// Frame marker: local North-East-Down at the map origin, metres.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ned;
/// Frame marker: local East-North-Up at the map origin, metres (same axes as [`World`]; use
/// `Enu` where the frame comes from telemetry rather than the map).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Enu;
/// Frame marker: Earth-centred, Earth-fixed, metres.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ecef;

/// Rigid transform `B <- A`: `x_b = rotation * x_a + translation` (metres).
pub struct Pose<B, A> {
    /// Rotation `R_b_from_a`.
    pub rotation: UnitQuaternion<f64>,
    /// Translation `t_b_from_a`, metres: the origin of `A` expressed in `B`.
    pub translation: Vector3<f64>,
    _m: PhantomData<fn() -> (B, A)>,
}

// Manual impls: derives would needlessly require the marker types to implement the traits.
impl<B, A> Clone for Pose<B, A> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<B, A> Copy for Pose<B, A> {}
impl<B, A> PartialEq for Pose<B, A> {
    fn eq(&self, other: &Self) -> bool {
        self.rotation == other.rotation && self.translation == other.translation
    }
}
impl<B, A> fmt::Debug for Pose<B, A> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let b = std::any::type_name::<B>()
            .rsplit("::")
            .next()
            .unwrap_or("?");
        let a = std::any::type_name::<A>()
            .rsplit("::")
            .next()
            .unwrap_or("?");
        let q = &self.rotation;
        let t = &self.translation;
        write!(
            f,
            "Pose<{b}, {a}> {{ q_wxyz: [{}, {}, {}, {}], t_m: [{}, {}, {}] }}",
            q.w, q.i, q.j, q.k, t.x, t.y, t.z
        )
    }
}

impl<B, A> Default for Pose<B, A> {
    fn default() -> Self {
        Self::identity()
    }
}

impl<B, A> Pose<B, A> {
    /// A pose from `R_b_from_a` and `t_b_from_a` (metres).
    pub fn new(rotation: UnitQuaternion<f64>, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
            _m: PhantomData,
        }
    }

    /// The identity transform.
    pub fn identity() -> Self {
        Self::new(UnitQuaternion::identity(), Vector3::zeros())
    }

    /// A pose from a Hamilton `(w, x, y, z)` quaternion and a translation, as COLMAP stores
    /// image poses (`QW QX QY QZ TX TY TZ`, world-to-camera). Normalises the quaternion; rejects
    /// non-finite values and a zero quaternion.
    pub fn from_wxyz_translation(q_wxyz: [f64; 4], t: [f64; 3]) -> Result<Self, GeomError> {
        let rotation = quat_from_wxyz(q_wxyz)?;
        if t.iter().any(|c| !c.is_finite()) {
            return Err(GeomError::NonFiniteVector {
                what: "pose translation",
                value: t,
            });
        }
        Ok(Self::new(rotation, Vector3::new(t[0], t[1], t[2])))
    }

    /// Rotation matrix `R_b_from_a`.
    pub fn rotation_matrix(&self) -> Rotation3<f64> {
        self.rotation.to_rotation_matrix()
    }

    /// `x_b = R x_a + t` for a point in `A` (metres).
    pub fn transform_point(&self, point_in_a: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * point_in_a + self.translation
    }

    /// `v_b = R v_a` for a direction in `A` (no translation).
    pub fn transform_vector(&self, vector_in_a: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * vector_in_a
    }

    /// The inverse transform `A <- B`.
    pub fn inverse(&self) -> Pose<A, B> {
        let rot_inv = self.rotation.inverse();
        Pose::new(rot_inv, -(rot_inv * self.translation))
    }

    /// `self ∘ other`: first `other` (`A <- C`), then `self` (`B <- A`), giving `B <- C`.
    pub fn compose<C>(&self, other: &Pose<A, C>) -> Pose<B, C> {
        Pose::new(
            self.rotation * other.rotation,
            self.rotation * other.translation + self.translation,
        )
    }

    /// Position of `B`'s origin expressed in `A` (metres): `-R^T t`. For a COLMAP
    /// `Pose<Camera, World>` this is the camera centre in the world.
    pub fn center_in_a(&self) -> Vector3<f64> {
        -(self.rotation.inverse() * self.translation)
    }
}

impl Pose<World, Body> {
    /// Vehicle pose in the world (ENU) frame from telemetry: body position in ENU metres and
    /// the PX4 attitude `q_ned_from_body` (body FRD -> NED, as `ATTITUDE_QUATERNION` sends it).
    /// `R_world_from_body = R_enu_from_ned * R_ned_from_body`.
    pub fn world_from_body(
        body_position_enu_m: &Vector3<f64>,
        q_ned_from_body: &UnitQuaternion<f64>,
    ) -> Self {
        Pose::new(
            crate::rotation::quat_enu_from_ned() * q_ned_from_body,
            *body_position_enu_m,
        )
    }
}

/// A fixed camera mount on the vehicle (`rig.toml`): `v_body = R_body_from_camera v_camera`,
/// camera optical centre at `lever_arm_body_m` in body FRD coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraMount {
    /// Rotation camera -> body (`R_body_camera`; its columns are the camera axes in body
    /// coordinates).
    pub rot_body_from_camera: UnitQuaternion<f64>,
    /// Camera optical centre in body FRD coordinates, metres.
    pub lever_arm_body_m: Vector3<f64>,
}

impl CameraMount {
    /// A mount from `R_body_camera` as row-major rows (as `rig.toml` writes it) and the lever
    /// arm (camera centre in body FRD, metres). Validates the matrix
    /// ([`crate::rotation::rot_from_rows`]) and the lever arm (finite).
    pub fn from_rows(
        rot_body_from_camera_rows: [[f64; 3]; 3],
        lever_arm_body_m: [f64; 3],
    ) -> Result<Self, GeomError> {
        let rot = crate::rotation::rot_from_rows(rot_body_from_camera_rows, "R_body_camera")?;
        if lever_arm_body_m.iter().any(|c| !c.is_finite()) {
            return Err(GeomError::NonFiniteVector {
                what: "lever_arm_body_m",
                value: lever_arm_body_m,
            });
        }
        Ok(Self {
            rot_body_from_camera: UnitQuaternion::from_rotation_matrix(&rot),
            lever_arm_body_m: Vector3::from(lever_arm_body_m),
        })
    }

    /// The mount as a transform `Body <- Camera`.
    pub fn body_from_camera(&self) -> Pose<Body, Camera> {
        Pose::new(self.rot_body_from_camera, self.lever_arm_body_m)
    }

    /// Camera pose in the world from the vehicle pose:
    /// `R_enu_camera = R_enu_ned R_ned_body R_body_camera`,
    /// `C_enu = p_body_enu + R_enu_ned R_ned_body lever_arm`.
    pub fn world_from_camera(&self, world_from_body: &Pose<World, Body>) -> Pose<World, Camera> {
        world_from_body.compose(&self.body_from_camera())
    }

    /// COLMAP-style `cam_from_world` from the vehicle pose (inverse of
    /// [`CameraMount::world_from_camera`]).
    pub fn cam_from_world(&self, world_from_body: &Pose<World, Body>) -> Pose<Camera, World> {
        self.world_from_camera(world_from_body).inverse()
    }
}
