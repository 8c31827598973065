//! Closed-form rigid fit between corresponding point sets (Umeyama 1991, without scale):
//! used to align an estimated trajectory to the truth and, in alignment, matched 3D points.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// `T_dst_src` minimising Σ w |T src_i − dst_i|²; `None` for fewer than three pairs or a
/// degenerate (collinear) configuration. Weights must be non-negative.
pub fn umeyama_weighted(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    weights: Option<&[f64]>,
) -> Option<Isometry3<f64>> {
    if src.len() != dst.len() || src.len() < 3 {
        return None;
    }
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let total: f64 = (0..src.len()).map(w).sum();
    if total.is_nan() || total <= 0.0 {
        return None;
    }
    let mu_s = src
        .iter()
        .enumerate()
        .fold(Vector3::zeros(), |a, (i, p)| a + p * w(i))
        / total;
    let mu_d = dst
        .iter()
        .enumerate()
        .fold(Vector3::zeros(), |a, (i, p)| a + p * w(i))
        / total;
    let mut cov = Matrix3::zeros();
    for i in 0..src.len() {
        cov += w(i) * (dst[i] - mu_d) * (src[i] - mu_s).transpose();
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let sv = svd.singular_values;
    // Two vanishing singular values: the points are collinear, the rotation about the line free.
    let mut sorted = [sv[0], sv[1], sv[2]];
    sorted.sort_by(f64::total_cmp);
    if sorted[1] <= 1e-12 * sorted[2].max(1e-300) {
        return None;
    }
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = Rotation3::from_matrix_unchecked(u * d * v_t);
    let t = mu_d - r * mu_s;
    Some(Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&r),
    ))
}

/// Unweighted [`umeyama_weighted`].
pub fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Option<Isometry3<f64>> {
    umeyama_weighted(src, dst, None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::apply_increment;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn recovers_a_known_transform(rx in -2.0f64..2.0, ry in -2.0f64..2.0, rz in -2.0f64..2.0,
                                      tx in -50.0f64..50.0, seed in 0u64..1000) {
            let truth = apply_increment(&Isometry3::identity(), &[rx, ry, rz, tx, -3.0, 7.0]);
            let mut s = seed;
            let mut next = || { s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); (s >> 11) as f64 / (1u64 << 53) as f64 * 20.0 - 10.0 };
            let src: Vec<Vector3<f64>> = (0..20).map(|_| Vector3::new(next(), next(), next())).collect();
            let dst: Vec<Vector3<f64>> = src.iter().map(|p| truth * nalgebra::Point3::from(*p)).map(|p| p.coords).collect();
            let fit = umeyama(&src, &dst).expect("well posed");
            prop_assert!(fit.rotation.angle_to(&truth.rotation) < 1e-9);
            prop_assert!((fit.translation.vector - truth.translation.vector).norm() < 1e-8);
        }
    }

    #[test]
    fn degenerate_inputs_have_no_solution() {
        let line: Vec<Vector3<f64>> = (0..5)
            .map(|i| Vector3::new(f64::from(i), 0.0, 0.0))
            .collect();
        assert!(umeyama(&line, &line).is_none());
        assert!(umeyama(&line[..2], &line[..2]).is_none());
    }
}
