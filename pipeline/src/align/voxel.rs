//! Voxel thinning: one point per occupied cube of a given edge, so that registration and the
//! merged cloud see an even density rather than the scanner's (dense near the rig, sparse far
//! away). Output order follows the first point seen in each voxel, so results are
//! deterministic.

use std::collections::HashMap;

fn key(p: &[f64; 3], inv: f64) -> (i64, i64, i64) {
    (
        (p[0] * inv).floor() as i64,
        (p[1] * inv).floor() as i64,
        (p[2] * inv).floor() as i64,
    )
}

/// The centroid of the points in every occupied voxel of edge `voxel_m` (a non-positive or
/// non-finite edge returns the points unchanged).
pub fn voxel_centroids(points: &[[f64; 3]], voxel_m: f64) -> Vec<[f64; 3]> {
    if !(voxel_m.is_finite() && voxel_m > 0.0) {
        return points.to_vec();
    }
    let inv = 1.0 / voxel_m;
    let mut slot: HashMap<(i64, i64, i64), usize> = HashMap::with_capacity(points.len() / 4);
    let mut sums: Vec<([f64; 3], u32)> = Vec::new();
    for p in points {
        let s = *slot.entry(key(p, inv)).or_insert_with(|| {
            sums.push(([0.0; 3], 0));
            sums.len() - 1
        });
        let (acc, n) = &mut sums[s];
        for (a, c) in acc.iter_mut().zip(p) {
            *a += c;
        }
        *n += 1;
    }
    sums.into_iter()
        .map(|(a, n)| {
            let n = f64::from(n);
            [a[0] / n, a[1] / n, a[2] / n]
        })
        .collect()
}

/// Indices (ascending) of one point per voxel of edge `voxel_m`: the point nearest its
/// voxel's centroid, so that attributes (colour, time) of a real measurement are kept. A
/// non-positive or non-finite edge keeps every point.
pub fn voxel_thin_indices(points: &[[f64; 3]], voxel_m: f64) -> Vec<usize> {
    if !(voxel_m.is_finite() && voxel_m > 0.0) {
        return (0..points.len()).collect();
    }
    let inv = 1.0 / voxel_m;
    let mut slot: HashMap<(i64, i64, i64), usize> = HashMap::with_capacity(points.len() / 4);
    let mut members: Vec<Vec<usize>> = Vec::new();
    for (i, p) in points.iter().enumerate() {
        let s = *slot.entry(key(p, inv)).or_insert_with(|| {
            members.push(Vec::new());
            members.len() - 1
        });
        members[s].push(i);
    }
    let mut keep: Vec<usize> = members
        .iter()
        .map(|m| {
            let n = m.len() as f64;
            let mut c = [0.0; 3];
            for &i in m {
                for (a, v) in c.iter_mut().zip(&points[i]) {
                    *a += v / n;
                }
            }
            let d2 = |i: usize| (0..3).map(|k| (points[i][k] - c[k]).powi(2)).sum::<f64>();
            m.iter()
                .copied()
                .min_by(|&a, &b| d2(a).total_cmp(&d2(b)))
                .unwrap_or(m[0])
        })
        .collect();
    keep.sort_unstable();
    keep
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn one_point_per_voxel() {
        let pts = [
            [0.1, 0.1, 0.1],
            [0.2, 0.3, 0.1],
            [1.5, 0.1, 0.1],
            [0.15, 0.2, 0.1],
        ];
        let c = voxel_centroids(&pts, 1.0);
        assert_eq!(c.len(), 2);
        assert!((c[0][0] - 0.15).abs() < 1e-12 && (c[0][1] - 0.2).abs() < 1e-12);
        assert_eq!(voxel_thin_indices(&pts, 1.0), vec![2, 3]);
        assert_eq!(voxel_thin_indices(&pts, 0.0).len(), 4);
    }

    proptest! {
        #[test]
        fn thinning_never_grows_and_stays_in_voxels(
            pts in proptest::collection::vec((-20.0f64..20.0, -20.0f64..20.0, -5.0f64..5.0), 1..200),
            voxel in 0.05f64..5.0,
        ) {
            let pts: Vec<[f64; 3]> = pts.into_iter().map(|(x, y, z)| [x, y, z]).collect();
            let c = voxel_centroids(&pts, voxel);
            let k = voxel_thin_indices(&pts, voxel);
            prop_assert_eq!(c.len(), k.len());
            prop_assert!(c.len() <= pts.len());
            // Every kept index is unique, and no two kept points share a voxel.
            let keys: std::collections::HashSet<_> = k.iter().map(|&i| key(&pts[i], 1.0 / voxel)).collect();
            prop_assert_eq!(keys.len(), k.len());
        }
    }
}
