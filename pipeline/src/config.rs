//! The one configuration root: every stage's settings as a section of [`Config`], read once,
//! checked as a whole before any stage runs (a bad motion setting fails before tracking spends
//! a minute), and saved with every result and job so that a run can be repeated.
//!
//! Every section refuses unknown fields (a misspelt setting is an error, not a silent
//! default) and every missing field takes its default, so `{}` is the default configuration
//! and a file need only name what it changes.

use crate::align::AlignConfig;
use crate::associate::AssociateConfig;
use crate::baselines::BaselineConfig;
use crate::calibrate::CalibrateConfig;
use crate::compare::CompareConfig;
use crate::error::{Error, Result};
use crate::motion::MotionConfig;
use crate::rectify::RectifyConfig;
use crate::track::TrackConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Settings of every stage, nested under one root.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Target-free calibration (Eq. 2).
    pub calibrate: CalibrateConfig,
    /// KLT tracking over the panoramas (§3.3.1).
    pub track: TrackConfig,
    /// 2D-3D association (Eq. 3) and its outlier removal.
    pub associate: AssociateConfig,
    /// Algorithm 1 (Eq. 5) and the continuous-time refinement.
    pub motion: MotionConfig,
    /// Moving every point by the pose at its own time.
    pub rectify: RectifyConfig,
    /// The comparison methods fitted on the same inputs.
    pub baselines: BaselineConfig,
    /// Scan alignment (§3.4).
    pub align: AlignConfig,
    /// Measuring a result against a reference scan (the paper's Fig. 8).
    pub compare: CompareConfig,
}

impl Config {
    /// Checks every section; the error names the section and the setting.
    pub fn validate(&self) -> Result<()> {
        self.calibrate.validate()?;
        self.track.validate()?;
        self.associate.validate()?;
        self.motion.validate()?;
        self.rectify.validate()?;
        self.baselines.validate()?;
        self.align.validate()?;
        self.compare.validate()
    }

    /// Parses and checks a configuration given as JSON; unknown fields anywhere are refused.
    pub fn from_json(value: serde_json::Value) -> Result<Config> {
        let config: Config = serde_json::from_value(value).map_err(parse_error)?;
        config.validate()?;
        Ok(config)
    }

    /// Reads and checks a configuration file (JSON).
    pub fn read(path: &Path) -> Result<Config> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let config: Config = serde_json::from_str(&text)
            .map_err(|e| Error::invalid(path, format!("not a flyscan configuration: {e}")))?;
        config.validate()?;
        Ok(config)
    }
}

/// Range checks that name the section and the setting, for the sections' `validate`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Rules {
    section: &'static str,
}

impl Rules {
    pub(crate) fn new(section: &'static str) -> Self {
        Rules { section }
    }

    /// An error on this section.
    pub(crate) fn fail(&self, message: impl Into<String>) -> Error {
        Error::config(self.section, message)
    }

    /// Finite and above zero.
    pub(crate) fn positive(&self, name: &str, value: f64) -> Result<()> {
        if value.is_finite() && value > 0.0 {
            Ok(())
        } else {
            Err(self.fail(format!("{name} must be positive, got {value}")))
        }
    }

    /// Finite and not below zero.
    pub(crate) fn non_negative(&self, name: &str, value: f64) -> Result<()> {
        if value.is_finite() && value >= 0.0 {
            Ok(())
        } else {
            Err(self.fail(format!(
                "{name} must be finite and not negative, got {value}"
            )))
        }
    }

    /// In the closed range `lo..=hi`.
    pub(crate) fn within(&self, name: &str, value: f64, lo: f64, hi: f64) -> Result<()> {
        if (lo..=hi).contains(&value) {
            Ok(())
        } else {
            Err(self.fail(format!("{name} must be in [{lo}, {hi}], got {value}")))
        }
    }

    /// A count of at least `min`.
    pub(crate) fn at_least(&self, name: &str, value: usize, min: usize) -> Result<()> {
        if value >= min {
            Ok(())
        } else {
            Err(self.fail(format!("{name} must be at least {min}, got {value}")))
        }
    }
}

fn parse_error(e: serde_json::Error) -> Error {
    Error::config("root", format!("not a flyscan configuration: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_empty_object_is_the_default_and_it_is_valid() {
        let c = Config::from_json(serde_json::json!({})).expect("default");
        assert_eq!(c, Config::default());
    }

    #[test]
    fn a_misspelt_setting_is_refused_in_every_section() {
        for section in [
            "calibrate",
            "track",
            "associate",
            "motion",
            "rectify",
            "baselines",
            "align",
            "compare",
        ] {
            let e = Config::from_json(serde_json::json!({ section: { "no_such_setting": 1 } }))
                .expect_err(section);
            assert!(e.to_string().contains("no_such_setting"), "{section}: {e}");
        }
        let e = Config::from_json(serde_json::json!({ "trak": {} })).unwrap_err();
        assert!(e.to_string().contains("trak"), "{e}");
        let e = Config::from_json(serde_json::json!({ "motion": { "refine": { "knots": 3 } } }))
            .unwrap_err();
        assert!(e.to_string().contains("knots"), "{e}");
    }

    #[test]
    fn a_bad_value_names_its_section() {
        let mut c = Config::default();
        c.motion.huber_px = -1.0;
        let e = c.validate().unwrap_err();
        assert!(
            matches!(
                e,
                Error::Config {
                    section: "motion",
                    ..
                }
            ),
            "{e}"
        );
        let mut c = Config::default();
        c.compare.max_points = 0;
        assert!(matches!(
            c.validate().unwrap_err(),
            Error::Config {
                section: "compare",
                ..
            }
        ));
        let mut c = Config::default();
        c.rectify.max_clamp_s = f64::NAN;
        assert!(c.validate().is_err());
    }

    #[test]
    fn a_saved_configuration_reads_back_the_same() {
        let mut c = Config::default();
        c.track.max_features = 1234;
        c.align.icp_voxel_m = 0.1;
        let text = serde_json::to_string(&c).expect("serialise");
        let back = Config::from_json(serde_json::from_str(&text).expect("json")).expect("read");
        assert_eq!(back, c);
    }
}
