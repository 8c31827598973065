//! A continuous-time trajectory: a uniform cubic B-spline of a 6-vector `[φ, p]` per control
//! point, the pose at time t being `R = exp(φ(t))`, `t = p(t)`. Rotation-vector splines are
//! smooth and linear in their coefficients; they are valid while rotations stay well below
//! 180° of the reference, which holds for a swaying rig expressed in its own start frame.

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3, Vector6,
};

/// Uniform cubic B-spline of poses.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseSpline {
    /// Time of the first segment's start.
    pub t0: f64,
    /// Knot spacing in seconds.
    pub dt: f64,
    /// Control points `[φx, φy, φz, px, py, pz]`.
    pub coeffs: Vec<Vector6<f64>>,
    /// A fixed transform applied on the left of every pose (identity unless re-based).
    pub left: Isometry3<f64>,
}

/// Uniform cubic B-spline basis at fraction `f` of a segment.
pub(crate) fn basis(f: f64) -> [f64; 4] {
    let f2 = f * f;
    let f3 = f2 * f;
    [
        (1.0 - f).powi(3) / 6.0,
        (3.0 * f3 - 6.0 * f2 + 4.0) / 6.0,
        (-3.0 * f3 + 3.0 * f2 + 3.0 * f + 1.0) / 6.0,
        f3 / 6.0,
    ]
}

/// The left Jacobian of SO(3): `exp(φ + δ) ≈ exp(J_l(φ) δ) exp(φ)`.
pub(crate) fn left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let k = super::skew(phi);
    if theta < 1e-6 {
        return Matrix3::identity() + 0.5 * k + k * k / 6.0;
    }
    let t2 = theta * theta;
    Matrix3::identity()
        + (1.0 - theta.cos()) / t2 * k
        + (theta - theta.sin()) / (t2 * theta) * k * k
}

impl PoseSpline {
    /// Number of control points needed to cover `[t0, t1]` with spacing `dt`.
    pub fn control_count(t0: f64, t1: f64, dt: f64) -> usize {
        ((t1 - t0) / dt).floor().max(0.0) as usize + 4
    }

    /// Segment index and basis weights at time t (clamped to the covered span).
    pub(crate) fn locate(&self, t: f64) -> (usize, [f64; 4]) {
        let segments = self.coeffs.len().saturating_sub(3).max(1);
        let u = ((t - self.t0) / self.dt).max(0.0);
        let s = (u.floor() as usize).min(segments - 1);
        let f = (u - s as f64).clamp(0.0, 1.0);
        (s, basis(f))
    }

    /// The 6-vector `[φ, p]` at time t.
    pub(crate) fn value(&self, t: f64) -> (usize, [f64; 4], Vector6<f64>) {
        let (s, w) = self.locate(t);
        let mut v = Vector6::zeros();
        for (l, wl) in w.iter().enumerate() {
            v += *wl * self.coeffs[s + l];
        }
        (s, w, v)
    }

    /// The spline's own pose (without `left`) from a 6-vector.
    pub(crate) fn pose_of_value(v: &Vector6<f64>) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(v[3], v[4], v[5]),
            UnitQuaternion::from_scaled_axis(Vector3::new(v[0], v[1], v[2])),
        )
    }

    /// The pose at time t.
    pub fn pose(&self, t: f64) -> Isometry3<f64> {
        self.left * Self::pose_of_value(&self.value(t).2)
    }

    /// The same trajectory with `left` applied on the left of every pose.
    pub fn rebased(&self, left: &Isometry3<f64>) -> PoseSpline {
        PoseSpline {
            left: left * self.left,
            ..self.clone()
        }
    }

    /// Least-squares fit to timed poses, with a light penalty on second differences of the
    /// control points so that spans without samples stay smooth. Rotation vectors are taken
    /// continuous along the samples.
    pub fn fit(
        t0: f64,
        t1: f64,
        dt: f64,
        samples: &[(f64, Isometry3<f64>)],
        smoothing: f64,
    ) -> PoseSpline {
        let m = Self::control_count(t0, t1, dt);
        let mut spline = PoseSpline {
            t0,
            dt,
            coeffs: vec![Vector6::zeros(); m],
            left: Isometry3::identity(),
        };
        let mut a = DMatrix::<f64>::zeros(m, m);
        let mut b = DMatrix::<f64>::zeros(m, 6);
        for (t, pose) in samples {
            let (s, w) = spline.locate(*t);
            let phi = pose.rotation.scaled_axis();
            let y = [
                phi.x,
                phi.y,
                phi.z,
                pose.translation.x,
                pose.translation.y,
                pose.translation.z,
            ];
            for l in 0..4 {
                for k in 0..4 {
                    a[(s + l, s + k)] += w[l] * w[k];
                }
                for (d, yd) in y.iter().enumerate() {
                    b[(s + l, d)] += w[l] * yd;
                }
            }
        }
        let lam = smoothing.max(1e-9);
        for j in 1..m.saturating_sub(1) {
            let idx = [j - 1, j, j + 1];
            let c = [1.0, -2.0, 1.0];
            for (x, cx) in idx.iter().zip(c) {
                for (y, cy) in idx.iter().zip(c) {
                    a[(*x, *y)] += lam * cx * cy;
                }
            }
        }
        if let Some(chol) = a.cholesky() {
            let sol = chol.solve(&b);
            for (j, c) in spline.coeffs.iter_mut().enumerate() {
                *c = Vector6::from_iterator((0..6).map(|d| sol[(j, d)]));
            }
        }
        spline
    }

    /// Adds a coefficient increment.
    pub(crate) fn add(&self, delta: &DVector<f64>) -> PoseSpline {
        let mut out = self.clone();
        for (j, c) in out.coeffs.iter_mut().enumerate() {
            for d in 0..6 {
                c[d] += delta[6 * j + d];
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn basis_is_a_partition_of_unity() {
        for k in 0..=10 {
            let w = basis(k as f64 / 10.0);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }

    proptest! {
        #[test]
        fn left_jacobian_matches_finite_differences(x in -1.0f64..1.0, y in -1.0f64..1.0, z in -1.0f64..1.0,
                                                     dx in -1.0f64..1.0, dy in -1.0f64..1.0) {
            let phi = Vector3::new(x, y, z);
            let delta = Vector3::new(dx, dy, 0.3) * 1e-6;
            let a = UnitQuaternion::from_scaled_axis(phi + delta);
            let b = UnitQuaternion::from_scaled_axis(left_jacobian(&phi) * delta)
                * UnitQuaternion::from_scaled_axis(phi);
            prop_assert!(a.angle_to(&b) < 1e-11);
        }
    }

    #[test]
    fn fit_reproduces_a_smooth_motion() {
        let samples: Vec<(f64, Isometry3<f64>)> = (0..81)
            .map(|i| {
                let t = i as f64 / 16.0;
                let pose = Isometry3::from_parts(
                    Translation3::new(0.3 * (0.8 * t).sin(), 0.1 * t, -0.05 * t * t),
                    UnitQuaternion::from_scaled_axis(Vector3::new(
                        0.02 * (1.1 * t).sin(),
                        0.01 * t,
                        0.05 * t,
                    )),
                );
                (t, pose)
            })
            .collect();
        let s = PoseSpline::fit(0.0, 5.0, 0.125, &samples, 1e-9);
        for (t, pose) in &samples {
            let p = s.pose(*t);
            assert!((p.translation.vector - pose.translation.vector).norm() < 1e-4);
            assert!(p.rotation.angle_to(&pose.rotation) < 1e-5);
        }
    }
}
