//! Refinement by direct patch alignment: the laser intensity is drawn as the camera sees it
//! under the current extrinsic, and every textured patch of that drawing is aligned to the
//! camera image by Lucas–Kanade with a gain and an offset (the two modalities differ by
//! shading and tone curve, near-affinely over a small patch). Each aligned patch gives a
//! correspondence (its laser point, the camera bearing where the patch actually is) for the
//! Eq. 2 solve; redrawing with the new estimate and aligning again converges to where the
//! drawing and the image agree, free of the detectors' own noise and of parallax between the
//! views (both are drawn from the camera's centre). Coarse to fine over view scales, so it also
//! pulls in estimates several pixels off.

use super::features::shi_tomasi;
use super::pinhole::Camera;
use super::reflectance::ReflectanceImage;
use super::solve::Correspondence;
use super::views::{Plane, View, view_set};
use rayon::prelude::*;

/// Half side of an aligned patch, view pixels.
const RADIUS: isize = 6;

/// Settings of one alignment pass.
#[derive(Debug, Clone, Copy)]
pub struct AlignOptions {
    /// View pixel size, radians.
    pub pixel_rad: f64,
    /// One patch per cell of this side, view pixels.
    pub cell_px: usize,
    /// Largest accepted shift, view pixels.
    pub max_shift_px: f64,
    /// Smallest NCC of an aligned patch.
    pub min_ncc: f32,
    /// Smallest Shi–Tomasi score of a patch centre, as a fraction of its view's best.
    pub relative_score: f32,
}

/// A 2x2 box-downsampled image and the camera that sees it.
pub fn downsample(img: &Plane, camera: &Camera) -> (Plane, Camera) {
    let (w, h) = (img.width / 2, img.height / 2);
    let mut out = Plane::filled(w.max(1), h.max(1), f32::NAN);
    for j in 0..h {
        for i in 0..w {
            let (a, b) = ((2 * i) as isize, (2 * j) as isize);
            out.data[j * w + i] =
                0.25 * (img.at(a, b) + img.at(a + 1, b) + img.at(a, b + 1) + img.at(a + 1, b + 1));
        }
    }
    let cam = match *camera {
        Camera::Equirect { width, height } => Camera::Equirect {
            width: width / 2,
            height: height / 2,
        },
        Camera::Pinhole(mut p) => {
            p.width /= 2;
            p.height /= 2;
            p.fx *= 0.5;
            p.fy *= 0.5;
            p.cx *= 0.5;
            p.cy *= 0.5;
            Camera::Pinhole(p)
        }
    };
    (out, cam)
}

/// Aligns the laser drawing `laser` (in the camera frame, with its camera) to the camera image
/// `image` seen by `camera`; returns the correspondences of every patch that aligned, and the
/// number of patches tried.
pub fn align_patches(
    laser: &ReflectanceImage,
    image: &Plane,
    camera: &Camera,
    nadir: &nalgebra::Vector3<f64>,
    options: &AlignOptions,
) -> (Vec<Correspondence>, usize) {
    // Wide enough views that a view holds patches plus their search margin.
    let fov = (80.0 * options.pixel_rad).clamp(60f64.to_radians(), 100f64.to_radians());
    let views = view_set(camera, nadir, options.pixel_rad, fov);
    let per_view: Vec<(Vec<Correspondence>, usize)> = views
        .par_iter()
        .enumerate()
        .map(|(vi, view)| align_in_view(laser, image, camera, &views, vi, view, options))
        .collect();
    let tried = per_view.iter().map(|v| v.1).sum();
    (per_view.into_iter().flat_map(|v| v.0).collect(), tried)
}

fn align_in_view(
    laser: &ReflectanceImage,
    image: &Plane,
    camera: &Camera,
    views: &[View],
    vi: usize,
    view: &View,
    o: &AlignOptions,
) -> (Vec<Correspondence>, usize) {
    let lv = view.render(&laser.intensity, &laser.camera).blurred();
    let cv = view.render(image, camera).blurred();
    let score = shi_tomasi(&lv);
    let best = score
        .data
        .iter()
        .copied()
        .filter(|s| s.is_finite())
        .fold(0.0f32, f32::max);
    if best <= 0.0 {
        return (Vec::new(), 0);
    }
    let min = best * o.relative_score;
    let mut tried = 0;
    let (w, h) = (lv.width as isize, lv.height as isize);
    let margin = RADIUS + o.max_shift_px.ceil() as isize + 2;
    let cell = o.cell_px.max(4) as isize;
    let mut out = Vec::new();
    let mut cj = margin;
    while cj < h - margin {
        let mut ci = margin;
        while ci < w - margin {
            let mut top: Option<(isize, isize, f32)> = None;
            for j in cj..(cj + cell).min(h - margin) {
                for i in ci..(ci + cell).min(w - margin) {
                    let s = score.at(i, j);
                    if s.is_finite() && s >= min && top.is_none_or(|t| s > t.2) {
                        top = Some((i, j, s));
                    }
                }
            }
            ci += cell;
            let Some((i, j, _)) = top else { continue };
            let centre = view.bearing(i as f64 + 0.5, j as f64 + 0.5);
            let owner = views
                .iter()
                .enumerate()
                .max_by(|a, b| {
                    let fa = a.1.rot_view_sensor.row(2).transpose().dot(&centre);
                    let fb = b.1.rot_view_sensor.row(2).transpose().dot(&centre);
                    fa.total_cmp(&fb)
                })
                .map(|(k, _)| k);
            if owner != Some(vi) {
                continue;
            }
            tried += 1;
            let Some((dx, dy)) = lucas_kanade(&lv, &cv, i, j, o) else {
                continue;
            };
            let Some((u, v)) = laser.camera.project(&centre) else {
                continue;
            };
            let Some(point_l) = laser.point_at(u, v) else {
                continue;
            };
            let bearing_c = view.bearing(i as f64 + 0.5 + dx, j as f64 + 0.5 + dy);
            out.push(Correspondence { point_l, bearing_c });
        }
        cj += cell;
    }
    (out, tried)
}

/// The shift (dx, dy) that best maps the laser patch at integer pixel (i, j) onto the camera
/// view, with gain and offset; None if it does not converge, moves too far, or fits badly.
fn lucas_kanade(
    lv: &Plane,
    cv: &Plane,
    i: isize,
    j: isize,
    o: &AlignOptions,
) -> Option<(f64, f64)> {
    let n = (2 * RADIUS + 1) as usize;
    let mut tpl = Vec::with_capacity(n * n);
    for dj in -RADIUS..=RADIUS {
        for di in -RADIUS..=RADIUS {
            let v = lv.at(i + di, j + dj);
            if !v.is_finite() {
                return None;
            }
            tpl.push(f64::from(v));
        }
    }
    let (mut dx, mut dy) = (0.0f64, 0.0f64);
    let (mut gain, mut offset) = (1.0f64, 0.0f64);
    let mut converged = false;
    let mut samples = vec![0.0f64; n * n];
    for iter in 0..30 {
        let mut h = nalgebra::Matrix4::<f64>::zeros();
        let mut g = nalgebra::Vector4::<f64>::zeros();
        let mut k = 0;
        for dj in -RADIUS..=RADIUS {
            for di in -RADIUS..=RADIUS {
                let x = (i + di) as f64 + 0.5 + dx;
                let y = (j + dj) as f64 + 0.5 + dy;
                let c = f64::from(cv.sample(x, y, false));
                let gx =
                    0.5 * f64::from(cv.sample(x + 1.0, y, false) - cv.sample(x - 1.0, y, false));
                let gy =
                    0.5 * f64::from(cv.sample(x, y + 1.0, false) - cv.sample(x, y - 1.0, false));
                if !(c.is_finite() && gx.is_finite() && gy.is_finite()) {
                    return None;
                }
                samples[k] = c;
                let t = tpl[k];
                k += 1;
                if iter == 0 {
                    continue;
                }
                let e = c - gain * t - offset;
                let jac = nalgebra::Vector4::new(gx, gy, -t, -1.0);
                h += jac * jac.transpose();
                g += jac * e;
            }
        }
        if iter == 0 {
            // Start gain and offset from the least-squares fit of the unshifted patch.
            let (mt, mc) = (mean(&tpl), mean(&samples));
            let (mut stt, mut stc) = (0.0, 0.0);
            for (t, c) in tpl.iter().zip(&samples) {
                stt += (t - mt) * (t - mt);
                stc += (t - mt) * (c - mc);
            }
            if stt <= 1e-12 {
                return None;
            }
            gain = stc / stt;
            offset = mc - gain * mt;
            continue;
        }
        let step = h.cholesky()?.solve(&(-g));
        dx += step[0];
        dy += step[1];
        gain += step[2];
        offset += step[3];
        if dx.hypot(dy) > o.max_shift_px || !gain.is_finite() {
            return None;
        }
        if step[0].hypot(step[1]) < 1e-3 {
            converged = true;
            break;
        }
    }
    if !converged || gain <= 0.0 {
        return None;
    }
    // Fit quality at the final shift.
    let mut k = 0;
    for dj in -RADIUS..=RADIUS {
        for di in -RADIUS..=RADIUS {
            samples[k] = f64::from(cv.sample(
                (i + di) as f64 + 0.5 + dx,
                (j + dj) as f64 + 0.5 + dy,
                false,
            ));
            k += 1;
        }
    }
    (ncc64(&tpl, &samples) >= f64::from(o.min_ncc)).then_some((dx, dy))
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

fn ncc64(a: &[f64], b: &[f64]) -> f64 {
    let (ma, mb) = (mean(a), mean(b));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    if saa <= 0.0 || sbb <= 0.0 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lucas_kanade_finds_a_subpixel_shift_under_gain() {
        let f = |x: f64, y: f64| {
            ((x * 0.37).sin() * (y * 0.23).cos() + 0.3 * (x * 0.11 + y * 0.19).sin()) as f32
        };
        let mut a = Plane::filled(64, 64, 0.0);
        let mut b = Plane::filled(64, 64, 0.0);
        for j in 0..64 {
            for i in 0..64 {
                let (x, y) = (i as f64 + 0.5, j as f64 + 0.5);
                a.data[j * 64 + i] = f(x, y);
                b.data[j * 64 + i] = 3.0 * f(x - 1.3, y + 0.6) + 0.5;
            }
        }
        let o = AlignOptions {
            pixel_rad: 0.01,
            cell_px: 8,
            max_shift_px: 4.0,
            min_ncc: 0.9,
            relative_score: 0.1,
        };
        let (dx, dy) = lucas_kanade(&a, &b, 32, 32, &o).expect("aligned");
        assert!(
            (dx - 1.3).abs() < 0.05 && (dy + 0.6).abs() < 0.05,
            "{dx} {dy}"
        );
        let (small, cam) = downsample(
            &a,
            &Camera::Equirect {
                width: 64,
                height: 32,
            },
        );
        assert_eq!((small.width, cam.size().0), (32, 32));
    }
}
