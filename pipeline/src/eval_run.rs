//! `flyscan eval` as a library call: scores a rectification's output folder against a simulated
//! capture's truth (method and baselines side by side) and writes metrics.json.

use crate::capture::Capture;
use crate::error::{Error, Result};
use crate::evaluate::{TrajectoryMetrics, Truth, constant_pose_trajectory, evaluate_trajectory};
use crate::outputs::{
    CALIBRATION_FILE, CalibrationRecord, TRAJECTORY_FILE, read_run_record, write_json,
};
use crate::trajectory::Trajectory;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The metrics file name.
pub const METRICS_FILE: &str = "metrics.json";

/// metrics.json: the method and each baseline under its own name.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Metrics {
    pub method: TrajectoryMetrics,
    #[serde(flatten)]
    pub baselines: BTreeMap<String, TrajectoryMetrics>,
}

/// Scores `out_dir` (written by `flyscan rectify`) against `truth_dir`; writes and returns the
/// metrics. `max_points` subsamples the scan evenly (0 = every point).
pub fn evaluate_output(out_dir: &Path, truth_dir: &Path, max_points: usize) -> Result<Metrics> {
    let run = read_run_record(out_dir)?;
    let capture = Capture::open(&run.capture)?;
    let truth = Truth::read(truth_dir)?;
    let estimated = Trajectory::read_tum(&out_dir.join(TRAJECTORY_FILE))?;
    let calibration_path = out_dir.join(CALIBRATION_FILE);
    let text =
        std::fs::read_to_string(&calibration_path).map_err(|e| Error::io(&calibration_path, e))?;
    let calibration: CalibrationRecord = serde_json::from_str(&text)
        .map_err(|e| Error::invalid(&calibration_path, format!("not a calibration record: {e}")))?;
    let extrinsic = calibration.extrinsic.camera_from_scanner();
    let method = evaluate_trajectory(&capture.scan, &estimated, &extrinsic, &truth, max_points)?;
    let mut baselines = BTreeMap::new();
    let raw = constant_pose_trajectory(&estimated);
    baselines.insert(
        "raw".to_string(),
        evaluate_trajectory(&capture.scan, &raw, &extrinsic, &truth, max_points)?,
    );
    let metrics = Metrics { method, baselines };
    write_json(&out_dir.join(METRICS_FILE), &metrics)?;
    Ok(metrics)
}
