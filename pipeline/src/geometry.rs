//! Frames, sensor projections and pose arithmetic shared by every stage (DESIGN §2).
//!
//! The numeric core works on bare `nalgebra::Isometry3<f64>` named by their frames
//! (`t_world_camera`); the public API carries them typed ([`crate::pose::Pose`]).
//! Bearings are unit vectors in the camera frame C (z up, x to the panorama's centre column,
//! y to the left).

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use std::f64::consts::PI;

/// Pixel coordinates (u, v) on an equirectangular panorama of `width` x `height` for a bearing
/// in the camera frame. u is in [0, width), v in [0, height]; pixel (i, j) has its centre at
/// (i + 0.5, j + 0.5). The bearing need not be normalised; a zero vector gives NaN.
pub fn equirect_project(bearing_c: &Vector3<f64>, width: f64, height: f64) -> (f64, f64) {
    let n = bearing_c.norm();
    let lon = bearing_c.y.atan2(bearing_c.x);
    let lat = (bearing_c.z / n).clamp(-1.0, 1.0).asin();
    let mut u = width * (0.5 - lon / (2.0 * PI));
    if u >= width {
        u -= width;
    }
    if u < 0.0 {
        u += width;
    }
    let v = height * (0.5 - lat / PI);
    (u, v)
}

/// Unit bearing in the camera frame for a continuous pixel position (u, v); u wraps, so
/// u and u + width give the same bearing.
pub fn equirect_unproject(u: f64, v: f64, width: f64, height: f64) -> Vector3<f64> {
    let lon = (0.5 - u / width) * 2.0 * PI;
    let lat = (0.5 - v / height) * PI;
    let (sl, cl) = lat.sin_cos();
    Vector3::new(cl * lon.cos(), cl * lon.sin(), sl)
}

/// Beam direction in the scanner frame L for mirror angle `mirror_rad` (0 = zenith) and head
/// azimuth `azimuth_rad`: `d = (sin a cos b, sin a sin b, cos a)`.
pub fn scanner_beam(mirror_rad: f64, azimuth_rad: f64) -> Vector3<f64> {
    let (sa, ca) = mirror_rad.sin_cos();
    let (sb, cb) = azimuth_rad.sin_cos();
    Vector3::new(sa * cb, sa * sb, ca)
}

/// A rigid transform from a `[w, x, y, z]` quaternion (normalised here) and a translation.
pub fn isometry_from_wxyz(rotation_wxyz: [f64; 4], translation: [f64; 3]) -> Isometry3<f64> {
    let [w, x, y, z] = rotation_wxyz;
    let q = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
    Isometry3::from_parts(
        Translation3::new(translation[0], translation[1], translation[2]),
        q,
    )
}

/// The `[w, x, y, z]` quaternion (w ≥ 0) and translation of a rigid transform.
pub fn isometry_to_wxyz(iso: &Isometry3<f64>) -> ([f64; 4], [f64; 3]) {
    let mut q = *iso.rotation.quaternion();
    if q.w < 0.0 {
        q = -q;
    }
    let t = iso.translation.vector;
    ([q.w, q.i, q.j, q.k], [t.x, t.y, t.z])
}

/// Applies a 6-vector increment `[ωx, ωy, ωz, vx, vy, vz]` to a pose: `R ← exp(ω) R`,
/// `t ← t + v`. This decoupled update is the one se(3) ordering of the workspace: every
/// optimiser's Jacobians are with respect to it.
pub fn apply_increment(pose: &Isometry3<f64>, delta: &[f64; 6]) -> Isometry3<f64> {
    let rot = UnitQuaternion::from_scaled_axis(Vector3::new(delta[0], delta[1], delta[2]));
    Isometry3::from_parts(
        Translation3::from(pose.translation.vector + Vector3::new(delta[3], delta[4], delta[5])),
        rot * pose.rotation,
    )
}

/// Interpolates between two poses: linear in translation, slerp in rotation; `s` in [0, 1].
pub fn interpolate_pose(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let t = a.translation.vector.lerp(&b.translation.vector, s);
    let r = a
        .rotation
        .try_slerp(&b.rotation, s, 1e-12)
        .unwrap_or(a.rotation);
    Isometry3::from_parts(Translation3::from(t), r)
}

/// Angle in radians of the rotation between two unit quaternions.
pub fn rotation_angle_between(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b)
}

/// Transforms a point given as an array; a convenience for columnar point storage.
pub fn transform_point(iso: &Isometry3<f64>, p: &[f64; 3]) -> [f64; 3] {
    let q = iso * Point3::new(p[0], p[1], p[2]);
    [q.x, q.y, q.z]
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn projection_matches_design_examples() {
        // x axis → centre column, equator.
        let (u, v) = equirect_project(&Vector3::x(), 512.0, 256.0);
        assert!((u - 256.0).abs() < 1e-9 && (v - 128.0).abs() < 1e-9);
        // y (left) → a quarter of the width to the left of centre.
        let (u, _) = equirect_project(&Vector3::y(), 512.0, 256.0);
        assert!((u - 128.0).abs() < 1e-9);
        // zenith → top row.
        let (_, v) = equirect_project(&Vector3::z(), 512.0, 256.0);
        assert!(v.abs() < 1e-9);
    }

    proptest! {
        #[test]
        fn project_unproject_round_trip(lon in -3.1f64..3.1, lat in -1.55f64..1.55) {
            let b = Vector3::new(lat.cos() * lon.cos(), lat.cos() * lon.sin(), lat.sin());
            let (u, v) = equirect_project(&b, 2048.0, 1024.0);
            prop_assert!((0.0..2048.0).contains(&u));
            let back = equirect_unproject(u, v, 2048.0, 1024.0);
            prop_assert!((back - b).norm() < 1e-9);
        }

        #[test]
        fn unproject_wraps_columns(u in 0.0f64..512.0, v in 1.0f64..255.0) {
            let a = equirect_unproject(u, v, 512.0, 256.0);
            let b = equirect_unproject(u + 512.0, v, 512.0, 256.0);
            prop_assert!((a - b).norm() < 1e-9);
        }

        #[test]
        fn wxyz_round_trip(w in -1.0f64..1.0, x in -1.0f64..1.0, y in -1.0f64..1.0, z in -1.0f64..1.0,
                           tx in -10.0f64..10.0) {
            prop_assume!(w * w + x * x + y * y + z * z > 1e-3);
            let iso = isometry_from_wxyz([w, x, y, z], [tx, 1.0, -2.0]);
            let (q, t) = isometry_to_wxyz(&iso);
            let back = isometry_from_wxyz(q, t);
            prop_assert!(back.rotation.angle_to(&iso.rotation) < 1e-9);
            prop_assert!((back.translation.vector - iso.translation.vector).norm() < 1e-12);
        }

        #[test]
        fn interpolation_hits_endpoints(a in -1.0f64..1.0, b in -1.0f64..1.0) {
            let p = apply_increment(&Isometry3::identity(), &[a, 0.2, b, 1.0, a, b]);
            let q = apply_increment(&Isometry3::identity(), &[b, -0.1, a, -1.0, 0.5, 2.0]);
            let s0 = interpolate_pose(&p, &q, 0.0);
            let s1 = interpolate_pose(&p, &q, 1.0);
            prop_assert!(s0.rotation.angle_to(&p.rotation) < 1e-9);
            prop_assert!(s1.rotation.angle_to(&q.rotation) < 1e-9);
            prop_assert!((s1.translation.vector - q.translation.vector).norm() < 1e-12);
        }
    }

    #[test]
    fn beam_directions() {
        assert!((scanner_beam(0.0, 1.0) - Vector3::z()).norm() < 1e-12);
        assert!((scanner_beam(PI / 2.0, 0.0) - Vector3::x()).norm() < 1e-12);
        assert!((scanner_beam(PI / 2.0, PI / 2.0) - Vector3::y()).norm() < 1e-12);
    }
}
