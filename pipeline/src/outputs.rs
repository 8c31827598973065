//! The files a rectification leaves in its output folder (DESIGN §3 "Outputs"), written the
//! same way by the CLI and the worker: into a temporary sibling folder, renamed into place at
//! the end, so a failed run never leaves a half-written result under the final name.

use crate::capture::Capture;
use crate::config::Config;
use crate::error::{Error, Result};
use crate::formats::{ScanFormat, write_atomically, write_scan};
use crate::rectify::{BaselineOutcome, Rectification};
use crate::rig::Extrinsic;
use crate::verdict::{NoSolution, Verdict};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Names of the output files.
pub const TRAJECTORY_FILE: &str = "trajectory.tum";
/// The extrinsic used.
pub const CALIBRATION_FILE: &str = "calibration.json";
/// Per-stage counts, residuals, timings and warnings.
pub const DIAGNOSTICS_FILE: &str = "diagnostics.json";
/// Folder of the baselines' trajectories (`NAME.tum`), when saved.
pub const BASELINES_DIR: &str = "baselines";
/// What was run on what: lets `flyscan eval` find the raw scan again.
pub const RUN_FILE: &str = "run.json";

/// Where the extrinsic came from, recorded in calibration.json.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CalibrationRecord {
    pub extrinsic: Extrinsic,
    /// `rig.json`, a calibration file's path, or `calibrated from CAPTURE`.
    pub source: String,
}

/// run.json: the inputs of a rectification.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunRecord {
    pub flyscan_version: String,
    /// Absolute path of the capture folder.
    pub capture: PathBuf,
    pub scan_file: String,
    /// The trajectory file given instead of estimation, if any.
    pub given_trajectory: Option<PathBuf>,
    pub output_format: String,
    /// The whole configuration the rectification ran with.
    pub config: Config,
}

/// Reads run.json from an output folder.
pub fn read_run_record(out_dir: &Path) -> Result<RunRecord> {
    let path = out_dir.join(RUN_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::invalid(&path, format!("not a run record: {e}")))
}

/// File name of the rectified cloud in a format.
pub fn rectified_file_name(format: ScanFormat) -> &'static str {
    match format {
        ScanFormat::Las => "rectified.las",
        ScanFormat::Laz => "rectified.laz",
        ScanFormat::Ply => "rectified.ply",
        _ => "rectified.e57",
    }
}

/// Everything needed to write one run's outputs.
pub struct OutputRequest<'a> {
    pub capture: &'a Capture,
    pub output: &'a Rectification,
    pub config: &'a Config,
    pub format: ScanFormat,
    /// The trajectory file given instead of estimation, recorded in run.json.
    pub given_trajectory: Option<&'a Path>,
}

/// Writes the outputs into `out_dir` (created; must not exist or be empty unless `overwrite`).
/// Returns the paths written.
pub fn write_outputs(
    out_dir: &Path,
    request: &OutputRequest<'_>,
    overwrite: bool,
) -> Result<Vec<PathBuf>> {
    if !matches!(
        request.format,
        ScanFormat::E57 | ScanFormat::Las | ScanFormat::Laz | ScanFormat::Ply
    ) {
        return Err(Error::unsupported(
            out_dir,
            format!("cannot write {:?}: choose e57, las or ply", request.format),
        ));
    }
    write_folder(out_dir, overwrite, |staging| write_into(staging, request))
}

/// Writes the folder of a rectification that found no solution: report.html stating the
/// verdict in plain words, diagnostics.json with it under `verdict`, and run.json (what was
/// run on what). No cloud and no trajectory: there are none. Same folder rules as
/// [`write_outputs`].
pub fn write_no_solution(
    out_dir: &Path,
    capture: &Capture,
    no_solution: &NoSolution,
    config: &Config,
    overwrite: bool,
) -> Result<Vec<PathBuf>> {
    write_folder(out_dir, overwrite, |dir| {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let mut names = write_no_solution_files(dir, "flyscan rectification", no_solution, None)?;
        write_json(
            &dir.join(RUN_FILE),
            &run_record(capture, config, None, "e57"),
        )?;
        names.insert(1, RUN_FILE.into());
        Ok(names)
    })
}

/// Writes into the folder `dir` the files of any run that found no solution: diagnostics.json
/// with the verdict (and the diagnostics it carries) under `verdict` and, when given, the whole
/// configuration under `config`; and report.html (titled `title`) stating the verdict in plain
/// words. Returns the names written.
pub fn write_no_solution_files(
    dir: &Path,
    title: &str,
    no_solution: &NoSolution,
    config: Option<&Config>,
) -> Result<Vec<String>> {
    let mut doc = serde_json::json!({ "verdict": no_solution });
    if let (Some(config), Some(obj)) = (config, doc.as_object_mut()) {
        obj.insert(
            "config".into(),
            serde_json::to_value(config).unwrap_or_default(),
        );
    }
    write_json(&dir.join(DIAGNOSTICS_FILE), &doc)?;
    crate::report::write_no_solution_report(dir, title, no_solution, &[])?;
    Ok(vec![DIAGNOSTICS_FILE.into(), REPORT_FILE.into()])
}

/// run.json's record of a run on `capture`.
fn run_record(
    capture: &Capture,
    config: &Config,
    given_trajectory: Option<&Path>,
    output_format: &str,
) -> RunRecord {
    RunRecord {
        flyscan_version: env!("CARGO_PKG_VERSION").into(),
        capture: std::fs::canonicalize(&capture.dir).unwrap_or_else(|_| capture.dir.clone()),
        scan_file: capture
            .scan_path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        given_trajectory: given_trajectory.map(Path::to_path_buf),
        output_format: output_format.into(),
        config: config.clone(),
    }
}

/// Fills `out_dir` by `write` into a temporary sibling renamed into place at the end (refused
/// when `out_dir` is not empty, unless `overwrite`). Returns the paths written.
pub(crate) fn write_folder(
    out_dir: &Path,
    overwrite: bool,
    write: impl FnOnce(&Path) -> Result<Vec<String>>,
) -> Result<Vec<PathBuf>> {
    if out_dir.exists() {
        let empty = std::fs::read_dir(out_dir)
            .map_err(|e| Error::io(out_dir, e))?
            .next()
            .is_none();
        if !empty && !overwrite {
            return Err(Error::invalid(
                out_dir,
                "the output folder exists and is not empty (use --overwrite)",
            ));
        }
    }
    let staging = crate::formats::temporary_sibling(out_dir);
    if staging.exists() {
        std::fs::remove_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
    }
    let names = match write(&staging) {
        Ok(names) => names,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            return Err(e);
        }
    };
    if out_dir.exists() {
        std::fs::remove_dir_all(out_dir).map_err(|e| Error::io(out_dir, e))?;
    }
    std::fs::rename(&staging, out_dir).map_err(|e| Error::io(out_dir, e))?;
    Ok(names.into_iter().map(|n| out_dir.join(n)).collect())
}

fn write_into(dir: &Path, r: &OutputRequest<'_>) -> Result<Vec<String>> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut names = Vec::new();
    let cloud = rectified_file_name(r.format);
    write_scan(&dir.join(cloud), &r.output.rectified, r.format)?;
    names.push(cloud.to_string());

    r.output.trajectory.write_tum(&dir.join(TRAJECTORY_FILE))?;
    names.push(TRAJECTORY_FILE.into());

    let calibration = CalibrationRecord {
        extrinsic: Extrinsic::from_pose(&r.output.extrinsic_camera_scanner),
        source: r.output.calibration_source.clone(),
    };
    write_json(&dir.join(CALIBRATION_FILE), &calibration)?;
    names.push(CALIBRATION_FILE.into());

    write_json(&dir.join(DIAGNOSTICS_FILE), &diagnostics_json(r.output))?;
    names.push(DIAGNOSTICS_FILE.into());

    names.extend(write_report(dir, r)?);

    // The tracks anchored in W with their descriptors, for `flyscan align`.
    if let Some(landmarks) = crate::landmarks::landmarks_of_output(r.output) {
        let path = dir.join(crate::landmarks::LANDMARKS_FILE);
        crate::landmarks::write_landmarks(&path, &landmarks)?;
        names.push(crate::landmarks::LANDMARKS_FILE.into());
    }

    let run = run_record(
        r.capture,
        r.config,
        r.given_trajectory,
        cloud.rsplit('.').next().unwrap_or("e57"),
    );
    write_json(&dir.join(RUN_FILE), &run)?;
    names.push(RUN_FILE.into());

    // The baselines fitted on the same inputs, for `flyscan eval`; one that found no solution
    // is named in diagnostics.json instead.
    let solved = |fitted: &BaselineOutcome| matches!(fitted, Ok(Verdict::Solved(_)));
    if r.output.baselines.iter().any(|(_, fitted)| solved(fitted)) {
        let folder = dir.join(BASELINES_DIR);
        std::fs::create_dir_all(&folder).map_err(|e| Error::io(&folder, e))?;
        for (kind, fitted) in &r.output.baselines {
            if let Ok(Verdict::Solved(t)) = fitted {
                let name = format!("{BASELINES_DIR}/{}.tum", kind.name());
                t.write_tum(&dir.join(&name))?;
                names.push(name);
            }
        }
    }
    Ok(names)
}

/// Name of the report page.
pub const REPORT_FILE: &str = "report.html";

/// report.html and its pictures: raw (the rig held still) vs rectified, the trajectory over
/// time, and per-frame 2D-3D pairs and residuals. Returns the file names written.
fn write_report(dir: &Path, r: &OutputRequest<'_>) -> Result<Vec<String>> {
    use crate::report::{
        ReportSection, TrajectorySeries, plot_per_frame, plot_top_and_side_views, plot_trajectory,
        write_report_html,
    };
    let out = r.output;
    let raw: Vec<[f64; 3]> = r
        .capture
        .scan
        .points
        .iter()
        .map(|p| out.extrinsic_camera_scanner.transform_array(p))
        .collect();
    let mut figures = vec![plot_top_and_side_views(
        &raw,
        &out.rectified.points,
        &dir.join("views"),
    )?];
    let traj = &out.trajectory;
    let positions: Vec<[f64; 3]> = traj
        .poses
        .iter()
        .map(|p| (*p.translation()).into())
        .collect();
    let rotations: Vec<[f64; 3]> = traj
        .poses
        .iter()
        .map(|p| (p.rotation().scaled_axis() * (180.0 / std::f64::consts::PI)).into())
        .collect();
    let series = TrajectorySeries {
        times_s: &traj.times_s,
        positions_m: &positions,
        rotations_deg: &rotations,
    };
    figures.push(plot_trajectory(series, None, &dir.join("trajectory"))?);
    if let Some(m) = out.estimation.as_ref().map(|e| &e.motion) {
        let pairs: Vec<u32> = m.diagnostics.frames.iter().map(|f| f.pairs).collect();
        let residuals: Vec<f64> = m
            .diagnostics
            .frames
            .iter()
            .map(|f| f.refined_rms_px)
            .collect();
        figures.push(plot_per_frame(&pairs, &residuals, &dir.join("per_frame"))?);
    }
    let mut names = Vec::new();
    let mut images = Vec::new();
    for f in &figures {
        for p in [&f.png, &f.svg] {
            if let Some(n) = p.file_name() {
                names.push(n.to_string_lossy().into_owned());
            }
        }
        images.push(f.png.file_name().map(PathBuf::from).unwrap_or_default());
    }
    let sections = vec![
        ReportSection {
            title: "Raw and rectified".into(),
            text: Some(format!(
                "{} of {} points rectified; raw shows the rig held at its first pose.",
                out.rectify.points_out, out.rectify.points_in
            )),
            images: images[..1].to_vec(),
            table: None,
        },
        ReportSection {
            title: "Motion".into(),
            text: Some("The estimated pose of the camera at every frame, and per frame the 2D-3D pairs and the refined RMS residual (pixels).".into()),
            images: images[1..].to_vec(),
            table: Some(diagnostics_json(out)["timings_s"].clone()),
        },
    ];
    write_report_html(dir, "flyscan rectification", &sections)?;
    names.push(REPORT_FILE.into());
    Ok(names)
}

/// diagnostics.json: per stage counts, residuals, timings and warnings.
pub fn diagnostics_json(output: &Rectification) -> serde_json::Value {
    let estimation = output.estimation.as_ref();
    let baseline_failures: std::collections::BTreeMap<&str, String> = output
        .baselines
        .iter()
        .filter_map(|(kind, fitted)| match fitted {
            Ok(Verdict::Solved(_)) => None,
            Ok(Verdict::NoSolution(n)) => Some((kind.name(), n.to_string())),
            Err(e) => Some((kind.name(), e.to_string())),
        })
        .collect();
    serde_json::json!({
        "timings_s": output.timings,
        "warnings": output.warnings,
        "calibrate": output.calibration,
        "baseline_failures": baseline_failures,
        "track": estimation.map(|e| &e.tracks).map(|t| serde_json::json!({
            "tracks": t.tracks.len(),
            "summary": {
                "tracks_started": t.diagnostics.tracks_started,
                "tracks_kept": t.diagnostics.tracks_kept,
                "mean_track_length": t.diagnostics.mean_track_length,
                "max_track_length": t.diagnostics.max_track_length,
            },
            "frames": t.diagnostics.frames,
        })),
        "associate": estimation.map(|e| &e.associations.diagnostics),
        "motion": estimation.map(|e| &e.motion.diagnostics),
        "rectify": output.rectify,
    })
}

/// Pretty JSON, written atomically.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text =
        serde_json::to_string_pretty(value).map_err(|e| Error::invalid(path, e.to_string()))?;
    write_atomically(path, text.as_bytes())
}
