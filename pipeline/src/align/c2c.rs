//! Cloud-to-cloud distance (the paper's §4.1, Fig. 8): for every point of a cloud, the distance
//! to the closest point of a reference cloud, after both are in one frame.

use super::knn::PointIndex;
use crate::evaluate::ErrorStats;
use rayon::prelude::*;

/// Closest-point distance (metres) of every point of `cloud` to `reference`; empty when the
/// reference is.
pub fn c2c_distances(cloud: &[[f64; 3]], reference: &PointIndex) -> Vec<f64> {
    if reference.is_empty() {
        return Vec::new();
    }
    cloud
        .par_iter()
        .filter_map(|p| reference.nearest(p).map(|(_, d2)| d2.sqrt()))
        .collect()
}

/// Median, 95th percentile and RMSE of the distances.
pub fn c2c_stats(cloud: &[[f64; 3]], reference: &PointIndex) -> ErrorStats {
    ErrorStats::of(c2c_distances(cloud, reference))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_to_a_grid() {
        let reference: Vec<[f64; 3]> = (0..100)
            .map(|i| [f64::from(i % 10), f64::from(i / 10), 0.0])
            .collect();
        let index = PointIndex::new(&reference);
        let d = c2c_distances(&[[3.0, 4.0, 0.5], [0.0, 0.0, -2.0]], &index);
        assert_eq!(d.len(), 2);
        assert!((d[0] - 0.5).abs() < 1e-12 && (d[1] - 2.0).abs() < 1e-12);
        assert!(c2c_distances(&[[0.0; 3]], &PointIndex::new(&[])).is_empty());
    }
}
