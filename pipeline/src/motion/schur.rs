//! The refinement's joint normal equations over the trajectory and every pair's point, solved
//! with the points eliminated (the Schur complement): a point is a 3-vector coupled only to
//! the control points its pair's observations touch, so its damped 3x3 block is inverted on
//! its own and its rank-3 update subtracted from the trajectory's banded matrix — within the
//! band the pair's couplings already occupy — which leaves a system in the trajectory alone;
//! each point's step then follows from the trajectory's.

use super::banded::{BandRows, BandedNormal, dot};
use crate::estimate::{Damping, NormalEquations, Step};
use nalgebra::{DVector, Matrix3, Vector3};
use rayon::prelude::*;

/// One pair's point in the joint normal equations.
pub(crate) struct PointBlock {
    /// The pair ([`super::Problem::anchors`]).
    pub pair: usize,
    /// The trajectory's first unknown the point couples to.
    pub first: usize,
    /// `Σ w Jᵀ_c J_y` over the trajectory's unknowns `first..first + n`, stored by the point's
    /// coordinate (`n` entries for x, then y, then z): the rank-3 update of a row of the
    /// matrix is then three sweeps over contiguous entries.
    pub coupling: Vec<f64>,
    /// The point's own block `Σ w Jᵀ_y J_y` and gradient `Σ w Jᵀ_y e` (its prior included).
    pub h: Matrix3<f64>,
    pub g: Vector3<f64>,
}

impl PointBlock {
    /// How many of the trajectory's unknowns the point couples to.
    fn len(&self) -> usize {
        self.coupling.len() / 3
    }

    /// The coupling's three rows, by the point's coordinate.
    fn rows(&self) -> (&[f64], &[f64], &[f64]) {
        let n = self.len();
        let (x, yz) = self.coupling.split_at(n);
        let (y, z) = yz.split_at(n);
        (x, y, z)
    }
}

/// Normal equations `[A B; Bᵀ C] [δc; δy] = −[g_c; g_y]` of the trajectory `c` and the points
/// `y` (`C` block diagonal, one 3x3 per point).
pub(crate) struct SchurNormal {
    pub trajectory: BandedNormal,
    pub points: Vec<PointBlock>,
}

/// A joint step: the spline's coefficients, and every point block's point as (pair, step).
pub(crate) struct JointStep {
    pub trajectory: DVector<f64>,
    pub points: Vec<(usize, Vector3<f64>)>,
}

impl Step for JointStep {
    fn norm_l2(&self) -> f64 {
        let points: f64 = self.points.iter().map(|p| p.1.norm_squared()).sum();
        (self.trajectory.norm_squared() + points).sqrt()
    }

    fn norm_max(&self) -> f64 {
        self.points
            .iter()
            .map(|p| p.1.amax())
            .fold(self.trajectory.amax(), f64::max)
    }
}

impl NormalEquations for SchurNormal {
    type Step = JointStep;

    /// Marquardt's damping on the whole joint diagonal: each point's damped block is inverted,
    /// the reduced system `(A_λ − B C_λ⁻¹ Bᵀ) δc = −(g_c − B C_λ⁻¹ g_y)` solved, then
    /// `δy = −C_λ⁻¹ (g_y + Bᵀ δc)`.
    fn solve_damped(&self, lambda: f64, damping: &Damping) -> Option<JointStep> {
        let inverses = self
            .points
            .par_iter()
            .map(|p| {
                let mut c = p.h;
                for d in 0..3 {
                    c[(d, d)] += damping.diagonal(lambda, p.h[(d, d)]);
                }
                Some(c.cholesky()?.inverse())
            })
            .collect::<Option<Vec<Matrix3<f64>>>>()?;
        let (reduced, rhs) = self.reduce(&inverses);
        let a = &self.trajectory.h;
        let x = reduced.solve_shifted(|d| damping.diagonal(lambda, a.get(d, d)), &rhs)?;
        // x = −δc.
        let points = self
            .points
            .par_iter()
            .zip(&inverses)
            .map(|(p, inv)| {
                let xs = &x[p.first..p.first + p.len()];
                let (bx, by, bz) = p.rows();
                let bt_x = Vector3::new(dot(bx, xs), dot(by, xs), dot(bz, xs));
                (p.pair, -(inv * (p.g - bt_x)))
            })
            .collect();
        Some(JointStep {
            trajectory: -DVector::from_vec(x),
            points,
        })
    }
}

impl SchurNormal {
    /// The reduced matrix `A − Σ B C⁻¹ Bᵀ` and right-hand side `g_c − Σ B C⁻¹ g_y` for the
    /// points' (damped) inverse blocks. The rows are split into parts of about equal work,
    /// one thread each, every part taking every point's update of its own rows in the points'
    /// order: the result does not depend on the number of threads.
    fn reduce(&self, inverses: &[Matrix3<f64>]) -> (super::banded::Banded, Vec<f64>) {
        let mut reduced = self.trajectory.h.clone();
        let mut rhs = self.trajectory.g.clone();
        let n = reduced.size();
        // Row i of a point's update has i − first + 1 entries.
        let mut work = vec![0usize; n];
        for p in &self.points {
            for (i, w) in work[p.first..p.first + p.len()].iter_mut().enumerate() {
                *w += i + 1;
            }
        }
        let parts = 4 * rayon::current_num_threads().max(1);
        let total: usize = work.iter().sum();
        let mut starts = Vec::with_capacity(parts);
        let mut sum = 0;
        for (i, w) in work.iter().enumerate() {
            if starts.len() + 1 < parts
                && sum * parts >= total * (starts.len() + 1)
                && i > starts.last().copied().unwrap_or(0)
            {
                starts.push(i);
            }
            sum += w;
        }
        let mut rhs_parts = Vec::with_capacity(starts.len() + 1);
        let mut rest = rhs.as_mut_slice();
        let mut start = 0;
        for &next in &starts {
            let (head, tail) = rest.split_at_mut(next - start);
            rhs_parts.push(head);
            rest = tail;
            start = next;
        }
        rhs_parts.push(rest);
        reduced
            .split_rows(&starts)
            .into_par_iter()
            .zip(rhs_parts)
            .for_each(|(mut rows, rhs)| {
                let range = rows.rows();
                for (p, inv) in self.points.iter().zip(inverses) {
                    subtract_point(&mut rows, rhs, range.start, p, inv);
                }
            });
        (reduced, rhs)
    }
}

/// Subtracts point `p`'s rank-3 update `B C⁻¹ Bᵀ` (and `B C⁻¹ g_y` from `rhs`, which holds
/// rows `start..`) from the rows `rows` holds.
fn subtract_point(
    rows: &mut BandRows,
    rhs: &mut [f64],
    start: usize,
    p: &PointBlock,
    inv: &Matrix3<f64>,
) {
    let range = rows.rows();
    let (lo, hi) = (range.start.max(p.first), range.end.min(p.first + p.len()));
    let (bx, by, bz) = p.rows();
    for gi in lo..hi {
        let i = gi - p.first;
        // Row i of B C⁻¹ (C⁻¹ is symmetric).
        let m = inv * Vector3::new(bx[i], by[i], bz[i]);
        let row = rows.row_mut(gi, p.first);
        for (((r, x), y), z) in row.iter_mut().zip(&bx[..=i]).zip(&by[..=i]).zip(&bz[..=i]) {
            *r -= m.x * x + m.y * y + m.z * z;
        }
        rhs[gi - start] -= m.dot(&p.g);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::banded::Banded;
    use nalgebra::DMatrix;
    use proptest::prelude::*;

    /// Uniform numbers in [-0.5, 0.5) from a seed (a linear congruential generator).
    fn uniform(seed: u64) -> impl FnMut() -> f64 {
        let mut rng = seed.wrapping_add(1442695040888963407);
        move || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((rng >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        /// The reduced solve and back-substitution give the step of the whole joint system,
        /// damped alike, solved densely; on any number of threads.
        #[test]
        fn the_schur_solve_is_the_joint_solve(
            n in 1usize..50,
            points in 0usize..12,
            lambda in 0.0f64..1.0,
            seed in 0u64..1000,
        ) {
            let mut next = uniform(seed);
            // Each point couples to a random window of the trajectory; the joint matrix is
            // Jᵀ J of random rows (so positive semi-definite) plus a little on the diagonal.
            let mut windows = Vec::new();
            for _ in 0..points {
                let first = ((next() + 0.5) * n as f64) as usize % n;
                let len = 1 + ((next() + 0.5) * (n - first) as f64) as usize % (n - first);
                windows.push((first, len));
            }
            let p = n + 3 * points;
            let mut joint = DMatrix::<f64>::identity(p, p) * 0.1;
            for (k, &(first, len)) in windows.iter().enumerate() {
                for _ in 0..4 {
                    let mut row = DMatrix::<f64>::zeros(1, p);
                    for j in first..first + len {
                        row[j] = next();
                    }
                    for t in 0..3 {
                        row[n + 3 * k + t] = next();
                    }
                    joint += row.transpose() * &row;
                }
            }
            let bw = windows.iter().map(|w| w.1 - 1).max().unwrap_or(0);
            let mut h = Banded::zeros(n, bw);
            for i in 0..n {
                for j in i.saturating_sub(bw)..=i {
                    h.add(i, j, joint[(i, j)]);
                }
            }
            let g: Vec<f64> = (0..p).map(|_| next()).collect();
            let blocks: Vec<PointBlock> = windows
                .iter()
                .enumerate()
                .map(|(k, &(first, len))| {
                    let y = n + 3 * k;
                    let mut coupling = Vec::new();
                    for t in 0..3 {
                        coupling.extend((first..first + len).map(|j| joint[(y + t, j)]));
                    }
                    PointBlock {
                        pair: k,
                        first,
                        coupling,
                        h: joint.fixed_view::<3, 3>(y, y).into_owned(),
                        g: Vector3::new(g[y], g[y + 1], g[y + 2]),
                    }
                })
                .collect();
            let normal = SchurNormal {
                trajectory: BandedNormal { h, g: g[..n].to_vec() },
                points: blocks,
            };
            let damping = Damping::default();
            let mut damped = joint.clone();
            for d in 0..p {
                damped[(d, d)] += damping.diagonal(lambda, joint[(d, d)]);
            }
            let want = -damped.cholesky().expect("spd").solve(&DVector::from_vec(g.clone()));
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
                let step = pool.install(|| normal.solve_damped(lambda, &damping)).expect("spd");
                let scale = 1.0 + want.amax();
                for i in 0..n {
                    prop_assert!((step.trajectory[i] - want[i]).abs() < 1e-9 * scale,
                        "c[{i}] {} vs {}", step.trajectory[i], want[i]);
                }
                for (k, (pair, y)) in step.points.iter().enumerate() {
                    prop_assert_eq!(*pair, k);
                    for t in 0..3 {
                        let w = want[n + 3 * k + t];
                        prop_assert!((y[t] - w).abs() < 1e-9 * scale, "y[{k}][{t}] {} vs {w}", y[t]);
                    }
                }
            }
        }
    }
}
