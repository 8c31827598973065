//! rig.json: the sensor models of a capture, its extrinsic (when known), the camera's clock
//! offset and exposure. Parsed and validated once; every stage reads this typed form.

use crate::error::{Error, Result};
use crate::pose::{Camera, Pose, Scanner};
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
    pub fn camera_from_scanner(&self) -> Pose<Camera, Scanner> {
        Pose::from_wxyz(self.rotation_wxyz, self.translation_m)
    }

    /// The on-disk form of a transform from L into C.
    pub fn from_pose(extrinsic_camera_scanner: &Pose<Camera, Scanner>) -> Self {
        let (rotation_wxyz, translation_m) = extrinsic_camera_scanner.to_wxyz();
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

/// The scanner's sampling pattern, needed only to give per-point times to a structured scan
/// that has row/column indices but no timestamps: `t = t0 + (column + row / rows) * period`.
/// Every field is optional: what the scan itself says (its grid from the row/column indices,
/// its time span from an E57 `acquisitionStart`/`acquisitionEnd`) fills the rest
/// ([`ScanGrid::resolve`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ScannerModel {
    /// Points per vertical profile (rows of the structured grid); default: the largest row
    /// index plus one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub points_per_profile: Option<u32>,
    /// Number of profiles (columns) in a full scan; default: the largest column index plus one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub profiles: Option<u32>,
    /// Seconds between the starts of consecutive profiles; default: the scan's acquisition
    /// span divided by the profiles.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub profile_period_s: Option<f64>,
    /// Time of the first point of the first profile, when the scan itself carries no time;
    /// default: the scan's acquisition start.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_time_s: Option<f64>,
    /// Largest mirror angle from the zenith, either side, in degrees (the blocked cone is below).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mirror_limit_deg: Option<f64>,
    /// Head rotation over the whole scan, in degrees (about 180: each profile covers both sides).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head_sweep_deg: Option<f64>,
}

/// The mirror limit of DESIGN §2's scanner when rig.json gives none, degrees.
pub const DEFAULT_MIRROR_LIMIT_DEG: f64 = 160.0;
/// The head sweep of DESIGN §2's scanner when rig.json gives none, degrees.
pub const DEFAULT_HEAD_SWEEP_DEG: f64 = 180.0;

impl ScannerModel {
    /// The angular sample spacing, degrees (the coarser of the mirror step and the head step),
    /// when the grid's size is known from rig.json.
    pub fn sample_spacing_deg(&self) -> Option<f64> {
        let rows = f64::from(self.points_per_profile?);
        let cols = f64::from(self.profiles?);
        let mirror = self.mirror_limit_deg.unwrap_or(DEFAULT_MIRROR_LIMIT_DEG);
        let head = self.head_sweep_deg.unwrap_or(DEFAULT_HEAD_SWEEP_DEG);
        Some((2.0 * mirror / rows).max(head / cols))
    }
}

/// A structured scan's timing, fully resolved from rig.json and the scan's own data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanGrid {
    pub rows: u32,
    pub profiles: u32,
    pub profile_period_s: f64,
    pub start_time_s: f64,
}

impl ScanGrid {
    /// Resolves the grid of a scan without per-point time: rig.json's scanner section first,
    /// then the scan's row/column indices and acquisition span. The error names the field
    /// that neither gives.
    pub fn resolve(
        scanner: Option<&ScannerModel>,
        rows: &[u32],
        columns: &[u32],
        acquisition_s: Option<(f64, f64)>,
    ) -> std::result::Result<ScanGrid, &'static str> {
        let s = scanner.cloned().unwrap_or_default();
        let max_row = rows.iter().copied().max();
        let max_col = columns.iter().copied().max();
        let rows_n = s
            .points_per_profile
            .or(max_row.map(|r| r.saturating_add(1)))
            .ok_or("scanner.points_per_profile")?;
        let profiles = s
            .profiles
            .or(max_col.map(|c| c.saturating_add(1)))
            .ok_or("scanner.profiles")?;
        let start_time_s = s
            .start_time_s
            .or(acquisition_s.map(|(a, _)| a))
            .ok_or("scanner.start_time_s")?;
        let profile_period_s = match (s.profile_period_s, acquisition_s) {
            (Some(p), _) => p,
            (None, Some((a, b))) if b > a => (b - a) / f64::from(profiles),
            _ => return Err("scanner.profile_period_s"),
        };
        Ok(ScanGrid {
            rows: rows_n,
            profiles,
            profile_period_s,
            start_time_s,
        })
    }

    /// `t = t0 + (column + row / rows) * period` (DESIGN §2).
    pub fn time_of(&self, row: u32, column: u32) -> f64 {
        self.start_time_s
            + (f64::from(column) + f64::from(row) / f64::from(self.rows)) * self.profile_period_s
    }
}

/// Everything rig.json says about a capture's sensors. Every section is optional (DESIGN §3):
/// the file holds what the user knows, `{}` is a valid rig, and each step asks only for what
/// it uses (see [`crate::error::Error::RigNeeds`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rig {
    /// Format marker, `flyscan-rig/1`.
    #[serde(default = "default_format")]
    pub format: String,
    /// The camera model; needed where frames are read, and then its size can come from the
    /// first frame (an equirectangular 2:1 panorama needs nothing else).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraModel>,
    /// The scanner's grid and period; needed only for a scan without per-point time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scanner: Option<ScannerModel>,
    /// Known extrinsic; absent when the rig must be calibrated (or has no camera).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extrinsic: Option<Extrinsic>,
    /// Added to every frame time to put it on the scanner's clock.
    #[serde(default)]
    pub camera_time_offset_s: f64,
    /// Default exposure of a frame, when frames.csv gives none; needed only where frame times
    /// matter (rectification).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposure_s: Option<f64>,
}

impl Default for Rig {
    /// The empty rig, `{}`: nothing known.
    fn default() -> Self {
        Rig {
            format: default_format(),
            camera: None,
            scanner: None,
            extrinsic: None,
            camera_time_offset_s: 0.0,
            exposure_s: None,
        }
    }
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

    /// Checks the rules a rig must satisfy (for the sections it has); the message says which
    /// one failed.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.format != RIG_FORMAT {
            return Err(format!(
                "format is {:?}, expected {RIG_FORMAT:?}",
                self.format
            ));
        }
        if let Some(camera) = &self.camera {
            let (w, h) = camera.size();
            if w == 0 || h == 0 {
                return Err("camera size must be positive".into());
            }
            if let CameraModel::Equirectangular { width, height } = *camera
                && width != 2 * height
            {
                return Err(format!(
                    "equirectangular camera must be 2:1, got {width}x{height}"
                ));
            }
        }
        if let Some(e) = self.exposure_s
            && !(e.is_finite() && e > 0.0)
        {
            return Err(format!("exposure_s must be positive, got {e}"));
        }
        if !self.camera_time_offset_s.is_finite() {
            return Err("camera_time_offset_s must be finite".into());
        }
        if let Some(s) = &self.scanner {
            if s.points_per_profile == Some(0) || s.profiles == Some(0) {
                return Err("scanner points_per_profile and profiles must be positive".into());
            }
            if s.profile_period_s
                .is_some_and(|p| !(p.is_finite() && p > 0.0))
            {
                return Err("scanner profile_period_s must be positive".into());
            }
            if s.start_time_s.is_some_and(|t| !t.is_finite()) {
                return Err("scanner start_time_s must be finite".into());
            }
            if s.mirror_limit_deg
                .is_some_and(|m| !(m.is_finite() && m > 0.0 && m <= 180.0))
            {
                return Err("scanner mirror_limit_deg must be in (0, 180]".into());
            }
            if s.head_sweep_deg
                .is_some_and(|m| !(m.is_finite() && m > 0.0 && m <= 360.0))
            {
                return Err("scanner head_sweep_deg must be in (0, 360]".into());
            }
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
            camera: Some(CameraModel::Equirectangular {
                width: 512,
                height: 256,
            }),
            scanner: Some(ScannerModel {
                points_per_profile: Some(256),
                profiles: Some(120),
                profile_period_s: Some(5.0 / 120.0),
                start_time_s: None,
                mirror_limit_deg: Some(160.0),
                head_sweep_deg: Some(180.0),
            }),
            extrinsic: Some(Extrinsic {
                rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                translation_m: [0.1, 0.0, -0.2],
            }),
            camera_time_offset_s: 0.0,
            exposure_s: Some(0.01),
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
        r.camera = Some(CameraModel::Equirectangular {
            width: 500,
            height: 256,
        });
        assert!(r.validate().unwrap_err().contains("2:1"));
        let mut r = rig();
        r.extrinsic = Some(Extrinsic {
            rotation_wxyz: [2.0, 0.0, 0.0, 0.0],
            translation_m: [0.0; 3],
        });
        assert!(r.validate().unwrap_err().contains("unit quaternion"));
    }

    #[test]
    fn every_section_is_optional() {
        let empty: Rig = serde_json::from_str("{}").expect("{} is a rig");
        assert_eq!(empty, Rig::default());
        assert!(empty.validate().is_ok());
        let text =
            r#"{"extrinsic": {"rotation_wxyz": [1, 0, 0, 0], "translation_m": [0, 0, 0.1]}}"#;
        let only: Rig = serde_json::from_str(text).expect("extrinsic-only rig");
        assert!(only.validate().is_ok());
        assert!(only.camera.is_none() && only.scanner.is_none() && only.exposure_s.is_none());
        assert_eq!(only.extrinsic.map(|e| e.translation_m[2]), Some(0.1));
        // A partial scanner section is fine; bad values in it are not.
        let partial: Rig =
            serde_json::from_str(r#"{"scanner": {"profile_period_s": 0.5}}"#).expect("partial");
        assert!(partial.validate().is_ok());
        let bad: Rig =
            serde_json::from_str(r#"{"scanner": {"profile_period_s": -1}}"#).expect("parses");
        assert!(bad.validate().unwrap_err().contains("profile_period_s"));
        // Writing `{}` back writes no section it did not have.
        let v = serde_json::to_value(&empty).expect("json");
        assert!(v.get("camera").is_none() && v.get("scanner").is_none());
    }

    #[test]
    fn grid_comes_from_the_indices_and_the_time_span() {
        let rows = [0, 1, 2, 3, 0, 1, 2, 3];
        let cols = [0, 0, 0, 0, 1, 1, 1, 1];
        // Two profiles over 10 s starting at 100 s.
        let g = ScanGrid::resolve(None, &rows, &cols, Some((100.0, 110.0))).expect("grid");
        assert_eq!((g.rows, g.profiles), (4, 2));
        assert!((g.profile_period_s - 5.0).abs() < 1e-12);
        assert!((g.time_of(2, 1) - (100.0 + 1.5 * 5.0)).abs() < 1e-12);
        // The rig's values win over the data's.
        let s = ScannerModel {
            points_per_profile: Some(8),
            profile_period_s: Some(1.0),
            ..Default::default()
        };
        let g = ScanGrid::resolve(Some(&s), &rows, &cols, Some((100.0, 110.0))).expect("grid");
        assert_eq!(g.rows, 8);
        assert_eq!(g.profile_period_s, 1.0);
        // Without a time span the start and the period must come from the rig.
        assert_eq!(
            ScanGrid::resolve(None, &rows, &cols, None),
            Err("scanner.start_time_s")
        );
        let s = ScannerModel {
            start_time_s: Some(3.0),
            ..Default::default()
        };
        assert_eq!(
            ScanGrid::resolve(Some(&s), &rows, &cols, None),
            Err("scanner.profile_period_s")
        );
    }

    #[test]
    fn spacing_needs_the_grid_size() {
        let mut s = ScannerModel::default();
        assert_eq!(s.sample_spacing_deg(), None);
        s.points_per_profile = Some(320);
        s.profiles = Some(360);
        // 2 * 160 / 320 = 1 degree per row, 180 / 360 = 0.5 per column.
        assert_eq!(s.sample_spacing_deg(), Some(1.0));
    }
}
