//! Nearest-neighbour look-ups on a fixed point set (a thin wrapper around kiddo's immutable
//! k-d tree): one place that knows the crate's query API, so ICP, normals, FPFH and C2C read
//! as geometry.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use std::num::NonZeroUsize;

/// A k-d tree over points in metres; items are indices into the slice it was built from.
pub struct PointIndex {
    tree: Option<ImmutableKdTree<f64, 3>>,
    len: usize,
}

impl PointIndex {
    /// Builds the index (an empty slice gives an index that finds nothing).
    pub fn new(points: &[[f64; 3]]) -> PointIndex {
        let tree = if points.is_empty() || u32::try_from(points.len()).is_err() {
            None
        } else {
            ImmutableKdTree::new_from_slice(points).ok()
        };
        PointIndex {
            tree,
            len: points.len(),
        }
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the index holds no point.
    pub fn is_empty(&self) -> bool {
        self.tree.is_none()
    }

    /// Index of the nearest point and its squared distance.
    pub fn nearest(&self, q: &[f64; 3]) -> Option<(usize, f64)> {
        let tree = self.tree.as_ref()?;
        let r = tree
            .query(q)
            .nearest_one::<SquaredEuclidean<f64>>()
            .execute();
        Some((r.item as usize, r.distance))
    }

    /// The `k` nearest points (index, squared distance), nearest first.
    pub fn nearest_k(&self, q: &[f64; 3], k: usize) -> Vec<(usize, f64)> {
        let (Some(tree), Some(k)) = (self.tree.as_ref(), NonZeroUsize::new(k)) else {
            return Vec::new();
        };
        tree.query(q)
            .nearest_n::<SquaredEuclidean<f64>>(k)
            .execute()
            .into_iter()
            .map(|r| (r.item as usize, r.distance))
            .collect()
    }

    /// Every point within `radius_m` (index, squared distance), in no particular order.
    pub fn within(&self, q: &[f64; 3], radius_m: f64) -> Vec<(usize, f64)> {
        let Some(tree) = self.tree.as_ref() else {
            return Vec::new();
        };
        tree.query(q)
            .within::<SquaredEuclidean<f64>>(radius_m * radius_m)
            .unsorted()
            .execute()
            .into_iter()
            .map(|r| (r.item as usize, r.distance))
            .collect()
    }
}

/// Nearest neighbours in a feature space of `D` dimensions (FPFH histograms).
pub struct FeatureIndex<const D: usize> {
    tree: Option<ImmutableKdTree<f32, D>>,
}

impl<const D: usize> FeatureIndex<D> {
    /// Builds the index over feature vectors.
    pub fn new(features: &[[f32; D]]) -> FeatureIndex<D> {
        let tree = if features.is_empty() || u32::try_from(features.len()).is_err() {
            None
        } else {
            ImmutableKdTree::new_from_slice(features).ok()
        };
        FeatureIndex { tree }
    }

    /// Index of the nearest feature and its squared distance.
    pub fn nearest(&self, q: &[f32; D]) -> Option<(usize, f32)> {
        let tree = self.tree.as_ref()?;
        let r = tree
            .query(q)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        Some((r.item as usize, r.distance))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_neighbours_like_brute_force() {
        let mut s = 7u64;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64 * 10.0
        };
        let pts: Vec<[f64; 3]> = (0..500).map(|_| [next(), next(), next()]).collect();
        let index = PointIndex::new(&pts);
        let d2 = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>();
        for _ in 0..50 {
            let q = [next(), next(), next()];
            let (i, d) = index.nearest(&q).expect("non-empty");
            let best = pts.iter().map(|p| d2(p, &q)).fold(f64::INFINITY, f64::min);
            assert!((d - best).abs() < 1e-12 && (d2(&pts[i], &q) - best).abs() < 1e-12);
            let k = index.nearest_k(&q, 5);
            assert_eq!(k.len(), 5);
            assert!(k.windows(2).all(|w| w[0].1 <= w[1].1));
            let within = index.within(&q, 1.5);
            let brute = pts.iter().filter(|p| d2(p, &q) <= 2.25).count();
            assert_eq!(within.len(), brute);
        }
        assert!(PointIndex::new(&[]).nearest(&[0.0; 3]).is_none());
    }

    #[test]
    fn feature_index_finds_the_nearest() {
        let f: Vec<[f32; 4]> = (0..20).map(|i| [i as f32, 0.0, 1.0, 2.0]).collect();
        let index = FeatureIndex::new(&f);
        assert_eq!(index.nearest(&[7.2, 0.0, 1.0, 2.0]).map(|r| r.0), Some(7));
    }
}
