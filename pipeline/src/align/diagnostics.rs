//! What an alignment returns: each pairwise registration ([`PairRegistration`]) with the
//! route it took ([`Route`]) and how each global route went ([`LandmarkRouteDiagnostics`],
//! [`GeometricRouteDiagnostics`]), the multiway solve's per pair and per scan report
//! ([`MultiwayDiagnostics`]), and the whole [`Alignment`].

use super::icp::IcpResult;
use super::pose_graph::EdgeVerdict;
use crate::pose::{Input, Pose, Reference};
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

/// The route a registration took.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Route {
    Landmarks,
    Geometric,
    /// ICP from a given initial transform.
    Guess,
}

/// How the landmark route went, and (judged under the final transform, whatever route gave
/// it) why: whether the scans share landmarks at all, and whether their descriptors agree.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LandmarkRouteDiagnostics {
    pub source_landmarks: usize,
    pub target_landmarks: usize,
    pub matches: usize,
    pub inliers: usize,
    pub rmse_m: f64,
    pub iterations: u32,
    /// Descriptor matches whose points lie within the landmark RANSAC's inlier distance of
    /// each other under the final transform.
    pub matches_agreeing: usize,
    /// Landmark pairs that are mutual nearest neighbours within that distance under the
    /// final transform: the same place seen by both scans, whatever their descriptors say.
    pub covisible: usize,
    /// Of those, pairs whose descriptors are also a match.
    pub covisible_matched: usize,
    /// Median Hamming distance (bits of 256) of the covisible pairs' descriptors.
    pub covisible_median_hamming: Option<u32>,
    /// Median over the covisible pairs of farther / nearer viewing distance: descriptors are
    /// sampled at a fixed angular size, so a ratio far from 1 changes what they see.
    pub covisible_median_distance_ratio: Option<f64>,
}

/// How the geometric route went.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GeometricRouteDiagnostics {
    pub source_points: usize,
    pub target_points: usize,
    pub source_features: usize,
    pub target_features: usize,
    pub matches: usize,
    pub inliers: usize,
    pub rmse_m: f64,
    pub iterations: u32,
    /// Every pair of points was a putative match (clouds too small for features).
    pub all_pairs: bool,
}

/// One pairwise registration and everything that explains it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairRegistration {
    /// Maps the source's frame into the target's.
    pub t_target_source: Isometry3<f64>,
    pub route: Route,
    pub landmarks: Option<LandmarkRouteDiagnostics>,
    pub geometric: Option<GeometricRouteDiagnostics>,
    pub icp: IcpResult,
    /// Share of the thinned source within the finest pairing distance whose point-to-plane
    /// residual is below `score_residual_m`: the agreement the route was chosen by.
    pub score: f64,
    /// Share of the thinned source the target's scanner saw through under the transform, plus
    /// the share of the target the source's saw through (the free-space check,
    /// `align::visibility`); `None` when the check is off or a cloud had too few points.
    #[serde(default)]
    pub free_space_conflicts: Option<f64>,
    /// The ICP pairing distance of the last stage, as resolved for these clouds.
    pub finest_pairing_m: f64,
    /// Seconds thinning the source for ICP (the target's share is in `prepare_s`).
    #[serde(default)]
    pub thin_s: f64,
    pub global_s: f64,
    pub icp_s: f64,
    /// The same three as process CPU seconds (None where the platform does not say).
    #[serde(default)]
    pub thin_cpu_s: Option<f64>,
    #[serde(default)]
    pub global_cpu_s: Option<f64>,
    #[serde(default)]
    pub icp_cpu_s: Option<f64>,
    pub notes: Vec<String>,
}

impl PairRegistration {
    /// The agreement registrations are ranked by: `score` less `weight` times the free-space
    /// conflicts.
    pub fn agreement(&self, weight: f64) -> f64 {
        self.score - weight * self.free_space_conflicts.unwrap_or(0.0)
    }
}

/// The result of aligning several scans.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alignment {
    /// `t_first_scan`: maps scan k's frame into the first scan's frame (identity for k = 0).
    pub transforms: Vec<Pose<Reference, Input>>,
    /// The registration of scan k (k ≥ 1) and the scan it was registered to.
    pub pairs: Vec<Option<(usize, PairRegistration)>>,
    /// Seconds spent preparing each scan as a target (thinning, normals); 0 if never one.
    pub prepare_s: Vec<f64>,
    /// The same as process CPU seconds.
    #[serde(default)]
    pub prepare_cpu_s: Vec<Option<f64>>,
    /// How the multiway solve went (three scans or more); `pairs` then names each scan's
    /// link in the spanning tree of the kept pairs.
    #[serde(default)]
    pub multiway: Option<MultiwayDiagnostics>,
}

/// One candidate pair of a multiway alignment: how it registered and what the graph made of
/// it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MultiwayPair {
    /// The scan registered onto (index, name)…
    pub target: usize,
    /// …and the scan registered.
    pub source: usize,
    pub target_name: String,
    pub source_name: String,
    /// Whether a route found the pair (false: it never entered the graph).
    pub registered: bool,
    pub route: Option<Route>,
    /// Share of the thinned source paired at the finest ICP distance.
    pub overlap: f64,
    /// RMS point-to-plane residual of the inliers at the pair's own registration, metres.
    pub residual_m: f64,
    /// Source points paired with a residual below `score_residual_m`.
    pub inliers: usize,
    /// The agreement the route was chosen by.
    pub score: f64,
    /// The free-space check's conflicts under the pair's registration (see
    /// [`PairRegistration::free_space_conflicts`]).
    #[serde(default)]
    pub free_space_conflicts: Option<f64>,
    /// `Σ JᵀJ` of the inliers (rows; `[ω, v]` about the target's centroid, target's axes).
    pub information: [[f64; 6]; 6],
    /// RMS normal displacement of the inliers between the pair's own transform and the
    /// graph's (metres).
    pub graph_displacement_m: Option<f64>,
    /// Its robust weight in the graph (1: full, near 0: no pull).
    pub weight: Option<f64>,
    /// Kept, kept as the only link of a scan, or cut.
    pub verdict: Option<EdgeVerdict>,
    /// Why, in words.
    pub reason: String,
    /// Registered again from the graph's prediction after a first cut.
    pub re_registered: bool,
    /// Found by prediction from the first poses (surveys beyond all pairs).
    pub loop_closure: bool,
    /// Inlier residual and count under the final joint poses.
    pub final_residual_m: Option<f64>,
    pub final_inliers: Option<usize>,
    /// The pair's own registration.
    pub t_target_source: Option<Isometry3<f64>>,
}

/// One scan of a multiway alignment: its pose and uncertainty.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MultiwayScan {
    pub name: String,
    /// `t_first_scan` as a `[w, x, y, z]` quaternion and a translation (metres).
    pub rotation_wxyz: [f64; 4],
    pub translation_m: [f64; 3],
    /// The thinned cloud's centroid in its own frame: the uncertainty turns about it.
    pub anchor_m: [f64; 3],
    /// One-sigma rotation about the scan's centroid (first scan's axes), degrees, and
    /// translation, metres, from the inverse of the graph's information (formal: pairs'
    /// residuals taken as independent). Zero for the first scan (the gauge).
    pub sigma_rotation_deg: Option<[f64; 3]>,
    pub sigma_translation_m: Option<[f64; 3]>,
    /// The whole 6 x 6 covariance of `[ω, v]` (rows).
    pub covariance: Option<[[f64; 6]; 6]>,
    /// Kept pairs the scan is in.
    pub pairs_kept: usize,
}

/// The multiway solve: every candidate pair and every scan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MultiwayDiagnostics {
    pub candidate_pairs: usize,
    pub registered_pairs: usize,
    pub cut_pairs: usize,
    pub graph_iterations: usize,
    pub graph_converged: bool,
    pub joint_rounds: usize,
    pub joint_iterations: usize,
    pub pairs: Vec<MultiwayPair>,
    pub scans: Vec<MultiwayScan>,
}
