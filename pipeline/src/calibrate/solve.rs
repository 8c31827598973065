//! The extrinsic from 2D–3D correspondences: RANSAC on the rotation alone (the baseline is
//! small against the scene's depth), then robust (Huber) Levenberg–Marquardt over the 6
//! parameters on the spherical projection error of the paper's Eq. 2,
//! `Σ ρ(‖b_i − Proj(R p_i + T)‖)`, with the estimate's covariance from the final normal
//! equations. Written here (about 200 lines) rather than taken from a solver crate because
//! those pin an older nalgebra (CRATES.md) and we need the covariance too.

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

/// Small deterministic generator for RANSAC samples (splitmix64).
struct Rng(u64);
impl Rng {
    fn below(&mut self, n: usize) -> usize {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) % n as u64) as usize
    }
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
    let cos_t = threshold_rad.cos();
    let inliers_of = |r: &UnitQuaternion<f64>| -> Vec<usize> {
        dirs.iter()
            .enumerate()
            .filter(|(_, (a, b))| (r * a).dot(b) >= cos_t)
            .map(|(k, _)| k)
            .collect()
    };
    let mut rng = Rng(0x5EED_CA11_B4A7_0001 ^ corr.len() as u64);
    let mut best: Option<(UnitQuaternion<f64>, Vec<usize>)> = None;
    for _ in 0..iterations {
        let i = rng.below(dirs.len());
        let j = rng.below(dirs.len());
        // Two distinct, well separated directions.
        if i == j || dirs[i].0.dot(&dirs[j].0) > 0.98 {
            continue;
        }
        let Some(r) = rotation_from_bearings(&[dirs[i], dirs[j]]) else {
            continue;
        };
        let inl = inliers_of(&r);
        if best.as_ref().is_none_or(|b| inl.len() > b.1.len()) {
            best = Some((r, inl));
        }
    }
    let (r, inl) = best?;
    // Refit on all inliers, then take its inliers.
    let pairs: Vec<_> = inl.iter().map(|&k| dirs[k]).collect();
    let r = rotation_from_bearings(&pairs).unwrap_or(r);
    let inl = inliers_of(&r);
    Some((r, inl))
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
    if e <= delta { 1.0 } else { delta / e }
}

fn cost(t: &Isometry3<f64>, corr: &[Correspondence], delta: f64) -> f64 {
    corr.iter()
        .map(|c| match residual(t, c) {
            Some((r, _)) => {
                let e = r.norm();
                if e <= delta {
                    e * e
                } else {
                    2.0 * delta * e - delta * delta
                }
            }
            None => 2.0 * delta * std::f64::consts::PI,
        })
        .sum()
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
    let mut t = *initial;
    let mut c0 = cost(&t, corr, delta);
    let mut lambda = 1e-3;
    let mut iterations = 0;
    for _ in 0..options.max_iterations {
        iterations += 1;
        let (h, g) = normal_equations(&t, corr, delta);
        let mut improved = false;
        for _ in 0..10 {
            let mut hd = h;
            for k in 0..6 {
                hd[(k, k)] += lambda * h[(k, k)].max(1e-12);
            }
            let Some(step) = hd.cholesky().map(|ch| ch.solve(&(-g))) else {
                lambda *= 10.0;
                continue;
            };
            let cand = apply_increment(&t, &[step[0], step[1], step[2], step[3], step[4], step[5]]);
            let c1 = cost(&cand, corr, delta);
            if c1 <= c0 {
                t = cand;
                let small = step.norm() < 1e-10;
                c0 = c1;
                lambda = (lambda * 0.3).max(1e-9);
                improved = !small;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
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
        let mut rng = Rng(7);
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
