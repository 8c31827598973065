//! The one unknown that "roughly upright" leaves wide open: the yaw between the sensors. Both
//! images are drawn as upright panoramas (the laser's in L, the camera's in its upright frame
//! U: z up, x forward), locally normalised (zero mean, unit variance in a small window, so
//! shading and tone curves cancel), and correlated over every column shift; a yaw about z is
//! exactly a column shift of an equirectangular panorama.

use super::pinhole::Camera;
use super::views::Plane;
use crate::geometry::equirect_unproject;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// The rotation from the camera's upright frame U into its frame C: identity for a panorama;
/// for a pinhole (x right, y down, z forward), U's forward x is C's z and U's up is C's −y.
pub fn rot_camera_upright(camera: &Camera) -> UnitQuaternion<f64> {
    match camera {
        Camera::Equirect { .. } => UnitQuaternion::identity(),
        Camera::Pinhole(_) => {
            let m = Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0);
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
        }
    }
}

/// The camera image drawn as an upright equirectangular panorama of `width x width/2` (NaN
/// where the camera does not see).
pub fn upright_panorama(image: &Plane, camera: &Camera, width: usize) -> Plane {
    let h = width / 2;
    let r = rot_camera_upright(camera);
    let mut out = Plane::filled(width, h, f32::NAN);
    for j in 0..h {
        for i in 0..width {
            let b_u = equirect_unproject(i as f64 + 0.5, j as f64 + 0.5, width as f64, h as f64);
            if let Some((u, v)) = camera.project(&(r * b_u)) {
                out.data[j * width + i] = image.sample(u, v, camera.wraps());
            }
        }
    }
    out
}

/// Zero mean, unit variance over a (2r+1)² window, NaN-aware; NaN where the window has too
/// little data or no contrast. Rows beyond ±`lat_limit` are dropped (NaN).
pub fn locally_normalised(p: &Plane, r: isize, lat_limit_rad: f64) -> Plane {
    let (w, h) = (p.width as isize, p.height as isize);
    let mut out = Plane::filled(p.width, p.height, f32::NAN);
    for j in 0..h {
        let lat = (0.5 - (j as f64 + 0.5) / h as f64) * std::f64::consts::PI;
        if lat.abs() > lat_limit_rad {
            continue;
        }
        for i in 0..w {
            let c = p.at(i, j);
            if !c.is_finite() {
                continue;
            }
            let (mut n, mut s, mut ss) = (0.0f32, 0.0f32, 0.0f32);
            for dj in -r..=r {
                for di in -r..=r {
                    let v = p.at((i + di).rem_euclid(w), j + dj);
                    if v.is_finite() {
                        n += 1.0;
                        s += v;
                        ss += v * v;
                    }
                }
            }
            let full = ((2 * r + 1) * (2 * r + 1)) as f32;
            if n < 0.7 * full {
                continue;
            }
            let m = s / n;
            let var = (ss / n - m * m).max(0.0);
            if var.sqrt() < 1e-3 * m.abs().max(0.05) {
                continue;
            }
            out.data[(j * w + i) as usize] = (c - m) / var.sqrt();
        }
    }
    out
}

/// The `k` best yaws ψ (radians, best first, local maxima at least `separation_rad` apart) of
/// the correlation of the two normalised panoramas under `p_U = Rz(ψ) p_L`, with their
/// correlations; empty if they never overlap.
pub fn best_yaws(
    laser: &Plane,
    camera_upright: &Plane,
    k: usize,
    separation_rad: f64,
) -> Vec<(f64, f64)> {
    let (w, h) = (laser.width, laser.height);
    if camera_upright.width != w || camera_upright.height != h || w == 0 {
        return Vec::new();
    }
    let scores: Vec<Option<f64>> = (0..w as isize)
        .map(|s| shift_score(laser, camera_upright, s))
        .collect();
    let at = |s: isize| scores[s.rem_euclid(w as isize) as usize];
    let mut peaks: Vec<(isize, f64)> = (0..w as isize)
        .filter_map(|s| {
            let v = at(s)?;
            (at(s - 1).is_none_or(|a| a <= v) && at(s + 1).is_none_or(|c| c < v)).then_some((s, v))
        })
        .collect();
    peaks.sort_by(|a, b| b.1.total_cmp(&a.1));
    let sep = (separation_rad / std::f64::consts::TAU * w as f64).round() as isize;
    let mut out: Vec<(isize, f64)> = Vec::new();
    for p in peaks {
        let far = out.iter().all(|q| {
            let d = (p.0 - q.0).rem_euclid(w as isize);
            d.min(w as isize - d) >= sep
        });
        if far {
            out.push(p);
        }
        if out.len() >= k {
            break;
        }
    }
    out.into_iter()
        .map(|(s, v)| {
            let (a, c) = (at(s - 1).unwrap_or(v), at(s + 1).unwrap_or(v));
            let den = a - 2.0 * v + c;
            let frac = if den < 0.0 {
                (0.5 * (a - c) / den).clamp(-0.5, 0.5)
            } else {
                0.0
            };
            ((s as f64 + frac) * std::f64::consts::TAU / w as f64, v)
        })
        .collect()
}

fn shift_score(laser: &Plane, camera_upright: &Plane, s: isize) -> Option<f64> {
    let (w, h) = (laser.width as isize, laser.height as isize);
    let (mut sum, mut n) = (0.0f64, 0usize);
    for j in 0..h {
        for i in 0..w {
            let a = laser.at(i, j);
            let b = camera_upright.at((i - s).rem_euclid(w), j);
            if a.is_finite() && b.is_finite() {
                sum += f64::from(a * b);
                n += 1;
            }
        }
    }
    (n > 200).then(|| sum / n as f64)
}

/// The single best yaw of [`best_yaws`].
pub fn best_yaw(laser: &Plane, camera_upright: &Plane) -> Option<(f64, f64)> {
    best_yaws(laser, camera_upright, 1, 0.0).first().copied()
}

/// The rotation `R_CL ≈ R_CU · Rz(ψ)` of a yaw.
pub fn rotation_of_yaw(camera: &Camera, yaw_rad: f64) -> UnitQuaternion<f64> {
    rot_camera_upright(camera) * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_rad)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_a_yawed_copy() {
        let f = |u: f64, v: f64| {
            ((u * 0.21).sin() * (v * 0.17).cos() + (u * 0.05 + v * 0.3).sin()) as f32
        };
        let (w, h) = (256usize, 128usize);
        let shift = 37.0;
        let mut a = Plane::filled(w, h, 0.0);
        let mut b = Plane::filled(w, h, 0.0);
        for j in 0..h {
            for i in 0..w {
                a.data[j * w + i] = f(i as f64, j as f64);
                b.data[j * w + i] =
                    2.0 * f((i as f64 + shift).rem_euclid(w as f64), j as f64) + 1.0;
            }
        }
        let (na, nb) = (
            locally_normalised(&a, 3, 1.2),
            locally_normalised(&b, 3, 1.2),
        );
        let (yaw, score) = best_yaw(&na, &nb).expect("overlap");
        let expect = shift * std::f64::consts::TAU / w as f64;
        let d = (yaw - expect).rem_euclid(std::f64::consts::TAU);
        assert!(d.min(std::f64::consts::TAU - d) < 0.01, "{yaw} vs {expect}");
        assert!(score > 0.1, "{score}");
    }
}
