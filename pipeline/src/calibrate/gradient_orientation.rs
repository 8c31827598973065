//! Dense cross-modal alignment by gradient orientation (Taylor and Nieto's gradient orientation
//! measure, 2013): the laser's reflectance image drawn under the estimate and the camera image
//! have their edges in the same places even where their brightness is unrelated (laser
//! intensity shaded by incidence and range, a photo by sun and exposure; contrast may even be
//! inverted), so the measure is how parallel their gradients are, weighted by the gradients'
//! strength: `Σ |g_l · g_c| / Σ |g_l| |g_c|` over the pixels both images cover.
//!
//! The search over the extrinsic's six parameters is [`super::compass::compass_search`],
//! coarse to fine over the camera image's levels. Written by hand: no crate aligns a point
//! cloud's rendering to an image by this measure.

use super::compass::{CompassSearch, compass_search};
use super::pinhole::Camera;
use super::reflectance::ReflectanceImage;
use super::views::Plane;
use crate::scan::Scan;
use nalgebra::Isometry3;
use serde::Serialize;

/// Fewest pixels with both gradients for a pose to be judged.
const MIN_PIXELS: usize = 500;

/// What the search did, for diagnostics.json.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct GradientSearch {
    /// The measure at the start and at the end, on the finest level (1: every edge parallel).
    pub score_start: f64,
    pub score_end: f64,
    /// Pixel sizes of the levels searched, coarse to fine, degrees.
    pub level_pixel_deg: Vec<f64>,
    pub evaluations: usize,
    /// How far the search moved the estimate: rotation degrees, translation metres.
    pub moved_deg: f64,
    pub moved_m: f64,
}

/// Central-difference gradients of a plane; NaN where a neighbour is missing.
fn gradients(p: &Plane, wrap: bool) -> Vec<[f32; 2]> {
    let (w, h) = (p.width as isize, p.height as isize);
    let at = |i: isize, j: isize| {
        let i = if wrap { i.rem_euclid(w) } else { i };
        p.at(i, j)
    };
    let mut g = vec![[f32::NAN; 2]; p.width * p.height];
    for j in 0..h {
        for i in 0..w {
            let gx = 0.5 * (at(i + 1, j) - at(i - 1, j));
            let gy = 0.5 * (at(i, j + 1) - at(i, j - 1));
            g[(j * w + i) as usize] = [gx, gy];
        }
    }
    g
}

/// The measure of the scan drawn under `t_camera_scanner` against the camera gradients.
fn measure(
    scan: &Scan,
    camera: &Camera,
    camera_gradients: &[[f32; 2]],
    t_camera_scanner: &Isometry3<f64>,
    splat_px: f64,
) -> Option<f64> {
    let laser = ReflectanceImage::render(scan, camera, t_camera_scanner, splat_px).ok()?;
    let gl = gradients(&laser.intensity, camera.wraps());
    let (mut dot, mut norms, mut n) = (0f64, 0f64, 0usize);
    for (a, b) in gl.iter().zip(camera_gradients) {
        if !(a[0].is_finite() && a[1].is_finite() && b[0].is_finite() && b[1].is_finite()) {
            continue;
        }
        let (a0, a1, b0, b1) = (
            f64::from(a[0]),
            f64::from(a[1]),
            f64::from(b[0]),
            f64::from(b[1]),
        );
        dot += (a0 * b0 + a1 * b1).abs();
        norms += (a0 * a0 + a1 * a1).sqrt() * (b0 * b0 + b1 * b1).sqrt();
        n += 1;
    }
    (n >= MIN_PIXELS && norms > 0.0).then(|| dot / norms)
}

/// Searches the extrinsic whose drawing of the scan's intensity has its edges where the camera
/// image has them, over `levels` (image and camera, coarse to fine), from `init`;
/// `spacing_rad` is the scanner's sample spacing (the splat of unstructured scans). None when
/// the scan has no intensity or too little of it lands in the image.
pub fn align_by_gradients(
    scan: &Scan,
    levels: &[(Plane, Camera)],
    init: &Isometry3<f64>,
    spacing_rad: f64,
) -> Option<(Isometry3<f64>, GradientSearch)> {
    scan.intensity.as_ref()?;
    let median_range_m = {
        let mut r: Vec<f64> = scan
            .points
            .iter()
            .step_by((scan.points.len() / 10_000).max(1))
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
            .filter(|r| r.is_finite())
            .collect();
        if r.is_empty() {
            return None;
        }
        let mid = r.len() / 2;
        *r.select_nth_unstable_by(mid, f64::total_cmp).1
    };
    let mut search = GradientSearch::default();
    let mut estimate = *init;
    let finest = levels.last()?;
    let finest_gradients = gradients(&finest.0, finest.1.wraps());
    let finest_splat = (0.6 * spacing_rad / finest.1.pixel_rad()).max(0.7);
    search.score_start = measure(scan, &finest.1, &finest_gradients, init, finest_splat)?;
    for (image, camera) in levels {
        let pixel = camera.pixel_rad();
        search.level_pixel_deg.push(pixel.to_degrees());
        let g = gradients(image, camera.wraps());
        let splat = (0.6 * spacing_rad / pixel).max(0.7);
        let CompassSearch {
            best, evaluations, ..
        } = compass_search(&estimate, pixel, median_range_m, 200, &mut |t| {
            measure(scan, camera, &g, t, splat).map(|s| -s)
        });
        search.evaluations += evaluations;
        estimate = best;
    }
    search.score_end = measure(scan, &finest.1, &finest_gradients, &estimate, finest_splat)?;
    search.moved_deg = estimate.rotation.angle_to(&init.rotation).to_degrees();
    search.moved_m = (estimate.translation.vector - init.translation.vector).norm();
    Some((estimate, search))
}
