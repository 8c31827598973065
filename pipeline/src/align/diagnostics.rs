//! What an alignment returns: each pairwise registration ([`PairRegistration`]) with the
//! route it took ([`Route`]) and how each global route went ([`LandmarkRouteDiagnostics`],
//! [`GeometricRouteDiagnostics`]), and the whole [`Alignment`].

use super::icp::IcpResult;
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

/// The result of aligning several scans.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alignment {
    /// `t_first_scan`: maps scan k's frame into the first scan's frame (identity for k = 0).
    pub transforms: Vec<Isometry3<f64>>,
    /// The registration of scan k (k ≥ 1) and the scan it was registered to.
    pub pairs: Vec<Option<(usize, PairRegistration)>>,
    /// Seconds spent preparing each scan as a target (thinning, normals); 0 if never one.
    pub prepare_s: Vec<f64>,
    /// The same as process CPU seconds.
    #[serde(default)]
    pub prepare_cpu_s: Vec<Option<f64>>,
}
