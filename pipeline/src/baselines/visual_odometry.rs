//! The `visual_odometry` baseline: the rig's motion from the images alone, as monocular visual
//! odometry would give it, with only its unknown scale taken from the scan.
//!
//! 1. Rotation, frame to frame: for each pair of consecutive frames, the essential matrix
//!    `b_i · (t × R b_j) = 0` on the tracked features' unit bearings (8-point solver inside
//!    RANSAC), then a robust LM refinement of (R, t) on the angular epipolar error; the relative
//!    rotations are chained.
//! 2. Translation, keyframe to keyframe (consecutive frames of a slowly swaying rig have
//!    almost no parallax): the next keyframe is the first frame whose rotation-compensated
//!    parallax reaches a threshold; its translation direction is solved with the chained
//!    rotation known (2-point RANSAC, then least squares on the inliers); the relative scale of
//!    consecutive keyframe steps comes from the depths of features triangulated in both;
//!    frames between keyframes are interpolated.
//! 3. Scale: one global factor, the median ratio of the scan's range to a 2D-3D pair's point
//!    over the range of its feature triangulated by the odometry.

use crate::associate::Obs2d;
use crate::error::Result;
use crate::estimate::{
    Damping, LeastSquares, LmSettings, Normal, Shrink, SplitMix64, Stop, huber, minimise,
};
use crate::geometry::equirect_unproject;
use crate::motion::Problem;
use crate::verdict::{Verdict, no_solution};
use nalgebra::{
    Isometry3, Matrix3, Rotation3, SMatrix, SymmetricEigen, Translation3, UnitQuaternion, Vector3,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Settings of the visual-odometry baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VisualOdometryConfig {
    /// RANSAC inlier threshold on the angular epipolar error, pixels.
    pub ransac_threshold_px: f64,
    pub ransac_iterations: usize,
    /// Fewest features two frames must share to relate them.
    pub min_shared_features: usize,
    /// A new keyframe once the median rotation-compensated parallax reaches this, pixels.
    pub keyframe_parallax_px: f64,
    /// Largest keyframe step in frames, however small the parallax.
    pub max_keyframe_gap: usize,
    /// Triangulated features with less parallax than this (pixels) are not used for scale.
    pub min_triangulation_parallax_px: f64,
    /// Seed of RANSAC's sampling (the result is deterministic for a seed).
    pub seed: u64,
}

impl Default for VisualOdometryConfig {
    fn default() -> Self {
        VisualOdometryConfig {
            ransac_threshold_px: 1.0,
            ransac_iterations: 200,
            min_shared_features: 12,
            keyframe_parallax_px: 2.0,
            max_keyframe_gap: 16,
            min_triangulation_parallax_px: 0.5,
            seed: 1,
        }
    }
}

/// What the odometry did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VisualOdometryDiagnostics {
    /// Consecutive frame pairs related by an essential matrix.
    pub frame_pairs: usize,
    /// Mean RANSAC inlier fraction of those pairs.
    pub mean_inlier_fraction: f64,
    /// Frame slots chosen as keyframes.
    pub keyframes: Vec<u32>,
    /// Keyframe steps whose relative scale could not be measured (taken equal to the last).
    pub scale_breaks: usize,
    /// The global scale from the scan, metres per odometry unit, and its number of samples.
    pub scale: f64,
    pub scale_samples: usize,
}

/// Angular distance of bearing `bi` from the epipolar plane of `q = R b_j` and `t`.
fn epipolar_error(bi: &Vector3<f64>, q: &Vector3<f64>, t: &Vector3<f64>) -> f64 {
    let n = t.cross(q);
    let norm = n.norm();
    if norm < 1e-15 {
        return 0.0;
    }
    (bi.dot(&n) / norm).abs()
}

/// The essential matrix through 8 or more correspondences (`b_i^T E b_j = 0`), projected onto
/// the essential manifold.
fn eight_point(pairs: &[(Vector3<f64>, Vector3<f64>)], idx: &[usize]) -> Option<Matrix3<f64>> {
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for &k in idx {
        let (bi, bj) = &pairs[k];
        let row = SMatrix::<f64, 9, 1>::from_fn(|r, _| bi[r / 3] * bj[r % 3]);
        ata += row * row.transpose();
    }
    let eig = SymmetricEigen::new(ata);
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let v = eig.eigenvectors.column(imin);
    let e = Matrix3::from_fn(|r, c| v[3 * r + c]);
    let svd = e.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    Some(u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 0.0)) * vt)
}

/// The relative pose (R, unit t) in an essential matrix that best maps bearings `b_j` onto
/// `b_i` (of the two rotations, the twisted one turns bearings by about 180°), with the sign
/// of t by the majority of positive depths.
fn decompose(
    e: &Matrix3<f64>,
    pairs: &[(Vector3<f64>, Vector3<f64>)],
    inliers: &[usize],
) -> Option<(Rotation3<f64>, Vector3<f64>)> {
    let svd = e.svd(true, true);
    let (mut u, mut vt) = (svd.u?, svd.v_t?);
    if u.determinant() < 0.0 {
        u = -u;
    }
    if vt.determinant() < 0.0 {
        vt = -vt;
    }
    let w = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let candidates = [u * w * vt, u * w.transpose() * vt];
    let alignment = |r: &Matrix3<f64>| -> f64 {
        inliers
            .iter()
            .map(|&k| pairs[k].0.dot(&(r * pairs[k].1)))
            .sum()
    };
    let r = if alignment(&candidates[0]) >= alignment(&candidates[1]) {
        candidates[0]
    } else {
        candidates[1]
    };
    let r = Rotation3::from_matrix_unchecked(r);
    let mut t = u.column(2).into_owned();
    if positive_depths(&r, &t, pairs, inliers) < positive_depths(&r, &(-t), pairs, inliers) {
        t = -t;
    }
    Some((r, t))
}

/// Depths (λ_i, λ_j) with `λ_i b_i ≈ λ_j R b_j + t`, by least squares (midpoint method).
fn triangulate(bi: &Vector3<f64>, q: &Vector3<f64>, t: &Vector3<f64>) -> Option<(f64, f64)> {
    let a11 = 1.0;
    let a12 = -bi.dot(q);
    let a22 = 1.0;
    let det = a11 * a22 - a12 * a12;
    if det < 1e-12 {
        return None;
    }
    let r1 = bi.dot(t);
    let r2 = -q.dot(t);
    let li = (a22 * r1 - a12 * r2) / det;
    let lj = (a11 * r2 - a12 * r1) / det;
    Some((li, lj))
}

fn positive_depths(
    r: &Rotation3<f64>,
    t: &Vector3<f64>,
    pairs: &[(Vector3<f64>, Vector3<f64>)],
    inliers: &[usize],
) -> usize {
    inliers
        .iter()
        .filter(|&&k| {
            let q = r * pairs[k].1;
            triangulate(&pairs[k].0, &q, t).is_some_and(|(a, b)| a > 0.0 && b > 0.0)
        })
        .count()
}

/// Frame j's rotation and unit translation in frame i, and the RANSAC inlier fraction.
type RelativeMotion = (Rotation3<f64>, Vector3<f64>, f64);

/// Relative pose of frame j in frame i from bearing pairs `(b_i, b_j)`: RANSAC on the
/// 8-point essential matrix, then robust LM on the epipolar error of the inliers. Returns the
/// pose and the inlier fraction.
fn relative_pose(
    pairs: &[(Vector3<f64>, Vector3<f64>)],
    threshold_rad: f64,
    iterations: usize,
    rng: &mut SplitMix64,
) -> Option<RelativeMotion> {
    if pairs.len() < 8 {
        return None;
    }
    let mut best: Vec<usize> = Vec::new();
    let mut best_score = f64::INFINITY;
    for _ in 0..iterations {
        let sample = rng.distinct(8, pairs.len());
        let Some(e) = eight_point(pairs, &sample) else {
            continue;
        };
        // MSAC score: truncated squared errors (sin of the angle to the epipolar plane).
        let mut score = 0.0;
        let mut inliers = Vec::new();
        for (k, (bi, bj)) in pairs.iter().enumerate() {
            let n = e * bj;
            let err = if n.norm() > 1e-15 {
                (bi.dot(&n) / n.norm()).abs()
            } else {
                0.0
            };
            if err < threshold_rad {
                score += err * err;
                inliers.push(k);
            } else {
                score += threshold_rad * threshold_rad;
            }
        }
        if score < best_score {
            best_score = score;
            best = inliers;
        }
    }
    if best.len() < 8 {
        return None;
    }
    let e = eight_point(pairs, &best)?;
    let (r, t) = decompose(&e, pairs, &best)?;
    let inlier_pairs: Vec<(Vector3<f64>, Vector3<f64>)> = best.iter().map(|&k| pairs[k]).collect();
    // The translation is barely observable between close frames, and the epipolar cost then
    // has local minima that bias the rotation: refine from the decomposition's t, the
    // least-squares t for its R and directions spread over the sphere; keep the best end.
    let mut starts = vec![t];
    if let Some(t_ls) = linear_translation(&inlier_pairs, &r, &t) {
        starts.push(t_ls);
    }
    starts.extend(sphere_directions(TRANSLATION_STARTS));
    let (r, t, _) = starts
        .iter()
        .filter_map(|t0| refine_relative_pose(&inlier_pairs, r, *t0, threshold_rad))
        .min_by(|a, b| a.2.total_cmp(&b.2))?;
    Some((r, t, best.len() as f64 / pairs.len() as f64))
}

/// Extra starting directions of the relative-pose refinement.
const TRANSLATION_STARTS: usize = 6;

/// `n` directions spread evenly over the unit sphere (a Fibonacci lattice).
fn sphere_directions(n: usize) -> impl Iterator<Item = Vector3<f64>> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n).map(move |i| {
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
        let r = (1.0 - z * z).sqrt();
        let a = golden * i as f64;
        Vector3::new(r * a.cos(), r * a.sin(), z)
    })
}

/// The least-squares translation direction for a known rotation: the unit t closest to
/// orthogonal to every `(R b_j) × b_i`, its sign along `previous`.
fn linear_translation(
    pairs: &[(Vector3<f64>, Vector3<f64>)],
    r: &Rotation3<f64>,
    previous: &Vector3<f64>,
) -> Option<Vector3<f64>> {
    let mut m = Matrix3::zeros();
    for (bi, bj) in pairs {
        let n = (r * bj).cross(bi);
        m += n * n.transpose();
    }
    let eig = SymmetricEigen::new(m);
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let t = eig.eigenvectors.column(imin).into_owned();
    Some(if t.dot(previous) < 0.0 { -t } else { t })
}

/// Tangent basis of the unit sphere at `t`.
fn tangent_basis(t: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let a = if t.x.abs() < 0.6 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = t.cross(&a).normalize();
    (e1, t.cross(&e1))
}

/// Refines (R, unit t) on the angular epipolar error of the inliers: robust (Huber) LM over
/// the 5 degrees of freedom (a rotation increment, and t moved on the sphere). The motion
/// crate's pose solver is not used because its translation has 3 free components, and the
/// unobservable one (t's length) stalls it when the parallax is tiny.
fn refine_relative_pose(
    pairs: &[(Vector3<f64>, Vector3<f64>)],
    r: Rotation3<f64>,
    t: Vector3<f64>,
    huber_rad: f64,
) -> Option<(Rotation3<f64>, Vector3<f64>, f64)> {
    let problem = RelativePose { pairs, huber_rad };
    let settings = LmSettings {
        damping: Damping {
            initial: 1e-3,
            diagonal_floor: 1e-12,
            diagonal_add: 0.0,
            tries: 10,
            singular_factor: 10.0,
            reject_factor: 4.0,
            accept: Shrink::Divide(3.0),
            min_lambda: 1e-12,
        },
        stop: Stop {
            step_l2: None,
            step_max: Some(1e-13),
            cost_relative: Some(1e-15),
        },
        max_iterations: 30,
    };
    let m = minimise(&problem, (r, t), &settings)?;
    Some((m.params.0, m.params.1, m.cost))
}

type V5 = SMatrix<f64, 5, 1>;

/// The relative pose (R, unit t) on the Huber-weighted epipolar errors of bearing pairs.
struct RelativePose<'a> {
    pairs: &'a [(Vector3<f64>, Vector3<f64>)],
    huber_rad: f64,
}

impl RelativePose<'_> {
    /// (R, t) moved by a rotation increment and a step on t's tangent plane.
    fn moved(r: &Rotation3<f64>, t: &Vector3<f64>, x: &V5) -> (Rotation3<f64>, Vector3<f64>) {
        let (e1, e2) = tangent_basis(t);
        let r2 = Rotation3::from_scaled_axis(Vector3::new(x[0], x[1], x[2])) * r;
        let t2 = (t + x[3] * e1 + x[4] * e2).normalize();
        (r2, t2)
    }
}

impl LeastSquares for RelativePose<'_> {
    type Params = (Rotation3<f64>, Vector3<f64>);
    type Normal = Normal<SMatrix<f64, 5, 5>, V5>;

    fn cost(&self, (r, t): &Self::Params) -> f64 {
        self.pairs
            .iter()
            .map(|(bi, bj)| 0.5 * huber(epipolar_signed(bi, &(r * bj), t), self.huber_rad).1)
            .sum()
    }

    /// The closed-form Jacobian of the signed epipolar error `f = b_i · n / |n|`, `n = t × q`,
    /// `q = R b_j`, in the moves of [`RelativePose::moved`]: a left rotation increment δ turns
    /// `q` by `δ × q`, a tangent step `(a, b)` moves `t` by `a e₁ + b e₂` (its normalisation is
    /// second order); with `w = (b_i − f n̂) / |n|`, `∂f/∂δ = q × (w × t)` and
    /// `∂f/∂(a, b) = w · (e₁,₂ × q)`. Ten central differences per pair cost 20 error
    /// evaluations and were most of the baseline's time.
    fn linearise(&self, (r, t): &Self::Params) -> Self::Normal {
        let (e1, e2) = tangent_basis(t);
        let mut h = SMatrix::<f64, 5, 5>::zeros();
        let mut g = V5::zeros();
        for (bi, bj) in self.pairs {
            let q = r * bj;
            let n = t.cross(&q);
            let norm = n.norm();
            if norm < 1e-15 {
                // The error is taken as 0 there (`epipolar_signed`): no gradient.
                continue;
            }
            let f = bi.dot(&n) / norm;
            let w = (bi - f * n / norm) / norm;
            let d_rot = q.cross(&w.cross(t));
            let j = V5::new(
                d_rot.x,
                d_rot.y,
                d_rot.z,
                w.dot(&e1.cross(&q)),
                w.dot(&e2.cross(&q)),
            );
            let (weight, _) = huber(f.abs(), self.huber_rad);
            h += weight * j * j.transpose();
            g += weight * f * j;
        }
        Normal { h, g }
    }

    fn retract(&self, (r, t): &Self::Params, x: &V5) -> Self::Params {
        Self::moved(r, t, x)
    }
}

/// Signed angular distance of `bi` from the epipolar plane of `q` and `t`.
fn epipolar_signed(bi: &Vector3<f64>, q: &Vector3<f64>, t: &Vector3<f64>) -> f64 {
    let n = t.cross(q);
    let norm = n.norm();
    if norm < 1e-15 { 0.0 } else { bi.dot(&n) / norm }
}

/// Translation direction of frame j in frame i with the relative rotation known:
/// `t · ((R b_j) × b_i) = 0`, 2-point RANSAC then least squares on the inliers, sign by depths.
fn translation_direction(
    pairs: &[(Vector3<f64>, Vector3<f64>)],
    r: &Rotation3<f64>,
    threshold_rad: f64,
    iterations: usize,
    rng: &mut SplitMix64,
) -> Option<(Vector3<f64>, Vec<usize>)> {
    if pairs.len() < 3 {
        return None;
    }
    let normals: Vec<Vector3<f64>> = pairs.iter().map(|(bi, bj)| (r * bj).cross(bi)).collect();
    let inliers_of = |t: &Vector3<f64>| -> (f64, Vec<usize>) {
        let mut score = 0.0;
        let mut inl = Vec::new();
        for (k, (bi, bj)) in pairs.iter().enumerate() {
            let err = epipolar_error(bi, &(r * bj), t);
            if err < threshold_rad {
                score += err * err;
                inl.push(k);
            } else {
                score += threshold_rad * threshold_rad;
            }
        }
        (score, inl)
    };
    let mut best: Option<(f64, Vec<usize>)> = None;
    for _ in 0..iterations {
        let s = rng.distinct(2, pairs.len());
        let t = normals[s[0]].cross(&normals[s[1]]);
        if t.norm() < 1e-15 {
            continue;
        }
        let (score, inl) = inliers_of(&t.normalize());
        if best.as_ref().is_none_or(|b| score < b.0) {
            best = Some((score, inl));
        }
    }
    let (_, inliers) = best?;
    if inliers.len() < 3 {
        return None;
    }
    let mut m = Matrix3::zeros();
    for &k in &inliers {
        m += normals[k] * normals[k].transpose();
    }
    let eig = SymmetricEigen::new(m);
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let mut t = eig.eigenvectors.column(imin).into_owned();
    if positive_depths(r, &t, pairs, &inliers) < positive_depths(r, &(-t), pairs, &inliers) {
        t = -t;
    }
    let (_, inliers) = inliers_of(&t);
    Some((t, inliers))
}

/// Bearings of each frame slot: `(track, unit bearing)`, sorted by track.
fn bearings_per_slot(
    obs: &[Vec<Obs2d>],
    n_slots: usize,
    size: (f64, f64),
) -> Vec<Vec<(u32, Vector3<f64>)>> {
    let mut out = vec![Vec::new(); n_slots];
    for (k, track) in obs.iter().enumerate() {
        for o in track {
            if o.slot < n_slots {
                out[o.slot].push((k as u32, equirect_unproject(o.u, o.v, size.0, size.1)));
            }
        }
    }
    out
}

/// Bearing pairs of the features seen in both slots: `(track, b_i, b_j)`.
fn shared(
    a: &[(u32, Vector3<f64>)],
    b: &[(u32, Vector3<f64>)],
) -> Vec<(u32, Vector3<f64>, Vector3<f64>)> {
    let mut out = Vec::new();
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        match a[i].0.cmp(&b[j].0) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => {
                out.push((a[i].0, a[i].1, b[j].1));
                i += 1;
                j += 1;
            }
        }
    }
    out
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

/// A triangulated feature of one keyframe step: its track and position in W (odometry units).
struct Landmark {
    track: u32,
    point_w: Vector3<f64>,
}

/// Runs the odometry; poses at the problem's frame slots, W = C at the first.
pub(crate) fn run(
    problem: &Problem,
    obs: &[Vec<Obs2d>],
    size: (f64, f64),
    config: &VisualOdometryConfig,
) -> Result<Verdict<(Vec<Isometry3<f64>>, VisualOdometryDiagnostics)>> {
    // The settings were checked with the others (`BaselineConfig::validate`).
    let n = problem.times.len();
    let rad = problem.rad_per_px;
    let threshold = config.ransac_threshold_px * rad;
    let per_slot = bearings_per_slot(obs, n, size);
    let mut rng = SplitMix64::new(config.seed);
    let mut diag = VisualOdometryDiagnostics::default();

    // 1. Rotations, chained over consecutive frames. The frame pairs are independent, so they
    // run in parallel; each pair's RANSAC draws from where the one sequential stream would
    // have left it (its own clone, advanced past the earlier pairs' draws), so the result is
    // the same as one pair after the other, whatever the threads.
    let frame_pairs: Vec<Vec<(Vector3<f64>, Vector3<f64>)>> = (0..n - 1)
        .map(|i| {
            shared(&per_slot[i], &per_slot[i + 1])
                .iter()
                .map(|s| (s.1, s.2))
                .collect()
        })
        .collect();
    let mut streams = Vec::with_capacity(frame_pairs.len());
    for pairs in &frame_pairs {
        streams.push(rng.clone());
        if pairs.len() < config.min_shared_features.max(8) {
            // The run ends at this pair (or an earlier one): no later draw is used.
            break;
        }
        for _ in 0..config.ransac_iterations {
            rng.distinct(8, pairs.len());
        }
    }
    let relative: Vec<Option<RelativeMotion>> = frame_pairs
        .par_iter()
        .zip(streams.into_par_iter())
        .map(|(pairs, mut stream)| {
            if pairs.len() < config.min_shared_features {
                return None;
            }
            relative_pose(pairs, threshold, config.ransac_iterations, &mut stream)
        })
        .collect();
    let mut r_wc = vec![Rotation3::identity(); n];
    let mut inlier_sum = 0.0;
    for i in 0..n - 1 {
        let shared_count = frame_pairs[i].len();
        if shared_count < config.min_shared_features {
            no_solution!(
                Baseline,
                TooFewTracks,
                "visual_odometry: frames {i} and {} share {} tracked features (needs {})",
                i + 1,
                shared_count,
                config.min_shared_features
            );
        }
        let Some((r, _, frac)) = relative.get(i).copied().flatten() else {
            no_solution!(
                Baseline,
                NoRelativePose,
                "visual_odometry: no essential matrix between frames {i} and {}",
                i + 1
            );
        };
        r_wc[i + 1] = r_wc[i] * r;
        inlier_sum += frac;
    }
    diag.frame_pairs = n - 1;
    diag.mean_inlier_fraction = inlier_sum / (n - 1).max(1) as f64;

    // 2. Keyframes by parallax, their translation directions and triangulated features.
    let parallax_px = |a: usize, b: usize| -> (usize, f64) {
        let sh = shared(&per_slot[a], &per_slot[b]);
        let r_ab = r_wc[a].inverse() * r_wc[b];
        let p = sh
            .iter()
            .map(|(_, ba, bb)| ba.angle(&(r_ab * bb)) / rad)
            .collect();
        (sh.len(), median(p).unwrap_or(0.0))
    };
    let mut keyframes = vec![0usize];
    let mut k = 0usize;
    while k < n - 1 {
        let mut next = k + 1;
        let mut j = k + 1;
        while j < n && j - k <= config.max_keyframe_gap {
            let (count, par) = parallax_px(k, j);
            if count < config.min_shared_features {
                break;
            }
            next = j;
            if par >= config.keyframe_parallax_px {
                break;
            }
            j += 1;
        }
        // The last frame always closes the sequence.
        if n - 1 - next < 2 && next != n - 1 {
            let (count, _) = parallax_px(k, n - 1);
            if count >= config.min_shared_features {
                next = n - 1;
            }
        }
        keyframes.push(next);
        k = next;
    }

    // Per keyframe step: unit translation in W, and its landmarks' ranges from both ends.
    struct Step {
        t_w: Vector3<f64>,
        /// Range from the step's end keyframe, per track (unit step length).
        range_at_end: Vec<(u32, f64)>,
        /// Range from the step's start keyframe, per track.
        range_at_start: Vec<(u32, f64)>,
        /// Landmarks in the start keyframe's frame, unit step length.
        points_start: Vec<(u32, Vector3<f64>)>,
    }
    let min_parallax = config.min_triangulation_parallax_px * rad;
    let mut steps: Vec<Step> = Vec::with_capacity(keyframes.len() - 1);
    for w in keyframes.windows(2) {
        let (a, b) = (w[0], w[1]);
        let sh = shared(&per_slot[a], &per_slot[b]);
        let r_ab = r_wc[a].inverse() * r_wc[b];
        let pairs: Vec<(Vector3<f64>, Vector3<f64>)> = sh.iter().map(|s| (s.1, s.2)).collect();
        let Some((t_ab, inliers)) =
            translation_direction(&pairs, &r_ab, threshold, config.ransac_iterations, &mut rng)
        else {
            no_solution!(
                Baseline,
                NoRelativePose,
                "visual_odometry: no translation between keyframes {a} and {b}"
            );
        };
        let mut step = Step {
            t_w: r_wc[a] * t_ab,
            range_at_end: Vec::new(),
            range_at_start: Vec::new(),
            points_start: Vec::new(),
        };
        for &i in &inliers {
            let (track, ba, bb) = sh[i];
            let q = r_ab * bb;
            if ba.angle(&q) < min_parallax {
                continue;
            }
            if let Some((la, lb)) = triangulate(&ba, &q, &t_ab)
                && la > 0.0
                && lb > 0.0
            {
                step.range_at_start.push((track, la));
                step.range_at_end.push((track, lb));
                step.points_start.push((track, la * ba));
            }
        }
        steps.push(step);
    }

    // Relative scales: a feature triangulated by two consecutive steps has one range from
    // their shared keyframe.
    let mut lengths = vec![1.0f64; steps.len()];
    for s in 1..steps.len() {
        let prev = &steps[s - 1].range_at_end;
        let ratios: Vec<f64> = steps[s]
            .range_at_start
            .iter()
            .filter_map(|(track, r2)| {
                let i = prev.binary_search_by_key(track, |x| x.0).ok()?;
                Some(prev[i].1 / r2)
            })
            .collect();
        lengths[s] = match median(ratios) {
            Some(ratio) if ratio.is_finite() && ratio > 0.0 => lengths[s - 1] * ratio,
            _ => {
                diag.scale_breaks += 1;
                lengths[s - 1]
            }
        };
    }

    // Keyframe positions, then every frame by interpolation in time.
    let mut p_key = vec![Vector3::zeros(); keyframes.len()];
    for s in 0..steps.len() {
        p_key[s + 1] = p_key[s] + lengths[s] * steps[s].t_w;
    }
    let mut positions = vec![Vector3::zeros(); n];
    for (s, w) in keyframes.windows(2).enumerate() {
        let (a, b) = (w[0], w[1]);
        for (i, p) in positions.iter_mut().enumerate().take(b + 1).skip(a) {
            let f = (problem.times[i] - problem.times[a]) / (problem.times[b] - problem.times[a]);
            *p = p_key[s].lerp(&p_key[s + 1], f);
        }
    }

    // 3. The global scale from the scan's ranges of the 2D-3D pairs.
    let mut landmarks: Vec<Landmark> = Vec::new();
    for (s, step) in steps.iter().enumerate() {
        let a = keyframes[s];
        for (track, p) in &step.points_start {
            landmarks.push(Landmark {
                track: *track,
                point_w: r_wc[a] * (lengths[s] * p) + p_key[s],
            });
        }
    }
    landmarks.sort_by_key(|l| l.track);
    let unit_poses: Vec<Isometry3<f64>> = (0..n)
        .map(|i| {
            Isometry3::from_parts(
                Translation3::from(positions[i]),
                UnitQuaternion::from_rotation_matrix(&r_wc[i]),
            )
        })
        .collect();
    // Up to scale: W with unit baseline, as a typed trajectory only for its interpolation.
    let unit_traj: crate::trajectory::Trajectory = crate::trajectory::Trajectory {
        times_s: problem.times.clone(),
        poses: unit_poses
            .iter()
            .copied()
            .map(crate::pose::Pose::from_isometry_unchecked)
            .collect(),
    };
    let mut ratios = Vec::new();
    for a in &problem.anchors {
        let Some(pose) = unit_traj.pose_at_clamped(a.time_s) else {
            continue;
        };
        let pose = pose.isometry();
        let lo = landmarks.partition_point(|l| l.track < a.track);
        for l in landmarks[lo..].iter().take_while(|l| l.track == a.track) {
            let predicted = l.point_w - pose.translation.vector;
            let scan_dir = pose.rotation * a.point;
            // Only where the triangulated feature lies along the scan point's direction.
            if predicted.norm() > 1e-12 && predicted.angle(&scan_dir) < 5.0 * threshold {
                ratios.push(a.point.norm() / predicted.norm());
            }
        }
    }
    diag.scale_samples = ratios.len();
    let Some(scale) = median(ratios).filter(|s| s.is_finite() && *s > 0.0) else {
        no_solution!(
            Baseline,
            NoScale,
            "visual_odometry: no triangulated feature has a 2D-3D pair; the scale cannot be \
             taken from the scan"
        );
    };
    diag.scale = scale;
    diag.keyframes = keyframes.iter().map(|&k| k as u32).collect();
    let poses: Vec<Isometry3<f64>> = unit_poses
        .iter()
        .map(|p| {
            Isometry3::from_parts(Translation3::from(scale * p.translation.vector), p.rotation)
        })
        .collect();
    Ok(Verdict::Solved((poses, diag)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn angle(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
        UnitQuaternion::from_rotation_matrix(a).angle_to(&UnitQuaternion::from_rotation_matrix(b))
    }

    fn bearings(
        truth_r: &Rotation3<f64>,
        truth_t: &Vector3<f64>,
    ) -> Vec<(Vector3<f64>, Vector3<f64>)> {
        // Points around the camera; frame j sits at (R, t) in frame i.
        (0..60)
            .map(|k| {
                let a = k as f64 * 0.61;
                let x = Vector3::new(6.0 * a.cos(), 5.0 * a.sin(), ((k % 9) as f64 - 4.0) * 1.5);
                let bj = (truth_r.inverse() * (x - truth_t)).normalize();
                (x.normalize(), bj)
            })
            .collect()
    }

    #[test]
    fn the_closed_form_jacobian_matches_central_differences() {
        let truth_r = Rotation3::from_euler_angles(0.03, -0.02, 0.04);
        let truth_t = Vector3::new(0.2, -0.3, 0.1);
        let pairs = bearings(&truth_r, &truth_t);
        let problem = RelativePose {
            pairs: &pairs,
            huber_rad: 1e3,
        };
        // Away from the solution, so the errors are not all zero.
        let r = Rotation3::from_euler_angles(0.01, 0.02, -0.03) * truth_r;
        let t = Vector3::new(0.1, -0.35, 0.3).normalize();
        let normal = problem.linearise(&(r, t));
        let h_step = 1e-6;
        let mut h = SMatrix::<f64, 5, 5>::zeros();
        let mut g = V5::zeros();
        for (bi, bj) in &pairs {
            let e0 = epipolar_signed(bi, &(r * bj), &t);
            let j = V5::from_fn(|k, _| {
                let mut x = V5::zeros();
                x[k] = h_step;
                let (rp, tp) = RelativePose::moved(&r, &t, &x);
                x[k] = -h_step;
                let (rm, tm) = RelativePose::moved(&r, &t, &x);
                (epipolar_signed(bi, &(rp * bj), &tp) - epipolar_signed(bi, &(rm * bj), &tm))
                    / (2.0 * h_step)
            });
            h += j * j.transpose();
            g += e0 * j;
        }
        assert!(g.norm() > 1e-3, "a test away from the solution: {g}");
        assert!(
            (normal.g - g).norm() < 1e-6 * g.norm(),
            "{} vs {g}",
            normal.g
        );
        assert!(
            (normal.h - h).norm() < 1e-6 * h.norm(),
            "{} vs {h}",
            normal.h
        );
    }

    #[test]
    fn relative_pose_from_exact_bearings() {
        let r = Rotation3::from_euler_angles(0.02, -0.01, 0.05);
        let t = Vector3::new(0.3, -0.1, 0.05);
        let pairs = bearings(&r, &t);
        let mut rng = SplitMix64::new(3);
        let (re, te, frac) = relative_pose(&pairs, 1e-3, 100, &mut rng).expect("solved");
        assert!(angle(&re, &r) < 1e-8, "{}", angle(&re, &r));
        assert!((te - t.normalize()).norm() < 1e-6, "{te:?}");
        assert!(frac > 0.99);
        let (td, inl) = translation_direction(&pairs, &r, 1e-3, 50, &mut rng).expect("t");
        assert!((td - t.normalize()).norm() < 1e-8);
        assert_eq!(inl.len(), pairs.len());
    }

    #[test]
    fn rotation_survives_tiny_parallax_and_outliers() {
        let r = Rotation3::from_euler_angles(0.004, 0.002, -0.01);
        let t = Vector3::new(0.002, 0.001, 0.0);
        let mut pairs = bearings(&r, &t);
        for k in (0..pairs.len()).step_by(7) {
            pairs[k].1 = Rotation3::from_euler_angles(0.1, 0.0, 0.2) * pairs[k].1;
        }
        let mut rng = SplitMix64::new(5);
        let (re, _, frac) = relative_pose(&pairs, 1e-3, 200, &mut rng).expect("solved");
        // Noise-free, yet the epipolar cost of a near pure rotation has shallow local minima:
        // 2e-5 rad here, far below the 1e-3 rad of a pixel's noise at this size.
        assert!(angle(&re, &r) < 5e-5, "{}", angle(&re, &r));
        assert!(frac < 0.9);
    }

    #[test]
    fn triangulation_recovers_depths() {
        let bi = Vector3::new(1.0, 0.2, 0.1).normalize();
        let t = Vector3::new(0.0, 0.5, 0.0);
        let x: Vector3<f64> = 7.0 * bi;
        let q = (x - t).normalize();
        let (li, lj) = triangulate(&bi, &q, &t).expect("depths");
        assert!((li - 7.0).abs() < 1e-9 && (lj - (x - t).norm()).abs() < 1e-9);
    }
}
