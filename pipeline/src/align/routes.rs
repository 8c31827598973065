//! The global registration routes that hand hypotheses to ICP: the landmark route (steps 1–2,
//! descriptor matches and RANSAC + Umeyama) with the diagnostics that judge it under the final
//! transform, and the geometric fallback (FPFH on thinned clouds, or every pair for tiny ones).

use super::fpfh;
use super::knn::PointIndex;
use super::matching::match_descriptors;
use super::normals::{NormalParams, estimate_normals};
use super::ransac::{RansacConfig, RansacResult, ransac_rigid_several};
use super::voxel;
use super::{
    AlignCloud, AlignConfig, GeometricConfig, GeometricRouteDiagnostics, LandmarkRouteDiagnostics,
    PreparedTarget, extent,
};
use crate::landmarks::Landmark;
use nalgebra::{Isometry3, Vector3};

pub(super) struct GeometricCloud {
    voxel_m: f64,
    points: Vec<[f64; 3]>,
    features: Vec<fpfh::Fpfh>,
}

/// The geometric settings for a pair: the voxel shrunk to the clouds' size (`extent_m`, the
/// smaller one's largest side) and grown to the target's spacing, and the RANSAC distances
/// with it.
fn scaled_geometric(g: &GeometricConfig, spacing_m: f64, extent_m: f64) -> GeometricConfig {
    let mut voxel_m = g.voxel_m;
    if g.max_voxel_fraction > 0.0 && extent_m > 0.0 {
        voxel_m = voxel_m.min(g.max_voxel_fraction * extent_m);
    }
    let voxel_m = voxel_m.max(g.voxel_spacings * spacing_m);
    let k = if g.voxel_m > 0.0 {
        voxel_m / g.voxel_m
    } else {
        1.0
    };
    GeometricConfig {
        voxel_m,
        ransac: RansacConfig {
            inlier_m: g.ransac.inlier_m * k,
            min_edge_m: g.ransac.min_edge_m * k,
            ..g.ransac.clone()
        },
        ..g.clone()
    }
}

fn geometric_cloud(
    points: &[[f64; 3]],
    viewpoint: &[f64; 3],
    g: &GeometricConfig,
) -> GeometricCloud {
    let thinned = voxel::voxel_centroids(points, g.voxel_m);
    let index = PointIndex::new(&thinned);
    let normals = estimate_normals(
        &thinned,
        &index,
        &NormalParams {
            radius_m: g.normal_radius_voxels * g.voxel_m,
            max_neighbours: 30,
            min_neighbours: 5,
        },
        viewpoint,
    );
    let features = fpfh::compute_fpfh(
        &thinned,
        &normals,
        &index,
        g.feature_radius_voxels * g.voxel_m,
        g.max_feature_neighbours,
    );
    let (points, features) = thinned
        .into_iter()
        .zip(features)
        .filter_map(|(p, f)| f.map(|f| (p, f)))
        .unzip();
    GeometricCloud {
        voxel_m: g.voxel_m,
        points,
        features,
    }
}

fn usable_landmarks<'a>(l: &'a [Landmark], config: &AlignConfig) -> Vec<&'a Landmark> {
    l.iter()
        .filter(|l| f64::from(l.spread_m) <= config.max_landmark_spread_m)
        .collect()
}

/// Steps 1–2: descriptor matches between the landmarks, RANSAC + Umeyama on their points.
pub(super) fn landmark_route(
    source: &[Landmark],
    target: &[Landmark],
    config: &AlignConfig,
) -> (Vec<Isometry3<f64>>, LandmarkRouteDiagnostics) {
    let s = usable_landmarks(source, config);
    let t = usable_landmarks(target, config);
    let sd: Vec<[u8; 32]> = s.iter().map(|l| l.descriptor).collect();
    let td: Vec<[u8; 32]> = t.iter().map(|l| l.descriptor).collect();
    let matches = match_descriptors(&sd, &td, &config.matching);
    let src: Vec<Vector3<f64>> = matches
        .iter()
        .map(|m| Vector3::from(s[m.0].point_world))
        .collect();
    let dst: Vec<Vector3<f64>> = matches
        .iter()
        .map(|m| Vector3::from(t[m.1].point_world))
        .collect();
    let mut diag = LandmarkRouteDiagnostics {
        source_landmarks: s.len(),
        target_landmarks: t.len(),
        matches: matches.len(),
        ..Default::default()
    };
    let found = ransac_rigid_several(&src, &dst, &config.landmark_ransac, config.hypotheses);
    if let Some(r) = found.first() {
        diag.inliers = r.inliers.len();
        diag.rmse_m = r.rmse_m;
        diag.iterations = r.iterations;
    }
    (found.into_iter().map(|r| r.t_dst_src).collect(), diag)
}

/// Fills the landmark diagnostics that need the answer: which landmarks coincide under
/// `t_target_source`, and how their descriptors compare.
pub(super) fn judge_landmarks(
    diag: &mut LandmarkRouteDiagnostics,
    source: &AlignCloud,
    target: &PreparedTarget,
    t_target_source: &Isometry3<f64>,
    config: &AlignConfig,
) {
    let (Some(sl), Some(tl)) = (&source.landmarks, &target.landmarks) else {
        return;
    };
    let s = usable_landmarks(sl, config);
    let t = usable_landmarks(tl, config);
    let radius = config.landmark_ransac.inlier_m;
    let moved: Vec<[f64; 3]> = s
        .iter()
        .map(|l| {
            let q = t_target_source * nalgebra::Point3::from(l.point_world);
            [q.x, q.y, q.z]
        })
        .collect();
    let target_points: Vec<[f64; 3]> = t.iter().map(|l| l.point_world).collect();
    let sd: Vec<[u8; 32]> = s.iter().map(|l| l.descriptor).collect();
    let td: Vec<[u8; 32]> = t.iter().map(|l| l.descriptor).collect();
    let matches = match_descriptors(&sd, &td, &config.matching);
    let close = |i: usize, j: usize| {
        let d = Vector3::from(moved[i]) - Vector3::from(target_points[j]);
        d.norm() <= radius
    };
    diag.matches_agreeing = matches.iter().filter(|m| close(m.0, m.1)).count();
    let (ti, si) = (PointIndex::new(&target_points), PointIndex::new(&moved));
    let r2 = radius * radius;
    let mut hamming = Vec::new();
    let mut ratios = Vec::new();
    let mut matched = 0;
    for (i, q) in moved.iter().enumerate() {
        let Some((j, _)) = ti.nearest_within(q, r2 * (1.0 + 1e-12), None) else {
            continue;
        };
        if si.nearest(&target_points[j]).map(|r| r.0) != Some(i) {
            continue;
        }
        hamming.push(crate::track::hamming(&sd[i], &td[j]));
        let ds = (Vector3::from(s[i].point_world) - Vector3::from(source.viewpoint)).norm();
        let dt = (Vector3::from(target_points[j]) - Vector3::from(target.viewpoint)).norm();
        if ds > 0.0 && dt > 0.0 {
            ratios.push(ds.max(dt) / ds.min(dt));
        }
        if matches.iter().any(|m| m.0 == i && m.1 == j) {
            matched += 1;
        }
    }
    diag.covisible = hamming.len();
    diag.covisible_matched = matched;
    hamming.sort_unstable();
    diag.covisible_median_hamming = hamming.get(hamming.len() / 2).copied();
    ratios.sort_by(f64::total_cmp);
    diag.covisible_median_distance_ratio = ratios.get(ratios.len() / 2).copied();
}

/// A note saying why the landmark route did not give the answer, from its diagnostics.
pub(super) fn landmark_failure_note(d: &LandmarkRouteDiagnostics, config: &AlignConfig) -> String {
    let mut note = format!(
        "landmarks: {} of {} descriptor matches agree with the final transform; {} landmark \
         pairs coincide under it ({} of them matched)",
        d.matches_agreeing, d.matches, d.covisible, d.covisible_matched
    );
    if let Some(h) = d.covisible_median_hamming {
        note.push_str(&format!(
            ", their descriptors differ by {h} bits in the median (a match needs at most {})",
            config.matching.max_hamming
        ));
    }
    if let Some(r) = d.covisible_median_distance_ratio {
        note.push_str(&format!(
            ", seen from distances {r:.1}x apart in the median"
        ));
    }
    note
}

/// The geometric fallback: FPFH on thinned clouds, mutual matches, RANSAC + Umeyama. Clouds
/// too small for features (a handful of surveyed points) put every pair up as a putative
/// match instead, and RANSAC finds the motion most of them share.
pub(super) fn geometric_route(
    source: &AlignCloud,
    target: &mut PreparedTarget,
    target_points: &[[f64; 3]],
    config: &AlignConfig,
) -> (Vec<RansacResult>, GeometricRouteDiagnostics) {
    let size = extent(&source.points).min(target.extent_m);
    let scaled = scaled_geometric(&config.geometric, target.spacing_m, size);
    let g = &scaled;
    let small = source.points.len().max(target_points.len()) <= config.all_pairs_max_points;
    if small {
        let src_all: Vec<Vector3<f64>> = source.points.iter().map(|p| Vector3::from(*p)).collect();
        let dst_all: Vec<Vector3<f64>> = target_points.iter().map(|p| Vector3::from(*p)).collect();
        let mut src = Vec::new();
        let mut dst = Vec::new();
        for s in &src_all {
            for d in &dst_all {
                src.push(*s);
                dst.push(*d);
            }
        }
        let size = extent(source.points.as_slice()).max(extent(target_points));
        let ransac = RansacConfig {
            inlier_m: (1e-3 * size).max(1e-3),
            min_edge_m: 1e-3 * size,
            min_inliers: 3,
            max_iterations: 20_000,
            confidence: 1.0,
            ..g.ransac.clone()
        };
        let found = ransac_rigid_several(&src, &dst, &ransac, config.hypotheses);
        let diag = GeometricRouteDiagnostics {
            source_points: src_all.len(),
            target_points: dst_all.len(),
            matches: src.len(),
            inliers: found.first().map_or(0, |r| r.inliers.len()),
            rmse_m: found.first().map_or(0.0, |r| r.rmse_m),
            iterations: found.first().map_or(0, |r| r.iterations),
            all_pairs: true,
            ..Default::default()
        };
        return (found, diag);
    }
    if target
        .geometric
        .as_ref()
        .is_none_or(|c| c.voxel_m != g.voxel_m)
    {
        target.geometric = Some(geometric_cloud(target_points, &target.viewpoint, g));
    }
    let Some(t) = target.geometric.as_ref() else {
        return (Vec::new(), GeometricRouteDiagnostics::default());
    };
    let s = geometric_cloud(&source.points, &source.viewpoint, g);
    let matches = fpfh::match_features(&s.features, &t.features);
    let src: Vec<Vector3<f64>> = matches
        .iter()
        .map(|m| Vector3::from(s.points[m.0]))
        .collect();
    let dst: Vec<Vector3<f64>> = matches
        .iter()
        .map(|m| Vector3::from(t.points[m.1]))
        .collect();
    let mut diag = GeometricRouteDiagnostics {
        source_points: s.points.len(),
        target_points: t.points.len(),
        source_features: s.features.len(),
        target_features: t.features.len(),
        matches: matches.len(),
        ..Default::default()
    };
    let found = ransac_rigid_several(&src, &dst, &g.ransac, config.hypotheses);
    if let Some(r) = found.first() {
        diag.inliers = r.inliers.len();
        diag.rmse_m = r.rmse_m;
        diag.iterations = r.iterations;
    }
    (found, diag)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geometric_voxel_follows_the_scene_size_and_the_spacing() {
        let g = GeometricConfig::default();
        // A building-sized scene keeps the configured voxel and RANSAC distances.
        let big = scaled_geometric(&g, 0.05, 80.0);
        assert_eq!(big.voxel_m, g.voxel_m);
        assert_eq!(big.ransac.inlier_m, g.ransac.inlier_m);
        // A 5 m room gets a voxel a fortieth of its size, and RANSAC distances shrink with it.
        let room = scaled_geometric(&g, 0.005, 5.0);
        assert!((room.voxel_m - 0.125).abs() < 1e-12);
        assert!((room.ransac.inlier_m - g.ransac.inlier_m * 0.25).abs() < 1e-12);
        // Sparse points win over size: features need several points per voxel.
        let sparse = scaled_geometric(&g, 1.0, 5.0);
        assert_eq!(sparse.voxel_m, 1.0);
        assert!((sparse.ransac.min_edge_m - 2.0 * g.ransac.min_edge_m).abs() < 1e-12);
    }
}
