//! Nearest-neighbour look-ups. [`PointIndex`] is our own k-d tree over 3D points, built for
//! ICP's access pattern: every query may start from a hint (the point paired in the previous
//! iteration, usually still the nearest), whose distance bounds the search from the first
//! node, so a query that has not changed pair visits one or two leaves. Feature spaces
//! ([`FeatureIndex`], FPFH's 33 dimensions) use kiddo's tree.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

/// Points per leaf at most.
const LEAF: usize = 10;
/// Subtrees larger than this are built on two threads.
const PARALLEL_BUILD: usize = 32_768;

/// A node in preorder: an inner node's left child follows it, its right child lies `right`
/// nodes further; a leaf holds tree-order positions `start..end`.
#[derive(Debug, Clone, Copy)]
struct Node {
    split: f64,
    /// Inner: offset to the right child. Leaf: start.
    a: u32,
    /// Leaf: end.
    b: u32,
    /// Split axis, or `LEAF_AXIS`.
    axis: u8,
}

const LEAF_AXIS: u8 = 3;

/// A k-d tree over points in metres; results are indices into the slice it was built from.
pub struct PointIndex {
    /// The points in tree order.
    points: Vec<[f64; 3]>,
    /// Index in the original slice of each tree-ordered point.
    ids: Vec<u32>,
    nodes: Vec<Node>,
}

fn d2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let (x, y, z) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    x * x + y * y + z * z
}

/// Builds the subtree over `ids` (preorder nodes, offsets relative to each node).
fn build(points: &[[f64; 3]], ids: &mut [u32], start: usize) -> Vec<Node> {
    let n = ids.len();
    if n <= LEAF {
        return vec![Node {
            split: 0.0,
            a: start as u32,
            b: (start + n) as u32,
            axis: LEAF_AXIS,
        }];
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for &i in ids.iter() {
        let p = &points[i as usize];
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let axis = (0..3)
        .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
        .unwrap_or(0);
    let mid = n / 2;
    ids.select_nth_unstable_by(mid, |&a, &b| {
        points[a as usize][axis].total_cmp(&points[b as usize][axis])
    });
    let split = points[ids[mid] as usize][axis];
    let (left_ids, right_ids) = ids.split_at_mut(mid);
    let (left, right) = if n > PARALLEL_BUILD {
        rayon::join(
            || build(points, left_ids, start),
            || build(points, right_ids, start + mid),
        )
    } else {
        (
            build(points, left_ids, start),
            build(points, right_ids, start + mid),
        )
    };
    let mut nodes = Vec::with_capacity(1 + left.len() + right.len());
    nodes.push(Node {
        split,
        a: (1 + left.len()) as u32,
        b: 0,
        axis: axis as u8,
    });
    nodes.extend(left);
    nodes.extend(right);
    nodes
}

impl PointIndex {
    /// Builds the index (an empty slice, or one too large for u32 indices, finds nothing).
    pub fn new(points: &[[f64; 3]]) -> PointIndex {
        if points.is_empty() || u32::try_from(points.len()).is_err() {
            return PointIndex {
                points: Vec::new(),
                ids: Vec::new(),
                nodes: Vec::new(),
            };
        }
        let mut ids: Vec<u32> = (0..points.len() as u32).collect();
        let nodes = build(points, &mut ids, 0);
        let points = ids.par_iter().map(|&i| points[i as usize]).collect();
        PointIndex { points, ids, nodes }
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the index holds no point.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Visits the leaves whose region may hold a point nearer than `bound()` (re-read after
    /// every leaf, so a shrinking bound prunes), nearest region first.
    fn search<F: FnMut(Option<(usize, usize)>) -> f64>(&self, q: &[f64; 3], mut bound: F) {
        if self.nodes.is_empty() {
            return;
        }
        // (node, squared distance from q to the node's side of the split that led to it).
        let mut stack: [(u32, f64); 64] = [(0, 0.0); 64];
        let mut top = 1;
        let mut limit = bound(None);
        while top > 0 {
            top -= 1;
            let (mut node, gap) = stack[top];
            if gap >= limit {
                continue;
            }
            loop {
                let n = self.nodes[node as usize];
                if n.axis == LEAF_AXIS {
                    limit = bound(Some((n.a as usize, n.b as usize)));
                    break;
                }
                let diff = q[n.axis as usize] - n.split;
                let (near, far) = if diff < 0.0 {
                    (node + 1, node + n.a)
                } else {
                    (node + n.a, node + 1)
                };
                let g = diff * diff;
                if g < limit && top < stack.len() {
                    stack[top] = (far, g);
                    top += 1;
                }
                node = near;
            }
        }
    }

    /// Index of the nearest point and its squared distance.
    pub fn nearest(&self, q: &[f64; 3]) -> Option<(usize, f64)> {
        self.nearest_within(q, f64::INFINITY, None)
    }

    /// The nearest point closer than `sqrt(max_d2)`. `hint` (an index and its squared
    /// distance to `q`, e.g. last iteration's pair) starts the search with that bound.
    pub fn nearest_within(
        &self,
        q: &[f64; 3],
        max_d2: f64,
        hint: Option<(usize, f64)>,
    ) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64)> = hint.filter(|h| h.1 < max_d2);
        let mut best_d2 = best.map_or(max_d2, |b| b.1);
        self.search(q, |leaf| {
            if let Some((s, e)) = leaf {
                for (k, p) in self.points[s..e].iter().enumerate() {
                    let d = d2(p, q);
                    if d < best_d2 {
                        best_d2 = d;
                        best = Some((self.ids[s + k] as usize, d));
                    }
                }
            }
            best_d2
        });
        best
    }

    /// The `k` nearest points (index, squared distance), nearest first.
    pub fn nearest_k(&self, q: &[f64; 3], k: usize) -> Vec<(usize, f64)> {
        let mut out = Vec::with_capacity(k);
        self.nearest_k_within(q, k, f64::INFINITY, &mut out);
        out
    }

    /// The at most `k` nearest points within `radius_m` into `out` (cleared first), nearest
    /// first; ties go to the lower index.
    pub fn nearest_k_within(
        &self,
        q: &[f64; 3],
        k: usize,
        radius_m: f64,
        out: &mut Vec<(usize, f64)>,
    ) {
        out.clear();
        if k == 0 {
            return;
        }
        let r2 = if radius_m.is_finite() {
            radius_m * radius_m
        } else {
            f64::INFINITY
        };
        let before = |a: &(usize, f64), b: &(usize, f64)| a.1 < b.1 || (a.1 == b.1 && a.0 < b.0);
        self.search(q, |leaf| {
            if let Some((s, e)) = leaf {
                for (j, p) in self.points[s..e].iter().enumerate() {
                    let c = (self.ids[s + j] as usize, d2(p, q));
                    if c.1 > r2 || (out.len() == k && !before(&c, &out[k - 1])) {
                        continue;
                    }
                    if out.len() == k {
                        out.pop();
                    }
                    let at = out.partition_point(|x| before(x, &c));
                    out.insert(at, c);
                }
            }
            if out.len() == k {
                // A tie at the k-th distance may still replace it by a lower index.
                out[k - 1].1 + f64::EPSILON * out[k - 1].1.max(1e-300)
            } else {
                r2 + f64::EPSILON * r2.max(1e-300)
            }
        });
    }

    /// Every point within `radius_m` (index, squared distance), in no particular order.
    pub fn within(&self, q: &[f64; 3], radius_m: f64) -> Vec<(usize, f64)> {
        let r2 = radius_m * radius_m;
        let mut out = Vec::new();
        self.search(q, |leaf| {
            if let Some((s, e)) = leaf {
                for (j, p) in self.points[s..e].iter().enumerate() {
                    let d = d2(p, q);
                    if d <= r2 {
                        out.push((self.ids[s + j] as usize, d));
                    }
                }
            }
            r2 + f64::EPSILON * r2.max(1e-300)
        });
        out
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
    use proptest::prelude::*;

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

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        /// Clustered points with duplicates (ties) on a grid: every query kind against
        /// brute force, hinted or not.
        #[test]
        fn queries_match_brute_force(seed in 0u64..1000, n in 1usize..700, k in 1usize..25,
                                     radius in 0.05f64..3.0) {
            let mut s = seed;
            let mut next = move || {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (s >> 11) as f64 / (1u64 << 53) as f64
            };
            let pts: Vec<[f64; 3]> = (0..n)
                .map(|i| {
                    if i % 3 == 0 {
                        [(next() * 8.0).round() * 0.5, (next() * 8.0).round() * 0.5, 0.0]
                    } else {
                        [next() * 4.0, next() * 4.0, next() * 0.5]
                    }
                })
                .collect();
            let index = PointIndex::new(&pts);
            prop_assert_eq!(index.len(), n);
            let d2 = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>();
            let mut buf = Vec::new();
            for _ in 0..20 {
                let q = [next() * 5.0 - 0.5, next() * 5.0 - 0.5, next() - 0.25];
                let mut brute: Vec<(usize, f64)> = pts.iter().enumerate().map(|(i, p)| (i, d2(p, &q))).collect();
                brute.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
                let r2 = radius * radius;
                let (_, best) = index.nearest(&q).expect("non-empty");
                prop_assert_eq!(best, brute[0].1);
                // Bounded, with no hint, a wrong hint and the right one.
                let expect = brute.iter().find(|c| c.1 < r2).map(|c| c.1);
                let wrong = (brute[n - 1].0, brute[n - 1].1);
                for hint in [None, Some(wrong), Some(brute[0])] {
                    let got = index.nearest_within(&q, r2, hint).map(|c| c.1);
                    prop_assert_eq!(got, expect);
                }
                index.nearest_k_within(&q, k, radius, &mut buf);
                let want: Vec<(usize, f64)> = brute.iter().filter(|c| c.1 <= r2).take(k).copied().collect();
                prop_assert_eq!(&buf, &want);
                let mut within = index.within(&q, radius);
                within.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
                let all: Vec<(usize, f64)> = brute.iter().filter(|c| c.1 <= r2).copied().collect();
                prop_assert_eq!(within, all);
            }
        }
    }

    #[test]
    fn feature_index_finds_the_nearest() {
        let f: Vec<[f32; 4]> = (0..20).map(|i| [i as f32, 0.0, 1.0, 2.0]).collect();
        let index = FeatureIndex::new(&f);
        assert_eq!(index.nearest(&[7.2, 0.0, 1.0, 2.0]).map(|r| r.0), Some(7));
    }
}
