//! One Levenberg–Marquardt driver for every least-squares problem of the pipeline. A problem
//! gives its cost, its normal equations at a point (Gauss–Newton, robust weights included) and
//! how a step moves its parameters (a plain sum, a pose increment, a spline's coefficients);
//! its normal equations solve themselves damped ([`NormalEquations`]), so a dense 6x6, a dense
//! n x n and the refinement's banded matrix all fit. The driver owns the rest: the damping
//! schedule, accepting a step only when it does not raise the cost, and the stopping rules.
//!
//! The schedules the solvers had before this driver are kept as [`Damping`] values beside
//! each problem, so that results are bit for bit those of before.

use nalgebra::{DMatrix, DVector, SMatrix, SVector};

/// A step the normal equations give: its size decides convergence.
pub trait Step {
    /// Euclidean norm.
    fn norm_l2(&self) -> f64;
    /// Largest absolute component.
    fn norm_max(&self) -> f64;
}

impl<const N: usize> Step for SVector<f64, N> {
    fn norm_l2(&self) -> f64 {
        self.norm()
    }
    fn norm_max(&self) -> f64 {
        self.amax()
    }
}

impl Step for DVector<f64> {
    fn norm_l2(&self) -> f64 {
        self.norm()
    }
    fn norm_max(&self) -> f64 {
        self.amax()
    }
}

/// Normal equations `H δ = −g` of a linearised problem, solved with Marquardt's damping
/// `H_dd + λ max(H_dd, floor) + add` on the diagonal.
pub trait NormalEquations {
    type Step: Step;
    /// The damped step, or `None` when the damped matrix is not positive definite.
    fn solve_damped(&self, lambda: f64, damping: &Damping) -> Option<Self::Step>;
}

/// Dense normal equations: `h = Jᵀ W J`, `g = Jᵀ W r`.
#[derive(Debug, Clone, PartialEq)]
pub struct Normal<H, G> {
    pub h: H,
    pub g: G,
}

impl<const N: usize> NormalEquations for Normal<SMatrix<f64, N, N>, SVector<f64, N>> {
    type Step = SVector<f64, N>;
    fn solve_damped(&self, lambda: f64, damping: &Damping) -> Option<Self::Step> {
        let mut a = self.h;
        for d in 0..N {
            a[(d, d)] += damping.diagonal(lambda, self.h[(d, d)]);
        }
        Some(-a.cholesky()?.solve(&self.g))
    }
}

impl NormalEquations for Normal<DMatrix<f64>, DVector<f64>> {
    type Step = DVector<f64>;
    fn solve_damped(&self, lambda: f64, damping: &Damping) -> Option<Self::Step> {
        let mut a = self.h.clone();
        for d in 0..a.nrows() {
            a[(d, d)] += damping.diagonal(lambda, self.h[(d, d)]);
        }
        Some(-a.cholesky()?.solve(&self.g))
    }
}

/// A least-squares problem the driver can minimise.
pub trait LeastSquares {
    type Params;
    type Normal: NormalEquations;
    /// The (robust) cost at `x`; non-finite means `x` is unusable.
    fn cost(&self, x: &Self::Params) -> f64;
    /// The Gauss–Newton normal equations at `x`.
    fn linearise(&self, x: &Self::Params) -> Self::Normal;
    /// `x` moved by a step of its normal equations.
    fn retract(
        &self,
        x: &Self::Params,
        step: &<Self::Normal as NormalEquations>::Step,
    ) -> Self::Params;
}

/// How `λ` shrinks after an accepted step (kept in the form each solver had it: `λ / 3` and
/// `λ · 0.3` differ in their last bits, and a solver's path with them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shrink {
    Divide(f64),
    Multiply(f64),
}

/// The damping schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Damping {
    /// `λ` at the first iteration.
    pub initial: f64,
    /// Smallest diagonal entry the damping scales (a parameter the data do not see still
    /// gets damped).
    pub diagonal_floor: f64,
    /// Added to every diagonal entry beside `λ`'s share.
    pub diagonal_add: f64,
    /// Damped solves tried per iteration before giving up.
    pub tries: usize,
    /// `λ` is multiplied by this when the damped matrix is not positive definite,
    pub singular_factor: f64,
    /// and by this when the step raises the cost.
    pub reject_factor: f64,
    pub accept: Shrink,
    /// `λ` never shrinks below this.
    pub min_lambda: f64,
}

impl Default for Damping {
    /// The schedule of the per-frame pose solve.
    fn default() -> Self {
        Damping {
            initial: 1e-4,
            diagonal_floor: 1e-9,
            diagonal_add: 0.0,
            tries: 10,
            singular_factor: 10.0,
            reject_factor: 4.0,
            accept: Shrink::Divide(3.0),
            min_lambda: 1e-9,
        }
    }
}

impl Damping {
    /// What the damping adds to a diagonal entry `h`.
    #[inline]
    pub fn diagonal(&self, lambda: f64, h: f64) -> f64 {
        lambda * h.max(self.diagonal_floor) + self.diagonal_add
    }

    fn shrink(&self, lambda: f64) -> f64 {
        match self.accept {
            Shrink::Divide(f) => lambda / f,
            Shrink::Multiply(f) => lambda * f,
        }
        .max(self.min_lambda)
    }
}

/// When to stop after an accepted step; any rule that is set suffices. A rule left `None` is
/// off.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Stop {
    /// The step's Euclidean norm fell below this.
    pub step_l2: Option<f64>,
    /// The step's largest component fell below this.
    pub step_max: Option<f64>,
    /// The cost fell by less than this fraction of what it was (Ceres' function tolerance).
    pub cost_relative: Option<f64>,
}

impl Stop {
    /// Whether `step` meets a rule, the cost having been `before` ahead of it.
    pub fn met(&self, step: &StepTaken, before: f64) -> bool {
        self.step_l2.is_some_and(|t| step.norm_l2 < t)
            || self.step_max.is_some_and(|t| step.norm_max < t)
            || self.cost_converged(before, step.cost)
    }

    /// Whether a cost going from `before` to `after` meets the relative cost rule.
    pub fn cost_converged(&self, before: f64, after: f64) -> bool {
        self.cost_relative
            .is_some_and(|t| (before - after) < t * before)
    }
}

/// An accepted step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepTaken {
    pub norm_l2: f64,
    pub norm_max: f64,
    /// The cost after it.
    pub cost: f64,
}

/// The driver's state between iterations: `λ`, which carries over (a problem whose own
/// iterations interleave other updates, like the refinement's point steps, calls
/// [`Lm::step`] itself).
#[derive(Debug, Clone)]
pub struct Lm {
    damping: Damping,
    lambda: f64,
}

impl Lm {
    /// A driver at the schedule's initial `λ`.
    pub fn new(damping: Damping) -> Lm {
        Lm {
            damping,
            lambda: damping.initial,
        }
    }

    /// The current damping factor.
    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    /// One iteration from `x` at `cost`: linearise, then solve damped until a step does not
    /// raise the cost (raising `λ` after each failure). The accepted step moves `x` and
    /// `cost`; `None` when no step within the tries does, which is a minimum to numerical
    /// precision.
    pub fn step<P: LeastSquares + ?Sized>(
        &mut self,
        problem: &P,
        x: &mut P::Params,
        cost: &mut f64,
    ) -> Option<StepTaken> {
        let normal = problem.linearise(x);
        let d = self.damping;
        for _ in 0..d.tries {
            let Some(step) = normal.solve_damped(self.lambda, &d) else {
                self.lambda *= d.singular_factor;
                continue;
            };
            let candidate = problem.retract(x, &step);
            let c = problem.cost(&candidate);
            if c.is_finite() && c <= *cost {
                *x = candidate;
                *cost = c;
                self.lambda = d.shrink(self.lambda);
                return Some(StepTaken {
                    norm_l2: step.norm_l2(),
                    norm_max: step.norm_max(),
                    cost: c,
                });
            }
            self.lambda *= d.reject_factor;
        }
        None
    }
}

/// Settings of a whole minimisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmSettings {
    pub damping: Damping,
    pub stop: Stop,
    pub max_iterations: usize,
}

/// Where a minimisation ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Minimum<X> {
    pub params: X,
    pub cost: f64,
    pub iterations: usize,
    /// A stopping rule was met, or no step lowered the cost; false when the iterations ran
    /// out.
    pub converged: bool,
}

/// Minimises `problem` from `x0`. `None` when the cost at `x0` is not finite.
pub fn minimise<P: LeastSquares + ?Sized>(
    problem: &P,
    x0: P::Params,
    settings: &LmSettings,
) -> Option<Minimum<P::Params>> {
    let mut x = x0;
    let mut cost = problem.cost(&x);
    if !cost.is_finite() {
        return None;
    }
    let mut lm = Lm::new(settings.damping);
    let mut iterations = 0;
    let mut converged = false;
    while iterations < settings.max_iterations {
        iterations += 1;
        let before = cost;
        converged = match lm.step(problem, &mut x, &mut cost) {
            Some(step) => settings.stop.met(&step, before),
            None => true,
        };
        if converged {
            break;
        }
    }
    Some(Minimum {
        params: x,
        cost,
        iterations,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::loss::Loss;
    use crate::estimate::rng::SplitMix64;
    use nalgebra::{Matrix2, Vector2, Vector3};
    use proptest::prelude::*;

    /// Rosenbrock's valley as least squares: `r = (10 (y − x²), 1 − x)`.
    struct Rosenbrock;

    impl LeastSquares for Rosenbrock {
        type Params = Vector2<f64>;
        type Normal = Normal<Matrix2<f64>, Vector2<f64>>;
        fn cost(&self, p: &Vector2<f64>) -> f64 {
            0.5 * (100.0 * (p.y - p.x * p.x).powi(2) + (1.0 - p.x).powi(2))
        }
        fn linearise(&self, p: &Vector2<f64>) -> Self::Normal {
            let r = Vector2::new(10.0 * (p.y - p.x * p.x), 1.0 - p.x);
            let j = Matrix2::new(-20.0 * p.x, 10.0, -1.0, 0.0);
            Normal {
                h: j.transpose() * j,
                g: j.transpose() * r,
            }
        }
        fn retract(&self, p: &Vector2<f64>, s: &Vector2<f64>) -> Vector2<f64> {
            p + s
        }
    }

    fn settings(max_iterations: usize) -> LmSettings {
        LmSettings {
            damping: Damping::default(),
            stop: Stop {
                step_l2: Some(1e-12),
                ..Stop::default()
            },
            max_iterations,
        }
    }

    #[test]
    fn rosenbrock_converges_to_its_minimum() {
        let m = minimise(&Rosenbrock, Vector2::new(-1.2, 1.0), &settings(200)).expect("finite");
        assert!(m.converged, "{m:?}");
        assert!((m.params - Vector2::new(1.0, 1.0)).norm() < 1e-8, "{m:?}");
        assert!(m.cost < 1e-16);
    }

    #[test]
    fn running_out_of_iterations_is_not_convergence() {
        let m = minimise(&Rosenbrock, Vector2::new(-1.2, 1.0), &settings(2)).expect("finite");
        assert_eq!(m.iterations, 2);
        assert!(!m.converged);
    }

    #[test]
    fn a_non_finite_start_has_no_minimum() {
        assert!(minimise(&Rosenbrock, Vector2::new(f64::NAN, 1.0), &settings(5)).is_none());
    }

    /// `y = a exp(b t) + c` fitted robustly to samples of which some are gross outliers.
    struct CurveFit {
        samples: Vec<(f64, f64)>,
        loss: Loss,
    }

    impl CurveFit {
        fn model(p: &Vector3<f64>, t: f64) -> (f64, Vector3<f64>) {
            let e = (p.y * t).exp();
            (p.x * e + p.z, Vector3::new(e, p.x * t * e, 1.0))
        }
    }

    impl LeastSquares for CurveFit {
        type Params = Vector3<f64>;
        type Normal = Normal<nalgebra::Matrix3<f64>, Vector3<f64>>;
        fn cost(&self, p: &Vector3<f64>) -> f64 {
            self.samples
                .iter()
                .map(|&(t, y)| 0.5 * self.loss.cost((Self::model(p, t).0 - y).abs()))
                .sum()
        }
        fn linearise(&self, p: &Vector3<f64>) -> Self::Normal {
            let mut n = Normal {
                h: nalgebra::Matrix3::zeros(),
                g: Vector3::zeros(),
            };
            for &(t, y) in &self.samples {
                let (f, j) = Self::model(p, t);
                let r = f - y;
                let w = self.loss.weight(r.abs());
                n.h += w * j * j.transpose();
                n.g += w * j * r;
            }
            n
        }
        fn retract(&self, p: &Vector3<f64>, s: &Vector3<f64>) -> Vector3<f64> {
            p + s
        }
    }

    fn curve(outliers: usize, seed: u64) -> Vec<(f64, f64)> {
        let mut rng = SplitMix64::new(seed);
        (0..60)
            .map(|k| {
                let t = k as f64 * 0.05;
                let y = 2.0 * (-0.8 * t).exp() + 0.5 + 0.002 * (rng.uniform() - 0.5);
                (
                    t,
                    if k % 7 == 3 && k / 7 < outliers {
                        y + 3.0
                    } else {
                        y
                    },
                )
            })
            .collect()
    }

    fn fit_from(samples: Vec<(f64, f64)>, loss: Loss, start: Vector3<f64>) -> Vector3<f64> {
        let problem = CurveFit { samples, loss };
        minimise(&problem, start, &settings(200))
            .expect("finite")
            .params
    }

    fn fit(samples: Vec<(f64, f64)>, loss: Loss) -> Vector3<f64> {
        fit_from(samples, loss, Vector3::new(1.0, -0.3, 0.0))
    }

    #[test]
    fn a_curve_fit_recovers_its_parameters() {
        let p = fit(curve(0, 1), Loss::Squared);
        assert!((p - Vector3::new(2.0, -0.8, 0.5)).norm() < 1e-2, "{p}");
    }

    #[test]
    fn robust_losses_down_weight_outliers() {
        let truth = Vector3::new(2.0, -0.8, 0.5);
        let plain = (fit(curve(6, 2), Loss::Squared) - truth).norm();
        let huber = (fit(curve(6, 2), Loss::Huber(0.01)) - truth).norm();
        // Cauchy's cost is not convex: started, as usual, from a convex loss's solution.
        let start = fit(curve(6, 2), Loss::Huber(0.01));
        let cauchy = (fit_from(curve(6, 2), Loss::Cauchy(0.01), start) - truth).norm();
        assert!(plain > 0.1, "{plain}");
        assert!(huber < 0.2 * plain, "{huber} vs {plain}");
        assert!(cauchy < 0.02, "{cauchy}");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        /// A rotation angle on the circle, moved by its tangent (a retraction other than a
        /// sum): fitted to noiseless bearings it is recovered from any start within a
        /// quarter turn.
        #[test]
        fn an_angle_is_recovered_on_the_circle(truth in -3.0f64..3.0, offset in -1.5f64..1.5) {
            struct Circle(Vec<Vector2<f64>>, f64);
            impl LeastSquares for Circle {
                type Params = nalgebra::UnitComplex<f64>;
                type Normal = Normal<nalgebra::Matrix1<f64>, nalgebra::Vector1<f64>>;
                fn cost(&self, r: &Self::Params) -> f64 {
                    self.0.iter().map(|p| 0.5 * (r * p - nalgebra::UnitComplex::new(self.1) * p).norm_squared()).sum()
                }
                fn linearise(&self, r: &Self::Params) -> Self::Normal {
                    let mut n = Normal { h: nalgebra::Matrix1::zeros(), g: nalgebra::Vector1::zeros() };
                    for p in &self.0 {
                        let q = r * p;
                        let e = q - nalgebra::UnitComplex::new(self.1) * p;
                        let j = Vector2::new(-q.y, q.x);
                        n.h[0] += j.dot(&j);
                        n.g[0] += j.dot(&e);
                    }
                    n
                }
                fn retract(&self, r: &Self::Params, s: &nalgebra::Vector1<f64>) -> Self::Params {
                    nalgebra::UnitComplex::new(s[0]) * r
                }
            }
            let points = vec![Vector2::new(1.0, 0.0), Vector2::new(0.3, 2.0), Vector2::new(-1.0, 0.5)];
            let problem = Circle(points, truth);
            let m = minimise(&problem, nalgebra::UnitComplex::new(truth + offset), &settings(100)).expect("finite");
            prop_assert!(m.params.angle_to(&nalgebra::UnitComplex::new(truth)).abs() < 1e-9);
        }
    }
}
