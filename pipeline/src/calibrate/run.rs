//! `flyscan calibrate` as one library call, shared by the command and the service's
//! `calibrate` job: check the configuration, calibrate (Eq. 2), and write the rig with its
//! diagnostics and pictures beside it; when the data admits no calibration, nothing is
//! written and the verdict says why.

use super::{Calibration, calibrate, write_calibration};
use crate::capture::Capture;
use crate::config::Config;
use crate::error::Result;
use crate::verdict::{Verdict, solved};
use nalgebra::Isometry3;
use std::path::{Path, PathBuf};

/// What to calibrate and where the rig goes.
#[derive(Debug, Clone, Copy)]
pub struct CalibrateRequest<'a> {
    /// The static capture.
    pub capture: &'a Capture,
    /// An extrinsic to refine instead of searching from scratch.
    pub init: Option<&'a Isometry3<f64>>,
    /// The rig.json to write (the capture's rig with the estimated extrinsic).
    pub output: &'a Path,
}

/// The calibration and where its diagnostics went.
#[derive(Debug, Clone)]
pub struct CalibrationRun {
    pub calibration: Calibration,
    /// `rig.calibration/` beside the written rig.
    pub diagnostics_dir: PathBuf,
}

/// Calibrates and writes; the whole configuration is checked first and saved with the result.
pub fn run(
    request: &CalibrateRequest<'_>,
    config: &Config,
    progress: &dyn Fn(f64),
) -> Result<Verdict<CalibrationRun>> {
    config.validate()?;
    let capture = request.capture;
    let calibration = solved!(calibrate(
        capture,
        request.init,
        &config.calibrate,
        progress
    )?);
    let diagnostics_dir = write_calibration(
        request.output,
        &capture.rig,
        &calibration,
        &capture.scan,
        config,
    )?;
    Ok(Verdict::Solved(CalibrationRun {
        calibration,
        diagnostics_dir,
    }))
}
