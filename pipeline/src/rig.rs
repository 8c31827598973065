//! rig.json: the sensor models of a capture, its extrinsic (when known), the camera's clock
//! offset and exposure. Parsed and validated once; every stage reads this typed form.

use crate::error::{Error, Result};
use crate::geometry::{isometry_from_wxyz, isometry_to_wxyz};
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The extrinsic on disk: `p_C = R p_L + T` (the paper's Eq. 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Extrinsic {
    /// R as a unit quaternion `[w, x, y, z]`.
    pub rotation_wxyz: [f64; 4],
    /// T in metres.
    pub translation_m: [f64; 3],
}

impl Extrinsic {
    /// The transform from the scanner frame L into the camera frame C.
    pub fn camera_from_scanner(&self) -> Isometry3<f64> {
        isometry_from_wxyz(self.rotation_wxyz, self.translation_m)
    }

    /// The on-disk form of a transform from L into C.
    pub fn from_isometry(extrinsic_camera_scanner: &Isometry3<f64>) -> Self {
        let (rotation_wxyz, translation_m) = isometry_to_wxyz(extrinsic_camera_scanner);
        Extrinsic {
            rotation_wxyz,
            translation_m,
        }
    }
}

/// The camera's projection model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "snake_case")]
pub enum CameraModel {
    /// A full equirectangular panorama (DESIGN §2), 2:1.
    Equirectangular { width: u32, height: u32 },
    /// A perspective camera with Brown–Conrady distortion `[k1, k2, p1, p2, k3]`.
    Pinhole {
        width: u32,
        height: u32,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        #[serde(default)]
        distortion: [f64; 5],
    },
}

impl CameraModel {
    /// Image size in pixels (width, height).
    pub fn size(&self) -> (u32, u32) {
        match *self {
            CameraModel::Equirectangular { width, height } => (width, height),
            CameraModel::Pinhole { width, height, .. } => (width, height),
        }
    }
}

/// The scanner's sampling pattern, needed to give per-point times to a structured scan that has
/// row/column indices but no timestamps: `t = start_time_s + (column + row / rows) * period`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScannerModel {
    /// Points per vertical profile (rows of the structured grid).
    pub points_per_profile: u32,
    /// Number of profiles (columns) in a full scan.
    pub profiles: u32,
    /// Seconds between the starts of consecutive profiles.
    pub profile_period_s: f64,
    /// Time of the first point of the first profile, when the scan itself carries no time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_time_s: Option<f64>,
    /// Largest mirror angle from the zenith, either side, in degrees (the blocked cone is below).
    #[serde(default = "default_mirror_limit_deg")]
    pub mirror_limit_deg: f64,
    /// Head rotation over the whole scan, in degrees (about 180: each profile covers both sides).
    #[serde(default = "default_head_sweep_deg")]
    pub head_sweep_deg: f64,
}

fn default_mirror_limit_deg() -> f64 {
    160.0
}

fn default_head_sweep_deg() -> f64 {
    180.0
}

/// Everything rig.json says about a capture's sensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rig {
    /// Format marker, `flyscan-rig/1`.
    #[serde(default = "default_format")]
    pub format: String,
    pub camera: CameraModel,
    pub scanner: ScannerModel,
    /// Known extrinsic; absent when the rig must be calibrated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extrinsic: Option<Extrinsic>,
    /// Added to every frame time to put it on the scanner's clock.
    #[serde(default)]
    pub camera_time_offset_s: f64,
    /// Default exposure of a frame, when frames.csv gives none.
    pub exposure_s: f64,
}

fn default_format() -> String {
    RIG_FORMAT.to_string()
}

/// The format marker written into every rig.json.
pub const RIG_FORMAT: &str = "flyscan-rig/1";

impl Rig {
    /// Reads and validates rig.json.
    pub fn read(path: &Path) -> Result<Rig> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let rig: Rig = serde_json::from_str(&text)
            .map_err(|e| Error::invalid(path, format!("not a valid rig file: {e}")))?;
        rig.validate().map_err(|m| Error::invalid(path, m))?;
        Ok(rig)
    }

    /// Writes rig.json (pretty JSON), atomically: a temporary file renamed into place.
    pub fn write(&self, path: &Path) -> Result<()> {
        let text =
            serde_json::to_string_pretty(self).map_err(|e| Error::invalid(path, e.to_string()))?;
        crate::formats::write_atomically(path, text.as_bytes())
    }

    /// Checks the rules a rig must satisfy; the message says which one failed.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.format != RIG_FORMAT {
            return Err(format!(
                "format is {:?}, expected {RIG_FORMAT:?}",
                self.format
            ));
        }
        let (w, h) = self.camera.size();
        if w == 0 || h == 0 {
            return Err("camera size must be positive".into());
        }
        if let CameraModel::Equirectangular { width, height } = self.camera
            && width != 2 * height
        {
            return Err(format!(
                "equirectangular camera must be 2:1, got {width}x{height}"
            ));
        }
        if !(self.exposure_s.is_finite() && self.exposure_s > 0.0) {
            return Err(format!(
                "exposure_s must be positive, got {}",
                self.exposure_s
            ));
        }
        if !self.camera_time_offset_s.is_finite() {
            return Err("camera_time_offset_s must be finite".into());
        }
        let s = &self.scanner;
        if s.points_per_profile == 0 || s.profiles == 0 {
            return Err("scanner points_per_profile and profiles must be positive".into());
        }
        if !(s.profile_period_s.is_finite() && s.profile_period_s > 0.0) {
            return Err("scanner profile_period_s must be positive".into());
        }
        if let Some(ex) = &self.extrinsic {
            let q = ex.rotation_wxyz;
            let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
            if !(n.is_finite() && (n - 1.0).abs() < 1e-3) {
                return Err(format!(
                    "extrinsic rotation_wxyz must be a unit quaternion, norm {n}"
                ));
            }
            if ex.translation_m.iter().any(|v| !v.is_finite()) {
                return Err("extrinsic translation_m must be finite".into());
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rig() -> Rig {
        Rig {
            format: RIG_FORMAT.into(),
            camera: CameraModel::Equirectangular {
                width: 512,
                height: 256,
            },
            scanner: ScannerModel {
                points_per_profile: 256,
                profiles: 120,
                profile_period_s: 5.0 / 120.0,
                start_time_s: None,
                mirror_limit_deg: 160.0,
                head_sweep_deg: 180.0,
            },
            extrinsic: Some(Extrinsic {
                rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                translation_m: [0.1, 0.0, -0.2],
            }),
            camera_time_offset_s: 0.0,
            exposure_s: 0.01,
        }
    }

    #[test]
    fn round_trip_and_shape() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("rig.json");
        rig().write(&path).expect("write");
        let text = std::fs::read_to_string(&path).expect("read");
        let v: serde_json::Value = serde_json::from_str(&text).expect("json");
        assert_eq!(v["extrinsic"]["translation_m"][2], -0.2);
        assert_eq!(v["camera"]["model"], "equirectangular");
        assert_eq!(Rig::read(&path).expect("read back"), rig());
    }

    #[test]
    fn rejects_bad_rigs() {
        let mut r = rig();
        r.camera = CameraModel::Equirectangular {
            width: 500,
            height: 256,
        };
        assert!(r.validate().unwrap_err().contains("2:1"));
        let mut r = rig();
        r.extrinsic = Some(Extrinsic {
            rotation_wxyz: [2.0, 0.0, 0.0, 0.0],
            translation_m: [0.0; 3],
        });
        assert!(r.validate().unwrap_err().contains("unit quaternion"));
    }
}
