//! What a calibration returns: the extrinsic with its covariance ([`Calibration`]), what the
//! stage did ([`CalibrationDiagnostics`], for diagnostics.json) and the matches to draw
//! ([`MatchPicture`]).

use super::pinhole::Camera;
use super::views::Plane;
use crate::pose::{self, Pose};
use serde::Serialize;

/// A match drawn in the pictures: positions on the laser panorama (in L) and the camera image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MatchPicture {
    pub laser_uv: [f64; 2],
    pub camera_uv: [f64; 2],
    pub inlier: bool,
}

/// What the calibration did, for diagnostics.json.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct CalibrationDiagnostics {
    pub camera_model: String,
    pub frames_averaged: usize,
    pub started_from_init: bool,
    pub feature_pixel_deg: f64,
    /// Yaw between the sensors found by panorama correlation, and its correlation.
    pub yaw_deg: f64,
    pub yaw_score: f64,
    pub laser_features: usize,
    pub camera_features: usize,
    /// Mutual-best cross-modal matches before RANSAC.
    pub matches_before_ransac: usize,
    /// RANSAC (rotation) inliers.
    pub matches_after_ransac: usize,
    /// Inliers of the 6-DoF feature solution after guided matching.
    pub matches_final: usize,
    /// Aligned patches in the last refinement round.
    pub refine_patches: usize,
    pub refine_rounds: usize,
    /// Fraction of the tried patches that aligned in the last round.
    pub refine_aligned_fraction: f64,
    pub residual_rms_deg: f64,
    pub residual_median_deg: f64,
    /// 1σ of the rotation (largest axis), degrees.
    pub sigma_rotation_deg: f64,
    /// 1σ of the translation (largest axis), metres.
    pub sigma_translation_m: f64,
    /// Condition number of the information matrix (translation scaled by the median range).
    pub condition: f64,
    /// The dense search by gradient orientation, when the patches disagreed under the first
    /// estimate.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gradient_search: Option<super::gradient_orientation::GradientSearch>,
    pub warnings: Vec<String>,
    pub seconds: f64,
}

/// The calibration's result: the extrinsic, its diagnostics and the images to draw.
#[derive(Debug, Clone)]
pub struct Calibration {
    /// `p_C = R p_L + T`.
    pub extrinsic_camera_scanner: Pose<pose::Camera, pose::Scanner>,
    /// 6x6 covariance of `[ω, v]` (rad², m²).
    pub covariance: nalgebra::Matrix6<f64>,
    pub diagnostics: CalibrationDiagnostics,
    pub matches: Vec<MatchPicture>,
    /// The laser's reflectance panorama in L (intensity in [0, 1]).
    pub reflectance_panorama: Plane,
    /// The (averaged) camera image, grey in [0, 1].
    pub camera_image: Plane,
    pub camera: Camera,
}
