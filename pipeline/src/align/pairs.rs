//! Which pairs of scans a multiway alignment registers, and what each registration is worth
//! as a graph edge: the candidate pairs (every pair for small surveys, a window in input order
//! beyond, plus pairs the graph predicts to overlap by voxel occupancy), and a registered
//! pair's inliers, residual and information matrix.

use super::icp::IcpTarget;
use nalgebra::{Isometry3, Matrix6, Point3, Vector3, Vector6};
use std::collections::HashSet;

/// The pairs `(target, source)` with `target < source` to register without a guess: all of
/// them when there are at most `all_pairs_max_scans` scans, else each scan with the `window`
/// scans before it (a survey's captures are usually given in the order they were taken).
pub fn candidate_pairs(
    scans: usize,
    all_pairs_max_scans: usize,
    window: usize,
) -> Vec<(usize, usize)> {
    let mut pairs = Vec::new();
    for j in 1..scans {
        let from = if scans <= all_pairs_max_scans {
            0
        } else {
            j.saturating_sub(window.max(1))
        };
        for i in from..j {
            pairs.push((i, j));
        }
    }
    pairs
}

/// The voxels (of edge `voxel_m`) a cloud occupies.
pub fn occupancy(points: &[[f64; 3]], voxel_m: f64) -> HashSet<[i64; 3]> {
    points
        .iter()
        .map(|p| {
            [
                (p[0] / voxel_m).floor() as i64,
                (p[1] / voxel_m).floor() as i64,
                (p[2] / voxel_m).floor() as i64,
            ]
        })
        .collect()
}

/// Share of `source`'s occupied voxels, moved by `t_target_source`, that `target` (an
/// [`occupancy`] of the same edge) also occupies: the overlap two scans would have if the
/// pose were right.
pub fn occupancy_overlap(
    target: &HashSet<[i64; 3]>,
    source: &[[f64; 3]],
    t_target_source: &Isometry3<f64>,
    voxel_m: f64,
) -> f64 {
    let moved: Vec<[f64; 3]> = source
        .iter()
        .map(|p| (t_target_source * Point3::from(*p)).coords.into())
        .collect();
    let cells = occupancy(&moved, voxel_m);
    if cells.is_empty() {
        return 0.0;
    }
    cells.iter().filter(|c| target.contains(*c)).count() as f64 / cells.len() as f64
}

/// What a registered pair gives the graph.
#[derive(Debug, Clone, PartialEq)]
pub struct PairEvidence {
    /// `Σ JᵀJ` of the inliers, `J = [((q − anchor) × n)ᵀ, nᵀ]` in the target's frame about
    /// `anchor`.
    pub information: Matrix6<f64>,
    /// Source points within the pairing distance whose point-to-plane residual is below the
    /// inlier distance.
    pub inliers: usize,
    /// Source points paired within the pairing distance.
    pub paired: usize,
    /// RMS point-to-plane residual of the inliers, metres.
    pub inlier_rms_m: f64,
}

/// Pairs every source point with its nearest target point within `pairing_m` under
/// `t_target_source` and sums the information of those whose residual is below `inlier_m`.
pub fn pair_evidence(
    source: &[[f64; 3]],
    target: &IcpTarget,
    t_target_source: &Isometry3<f64>,
    anchor: &Vector3<f64>,
    pairing_m: f64,
    inlier_m: f64,
) -> PairEvidence {
    let mut information = Matrix6::zeros();
    let (mut inliers, mut paired, mut squares) = (0, 0, 0.0);
    let max_d2 = pairing_m * pairing_m;
    for p in source {
        let q = t_target_source * Point3::from(*p);
        let Some((k, d2)) = target.nearest(&[q.x, q.y, q.z]) else {
            continue;
        };
        if d2 > max_d2 {
            continue;
        }
        paired += 1;
        let n = Vector3::from(target.normals[k]);
        let r = n.dot(&(q.coords - Vector3::from(target.points[k])));
        if r.abs() >= inlier_m {
            continue;
        }
        inliers += 1;
        squares += r * r;
        let a = (q.coords - anchor).cross(&n);
        let j = Vector6::new(a.x, a.y, a.z, n.x, n.y, n.z);
        information += j * j.transpose();
    }
    PairEvidence {
        information,
        inliers,
        paired,
        inlier_rms_m: if inliers > 0 {
            (squares / inliers as f64).sqrt()
        } else {
            f64::NAN
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_surveys_register_every_pair_and_large_ones_a_window() {
        assert_eq!(candidate_pairs(3, 8, 2), vec![(0, 1), (0, 2), (1, 2)]);
        assert_eq!(candidate_pairs(5, 8, 2).len(), 10);
        let windowed = candidate_pairs(10, 8, 2);
        assert_eq!(windowed.len(), 1 + 2 * 8);
        assert!(windowed.contains(&(7, 9)) && !windowed.contains(&(6, 9)));
        assert!(candidate_pairs(1, 8, 2).is_empty());
    }

    #[test]
    fn occupancy_overlap_follows_the_pose() {
        let grid: Vec<[f64; 3]> = (0..20)
            .flat_map(|i| (0..20).map(move |j| [f64::from(i) * 0.5, f64::from(j) * 0.5, 0.2]))
            .collect();
        let target = occupancy(&grid, 1.0);
        assert!(
            (occupancy_overlap(&target, &grid, &Isometry3::identity(), 1.0) - 1.0).abs() < 1e-12
        );
        let half = occupancy_overlap(&target, &grid, &Isometry3::translation(5.0, 0.0, 0.0), 1.0);
        assert!((half - 0.5).abs() < 1e-12, "{half}");
        assert_eq!(
            occupancy_overlap(&target, &grid, &Isometry3::translation(0.0, 0.0, 9.0), 1.0),
            0.0
        );
    }
}
