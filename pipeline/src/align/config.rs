//! The alignment stage's settings: which global route to take ([`AlignRoute`]), the
//! geometric fallback's settings ([`GeometricConfig`]) and the whole [`AlignConfig`], with
//! their defaults and checks.

use super::icp::IcpConfig;
use super::matching::MatchConfig;
use super::multiway::MultiwayConfig;
use super::ransac::RansacConfig;
use super::visibility::FreeSpaceConfig;
use crate::config::Rules;
use crate::error::Result;
use serde::{Deserialize, Serialize};

/// Which global registration to use (one definition, shared with the wire and the command
/// line).
pub use flyscan_layout::AlignRoute;

/// Settings of the geometric fallback (the lengths follow Open3D's global-registration
/// recipe: normals at 2, features at 5, inliers at 1.5 voxels).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GeometricConfig {
    /// Voxel of the clouds features are computed on.
    pub voxel_m: f64,
    pub normal_radius_voxels: f64,
    pub feature_radius_voxels: f64,
    pub max_feature_neighbours: usize,
    /// The voxel is at least this many target point spacings (sparse clouds, e.g. airborne
    /// lidar at a metre, need coarser features); lengths in voxels and the RANSAC distances
    /// scale with it.
    pub voxel_spacings: f64,
    /// The voxel is at most this fraction of the smaller cloud's largest side (a scan of a
    /// room needs finer features than one of a building), unless `voxel_spacings` wants more.
    pub max_voxel_fraction: f64,
    pub ransac: RansacConfig,
}

impl Default for GeometricConfig {
    fn default() -> Self {
        GeometricConfig {
            voxel_m: 0.5,
            normal_radius_voxels: 2.0,
            feature_radius_voxels: 5.0,
            max_feature_neighbours: 100,
            voxel_spacings: 1.0,
            max_voxel_fraction: 0.025,
            ransac: RansacConfig {
                inlier_m: 0.75,
                min_edge_m: 1.0,
                min_inliers: 10,
                max_iterations: 100_000,
                confidence: 0.999,
                ..RansacConfig::default()
            },
        }
    }
}

/// Settings of alignment, stored with every result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AlignConfig {
    pub route: AlignRoute,
    /// Voxel the clouds are thinned to for ICP (0 = every point).
    pub icp_voxel_m: f64,
    /// Normals of the ICP target: at most this many neighbours…
    pub normal_neighbours: usize,
    /// …within this radius; and never fewer than `normal_spacings` target point spacings.
    pub normal_radius_m: f64,
    pub normal_spacings: f64,
    /// The finest ICP pairing distance is at least this many target point spacings (a sparse
    /// cloud's nearest neighbour on the same plane lies that far).
    pub icp_spacings: f64,
    /// Landmarks whose pairs disagree by more than this are not used.
    pub max_landmark_spread_m: f64,
    pub matching: MatchConfig,
    pub landmark_ransac: RansacConfig,
    pub geometric: GeometricConfig,
    pub icp: IcpConfig,
    /// A point agrees with the target when its point-to-plane residual is below this.
    pub score_residual_m: f64,
    /// Smallest agreement (share of the thinned source) for a result to count as found.
    pub min_score: f64,
    /// Distinct hypotheses each global route hands to ICP (sequential RANSAC).
    pub hypotheses: usize,
    /// Clouds of at most this many points skip features: every pair is a putative match.
    pub all_pairs_max_points: usize,
    /// Frames tracked in a static capture for its landmarks.
    pub static_tracked_frames: usize,
    /// Track a rectify output's capture again when it has no landmarks.bin (e.g. it was
    /// rectified with a given trajectory).
    pub retrack_missing: bool,
    /// Three scans or more: the pair graph and the joint solve.
    pub multiway: MultiwayConfig,
    /// Hypotheses are ranked by their agreement less their free-space conflicts.
    pub free_space: FreeSpaceConfig,
}

impl Default for AlignConfig {
    fn default() -> Self {
        AlignConfig {
            route: AlignRoute::Auto,
            icp_voxel_m: 0.05,
            normal_neighbours: 20,
            normal_radius_m: 1.0,
            normal_spacings: 4.0,
            icp_spacings: 2.0,
            max_landmark_spread_m: 0.5,
            matching: MatchConfig::default(),
            landmark_ransac: RansacConfig::default(),
            geometric: GeometricConfig::default(),
            icp: IcpConfig::default(),
            score_residual_m: 0.05,
            min_score: 0.2,
            hypotheses: 4,
            all_pairs_max_points: 64,
            static_tracked_frames: 4,
            retrack_missing: true,
            multiway: MultiwayConfig::default(),
            free_space: FreeSpaceConfig::default(),
        }
    }
}

impl AlignConfig {
    /// Checks every setting; the error names it.
    pub fn validate(&self) -> Result<()> {
        let r = Rules::new("align");
        r.non_negative("icp_voxel_m", self.icp_voxel_m)?;
        r.at_least("normal_neighbours", self.normal_neighbours, 3)?;
        r.positive("normal_radius_m", self.normal_radius_m)?;
        r.non_negative("normal_spacings", self.normal_spacings)?;
        r.non_negative("icp_spacings", self.icp_spacings)?;
        r.positive("max_landmark_spread_m", self.max_landmark_spread_m)?;
        r.positive("score_residual_m", self.score_residual_m)?;
        r.within("min_score", self.min_score, 0.0, 1.0)?;
        r.at_least("hypotheses", self.hypotheses, 1)?;
        r.at_least("static_tracked_frames", self.static_tracked_frames, 1)?;
        r.within("matching.ratio", self.matching.ratio, 0.0, 1.0)?;
        if self.matching.max_hamming > 256 {
            return Err(r.fail(format!(
                "matching.max_hamming must be at most 256 bits, got {}",
                self.matching.max_hamming
            )));
        }
        validate_ransac(r, "landmark_ransac", &self.landmark_ransac)?;
        let g = &self.geometric;
        r.positive("geometric.voxel_m", g.voxel_m)?;
        r.positive("geometric.normal_radius_voxels", g.normal_radius_voxels)?;
        r.positive("geometric.feature_radius_voxels", g.feature_radius_voxels)?;
        r.at_least(
            "geometric.max_feature_neighbours",
            g.max_feature_neighbours,
            3,
        )?;
        r.positive("geometric.voxel_spacings", g.voxel_spacings)?;
        r.within(
            "geometric.max_voxel_fraction",
            g.max_voxel_fraction,
            1e-6,
            1.0,
        )?;
        validate_ransac(r, "geometric.ransac", &g.ransac)?;
        let i = &self.icp;
        r.positive("icp.max_correspondence_m", i.max_correspondence_m)?;
        r.positive("icp.min_correspondence_m", i.min_correspondence_m)?;
        if i.min_correspondence_m > i.max_correspondence_m {
            return Err(r.fail("icp.min_correspondence_m exceeds icp.max_correspondence_m"));
        }
        r.positive("icp.kernel_fraction", i.kernel_fraction)?;
        r.at_least(
            "icp.max_iterations_per_stage",
            i.max_iterations_per_stage as usize,
            1,
        )?;
        r.positive("icp.converged_rotation_rad", i.converged_rotation_rad)?;
        r.positive("icp.converged_translation_m", i.converged_translation_m)?;
        let f = &self.free_space;
        r.non_negative("free_space.weight", f.weight)?;
        r.non_negative("free_space.margin_m", f.margin_m)?;
        r.within("free_space.margin_fraction", f.margin_fraction, 0.0, 1.0)?;
        r.positive("free_space.resolution_spacings", f.resolution_spacings)?;
        r.within(
            "free_space.min_resolution_deg",
            f.min_resolution_deg,
            0.1,
            90.0,
        )?;
        r.within(
            "free_space.max_resolution_deg",
            f.max_resolution_deg,
            0.1,
            90.0,
        )?;
        r.at_least("free_space.max_points", f.max_points, 1)?;
        let m = &self.multiway;
        r.at_least("multiway.all_pairs_max_scans", m.all_pairs_max_scans, 2)?;
        r.at_least("multiway.window", m.window, 1)?;
        r.within("multiway.loop_overlap", m.loop_overlap, 0.0, 1.0)?;
        r.positive("multiway.occupancy_voxel_m", m.occupancy_voxel_m)?;
        r.at_least("multiway.min_inliers", m.min_inliers, 6)?;
        r.positive("multiway.graph.scale_m", m.graph.scale_m)?;
        r.within(
            "multiway.graph.prune_weight",
            m.graph.prune_weight,
            0.0,
            1.0,
        )?;
        r.positive("multiway.graph.min_sigma_m", m.graph.min_sigma_m)?;
        r.at_least("multiway.graph.max_iterations", m.graph.max_iterations, 1)?;
        r.positive("multiway.graph.annealing_factor", m.graph.annealing_factor)?;
        r.at_least(
            "multiway.joint.iterations_per_round",
            m.joint.iterations_per_round,
            1,
        )?;
        r.at_least(
            "multiway.joint.max_points_per_pair",
            m.joint.max_points_per_pair,
            6,
        )?;
        r.positive(
            "multiway.joint.converged_translation_m",
            m.joint.converged_translation_m,
        )?;
        r.positive(
            "multiway.joint.converged_rotation_rad",
            m.joint.converged_rotation_rad,
        )
    }
}

fn validate_ransac(r: Rules, name: &str, c: &RansacConfig) -> Result<()> {
    r.positive(&format!("{name}.inlier_m"), c.inlier_m)?;
    r.at_least(
        &format!("{name}.max_iterations"),
        c.max_iterations as usize,
        1,
    )?;
    r.within(&format!("{name}.confidence"), c.confidence, 0.0, 1.0)?;
    r.within(&format!("{name}.edge_ratio"), c.edge_ratio, 0.0, 1.0)?;
    r.non_negative(&format!("{name}.min_edge_m"), c.min_edge_m)?;
    r.at_least(&format!("{name}.min_inliers"), c.min_inliers, 3)
}
