//! The robust solve of one 6-DoF pose (dense 6x6 normal equations) with Huber weights on
//! 2-vector bearing errors: a [`LeastSquares`] problem for the estimator core's driver. Written
//! here because the solver crates pin an older nalgebra than the workspace's 0.35 (CRATES.md).

use crate::estimate::{Damping, LeastSquares, LmSettings, Normal, Stop, huber, minimise};
use crate::geometry::apply_increment;
use nalgebra::{Isometry3, Matrix2x6, Matrix6, Vector2, Vector6};
use rayon::prelude::*;
use std::ops::Range;

/// Calls its sink with the residuals of the terms in its range, each with its Jacobian by the
/// pose increment; when its flag is false only the residuals are wanted (a cost), and the
/// Jacobians may be zero. Ranges are evaluated in parallel.
pub(crate) type PoseResiduals<'a> = dyn Fn(&Isometry3<f64>, bool, Range<usize>, &mut dyn FnMut(&Vector2<f64>, &Matrix2x6<f64>))
    + Sync
    + 'a;

/// Terms per parallel task. Fixed, and the tasks' sums are added in order, so a solve's result
/// does not depend on the number of threads.
const TERMS_PER_TASK: usize = 512;

/// The ranges of `count` terms, one per task, in order.
fn tasks(count: usize) -> impl IndexedParallelIterator<Item = Range<usize>> {
    (0..count.div_ceil(TERMS_PER_TASK))
        .into_par_iter()
        .map(move |c| c * TERMS_PER_TASK..((c + 1) * TERMS_PER_TASK).min(count))
}

/// Settings of one pose solve.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LmOptions {
    pub max_iterations: usize,
    /// Huber threshold in radians.
    pub huber_rad: f64,
    /// Stop when the increment's norm falls below this.
    pub step_tolerance: f64,
}

/// What a solve did.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LmReport {
    pub iterations: usize,
    pub converged: bool,
}

/// One pose's bearing residuals under Huber weights.
struct PoseProblem<'a, 'b> {
    eval: &'a PoseResiduals<'b>,
    terms: usize,
    huber_rad: f64,
}

impl LeastSquares for PoseProblem<'_, '_> {
    type Params = Isometry3<f64>;
    type Normal = Normal<Matrix6<f64>, Vector6<f64>>;

    fn cost(&self, pose: &Isometry3<f64>) -> f64 {
        let parts: Vec<f64> = tasks(self.terms)
            .map(|range| {
                let mut c = 0.0;
                (self.eval)(pose, false, range, &mut |r, _| {
                    c += 0.5 * huber(r.norm(), self.huber_rad).1
                });
                c
            })
            .collect();
        parts.iter().sum()
    }

    fn linearise(&self, pose: &Isometry3<f64>) -> Self::Normal {
        let parts: Vec<(Matrix6<f64>, Vector6<f64>)> = tasks(self.terms)
            .map(|range| {
                let mut h = Matrix6::<f64>::zeros();
                let mut g = Vector6::<f64>::zeros();
                (self.eval)(pose, true, range, &mut |r, j| {
                    let (w, _) = huber(r.norm(), self.huber_rad);
                    let jt = j.transpose();
                    h += w * jt * j;
                    g += w * jt * r;
                });
                (h, g)
            })
            .collect();
        let mut normal = Normal {
            h: Matrix6::zeros(),
            g: Vector6::zeros(),
        };
        for (h, g) in parts {
            normal.h += h;
            normal.g += g;
        }
        normal
    }

    fn retract(&self, pose: &Isometry3<f64>, step: &Vector6<f64>) -> Isometry3<f64> {
        let step: [f64; 6] = (*step).into();
        apply_increment(pose, &step)
    }
}

/// Minimises `Σ ρ(|r_k(pose)|)` over a pose, with increments in the workspace convention
/// ([`apply_increment`]). `eval(pose, jacobians, range, sink)` calls `sink(r, J)` for the
/// residuals of the terms in `range` (of `terms`), `J` being
/// `∂r/∂increment` (wanted when `eval`'s flag is true). Returns `None` if the cost is not finite at the start.
pub(crate) fn solve_pose(
    initial: &Isometry3<f64>,
    options: &LmOptions,
    terms: usize,
    eval: &PoseResiduals,
) -> Option<(Isometry3<f64>, LmReport)> {
    let problem = PoseProblem {
        eval,
        terms,
        huber_rad: options.huber_rad,
    };
    let settings = LmSettings {
        damping: Damping::default(),
        stop: Stop {
            step_l2: Some(options.step_tolerance),
            ..Stop::default()
        },
        max_iterations: options.max_iterations,
    };
    let m = minimise(&problem, *initial, &settings)?;
    Some((
        m.params,
        LmReport {
            iterations: m.iterations,
            converged: m.converged,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::bearing_residual_jacobians;
    use nalgebra::{Point3, Vector3};

    #[test]
    fn recovers_a_pose_from_bearings() {
        let truth = apply_increment(&Isometry3::identity(), &[0.02, -0.05, 0.1, 0.3, -0.2, 0.1]);
        let points: Vec<Vector3<f64>> = (0..40)
            .map(|k| {
                let a = k as f64 * 0.7;
                Vector3::new(8.0 * a.cos(), 6.0 * a.sin(), (k % 7) as f64 - 3.0)
            })
            .collect();
        let obs: Vec<Vector3<f64>> = points
            .iter()
            .map(|p| (truth.inverse() * Point3::from(*p)).coords.normalize())
            .collect();
        let options = LmOptions {
            max_iterations: 30,
            huber_rad: 0.01,
            step_tolerance: 1e-12,
        };
        let n = points.len();
        let (pose, report) = solve_pose(
            &Isometry3::identity(),
            &options,
            n,
            &|pose, _, range, sink| {
                for (p, b) in points[range.clone()].iter().zip(&obs[range]) {
                    let (r, j) = bearing_residual_jacobians(pose, p, b);
                    sink(&r, &j);
                }
            },
        )
        .expect("finite");
        assert!(report.converged, "{report:?}");
        assert!((pose.translation.vector - truth.translation.vector).norm() < 1e-7);
        assert!(pose.rotation.angle_to(&truth.rotation) < 1e-8);
    }
}
