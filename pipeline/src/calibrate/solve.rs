//! The extrinsic from 2D–3D correspondences: RANSAC on the rotation alone (the baseline is
//! small against the scene's depth), then robust (Huber) Levenberg–Marquardt over the 6
//! parameters on the spherical projection error of the paper's Eq. 2,
//! `Σ ρ(‖b_i − Proj(R p_i + T)‖)`, with the estimate's covariance from the final normal
//! equations. Written here (about 200 lines) rather than taken from a solver crate because
//! those pin an older nalgebra (CRATES.md) and we need the covariance too.

use crate::estimate::{
    Damping, Estimator, LeastSquares, LmSettings, Normal, RansacSettings, Refit, Shrink, Stop,
    Stream, huber, minimise, ransac,
};
use crate::geometry::apply_increment;
use nalgebra::{
    Isometry3, Matrix2x6, Matrix3, Matrix6, Rotation3, UnitQuaternion, Vector2, Vector3, Vector6,
};

/// One 2D–3D pair: a laser point in L and the unit bearing in C where the camera sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    pub point_l: Vector3<f64>,
    pub bearing_c: Vector3<f64>,
}

/// The bearing error of a pair under an extrinsic, radians (Eq. 2's term before ρ).
pub fn angular_error(t_cs: &Isometry3<f64>, c: &Correspondence) -> f64 {
    let q = t_cs * nalgebra::Point3::from(c.point_l);
    let n = q.coords.norm();
    if n <= 0.0 {
        return std::f64::consts::PI;
    }
    (q.coords / n).dot(&c.bearing_c).clamp(-1.0, 1.0).acos()
}

/// The rotation best aligning bearing pairs `a_k → b_k` (Kabsch on unit vectors).
pub fn rotation_from_bearings(
    pairs: &[(Vector3<f64>, Vector3<f64>)],
) -> Option<UnitQuaternion<f64>> {
    let mut h = Matrix3::zeros();
    for (a, b) in pairs {
        h += b * a.transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * vt;
    Some(UnitQuaternion::from_rotation_matrix(
        &Rotation3::from_matrix_unchecked(r),
    ))
}

/// The best rotation by 2-point RANSAC over the laser bearings `p/|p|` against the camera's,
/// and its inliers (angle ≤ `threshold_rad`). Deterministic for a given input.
pub fn ransac_rotation(
    corr: &[Correspondence],
    threshold_rad: f64,
    iterations: usize,
) -> Option<(UnitQuaternion<f64>, Vec<usize>)> {
    if corr.len() < 3 {
        return None;
    }
    let dirs: Vec<(Vector3<f64>, Vector3<f64>)> = corr
        .iter()
        .map(|c| (c.point_l.normalize(), c.bearing_c))
        .collect();
    let settings = RansacSettings {
        // `1 − cos` of the angle, exact beside `cos θ ≥ cos t` for thresholds below 60°.
        threshold: 1.0 - threshold_rad.cos(),
        max_hypotheses: u32::try_from(iterations).unwrap_or(u32::MAX),
        confidence: 1.0,
        min_inliers: 0,
        seed: 0x5EED_CA11_B4A7_0001 ^ corr.len() as u64,
        stream: Stream::Sequential,
        refit: Refit::Once,
    };
    let c = ransac(&RotationFromBearings(&dirs), &settings)?;
    Some((c.model, c.inliers))
}

/// The 2-point minimal solver of [`ransac_rotation`] over pairs of laser and camera bearings.
struct RotationFromBearings<'a>(&'a [(Vector3<f64>, Vector3<f64>)]);

impl Estimator for RotationFromBearings<'_> {
    type Model = UnitQuaternion<f64>;
    const SAMPLE_SIZE: usize = 2;

    fn len(&self) -> usize {
        self.0.len()
    }

    /// Two well separated directions.
    fn admissible(&self, s: &[usize]) -> bool {
        let close = self.0[s[0]].0.dot(&self.0[s[1]].0) > 0.98;
        !close
    }

    fn fit(&self, s: &[usize]) -> Option<UnitQuaternion<f64>> {
        rotation_from_bearings(&[self.0[s[0]], self.0[s[1]]])
    }

    fn residual(&self, r: &UnitQuaternion<f64>, i: usize) -> f64 {
        let (a, b) = &self.0[i];
        1.0 - (r * a).dot(b)
    }

    fn refit(&self, inliers: &[usize]) -> Option<UnitQuaternion<f64>> {
        let pairs: Vec<_> = inliers.iter().map(|&k| self.0[k]).collect();
        rotation_from_bearings(&pairs)
    }
}

/// Settings of the robust solve.
#[derive(Debug, Clone, Copy)]
pub struct LmOptions {
    pub max_iterations: usize,
    /// Huber threshold on the angular error, radians.
    pub huber_rad: f64,
}

/// The result of a robust solve.
#[derive(Debug, Clone)]
pub struct Solution {
    pub extrinsic_camera_scanner: Isometry3<f64>,
    /// 6x6 covariance of the increment `[ω, v]` (rad², m²), scaled by the residuals' variance.
    pub covariance: Matrix6<f64>,
    /// Per-pair angular errors at the solution, radians.
    pub residuals_rad: Vec<f64>,
    /// Ratio of the largest to the smallest eigenvalue of the (unit-scaled) information matrix.
    pub condition: f64,
    pub iterations: usize,
}

impl Solution {
    /// 1σ of the rotation (largest axis), degrees.
    pub fn sigma_rotation_deg(&self) -> f64 {
        max_axis_sigma(&self.covariance, 0).to_degrees()
    }

    /// 1σ of the translation (largest axis), metres.
    pub fn sigma_translation_m(&self) -> f64 {
        max_axis_sigma(&self.covariance, 3)
    }
}

fn max_axis_sigma(cov: &Matrix6<f64>, start: usize) -> f64 {
    let block = cov.fixed_view::<3, 3>(start, start).into_owned();
    let e = block.symmetric_eigenvalues();
    e.iter().copied().fold(0.0f64, f64::max).max(0.0).sqrt()
}

/// Residual 2-vector (tangent-plane components of the predicted bearing around the observed
/// one, ≈ the angle in radians) and its Jacobian by the increment `[ω, v]`.
fn residual(t: &Isometry3<f64>, c: &Correspondence) -> Option<(Vector2<f64>, Matrix2x6<f64>)> {
    let rp = t.rotation * c.point_l;
    let q = rp + t.translation.vector;
    let n = q.norm();
    if n <= 1e-9 || q.dot(&c.bearing_c) <= 0.0 {
        return None;
    }
    let b = q / n;
    let obs = c.bearing_c;
    let helper = if obs.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = obs.cross(&helper).normalize();
    let e2 = obs.cross(&e1);
    let r = Vector2::new(e1.dot(&b), e2.dot(&b));
    // db/dq = (I − b bᵀ)/|q|; dq/dω = −[Rp]×; dq/dv = I.
    let proj = (Matrix3::identity() - b * b.transpose()) / n;
    let dq_dw = -rp.cross_matrix();
    let mut j = Matrix2x6::zeros();
    for (row, e) in [e1, e2].iter().enumerate() {
        let g = proj.transpose() * e; // ∂r/∂q
        let gw = dq_dw.transpose() * g;
        for k in 0..3 {
            j[(row, k)] = gw[k];
            j[(row, 3 + k)] = g[k];
        }
    }
    Some((r, j))
}

fn huber_weight(e: f64, delta: f64) -> f64 {
    huber(e, delta).0
}

fn cost(t: &Isometry3<f64>, corr: &[Correspondence], delta: f64) -> f64 {
    corr.iter()
        .map(|c| match residual(t, c) {
            Some((r, _)) => huber(r.norm(), delta).1,
            None => 2.0 * delta * std::f64::consts::PI,
        })
        .sum()
}

/// Eq. 2 under Huber ρ as a problem for the estimator core's driver.
struct Eq2<'a> {
    corr: &'a [Correspondence],
    delta: f64,
}

impl LeastSquares for Eq2<'_> {
    type Params = Isometry3<f64>;
    type Normal = Normal<Matrix6<f64>, Vector6<f64>>;

    fn cost(&self, t: &Isometry3<f64>) -> f64 {
        cost(t, self.corr, self.delta)
    }

    fn linearise(&self, t: &Isometry3<f64>) -> Self::Normal {
        let (h, g) = normal_equations(t, self.corr, self.delta);
        Normal { h, g }
    }

    fn retract(&self, t: &Isometry3<f64>, step: &Vector6<f64>) -> Isometry3<f64> {
        apply_increment(t, &[step[0], step[1], step[2], step[3], step[4], step[5]])
    }
}

/// Minimises Eq. 2 with Huber ρ from `initial`. None if there are fewer than 4 pairs or the
/// normal equations are singular.
pub fn solve_lm(
    initial: &Isometry3<f64>,
    corr: &[Correspondence],
    options: &LmOptions,
) -> Option<Solution> {
    if corr.len() < 4 {
        return None;
    }
    let delta = options.huber_rad;
    let settings = LmSettings {
        damping: Damping {
            initial: 1e-3,
            diagonal_floor: 1e-12,
            diagonal_add: 0.0,
            tries: 10,
            singular_factor: 10.0,
            reject_factor: 10.0,
            accept: Shrink::Multiply(0.3),
            min_lambda: 1e-9,
        },
        stop: Stop {
            step_l2: Some(1e-10),
            ..Stop::default()
        },
        max_iterations: options.max_iterations,
    };
    // A start whose cost is not finite takes no step (one iteration tried, as ever).
    let (t, iterations) = minimise(&Eq2 { corr, delta }, *initial, &settings)
        .map_or((*initial, options.max_iterations.min(1)), |m| {
            (m.params, m.iterations)
        });
    let (h, _) = normal_equations(&t, corr, delta);
    let residuals_rad: Vec<f64> = corr.iter().map(|c| angular_error(&t, c)).collect();
    let dof = (2 * corr.len()).saturating_sub(6).max(1) as f64;
    let weighted: f64 = corr
        .iter()
        .filter_map(|c| residual(&t, c))
        .map(|(r, _)| {
            let e = r.norm();
            huber_weight(e, delta) * e * e
        })
        .sum();
    let sigma2 = weighted / dof;
    let inv = h.try_inverse()?;
    let covariance = inv * sigma2;
    // Condition of the information matrix with rotation in radians and translation scaled by
    // the median point distance (so both act on bearings alike).
    let mut dist: Vec<f64> = corr.iter().map(|c| c.point_l.norm()).collect();
    dist.sort_by(f64::total_cmp);
    let scale = dist[dist.len() / 2].max(1e-3);
    let mut hs = h;
    for a in 0..6 {
        for b in 0..6 {
            let sa = if a < 3 { 1.0 } else { scale };
            let sb = if b < 3 { 1.0 } else { scale };
            hs[(a, b)] *= sa * sb;
        }
    }
    let e = hs.symmetric_eigenvalues();
    let (lo, hi) = e.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &v| {
        (lo.min(v), hi.max(v))
    });
    let condition = if lo > 0.0 { hi / lo } else { f64::INFINITY };
    Some(Solution {
        extrinsic_camera_scanner: t,
        covariance,
        residuals_rad,
        condition,
        iterations,
    })
}

fn normal_equations(
    t: &Isometry3<f64>,
    corr: &[Correspondence],
    delta: f64,
) -> (Matrix6<f64>, Vector6<f64>) {
    let mut h = Matrix6::zeros();
    let mut g = Vector6::zeros();
    for c in corr {
        if let Some((r, j)) = residual(t, c) {
            let w = huber_weight(r.norm(), delta);
            h += j.transpose() * j * w;
            g += j.transpose() * r * w;
        }
    }
    (h, g)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn truth() -> Isometry3<f64> {
        apply_increment(
            &Isometry3::identity(),
            &[0.02, -0.03, 0.08, 0.1, -0.3, 0.05],
        )
    }

    fn synthetic(n: usize, outliers: usize) -> Vec<Correspondence> {
        let t = truth();
        let mut rng = crate::estimate::SplitMix64::new(7);
        (0..n)
            .map(|k| {
                let az = rng.below(3600) as f64 * 0.1f64.to_radians();
                let el = (rng.below(1200) as f64 * 0.1 - 60.0).to_radians();
                let r = 3.0 + rng.below(200) as f64 * 0.1;
                let p = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * r;
                let mut b = (t * nalgebra::Point3::from(p)).coords.normalize();
                if k < outliers {
                    b = (b + Vector3::new(0.3, -0.2, 0.1)).normalize();
                }
                Correspondence {
                    point_l: p,
                    bearing_c: b,
                }
            })
            .collect()
    }

    #[test]
    fn recovers_the_extrinsic_despite_outliers() {
        let corr = synthetic(300, 60);
        let (r, inl) = ransac_rotation(&corr, 6f64.to_radians(), 500).expect("ransac");
        assert!(inl.len() >= 200, "{}", inl.len());
        assert!(r.angle_to(&truth().rotation) < 3f64.to_radians());
        let init = Isometry3::from_parts(Default::default(), r);
        // The rotation's inliers, then Huber LM.
        let inliers: Vec<Correspondence> = inl.iter().map(|&k| corr[k]).collect();
        let sol = solve_lm(
            &init,
            &inliers,
            &LmOptions {
                max_iterations: 50,
                huber_rad: 0.002,
            },
        )
        .expect("lm");
        // Gate what the first solve leaves far off, solve again: exact on the true pairs.
        let kept: Vec<Correspondence> = inliers
            .iter()
            .zip(&sol.residuals_rad)
            .filter(|(_, r)| **r < 0.01)
            .map(|(c, _)| *c)
            .collect();
        let opts = LmOptions {
            max_iterations: 50,
            huber_rad: 0.002,
        };
        let sol = solve_lm(&sol.extrinsic_camera_scanner, &kept, &opts).expect("lm");
        let e = sol.extrinsic_camera_scanner;
        assert!(e.rotation.angle_to(&truth().rotation) < 1e-6);
        assert!((e.translation.vector - truth().translation.vector).norm() < 1e-5);
        assert!(sol.condition.is_finite());
    }

    proptest! {
        #[test]
        fn jacobian_matches_finite_differences(a in -0.1f64..0.1, b in -0.1f64..0.1, x in 1.0f64..10.0) {
            let t = truth();
            let c = Correspondence { point_l: Vector3::new(x, a * 10.0, 1.0 + b),
                bearing_c: (t * nalgebra::Point3::new(x, a * 10.0 + 0.01, 1.0 + b)).coords.normalize() };
            let (r0, j) = residual(&t, &c).expect("front");
            for k in 0..6 {
                let mut d = [0.0; 6];
                d[k] = 1e-6;
                let (r1, _) = residual(&apply_increment(&t, &d), &c).expect("front");
                let num = (r1 - r0) / 1e-6;
                prop_assert!((num[0] - j[(0, k)]).abs() < 1e-4 && (num[1] - j[(1, k)]).abs() < 1e-4);
            }
        }
    }
}
