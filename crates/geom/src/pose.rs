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
