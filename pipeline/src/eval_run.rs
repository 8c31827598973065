//! `flyscan eval` as a library call: scores a rectification's output folder against a simulated
//! capture's truth, a ground scan of the same site ([`crate::compare`]), or both — the method
//! and every baseline of DESIGN §4 side by side — and writes metrics.json and the pictures.
//! Baselines run on the same tracks and 2D-3D pairs as the method; when the
//! rectification did not save their trajectories, they are computed here (tracking and
//! association are deterministic, so they see exactly the method's inputs).

use crate::align::inputs::load_input;
use crate::baselines::{BaselineKind, FITTED_BASELINES};
use crate::capture::Capture;
use crate::compare::registration::RegistrationVerdict;
use crate::compare::{CompareInput, ReferenceComparison, SeriesDistances, compare_to_reference};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::evaluate::{
    PointError, TrajectoryMetrics, Truth, constant_pose_trajectory, evaluate_trajectory_points,
};
use crate::outputs::{
    BASELINES_DIR, CALIBRATION_FILE, CalibrationRecord, TRAJECTORY_FILE, read_run_record,
    write_json,
};
use crate::pose::{Camera, Pose, Scanner};
use crate::progress::GO_ON;
use crate::rectify::{BaselineOutcome, fit_baselines, move_points, track_and_associate};
use crate::scan::Scan;
use crate::trajectory::Trajectory;
use crate::verdict::Verdict;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The metrics file name.
pub const METRICS_FILE: &str = "metrics.json";

/// metrics.json. Against the truth (a simulated capture): the method and each baseline under
/// its own name. Against a ground scan: `reference`, the registration's verdict and each
/// cloud's distance to the reference's surface. A baseline that found no solution is listed
/// in `baseline_failures` with its cause instead.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Metrics {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<TrajectoryMetrics>,
    #[serde(flatten)]
    pub baselines: BTreeMap<String, TrajectoryMetrics>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub baseline_failures: BTreeMap<String, String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<ReferenceComparison>,
}

impl Metrics {
    /// Why the reference comparison was refused, when it was.
    pub fn reference_refusal(&self) -> Option<String> {
        match &self.reference.as_ref()?.registration.verdict {
            RegistrationVerdict::Trusted => None,
            RegistrationVerdict::Refused { reason, detail } => Some(format!(
                "the registration onto the reference is not trusted ({}): {detail}",
                serde_json::to_value(reason)
                    .ok()
                    .and_then(|v| v.as_str().map(String::from))
                    .unwrap_or_default()
            )),
        }
    }
}

/// What to evaluate: a rectification's output folder against the truth, a ground scan, or
/// both.
#[derive(Debug, Clone, Copy)]
pub struct EvalRequest<'a> {
    /// Output folder of `flyscan rectify`.
    pub out_dir: &'a Path,
    /// The capture's truth folder (simulated captures).
    pub truth_dir: Option<&'a Path>,
    /// The capture folder, when it is no longer where the rectification ran (a
    /// rectification run by a worker recorded its scratch folder).
    pub capture_dir: Option<&'a Path>,
    /// A ground scan of the same site: a static capture folder or a scan file.
    pub reference: Option<&'a Path>,
    /// Evaluate at most this many evenly spaced points (0 = all against the truth, the
    /// comparison's own default against a reference).
    pub max_points: usize,
    /// Settings of the comparison and of the baselines fitted here; None: those the
    /// rectification ran with (its run.json).
    pub config: Option<&'a Config>,
}

/// Scores `out_dir` against `truth_dir`; writes and returns the metrics (no pictures).
pub fn evaluate_output(
    out_dir: &Path,
    truth_dir: &Path,
    capture_dir: Option<&Path>,
    max_points: usize,
) -> Result<Metrics> {
    let request = EvalRequest {
        out_dir,
        truth_dir: Some(truth_dir),
        capture_dir,
        reference: None,
        max_points,
        config: None,
    };
    evaluate(&request, false).map(|e| e.metrics)
}

/// Stem of the point-error histograms `flyscan eval` draws beside metrics.json (`.png` and
/// `.svg`): the method and every baseline on the same bins (the paper's Fig. 8).
pub const HISTOGRAM_STEM: &str = "point_error_histogram";

/// Stem of the histograms of distances to the reference's surface, likewise.
pub const REFERENCE_HISTOGRAM_STEM: &str = "reference_distance_histogram";

/// Prefix of the pictures of each cloud coloured by its distance to the reference.
pub const REFERENCE_MAP_PREFIX: &str = "reference_distance_map_";

/// The evaluation's page.
pub const EVALUATION_PAGE: &str = "evaluation.html";

/// Most errors per series drawn in a histogram (an even subsample beyond).
const HISTOGRAM_MAX_VALUES: usize = 200_000;

/// What [`evaluate_and_plot`] produced.
#[derive(Debug, Clone)]
pub struct Evaluation {
    pub metrics: Metrics,
    /// Files written into the output folder (metrics.json first), relative to it.
    pub files: Vec<String>,
    /// The method's evaluated points with each one's error, for the 3D viewer; None when no
    /// point was measured (a refused registration and no truth).
    pub point_errors: Option<PointErrors>,
}

/// The method's cloud as the evaluation measured it, point by point: against the truth, every
/// evaluated point where the estimate puts it (the truth's scene frame, with the raw scan's
/// attributes) and its distance from where it truly was; against a reference only, every
/// compared point in the reference's frame and its signed distance to the reference's surface
/// (positive in front of it).
#[derive(Debug, Clone)]
pub struct PointErrors {
    pub cloud: Scan,
    /// One per point of `cloud`, metres.
    pub error_m: Vec<f32>,
    /// Whether `error_m` is a signed distance (to the reference) rather than a length.
    pub signed: bool,
}

impl PointErrors {
    /// The method's points against the truth, with the raw scan's attributes.
    fn against_truth(raw: &Scan, points: &[PointError]) -> Self {
        let pick = |k: &PointError| k.index;
        let cloud = Scan {
            name: "evaluated".into(),
            points: points.iter().map(|p| p.estimated_s).collect(),
            intensity: raw
                .intensity
                .as_ref()
                .map(|v| points.iter().map(|p| v[pick(p)]).collect()),
            time_s: raw
                .time_s
                .as_ref()
                .map(|v| points.iter().map(|p| v[pick(p)]).collect()),
            color: raw
                .color
                .as_ref()
                .map(|v| points.iter().map(|p| v[pick(p)]).collect()),
            ..Scan::default()
        };
        PointErrors {
            cloud,
            error_m: points.iter().map(|p| p.error_m as f32).collect(),
            signed: false,
        }
    }

    /// The method's compared points against the reference, with the attributes of the
    /// method's cloud `moved` when it is the one measured (its sample in the distances'
    /// order, `max_points` as the comparison took it); None when no point was compared.
    fn against_reference(
        distances: &[(String, SeriesDistances)],
        moved: Option<&Scan>,
        max_points: usize,
    ) -> Option<Self> {
        let (_, method) = distances.iter().find(|(name, _)| name == "method")?;
        let sample = moved
            .map(|m| crate::compare::sample_indices(m.len(), max_points))
            .filter(|s| s.len() == method.outcomes.len());
        let mut picked = Vec::new();
        let mut points = Vec::new();
        let mut error_m = Vec::new();
        for (k, (p, o)) in method.points.iter().zip(&method.outcomes).enumerate() {
            if let Ok(d) = o {
                picked.push(sample.as_ref().map_or(k, |s| s[k]));
                points.push(*p);
                error_m.push(*d as f32);
            }
        }
        if points.is_empty() {
            return None;
        }
        let from = moved.filter(|_| sample.is_some());
        Some(PointErrors {
            cloud: Scan {
                name: "evaluated".into(),
                points,
                intensity: from
                    .and_then(|m| m.intensity.as_ref())
                    .map(|v| picked.iter().map(|&i| v[i]).collect()),
                time_s: from
                    .and_then(|m| m.time_s.as_ref())
                    .map(|v| picked.iter().map(|&i| v[i]).collect()),
                color: from
                    .and_then(|m| m.color.as_ref())
                    .map(|v| picked.iter().map(|&i| v[i]).collect()),
                ..Scan::default()
            },
            error_m,
            signed: true,
        })
    }
}

/// `flyscan eval`: scores the rectification against the truth and/or a reference, and draws
/// the histograms of the method and the baselines, the distance pictures and evaluation.html
/// beside metrics.json. Shared by the command and the service's `evaluate` job.
pub fn evaluate_and_plot(request: &EvalRequest<'_>) -> Result<Evaluation> {
    evaluate(request, true)
}

fn evaluate(request: &EvalRequest<'_>, plot: bool) -> Result<Evaluation> {
    let out_dir = request.out_dir;
    if request.truth_dir.is_none() && request.reference.is_none() {
        return Err(Error::input(
            "request",
            "eval: nothing to evaluate against: give the capture's truth, a reference ground \
             scan, or both",
        ));
    }
    let run = read_run_record(out_dir)?;
    let config = request.config.unwrap_or(&run.config);
    config.validate()?;
    let capture = Capture::open(request.capture_dir.unwrap_or(&run.capture))?;
    let truth = request.truth_dir.map(Truth::read).transpose()?;
    let estimated = Trajectory::read_tum(&out_dir.join(TRAJECTORY_FILE))?;
    let calibration_path = out_dir.join(CALIBRATION_FILE);
    let text =
        std::fs::read_to_string(&calibration_path).map_err(|e| Error::io(&calibration_path, e))?;
    let calibration: CalibrationRecord = serde_json::from_str(&text)
        .map_err(|e| Error::invalid(&calibration_path, format!("not a calibration record: {e}")))?;
    let extrinsic = calibration.extrinsic.camera_from_scanner();
    let mut trajectories = vec![("raw".to_string(), constant_pose_trajectory(&estimated))];
    let mut baseline_failures = BTreeMap::new();
    if run.given_trajectory.is_none() {
        for (kind, trajectory) in baseline_trajectories(out_dir, &capture, &extrinsic, config)? {
            match trajectory {
                Ok(Verdict::Solved(t)) => trajectories.push((kind.name().to_string(), t)),
                Ok(Verdict::NoSolution(n)) => {
                    baseline_failures.insert(kind.name().to_string(), n.to_string());
                }
                Err(e) => {
                    baseline_failures.insert(kind.name().to_string(), e.to_string());
                }
            }
        }
    }
    let mut figures = Vec::new();
    let mut method = None;
    let mut baselines = BTreeMap::new();
    let mut point_errors = None;
    if let Some(truth) = &truth {
        let mut series = Vec::new();
        let mut score =
            |name: &str, t: &Trajectory| -> Result<(TrajectoryMetrics, Vec<PointError>)> {
                let (m, points) = evaluate_trajectory_points(
                    &capture.scan,
                    t,
                    &extrinsic,
                    truth,
                    request.max_points,
                )?;
                if plot {
                    let errors = points.iter().map(|p| p.error_m).collect();
                    series.push((name.to_string(), subsample(errors)));
                }
                Ok((m, points))
            };
        let (m, points) = score("method", &estimated)?;
        method = Some(m);
        point_errors = Some(PointErrors::against_truth(&capture.scan, &points));
        for (name, t) in &trajectories {
            match score(name, t) {
                Ok((m, _)) => {
                    baselines.insert(name.clone(), m);
                }
                Err(e) => {
                    baseline_failures.insert(name.clone(), e.to_string());
                }
            }
        }
        if plot {
            figures.push(crate::report::plot_error_histograms(
                &series,
                &out_dir.join(HISTOGRAM_STEM),
                "point error against the truth (m)",
            )?);
        }
    }
    let mut maps = Vec::new();
    let reference = match request.reference {
        Some(r) => {
            // Every cloud from the same raw points in the same order, the method's too, so
            // that each is also measured on the method's points.
            let mut series = Vec::new();
            let mut method_cloud = None;
            let named = std::iter::once(("method".to_string(), &estimated))
                .chain(trajectories.iter().map(|(n, t)| (n.clone(), t)));
            for (name, trajectory) in named {
                let (cloud, _) =
                    move_points(&capture.scan, trajectory, &extrinsic, &config.rectify)?;
                if method_cloud.is_none() {
                    method_cloud = Some(cloud.clone());
                }
                series.push((name, cloud.points));
            }
            let (comparison, distances) =
                compare_with_reference(out_dir, r, series, request.max_points, config)?;
            if point_errors.is_none() {
                let max_points = if request.max_points > 0 {
                    request.max_points
                } else {
                    config.compare.max_points
                };
                point_errors =
                    PointErrors::against_reference(&distances, method_cloud.as_ref(), max_points);
            }
            if plot {
                let (figure, written) = plot_reference(out_dir, &comparison, &distances)?;
                figures.extend(figure);
                maps = written;
            }
            Some(comparison)
        }
        None => None,
    };
    let metrics = Metrics {
        method,
        baselines,
        baseline_failures,
        reference,
    };
    write_json(&out_dir.join(METRICS_FILE), &metrics)?;
    let mut files = written_files(out_dir, &figures, &maps);
    if plot {
        write_evaluation_page(out_dir, &metrics, &figures, &maps)?;
        files.push(EVALUATION_PAGE.to_string());
    }
    Ok(Evaluation {
        metrics,
        files,
        point_errors,
    })
}

/// An even subsample of at most [`HISTOGRAM_MAX_VALUES`].
fn subsample(values: Vec<f64>) -> Vec<f64> {
    let step = values.len().div_ceil(HISTOGRAM_MAX_VALUES).max(1);
    values.into_iter().step_by(step).collect()
}

/// A survey's check of one rectified capture against a static capture of the same site: the
/// method's cloud alone (no baselines) against the reference, with metrics.json, the
/// histogram, the distance picture and evaluation.html written into `write_dir`.
pub fn compare_output_with_reference(
    out_dir: &Path,
    reference: &Path,
    write_dir: &Path,
) -> Result<Evaluation> {
    let run = read_run_record(out_dir)?;
    let (comparison, distances) =
        compare_with_reference(out_dir, reference, Vec::new(), 0, &run.config)?;
    std::fs::create_dir_all(write_dir).map_err(|e| Error::io(write_dir, e))?;
    let (figure, maps) = plot_reference(write_dir, &comparison, &distances)?;
    let metrics = Metrics {
        method: None,
        baselines: BTreeMap::new(),
        baseline_failures: BTreeMap::new(),
        reference: Some(comparison),
    };
    write_json(&write_dir.join(METRICS_FILE), &metrics)?;
    let figures: Vec<crate::report::Figure> = figure.into_iter().collect();
    write_evaluation_page(write_dir, &metrics, &figures, &maps)?;
    let mut files = written_files(write_dir, &figures, &maps);
    files.push(EVALUATION_PAGE.to_string());
    let point_errors = PointErrors::against_reference(&distances, None, 0);
    Ok(Evaluation {
        metrics,
        files,
        point_errors,
    })
}

/// metrics.json, the figures' PNG and SVG and the pictures, relative to `dir`.
fn written_files(
    dir: &Path,
    figures: &[crate::report::Figure],
    maps: &[std::path::PathBuf],
) -> Vec<String> {
    let mut files = vec![METRICS_FILE.to_string()];
    for path in figures.iter().flat_map(|f| [&f.png, &f.svg]).chain(maps) {
        if let Ok(rel) = path.strip_prefix(dir) {
            files.push(rel.to_string_lossy().replace('\\', "/"));
        }
    }
    files
}

/// Named clouds in the method's frame W (the method's first; the output folder's own cloud
/// alone when none are given) against the reference; the output folder's cloud, with its
/// landmarks, is what is registered.
fn compare_with_reference(
    out_dir: &Path,
    reference_path: &Path,
    series: Vec<(String, Vec<[f64; 3]>)>,
    max_points: usize,
    config: &Config,
) -> Result<(ReferenceComparison, Vec<(String, SeriesDistances)>)> {
    let reference = load_input(reference_path, config)?;
    let mut method = load_input(out_dir, config)?.cloud;
    method.name = "method".into();
    let series: Vec<CompareInput> = if series.is_empty() {
        vec![CompareInput {
            name: method.name.clone(),
            points: method.points.clone(),
            viewpoint: method.viewpoint,
        }]
    } else {
        series
            .into_iter()
            .map(|(name, points)| CompareInput {
                name,
                points,
                viewpoint: method.viewpoint,
            })
            .collect()
    };
    let mut compare = config.compare.clone();
    if max_points > 0 {
        compare.max_points = max_points;
    }
    let (comparison, distances) =
        compare_to_reference(&method, &series, &reference.cloud, &config.align, &compare);
    tracing::info!(verdict = ?comparison.registration.verdict, "compared with the reference");
    Ok((comparison, distances))
}

/// The histogram of every cloud's distances (same bins) and their distance pictures, into
/// `dir`; nothing when the comparison was refused.
fn plot_reference(
    dir: &Path,
    comparison: &ReferenceComparison,
    distances: &[(String, SeriesDistances)],
) -> Result<(Option<crate::report::Figure>, Vec<std::path::PathBuf>)> {
    if distances.is_empty() {
        return Ok((None, Vec::new()));
    }
    let series: Vec<(String, Vec<f64>)> = distances
        .iter()
        .map(|(n, d)| (n.clone(), subsample(d.absolute())))
        .collect();
    let figure = crate::report::plot_error_histograms(
        &series,
        &dir.join(REFERENCE_HISTOGRAM_STEM),
        "distance to the reference's surface (m)",
    )?;
    let maps = write_distance_maps(dir, comparison, distances)?;
    Ok((Some(figure), maps))
}

/// One PNG per cloud, coloured by signed distance on one scale for all: the method's 95th
/// percentile (between 5 mm and 0.5 m), so that its tail shows and a baseline's errors
/// saturate.
fn write_distance_maps(
    out_dir: &Path,
    comparison: &ReferenceComparison,
    distances: &[(String, SeriesDistances)],
) -> Result<Vec<std::path::PathBuf>> {
    let scale_m = comparison
        .series
        .get("method")
        .map_or(0.05, |m| m.distance_m.p95)
        .clamp(0.005, 0.5);
    let mut paths = Vec::new();
    for (name, d) in distances {
        let png = crate::compare::picture::distance_map_png(&d.points, &d.outcomes, scale_m, 900)?;
        let path = out_dir.join(format!("{REFERENCE_MAP_PREFIX}{name}.png"));
        crate::formats::write_atomically(&path, &png)?;
        paths.push(path);
    }
    Ok(paths)
}

/// evaluation.html: the histograms, the distance pictures and the figures' tables.
fn write_evaluation_page(
    out_dir: &Path,
    metrics: &Metrics,
    figures: &[crate::report::Figure],
    maps: &[std::path::PathBuf],
) -> Result<()> {
    use crate::report::ReportSection;
    let image = |p: &Path| {
        p.file_name()
            .map(std::path::PathBuf::from)
            .unwrap_or_default()
    };
    let mut sections = Vec::new();
    let mut figures = figures.iter();
    if metrics.method.is_some() {
        let mut truth = serde_json::Map::new();
        if let Some(m) = &metrics.method {
            truth.insert("method".into(), serde_json::to_value(m).unwrap_or_default());
        }
        for (k, v) in &metrics.baselines {
            truth.insert(k.clone(), serde_json::to_value(v).unwrap_or_default());
        }
        sections.push(ReportSection {
            title: "Against the truth".into(),
            text: Some(
                "Each raw point moved by the method's and each baseline's trajectory, against \
                 its true position (after an SE(3) alignment of the trajectories)."
                    .into(),
            ),
            images: figures.next().map(|f| image(&f.png)).into_iter().collect(),
            table: Some(serde_json::Value::Object(truth)),
        });
    }
    if let Some(r) = &metrics.reference {
        let trusted = r.registration.verdict.is_trusted();
        let text = match metrics.reference_refusal() {
            Some(why) => format!("No comparison with {}: {why}.", r.reference),
            None => format!(
                "Each cloud's signed distance to the local surface of the reference {} (a \
                 plane fitted to its points around the nearest one), counted where the \
                 reference is dense and both see the same side. In the pictures, red lies in \
                 front of the reference's surface, blue behind, green on it; grey was not \
                 compared.",
                r.reference
            ),
        };
        let mut images: Vec<std::path::PathBuf> = Vec::new();
        if trusted {
            images.extend(figures.next().map(|f| image(&f.png)));
            images.extend(maps.iter().map(|p| image(p)));
        }
        let table = serde_json::json!({
            "registration": r.registration,
            "series": r.series,
        });
        sections.push(ReportSection {
            title: "Against the reference ground scan".into(),
            text: Some(text),
            images,
            table: Some(table),
        });
    }
    crate::report::write_report_page(out_dir, EVALUATION_PAGE, "flyscan evaluation", &sections)?;
    Ok(())
}

/// The fitted baselines' trajectories: read from `OUT/baselines/NAME.tum` when the
/// rectification saved them, computed (and saved there) otherwise.
fn baseline_trajectories(
    out_dir: &Path,
    capture: &Capture,
    extrinsic: &Pose<Camera, Scanner>,
    config: &Config,
) -> Result<Vec<(BaselineKind, BaselineOutcome)>> {
    let dir = out_dir.join(BASELINES_DIR);
    let path = |k: BaselineKind| dir.join(format!("{}.tum", k.name()));
    if FITTED_BASELINES.iter().all(|&k| path(k).exists()) {
        return Ok(FITTED_BASELINES
            .iter()
            .map(|&k| (k, Trajectory::read_tum(&path(k)).map(Verdict::Solved)))
            .collect());
    }
    let (tracks, associations) =
        match track_and_associate(capture, extrinsic, config, &|_, _| GO_ON)? {
            Verdict::Solved(inputs) => inputs,
            // No tracks: no baseline has its inputs, each says why.
            Verdict::NoSolution(n) => {
                return Ok(FITTED_BASELINES
                    .iter()
                    .map(|&k| (k, Ok(Verdict::NoSolution(n.clone()))))
                    .collect());
            }
        };
    let results = fit_baselines(
        capture,
        &tracks,
        &associations,
        &config.baselines,
        &|_, _| GO_ON,
    );
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    for (kind, r) in &results {
        if let Ok(Verdict::Solved(t)) = r {
            t.write_tum(&path(*kind))?;
        }
    }
    Ok(results)
}
