//! The `smooth_c2` baseline, after Banno et al. (IJCV 2008): the rig's motion as a C2-smooth
//! curve — a uniform cubic B-spline of `[φ, p]` with coarse knots (about one a second) and a
//! prior on its acceleration — fitted by robust LM to the method's own 2D-3D constraints.
//! Unlike the method, it cannot follow motion faster than its knots: the "low-frequency
//! instability" the paper reports for it.

use super::constant_velocity::fit_constant_velocity;
use super::fit::{FitOptions, FitReport, PoseJacobian, PoseModel, Res, fit};
use crate::error::{Error, Result};
use crate::motion::Problem;
use crate::motion::spline::{PoseSpline, basis, left_jacobian};
use crate::verdict::{Verdict, no_solution, solved};
use nalgebra::{DMatrix, DVector, Isometry3, Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// Settings of the smooth-trajectory baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SmoothC2Config {
    /// Knot spacing of the spline, seconds: coarse on purpose (the method's is 0.125 s).
    pub knot_spacing_s: f64,
    /// The acceleration prior: an angular acceleration of this size, at one knot, costs as
    /// much as one bearing residual of 1 pixel. Loose (a swaying rig accelerates by tenths of
    /// m/s²): the coarse knots, not the prior, are what limit this baseline.
    pub acceleration_sigma_rad_s2: f64,
    /// The same for linear acceleration.
    pub acceleration_sigma_m_s2: f64,
}

impl Default for SmoothC2Config {
    fn default() -> Self {
        SmoothC2Config {
            knot_spacing_s: 1.0,
            acceleration_sigma_rad_s2: 0.5,
            acceleration_sigma_m_s2: 1.0,
        }
    }
}

/// Weight of the gauge term that holds the pose at the first frame at the identity.
const GAUGE_WEIGHT: f64 = 1e4;

/// The spline model: control point j's `[φ, p]` at parameters `6j..6j+6`.
pub(crate) struct SplineModel {
    pub t0: f64,
    pub dt: f64,
    pub control_points: usize,
    /// Weights of the acceleration prior, per component (rotation, translation).
    pub weight_rotation: f64,
    pub weight_translation: f64,
    pub gauge_time: f64,
}

impl SplineModel {
    fn locate(&self, t: f64) -> (usize, [f64; 4]) {
        let segments = self.control_points.saturating_sub(3).max(1);
        let u = ((t - self.t0) / self.dt).max(0.0);
        let s = (u.floor() as usize).min(segments - 1);
        (s, basis((u - s as f64).clamp(0.0, 1.0)))
    }

    fn value(&self, params: &DVector<f64>, t: f64) -> (usize, [f64; 4], Vector6<f64>) {
        let (s, w) = self.locate(t);
        let mut v = Vector6::zeros();
        for (l, wl) in w.iter().enumerate() {
            v += *wl * params.fixed_rows::<6>(6 * (s + l));
        }
        (s, w, v)
    }

    fn component_weight(&self, d: usize) -> f64 {
        if d < 3 {
            self.weight_rotation
        } else {
            self.weight_translation
        }
    }
}

impl PoseModel for SplineModel {
    fn param_count(&self) -> usize {
        6 * self.control_points
    }

    fn pose(&self, params: &DVector<f64>, t: f64) -> Isometry3<f64> {
        PoseSpline::pose_of_value(&self.value(params, t).2)
    }

    fn pose_jacobian(&self, params: &DVector<f64>, t: f64) -> PoseJacobian {
        let (s, w, v) = self.value(params, t);
        // exp(φ + δ) ≈ exp(J_l(φ) δ) exp(φ): the rotation increment is J_l δφ.
        let mut m = Matrix6::identity();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&left_jacobian(&Vector3::new(v[0], v[1], v[2])));
        let blocks = (0..4).map(|l| (6 * (s + l), w[l] * m)).collect();
        (PoseSpline::pose_of_value(&v), blocks)
    }

    fn prior(
        &self,
        params: &DVector<f64>,
        mut hg: Option<(&mut DMatrix<f64>, &mut DVector<f64>)>,
    ) -> f64 {
        let mut cost = 0.0;
        let inv_dt2 = 1.0 / (self.dt * self.dt);
        let coef = [inv_dt2, -2.0 * inv_dt2, inv_dt2];
        for j in 1..self.control_points.saturating_sub(1) {
            let idx = [j - 1, j, j + 1];
            for d in 0..6 {
                let wd = self.component_weight(d);
                let r: f64 = idx
                    .iter()
                    .zip(coef)
                    .map(|(k, c)| c * params[6 * k + d])
                    .sum();
                cost += 0.5 * wd * r * r;
                if let Some((h, g)) = hg.as_mut() {
                    for (x, cx) in idx.iter().zip(coef) {
                        g[6 * x + d] += wd * cx * r;
                        for (y, cy) in idx.iter().zip(coef) {
                            h[(6 * x + d, 6 * y + d)] += wd * cx * cy;
                        }
                    }
                }
            }
        }
        let (s, w, v) = self.value(params, self.gauge_time);
        cost += 0.5 * GAUGE_WEIGHT * v.norm_squared();
        if let Some((h, g)) = hg.as_mut() {
            for l in 0..4 {
                for d in 0..6 {
                    g[6 * (s + l) + d] += GAUGE_WEIGHT * w[l] * v[d];
                    for k in 0..4 {
                        h[(6 * (s + l) + d, 6 * (s + k) + d)] += GAUGE_WEIGHT * w[l] * w[k];
                    }
                }
            }
        }
        cost
    }
}

/// A smooth-C2 fit: the poses at the frame times, the knots, the fit's report.
pub(crate) type SmoothC2Fit = (Vec<Isometry3<f64>>, usize, FitReport);

/// Fits the spline, starting from the constant-velocity fit; poses at the frame times, with
/// W = C at the first frame exactly.
pub(crate) fn fit_smooth_c2(
    problem: &Problem,
    res: Vec<Res>,
    options: &FitOptions,
    config: &SmoothC2Config,
) -> Result<Verdict<SmoothC2Fit>> {
    // The settings were checked with the others (`BaselineConfig::validate`).
    let times = &problem.times;
    let t_lo = problem
        .anchors
        .iter()
        .map(|a| a.time_s)
        .fold(times[0], f64::min);
    let t_hi = problem
        .anchors
        .iter()
        .map(|a| a.time_s)
        .fold(times[times.len() - 1], f64::max);
    let m = PoseSpline::control_count(t_lo, t_hi, config.knot_spacing_s);
    if m > 2000 {
        return Err(Error::config(
            "baselines",
            format!(
                "smooth_c2: {m} control points ({:.1} s at {} s spacing); raise knot_spacing_s",
                t_hi - t_lo,
                config.knot_spacing_s
            ),
        ));
    }
    if res.len() < 6 * m {
        no_solution!(
            Baseline,
            TooFewCorrespondences,
            "smooth_c2: {} bearing constraints for {m} control points; at least {} are needed",
            res.len(),
            6 * m
        );
    }
    let (_, cv_poses, _) = solved!(fit_constant_velocity(problem, res.clone(), options)?);
    let samples: Vec<(f64, Isometry3<f64>)> = times.iter().copied().zip(cv_poses).collect();
    let init = PoseSpline::fit(t_lo, t_hi, config.knot_spacing_s, &samples, 1e-6);
    let init = DVector::from_iterator(6 * m, init.coeffs.iter().flat_map(|c| c.iter().copied()));
    let w = |sigma: f64| (problem.rad_per_px / sigma).powi(2);
    let model = SplineModel {
        t0: t_lo,
        dt: config.knot_spacing_s,
        control_points: m,
        weight_rotation: w(config.acceleration_sigma_rad_s2),
        weight_translation: w(config.acceleration_sigma_m_s2),
        gauge_time: times[0],
    };
    let Some((params, report)) = fit(problem, res, &model, init, options) else {
        no_solution!(
            Baseline,
            DidNotConverge,
            "smooth_c2: the fit's cost is not finite"
        );
    };
    if !params.iter().all(|v| v.is_finite()) {
        no_solution!(Baseline, DidNotConverge, "smooth_c2: the fit diverged");
    }
    let base = model.pose(&params, times[0]).inverse();
    let poses = times
        .iter()
        .map(|&t| base * model.pose(&params, t))
        .collect();
    Ok(Verdict::Solved((poses, m, report)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> SplineModel {
        SplineModel {
            t0: 0.0,
            dt: 1.0,
            control_points: 8,
            weight_rotation: 2.0,
            weight_translation: 3.0,
            gauge_time: 0.3,
        }
    }

    #[test]
    fn jacobian_blocks_match_finite_differences() {
        let m = model();
        let params = DVector::from_fn(48, |i, _| 0.01 * ((i * 7 % 11) as f64 - 5.0));
        let t = 2.7;
        let (pose, blocks) = m.pose_jacobian(&params, t);
        for (first, block) in &blocks {
            for c in [0, 2, 4] {
                let mut d = DVector::zeros(48);
                d[first + c] = 1e-6;
                let moved = m.pose(&(&params + &d), t);
                let inc: [f64; 6] = std::array::from_fn(|r| block[(r, c)] * 1e-6);
                let predicted = crate::geometry::apply_increment(&pose, &inc);
                assert!(moved.rotation.angle_to(&predicted.rotation) < 1e-11);
                assert!((moved.translation.vector - predicted.translation.vector).norm() < 1e-11);
            }
        }
    }

    #[test]
    fn prior_gradient_matches_its_cost() {
        let m = model();
        let params = DVector::from_fn(48, |i, _| 0.02 * ((i * 5 % 13) as f64 - 6.0));
        let mut h = DMatrix::zeros(48, 48);
        let mut g = DVector::zeros(48);
        let c0 = m.prior(&params, Some((&mut h, &mut g)));
        for i in [0, 7, 20, 47] {
            let mut d = DVector::zeros(48);
            d[i] = 1e-6;
            let c1 = m.prior(&(&params + &d), None);
            let c_1 = m.prior(&(&params - &d), None);
            let numeric = (c1 - c_1) / 2e-6;
            assert!(
                (numeric - g[i]).abs() < 1e-4 * (1.0 + g[i].abs()),
                "{i}: {numeric} vs {}",
                g[i]
            );
        }
        assert!(c0 > 0.0);
    }
}
