//! The global refinement: every pair against every frame that tracked its feature (Eq. 5 over
//! all frames at once), on a continuous-time trajectory ([`PoseSpline`]) so each pair is placed
//! by the pose at its exact scan time. Robust (Huber) LM on the spline's coefficients; the
//! normal equations (6 per control point) are banded — a residual touches the 4 control points
//! around its observation's time and the 4 around its pair's — so they are accumulated in
//! parallel into a [`Banded`] matrix as wide as the longest span a residual bridges, and
//! solved by banded Cholesky.

use super::banded::Banded;
use super::solver::huber;
use super::spline::{PoseSpline, left_jacobian};
use super::{MotionConfig, Problem, pair_residual};
use crate::error::{Error, Result};
use nalgebra::{DVector, Isometry3, Matrix2x6, Matrix6, Vector2, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Settings of the global refinement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RefineConfig {
    /// Spacing of the spline's knots in seconds (2 frames at 16 fps by default: the crane's
    /// 2 Hz shake is still followed).
    pub knot_spacing_s: f64,
    pub max_iterations: usize,
    /// Weight of the second differences of control points against the bearing errors (rad²);
    /// only keeps knots without data well defined.
    pub smoothing: f64,
    /// Weight of the third differences (jerk) of the control points' positions (m⁻²·rad²).
    /// Translation is observed weakly (through parallax over ranges of tens of metres) and
    /// wanders knot to knot; a jerk penalty damps that without pulling toward constant
    /// velocity, so the spline's ends — the first frame is W — are not biased where the rig
    /// accelerates. The default is about (bearing noise / the jerk of a crane's 2 Hz shake)²:
    /// a balloon's slow sway would take ten times more, a crane's shake would be flattened.
    pub jerk_smoothing: f64,
    /// The same for the rotation vectors (dimensionless). Off by default: rotation is observed
    /// directly by every bearing and measured no better for it.
    pub jerk_smoothing_rotation: f64,
    /// Residuals beyond this many pixels after the first pass are dropped.
    pub outlier_px: f64,
    /// A pass stops when an accepted step lowers the cost by less than this fraction of it
    /// (Ceres' default function tolerance); each iteration at the standard scale factors a
    /// matrix of thousands of unknowns, and steps below this move points by micrometres.
    pub cost_tolerance: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            knot_spacing_s: 0.125,
            max_iterations: 12,
            smoothing: 1e-6,
            jerk_smoothing: 0.01,
            jerk_smoothing_rotation: 0.0,
            outlier_px: 2.0,
            cost_tolerance: 1e-6,
        }
    }
}

/// What the refinement did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RefineDiagnostics {
    pub control_points: usize,
    pub residuals: usize,
    pub inliers: usize,
    pub iterations: usize,
    /// RMS bearing error (pixels) of the inliers with the sequential trajectory and after.
    pub rms_initial_px: f64,
    pub rms_final_px: f64,
    pub converged: bool,
}

pub(crate) struct RefineResult {
    pub spline: PoseSpline,
    pub diagnostics: RefineDiagnostics,
    pub per_frame_rms_px: Vec<f64>,
}

/// A linearised residual: its value, and its Jacobian by the 8 control points it touches —
/// 4 from segment `so` around the observing frame's time with basis weights `wo`, times the
/// 2x6 block `co`, and 4 from segment `sa` around the pair's time (`wa`, `ca`).
struct Linearised {
    e: Vector2<f64>,
    so: usize,
    wo: [f64; 4],
    co: Matrix2x6<f64>,
    sa: usize,
    wa: [f64; 4],
    ca: Matrix2x6<f64>,
}

impl Linearised {
    /// Adds `w Jᵀ J` and `w Jᵀ e` into the normal equations. `Jᵀ J`'s 6x6 blocks are the
    /// basis weights' products times one of three matrices (`coᵀco`, `caᵀca`, `coᵀca`).
    fn accumulate(&self, w: f64, h: &mut Banded, g: &mut [f64]) {
        let moo = self.co.transpose() * self.co;
        let maa = self.ca.transpose() * self.ca;
        let moa = self.co.transpose() * self.ca;
        let mao = moa.transpose();
        let go = self.co.transpose() * self.e;
        let ga = self.ca.transpose() * self.e;
        let entries: [(usize, f64, bool); 8] = [
            (self.so, self.wo[0], false),
            (self.so + 1, self.wo[1], false),
            (self.so + 2, self.wo[2], false),
            (self.so + 3, self.wo[3], false),
            (self.sa, self.wa[0], true),
            (self.sa + 1, self.wa[1], true),
            (self.sa + 2, self.wa[2], true),
            (self.sa + 3, self.wa[3], true),
        ];
        for &(i, wi, ai) in &entries {
            let gi = if ai { &ga } else { &go };
            for d in 0..6 {
                g[6 * i + d] += w * wi * gi[d];
            }
            for &(k, wk, ak) in &entries {
                if i < k {
                    continue;
                }
                let m: &Matrix6<f64> = match (ai, ak) {
                    (false, false) => &moo,
                    (true, true) => &maa,
                    (false, true) => &moa,
                    (true, false) => &mao,
                };
                h.add_block6(i, k, w * wi * wk, m);
            }
        }
    }
}

#[derive(Clone, Copy)]
struct Res {
    anchor: u32,
    track: u32,
    obs: u32,
}

/// Runs the refinement from the sequential poses.
pub(crate) fn run(
    problem: &Problem,
    sequential: &[Option<Isometry3<f64>>],
    config: &MotionConfig,
    progress: &dyn Fn(f64),
) -> Result<RefineResult> {
    let rc = &config.refine;
    let samples: Vec<(f64, Isometry3<f64>)> = sequential
        .iter()
        .enumerate()
        .filter_map(|(i, p)| p.map(|p| (problem.times[i], p)))
        .collect();
    let t_lo = problem
        .anchors
        .iter()
        .map(|a| a.time_s)
        .fold(problem.times[0], f64::min);
    let t_hi = problem
        .anchors
        .iter()
        .map(|a| a.time_s)
        .fold(problem.times[problem.times.len() - 1], f64::max);
    let m = PoseSpline::control_count(t_lo, t_hi, rc.knot_spacing_s);
    if m > 4000 {
        return Err(Error::Stage(format!(
            "motion: {m} spline control points ({:.1} s at {} s spacing); raise knot_spacing_s",
            t_hi - t_lo,
            rc.knot_spacing_s
        )));
    }
    let mut spline = PoseSpline::fit(t_lo, t_hi, rc.knot_spacing_s, &samples, 1e-6);
    let gauge_time = samples.first().map_or(problem.times[0], |s| s.0);
    let gauge_value = spline.value(gauge_time).2;

    // Residuals whose frames the sequential step solved (others come in through the spline).
    let all_residuals = || -> Vec<Res> {
        let mut res = Vec::new();
        for (ai, a) in problem.anchors.iter().enumerate() {
            for (j, _) in problem.observations_of(a, config.max_observations_per_pair) {
                res.push(Res {
                    anchor: ai as u32,
                    track: a.track,
                    obs: j as u32,
                });
            }
        }
        res
    };
    let mut res = all_residuals();
    let p = 6 * m;
    let huber_rad = config.huber_px * problem.rad_per_px;
    let rad_per_px = problem.rad_per_px;

    let eval_one = |s: &PoseSpline, r: &Res| -> Option<Linearised> {
        let a = &problem.anchors[r.anchor as usize];
        let o = &problem.tracks[r.track as usize][r.obs as usize];
        let (so, wo, vo) = s.value(problem.times[o.slot as usize]);
        let (sa, wa, va) = s.value(a.time_s);
        let to = PoseSpline::pose_of_value(&vo);
        let ta = PoseSpline::pose_of_value(&va);
        let (e, jo, ja) = pair_residual(&to, &ta, &a.point, o)?;
        let scale = problem.scale(a, o);
        let (e, jo, ja) = (scale * e, scale * jo, scale * ja);
        let jlo = left_jacobian(&vo.fixed_rows::<3>(0).into_owned());
        let jla = left_jacobian(&va.fixed_rows::<3>(0).into_owned());
        let mut co = jo;
        let rot = jo.fixed_view::<2, 3>(0, 0) * jlo;
        co.fixed_view_mut::<2, 3>(0, 0).copy_from(&rot);
        let mut ca = ja;
        let rot = ja.fixed_view::<2, 3>(0, 0) * jla;
        ca.fixed_view_mut::<2, 3>(0, 0).copy_from(&rot);
        Some(Linearised {
            e,
            so,
            wo,
            co,
            sa,
            wa,
            ca,
        })
    };
    // Half bandwidth of the normal equations for a residual set: the widest gap between the
    // segments a residual touches (and the smoothing terms' four neighbours).
    let bandwidth_of = |s: &PoseSpline, res: &[Res]| -> usize {
        let blocks = res
            .par_iter()
            .map(|r| {
                let a = &problem.anchors[r.anchor as usize];
                let o = &problem.tracks[r.track as usize][r.obs as usize];
                let so = s.locate(problem.times[o.slot as usize]).0;
                let sa = s.locate(a.time_s).0;
                so.abs_diff(sa) + 3
            })
            .max()
            .unwrap_or(0)
            .max(3);
        6 * (blocks + 1) - 1
    };
    let residual_of = |s: &PoseSpline, r: &Res| -> Option<Vector2<f64>> {
        let a = &problem.anchors[r.anchor as usize];
        let o = &problem.tracks[r.track as usize][r.obs as usize];
        let to = s.pose(problem.times[o.slot as usize]);
        let ta = s.pose(a.time_s);
        pair_residual(&to, &ta, &a.point, o).map(|x| x.0)
    };
    let regulariser_cost = |s: &PoseSpline| {
        smoothing_cost(s, rc)
            + 0.5 * GAUGE_WEIGHT * (s.value(gauge_time).2 - gauge_value).norm_squared()
    };
    let cost = |s: &PoseSpline, res: &[Res]| -> f64 {
        let data: f64 = res
            .par_iter()
            .map(|r| match residual_of(s, r) {
                Some(e) => {
                    let a = &problem.anchors[r.anchor as usize];
                    let o = &problem.tracks[r.track as usize][r.obs as usize];
                    0.5 * huber(problem.scale(a, o) * e.norm(), huber_rad).1
                }
                None => 0.5 * huber(1.0, huber_rad).1,
            })
            .sum();
        data + regulariser_cost(s)
    };
    let rms_px = |s: &PoseSpline, res: &[Res]| -> f64 {
        let (sum, n) = res
            .par_iter()
            .filter_map(|r| residual_of(s, r))
            .map(|e| (e.norm_squared(), 1usize))
            .reduce(|| (0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        (sum / n.max(1) as f64).sqrt() / rad_per_px
    };

    // Outliers by the sequential trajectory: residuals beyond outlier_px are not used.
    let outlier_rad = rc.outlier_px * rad_per_px;
    let total = res.len();
    let keep = |s: &PoseSpline, res: Vec<Res>| -> Vec<Res> {
        res.into_par_iter()
            .filter(|r| residual_of(s, r).is_some_and(|e| e.norm() < outlier_rad))
            .collect()
    };
    res = keep(&spline, res);
    let mut bw = bandwidth_of(&spline, &res);
    let rms_initial_px = rms_px(&spline, &res);
    let threads = rayon::current_num_threads().max(1);
    let mut lambda = 1e-4;
    let mut current = cost(&spline, &res);
    let mut iterations = 0;
    let mut converged = false;
    for pass in 0..2 {
        while iterations < rc.max_iterations * (pass + 1) {
            iterations += 1;
            let chunk = res.len().div_ceil(threads).max(1);
            let (h, g) = res
                .par_chunks(chunk)
                .map(|part| {
                    let mut h = Banded::zeros(p, bw);
                    let mut g = vec![0.0; p];
                    for r in part {
                        let Some(lin) = eval_one(&spline, r) else {
                            continue;
                        };
                        let (w, _) = huber(lin.e.norm(), huber_rad);
                        lin.accumulate(w, &mut h, &mut g);
                    }
                    (h, g)
                })
                .reduce(
                    || (Banded::zeros(p, bw), vec![0.0; p]),
                    |mut a, b| {
                        a.0.add_assign(&b.0);
                        for (x, y) in a.1.iter_mut().zip(&b.1) {
                            *x += y;
                        }
                        a
                    },
                );
            let (mut h, mut g) = (h, g);
            add_regularisers(&spline, rc, gauge_time, &gauge_value, &mut h, &mut g);
            let mut accepted = false;
            for _ in 0..8 {
                let mut a = h.clone();
                for d in 0..p {
                    a.add(d, d, lambda * h.get(d, d) + 1e-12);
                }
                let Some(chol) = a.cholesky() else {
                    lambda *= 10.0;
                    continue;
                };
                let delta = -DVector::from_vec(chol.cholesky_solve(&g));
                let candidate = spline.add(&delta);
                let c = cost(&candidate, &res);
                if c.is_finite() && c <= current {
                    let small = delta.amax() < 1e-9 || (current - c) < rc.cost_tolerance * current;
                    spline = candidate;
                    current = c;
                    lambda = (lambda / 3.0).max(1e-10);
                    accepted = true;
                    converged = small;
                    break;
                }
                lambda *= 4.0;
            }
            progress((iterations as f64 / (2 * rc.max_iterations) as f64).min(1.0));
            if !accepted {
                converged = true;
            }
            if converged {
                break;
            }
        }
        if pass == 0 {
            // Second pass: re-select the inliers by the refined trajectory.
            res = keep(&spline, all_residuals());
            bw = bandwidth_of(&spline, &res);
            current = cost(&spline, &res);
            converged = false;
        }
    }
    let rms_final_px = rms_px(&spline, &res);
    let mut per_frame = vec![(0.0, 0usize); problem.times.len()];
    for r in &res {
        if let Some(e) = residual_of(&spline, r) {
            let slot = problem.tracks[r.track as usize][r.obs as usize].slot as usize;
            per_frame[slot].0 += e.norm_squared();
            per_frame[slot].1 += 1;
        }
    }
    let per_frame_rms_px = per_frame
        .iter()
        .map(|(s, n)| {
            if *n > 0 {
                (s / *n as f64).sqrt() / rad_per_px
            } else {
                f64::NAN
            }
        })
        .collect();
    tracing::info!(
        rms_initial_px,
        rms_final_px,
        iterations,
        inliers = res.len(),
        "refinement done"
    );
    Ok(RefineResult {
        spline,
        diagnostics: RefineDiagnostics {
            control_points: m,
            residuals: total,
            inliers: res.len(),
            iterations,
            rms_initial_px,
            rms_final_px,
            converged,
        },
        per_frame_rms_px,
    })
}

/// Weight of the gauge term (the pose at the first solved frame stays where it is).
const GAUGE_WEIGHT: f64 = 1e4;

/// The smoothing terms: finite-difference stencils over consecutive control points, and their
/// weights per coordinate `[φx, φy, φz, px, py, pz]` (second differences, then third).
fn difference_penalties(rc: &RefineConfig) -> [(&'static [f64], Vector6<f64>); 2] {
    let (r, t) = (rc.jerk_smoothing_rotation, rc.jerk_smoothing);
    [
        (&[1.0, -2.0, 1.0], Vector6::repeat(rc.smoothing)),
        (&[-1.0, 3.0, -3.0, 1.0], Vector6::new(r, r, r, t, t, t)),
    ]
}

/// One stencil applied at control point `j`.
fn difference(s: &PoseSpline, stencil: &[f64], j: usize) -> Vector6<f64> {
    stencil
        .iter()
        .enumerate()
        .map(|(k, w)| s.coeffs[j + k] * *w)
        .sum()
}

/// The smoothing terms' cost, `½ Σ weight ‖stencil · c‖²` ([`add_regularisers`] adds its
/// gradient and Gauss–Newton matrix).
fn smoothing_cost(s: &PoseSpline, rc: &RefineConfig) -> f64 {
    let mut c = 0.0;
    for (stencil, weight) in difference_penalties(rc) {
        for j in 0..(s.coeffs.len() + 1).saturating_sub(stencil.len()) {
            c += weight.dot(&difference(s, stencil, j).map(|x| x * x));
        }
    }
    0.5 * c
}

/// Adds the smoothing terms and the gauge term (which fixes the pose at the first solved
/// frame) to the normal equations.
fn add_regularisers(
    s: &PoseSpline,
    rc: &RefineConfig,
    gauge_time: f64,
    gauge_value: &Vector6<f64>,
    h: &mut Banded,
    g: &mut [f64],
) {
    let m = s.coeffs.len();
    for (stencil, weight) in difference_penalties(rc) {
        if weight.iter().all(|w| *w == 0.0) {
            continue;
        }
        for j in 0..(m + 1).saturating_sub(stencil.len()) {
            let r = difference(s, stencil, j);
            for (a, ca) in stencil.iter().enumerate() {
                for d in 0..6 {
                    g[6 * (j + a) + d] += weight[d] * ca * r[d];
                }
                for (b, cb) in stencil.iter().enumerate().take(a + 1) {
                    for d in 0..6 {
                        h.add(6 * (j + a) + d, 6 * (j + b) + d, weight[d] * ca * cb);
                    }
                }
            }
        }
    }
    let (seg, w, v) = s.value(gauge_time);
    let r = v - gauge_value;
    for l in 0..4 {
        for d in 0..6 {
            g[6 * (seg + l) + d] += GAUGE_WEIGHT * w[l] * r[d];
        }
        for k in 0..=l {
            for d in 0..6 {
                h.add(
                    6 * (seg + l) + d,
                    6 * (seg + k) + d,
                    GAUGE_WEIGHT * w[l] * w[k],
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The smoothing and gauge terms are quadratic in the control points, so their gradient
    /// and matrix must reproduce the cost's change for any step exactly.
    #[test]
    fn regulariser_gradient_and_matrix_match_its_cost() {
        let m = 9;
        let mut state = 7u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let mut s = PoseSpline {
            t0: 0.0,
            dt: 0.125,
            coeffs: (0..m).map(|_| Vector6::from_fn(|_, _| next())).collect(),
            left: Isometry3::identity(),
        };
        let rc = RefineConfig {
            smoothing: 0.3,
            jerk_smoothing: 2.0,
            jerk_smoothing_rotation: 0.7,
            ..RefineConfig::default()
        };
        let (gauge_time, gauge_value) = (0.2, Vector6::from_fn(|_, _| next()));
        let total = |s: &PoseSpline| {
            smoothing_cost(s, &rc)
                + 0.5 * GAUGE_WEIGHT * (s.value(gauge_time).2 - gauge_value).norm_squared()
        };
        let p = 6 * m;
        let mut h = Banded::zeros(p, 6 * 4 - 1);
        let mut g = vec![0.0; p];
        add_regularisers(&s, &rc, gauge_time, &gauge_value, &mut h, &mut g);
        let step: Vec<f64> = (0..p).map(|_| 1e-3 * next()).collect();
        let before = total(&s);
        for (j, c) in s.coeffs.iter_mut().enumerate() {
            for d in 0..6 {
                c[d] += step[6 * j + d];
            }
        }
        let after = total(&s);
        let linear: f64 = g.iter().zip(&step).map(|(a, b)| a * b).sum();
        let quadratic: f64 = (0..p)
            .flat_map(|i| (0..p).map(move |j| (i, j)))
            .map(|(i, j)| step[i] * h.get(i, j) * step[j])
            .sum();
        let predicted = linear + 0.5 * quadratic;
        assert!(
            ((after - before) - predicted).abs() <= 1e-9 * (after - before).abs().max(1e-12),
            "cost change {} vs predicted {predicted}",
            after - before
        );
    }
}
