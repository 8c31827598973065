//! Dense cross-modal alignment by gradient orientation (Taylor and Nieto's gradient orientation
//! measure, 2013): the laser's reflectance image drawn under the estimate and the camera image
//! have their edges in the same places even where their brightness is unrelated (laser
//! intensity shaded by incidence and range, a photo by sun and exposure; contrast may even be
//! inverted), so the measure is how parallel their gradients are, weighted by the gradients'
//! strength: `Σ |g_l · g_c| / Σ |g_l| |g_c|` over the pixels both images cover.
//!
//! A room's repeated edges (tiles, shelves, pipes) put the measure's optima a few degrees
//! apart, so the search first looks over a grid of rotations about each start on a coarse
//! level, the scan's panorama in L turned (and shifted by its depth) rather than redrawn for
//! each, and descends from the best few basins by [`super::compass::compass_search`], coarse
//! to fine over the camera image's levels, keeping the better half at each level. Written by
//! hand: no crate aligns a point cloud's rendering to an image by this measure.

use super::compass::{CompassSearch, compass_search};
use super::dense::downsample;
use super::pinhole::Camera;
use super::reflectance::ReflectanceImage;
use super::views::Plane;
use crate::geometry::apply_increment;
use crate::scan::Scan;
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Vector3};
use rayon::prelude::*;
use serde::Serialize;

/// Fewest pixels with both gradients for a pose to be judged.
const MIN_PIXELS: usize = 500;
/// The first look: rotations within this many degrees of each start (the prior's 5° and the
/// turn a baseline of 15 cm looks like at 2 m)...
const GRID_SPAN_DEG: f64 = 8.0;
/// ... judged on the finest level whose pixel is at least this (edges a pixel wide there)...
const GRID_PIXEL_DEG: f64 = 1.0;
/// ... a grid step of this many of its pixels (a basin of the measure is about a pixel wide),
/// but at most this many steps each side...
const GRID_STEP_PX: f64 = 0.75;
const GRID_MAX_STEPS: f64 = 8.0;
/// ... over at most this many of the camera's most textured pixels...
const GRID_MAX_PIXELS: usize = 6000;
/// ... and the best this many basins, at least two steps apart, searched from...
const GRID_KEEP: usize = 12;
/// ... with the turned panorama on the levels down to this pixel...
const TURNED_PIXEL_DEG: f64 = 0.5;
/// ... and the best this many by drawing the scan on the finer ones.
const DRAWN_KEEP: usize = 2;

/// What the search did, for diagnostics.json.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct GradientSearch {
    /// The measure at the best start and at the end, on the finest level (1: every edge
    /// parallel).
    pub score_start: f64,
    pub score_end: f64,
    /// Pixel sizes of the levels searched, coarse to fine, degrees.
    pub level_pixel_deg: Vec<f64>,
    /// Rotations judged by the first look, and the pixel of its level, degrees.
    pub grid_rotations: usize,
    pub grid_pixel_deg: f64,
    /// Basins of the first look searched from.
    pub starts: usize,
    /// The finest level's measure at the end of each search that reached it, best first.
    pub candidate_scores: Vec<f64>,
    /// Which of them the patches refined (0: the best).
    pub chosen: usize,
    pub evaluations: usize,
    /// How far the search moved the estimate: rotation degrees, translation metres.
    pub moved_deg: f64,
    pub moved_m: f64,
}

/// One end of the search: the extrinsic and the finest level's measure there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GradientCandidate {
    pub extrinsic_camera_scanner: Isometry3<f64>,
    pub score: f64,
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

/// The measure over pairs of (laser, camera) gradients; None below [`MIN_PIXELS`] pairs with
/// both finite.
fn orientation_measure(pairs: impl Iterator<Item = ([f32; 2], [f32; 2])>) -> Option<f64> {
    let (mut dot, mut norms, mut n) = (0f64, 0f64, 0usize);
    for (a, b) in pairs {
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
    orientation_measure(gl.into_iter().zip(camera_gradients.iter().copied()))
}

/// The camera pixels of one level that have a gradient, with their four neighbours' bearings:
/// what the first look turns the laser's panorama onto.
struct Stencils {
    /// Bearings in C of every pixel a stencil reads.
    bearings: Vec<Vector3<f64>>,
    /// Per textured pixel: the slots of its right, left, lower and upper neighbours in
    /// `bearings`, and the camera's gradient there.
    pixels: Vec<([usize; 4], [f32; 2])>,
}

impl Stencils {
    /// The [`GRID_MAX_PIXELS`] pixels of `image` with the strongest gradients.
    fn of(image: &Plane, camera: &Camera) -> Stencils {
        let g = gradients(image, camera.wraps());
        let (w, h) = (image.width as isize, image.height as isize);
        let strength = |k: usize| g[k][0].hypot(g[k][1]);
        let mut textured: Vec<usize> = (0..g.len())
            .filter(|&k| strength(k).is_finite() && strength(k) > 0.0)
            .collect();
        if textured.len() > GRID_MAX_PIXELS {
            textured.select_nth_unstable_by(GRID_MAX_PIXELS, |a, b| {
                strength(*b).total_cmp(&strength(*a))
            });
            textured.truncate(GRID_MAX_PIXELS);
        }
        let mut slot = vec![usize::MAX; g.len()];
        let mut bearings = Vec::new();
        let mut pixels = Vec::new();
        'pixel: for k in textured {
            let (i, j) = (k as isize % w, k as isize / w);
            let mut stencil = [0usize; 4];
            for (n, (di, dj)) in [(1, 0), (-1, 0), (0, 1), (0, -1)].into_iter().enumerate() {
                let (mut x, y) = (i + di, j + dj);
                if camera.wraps() {
                    x = x.rem_euclid(w);
                }
                if x < 0 || y < 0 || x >= w || y >= h {
                    continue 'pixel;
                }
                let at = (y * w + x) as usize;
                if slot[at] == usize::MAX {
                    let Some(b) = camera.unproject(x as f64 + 0.5, y as f64 + 0.5) else {
                        continue 'pixel;
                    };
                    slot[at] = bearings.len();
                    bearings.push(b);
                }
                stencil[n] = slot[at];
            }
            pixels.push((stencil, g[k]));
        }
        Stencils { bearings, pixels }
    }
}

/// The measure on one level with the scan's panorama in L (intensity and range,
/// box-downsampled to about the level's pixel) turned and shifted by its range onto the
/// camera's most textured pixels, instead of the scan redrawn: a lookup per pixel, occlusions
/// ignored. Cheap enough to judge thousands of poses on the coarse levels.
struct TurnedPanorama {
    intensity: Plane,
    depth: Plane,
    camera: Camera,
    stencils: Stencils,
}

impl TurnedPanorama {
    fn new(laser: &ReflectanceImage, level: &(Plane, Camera)) -> TurnedPanorama {
        let (image, level_camera) = level;
        let pixel_rad = level_camera.pixel_rad();
        let mut depth = Plane {
            width: laser.intensity.width,
            height: laser.intensity.height,
            data: laser
                .depth
                .iter()
                .map(|d| if d.is_finite() { *d } else { f32::NAN })
                .collect(),
        };
        let (mut intensity, mut camera) = (laser.intensity.clone(), laser.camera);
        while camera.pixel_rad() * 2.0 <= pixel_rad * 1.01 && intensity.width >= 128 {
            depth = downsample(&depth, &camera).0;
            (intensity, camera) = downsample(&intensity, &camera);
        }
        TurnedPanorama {
            intensity,
            depth,
            camera,
            stencils: Stencils::of(image, level_camera),
        }
    }

    fn measure(&self, t_camera_scanner: &Isometry3<f64>) -> Option<f64> {
        let r_ls = Rotation3::from(t_camera_scanner.rotation.inverse());
        let t_c = t_camera_scanner.translation.vector;
        let look = |b: &Vector3<f64>| -> Option<f32> {
            let (u, v) = self.camera.project(&(r_ls * b))?;
            let range = f64::from(self.depth.sample(u, v, true));
            if !range.is_finite() {
                return None;
            }
            // The point at that range along the camera's ray, seen from L: x = Rᵀ(d b − t)
            // with |x| ≈ d − b·t.
            let x = r_ls * ((range + b.dot(&t_c)) * b - t_c);
            let (u, v) = self.camera.project(&x)?;
            let value = self.intensity.sample(u, v, true);
            value.is_finite().then_some(value)
        };
        let values: Vec<f32> = self
            .stencils
            .bearings
            .iter()
            .map(|b| look(b).unwrap_or(f32::NAN))
            .collect();
        orientation_measure(self.stencils.pixels.iter().map(|(s, gc)| {
            let gl = [
                0.5 * (values[s[0]] - values[s[1]]),
                0.5 * (values[s[2]] - values[s[3]]),
            ];
            (gl, *gc)
        }))
    }
}

/// The first look: the measure on `level` of every rotation of a grid about each of `centres`
/// (each keeping its translation); the best [`GRID_KEEP`] at least two steps apart, best
/// first, and how many were judged.
fn rotation_grid(
    turned: &TurnedPanorama,
    pixel_rad: f64,
    centres: &[Isometry3<f64>],
) -> (Vec<Isometry3<f64>>, usize) {
    let step = (GRID_STEP_PX * pixel_rad).max(GRID_SPAN_DEG.to_radians() / GRID_MAX_STEPS);
    let n = (GRID_SPAN_DEG.to_radians() / step).ceil() as i32;
    let offsets: Vec<f64> = (-n..=n).map(|k| f64::from(k) * step).collect();
    let mut poses = Vec::with_capacity(centres.len() * offsets.len().pow(3));
    for centre in centres {
        for &a in &offsets {
            for &b in &offsets {
                for &c in &offsets {
                    poses.push(apply_increment(centre, &[a, b, c, 0.0, 0.0, 0.0]));
                }
            }
        }
    }
    let mut scored: Vec<(f64, Isometry3<f64>)> = poses
        .par_iter()
        .filter_map(|t| turned.measure(t).map(|s| (s, *t)))
        .collect();
    scored.sort_by(|x, y| y.0.total_cmp(&x.0));
    let mut kept: Vec<Isometry3<f64>> = Vec::new();
    for (_, pose) in scored {
        if kept.len() >= GRID_KEEP {
            break;
        }
        let apart = |k: &Isometry3<f64>| k.rotation.angle_to(&pose.rotation) >= 1.99 * step;
        if kept.iter().all(apart) {
            kept.push(pose);
        }
    }
    (kept, poses.len())
}

/// The scale and the steering of the compass's translation steps under `t_camera_scanner`:
/// the median range of the points `camera` sees, and the turn per metre of shift that best
/// undoes the shift's motion of their bearings (least squares over the points). A camera (or
/// a scan) that covers only part of the sphere barely tells a sideways shift from a turn;
/// searched along their own axes, the two crawl along a narrow valley of the measure, or stop
/// in it. Over a whole sphere no turn mimics a shift, and the steering is near zero.
fn translation_steering(
    scan: &Scan,
    camera: &Camera,
    t_camera_scanner: &Isometry3<f64>,
) -> Option<(f64, Matrix3<f64>)> {
    // A shift v moves bearing b at range d by (I − b bᵀ) v / d, a turn ω by ω × b; the ω
    // minimising Σ |ω × b + (I − b bᵀ) v / d|² is −(Σ (I − b bᵀ))⁻¹ [Σ b / d]× v.
    let mut spread = Matrix3::zeros();
    let mut weighted = Vector3::zeros();
    let mut ranges = Vec::new();
    for p in scan
        .points
        .iter()
        .step_by((scan.points.len() / 10_000).max(1))
    {
        let q = (t_camera_scanner * Point3::new(p[0], p[1], p[2])).coords;
        let r = q.norm();
        if r.is_finite() && r > 1e-6 && camera.project(&q).is_some() {
            let b = q / r;
            spread += Matrix3::identity() - b * b.transpose();
            weighted += b / r;
            ranges.push(r);
        }
    }
    if ranges.is_empty() {
        return None;
    }
    let mid = ranges.len() / 2;
    let range_m = *ranges.select_nth_unstable_by(mid, f64::total_cmp).1;
    let steering = spread
        .try_inverse()
        .map_or_else(Matrix3::zeros, |inv| -inv * weighted.cross_matrix());
    Some((range_m, steering))
}

/// One level's compass searches, from every live start, on the measure `score` (higher is
/// better): their ends, best first, and the evaluations they made added to `evaluations`.
fn descend_all(
    live: &[(Isometry3<f64>, f64)],
    scan: &Scan,
    camera: &Camera,
    pixel: f64,
    evaluations: &mut usize,
    score: &(dyn Fn(&Isometry3<f64>) -> Option<f64> + Sync),
) -> Vec<(Isometry3<f64>, f64)> {
    let ends: Vec<CompassSearch> = live
        .par_iter()
        .filter_map(|(start, _)| {
            let (range_m, steering) = translation_steering(scan, camera, start)?;
            Some(compass_search(
                start,
                pixel,
                range_m,
                &steering,
                200,
                &mut |t| score(t).map(|s| -s),
            ))
        })
        .collect();
    *evaluations += ends.iter().map(|e| e.evaluations).sum::<usize>();
    let mut ends: Vec<(Isometry3<f64>, f64)> = ends
        .into_iter()
        .filter_map(|e| e.cost.map(|c| (e.best, -c)))
        .collect();
    ends.sort_by(|a, b| b.1.total_cmp(&a.1));
    ends
}

/// Searches the extrinsic whose drawing of the scan's intensity has its edges where the camera
/// image has them, over `levels` (image and camera, coarse to fine), from the best basins of a
/// first look over rotations about each of `centres`; `laser` is the scan's intensity drawn in
/// L (at identity), `spacing_rad` the scanner's sample spacing (the splat of unstructured
/// scans). The ends of the searches best first, and what was done; None when the scan has no
/// intensity or too little of it lands in the image.
pub fn search_by_gradients(
    scan: &Scan,
    laser: &ReflectanceImage,
    levels: &[(Plane, Camera)],
    centres: &[Isometry3<f64>],
    spacing_rad: f64,
) -> Option<(Vec<GradientCandidate>, GradientSearch)> {
    scan.intensity.as_ref()?;
    let mut search = GradientSearch::default();
    let finest = levels.last()?;
    let finest_gradients = gradients(&finest.0, finest.1.wraps());
    let finest_splat = (0.6 * spacing_rad / finest.1.pixel_rad()).max(0.7);
    search.score_start = centres
        .iter()
        .filter_map(|c| measure(scan, &finest.1, &finest_gradients, c, finest_splat))
        .reduce(f64::max)?;
    let grid_level = levels
        .iter()
        .rposition(|(_, c)| c.pixel_rad() >= GRID_PIXEL_DEG.to_radians())
        .unwrap_or(0);
    // Levels from the grid's down to TURNED_PIXEL_DEG are searched with the turned panorama,
    // from every basin of the first look; the finer ones by drawing the scan, from the best.
    let drawn_from = levels
        .iter()
        .position(|(_, c)| c.pixel_rad() < TURNED_PIXEL_DEG.to_radians())
        .unwrap_or(levels.len() - 1)
        .max(grid_level);
    let mut live: Vec<(Isometry3<f64>, f64)> = Vec::new();
    for (k, level) in levels[grid_level..drawn_from].iter().enumerate() {
        let pixel = level.1.pixel_rad();
        search.level_pixel_deg.push(pixel.to_degrees());
        let turned = TurnedPanorama::new(laser, level);
        if k == 0 {
            let (starts, judged) = rotation_grid(&turned, pixel, centres);
            search.grid_rotations = judged;
            search.grid_pixel_deg = pixel.to_degrees();
            search.starts = starts.len();
            live = starts.into_iter().map(|s| (s, f64::NAN)).collect();
        }
        live = descend_all(
            &live,
            scan,
            &level.1,
            pixel,
            &mut search.evaluations,
            &|t| turned.measure(t),
        );
    }
    if live.is_empty() {
        search.starts = centres.len();
        live = centres.iter().map(|s| (*s, f64::NAN)).collect();
    }
    live.truncate(DRAWN_KEEP);
    for (image, camera) in &levels[drawn_from..] {
        let pixel = camera.pixel_rad();
        search.level_pixel_deg.push(pixel.to_degrees());
        let g = gradients(image, camera.wraps());
        let splat = (0.6 * spacing_rad / pixel).max(0.7);
        live = descend_all(&live, scan, camera, pixel, &mut search.evaluations, &|t| {
            measure(scan, camera, &g, t, splat)
        });
    }
    let best = live.first()?;
    search.score_end = best.1;
    search.candidate_scores = live.iter().map(|c| c.1).collect();
    let origin = &centres[0];
    search.moved_deg = best.0.rotation.angle_to(&origin.rotation).to_degrees();
    search.moved_m = (best.0.translation.vector - origin.translation.vector).norm();
    let candidates = live
        .into_iter()
        .map(|(t, score)| GradientCandidate {
            extrinsic_camera_scanner: t,
            score,
        })
        .collect();
    Some((candidates, search))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    /// A structured scan of a wedge of a room (80° by 70°, ranges 1.5–4.5 m) whose intensity
    /// is a patchwork of irregular tiles: edges both ways, no two tiles alike.
    fn tiled_wedge() -> Scan {
        let mut s = Scan::default();
        let (mut intensity, mut row, mut column) = (Vec::new(), Vec::new(), Vec::new());
        for c in 0..160u32 {
            for r in 0..140u32 {
                let az = (-40.0 + 0.5 * f64::from(c)).to_radians();
                let el = (-35.0 + 0.5 * f64::from(r)).to_radians();
                let range = 3.0 + 1.5 * (2.0 * az).sin() * (3.0 * el).cos();
                let p = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * range;
                s.points.push([p.x, p.y, p.z]);
                let (ti, tj) = (
                    (az.to_degrees() / 7.0).floor(),
                    (el.to_degrees() / 6.0).floor(),
                );
                let hash = ((ti * 12.9898 + tj * 78.233).sin() * 43758.5453)
                    .fract()
                    .abs();
                intensity.push(0.1 + 0.8 * hash as f32);
                row.push(r);
                column.push(c);
            }
        }
        s.intensity = Some(intensity);
        s.row = Some(row);
        s.column = Some(column);
        s
    }

    /// The camera image: the scan's intensity with its contrast inverted, drawn at `truth`.
    fn camera_image(scan: &Scan, camera: &Camera, truth: &Isometry3<f64>) -> Plane {
        let mut inverted = scan.clone();
        inverted.intensity = scan
            .intensity
            .as_ref()
            .map(|v| v.iter().map(|x| 1.0 - x).collect());
        let mut image = ReflectanceImage::render(&inverted, camera, truth, 1.0)
            .expect("draws")
            .intensity;
        for v in &mut image.data {
            if !v.is_finite() {
                *v = 0.0;
            }
        }
        image
    }

    fn laser_panorama(scan: &Scan) -> ReflectanceImage {
        let camera = Camera::Equirect {
            width: 1024,
            height: 512,
        };
        ReflectanceImage::render(scan, &camera, &Isometry3::identity(), 1.0).expect("draws")
    }

    #[test]
    fn the_first_look_finds_the_turn_between_the_images() {
        let scan = tiled_wedge();
        let camera = Camera::Equirect {
            width: 256,
            height: 128,
        };
        let turn = UnitQuaternion::from_scaled_axis(Vector3::new(0.02, -0.05, 0.06));
        let truth = Isometry3::from_parts(Translation3::identity(), turn);
        let level = (camera_image(&scan, &camera, &truth), camera);
        let turned = TurnedPanorama::new(&laser_panorama(&scan), &level);
        let (best, judged) = rotation_grid(&turned, camera.pixel_rad(), &[Isometry3::identity()]);
        assert_eq!(judged, 17usize.pow(3));
        assert!(!best.is_empty() && best.len() <= GRID_KEEP);
        let miss = best[0].rotation.angle_to(&truth.rotation).to_degrees();
        // The truth (4.6° away) is off the grid (steps of 1.05°): the best grid point is
        // within a step and a half of it.
        assert!(miss < 1.6, "{miss}");
    }

    #[test]
    fn a_steered_shift_keeps_the_middle_of_the_view_in_place() {
        let scan = tiled_wedge();
        let camera = Camera::Equirect {
            width: 256,
            height: 128,
        };
        let (range_m, steering) =
            translation_steering(&scan, &camera, &Isometry3::identity()).expect("seen");
        assert!((range_m - 3.0).abs() < 0.3, "{range_m}");
        let ahead = Point3::new(range_m, 0.0, 0.0);
        for shift in [Vector3::new(0.0, 0.1, 0.0), Vector3::new(0.0, 0.0, -0.1)] {
            let turn = steering * shift;
            let steered = apply_increment(
                &Isometry3::identity(),
                &[turn.x, turn.y, turn.z, shift.x, shift.y, shift.z],
            );
            let plain = apply_increment(
                &Isometry3::identity(),
                &[0.0, 0.0, 0.0, shift.x, shift.y, shift.z],
            );
            let moved = |t: &Isometry3<f64>| (t * ahead).coords.normalize().angle(&Vector3::x());
            assert!(moved(&plain) > 0.03, "{}", moved(&plain));
            assert!(
                moved(&steered) < 0.15 * moved(&plain),
                "{}",
                moved(&steered)
            );
        }
    }

    #[test]
    fn the_search_recovers_a_turn_and_a_shift() {
        let scan = tiled_wedge();
        let truth = Isometry3::from_parts(
            Translation3::new(0.05, -0.06, 0.03),
            UnitQuaternion::from_scaled_axis(Vector3::new(-0.03, 0.04, 0.05)),
        );
        let fine = Camera::Equirect {
            width: 512,
            height: 256,
        };
        let image = camera_image(&scan, &fine, &truth);
        let mut levels = vec![(image, fine)];
        for _ in 0..2 {
            let coarser = downsample(&levels[0].0, &levels[0].1);
            levels.insert(0, coarser);
        }
        let (found, search) = search_by_gradients(
            &scan,
            &laser_panorama(&scan),
            &levels,
            &[Isometry3::identity()],
            0.5f64.to_radians(),
        )
        .expect("searched");
        let best = found[0].extrinsic_camera_scanner;
        let rot = best.rotation.angle_to(&truth.rotation).to_degrees();
        let tr = (best.translation.vector - truth.translation.vector).norm();
        assert!(rot < 0.5 && tr < 0.04, "{rot} deg {tr} m: {search:?}");
        assert!(search.score_end > search.score_start, "{search:?}");
        assert_eq!(search.candidate_scores.len(), found.len());
    }
}
