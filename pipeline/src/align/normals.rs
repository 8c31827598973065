//! Surface normals by principal component analysis of each point's neighbourhood (the
//! smallest eigenvector of the neighbours' covariance), oriented toward the sensor, for
//! point-to-plane ICP and FPFH.

use super::knn::PointIndex;
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

/// Neighbourhood of a normal: at most `max_neighbours` points within `radius_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalParams {
    pub radius_m: f64,
    pub max_neighbours: usize,
    /// Fewer neighbours than this leave the point without a normal.
    pub min_neighbours: usize,
}

/// The unit normal of every point (None where the neighbourhood is too thin or degenerate),
/// pointing toward `viewpoint` (the scanner's position in the cloud's frame).
pub fn estimate_normals(
    points: &[[f64; 3]],
    index: &PointIndex,
    params: &NormalParams,
    viewpoint: &[f64; 3],
) -> Vec<Option<[f64; 3]>> {
    points
        .par_iter()
        .map_init(Vec::new, |near, p| {
            normal_at(points, index, p, params, viewpoint, near)
        })
        .collect()
}

fn normal_at(
    points: &[[f64; 3]],
    index: &PointIndex,
    p: &[f64; 3],
    params: &NormalParams,
    viewpoint: &[f64; 3],
    near: &mut Vec<(usize, f64)>,
) -> Option<[f64; 3]> {
    index.nearest_k_within(p, params.max_neighbours, params.radius_m, near);
    if near.len() < params.min_neighbours.max(3) {
        return None;
    }
    let n = near.len() as f64;
    // Moments about the query point (near the neighbours' mean, so no cancellation).
    let origin = Vector3::from(*p);
    let mut sum = Vector3::zeros();
    let mut outer = Matrix3::zeros();
    for &(i, _) in near.iter() {
        let d = Vector3::from(points[i]) - origin;
        sum += d;
        outer += d * d.transpose();
    }
    let mean = sum / n;
    let cov = outer - mean * mean.transpose() * n;
    let eig = SymmetricEigen::new(cov / n);
    let (mut k_min, mut k_mid) = (0, 1);
    for k in 0..3 {
        if eig.eigenvalues[k] < eig.eigenvalues[k_min] {
            k_min = k;
        }
    }
    for k in 0..3 {
        if k != k_min && (k_mid == k_min || eig.eigenvalues[k] < eig.eigenvalues[k_mid]) {
            k_mid = k;
        }
    }
    // A line (two vanishing eigenvalues) has no plane.
    if eig.eigenvalues[k_mid] <= 1e-12 {
        return None;
    }
    let mut normal: Vector3<f64> = eig.eigenvectors.column(k_min).into_owned();
    let to_view = Vector3::from(*viewpoint) - Vector3::from(*p);
    if normal.dot(&to_view) < 0.0 {
        normal = -normal;
    }
    let len = normal.norm();
    (len.is_finite() && len > 0.0).then(|| (normal / len).into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plane_has_its_normal_toward_the_viewer() {
        let pts: Vec<[f64; 3]> = (0..400)
            .map(|i| {
                let (x, y) = (f64::from(i % 20) * 0.1, f64::from(i / 20) * 0.1);
                [x, y, 0.3 * x + 0.001 * ((i * 7919) % 13) as f64 * 1e-3]
            })
            .collect();
        let index = PointIndex::new(&pts);
        let params = NormalParams {
            radius_m: 0.5,
            max_neighbours: 20,
            min_neighbours: 5,
        };
        let n = estimate_normals(&pts, &index, &params, &[0.0, 0.0, 10.0]);
        let truth = Vector3::new(-0.3, 0.0, 1.0).normalize();
        for v in n {
            let v = Vector3::from(v.expect("a plane has normals"));
            assert!((v - truth).norm() < 1e-3, "{v:?}");
        }
    }
}
