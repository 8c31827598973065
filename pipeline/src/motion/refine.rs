//! The global refinement: every pair against every frame that tracked its feature (Eq. 5 over
//! all frames at once), on a continuous-time trajectory ([`PoseSpline`]) so each pair is placed
//! by the pose at its exact scan time. Each pair's feature is a world point of its own, tied to
//! its scan point by a prior ([`PairPoint`]): the scan point's error beside the feature is
//! shared by all the track's observations, and Eq. 5 as written would count it once per
//! observation. Robust block-coordinate descent (Cauchy on the bearings, Huber on the priors):
//! the points by Gauss–Newton with the trajectory held (each point alone), then an LM step on
//! the spline's coefficients with the points held; a residual then touches only the 4 control
//! points around its own time and the 4 around its pair's, so the normal equations (6 per
//! control point) are banded — narrowly while tracks are short, fully once a pair's track spans
//! the scan — and solved by banded or dense Cholesky ([`Banded`]); a pair's terms are summed
//! per pair before they reach that matrix ([`Accumulator`]). The trajectory's problem is a
//! [`Refinement`], its steps the estimator core's driver's ([`Lm`]).

use super::banded::{Banded, BandedNormal};
use super::spline::{PoseSpline, left_jacobian};
use super::{AtResidualTimes, MotionConfig, Problem, pair_residual};
use crate::error::{Error, Result};
use crate::estimate::{Damping, LeastSquares, Lm, Shrink, Stop, cauchy, huber};
use crate::progress::{Flow, check};
use nalgebra::{
    DVector, Isometry3, Matrix2x3, Matrix2x6, Matrix3, Matrix6, Vector2, Vector3, Vector6,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::ops::Range;

/// Settings of the global refinement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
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
    /// Scale of the Cauchy loss on the bearing errors, in pixels: the tracking noise. Features
    /// whose patch is not one 3D point (see [`MotionConfig::huber_px`]) err alike, so their
    /// pull must fade with the error rather than stay constant as under Huber (on eight
    /// simulated balloon seeds of nine the aerial–aerial alignment came out closer to the
    /// truth; the worst of them 8.8 → 6.5 mm).
    pub cauchy_px: f64,
    /// Residuals beyond this many pixels after the first pass are dropped: about four times
    /// the refined residuals' RMS, which leaves the features that slide along depth edges
    /// out (see [`MotionConfig::huber_px`]).
    pub outlier_px: f64,
    /// Standard deviation of a pair's scan point across the feature's line of sight, in
    /// pixels: the point nearest a feature lies up to half a profile spacing beside it (a
    /// third of a pixel at the small and standard scales, two thirds at tiny), plus the
    /// feature's own tracking error at that time.
    pub point_lateral_px: f64,
    /// Standard deviation of a pair's range beyond the lateral one (metres): the scanner's
    /// noise; the lateral offset itself moves the range on a sloping surface, so the range
    /// prior is never tighter than the lateral one.
    pub point_range_m: f64,
    /// Per pair, at most this many of its track's observations enter the refinement (spread
    /// evenly). More than the sequential step's: every frame that saw a feature steadies its
    /// own pose with it, and the first frame's pose is the output's frame W.
    pub max_observations_per_pair: usize,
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
            cauchy_px: 0.3,
            outlier_px: 1.0,
            point_lateral_px: 0.5,
            point_range_m: 0.005,
            max_observations_per_pair: 100,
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
    /// RMS bearing error (pixels) of the inliers: with the sequential trajectory and the scan
    /// points as they are, and after, against each pair's refined point.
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
    /// Jacobian by the pair's point in the camera frame at its time.
    cy: Matrix2x3<f64>,
}

/// The spline's pose at one time, with what the Jacobians need: the segment and basis weights
/// it is made of, and the left Jacobian of its rotation vector. Every observation of a frame
/// shares its frame's, every observation of a pair its pair's: placed once per spline instead
/// of twice per residual.
#[derive(Clone, Copy)]
struct Placed {
    seg: usize,
    w: [f64; 4],
    pose: Isometry3<f64>,
    jl: Matrix3<f64>,
}

impl Placed {
    fn at(s: &PoseSpline, t: f64) -> Placed {
        let (seg, w, v) = s.value(t);
        Placed {
            seg,
            w,
            pose: PoseSpline::pose_of_value(&v),
            jl: left_jacobian(&v.fixed_rows::<3>(0).into_owned()),
        }
    }
}

/// The spline placed at every frame slot and at every pair's time.
type Placement = AtResidualTimes<Placed>;

/// One thread's share of the data terms' normal equations while it sums pairs: the full
/// matrix, the couplings between an observation's own four control points (within four of each
/// other, so a narrow band that stays in cache), and one pair's couplings between its
/// observations' control points and its own four, summed per observation control point
/// before they reach the full matrix (every observation of a pair shares the pair's four).
struct Accumulator {
    h: Banded,
    near: Banded,
    g: Vec<f64>,
    /// Per control point `k`: `Σ w wo_k coᵀ ca` of the current pair's observations.
    strip: Vec<Matrix6<f64>>,
}

/// Half bandwidth of the couplings among one segment's four control points.
const NEAR_BW: usize = 6 * 4 - 1;

impl Accumulator {
    fn new(m: usize, bw: usize) -> Accumulator {
        Accumulator {
            h: Banded::zeros(6 * m, bw),
            near: Banded::zeros(6 * m, NEAR_BW),
            g: vec![0.0; 6 * m],
            strip: vec![Matrix6::zeros(); m],
        }
    }

    /// Adds one pair's linearised residuals with their robust weights: `w Jᵀ J` and `w Jᵀ e`,
    /// whose 6x6 blocks are the basis weights' products times `coᵀco`, `caᵀca` or `coᵀca`.
    fn add_pair(&mut self, lins: impl Iterator<Item = (f64, Linearised)>) {
        let mut aa = Matrix6::zeros();
        let mut ga = Vector6::zeros();
        let mut anchor: Option<(usize, [f64; 4])> = None;
        let (mut lo, mut hi) = (usize::MAX, 0);
        for (w, lin) in lins {
            let wco = w * lin.co.transpose();
            let moo = wco * lin.co;
            let moa = wco * lin.ca;
            let go = wco * lin.e;
            aa += w * lin.ca.transpose() * lin.ca;
            ga += w * lin.ca.transpose() * lin.e;
            anchor = Some((lin.sa, lin.wa));
            for i in 0..4 {
                let k = lin.so + i;
                let wi = lin.wo[i];
                for d in 0..6 {
                    self.g[6 * k + d] += wi * go[d];
                }
                self.strip[k] += wi * moa;
                for j in 0..=i {
                    self.near.add_block6(k, lin.so + j, wi * lin.wo[j], &moo);
                }
            }
            lo = lo.min(lin.so);
            hi = hi.max(lin.so + 4);
        }
        let Some((sa, wa)) = anchor else {
            return;
        };
        for i in 0..4 {
            for d in 0..6 {
                self.g[6 * (sa + i) + d] += wa[i] * ga[d];
            }
            for j in 0..=i {
                self.h.add_block6(sa + i, sa + j, wa[i] * wa[j], &aa);
            }
        }
        for k in lo..hi {
            let t = std::mem::replace(&mut self.strip[k], Matrix6::zeros());
            for (j, wj) in wa.iter().enumerate() {
                let l = sa + j;
                match k.cmp(&l) {
                    std::cmp::Ordering::Greater => self.h.add_block6(k, l, *wj, &t),
                    std::cmp::Ordering::Less => self.h.add_block6(l, k, *wj, &t.transpose()),
                    std::cmp::Ordering::Equal => {
                        self.h.add_block6(k, k, *wj, &(t + t.transpose()));
                    }
                }
            }
        }
    }

    /// The summed matrix and gradient.
    fn finish(mut self) -> (Banded, Vec<f64>) {
        self.h.add_band(&self.near);
        (self.h, self.g)
    }
}

#[cfg(test)]
impl Linearised {
    /// The serial reference of [`Accumulator::add_pair`]: adds `w Jᵀ J` and `w Jᵀ e` of one
    /// residual, block by block.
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

/// One observation of a pair's track: which pair, and which observation of its track.
#[derive(Clone, Copy)]
struct Res {
    anchor: u32,
    track: u32,
    obs: u32,
}

/// A pair's feature as the refinement holds it: a point of its own in the camera frame at the
/// pair's time (so it moves with that pose), tied by a prior to the scan point. The scan point
/// lies up to half a profile beside the feature, and that error is common to every
/// observation of the track: were the scan point taken as exact, each of them would count it
/// again and pull the pose at the pair's time toward it as if it were measured tens of times.
#[derive(Clone, Copy)]
struct PairPoint {
    local: Vector3<f64>,
    /// `L` with `Lᵀ L` the prior's information, in the bearing residuals' units (radians at
    /// the tracking noise).
    whiten: Matrix3<f64>,
}

/// Consecutive residuals of one pair, as (pair, range in the residual list).
type Groups = Vec<(usize, Range<usize>)>;

/// The damping schedule of the trajectory's LM steps.
const DAMPING: Damping = Damping {
    initial: 1e-4,
    // The normal equations are positive semi-definite: their diagonal needs no floor.
    diagonal_floor: 0.0,
    diagonal_add: 1e-12,
    tries: 8,
    singular_factor: 10.0,
    reject_factor: 4.0,
    accept: Shrink::Divide(3.0),
    min_lambda: 1e-10,
};

/// Runs the refinement from the sequential poses.
pub(crate) fn run(
    problem: &Problem,
    sequential: &[Option<Isometry3<f64>>],
    config: &MotionConfig,
    progress: &dyn Fn(f64) -> Flow,
) -> Result<RefineResult> {
    let rc = &config.refine;
    let (mut spline, gauge_time) = initial_spline(problem, sequential, rc)?;
    let m = spline.coeffs.len();
    let mut refinement = Refinement::new(problem, config, &spline, gauge_time);
    // Every point starts at its scan point, so the first selection is by the sequential
    // trajectory on Eq. 4/5 as it stands.
    let everything = refinement.all_residuals();
    let total = everything.len();
    refinement.select(&spline, everything);
    let rms_initial_px = refinement.rms_px(&spline);
    let stop = Stop {
        cost_relative: Some(rc.cost_tolerance),
        ..Stop::default()
    };
    let mut lm = Lm::new(DAMPING);
    let mut current = refinement.cost(&spline);
    let mut iterations = 0;
    let mut converged = false;
    for pass in 0..2 {
        let limit = rc.max_iterations * (pass + 1);
        while iterations < limit {
            iterations += 1;
            let before = current;
            // Block-coordinate descent: the points with the trajectory held, then one LM step
            // of the trajectory with the points held.
            refinement.update_points(&spline);
            current = refinement.cost(&spline);
            let step = lm.step(&refinement, &mut spline, &mut current);
            check(progress(
                (iterations as f64 / (2 * rc.max_iterations) as f64).min(1.0),
            ))?;
            converged = step.is_none() || stop.cost_converged(before, current);
            if converged {
                break;
            }
        }
        if pass == 0 {
            refinement.reselect(&spline);
            current = refinement.cost(&spline);
            converged = false;
        }
    }
    let rms_final_px = refinement.rms_px(&spline);
    let per_frame_rms_px = refinement.per_frame_rms_px(&spline);
    let inliers = refinement.res.len();
    tracing::info!(
        rms_initial_px,
        rms_final_px,
        iterations,
        inliers,
        "refinement done"
    );
    Ok(RefineResult {
        spline,
        diagnostics: RefineDiagnostics {
            control_points: m,
            residuals: total,
            inliers,
            iterations,
            rms_initial_px,
            rms_final_px,
            converged,
        },
        per_frame_rms_px,
    })
}

/// The spline through the sequential poses, and the gauge's time (the first solved frame).
fn initial_spline(
    problem: &Problem,
    sequential: &[Option<Isometry3<f64>>],
    rc: &RefineConfig,
) -> Result<(PoseSpline, f64)> {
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
        return Err(Error::config(
            "motion",
            format!(
                "{m} spline control points ({:.1} s at {} s spacing); raise knot_spacing_s",
                t_hi - t_lo,
                rc.knot_spacing_s
            ),
        ));
    }
    let spline = PoseSpline::fit(t_lo, t_hi, rc.knot_spacing_s, &samples, 1e-6);
    let gauge_time = samples.first().map_or(problem.times[0], |s| s.0);
    Ok((spline, gauge_time))
}

/// The refinement as a least-squares problem over the spline ([`LeastSquares`]): the data
/// and their scales, each pair's point (held while the trajectory moves, updated between its
/// steps) and the inlier residuals, grouped by pair.
struct Refinement<'a> {
    problem: &'a Problem,
    rc: &'a RefineConfig,
    rad_per_px: f64,
    huber_rad: f64,
    cauchy_rad: f64,
    noise_rad: f64,
    outlier_rad: f64,
    gauge_time: f64,
    /// The gauge: the spline's value at `gauge_time` stays this.
    gauge_value: Vector6<f64>,
    points: Vec<PairPoint>,
    res: Vec<Res>,
    groups: Groups,
    /// Half bandwidth of the normal equations for `res`.
    bw: usize,
}

impl<'a> Refinement<'a> {
    fn new(
        problem: &'a Problem,
        config: &'a MotionConfig,
        spline: &PoseSpline,
        gauge_time: f64,
    ) -> Refinement<'a> {
        let rc = &config.refine;
        let rad_per_px = problem.rad_per_px;
        let mut r = Refinement {
            problem,
            rc,
            rad_per_px,
            huber_rad: config.huber_px * rad_per_px,
            cauchy_rad: rc.cauchy_px * rad_per_px,
            noise_rad: config.track_noise_px * rad_per_px,
            outlier_rad: rc.outlier_px * rad_per_px,
            gauge_time,
            gauge_value: spline.value(gauge_time).2,
            points: Vec::new(),
            res: Vec::new(),
            groups: Vec::new(),
            bw: 0,
        };
        r.points = (0..problem.anchors.len())
            .map(|ai| r.new_point(ai))
            .collect();
        r
    }

    /// Residuals whose frames the sequential step solved (others come in through the
    /// spline), grouped by pair.
    fn all_residuals(&self) -> Vec<Res> {
        let mut res = Vec::new();
        for (ai, a) in self.problem.anchors.iter().enumerate() {
            for (j, _) in self
                .problem
                .observations_of(a, self.rc.max_observations_per_pair)
            {
                res.push(Res {
                    anchor: ai as u32,
                    track: a.track,
                    obs: j as u32,
                });
            }
        }
        res
    }

    /// Pair `ai`'s point at its scan point, with the prior of its lateral and range errors.
    fn new_point(&self, ai: usize) -> PairPoint {
        let rc = self.rc;
        let x = self.problem.anchors[ai].point;
        let range = x.norm().max(1e-3);
        let d = x / range;
        let lateral_m = rc.point_lateral_px * self.rad_per_px * range;
        let range_m = rc.point_range_m.hypot(lateral_m);
        let along = d * d.transpose();
        let whiten = self.noise_rad * ((Matrix3::identity() - along) / lateral_m + along / range_m);
        PairPoint { local: x, whiten }
    }

    /// An observation's residual and its Jacobians on the placed spline `pl` with the pair's
    /// point at `local`.
    fn obs_eval(&self, pl: &Placement, local: &Vector3<f64>, r: &Res) -> Option<Linearised> {
        let o = &self.problem.tracks[r.track as usize][r.obs as usize];
        let (po, pa) = (&pl.frames[o.slot as usize], &pl.anchors[r.anchor as usize]);
        // Unweighted by time: the track's own error, which the sequential step's drift weight
        // stands in for, is what each pair's point now takes up.
        let (e, jo, ja) = pair_residual(&po.pose, &pa.pose, local, o)?;
        let cy = ja.fixed_view::<2, 3>(0, 3) * pa.pose.rotation.to_rotation_matrix().matrix();
        let mut co = jo;
        let rot = jo.fixed_view::<2, 3>(0, 0) * po.jl;
        co.fixed_view_mut::<2, 3>(0, 0).copy_from(&rot);
        let mut ca = ja;
        let rot = ja.fixed_view::<2, 3>(0, 0) * pa.jl;
        ca.fixed_view_mut::<2, 3>(0, 0).copy_from(&rot);
        Some(Linearised {
            e,
            so: po.seg,
            wo: po.w,
            co,
            sa: pa.seg,
            wa: pa.w,
            ca,
            cy,
        })
    }

    /// The spline placed at every frame and at every pair's time.
    fn place(&self, s: &PoseSpline) -> Placement {
        self.problem.at_residual_times(|t| Placed::at(s, t))
    }

    /// An observation's residual alone, as [`Refinement::obs_eval`] has it: costs need no
    /// Jacobians.
    fn obs_residual(&self, pl: &Placement, local: &Vector3<f64>, r: &Res) -> Option<Vector2<f64>> {
        let o = &self.problem.tracks[r.track as usize][r.obs as usize];
        let (to, ta) = (
            &pl.frames[o.slot as usize].pose,
            &pl.anchors[r.anchor as usize].pose,
        );
        pair_residual(to, ta, local, o).map(|x| x.0)
    }

    /// The unweighted bearing error of an observation, radians.
    fn obs_error_rad(&self, pl: &Placement, local: &Vector3<f64>, r: &Res) -> Option<f64> {
        self.obs_residual(pl, local, r).map(|e| e.norm())
    }

    /// The whitened prior error of pair `ai`'s point against its scan point.
    fn prior_error(&self, pt: &PairPoint, ai: usize) -> Vector3<f64> {
        pt.whiten * (pt.local - self.problem.anchors[ai].point)
    }

    /// Half the robust cost of a residual (a bearing that turned away costs as one at 1 rad).
    fn obs_cost(&self, e: Option<&Vector2<f64>>) -> f64 {
        0.5 * cauchy(e.map_or(1.0, |e| e.norm()), self.cauchy_rad).1
    }

    /// The data cost of one pair: its prior and its observations.
    fn pair_cost(&self, pl: &Placement, pt: &PairPoint, ai: usize, rs: &[Res]) -> f64 {
        0.5 * huber(self.prior_error(pt, ai).norm(), self.huber_rad).1
            + rs.iter()
                .map(|r| self.obs_cost(self.obs_residual(pl, &pt.local, r).as_ref()))
                .sum::<f64>()
    }

    /// A Gauss–Newton step of pair `ai`'s point with the trajectory held, if it lowers that
    /// pair's cost.
    fn point_step(&self, pl: &Placement, ai: usize, rs: &[Res]) -> Option<Vector3<f64>> {
        let pt = self.points[ai];
        let prior = self.prior_error(&pt, ai);
        let (wp, _) = huber(prior.norm(), self.huber_rad);
        let l = pt.whiten;
        let mut h = wp * l.transpose() * l;
        let mut grad = wp * l.transpose() * prior;
        // The pair's cost as it stands, from the same linearisations ([`pair_cost`]).
        let mut before = 0.5 * huber(prior.norm(), self.huber_rad).1;
        for r in rs {
            let lin = self.obs_eval(pl, &pt.local, r);
            before += self.obs_cost(lin.as_ref().map(|l| &l.e));
            if let Some(lin) = lin {
                let (w, _) = cauchy(lin.e.norm(), self.cauchy_rad);
                h += w * lin.cy.transpose() * lin.cy;
                grad += w * lin.cy.transpose() * lin.e;
            }
        }
        let step = h.cholesky()?.solve(&grad);
        let candidate = PairPoint {
            local: pt.local - step,
            ..pt
        };
        (self.pair_cost(pl, &candidate, ai, rs) < before).then_some(candidate.local)
    }

    /// Steps every pair's point of `groups` (the pairs are independent with the trajectory
    /// held).
    fn update_points_of(&mut self, s: &PoseSpline, res: &[Res], groups: &Groups) {
        let this = &*self;
        let pl = self.place(s);
        let moved: Vec<(usize, Vector3<f64>)> = groups
            .par_iter()
            .filter_map(|(ai, range)| {
                this.point_step(&pl, *ai, &res[range.clone()])
                    .map(|local| (*ai, local))
            })
            .collect();
        for (ai, local) in moved {
            self.points[ai].local = local;
        }
    }

    /// Steps the inlier pairs' points.
    fn update_points(&mut self, s: &PoseSpline) {
        let res = std::mem::take(&mut self.res);
        let groups = std::mem::take(&mut self.groups);
        self.update_points_of(s, &res, &groups);
        self.res = res;
        self.groups = groups;
    }

    /// RMS bearing error of the inliers, pixels.
    fn rms_px(&self, s: &PoseSpline) -> f64 {
        let pl = self.place(s);
        let (sum, n) = self
            .res
            .par_iter()
            .filter_map(|r| self.obs_error_rad(&pl, &self.points[r.anchor as usize].local, r))
            .map(|e| (e * e, 1usize))
            .reduce(|| (0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        (sum / n.max(1) as f64).sqrt() / self.rad_per_px
    }

    /// RMS bearing error of the inliers per frame slot, pixels (NaN where a frame has none).
    fn per_frame_rms_px(&self, s: &PoseSpline) -> Vec<f64> {
        let problem = self.problem;
        let pl = self.place(s);
        let mut per_frame = vec![(0.0, 0usize); problem.times.len()];
        for r in &self.res {
            if let Some(e) = self.obs_error_rad(&pl, &self.points[r.anchor as usize].local, r) {
                let slot = problem.tracks[r.track as usize][r.obs as usize].slot as usize;
                per_frame[slot].0 += e * e;
                per_frame[slot].1 += 1;
            }
        }
        per_frame
            .iter()
            .map(|(sum, n)| {
                if *n > 0 {
                    (sum / *n as f64).sqrt() / self.rad_per_px
                } else {
                    f64::NAN
                }
            })
            .collect()
    }

    /// Half bandwidth of the normal equations for a residual set: the widest gap between the
    /// segments a residual touches (and the smoothing terms' four neighbours).
    fn bandwidth_of(&self, s: &PoseSpline, res: &[Res]) -> usize {
        let problem = self.problem;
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
    }

    /// Keeps the inliers of `res` as the inlier set: observations within outlier_px of their
    /// pair's point, of pairs whose scan point lies within it (in the prior's units) of that
    /// point.
    fn select(&mut self, s: &PoseSpline, res: Vec<Res>) {
        let pl = self.place(s);
        self.res = res
            .into_par_iter()
            .filter(|r| {
                let ai = r.anchor as usize;
                self.prior_error(&self.points[ai], ai).norm() < self.outlier_rad
                    && self
                        .obs_error_rad(&pl, &self.points[ai].local, r)
                        .is_some_and(|e| e < self.outlier_rad)
            })
            .collect();
        self.groups = groups_of(&self.res);
        self.bw = self.bandwidth_of(s, &self.res);
    }

    /// Between the passes: re-selects the inliers by the refined trajectory; pairs left out
    /// so far start again from their scan point.
    fn reselect(&mut self, s: &PoseSpline) {
        let mut used = vec![false; self.points.len()];
        for (ai, _) in &self.groups {
            used[*ai] = true;
        }
        for (ai, u) in used.iter().enumerate() {
            if !u {
                self.points[ai] = self.new_point(ai);
            }
        }
        let everything = self.all_residuals();
        self.update_points_of(s, &everything, &groups_of(&everything));
        self.select(s, everything);
    }

    /// The data terms' normal equations of some pairs, in order (the serial kernel, and
    /// each parallel chunk's).
    fn accumulate(&self, s: &PoseSpline, groups: &[(usize, Range<usize>)]) -> (Banded, Vec<f64>) {
        let pl = self.place(s);
        let mut acc = Accumulator::new(s.coeffs.len(), self.bw);
        for (ai, range) in groups {
            let local = self.points[*ai].local;
            acc.add_pair(self.res[range.clone()].iter().filter_map(|r| {
                let lin = self.obs_eval(&pl, &local, r)?;
                Some((cauchy(lin.e.norm(), self.cauchy_rad).0, lin))
            }));
        }
        acc.finish()
    }

    /// [`Refinement::accumulate`] residual by residual, straight into the full matrix: the
    /// reference its per-pair sums must reproduce.
    #[cfg(test)]
    fn accumulate_per_residual(&self, s: &PoseSpline) -> (Banded, Vec<f64>) {
        let pl = self.place(s);
        let p = 6 * s.coeffs.len();
        let mut h = Banded::zeros(p, self.bw);
        let mut g = vec![0.0; p];
        for (ai, range) in &self.groups {
            for r in &self.res[range.clone()] {
                if let Some(lin) = self.obs_eval(&pl, &self.points[*ai].local, r) {
                    lin.accumulate(cauchy(lin.e.norm(), self.cauchy_rad).0, &mut h, &mut g);
                }
            }
        }
        (h, g)
    }

    /// The normal equations with the regularisers, from the data terms' `(h, g)`.
    fn with_regularisers(
        &self,
        s: &PoseSpline,
        (mut h, mut g): (Banded, Vec<f64>),
    ) -> BandedNormal {
        add_regularisers(
            s,
            self.rc,
            self.gauge_time,
            &self.gauge_value,
            &mut h,
            &mut g,
        );
        BandedNormal { h, g }
    }

    /// The serial reference of [`LeastSquares::linearise`]: the same sums in one order.
    #[cfg(test)]
    fn linearise_serial(&self, s: &PoseSpline) -> BandedNormal {
        self.with_regularisers(s, self.accumulate(s, &self.groups))
    }
}

impl LeastSquares for Refinement<'_> {
    type Params = PoseSpline;
    type Normal = BandedNormal;

    /// Data, smoothing and gauge terms.
    fn cost(&self, s: &PoseSpline) -> f64 {
        let pl = self.place(s);
        let data: f64 = self
            .groups
            .par_iter()
            .map(|(ai, range)| {
                self.pair_cost(&pl, &self.points[*ai], *ai, &self.res[range.clone()])
            })
            .sum();
        data + smoothing_cost(s, self.rc)
            + 0.5 * GAUGE_WEIGHT * (s.value(self.gauge_time).2 - self.gauge_value).norm_squared()
    }

    /// The Gauss–Newton normal equations in the spline's coefficients, the points held: one
    /// chunk of pairs per thread, summed in chunk order.
    fn linearise(&self, s: &PoseSpline) -> BandedNormal {
        let p = 6 * s.coeffs.len();
        let threads = rayon::current_num_threads().max(1);
        let chunk = self.groups.len().div_ceil(threads).max(1);
        let hg = self
            .groups
            .par_chunks(chunk)
            .map(|part| self.accumulate(s, part))
            .reduce(
                || (Banded::zeros(p, self.bw), vec![0.0; p]),
                |mut a, b| {
                    a.0.add_assign(&b.0);
                    for (x, y) in a.1.iter_mut().zip(&b.1) {
                        *x += y;
                    }
                    a
                },
            );
        self.with_regularisers(s, hg)
    }

    fn retract(&self, s: &PoseSpline, step: &DVector<f64>) -> PoseSpline {
        s.add(step)
    }
}

/// Consecutive residuals of one pair, as (pair, range in the residual list).
fn groups_of(res: &[Res]) -> Groups {
    let mut groups: Groups = Vec::new();
    for (i, r) in res.iter().enumerate() {
        match groups.last_mut() {
            Some((a, range)) if *a == r.anchor as usize => range.end = i + 1,
            _ => groups.push((r.anchor as usize, i..i + 1)),
        }
    }
    groups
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
    use crate::motion::{Anchor, Obs};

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

    /// A small deterministic generator for the synthetic problem below.
    struct Lcg(u64);

    impl Lcg {
        fn uniform(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }

        fn normal(&mut self) -> f64 {
            let (a, b) = (self.uniform().max(1e-12), self.uniform());
            (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
        }
    }

    /// The true trajectory of the synthetic rig.
    fn truth(t: f64) -> Isometry3<f64> {
        let phi = Vector3::new(
            0.03 * (1.3 * t).sin(),
            0.02 * (0.9 * t + 1.0).sin(),
            0.05 * (0.4 * t).sin(),
        );
        let p = Vector3::new(0.2 * (0.7 * t).sin(), 0.15 * (0.5 * t).cos(), 0.05 * t);
        Isometry3::from_parts(p.into(), nalgebra::UnitQuaternion::from_scaled_axis(phi))
    }

    /// A swaying rig among 400 points, every point tracked in every frame with 0.3 px noise
    /// and anchored once by a scan point `lateral_px` beside it (the same error for all its
    /// observations); and the true poses as the sequential start.
    fn synthetic(lateral_px: f64) -> (Problem, Vec<Option<Isometry3<f64>>>) {
        let mut rng = Lcg(11);
        let rad_per_px = std::f64::consts::PI / 512.0;
        let times: Vec<f64> = (0..48).map(|k| f64::from(k) / 16.0).collect();
        let mut tracks = Vec::new();
        let mut anchors = Vec::new();
        let mut anchors_of_track = Vec::new();
        for k in 0..400u32 {
            let lat = (rng.uniform() - 0.5) * 2.0;
            let lon = rng.uniform() * std::f64::consts::TAU;
            let dir = Vector3::new(lat.cos() * lon.cos(), lat.cos() * lon.sin(), lat.sin());
            let world = dir * (8.0 + 17.0 * rng.uniform());
            let obs: Vec<Obs> = times
                .iter()
                .enumerate()
                .map(|(slot, &t)| {
                    let b = truth(t)
                        .inverse_transform_point(&world.into())
                        .coords
                        .normalize();
                    let o = Obs::new(slot as u32, b);
                    let noise = 0.3 * rad_per_px;
                    Obs::new(
                        slot as u32,
                        b + noise * (rng.normal() * o.e1 + rng.normal() * o.e2),
                    )
                })
                .collect();
            let time_s = rng.uniform() * times[times.len() - 1];
            let x = truth(time_s).inverse_transform_point(&world.into()).coords;
            let side = Obs::new(0, x);
            let lateral = lateral_px * rad_per_px * x.norm();
            let point = x + lateral * (rng.normal() * side.e1 + rng.normal() * side.e2);
            let hi = times
                .partition_point(|&t| t <= time_s)
                .clamp(1, times.len() - 1);
            anchors_of_track.push(vec![anchors.len() as u32]);
            anchors.push(Anchor {
                track: k,
                time_s,
                point,
                lo: (hi - 1) as u32,
                hi: hi as u32,
                s: (time_s - times[hi - 1]) * 16.0,
            });
            tracks.push(obs);
        }
        let start: Vec<Option<Isometry3<f64>>> = times.iter().map(|&t| Some(truth(t))).collect();
        let problem = Problem {
            times,
            tracks,
            anchors,
            anchors_of_track,
            rad_per_px,
            drift_rel_per_s: 0.0,
            max_span_s: f64::INFINITY,
        };
        (problem, start)
    }

    /// The synthetic rig refined. Returns the refined trajectory's median rotation error
    /// (degrees) and median position error (metres) against the truth, both relative to the
    /// first frame.
    fn refine_synthetic(lateral_px: f64, point_lateral_px: f64) -> (f64, f64) {
        let (problem, start) = synthetic(lateral_px);
        let times = problem.times.clone();
        let mut config = MotionConfig::default();
        config.refine.point_lateral_px = point_lateral_px;
        let spline = run(&problem, &start, &config, &|_| crate::progress::GO_ON)
            .expect("refine")
            .spline;
        let (base_est, base_true) = (spline.pose(times[0]).inverse(), truth(times[0]).inverse());
        let mut rot: Vec<f64> = Vec::new();
        let mut pos: Vec<f64> = Vec::new();
        for &t in &times {
            let e = (base_true * truth(t)).inverse() * (base_est * spline.pose(t));
            rot.push(e.rotation.angle().to_degrees());
            pos.push(e.translation.vector.norm());
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        (median(&mut rot), median(&mut pos))
    }

    /// The parallel linearisation (chunks per thread, summed in order) agrees with its
    /// serial reference to rounding, and equals it on one thread; and so does the cost.
    #[test]
    fn parallel_linearisation_agrees_with_the_serial_reference() {
        let (problem, start) = synthetic(0.6);
        let config = MotionConfig::default();
        let (spline, gauge_time) =
            initial_spline(&problem, &start, &config.refine).expect("spline");
        let mut refinement = Refinement::new(&problem, &config, &spline, gauge_time);
        let everything = refinement.all_residuals();
        refinement.select(&spline, everything);
        refinement.update_points(&spline);
        assert!(refinement.res.len() > 10_000, "{}", refinement.res.len());
        let serial = refinement.linearise_serial(&spline);
        let p = serial.g.len();
        let scale = (0..p).map(|i| serial.h.get(i, i)).fold(0.0, f64::max);
        // The per-pair sums equal the residual-by-residual ones.
        let reference =
            refinement.with_regularisers(&spline, refinement.accumulate_per_residual(&spline));
        for i in 0..p {
            for j in i.saturating_sub(refinement.bw)..=i {
                let (a, b) = (serial.h.get(i, j), reference.h.get(i, j));
                assert!(
                    (a - b).abs() <= 1e-12 * scale,
                    "per pair h({i}, {j}) {a} vs {b}"
                );
            }
            let (a, b) = (serial.g[i], reference.g[i]);
            assert!(
                (a - b).abs() <= 1e-12 * (1.0 + b.abs()),
                "per pair g[{i}] {a} vs {b}"
            );
        }
        assert!(
            (0..p).any(|i| reference.h.get(i, 0) != 0.0 && i >= 24),
            "no wide couplings"
        );
        for threads in [1, 2, 5] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            let parallel = pool.install(|| refinement.linearise(&spline));
            if threads == 1 {
                assert_eq!(parallel.h, serial.h);
                assert_eq!(parallel.g, serial.g);
            }
            for i in 0..p {
                for j in i.saturating_sub(refinement.bw)..=i {
                    let (a, b) = (parallel.h.get(i, j), serial.h.get(i, j));
                    assert!((a - b).abs() <= 1e-12 * scale, "h({i}, {j}) {a} vs {b}");
                }
                let (a, b) = (parallel.g[i], serial.g[i]);
                assert!(
                    (a - b).abs() <= 1e-12 * (1.0 + b.abs()),
                    "g[{i}] {a} vs {b}"
                );
            }
            let cost = pool.install(|| refinement.cost(&spline));
            let serial_cost: f64 = refinement
                .groups
                .iter()
                .map(|(ai, range)| {
                    refinement.pair_cost(
                        &refinement.place(&spline),
                        &refinement.points[*ai],
                        *ai,
                        &refinement.res[range.clone()],
                    )
                })
                .sum::<f64>()
                + smoothing_cost(&spline, &config.refine)
                + 0.5
                    * GAUGE_WEIGHT
                    * (spline.value(gauge_time).2 - refinement.gauge_value).norm_squared();
            assert!((cost - serial_cost).abs() <= 1e-12 * serial_cost);
        }
    }

    /// A scan point beside its feature is one error however many frames see the feature:
    /// modelled as such (each pair's own point, a prior of its size), the rotations come out
    /// several times closer to the truth than when the scan point is taken as exact (Eq. 5 as
    /// written: 0.064° against 0.021° here with the default losses), the positions too.
    #[test]
    fn a_pairs_shared_error_does_not_pull_the_poses() {
        let (rot_modelled, pos_modelled) = refine_synthetic(0.6, 0.6);
        let (rot_exact, pos_exact) = refine_synthetic(0.6, 0.01);
        let (rot_clean, pos_clean) = refine_synthetic(0.0, 0.6);
        eprintln!(
            "median rotation / position error: modelled {rot_modelled:.5} deg {pos_modelled:.5} m, \
             taken as exact {rot_exact:.5} deg {pos_exact:.5} m, no lateral error {rot_clean:.5} deg {pos_clean:.5} m"
        );
        assert!(rot_modelled < 0.5 * rot_exact && pos_modelled < 0.7 * pos_exact);
        // And nearly as close as if the scan points had no lateral error at all.
        assert!(rot_modelled < 1.2 * rot_clean && pos_modelled < 1.2 * pos_clean);
    }
}
