//! The calibration stage's settings: [`CalibrateConfig`], its defaults and its checks.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// Settings of the calibration stage; every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrateConfig {
    /// Frames averaged into the camera image (a static rig sees the same view in all).
    pub frames_to_average: usize,
    /// Pixel size of the feature views, degrees; None: the coarser of the camera's pixel and
    /// the scanner's sample spacing.
    pub feature_pixel_deg: Option<f64>,
    /// Field of view of each perspective view, degrees.
    pub view_fov_deg: f64,
    /// Smallest NCC of a putative cross-modal match.
    pub min_match_ncc: f32,
    /// RANSAC threshold on the rotation-only bearing error, degrees (it must absorb the
    /// parallax of the unknown translation).
    pub ransac_threshold_deg: f64,
    pub ransac_iterations: usize,
    /// How far from the yaw search's prediction a match may lie, degrees (it must cover the
    /// tilt between the sensors and the parallax of their baseline); 180 matches globally.
    pub prior_radius_deg: f64,
    /// Fewest RANSAC inliers accepted.
    pub min_matches: usize,
    /// Fewest aligned patches accepted in the refinement.
    pub min_refine_patches: usize,
    /// Smallest fraction of the tried patches that must align in the refinement: under a wrong
    /// estimate few do, so this rejects wrong answers.
    pub min_aligned_fraction: f64,
    /// Re-draw and re-align rounds per refinement level.
    pub refine_rounds: usize,
    /// Largest accepted 1σ of the rotation, degrees.
    pub max_sigma_rotation_deg: f64,
    /// Largest accepted 1σ of the translation, metres.
    pub max_sigma_translation_m: f64,
    /// The prior: the sensors' centres are at most this far apart, metres.
    pub max_baseline_m: f64,
}

impl Default for CalibrateConfig {
    fn default() -> Self {
        CalibrateConfig {
            frames_to_average: 8,
            feature_pixel_deg: None,
            view_fov_deg: 60.0,
            min_match_ncc: 0.5,
            ransac_threshold_deg: 3.0,
            ransac_iterations: 3000,
            prior_radius_deg: 10.0,
            min_matches: 12,
            min_refine_patches: 30,
            min_aligned_fraction: 0.2,
            refine_rounds: 4,
            max_sigma_rotation_deg: 0.5,
            max_sigma_translation_m: 0.05,
            max_baseline_m: 1.5,
        }
    }
}

impl CalibrateConfig {
    /// Checks the settings; the message names the bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(Error::config("calibrate", m));
        if self.frames_to_average == 0 {
            return bad("frames_to_average must be at least 1");
        }
        if self
            .feature_pixel_deg
            .is_some_and(|p| !(p.is_finite() && p > 0.0 && p < 10.0))
        {
            return bad("feature_pixel_deg must be in (0, 10)");
        }
        if !(self.view_fov_deg > 10.0 && self.view_fov_deg < 120.0) {
            return bad("view_fov_deg must be in (10, 120)");
        }
        if !(self.ransac_threshold_deg > 0.0 && self.ransac_threshold_deg < 30.0) {
            return bad("ransac_threshold_deg must be in (0, 30)");
        }
        if self.refine_rounds == 0 {
            return bad("refine_rounds must be at least 1");
        }
        if self.min_matches < 6 || self.min_refine_patches < 6 {
            return bad("min_matches and min_refine_patches must be at least 6");
        }
        if !(self.max_sigma_rotation_deg > 0.0
            && self.max_sigma_translation_m > 0.0
            && self.max_baseline_m > 0.0)
        {
            return bad("the sigma limits and max_baseline_m must be positive");
        }
        Ok(())
    }
}
