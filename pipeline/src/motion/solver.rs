//! A small robust Levenberg–Marquardt for one 6-DoF pose (dense 6x6 normal equations), with
//! Huber weights on 2-vector bearing errors. Written here because the solver crates pin an
//! older nalgebra than the workspace's 0.35 (CRATES.md).

use crate::geometry::apply_increment;
use nalgebra::{Isometry3, Matrix2x6, Matrix6, Vector2, Vector6};

/// IRLS weight and Huber cost `ρ(e)` of a residual of norm `e` for threshold `delta`:
/// `ρ = e²` inside, `2 δ e − δ²` outside; weight `ρ'(e) / 2e`.
pub(crate) fn huber(e: f64, delta: f64) -> (f64, f64) {
    if e <= delta {
        (1.0, e * e)
    } else {
        (delta / e, 2.0 * delta * e - delta * delta)
    }
}

/// IRLS weight and Cauchy cost `ρ(e) = c² ln(1 + e²/c²)` of a residual of norm `e` for scale
/// `c`: `e²` near zero like [`huber`], but an error well beyond `c` loses its pull, where
/// Huber's stays constant; errors that are coherent across many residuals (features sliding
/// alike on depth edges) then cannot add up to a bias.
pub(crate) fn cauchy(e: f64, c: f64) -> (f64, f64) {
    let r = (e / c).powi(2);
    (1.0 / (1.0 + r), c * c * r.ln_1p())
}

/// Calls its sink with every residual and its Jacobian by the pose increment.
pub(crate) type PoseResiduals<'a> =
    dyn Fn(&Isometry3<f64>, &mut dyn FnMut(&Vector2<f64>, &Matrix2x6<f64>)) + 'a;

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

/// Minimises `Σ ρ(|r_k(pose)|)` over a pose, with increments in the workspace convention
/// ([`apply_increment`]). `eval(pose, sink)` calls `sink(r, J)` for every residual, `J` being
/// `∂r/∂increment`. Returns `None` if the cost is not finite at the start.
pub(crate) fn solve_pose(
    initial: &Isometry3<f64>,
    options: &LmOptions,
    eval: &PoseResiduals,
) -> Option<(Isometry3<f64>, LmReport)> {
    let cost_of = |pose: &Isometry3<f64>| {
        let mut c = 0.0;
        eval(pose, &mut |r, _| {
            c += 0.5 * huber(r.norm(), options.huber_rad).1
        });
        c
    };
    let mut pose = *initial;
    let mut cost = cost_of(&pose);
    if !cost.is_finite() {
        return None;
    }
    let mut lambda = 1e-4;
    let mut converged = false;
    let mut iterations = 0;
    while iterations < options.max_iterations {
        iterations += 1;
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        eval(&pose, &mut |r, j| {
            let (w, _) = huber(r.norm(), options.huber_rad);
            let jt = j.transpose();
            h += w * jt * j;
            g += w * jt * r;
        });
        let mut accepted = false;
        for _ in 0..10 {
            let mut a = h;
            for d in 0..6 {
                a[(d, d)] += lambda * h[(d, d)].max(1e-9);
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let delta = -chol.solve(&g);
            let step: [f64; 6] = delta.into();
            let candidate = apply_increment(&pose, &step);
            let c = cost_of(&candidate);
            if c.is_finite() && c <= cost {
                pose = candidate;
                let small = delta.norm() < options.step_tolerance;
                cost = c;
                lambda = (lambda / 3.0).max(1e-9);
                accepted = true;
                converged = small;
                break;
            }
            lambda *= 4.0;
        }
        if !accepted {
            // No step lowers the cost: we are at a minimum to numerical precision.
            converged = true;
        }
        if converged {
            break;
        }
    }
    Some((
        pose,
        LmReport {
            iterations,
            converged,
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
        let (pose, report) = solve_pose(&Isometry3::identity(), &options, &|pose, sink| {
            for (p, b) in points.iter().zip(&obs) {
                let (r, j) = bearing_residual_jacobians(pose, p, b);
                sink(&r, &j);
            }
        })
        .expect("finite");
        assert!(report.converged, "{report:?}");
        assert!((pose.translation.vector - truth.translation.vector).norm() < 1e-7);
        assert!(pose.rotation.angle_to(&truth.rotation) < 1e-8);
    }

    #[test]
    fn cauchy_weight_is_its_cost_slope_over_twice_the_error() {
        for e in [1e-4, 0.1, 0.3, 1.0, 10.0] {
            let (w, c) = cauchy(e, 0.3);
            let h = 1e-7;
            let slope = (cauchy(e + h, 0.3).1 - cauchy(e - h, 0.3).1) / (2.0 * h);
            assert!((w - slope / (2.0 * e)).abs() < 1e-5, "{e}: {w} vs {slope}");
            assert!(c <= e * e + 1e-15);
        }
        assert!((cauchy(1e-4, 0.3).1 - 1e-8).abs() < 1e-12);
    }

    #[test]
    fn huber_is_continuous() {
        let (w0, c0) = huber(1.0, 1.0);
        let (_, c1) = huber(1.0 + 1e-9, 1.0);
        assert_eq!(w0, 1.0);
        assert!((c1 - c0).abs() < 1e-8);
        assert!((huber(4.0, 1.0).0 - 0.25).abs() < 1e-12);
    }
}
