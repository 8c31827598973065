//! RANSAC over putative 3D–3D correspondences with the closed-form Umeyama fit as its minimal
//! solver (three pairs), shared by both global routes: landmarks matched by descriptor and
//! FPFH matches. A sample is checked before it is solved: pairwise distances must agree
//! between the two sides (a rigid motion keeps them), which rejects most bad samples for the
//! price of three subtractions. The search itself is the estimator core's
//! ([`crate::estimate::ransac`]): seeded, in parallel blocks merged in order, so results do not
//! depend on threads.

use crate::estimate::{Estimator, RansacSettings, Refit, Stream, ransac};
use crate::rigid_fit::umeyama;
use nalgebra::{Isometry3, Point3, Vector3};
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

/// The 3-point rigid solver over putative pairs `src[i] ↔ dst[i]`; residuals are squared
/// distances (m²).
struct RigidPairs<'a> {
    src: &'a [Vector3<f64>],
    dst: &'a [Vector3<f64>],
    edge_ratio: f64,
    min_edge2: f64,
}

impl Estimator for RigidPairs<'_> {
    type Model = Isometry3<f64>;
    const SAMPLE_SIZE: usize = 3;

    fn len(&self) -> usize {
        self.src.len().min(self.dst.len())
    }

    /// Corresponding sample edges long enough and of about the same length.
    fn admissible(&self, s: &[usize]) -> bool {
        let (a, b, c) = (s[0], s[1], s[2]);
        [(a, b), (b, c), (a, c)].into_iter().all(|(i, j)| {
            let ds = (self.src[i] - self.src[j]).norm_squared();
            let dd = (self.dst[i] - self.dst[j]).norm_squared();
            let short = ds < self.min_edge2 || dd < self.min_edge2;
            let unequal = (ds.min(dd) / ds.max(dd)).sqrt() < self.edge_ratio;
            !(short || unequal)
        })
    }

    fn fit(&self, s: &[usize]) -> Option<Isometry3<f64>> {
        let (a, b, c) = (s[0], s[1], s[2]);
        umeyama(
            &[self.src[a], self.src[b], self.src[c]],
            &[self.dst[a], self.dst[b], self.dst[c]],
        )
    }

    fn residual(&self, t: &Isometry3<f64>, i: usize) -> f64 {
        ((t * Point3::from(self.src[i])).coords - self.dst[i]).norm_squared()
    }

    fn refit(&self, inliers: &[usize]) -> Option<Isometry3<f64>> {
        let s: Vec<_> = inliers.iter().map(|&i| self.src[i]).collect();
        let d: Vec<_> = inliers.iter().map(|&i| self.dst[i]).collect();
        umeyama(&s, &d)
    }
}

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
    let estimator = RigidPairs {
        src,
        dst,
        edge_ratio: config.edge_ratio,
        min_edge2: config.min_edge_m * config.min_edge_m,
    };
    let settings = RansacSettings {
        threshold: config.inlier_m * config.inlier_m,
        max_hypotheses: config.max_iterations,
        confidence: config.confidence,
        min_inliers: config.min_inliers.max(3),
        seed: config.seed,
        stream: Stream::PerHypothesis,
        // Twice: the refit can gather a few more.
        refit: Refit::WhileNoLoss { rounds: 2 },
    };
    let c = ransac(&estimator, &settings)?;
    let t = c.model;
    let inliers = c.inliers;
    let rmse = (inliers
        .iter()
        .map(|&i| estimator.residual(&t, i))
        .sum::<f64>()
        / inliers.len() as f64)
        .sqrt();
    Some(RansacResult {
        t_dst_src: t,
        inliers,
        rmse_m: rmse,
        iterations: c.hypotheses,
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
            let mut rng = crate::estimate::SplitMix64::new(seed);
            let mut next = || rng.uniform() * 40.0 - 20.0;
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
