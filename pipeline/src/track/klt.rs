//! The pyramidal Lucas–Kanade kernel (translation model, inverse compositional: the template's
//! gradients and Hessian are computed once per level and reused by every iteration).
//!
//! Written here rather than taken from `optical-flow-lk` because a panorama's patches must wrap
//! at the seam and continue past the poles, which that crate's clamped borders cannot do; the
//! padded [`Level`]s make that free and let one set of bilinear weights serve a whole patch.
//!
//! Patches are sampled through a [`Window`] of f32 vectors that each iteration reuses while
//! the patch's integer origin stays put, and points are visited in a spatial order so that
//! their patches share the cache; neither changes a result.
//!
//! [`track_serial`] is the reference; [`track_parallel`] is its rayon twin with the same
//! signature and bit-identical output (each point is computed independently, results keep the
//! input order).

use super::pyramid::{Level, Pyramid};
use super::window::{LANES, Window, padded};
use rayon::prelude::*;
use wide::f32x8;

/// Kernel settings (pixel units are those of level 0 unless named otherwise).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KltParams {
    /// Half window: the patch is (2 r + 1)² pixels on every level.
    pub window_radius: usize,
    /// Iterations per level before moving on.
    pub max_iterations: u32,
    /// Stop a level's iterations when the update is shorter than this, in that level's pixels.
    pub epsilon_px: f32,
    /// Smallest eigenvalue of the patch's structure tensor divided by the patch area, in
    /// (grey levels / pixel)²: below it the patch has too little texture to track (level 0).
    pub min_eigenvalue: f32,
    /// Largest mean absolute intensity difference (grey levels) between the template and the
    /// tracked patch at level 0: more means the patch changed (occlusion, specularity).
    pub max_residual: f32,
}

/// Why a point was, or was not, tracked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlowStatus {
    Tracked,
    /// The template has too little texture (smallest eigenvalue below the threshold).
    LowTexture,
    /// The estimate left the image vertically (beyond a pole) or became non-finite.
    OutOfImage,
    /// Converged, but the patch does not match the template well enough.
    HighResidual,
}

/// The tracked position of one point in the next frame (DESIGN §2 pixels, u in [0, W)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Flow {
    pub u: f64,
    pub v: f64,
    pub status: FlowStatus,
    /// Mean absolute intensity difference at level 0 after convergence, grey levels.
    pub residual: f32,
    /// Iterations used at level 0.
    pub iterations: u32,
}

/// Padding the pyramid needs beyond the window radius: the template's one-pixel ring, the
/// bilinear neighbour, and the lanes the hot loop reads past the window.
pub const MARGIN_BEYOND_RADIUS: usize = LANES + 3;

/// Per-worker buffers, reused across points.
struct Scratch {
    template: Vec<f32>,
    /// The template's (2 r + 1)² interior, rows padded to whole vectors; `gx`, `gy` alike.
    /// Padding entries stay zero (zero gradient), so they add nothing.
    inner: Vec<f32x8>,
    gx: Vec<f32x8>,
    gy: Vec<f32x8>,
    patch: Vec<f32>,
    /// The level pixels under the current patch: loaded once and reused by every iteration
    /// whose patch keeps the same integer origin (most of them, once steps are sub-pixel).
    window: Window,
    /// The window [`sample_patch`] fills (templates and the final patch).
    sampler: Window,
}

impl Scratch {
    fn new(r: usize) -> Scratch {
        let n = 2 * r + 1;
        let vectors = n * padded(n) / LANES;
        Scratch {
            template: vec![0.0; (n + 2) * (n + 2)],
            inner: vec![f32x8::ZERO; vectors],
            gx: vec![f32x8::ZERO; vectors],
            gy: vec![f32x8::ZERO; vectors],
            patch: vec![0.0; n * n],
            window: Window::new(n),
            sampler: Window::new(n + 2),
        }
    }
}

/// The order in which to visit `points` so that consecutive ones read nearby rows and columns
/// of the levels (bands of 16 rows, by column within a band): the patches' pixels are then
/// mostly in cache. Each point's result does not depend on it.
fn spatial_order(points: &[(f64, f64)]) -> Vec<usize> {
    let band = |v: f64| {
        if v.is_finite() {
            (v / 16.0).floor() as i64
        } else {
            i64::MAX
        }
    };
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| {
        let (pa, pb) = (points[a], points[b]);
        band(pa.1).cmp(&band(pb.1)).then(pa.0.total_cmp(&pb.0))
    });
    order
}

/// Results computed in `order` put back in the points' own order.
fn unpermute(order: &[usize], results: Vec<Flow>) -> Vec<Flow> {
    let mut out = vec![lost(FlowStatus::OutOfImage); results.len()];
    for (&k, f) in order.iter().zip(results) {
        out[k] = f;
    }
    out
}

/// Tracks `points` from `prev` to `next`. `guesses` (same length) are initial positions in
/// `next` (for example a motion prediction); without them each point starts where it was.
pub fn track_serial(
    prev: &Pyramid,
    next: &Pyramid,
    points: &[(f64, f64)],
    guesses: Option<&[(f64, f64)]>,
    params: &KltParams,
) -> Vec<Flow> {
    let mut scratch = Scratch::new(params.window_radius);
    let order = spatial_order(points);
    let flows = order
        .iter()
        .map(|&k| {
            let p = points[k];
            let g = guesses.map_or(p, |g| g[k]);
            track_one(prev, next, p, g, params, &mut scratch)
        })
        .collect();
    unpermute(&order, flows)
}

/// The rayon twin of [`track_serial`]: same arguments, identical results.
pub fn track_parallel(
    prev: &Pyramid,
    next: &Pyramid,
    points: &[(f64, f64)],
    guesses: Option<&[(f64, f64)]>,
    params: &KltParams,
) -> Vec<Flow> {
    let order = spatial_order(points);
    let flows = order
        .par_iter()
        .with_min_len(16)
        .map_init(
            || Scratch::new(params.window_radius),
            |scratch, &k| {
                let p = points[k];
                let g = guesses.map_or(p, |g| g[k]);
                track_one(prev, next, p, g, params, scratch)
            },
        )
        .collect();
    unpermute(&order, flows)
}

/// Top-left pixel indices of a (2 rad + 1)² patch centred at index coordinates (x, y), and
/// the bilinear weights every sample of it shares; x is reduced into the level's width, y
/// clamped to the padded rows.
#[inline]
fn patch_origin(level: &Level, x: f64, y: f64, rad: usize) -> (isize, isize, [f32; 4]) {
    let w = level.width as f64;
    let x = (x + 0.5).rem_euclid(w) - 0.5;
    let lim = (level.margin - rad - 1) as f64;
    let y = y.clamp(-lim, level.height as f64 - 1.0 + lim - 1.0);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
    let weights = [
        (1.0 - fx) * (1.0 - fy),
        fx * (1.0 - fy),
        (1.0 - fx) * fy,
        fx * fy,
    ];
    (
        x0 as isize - rad as isize,
        y0 as isize - rad as isize,
        weights,
    )
}

/// Samples a (2 rad + 1)² patch centred at index coordinates (x, y) into `out`, through
/// `window` (which it reloads).
fn sample_patch(level: &Level, x: f64, y: f64, rad: usize, out: &mut [f32], window: &mut Window) {
    let (x0, y0, weights) = patch_origin(level, x, y, rad);
    window.invalidate();
    window.load(level, x0, y0, 2 * rad + 1);
    window.sample_all(weights, out);
}

/// The plain scalar sampling [`sample_patch`] is tested against.
#[cfg(test)]
fn sample_patch_direct(level: &Level, x: f64, y: f64, rad: usize, out: &mut [f32]) {
    let (x0, y0, [w00, w01, w10, w11]) = patch_origin(level, x, y, rad);
    let n = 2 * rad + 1;
    for (b, row) in out.chunks_exact_mut(n).enumerate() {
        let o = level.index(x0, y0 + b as isize);
        let top = level.slice(o, n + 1);
        let bottom = level.slice(o + level.stride, n + 1);
        for (a, dst) in row.iter_mut().enumerate() {
            let (p00, p01) = (f32::from(top[a]), f32::from(top[a + 1]));
            let (p10, p11) = (f32::from(bottom[a]), f32::from(bottom[a + 1]));
            *dst = w00 * p00 + w01 * p01 + w10 * p10 + w11 * p11;
        }
    }
}

/// The steepest-descent vector Σ (J(x) - T(x)) ∇T(x) of the patch of `level` centred at
/// (x, y) against the template the scratch holds: sampling and accumulation in one pass, the
/// kernel's hot loop, eight columns a vector. Each lane adds its terms in the order of
/// [`mismatch_direct`]'s, so the two agree to the bit.
fn mismatch(level: &Level, x: f64, y: f64, rad: usize, s: &mut Scratch) -> (f32, f32) {
    let (x0, y0, weights) = patch_origin(level, x, y, rad);
    let n = 2 * rad + 1;
    s.window.load(level, x0, y0, n);
    let w = weights.map(f32x8::splat);
    let chunks = s.window.chunks();
    let (mut ax, mut ay) = (f32x8::ZERO, f32x8::ZERO);
    for b in 0..n {
        for c in 0..chunks {
            let k = b * chunks + c;
            let e = s.window.sample(b, c, &w) - s.inner[k];
            ax += e * s.gx[k];
            ay += e * s.gy[k];
        }
    }
    (ax.to_array().iter().sum(), ay.to_array().iter().sum())
}

/// [`mismatch`] reading the level directly, with no window: the reference it is tested
/// against.
#[cfg(test)]
fn mismatch_direct(
    level: &Level,
    x: f64,
    y: f64,
    rad: usize,
    tpl: &[f32],
    gx: &[f32],
    gy: &[f32],
) -> (f32, f32) {
    let (x0, y0, [w00, w01, w10, w11]) = patch_origin(level, x, y, rad);
    let n = 2 * rad + 1;
    let np = padded(n);
    let (mut ax, mut ay) = ([0.0f32; LANES], [0.0f32; LANES]);
    for b in 0..n {
        let o = level.index(x0, y0 + b as isize);
        let top = level.slice(o, np + 1);
        let bottom = level.slice(o + level.stride, np + 1);
        let chunks = top[..np]
            .chunks_exact(LANES)
            .zip(top[1..].chunks_exact(LANES))
            .zip(bottom[..np].chunks_exact(LANES))
            .zip(bottom[1..].chunks_exact(LANES))
            .zip(tpl[b * np..(b + 1) * np].chunks_exact(LANES))
            .zip(gx[b * np..(b + 1) * np].chunks_exact(LANES))
            .zip(gy[b * np..(b + 1) * np].chunks_exact(LANES));
        for ((((((t0, t1), b0), b1), t), gxc), gyc) in chunks {
            for l in 0..LANES {
                let v = w00 * f32::from(t0[l])
                    + w01 * f32::from(t1[l])
                    + w10 * f32::from(b0[l])
                    + w11 * f32::from(b1[l]);
                let e = v - t[l];
                ax[l] += e * gxc[l];
                ay[l] += e * gyc[l];
            }
        }
    }
    (ax.iter().sum(), ay.iter().sum())
}

/// Fills the scratch's template interior and gradients from `s.template` (the (2 r + 3)²
/// samples around the point) and returns the structure tensor `(hxx, hxy, hyy)`, or None
/// when the patch has too little texture to track.
fn prepare_template(s: &mut Scratch, r: usize, min_eigenvalue: f32) -> Option<(f32, f32, f32)> {
    let n = 2 * r + 1;
    let np = padded(n);
    let area = (n * n) as f32;
    let tn = n + 2;
    let inner: &mut [f32] = wide::bytemuck::cast_slice_mut(&mut s.inner);
    let gxs: &mut [f32] = wide::bytemuck::cast_slice_mut(&mut s.gx);
    let gys: &mut [f32] = wide::bytemuck::cast_slice_mut(&mut s.gy);
    for b in 0..n {
        for a in 0..n {
            let c = (b + 1) * tn + a + 1;
            inner[b * np + a] = s.template[c];
            gxs[b * np + a] = 0.5 * (s.template[c + 1] - s.template[c - 1]);
            gys[b * np + a] = 0.5 * (s.template[c + tn] - s.template[c - tn]);
        }
    }
    // The structure tensor in lanes (a sum in one running total would wait on every add).
    let (mut vxx, mut vxy, mut vyy) = (f32x8::ZERO, f32x8::ZERO, f32x8::ZERO);
    for (&gx, &gy) in s.gx.iter().zip(&s.gy) {
        vxx += gx * gx;
        vxy += gx * gy;
        vyy += gy * gy;
    }
    let (hxx, hxy, hyy) = (vxx.reduce_add(), vxy.reduce_add(), vyy.reduce_add());
    let det = hxx * hyy - hxy * hxy;
    let min_eig = 0.5 * (hxx + hyy - ((hxx - hyy).powi(2) + 4.0 * hxy * hxy).sqrt()) / area;
    (min_eig >= min_eigenvalue && det > f32::EPSILON * area * area).then_some((hxx, hxy, hyy))
}

/// Gauss–Newton iterations of one level from index position `q`, against the template the
/// scratch holds; returns the position and the iterations used.
fn iterate_level(
    ln: &Level,
    mut q: (f64, f64),
    r: usize,
    (hxx, hxy, hyy): (f32, f32, f32),
    params: &KltParams,
    s: &mut Scratch,
) -> Result<((f64, f64), u32), FlowStatus> {
    // A new level or template: whatever the window holds is another level's.
    s.window.invalidate();
    let inv = 1.0 / (hxx * hyy - hxy * hxy);
    let mut last_step = (0.0f32, 0.0f32);
    let mut iterations = 0;
    for it in 0..params.max_iterations {
        if !(q.1 > -1.0 && q.1 < ln.height as f64 && q.0.is_finite()) {
            return Err(FlowStatus::OutOfImage);
        }
        let (bx, by) = mismatch(ln, q.0, q.1, r, s);
        let step = (inv * (hyy * bx - hxy * by), inv * (hxx * by - hxy * bx));
        q = (q.0 - f64::from(step.0), q.1 - f64::from(step.1));
        iterations = it + 1;
        let eps2 = params.epsilon_px * params.epsilon_px;
        if step.0 * step.0 + step.1 * step.1 < eps2 {
            break;
        }
        // Oscillating between two positions: settle in the middle (as OpenCV does).
        let (ox, oy) = (step.0 + last_step.0, step.1 + last_step.1);
        if it > 0 && ox * ox + oy * oy < eps2 {
            q = (q.0 + 0.5 * f64::from(step.0), q.1 + 0.5 * f64::from(step.1));
            break;
        }
        last_step = step;
    }
    Ok((q, iterations))
}

/// The flow at level-0 index position `q`: its residual against the template the scratch
/// holds, and the status that residual earns.
fn finish(
    l0: &Level,
    q: (f64, f64),
    r: usize,
    iterations: u32,
    params: &KltParams,
    s: &mut Scratch,
) -> Flow {
    let n = 2 * r + 1;
    if !(q.1 > -1.0 && q.1 < l0.height as f64 && q.0.is_finite()) {
        return lost(FlowStatus::OutOfImage);
    }
    sample_patch(l0, q.0, q.1, r, &mut s.patch, &mut s.sampler);
    let tn = n + 2;
    let mut sum = 0.0f32;
    for b in 0..n {
        for a in 0..n {
            sum += (s.patch[b * n + a] - s.template[(b + 1) * tn + a + 1]).abs();
        }
    }
    let residual = sum / (n * n) as f32;
    let u = (q.0 + 0.5).rem_euclid(l0.width as f64);
    let v = q.1 + 0.5;
    Flow {
        u,
        v,
        status: if residual <= params.max_residual {
            FlowStatus::Tracked
        } else {
            FlowStatus::HighResidual
        },
        residual,
        iterations,
    }
}

fn lost(status: FlowStatus) -> Flow {
    Flow {
        u: f64::NAN,
        v: f64::NAN,
        status,
        residual: f32::NAN,
        iterations: 0,
    }
}

/// Tracks one point through the pyramid, coarse to fine.
fn track_one(
    prev: &Pyramid,
    next: &Pyramid,
    p: (f64, f64),
    guess: (f64, f64),
    params: &KltParams,
    s: &mut Scratch,
) -> Flow {
    let r = params.window_radius;
    if !(p.0.is_finite() && p.1.is_finite() && guess.0.is_finite() && guess.1.is_finite()) {
        return lost(FlowStatus::OutOfImage);
    }
    let top = prev.levels.len().min(next.levels.len()) - 1;
    // Position in `next`, in index units (x = u - 0.5) of the current level.
    let scale_top = 0.5f64.powi(top as i32);
    let mut q = (guess.0 * scale_top - 0.5, guess.1 * scale_top - 0.5);
    let mut iterations = 0;
    for l in (0..=top).rev() {
        let scale = 0.5f64.powi(l as i32);
        if l < top {
            q = (2.0 * q.0 + 0.5, 2.0 * q.1 + 0.5);
        }
        let (lp, ln) = (&prev.levels[l], &next.levels[l]);
        let px = (p.0 * scale - 0.5, p.1 * scale - 0.5);
        sample_patch(lp, px.0, px.1, r + 1, &mut s.template, &mut s.sampler);
        let Some(hess) = prepare_template(s, r, params.min_eigenvalue) else {
            if l == 0 {
                return lost(FlowStatus::LowTexture);
            }
            continue;
        };
        match iterate_level(ln, q, r, hess, params, s) {
            Ok((qn, it)) => (q, iterations) = (qn, it),
            Err(status) => return lost(status),
        }
    }
    finish(&next.levels[0], q, r, iterations, params, s)
}

/// A feature's appearance where it was first seen: the level-0 patch (with its one-pixel
/// ring for gradients) that later frames are matched against, so that a long track's
/// position does not drift as frame-to-frame errors add up.
#[derive(Debug, Clone, PartialEq)]
pub struct Template {
    samples: Vec<f32>,
}

impl Template {
    /// Samples the patch of radius `window_radius` around DESIGN §2 pixel `p` of `pyr`.
    pub fn sample(pyr: &Pyramid, p: (f64, f64), window_radius: usize) -> Template {
        let n = 2 * window_radius + 3;
        let mut samples = vec![0.0; n * n];
        sample_patch(
            &pyr.levels[0],
            p.0 - 0.5,
            p.1 - 0.5,
            window_radius + 1,
            &mut samples,
            &mut Window::new(n),
        );
        Template { samples }
    }
}

/// Refines positions in `next` (DESIGN §2 pixels, e.g. frame-to-frame KLT results) against
/// each point's [`Template`] on the full-resolution level only; `templates[k]` belongs to
/// `starts[k]`. The result's residual is against the template.
pub fn refine_to_templates(
    next: &Pyramid,
    templates: &[&Template],
    starts: &[(f64, f64)],
    params: &KltParams,
) -> Vec<Flow> {
    let r = params.window_radius;
    let m = templates.len().min(starts.len());
    let order = spatial_order(&starts[..m]);
    let flows = order
        .par_iter()
        .with_min_len(16)
        .map_init(
            || Scratch::new(r),
            |s, &k| {
                let (tpl, p) = (templates[k], starts[k]);
                if !(p.0.is_finite() && p.1.is_finite()) || tpl.samples.len() != s.template.len() {
                    return lost(FlowStatus::OutOfImage);
                }
                s.template.copy_from_slice(&tpl.samples);
                let Some(hess) = prepare_template(s, r, params.min_eigenvalue) else {
                    return lost(FlowStatus::LowTexture);
                };
                let l0 = &next.levels[0];
                match iterate_level(l0, (p.0 - 0.5, p.1 - 0.5), r, hess, params, s) {
                    Ok((q, it)) => finish(l0, q, r, it, params, s),
                    Err(status) => lost(status),
                }
            },
        )
        .collect();
    unpermute(&order, flows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A smooth random texture that wraps horizontally: a sum of periodic sinusoids.
    fn texture(w: u32, h: u32, dx: f64, dy: f64) -> image::GrayImage {
        let waves: Vec<(f64, f64, f64)> = (0..24)
            .map(|k| {
                let kf = f64::from(k);
                ((1 + k % 7) as f64, 2.0 + (kf * 1.7) % 9.0, kf * 0.9)
            })
            .collect();
        image::GrayImage::from_fn(w, h, |i, j| {
            let u = f64::from(i) + 0.5 - dx;
            let v = f64::from(j) + 0.5 - dy;
            let mut s = 0.0;
            for (kx, ky, ph) in &waves {
                s += (2.0 * std::f64::consts::PI * (kx * 4.0 * u / f64::from(w) + ky * v / 64.0)
                    + ph)
                    .sin();
            }
            image::Luma([(128.0 + 18.0 * s).clamp(0.0, 255.0) as u8])
        })
    }

    fn params() -> KltParams {
        KltParams {
            window_radius: 7,
            max_iterations: 30,
            epsilon_px: 0.01,
            min_eigenvalue: 1.0,
            max_residual: 20.0,
        }
    }

    #[test]
    fn recovers_a_known_shift_across_the_seam() {
        let (w, h) = (256, 128);
        let a = texture(w, h, 0.0, 0.0);
        let b = texture(w, h, 3.4, -1.7);
        let pa = Pyramid::build(&a, 3, 7 + MARGIN_BEYOND_RADIUS, 8, false);
        let pb = Pyramid::build(&b, 3, 7 + MARGIN_BEYOND_RADIUS, 8, false);
        let pts: Vec<(f64, f64)> = vec![(254.5, 60.0), (1.2, 70.3), (128.0, 64.0), (40.7, 30.2)];
        let flows = track_serial(&pa, &pb, &pts, None, &params());
        for (p, f) in pts.iter().zip(&flows) {
            assert_eq!(f.status, FlowStatus::Tracked, "{p:?}: {f:?}");
            let du = (f.u - (p.0 + 3.4)).rem_euclid(256.0);
            let du = if du > 128.0 { du - 256.0 } else { du };
            assert!(
                du.abs() < 0.1 && (f.v - (p.1 - 1.7)).abs() < 0.1,
                "{p:?}: {f:?}"
            );
            assert!((0.0..256.0).contains(&f.u));
        }
    }

    #[test]
    fn flat_patch_is_low_texture() {
        let a = image::GrayImage::from_pixel(128, 64, image::Luma([90]));
        let pa = Pyramid::build(&a, 3, 7 + MARGIN_BEYOND_RADIUS, 8, false);
        let f = track_serial(&pa, &pa, &[(60.0, 30.0)], None, &params());
        assert_eq!(f[0].status, FlowStatus::LowTexture);
    }

    #[test]
    fn non_finite_input_is_lost_not_a_panic() {
        let a = texture(128, 64, 0.0, 0.0);
        let pa = Pyramid::build(&a, 3, 7 + MARGIN_BEYOND_RADIUS, 8, false);
        let f = track_serial(&pa, &pa, &[(f64::NAN, 3.0), (1e300, 3.0)], None, &params());
        assert_ne!(f[0].status, FlowStatus::Tracked);
        assert!(f[1].u.is_nan() || (0.0..128.0).contains(&f[1].u));
    }

    proptest! {
        #[test]
        fn lane_summed_tensor_equals_the_running_sum(x in 0.0f64..192.0, y in 8.0f64..88.0) {
            let a = texture(192, 96, 0.0, 0.0);
            let pa = Pyramid::build(&a, 1, 7 + MARGIN_BEYOND_RADIUS, 8, false);
            let r = 7;
            let mut s = Scratch::new(r);
            sample_patch(&pa.levels[0], x, y, r + 1, &mut s.template, &mut s.sampler);
            let (hxx, hxy, hyy) = prepare_template(&mut s, r, 0.0).expect("textured");
            // The plain running sums over the same central differences.
            let (n, tn) = (2 * r + 1, 2 * r + 3);
            let (mut xx, mut xy, mut yy) = (0.0f64, 0.0f64, 0.0f64);
            for b in 0..n {
                for a in 0..n {
                    let c = (b + 1) * tn + a + 1;
                    let gx = f64::from(0.5 * (s.template[c + 1] - s.template[c - 1]));
                    let gy = f64::from(0.5 * (s.template[c + tn] - s.template[c - tn]));
                    xx += gx * gx;
                    xy += gx * gy;
                    yy += gy * gy;
                }
            }
            let tol = 1e-5 * (xx + yy);
            prop_assert!((f64::from(hxx) - xx).abs() <= tol, "{hxx} vs {xx}");
            prop_assert!((f64::from(hxy) - xy).abs() <= tol, "{hxy} vs {xy}");
            prop_assert!((f64::from(hyy) - yy).abs() <= tol, "{hyy} vs {yy}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        #[test]
        fn windowed_mismatch_equals_the_direct_one(x in 0.0f64..192.0, y in 8.0f64..88.0,
                                                   steps in proptest::collection::vec((-1.5f64..1.5, -1.5f64..1.5), 1..12)) {
            // A walk of positions as the iterations take: some keep the integer origin (the
            // window is reused), some cross it (reloaded), some cross the seam.
            let a = texture(192, 96, 0.0, 0.0);
            let pa = Pyramid::build(&a, 2, 7 + MARGIN_BEYOND_RADIUS, 8, false);
            let r = 7;
            let mut s = Scratch::new(r);
            sample_patch(&pa.levels[0], x, y, r + 1, &mut s.template, &mut s.sampler);
            let mut direct_template = vec![0.0; s.template.len()];
            sample_patch_direct(&pa.levels[0], x, y, r + 1, &mut direct_template);
            prop_assert!(direct_template.iter().zip(&s.template).all(|(a, b)| a.to_bits() == b.to_bits()));
            prop_assume!(prepare_template(&mut s, r, 0.0).is_some());
            let (inner, gx, gy): (Vec<f32>, Vec<f32>, Vec<f32>) = (
                wide::bytemuck::cast_slice(&s.inner).to_vec(),
                wide::bytemuck::cast_slice(&s.gx).to_vec(),
                wide::bytemuck::cast_slice(&s.gy).to_vec(),
            );
            let (mut qx, mut qy) = (x, y);
            for (dx, dy) in steps {
                qx += dx;
                qy += dy;
                for level in &pa.levels {
                    s.window.invalidate();
                    let direct = mismatch_direct(level, qx, qy, r, &inner, &gx, &gy);
                    let windowed = mismatch(level, qx, qy, r, &mut s);
                    let again = mismatch(level, qx + 0.01, qy, r, &mut s);
                    let direct_again = mismatch_direct(level, qx + 0.01, qy, r, &inner, &gx, &gy);
                    prop_assert_eq!(windowed.0.to_bits(), direct.0.to_bits());
                    prop_assert_eq!(windowed.1.to_bits(), direct.1.to_bits());
                    prop_assert_eq!(again.0.to_bits(), direct_again.0.to_bits());
                    prop_assert_eq!(again.1.to_bits(), direct_again.1.to_bits());
                }
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn parallel_twin_matches_serial(dx in -4.0f64..4.0, dy in -3.0f64..3.0, seed in 0u32..1000) {
            let a = texture(192, 96, 0.0, 0.0);
            let b = texture(192, 96, dx, dy);
            let pa = Pyramid::build(&a, 3, 7 + MARGIN_BEYOND_RADIUS, 8, false);
            let pb = Pyramid::build(&b, 3, 7 + MARGIN_BEYOND_RADIUS, 8, false);
            let pts: Vec<(f64, f64)> = (0..40u32)
                .map(|k| {
                    let x = (k.wrapping_mul(2_654_435_761) ^ seed) % 19_200;
                    (f64::from(x) / 100.0, 20.0 + f64::from(k))
                })
                .collect();
            let s = track_serial(&pa, &pb, &pts, None, &params());
            let p = track_parallel(&pa, &pb, &pts, None, &params());
            // Points are visited in a spatial order; each result is still its own point's.
            for (k, &pt) in pts.iter().enumerate().step_by(7) {
                let alone = track_serial(&pa, &pb, &[pt], None, &params());
                prop_assert_eq!(alone[0].status, s[k].status);
                prop_assert!(alone[0].u.to_bits() == s[k].u.to_bits() || (alone[0].u.is_nan() && s[k].u.is_nan()));
            }
            for (x, y) in s.iter().zip(&p) {
                prop_assert_eq!(x.status, y.status);
                prop_assert!(x.u.to_bits() == y.u.to_bits() || (x.u.is_nan() && y.u.is_nan()));
            }
        }
    }
}
