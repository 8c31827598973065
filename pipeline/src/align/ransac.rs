//! RANSAC over putative 3D–3D correspondences with the closed-form Umeyama fit as its minimal
//! solver (three pairs), shared by both global routes: landmarks matched by descriptor and
//! FPFH matches. A sample is checked before it is solved: pairwise distances must agree
//! between the two sides (a rigid motion keeps them), which rejects most bad samples for the
//! price of three subtractions. Hypotheses are drawn from a seeded generator and scored in
//! fixed blocks in parallel; blocks are merged in order, so results do not depend on threads.

use crate::rigid_fit::umeyama;
use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Settings of a RANSAC run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RansacConfig {
    /// A pair is an inlier when the transformed source lies within this of its target.
    pub inlier_m: f64,
    /// Hypotheses at most.
    pub max_iterations: u32,
    /// Stop once a hypothesis this good would have been drawn with this confidence.
    pub confidence: f64,
    /// Shortest/longest ratio of corresponding sample edges, 0–1 (Open3D's edge-length check).
    pub edge_ratio: f64,
    /// Sample points closer together than this (on the source side) are too degenerate.
    pub min_edge_m: f64,
    /// Fewer inliers than this is no solution.
    pub min_inliers: usize,
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        RansacConfig {
            inlier_m: 0.3,
            max_iterations: 200_000,
            confidence: 0.9999,
            edge_ratio: 0.9,
            min_edge_m: 1.0,
            min_inliers: 6,
            seed: 0x5EED,
        }
    }
}

/// The best hypothesis, refitted on its inliers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RansacResult {
    pub t_dst_src: Isometry3<f64>,
    /// Indices of the inlier pairs.
    pub inliers: Vec<usize>,
    /// RMS distance of the inliers after the refit.
    pub rmse_m: f64,
    pub iterations: u32,
}

fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn inliers_of(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    t: &Isometry3<f64>,
    tol2: f64,
) -> Vec<usize> {
    (0..src.len())
        .filter(|&i| ((t * Point3::from(src[i])).coords - dst[i]).norm_squared() <= tol2)
        .collect()
}

fn count_inliers(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    t: &Isometry3<f64>,
    tol2: f64,
) -> usize {
    src.iter()
        .zip(dst)
        .filter(|(s, d)| ((t * Point3::from(**s)).coords - **d).norm_squared() <= tol2)
        .count()
}

/// Hypotheses scored per parallel block (fixed: it sets the order of the search).
const BLOCK: u32 = 256;

/// Finds `t_dst_src` from putative pairs `src[i] ↔ dst[i]`; `None` when no hypothesis gathers
/// `min_inliers`.
pub fn ransac_rigid(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    config: &RansacConfig,
) -> Option<RansacResult> {
    let n = src.len().min(dst.len());
    if n < 3 || n < config.min_inliers {
        return None;
    }
    let tol2 = config.inlier_m * config.inlier_m;
    let min_edge2 = config.min_edge_m * config.min_edge_m;
    let hypothesis = |it: u32| -> Option<(usize, Isometry3<f64>)> {
        let mut state = config.seed ^ (u64::from(it).wrapping_mul(0xA24B_AED4_963E_E407));
        let mut pick = || (splitmix64(&mut state) % n as u64) as usize;
        let (a, b, c) = (pick(), pick(), pick());
        if a == b || b == c || a == c {
            return None;
        }
        for (i, j) in [(a, b), (b, c), (a, c)] {
            let ds = (src[i] - src[j]).norm_squared();
            let dd = (dst[i] - dst[j]).norm_squared();
            if ds < min_edge2 || dd < min_edge2 {
                return None;
            }
            let r = (ds.min(dd) / ds.max(dd)).sqrt();
            if r < config.edge_ratio {
                return None;
            }
        }
        let t = umeyama(&[src[a], src[b], src[c]], &[dst[a], dst[b], dst[c]])?;
        Some((count_inliers(src, dst, &t, tol2), t))
    };
    let mut best: Option<(usize, Isometry3<f64>)> = None;
    let mut needed = config.max_iterations;
    let mut it = 0u32;
    while it < needed.min(config.max_iterations) {
        let end = (it + BLOCK).min(config.max_iterations);
        let block: Vec<Option<(usize, Isometry3<f64>)>> =
            (it..end).into_par_iter().map(hypothesis).collect();
        for (count, t) in block.into_iter().flatten() {
            if best.as_ref().is_none_or(|(c, _)| count > *c) {
                best = Some((count, t));
                let w = count as f64 / n as f64;
                let p_good = w.powi(3);
                if p_good >= 1.0 {
                    needed = end;
                } else if p_good > 0.0 {
                    let k = (1.0 - config.confidence).ln() / (1.0 - p_good).ln();
                    needed = needed.min(k.ceil().min(f64::from(u32::MAX)) as u32);
                }
            }
        }
        it = end;
    }
    let (count, mut t) = best?;
    if count < config.min_inliers.max(3) {
        return None;
    }
    // Refit on the inliers (twice: the refit can gather a few more).
    let mut inliers = inliers_of(src, dst, &t, tol2);
    for _ in 0..2 {
        let s: Vec<_> = inliers.iter().map(|&i| src[i]).collect();
        let d: Vec<_> = inliers.iter().map(|&i| dst[i]).collect();
        let Some(refit) = umeyama(&s, &d) else { break };
        let again = inliers_of(src, dst, &refit, tol2);
        if again.len() < inliers.len() {
            break;
        }
        t = refit;
        inliers = again;
    }
    if inliers.len() < config.min_inliers.max(3) {
        return None;
    }
    let rmse = (inliers
        .iter()
        .map(|&i| ((t * Point3::from(src[i])).coords - dst[i]).norm_squared())
        .sum::<f64>()
        / inliers.len() as f64)
        .sqrt();
    Some(RansacResult {
        t_dst_src: t,
        inliers,
        rmse_m: rmse,
        iterations: it,
    })
}

/// Up to `count` distinct hypotheses, best first: after each solution its inliers are taken
/// out of the putative pairs and RANSAC runs again (sequential RANSAC), so a symmetric scene's
/// rival poses all get a hearing. Inlier indices refer to the full input.
pub fn ransac_rigid_several(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    config: &RansacConfig,
    count: usize,
) -> Vec<RansacResult> {
    let mut left: Vec<usize> = (0..src.len().min(dst.len())).collect();
    let mut out = Vec::new();
    while out.len() < count {
        let s: Vec<_> = left.iter().map(|&i| src[i]).collect();
        let d: Vec<_> = left.iter().map(|&i| dst[i]).collect();
        let Some(mut r) = ransac_rigid(&s, &d, config) else {
            break;
        };
        let taken: std::collections::HashSet<usize> = r.inliers.iter().copied().collect();
        r.inliers = r.inliers.iter().map(|&k| left[k]).collect();
        left = left
            .iter()
            .enumerate()
            .filter(|(k, _)| !taken.contains(k))
            .map(|(_, &i)| i)
            .collect();
        out.push(r);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::apply_increment;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(16))]
        #[test]
        fn finds_the_motion_among_outliers(rz in -3.1f64..3.1, tx in -20.0f64..20.0, seed in 0u64..1000) {
            let truth = apply_increment(&Isometry3::identity(), &[0.05, -0.02, rz, tx, 3.0, -1.0]);
            let mut s = seed;
            let mut next = || (splitmix64(&mut s) >> 11) as f64 / (1u64 << 53) as f64 * 40.0 - 20.0;
            let mut src = Vec::new();
            let mut dst = Vec::new();
            for i in 0..200 {
                let p = Vector3::new(next(), next(), next() * 0.3);
                src.push(p);
                if i % 3 == 0 {
                    dst.push((truth * Point3::from(p)).coords + Vector3::new(0.01, -0.01, 0.005));
                } else {
                    dst.push(Vector3::new(next(), next(), next()));
                }
            }
            let r = ransac_rigid(&src, &dst, &RansacConfig::default()).expect("a third are inliers");
            prop_assert!(r.t_dst_src.rotation.angle_to(&truth.rotation) < 1e-3);
            prop_assert!((r.t_dst_src.translation.vector - truth.translation.vector).norm() < 0.05);
            prop_assert!(r.inliers.len() >= 60);
        }
    }

    #[test]
    fn pure_noise_has_no_solution() {
        let src: Vec<_> = (0..30)
            .map(|i| Vector3::new(f64::from(i), (i * i % 7) as f64, 0.0))
            .collect();
        let dst: Vec<_> = (0..30)
            .map(|i| {
                Vector3::new(
                    (i * 13 % 29) as f64 * 3.0,
                    -(i as f64),
                    5.0 * (i % 4) as f64,
                )
            })
            .collect();
        let config = RansacConfig {
            min_inliers: 8,
            ..RansacConfig::default()
        };
        assert!(ransac_rigid(&src, &dst, &config).is_none());
        assert!(ransac_rigid(&src[..2], &dst[..2], &config).is_none());
    }
}
