//! `flyscan rectify`: runs the rectification pipeline on a capture folder and writes its
//! outputs (DESIGN §3, §7).

use crate::progress::StageBars;
use anyhow::{Context as _, bail};
use clap::Args;
use clap::builder::PossibleValuesParser;
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::eval_run::run_fitted_baselines;
use flyscan_pipeline::formats::ScanFormat;
use flyscan_pipeline::outputs::{BASELINES_DIR, OutputRequest, write_outputs};
use flyscan_pipeline::rectify_capture::{PipelineConfig, rectify_capture, rig_extrinsic};
use flyscan_pipeline::rig::{Extrinsic, Rig};
use flyscan_pipeline::trajectory::Trajectory;
use std::path::PathBuf;

/// Rectify a capture: estimate the rig's motion and move every point by its own pose.
#[derive(Debug, Args)]
pub struct RectifyArgs {
    /// Capture folder (rig.json, scan, frames.csv, frames/).
    capture: PathBuf,
    /// Output folder.
    #[arg(short = 'o', long = "output")]
    output: PathBuf,
    /// A rig.json whose extrinsic replaces the capture's (e.g. from `flyscan calibrate`).
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// A static capture to calibrate from first (`flyscan calibrate` with defaults).
    #[arg(long, conflicts_with = "calibration")]
    calibration_capture: Option<PathBuf>,
    /// A TUM trajectory of the camera (`t_world_camera`): skip motion estimation and rectify
    /// with it; frames are then optional.
    #[arg(long)]
    trajectory: Option<PathBuf>,
    /// Format of the rectified cloud.
    #[arg(long, default_value = "e57", value_parser = PossibleValuesParser::new(["e57", "las", "laz", "ply"]))]
    format: String,
    /// A JSON file of stage settings (the `config` of a run.json); missing keys take defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Replace the output folder if it exists.
    #[arg(long)]
    overwrite: bool,
    /// Also fit the baselines (constant velocity, smooth C2, visual odometry) on the same
    /// inputs and save their trajectories in OUT/baselines for `flyscan eval`.
    #[arg(long)]
    baselines: bool,
}

/// Runs the command.
pub fn run(args: RectifyArgs) -> anyhow::Result<()> {
    let config: PipelineConfig = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("{} is not a pipeline config", path.display()))?
        }
        None => PipelineConfig::default(),
    };
    let format = ScanFormat::from_extension(std::path::Path::new(&format!("x.{}", args.format)))
        .context("unknown format")?;
    let capture = Capture::open(&args.capture)?;
    let (extrinsic, source) = match &args.calibration {
        None if args.calibration_capture.is_some() => {
            let dir = args
                .calibration_capture
                .as_deref()
                .unwrap_or(std::path::Path::new(""));
            let ex = flyscan_pipeline::calibrate::calibrate_capture_dir(dir)?;
            (ex, format!("calibrated from {}", dir.display()))
        }
        Some(path) => {
            let rig = Rig::read(path)?;
            let Some(ex) = rig.extrinsic else {
                bail!("{}: the calibration file has no extrinsic", path.display());
            };
            (ex, path.display().to_string())
        }
        None => {
            let (ex, source) = rig_extrinsic(&capture, args.trajectory.is_some())?;
            (Extrinsic::from_isometry(&ex), source.to_string())
        }
    };
    let given = match &args.trajectory {
        Some(path) => Some(Trajectory::read_tum(path)?),
        None => None,
    };
    let bars = StageBars::new();
    let output = rectify_capture(
        &capture,
        &extrinsic.camera_from_scanner(),
        given.as_ref(),
        &config,
        &|stage, f| bars.stage(stage, f),
    )?;
    bars.clear();
    let mut extra_files = Vec::new();
    let baselines_started = std::time::Instant::now();
    if args.baselines
        && let (Some(tracks), Some(associations)) = (&output.tracks, &output.associations)
    {
        for (kind, result) in run_fitted_baselines(&capture, tracks, associations) {
            match result {
                Ok(t) => extra_files.push((
                    format!("{BASELINES_DIR}/{kind}.tum"),
                    t.to_tum().into_bytes(),
                )),
                Err(e) => tracing::warn!("baseline {kind} found no solution: {e}"),
            }
        }
    }
    let baselines_s = baselines_started.elapsed().as_secs_f64();
    let written = write_outputs(
        &args.output,
        &OutputRequest {
            capture: &capture,
            output: &output,
            config: &config,
            format,
            calibration_source: source,
            given_trajectory: args.trajectory.as_deref(),
            extra_files,
        },
        args.overwrite,
    )?;
    for w in &output.warnings {
        tracing::warn!("{w}");
    }
    let t = &output.timings;
    if args.baselines {
        println!("baselines {baselines_s:.1} s");
    }
    println!(
        "rectified {} of {} points into {} ({} files); track {:.1} s, associate {:.1} s, motion {:.1} s, rectify {:.1} s, colour {:.1} s",
        output.rectify.points_out,
        output.rectify.points_in,
        args.output.display(),
        written.len(),
        t.track_s,
        t.associate_s,
        t.motion_s,
        t.rectify_s,
        t.colour_s
    );
    Ok(())
}
