//! `flyscan eval` as a library call: scores a rectification's output folder against a simulated
//! capture's truth — the method and every baseline of DESIGN §4 side by side — and writes
//! metrics.json. Baselines run on the same tracks and 2D-3D pairs as the method; when the
//! rectification did not save their trajectories, they are computed here (tracking and
//! association are deterministic, so they see exactly the method's inputs).

use crate::baselines::{BaselineConfig, BaselineKind, run_baseline};
use crate::capture::Capture;
use crate::error::{Error, Result};
use crate::evaluate::{
    TrajectoryMetrics, Truth, constant_pose_trajectory, evaluate_trajectory_with_errors,
};
use crate::outputs::{
    BASELINES_DIR, CALIBRATION_FILE, CalibrationRecord, TRAJECTORY_FILE, read_run_record,
    write_json,
};
use crate::rectify_capture::{StageTimings, track_and_associate};
use crate::trajectory::Trajectory;
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The metrics file name.
pub const METRICS_FILE: &str = "metrics.json";

/// The baselines every evaluation reports, after `raw`.
pub const FITTED_BASELINES: [BaselineKind; 3] = [
    BaselineKind::ConstantVelocity,
    BaselineKind::SmoothC2,
    BaselineKind::VisualOdometry,
];

/// metrics.json: the method and each baseline under its own name; a baseline that found no
/// solution is listed in `baseline_failures` with its cause instead.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Metrics {
    pub method: TrajectoryMetrics,
    #[serde(flatten)]
    pub baselines: BTreeMap<String, TrajectoryMetrics>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub baseline_failures: BTreeMap<String, String>,
    /// With `--reference`: closest-point distance to the ground scan after alignment, for the
    /// method and each baseline.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub c2c_to_reference_m: Option<BTreeMap<String, crate::align::reference::C2cSummary>>,
}

/// Scores `out_dir` (written by `flyscan rectify`) against `truth_dir`; writes and returns the
/// metrics. `capture_dir` overrides the capture folder recorded in run.json (a rectification
/// run by a worker recorded its scratch folder). `max_points` subsamples the scan evenly
/// (0 = every point).
pub fn evaluate_output(
    out_dir: &Path,
    truth_dir: &Path,
    capture_dir: Option<&Path>,
    max_points: usize,
) -> Result<Metrics> {
    evaluate_output_with_reference(out_dir, truth_dir, capture_dir, max_points, None)
}

/// [`evaluate_output`], plus C2C to a static reference capture when `reference` is given.
pub fn evaluate_output_with_reference(
    out_dir: &Path,
    truth_dir: &Path,
    capture_dir: Option<&Path>,
    max_points: usize,
    reference: Option<&Path>,
) -> Result<Metrics> {
    evaluate(
        out_dir,
        truth_dir,
        capture_dir,
        max_points,
        reference,
        false,
    )
    .map(|e| e.metrics)
}

/// Stem of the point-error histograms `flyscan eval` draws beside metrics.json (`.png` and
/// `.svg`): the method and every baseline on the same bins (the paper's Fig. 8).
pub const HISTOGRAM_STEM: &str = "point_error_histogram";

/// Most errors per series drawn in a histogram (an even subsample beyond).
const HISTOGRAM_MAX_VALUES: usize = 200_000;

/// What [`evaluate_and_plot`] produced.
#[derive(Debug, Clone)]
pub struct Evaluation {
    pub metrics: Metrics,
    /// Files written into the output folder (metrics.json first), relative to it.
    pub files: Vec<String>,
}

/// `flyscan eval`: [`evaluate_output_with_reference`], and the point-error histograms of the
/// method and the baselines beside metrics.json. Shared by the command and the service's
/// `evaluate` job.
pub fn evaluate_and_plot(
    out_dir: &Path,
    truth_dir: &Path,
    capture_dir: Option<&Path>,
    max_points: usize,
    reference: Option<&Path>,
) -> Result<Evaluation> {
    evaluate(out_dir, truth_dir, capture_dir, max_points, reference, true)
}

fn evaluate(
    out_dir: &Path,
    truth_dir: &Path,
    capture_dir: Option<&Path>,
    max_points: usize,
    reference: Option<&Path>,
    plot: bool,
) -> Result<Evaluation> {
    let run = read_run_record(out_dir)?;
    let capture = Capture::open(capture_dir.unwrap_or(&run.capture))?;
    let truth = Truth::read(truth_dir)?;
    let estimated = Trajectory::read_tum(&out_dir.join(TRAJECTORY_FILE))?;
    let calibration_path = out_dir.join(CALIBRATION_FILE);
    let text =
        std::fs::read_to_string(&calibration_path).map_err(|e| Error::io(&calibration_path, e))?;
    let calibration: CalibrationRecord = serde_json::from_str(&text)
        .map_err(|e| Error::invalid(&calibration_path, format!("not a calibration record: {e}")))?;
    let extrinsic = calibration.extrinsic.camera_from_scanner();
    let series = std::sync::Mutex::new(Vec::<(String, Vec<f64>)>::new());
    let score_named = |name: &str, t: &Trajectory| -> Result<TrajectoryMetrics> {
        let (m, errors) =
            evaluate_trajectory_with_errors(&capture.scan, t, &extrinsic, &truth, max_points)?;
        if plot && let Ok(mut s) = series.lock() {
            let step = errors.len().div_ceil(HISTOGRAM_MAX_VALUES).max(1);
            s.push((name.to_string(), errors.into_iter().step_by(step).collect()));
        }
        Ok(m)
    };
    let method = score_named("method", &estimated)?;
    let mut baselines = BTreeMap::new();
    let raw = constant_pose_trajectory(&estimated);
    baselines.insert("raw".to_string(), score_named("raw", &raw)?);
    let mut scored = vec![("raw".to_string(), raw)];
    let mut baseline_failures = BTreeMap::new();
    if run.given_trajectory.is_none() {
        for (kind, trajectory) in baseline_trajectories(out_dir, &capture, &extrinsic, &run.config)?
        {
            match trajectory.and_then(|t| score_named(kind.name(), &t).map(|m| (t, m))) {
                Ok((t, m)) => {
                    baselines.insert(kind.name().to_string(), m);
                    scored.push((kind.name().to_string(), t));
                }
                Err(e) => {
                    baseline_failures.insert(kind.name().to_string(), e.to_string());
                }
            }
        }
    }
    let c2c_to_reference_m = match reference {
        Some(r) => Some(crate::align::reference::c2c_to_reference(
            r,
            out_dir,
            &capture.scan,
            &extrinsic,
            &scored,
            &crate::align::AlignConfig::default(),
        )?),
        None => None,
    };
    let metrics = Metrics {
        method,
        baselines,
        baseline_failures,
        c2c_to_reference_m,
    };
    write_json(&out_dir.join(METRICS_FILE), &metrics)?;
    let mut files = vec![METRICS_FILE.to_string()];
    let series = series.into_inner().unwrap_or_default();
    if plot && !series.is_empty() {
        let figure = crate::report::plot_error_histograms(
            &series,
            &out_dir.join(HISTOGRAM_STEM),
            "point error (m)",
        )?;
        for path in [figure.png, figure.svg] {
            if let Ok(rel) = path.strip_prefix(out_dir) {
                files.push(rel.to_string_lossy().replace('\\', "/"));
            }
        }
    }
    Ok(Evaluation { metrics, files })
}

/// The fitted baselines' trajectories: read from `OUT/baselines/NAME.tum` when the
/// rectification saved them, computed (and saved there) otherwise.
fn baseline_trajectories(
    out_dir: &Path,
    capture: &Capture,
    extrinsic: &Isometry3<f64>,
    config: &crate::rectify_capture::PipelineConfig,
) -> Result<Vec<(BaselineKind, Result<Trajectory>)>> {
    let dir = out_dir.join(BASELINES_DIR);
    let path = |k: BaselineKind| dir.join(format!("{}.tum", k.name()));
    if FITTED_BASELINES.iter().all(|&k| path(k).exists()) {
        return Ok(FITTED_BASELINES
            .iter()
            .map(|&k| (k, Trajectory::read_tum(&path(k))))
            .collect());
    }
    let mut timings = StageTimings::default();
    let (tracks, associations) =
        track_and_associate(capture, extrinsic, config, &mut timings, &|_, _| {})?;
    let results = run_fitted_baselines(capture, &tracks, &associations);
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    for (kind, r) in &results {
        if let Ok(t) = r {
            t.write_tum(&path(*kind))?;
        }
    }
    Ok(results)
}

/// Runs every fitted baseline on the method's inputs; each may fail on its own.
pub fn run_fitted_baselines(
    capture: &Capture,
    tracks: &crate::track::TrackSet,
    associations: &crate::associate::Associations,
) -> Vec<(BaselineKind, Result<Trajectory>)> {
    let config = BaselineConfig::default();
    FITTED_BASELINES
        .iter()
        .map(|&k| {
            let r = run_baseline(k, &capture.frames, tracks, associations, &config)
                .map(|b| b.trajectory);
            (k, r)
        })
        .collect()
}
