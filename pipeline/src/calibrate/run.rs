//! `flyscan calibrate` as one library call, shared by the command and the service's
//! `calibrate` job: check the configuration, calibrate (Eq. 2), and write the rig with its
//! diagnostics and pictures beside it; when the data admits no calibration, no rig is
//! written, and the diagnostics folder beside where it would be holds report.html and
//! diagnostics.json saying why (with what the calibration measured before it stopped).

use super::{Calibration, calibrate, diagnostics_dir, write_calibration};
use crate::capture::Capture;
use crate::config::Config;
use crate::error::Result;
use crate::outputs::{write_folder, write_no_solution_files};
use crate::pose::{Camera, Pose, Scanner};
use crate::verdict::Verdict;
use std::path::{Path, PathBuf};

/// What to calibrate and where the rig goes.
#[derive(Debug, Clone, Copy)]
pub struct CalibrateRequest<'a> {
    /// The static capture.
    pub capture: &'a Capture,
    /// An extrinsic to refine instead of searching from scratch.
    pub init: Option<&'a Pose<Camera, Scanner>>,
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

/// Calibrates and writes; the whole configuration is checked first and saved with the result
/// (or with the verdict, when there is none).
pub fn run(
    request: &CalibrateRequest<'_>,
    config: &Config,
    progress: &dyn Fn(f64),
) -> Result<Verdict<CalibrationRun>> {
    config.validate()?;
    let capture = request.capture;
    let calibration = match calibrate(capture, request.init, &config.calibrate, progress)? {
        Verdict::Solved(c) => c,
        Verdict::NoSolution(n) => {
            write_folder(&diagnostics_dir(request.output), true, |dir| {
                std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
                write_no_solution_files(dir, "flyscan calibration", &n, Some(config))
            })?;
            return Ok(Verdict::NoSolution(n));
        }
    };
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
