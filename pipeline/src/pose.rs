//! Rigid transforms typed by the frames they map (DESIGN §2), and the one definition of the
//! world frame W.
//!
//! A [`Pose<To, From>`] maps coordinates in frame `From` into frame `To` (`p_To = T p_From`),
//! so `Pose<World, Camera>` is `T_WC` and `Pose<Camera, Scanner>` the extrinsic (R, T).
//! Composition only type-checks when the frames chain, and the inverse swaps them:
//!
//! ```
//! use flyscan_pipeline::pose::{Camera, Pose, Scanner, World};
//! let t_world_camera = Pose::<World, Camera>::identity();
//! let extrinsic_camera_scanner = Pose::<Camera, Scanner>::identity();
//! let t_world_scanner: Pose<World, Scanner> = t_world_camera * extrinsic_camera_scanner;
//! let _back: Pose<Scanner, World> = t_world_scanner.inverse();
//! ```
//!
//! A pose of the camera in the world cannot be used where the extrinsic is expected, nor
//! composed the wrong way round:
//!
//! ```compile_fail
//! use flyscan_pipeline::pose::{Camera, Pose, Scanner, World};
//! let t_world_camera = Pose::<World, Camera>::identity();
//! let extrinsic_camera_scanner = Pose::<Camera, Scanner>::identity();
//! // Scanner → Camera then World → Camera: the frames do not chain.
//! let _ = extrinsic_camera_scanner * t_world_camera;
//! ```
//!
//! ```compile_fail
//! use flyscan_pipeline::pose::{Camera, Pose, Scanner, World};
//! fn needs_extrinsic(_: &Pose<Camera, Scanner>) {}
//! needs_extrinsic(&Pose::<World, Camera>::identity());
//! ```
//!
//! The numeric internals (solvers, splines, ICP) work on bare `Isometry3<f64>`; they cross
//! into and out of the typed world through [`Pose::from_isometry_unchecked`] and
//! [`Pose::isometry`], the two places to grep for when a frame looks wrong.

use crate::frames::FrameInfo;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use std::marker::PhantomData;
use std::ops::Mul;

/// A coordinate frame of DESIGN §2, as a type: it carries no data, only the name.
pub trait Frame: Copy + Default + fmt::Debug + PartialEq + Send + Sync + 'static {
    /// The frame's short name, for messages.
    const NAME: &'static str;
}

macro_rules! frames {
    ($($(#[$doc:meta])* $name:ident = $short:literal;)*) => {$(
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
        pub struct $name;
        impl Frame for $name {
            const NAME: &'static str = $short;
        }
    )*};
}

frames! {
    /// W: the camera frame C at the first frame's exposure midpoint ([`world_frame_time`]);
    /// every estimated trajectory is the identity there. A rectified cloud is in W.
    World = "W";
    /// C: the panoramic camera's centre, z up, x toward the panorama's centre column. The
    /// body frame: a trajectory holds `T_WC(t)`.
    Camera = "C";
    /// L: the scanner's optical centre, z along the head's rotation axis.
    Scanner = "L";
    /// S: the simulator's scene frame, in which its truth is given (`T_SC(t)`).
    Scene = "S";
    /// An alignment's frame: that of its first input (its W, or a static scan's own frame).
    Reference = "ref";
    /// One alignment input's own frame (its W, or a static scan's own frame).
    Input = "in";
}

/// The one definition of the world frame's time: W is the camera frame C at the first frame's
/// exposure midpoint (the instant its panorama stands for). None without frames (W is then a
/// given trajectory's own frame).
pub fn world_frame_time(frames: &[FrameInfo]) -> Option<f64> {
    frames.first().map(FrameInfo::t_mid_s)
}

/// A rigid transform from frame `From` into frame `To`: `p_To = R p_From + t`.
pub struct Pose<To, From> {
    iso: Isometry3<f64>,
    frames: PhantomData<fn() -> (To, From)>,
}

impl<To, From> Pose<To, From> {
    /// The identity: `To` and `From` coincide.
    pub fn identity() -> Self {
        Self::from_isometry_unchecked(Isometry3::identity())
    }

    /// A transform the caller asserts maps `From` into `To`: the way in from numeric code.
    pub const fn from_isometry_unchecked(iso: Isometry3<f64>) -> Self {
        Pose {
            iso,
            frames: PhantomData,
        }
    }

    /// The bare transform, for numeric code that does its own frame bookkeeping.
    pub const fn isometry(&self) -> &Isometry3<f64> {
        &self.iso
    }

    /// The same transform said to map other frames: for a frame that is another's by
    /// definition (a given trajectory's frame taken as W), never to silence a mismatch.
    pub const fn relabel_unchecked<To2, From2>(self) -> Pose<To2, From2> {
        Pose::from_isometry_unchecked(self.iso)
    }

    /// A transform from a `[w, x, y, z]` quaternion (normalised here) and a translation.
    pub fn from_wxyz(rotation_wxyz: [f64; 4], translation: [f64; 3]) -> Self {
        Self::from_isometry_unchecked(crate::geometry::isometry_from_wxyz(
            rotation_wxyz,
            translation,
        ))
    }

    /// The `[w, x, y, z]` quaternion (w ≥ 0) and translation.
    pub fn to_wxyz(&self) -> ([f64; 4], [f64; 3]) {
        crate::geometry::isometry_to_wxyz(&self.iso)
    }

    /// The inverse, from `To` back into `From`.
    pub fn inverse(&self) -> Pose<From, To> {
        Pose::from_isometry_unchecked(self.iso.inverse())
    }

    /// The rotation part R.
    pub fn rotation(&self) -> &UnitQuaternion<f64> {
        &self.iso.rotation
    }

    /// The translation part t: the origin of `From` in `To`.
    pub fn translation(&self) -> &Vector3<f64> {
        &self.iso.translation.vector
    }

    /// A point of `From` in `To`.
    pub fn transform_point(&self, p: &Point3<f64>) -> Point3<f64> {
        self.iso * p
    }

    /// A point given as an array (columnar point storage), `From` into `To`.
    pub fn transform_array(&self, p: &[f64; 3]) -> [f64; 3] {
        crate::geometry::transform_point(&self.iso, p)
    }

    /// Interpolates towards `other` (same frames): linear in translation, slerp in rotation;
    /// `s` in [0, 1].
    pub fn interpolate(&self, other: &Self, s: f64) -> Self {
        Self::from_isometry_unchecked(crate::geometry::interpolate_pose(&self.iso, &other.iso, s))
    }

    /// The pose moved by a 6-vector increment `[ω, v]` (the workspace's one ordering, see
    /// [`crate::geometry::apply_increment`]); the frames are the same.
    pub fn apply_increment(&self, delta: &[f64; 6]) -> Self {
        Self::from_isometry_unchecked(crate::geometry::apply_increment(&self.iso, delta))
    }

    /// Whether every component is finite.
    pub fn is_finite(&self) -> bool {
        self.iso.translation.vector.iter().all(|v| v.is_finite())
            && self.iso.rotation.coords.iter().all(|v| v.is_finite())
    }

    /// A pose from a rotation and a translation.
    pub fn from_parts(translation: Vector3<f64>, rotation: UnitQuaternion<f64>) -> Self {
        Self::from_isometry_unchecked(Isometry3::from_parts(
            Translation3::from(translation),
            rotation,
        ))
    }
}

impl<X> Pose<World, X> {
    /// `T_WX` from the camera's pose in X at W's time ([`world_frame_time`]): W is that camera
    /// frame, so this is its inverse. The one way a trajectory in another frame (the truth's
    /// scene, a spline's start) is put in W.
    pub fn world_at(t_x_camera_at_world_time: &Pose<X, Camera>) -> Self {
        Pose::from_isometry_unchecked(t_x_camera_at_world_time.iso.inverse())
    }
}

impl<To, From> Clone for Pose<To, From> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<To, From> Copy for Pose<To, From> {}

impl<To, From> PartialEq for Pose<To, From> {
    fn eq(&self, other: &Self) -> bool {
        self.iso == other.iso
    }
}

impl<To, From> Default for Pose<To, From> {
    fn default() -> Self {
        Self::identity()
    }
}

impl<To: Frame, From: Frame> fmt::Debug for Pose<To, From> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Pose<{}, {}>({:?})", To::NAME, From::NAME, self.iso)
    }
}

/// On disk exactly as the bare `Isometry3<f64>` it wraps: the frames are the type's, not the
/// file's.
impl<To, From> Serialize for Pose<To, From> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.iso.serialize(serializer)
    }
}

impl<'de, To, From> Deserialize<'de> for Pose<To, From> {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        Isometry3::deserialize(deserializer).map(Self::from_isometry_unchecked)
    }
}

/// `T_AB · T_BC = T_AC`: only poses whose frames chain compose.
impl<A, B, C> Mul<Pose<B, C>> for Pose<A, B> {
    type Output = Pose<A, C>;
    fn mul(self, rhs: Pose<B, C>) -> Pose<A, C> {
        Pose::from_isometry_unchecked(self.iso * rhs.iso)
    }
}

impl<A, B, C> Mul<&Pose<B, C>> for &Pose<A, B> {
    type Output = Pose<A, C>;
    fn mul(self, rhs: &Pose<B, C>) -> Pose<A, C> {
        Pose::from_isometry_unchecked(self.iso * rhs.iso)
    }
}

impl<A, B, C> Mul<&Pose<B, C>> for Pose<A, B> {
    type Output = Pose<A, C>;
    fn mul(self, rhs: &Pose<B, C>) -> Pose<A, C> {
        Pose::from_isometry_unchecked(self.iso * rhs.iso)
    }
}

impl<A, B, C> Mul<Pose<B, C>> for &Pose<A, B> {
    type Output = Pose<A, C>;
    fn mul(self, rhs: Pose<B, C>) -> Pose<A, C> {
        Pose::from_isometry_unchecked(self.iso * rhs.iso)
    }
}

/// A point of `From` mapped into `To` (points carry no frame type: the pose's name says it).
impl<To, From> Mul<Point3<f64>> for Pose<To, From> {
    type Output = Point3<f64>;
    fn mul(self, p: Point3<f64>) -> Point3<f64> {
        self.iso * p
    }
}

impl<To, From> Mul<Point3<f64>> for &Pose<To, From> {
    type Output = Point3<f64>;
    fn mul(self, p: Point3<f64>) -> Point3<f64> {
        self.iso * p
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::apply_increment;
    use proptest::prelude::*;

    fn pose<A, B>(d: [f64; 6]) -> Pose<A, B> {
        Pose::from_isometry_unchecked(apply_increment(&Isometry3::identity(), &d))
    }

    proptest! {
        #[test]
        fn composition_matches_the_bare_transforms(
            a in proptest::array::uniform6(-1.0f64..1.0),
            b in proptest::array::uniform6(-1.0f64..1.0),
            p in proptest::array::uniform3(-5.0f64..5.0),
        ) {
            let t_wc: Pose<World, Camera> = pose(a);
            let t_cl: Pose<Camera, Scanner> = pose(b);
            let t_wl = t_wc * t_cl;
            let bare = t_wc.isometry() * t_cl.isometry();
            prop_assert!((t_wl.isometry().to_homogeneous() - bare.to_homogeneous()).norm() < 1e-12);
            let via = t_wc * (t_cl * Point3::from(p));
            prop_assert!((t_wl.transform_point(&Point3::from(p)) - via).norm() < 1e-9);
            let back = t_wl.inverse() * t_wl;
            prop_assert!(back.translation().norm() < 1e-9 && back.rotation().angle() < 1e-9);
        }
    }

    #[test]
    fn serialises_as_the_bare_isometry() {
        let p: Pose<Reference, Input> = pose([0.1, -0.2, 0.3, 1.0, 2.0, 3.0]);
        let typed = serde_json::to_string(&p).expect("serialise");
        let bare = serde_json::to_string(p.isometry()).expect("serialise");
        assert_eq!(typed, bare);
        // serde_json reads floats back to within a unit of the last digit.
        let back: Pose<Reference, Input> = serde_json::from_str(&typed).expect("parse");
        assert!((back.isometry().to_homogeneous() - p.isometry().to_homogeneous()).norm() < 1e-15);
    }

    #[test]
    fn world_is_the_first_exposure_midpoint() {
        let frames = [FrameInfo {
            index: 0,
            file: "f.jpg".into(),
            t_start_s: 10.0,
            exposure_s: 0.02,
        }];
        assert_eq!(world_frame_time(&frames), Some(10.01));
        assert_eq!(world_frame_time(&[]), None);
    }
}
