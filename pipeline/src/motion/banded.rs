//! A symmetric banded matrix and its Cholesky solve, for the global refinement's normal
//! equations: spline control points have local support, so a residual couples only control
//! points near its two times and the matrix is banded (nalgebra has no banded solver; the band
//! keeps the solve at `n b²` instead of `n³`). When a pair's track spans much of the scan the
//! band is (nearly) full, and a blocked dense Cholesky (faer's, SIMD and cache-blocked) solves
//! it several times faster than the banded one's inner products can.

// Band entries are indexed by row and column throughout; index loops read like the maths.
#![allow(clippy::needless_range_loop)]

use crate::estimate::{Damping, NormalEquations};
use nalgebra::DVector;

/// The lower band of a symmetric `n x n` matrix: entries `(i, j)` with `i - bw <= j <= i`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Banded {
    n: usize,
    bw: usize,
    /// Row `i` holds columns `i - bw ..= i` at `i * (bw + 1) + (j + bw - i)`.
    data: Vec<f64>,
}

impl Banded {
    /// A zero matrix of size `n` with half bandwidth `bw` (clamped to `n - 1`).
    pub(crate) fn zeros(n: usize, bw: usize) -> Banded {
        let bw = bw.min(n.saturating_sub(1));
        Banded {
            n,
            bw,
            data: vec![0.0; n * (bw + 1)],
        }
    }

    #[cfg(test)]
    fn bandwidth(&self) -> usize {
        self.bw
    }

    #[inline]
    fn at(&self, i: usize, j: usize) -> usize {
        i * (self.bw + 1) + (j + self.bw - i)
    }

    /// Entry `(i, j)` of the symmetric matrix (zero outside the band).
    pub(crate) fn get(&self, i: usize, j: usize) -> f64 {
        let (i, j) = if j > i { (j, i) } else { (i, j) };
        if i - j > self.bw {
            0.0
        } else {
            self.data[self.at(i, j)]
        }
    }

    /// Adds `v` to entry `(i, j)` (and so to `(j, i)`). Panics outside the band: the caller
    /// sized the band from the same coupling it adds.
    #[inline]
    pub(crate) fn add(&mut self, i: usize, j: usize, v: f64) {
        let (i, j) = if j > i { (j, i) } else { (i, j) };
        assert!(
            i - j <= self.bw,
            "({i}, {j}) outside half bandwidth {}",
            self.bw
        );
        let k = self.at(i, j);
        self.data[k] += v;
    }

    /// Adds `c` times the 6x6 block `b` at rows `6 bi..`, columns `6 bk..`, for `bi >= bk`
    /// (only the lower triangle of `b` when `bi == bk`).
    #[inline]
    pub(crate) fn add_block6(&mut self, bi: usize, bk: usize, c: f64, b: &nalgebra::Matrix6<f64>) {
        debug_assert!(bi >= bk);
        assert!(
            6 * (bi - bk) + 5 <= self.bw || bi == bk,
            "block ({bi}, {bk}) outside the band"
        );
        for r in 0..6 {
            let i = 6 * bi + r;
            let cols = if bi == bk { r + 1 } else { 6 };
            for col in 0..cols {
                let k = self.at(i, 6 * bk + col);
                self.data[k] += c * b[(r, col)];
            }
        }
    }

    /// Adds a matrix of the same size and a band no wider than this one's.
    pub(crate) fn add_band(&mut self, other: &Banded) {
        assert!(self.n == other.n && other.bw <= self.bw);
        for i in 0..self.n {
            for j in i.saturating_sub(other.bw)..=i {
                let k = self.at(i, j);
                self.data[k] += other.data[other.at(i, j)];
            }
        }
    }

    /// Element-wise sum of two matrices of the same shape.
    pub(crate) fn add_assign(&mut self, other: &Banded) {
        assert_eq!((self.n, self.bw), (other.n, other.bw));
        for (a, b) in self.data.iter_mut().zip(&other.data) {
            *a += b;
        }
    }

    /// The Cholesky factor `L` (lower, in the same band), or None when the matrix is not
    /// positive definite.
    pub(crate) fn cholesky(&self) -> Option<Banded> {
        let mut l = self.clone();
        let bw = self.bw;
        let w = bw + 1;
        for i in 0..self.n {
            let j0 = i.saturating_sub(bw);
            for j in j0..=i {
                // Columns both rows i and j hold: max(i - bw, j - bw) ..< j.
                let k0 = j0.max(j.saturating_sub(bw));
                let ri = i * w + bw - i;
                let rj = j * w + bw - j;
                let s = l.data[ri + j] - dot(&l.data[ri + k0..ri + j], &l.data[rj + k0..rj + j]);
                if i == j {
                    if !(s > 0.0 && s.is_finite()) {
                        return None;
                    }
                    l.data[ri + i] = s.sqrt();
                } else {
                    l.data[ri + j] = s / l.data[rj + j];
                }
            }
        }
        Some(l)
    }

    /// Solves `L Lᵀ x = b` with `self` a factor from [`Banded::cholesky`].
    pub(crate) fn cholesky_solve(&self, b: &[f64]) -> Vec<f64> {
        let (n, bw, w) = (self.n, self.bw, self.bw + 1);
        let mut y = b.to_vec();
        for i in 0..n {
            let ri = i * w + bw - i;
            let k0 = i.saturating_sub(bw);
            let s = y[i] - dot(&self.data[ri + k0..ri + i], &y[k0..i]);
            y[i] = s / self.data[ri + i];
        }
        for i in (0..n).rev() {
            let mut s = y[i];
            for k in (i + 1)..(i + bw + 1).min(n) {
                s -= self.data[k * w + bw - k + i] * y[k];
            }
            y[i] = s / self.data[i * w + bw - i + i];
        }
        y
    }
}

/// Banded normal equations `H δ = −g`, solving themselves for the estimator core's driver.
pub(crate) struct BandedNormal {
    pub h: Banded,
    pub g: Vec<f64>,
}

impl NormalEquations for BandedNormal {
    type Step = DVector<f64>;

    fn solve_damped(&self, lambda: f64, damping: &Damping) -> Option<DVector<f64>> {
        let diagonal = |d: usize| damping.diagonal(lambda, self.h.get(d, d));
        let x = if self.h.is_wide() {
            self.h.dense_solve(diagonal, &self.g)?
        } else {
            let mut a = self.h.clone();
            for d in 0..self.h.n {
                a.add(d, d, diagonal(d));
            }
            a.cholesky()?.cholesky_solve(&self.g)
        };
        Some(-DVector::from_vec(x))
    }
}

impl Banded {
    /// Whether a dense factorisation is the cheaper one: the banded one costs `n b² / 2`
    /// multiply-adds in scalar inner products, the dense one `n³ / 6` in blocked SIMD kernels
    /// that run several times faster.
    pub(crate) fn is_wide(&self) -> bool {
        4 * self.bw >= self.n
    }

    /// Solves `(self + diag(extra)) x = b` by a dense Cholesky factorisation; None when that
    /// matrix is not positive definite.
    pub(crate) fn dense_solve(&self, extra: impl Fn(usize) -> f64, b: &[f64]) -> Option<Vec<f64>> {
        use faer::linalg::solvers::Solve;
        let n = self.n;
        let a = faer::Mat::<f64>::from_fn(n, n, |i, j| {
            if i < j || i - j > self.bw {
                0.0
            } else if i == j {
                self.data[self.at(i, i)] + extra(i)
            } else {
                self.data[self.at(i, j)]
            }
        });
        let llt = a.llt(faer::Side::Lower).ok()?;
        let mut x = faer::Col::<f64>::from_fn(n, |i| b[i]);
        llt.solve_in_place(x.as_mat_mut());
        let x: Vec<f64> = x.iter().copied().collect();
        x.iter().all(|v| v.is_finite()).then_some(x)
    }
}

/// Dot product with eight independent partial sums: a single running sum is one long chain of
/// dependent additions, which the compiler may not reorder, and it held the factorisation of a
/// full band (thousands of unknowns) to one addition per four cycles.
#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    const LANES: usize = 8;
    let mut acc = [0.0f64; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    acc.iter().sum::<f64>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};
    use proptest::prelude::*;

    /// Uniform numbers in [-0.5, 0.5) from a seed (a linear congruential generator).
    fn uniform(seed: u64) -> impl FnMut() -> f64 {
        let mut rng = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        move || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((rng >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        #[test]
        fn solve_matches_dense_cholesky(n in 1usize..40, bw in 0usize..12, seed in 0u64..1000) {
            // A random banded SPD matrix: B Bᵀ of a banded B, plus the identity.
            let mut next = uniform(seed);
            let half = bw / 2;
            let mut b = DMatrix::<f64>::zeros(n, n);
            for i in 0..n {
                for j in i.saturating_sub(half)..=i {
                    b[(i, j)] = next();
                }
            }
            let a = &b * b.transpose() + DMatrix::<f64>::identity(n, n);
            let mut band = Banded::zeros(n, bw);
            for i in 0..n {
                for j in i.saturating_sub(band.bandwidth())..=i {
                    band.add(i, j, a[(i, j)]);
                }
            }
            for i in 0..n {
                for j in 0..n {
                    let want = if i.abs_diff(j) <= band.bandwidth() { a[(i, j)] } else { 0.0 };
                    prop_assert!((band.get(i, j) - want).abs() < 1e-12);
                }
            }
            let rhs: Vec<f64> = (0..n).map(|_| next()).collect();
            let x = band.cholesky().expect("spd").cholesky_solve(&rhs);
            let dense = a.cholesky().expect("spd").solve(&DVector::from_vec(rhs.clone()));
            for i in 0..n {
                prop_assert!((x[i] - dense[i]).abs() < 1e-9, "{} vs {}", x[i], dense[i]);
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        /// The dense path (the band nearly full) solves the damped system as nalgebra's dense
        /// Cholesky does, whatever the band.
        #[test]
        fn dense_solve_matches_dense_cholesky(n in 1usize..60, bw in 0usize..60, seed in 0u64..1000) {
            let mut next = uniform(seed);
            let mut band = Banded::zeros(n, bw);
            let bw = band.bandwidth();
            let mut b = DMatrix::<f64>::zeros(n, n);
            for i in 0..n {
                for j in i.saturating_sub(bw / 2)..=i {
                    b[(i, j)] = next();
                }
            }
            let a = &b * b.transpose();
            for i in 0..n {
                for j in i.saturating_sub(bw)..=i {
                    band.add(i, j, a[(i, j)]);
                }
            }
            let extra: Vec<f64> = (0..n).map(|_| 0.5 + next()).collect();
            let rhs: Vec<f64> = (0..n).map(|_| next()).collect();
            let x = band.dense_solve(|d| extra[d], &rhs).expect("spd");
            let damped = &a + DMatrix::from_diagonal(&DVector::from_vec(extra.clone()));
            let want = damped.cholesky().expect("spd").solve(&DVector::from_vec(rhs.clone()));
            for i in 0..n {
                prop_assert!((x[i] - want[i]).abs() < 1e-9 * (1.0 + want[i].abs()), "{} vs {}", x[i], want[i]);
            }
            // And the banded path agrees with it.
            let mut damped_band = band.clone();
            for d in 0..n {
                damped_band.add(d, d, extra[d]);
            }
            let banded = damped_band.cholesky().expect("spd").cholesky_solve(&rhs);
            for i in 0..n {
                prop_assert!((x[i] - banded[i]).abs() < 1e-9 * (1.0 + banded[i].abs()));
            }
        }
    }

    /// Both factorisations refuse an indefinite matrix.
    #[test]
    fn indefinite_is_none() {
        let mut a = Banded::zeros(3, 1);
        a.add(0, 0, 1.0);
        a.add(1, 0, 2.0);
        a.add(1, 1, 1.0);
        a.add(2, 2, 1.0);
        assert!(a.cholesky().is_none());
        assert!(a.dense_solve(|_| 0.0, &[1.0, 1.0, 1.0]).is_none());
    }
}
