//! Corners and patch descriptors for matching across modalities (laser intensity against
//! image brightness). Both images show the same reflectance texture, but through different
//! shading (incidence cosine against sun and sky) and tone curves, so the descriptor is the
//! corner's patch normalised to zero mean and unit norm: the dot product of two descriptors is
//! their normalised cross-correlation, invariant to gain and offset, and close to 1 under any
//! monotonic tone change that is near-linear over a patch.

use super::views::{Plane, View};
use nalgebra::Vector3;
use rayon::prelude::*;

/// Half side of the descriptor patch, in view pixels.
pub const PATCH_RADIUS: isize = 7;
/// Samples in a descriptor.
pub const DESCRIPTOR_LEN: usize = ((2 * PATCH_RADIUS + 1) * (2 * PATCH_RADIUS + 1)) as usize;

/// A corner lifted to the sphere.
#[derive(Debug, Clone)]
pub struct Feature {
    /// Unit bearing in the sensor frame of the image it came from.
    pub bearing: Vector3<f64>,
    /// Which view it was found on, and where.
    pub view: usize,
    pub x: f64,
    pub y: f64,
    /// Shi–Tomasi score (smallest eigenvalue of the structure tensor, (value / px)²).
    pub score: f32,
    /// Zero-mean, unit-norm patch.
    pub descriptor: Vec<f32>,
}

/// Settings of corner detection.
#[derive(Debug, Clone, Copy)]
pub struct DetectOptions {
    /// Cell side for one corner per cell, view pixels.
    pub cell_px: usize,
    /// Smallest Shi–Tomasi score, as a fraction of the view's best.
    pub relative_score: f32,
    /// Largest number of corners per view.
    pub max_per_view: usize,
}

/// The Shi–Tomasi score of every pixel of a (blurred) image; NaN where the 5x5 window touches
/// no data.
pub fn shi_tomasi(img: &Plane) -> Plane {
    let (w, h) = (img.width as isize, img.height as isize);
    let mut gxx = Plane::filled(img.width, img.height, f32::NAN);
    let mut gxy = gxx.clone();
    let mut gyy = gxx.clone();
    for j in 0..h {
        for i in 0..w {
            let gx = 0.5 * (img.at(i + 1, j) - img.at(i - 1, j));
            let gy = 0.5 * (img.at(i, j + 1) - img.at(i, j - 1));
            let k = (j * w + i) as usize;
            gxx.data[k] = gx * gx;
            gxy.data[k] = gx * gy;
            gyy.data[k] = gy * gy;
        }
    }
    let mut out = Plane::filled(img.width, img.height, f32::NAN);
    for j in 2..h - 2 {
        for i in 2..w - 2 {
            let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
            for dj in -2..=2 {
                for di in -2..=2 {
                    a += gxx.at(i + di, j + dj);
                    b += gxy.at(i + di, j + dj);
                    c += gyy.at(i + di, j + dj);
                }
            }
            let (a, b, c) = (a / 25.0, b / 25.0, c / 25.0);
            out.data[(j * w + i) as usize] = 0.5 * (a + c - ((a - c).powi(2) + 4.0 * b * b).sqrt());
        }
    }
    out
}

/// The normalised patch around integer view pixel (i, j) of a blurred image, or None if it
/// touches missing data or is flat.
pub fn patch_descriptor(img: &Plane, i: isize, j: isize) -> Option<Vec<f32>> {
    let mut d = Vec::with_capacity(DESCRIPTOR_LEN);
    for dj in -PATCH_RADIUS..=PATCH_RADIUS {
        for di in -PATCH_RADIUS..=PATCH_RADIUS {
            let v = img.at(i + di, j + dj);
            if !v.is_finite() {
                return None;
            }
            d.push(v);
        }
    }
    normalise(&mut d).then_some(d)
}

/// Makes `d` zero-mean and unit-norm; false if it is (nearly) constant.
pub fn normalise(d: &mut [f32]) -> bool {
    let n = d.len() as f32;
    let mean = d.iter().sum::<f32>() / n;
    let mut ss = 0.0f32;
    for v in d.iter_mut() {
        *v -= mean;
        ss += *v * *v;
    }
    let scale = mean.abs().max(1e-3);
    if ss.sqrt() / n.sqrt() < 1e-3 * scale {
        return false;
    }
    let inv = 1.0 / ss.sqrt();
    d.iter_mut().for_each(|v| *v *= inv);
    true
}

/// Corners with descriptors on every view of `views` rendered from an image (`render(view)`).
/// A corner is kept only by the view whose axis is closest to it, so overlapping views do not
/// report it twice.
pub fn detect_on_views(
    views: &[View],
    render: &(dyn Fn(&View) -> Plane + Sync),
    options: &DetectOptions,
) -> Vec<Feature> {
    let per_view: Vec<Vec<Feature>> = views
        .par_iter()
        .enumerate()
        .map(|(vi, view)| {
            let img = render(view).blurred();
            let score = shi_tomasi(&img);
            let best = score
                .data
                .iter()
                .copied()
                .filter(|s| s.is_finite())
                .fold(0.0f32, f32::max);
            if best <= 0.0 {
                return Vec::new();
            }
            let min = best * options.relative_score;
            let cell = options.cell_px.max(4) as isize;
            let (w, h) = (img.width as isize, img.height as isize);
            let margin = PATCH_RADIUS + 2;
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
                    if let Some((i, j, s)) = top
                        && is_local_max(&score, i, j)
                    {
                        let (x, y) = refine_peak(&score, i, j);
                        let bearing = view.bearing(x, y);
                        let owner = views
                            .iter()
                            .enumerate()
                            .max_by(|a, b| {
                                let fa = a.1.rot_view_sensor.row(2).transpose().dot(&bearing);
                                let fb = b.1.rot_view_sensor.row(2).transpose().dot(&bearing);
                                fa.total_cmp(&fb)
                            })
                            .map(|(k, _)| k);
                        if owner == Some(vi)
                            && let Some(descriptor) = patch_descriptor(&img, i, j)
                        {
                            out.push(Feature {
                                bearing,
                                view: vi,
                                x,
                                y,
                                score: s,
                                descriptor,
                            });
                        }
                    }
                    ci += cell;
                }
                cj += cell;
            }
            out.sort_by(|a, b| b.score.total_cmp(&a.score));
            out.truncate(options.max_per_view);
            out
        })
        .collect();
    per_view.into_iter().flatten().collect()
}

fn is_local_max(score: &Plane, i: isize, j: isize) -> bool {
    let s = score.at(i, j);
    (-1..=1).all(|dj| {
        (-1..=1).all(|di| {
            (di == 0 && dj == 0)
                || score.at(i + di, j + dj) <= s
                || score.at(i + di, j + dj).is_nan()
        })
    })
}

/// Sub-pixel peak by a parabola through the neighbours on each axis; pixel centres at +0.5.
fn refine_peak(score: &Plane, i: isize, j: isize) -> (f64, f64) {
    let fit = |a: f32, b: f32, c: f32| {
        let den = a - 2.0 * b + c;
        if den.is_finite() && den < 0.0 {
            (0.5 * (a - c) / den).clamp(-0.5, 0.5) as f64
        } else {
            0.0
        }
    };
    let s = score.at(i, j);
    let dx = fit(score.at(i - 1, j), s, score.at(i + 1, j));
    let dy = fit(score.at(i, j - 1), s, score.at(i, j + 1));
    (i as f64 + 0.5 + dx, j as f64 + 0.5 + dy)
}

/// Normalised cross-correlation of two descriptors.
pub fn ncc(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// A putative match: indices into the laser and camera feature lists, and its score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    pub laser: usize,
    pub camera: usize,
    pub ncc: f32,
}

/// Mutual best matches over all pairs whose NCC is at least `min_ncc` and beats the
/// second best by `margin` (no geometric prior: works under any yaw between the sensors).
pub fn match_global(
    laser: &[Feature],
    camera: &[Feature],
    min_ncc: f32,
    margin: f32,
) -> Vec<Match> {
    if laser.is_empty() || camera.is_empty() {
        return Vec::new();
    }
    let best_for_laser: Vec<(usize, f32, f32)> = laser
        .par_iter()
        .map(|l| {
            let (mut b, mut bs, mut s2) = (0, f32::MIN, f32::MIN);
            for (k, c) in camera.iter().enumerate() {
                let s = ncc(&l.descriptor, &c.descriptor);
                if s > bs {
                    s2 = bs;
                    bs = s;
                    b = k;
                } else if s > s2 {
                    s2 = s;
                }
            }
            (b, bs, s2)
        })
        .collect();
    let best_for_camera: Vec<usize> = camera
        .par_iter()
        .map(|c| {
            let mut best = (0, f32::MIN);
            for (k, l) in laser.iter().enumerate() {
                let s = ncc(&l.descriptor, &c.descriptor);
                if s > best.1 {
                    best = (k, s);
                }
            }
            best.0
        })
        .collect();
    best_for_laser
        .iter()
        .enumerate()
        .filter(|(li, (ci, s, s2))| {
            *s >= min_ncc && *s - *s2 >= margin && best_for_camera[*ci] == *li
        })
        .map(|(li, &(ci, s, _))| Match {
            laser: li,
            camera: ci,
            ncc: s,
        })
        .collect()
}

/// For each laser feature with a predicted camera bearing, the best camera feature within
/// `radius_rad` of it (NCC at least `min_ncc`); each camera feature keeps only its best.
pub fn match_guided(
    laser: &[Feature],
    predicted: &[Option<Vector3<f64>>],
    camera: &[Feature],
    radius_rad: f64,
    min_ncc: f32,
) -> Vec<Match> {
    let cos_r = radius_rad.cos();
    let mut found: Vec<Match> = laser
        .par_iter()
        .enumerate()
        .filter_map(|(li, l)| {
            let b = predicted.get(li).copied().flatten()?;
            let mut best: Option<Match> = None;
            for (ci, c) in camera.iter().enumerate() {
                if c.bearing.dot(&b) < cos_r {
                    continue;
                }
                let s = ncc(&l.descriptor, &c.descriptor);
                if s >= min_ncc && best.is_none_or(|m| s > m.ncc) {
                    best = Some(Match {
                        laser: li,
                        camera: ci,
                        ncc: s,
                    });
                }
            }
            best
        })
        .collect();
    found.sort_by(|a, b| a.camera.cmp(&b.camera).then(b.ncc.total_cmp(&a.ncc)));
    found.dedup_by_key(|m| m.camera);
    found.sort_by_key(|m| m.laser);
    found
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checker(w: usize, gain: f32, offset: f32, shift: f64) -> Plane {
        let mut p = Plane::filled(w, w, 0.0);
        for j in 0..w {
            for i in 0..w {
                let x = i as f64 + 0.5 - shift;
                let y = j as f64 + 0.5;
                let blob = ((x - 40.0).powi(2) + (y - 60.0).powi(2)).sqrt() < 9.0;
                let sq = (x > 70.0 && x < 90.0 && y > 20.0 && y < 45.0) as i32 as f32;
                let v = 0.3 + 0.5 * sq + if blob { 0.2 } else { 0.0 };
                p.data[j * w + i] = gain * v + offset;
            }
        }
        p
    }

    #[test]
    fn corners_found_and_descriptors_match_across_gain() {
        let view = View::looking(&Vector3::x(), &-Vector3::z(), 100.0, 128);
        let opts = DetectOptions {
            cell_px: 12,
            relative_score: 0.05,
            max_per_view: 50,
        };
        let a = detect_on_views(
            std::slice::from_ref(&view),
            &|_| checker(128, 1.0, 0.0, 0.0),
            &opts,
        );
        let b = detect_on_views(
            std::slice::from_ref(&view),
            &|_| checker(128, 180.0, 20.0, 0.0),
            &opts,
        );
        assert!(a.len() >= 4, "{}", a.len());
        assert_eq!(a.len(), b.len());
        let m = match_global(&a, &b, 0.9, 0.0);
        assert!(m.len() >= 4);
        for k in &m {
            assert!((a[k.laser].bearing - b[k.camera].bearing).norm() < 1e-6);
        }
        // A flat patch has no descriptor.
        let flat = Plane::filled(32, 32, 0.5);
        assert!(patch_descriptor(&flat, 16, 16).is_none());
    }
}
