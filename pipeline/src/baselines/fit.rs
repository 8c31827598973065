//! The fitting engine shared by the constraint-based baselines: a trajectory model with few
//! parameters, fitted by robust (Huber) Levenberg–Marquardt to the same Eq. 4/5 residuals the
//! method minimises (each 2D-3D pair's scan point, placed in W by the pose at its own time, seen
//! as a bearing by every frame that tracked its feature).
//!
//! Only the model differs between baselines: it maps parameters to the pose at any time, with
//! the derivative of that pose's increment (the workspace's `[ω, v]` convention) by 6-column
//! blocks of the parameters. The normal equations are dense; baselines have tens of parameters.

use crate::estimate::{Damping, LeastSquares, LmSettings, Normal, Shrink, Stop, huber, minimise};
use crate::motion::{AtResidualTimes, Problem, pair_residual};
use nalgebra::{DMatrix, DVector, Isometry3, Matrix2x6, Matrix6, Vector2};
use rayon::prelude::*;

/// A pose and the derivative of its increment by 6-parameter blocks `(first parameter, ∂/∂)`.
pub(crate) type PoseJacobian = (Isometry3<f64>, Vec<(usize, Matrix6<f64>)>);

/// A trajectory with a parameter vector.
pub(crate) trait PoseModel: Sync {
    /// Number of parameters (a multiple of 6).
    fn param_count(&self) -> usize;
    /// The pose at time `t`.
    fn pose(&self, params: &DVector<f64>, t: f64) -> Isometry3<f64>;
    /// The pose at `t` and its Jacobian blocks.
    fn pose_jacobian(&self, params: &DVector<f64>, t: f64) -> PoseJacobian;
    /// A prior on the parameters (smoothness, gauge): adds its Gauss–Newton terms to `h` and
    /// `g` when given and returns its cost (the same 0.5-scaled units as the data term).
    fn prior(
        &self,
        _params: &DVector<f64>,
        _hg: Option<(&mut DMatrix<f64>, &mut DVector<f64>)>,
    ) -> f64 {
        0.0
    }
}

/// One residual: observation `obs` of track `track` against anchor (2D-3D pair) `anchor`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Res {
    pub anchor: u32,
    pub track: u32,
    pub obs: u32,
}

/// Every residual of the problem, each pair against at most `max_obs` of its track's
/// observations (the method's own selection, [`Problem::observations_of`]).
pub(crate) fn all_residuals(problem: &Problem, max_obs: usize) -> Vec<Res> {
    let mut out = Vec::new();
    for (ai, a) in problem.anchors.iter().enumerate() {
        for (j, _) in problem.observations_of(a, max_obs) {
            out.push(Res {
                anchor: ai as u32,
                track: a.track,
                obs: j as u32,
            });
        }
    }
    out
}

/// The poses at every time the residuals use.
type PosesAtResidualTimes = AtResidualTimes<Isometry3<f64>>;

/// The residual of `r` on poses placed at every residual time (None behind the camera).
fn residual_at(problem: &Problem, poses: &PosesAtResidualTimes, r: &Res) -> Option<Vector2<f64>> {
    let a = &problem.anchors[r.anchor as usize];
    let o = &problem.tracks[r.track as usize][r.obs as usize];
    let t_obs = &poses.frames[o.slot as usize];
    let t_anchor = &poses.anchors[r.anchor as usize];
    pair_residual(t_obs, t_anchor, &a.point, o).map(|x| x.0)
}

/// RMS of the residuals in pixels and the fraction below `inlier_px`, for any trajectory.
pub(crate) fn score(
    problem: &Problem,
    res: &[Res],
    inlier_px: f64,
    pose_at: &(dyn Fn(f64) -> Isometry3<f64> + Sync),
) -> (f64, f64) {
    let limit = inlier_px * problem.rad_per_px;
    let poses = problem.at_residual_times(pose_at);
    let (sum, n, inliers) = res
        .par_iter()
        .map(|r| match residual_at(problem, &poses, r) {
            Some(e) => (e.norm_squared(), 1usize, usize::from(e.norm() < limit)),
            None => (0.0, 0, 0),
        })
        .reduce(|| (0.0, 0, 0), |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2));
    (
        (sum / n.max(1) as f64).sqrt() / problem.rad_per_px,
        inliers as f64 / res.len().max(1) as f64,
    )
}

/// Settings of one robust fit.
#[derive(Debug, Clone, Copy)]
pub(crate) struct FitOptions {
    /// Huber thresholds in pixels, one LM run each, coarse to fine (a wide first threshold
    /// lets a start far from the solution pull in).
    pub huber_px: [f64; 2],
    /// After the runs, residuals beyond this are dropped and the last threshold run again.
    pub outlier_px: f64,
    pub max_iterations: usize,
}

/// What a fit did.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct FitReport {
    pub residuals: usize,
    pub inliers: usize,
    pub iterations: usize,
    pub converged: bool,
    pub rms_initial_px: f64,
    pub rms_final_px: f64,
}

/// Fits `model` from `initial` to the residuals `res`. `None` when the cost is not finite.
pub(crate) fn fit(
    problem: &Problem,
    res: Vec<Res>,
    model: &dyn PoseModel,
    initial: DVector<f64>,
    options: &FitOptions,
) -> Option<(DVector<f64>, FitReport)> {
    let rad = problem.rad_per_px;
    let total = res.len();
    let mut params = initial;
    let rms_of =
        |p: &DVector<f64>, res: &[Res]| score(problem, res, f64::INFINITY, &|t| model.pose(p, t)).0;
    let mut report = FitReport {
        residuals: total,
        rms_initial_px: rms_of(&params, &res),
        ..Default::default()
    };
    let mut res = res;
    for &h_px in &options.huber_px {
        let (p, iters, conv) = lm(
            problem,
            &res,
            model,
            params,
            h_px * rad,
            options.max_iterations,
        )?;
        params = p;
        report.iterations += iters;
        report.converged = conv;
    }
    let limit = options.outlier_px * rad;
    let poses = problem.at_residual_times(|t| model.pose(&params, t));
    let keep: Vec<Res> = res
        .par_iter()
        .filter(|r| residual_at(problem, &poses, r).is_some_and(|e| e.norm() < limit))
        .copied()
        .collect();
    if keep.len() < total {
        res = keep;
        let h = options.huber_px[options.huber_px.len() - 1] * rad;
        let (p, iters, conv) = lm(problem, &res, model, params, h, options.max_iterations)?;
        params = p;
        report.iterations += iters;
        report.converged = conv;
    }
    report.inliers = res.len();
    report.rms_final_px = rms_of(&params, &res);
    Some((params, report))
}

/// Cost of the residuals (Huber, 0.5-scaled) plus the model's prior.
fn cost(problem: &Problem, res: &[Res], model: &dyn PoseModel, p: &DVector<f64>, h: f64) -> f64 {
    let poses = problem.at_residual_times(|t| model.pose(p, t));
    let data: f64 = res
        .par_iter()
        .map(|r| match residual_at(problem, &poses, r) {
            Some(e) => 0.5 * huber(e.norm(), h).1,
            // Behind the camera: the largest error a bearing can have, so it still counts.
            None => 0.5 * huber(2.0, h).1,
        })
        .sum();
    data + model.prior(p, None)
}

/// The fit of one model under one Huber threshold, for the estimator core's driver.
struct ModelFit<'a> {
    problem: &'a Problem,
    res: &'a [Res],
    model: &'a dyn PoseModel,
    huber_rad: f64,
}

impl LeastSquares for ModelFit<'_> {
    type Params = DVector<f64>;
    type Normal = Normal<DMatrix<f64>, DVector<f64>>;

    fn cost(&self, p: &DVector<f64>) -> f64 {
        cost(self.problem, self.res, self.model, p, self.huber_rad)
    }

    fn linearise(&self, params: &DVector<f64>) -> Self::Normal {
        let (problem, res, model, huber_rad) = (self.problem, self.res, self.model, self.huber_rad);
        let n = model.param_count();
        let threads = rayon::current_num_threads().max(1);
        // Poses and their Jacobians at every time the residuals use.
        let AtResidualTimes {
            frames: at_frames,
            anchors: at_anchors,
        } = problem.at_residual_times(|t| model.pose_jacobian(params, t));
        let chunk = res.len().div_ceil(threads).max(1);
        let (mut h, mut g) = res
            .par_chunks(chunk)
            .map(|part| {
                let mut h = DMatrix::<f64>::zeros(n, n);
                let mut g = DVector::<f64>::zeros(n);
                let mut blocks: Vec<(usize, Matrix2x6<f64>)> = Vec::with_capacity(16);
                for r in part {
                    let a = &problem.anchors[r.anchor as usize];
                    let o = &problem.tracks[r.track as usize][r.obs as usize];
                    let (t_obs, j_obs) = &at_frames[o.slot as usize];
                    let (t_anchor, j_anchor) = &at_anchors[r.anchor as usize];
                    let Some((e, jo, ja)) = pair_residual(t_obs, t_anchor, &a.point, o) else {
                        continue;
                    };
                    let (w, _) = huber(e.norm(), huber_rad);
                    blocks.clear();
                    blocks.extend(j_obs.iter().map(|(k, m)| (*k, jo * m)));
                    blocks.extend(j_anchor.iter().map(|(k, m)| (*k, ja * m)));
                    for (bi, ji) in &blocks {
                        let jt = ji.transpose();
                        let mut gv = g.fixed_rows_mut::<6>(*bi);
                        gv += w * jt * e;
                        for (bk, jk) in &blocks {
                            let mut hv = h.fixed_view_mut::<6, 6>(*bi, *bk);
                            hv += w * jt * jk;
                        }
                    }
                }
                (h, g)
            })
            .reduce(
                || (DMatrix::zeros(n, n), DVector::zeros(n)),
                |mut a, b| {
                    a.0 += b.0;
                    a.1 += b.1;
                    a
                },
            );
        model.prior(params, Some((&mut h, &mut g)));
        Normal { h, g }
    }

    fn retract(&self, p: &DVector<f64>, step: &DVector<f64>) -> DVector<f64> {
        p + step
    }
}

/// One robust LM run: parameters, iterations, converged.
fn lm(
    problem: &Problem,
    res: &[Res],
    model: &dyn PoseModel,
    params: DVector<f64>,
    huber_rad: f64,
    max_iterations: usize,
) -> Option<(DVector<f64>, usize, bool)> {
    let settings = LmSettings {
        damping: Damping {
            initial: 1e-4,
            diagonal_floor: 1e-12,
            diagonal_add: 1e-15,
            tries: 10,
            singular_factor: 10.0,
            reject_factor: 4.0,
            accept: Shrink::Divide(3.0),
            min_lambda: 1e-10,
        },
        stop: Stop {
            step_l2: None,
            step_max: Some(1e-10),
            cost_relative: Some(1e-12),
        },
        max_iterations,
    };
    let fit = ModelFit {
        problem,
        res,
        model,
        huber_rad,
    };
    let m = minimise(&fit, params, &settings)?;
    Some((m.params, m.iterations, m.converged))
}
