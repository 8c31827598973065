//! The `constant_velocity` baseline: one body twist ξ for the whole scan,
//! `T_WC(t) = exp((t − t0) ξ)` with W = C at the first frame (t0), fitted by robust LM to the
//! method's own 2D-3D constraints. What a rectification that assumes steady motion can do.

use super::fit::{FitOptions, FitReport, PoseJacobian, PoseModel, Res, fit};
use crate::error::Result;
use crate::motion::Problem;
use crate::motion::spline::left_jacobian;
use crate::verdict::{Verdict, no_solution};
use nalgebra::{DVector, Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};

/// The SE(3) exponential of a twist `[ω, v]` (body frame): `R = exp(ω)`, `t = V(ω) v`.
pub fn se3_exp(twist: &Vector6<f64>) -> Isometry3<f64> {
    let w = Vector3::new(twist[0], twist[1], twist[2]);
    let v = Vector3::new(twist[3], twist[4], twist[5]);
    Isometry3::from_parts(
        Translation3::from(left_jacobian(&w) * v),
        UnitQuaternion::from_scaled_axis(w),
    )
}

/// The constant-twist trajectory model; its 6 parameters are ξ in rad/s and m/s.
pub(crate) struct ConstantTwist {
    pub t0: f64,
}

impl ConstantTwist {
    fn at(&self, xi: &Vector6<f64>, t: f64) -> Isometry3<f64> {
        se3_exp(&(xi * (t - self.t0)))
    }
}

fn twist_of(params: &DVector<f64>) -> Vector6<f64> {
    Vector6::from_iterator(params.iter().copied())
}

impl PoseModel for ConstantTwist {
    fn param_count(&self) -> usize {
        6
    }

    fn pose(&self, params: &DVector<f64>, t: f64) -> Isometry3<f64> {
        self.at(&twist_of(params), t)
    }

    fn pose_jacobian(&self, params: &DVector<f64>, t: f64) -> PoseJacobian {
        // Central differences of the increment: six SE(3) exponentials a side are cheap next to
        // the residuals, and exact enough for LM (the cost itself is evaluated exactly).
        let xi = twist_of(params);
        let pose = self.at(&xi, t);
        let h = 1e-6;
        let mut m = Matrix6::zeros();
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let plus = self.at(&(xi + d), t);
            let minus = self.at(&(xi - d), t);
            let w = (plus.rotation * minus.rotation.inverse()).scaled_axis() / (2.0 * h);
            let v = (plus.translation.vector - minus.translation.vector) / (2.0 * h);
            for r in 0..3 {
                m[(r, k)] = w[r];
                m[(r + 3, k)] = v[r];
            }
        }
        (pose, vec![(0, m)])
    }
}

/// A constant-velocity fit: the twist, the poses at the frame times, the fit's report.
pub(crate) type ConstantVelocityFit = (Vector6<f64>, Vec<Isometry3<f64>>, FitReport);

/// Fits the twist; the result's poses are at the problem's frame times.
pub(crate) fn fit_constant_velocity(
    problem: &Problem,
    res: Vec<Res>,
    options: &FitOptions,
) -> Result<Verdict<ConstantVelocityFit>> {
    if res.len() < 12 {
        no_solution!(
            Baseline,
            TooFewCorrespondences,
            "constant_velocity: {} bearing constraints from the 2D-3D pairs; at least 12 are \
             needed",
            res.len()
        );
    }
    let model = ConstantTwist {
        t0: problem.times[0],
    };
    let Some((params, report)) = fit(problem, res, &model, DVector::zeros(6), options) else {
        no_solution!(
            Baseline,
            DidNotConverge,
            "constant_velocity: the fit's cost is not finite"
        );
    };
    let xi = twist_of(&params);
    if !xi.iter().all(|v| v.is_finite()) {
        no_solution!(
            Baseline,
            DidNotConverge,
            "constant_velocity: the fit diverged"
        );
    }
    let poses = problem.times.iter().map(|&t| model.at(&xi, t)).collect();
    Ok(Verdict::Solved((xi, poses, report)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn exp_is_a_one_parameter_group(wx in -1.0f64..1.0, wy in -1.0f64..1.0, wz in -1.0f64..1.0,
                                        vx in -2.0f64..2.0, vz in -2.0f64..2.0, a in 0.0f64..1.0) {
            let xi = Vector6::new(wx, wy, wz, vx, 0.3, vz);
            let whole = se3_exp(&xi);
            let split = se3_exp(&(xi * a)) * se3_exp(&(xi * (1.0 - a)));
            prop_assert!(whole.rotation.angle_to(&split.rotation) < 1e-9);
            prop_assert!((whole.translation.vector - split.translation.vector).norm() < 1e-9);
        }
    }

    #[test]
    fn exp_of_pure_translation_and_rotation() {
        let p = se3_exp(&Vector6::new(0.0, 0.0, 0.0, 1.0, 2.0, 3.0));
        assert!((p.translation.vector - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-12);
        let r = se3_exp(&Vector6::new(0.0, 0.0, std::f64::consts::PI, 0.0, 0.0, 0.0));
        assert!((r.rotation.angle() - std::f64::consts::PI).abs() < 1e-12);
        // A screw: a half turn about z moving at v = x traces a half circle of radius 1/π.
        let s = se3_exp(&Vector6::new(0.0, 0.0, std::f64::consts::PI, 1.0, 0.0, 0.0));
        assert!(
            (s.translation.vector - Vector3::new(0.0, 2.0 / std::f64::consts::PI, 0.0)).norm()
                < 1e-12
        );
    }

    #[test]
    fn jacobian_matches_the_increment_convention() {
        let model = ConstantTwist { t0: 10.0 };
        let params = DVector::from_vec(vec![0.05, -0.02, 0.1, 0.3, -0.1, 0.05]);
        let (pose, blocks) = model.pose_jacobian(&params, 12.5);
        let m = blocks[0].1;
        let mut d = DVector::zeros(6);
        d[4] = 1e-5;
        let moved = model.pose(&(&params + &d), 12.5);
        let predicted =
            crate::geometry::apply_increment(&pose, &std::array::from_fn(|r| m[(r, 4)] * 1e-5));
        assert!(moved.rotation.angle_to(&predicted.rotation) < 1e-9);
        assert!((moved.translation.vector - predicted.translation.vector).norm() < 1e-9);
    }
}
