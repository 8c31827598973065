//! `flyscan rectify`: runs the rectification pipeline on a capture folder and writes its
//! outputs (DESIGN §3, §7).

use crate::progress::StageBars;
use anyhow::{Context as _, bail};
use clap::Args;
use clap::builder::PossibleValuesParser;
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::formats::{ScanFormat, copc};
use flyscan_pipeline::outputs::{OutputRequest, REPORT_FILE, write_no_solution, write_outputs};
use flyscan_pipeline::progress::GO_ON;
use flyscan_pipeline::rectify::{self, ExtrinsicSource, RectifyRequest};
use flyscan_pipeline::rig::Rig;
use flyscan_pipeline::trajectory::Trajectory;
use flyscan_pipeline::{Config, Verdict};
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
    /// A static capture to calibrate from first (`flyscan calibrate` with the config's
    /// `calibrate` section).
    #[arg(long, conflicts_with = "calibration")]
    calibration_capture: Option<PathBuf>,
    /// A TUM trajectory of the camera (`t_world_camera`): skip motion estimation and rectify
    /// with it; frames are then optional.
    #[arg(long)]
    trajectory: Option<PathBuf>,
    /// Format of the rectified cloud.
    #[arg(long, default_value = "e57", value_parser = PossibleValuesParser::new(["e57", "las", "laz", "ply"]))]
    format: String,
    /// A JSON file of settings, every stage's section under one root (the `config` of a
    /// run.json); missing keys take defaults, unknown ones are refused.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Replace the output folder if it exists.
    #[arg(long)]
    overwrite: bool,
    /// Also write the rectified cloud as COPC (OUT/rectified.copc.laz, cloud-optimised LAZ),
    /// which QGIS, PDAL and Potree open level by level.
    #[arg(long)]
    copc: bool,
    /// Also fit the baselines (constant velocity, smooth C2, visual odometry) on the same
    /// inputs and save their trajectories in OUT/baselines for `flyscan eval`.
    #[arg(long)]
    baselines: bool,
}

/// Runs the command.
pub fn run(args: RectifyArgs) -> anyhow::Result<()> {
    let config = match &args.config {
        Some(path) => Config::read(path)?,
        None => Config::default(),
    };
    let format = ScanFormat::from_extension(std::path::Path::new(&format!("x.{}", args.format)))
        .context("unknown format")?;
    let capture = Capture::open(&args.capture)?;
    let static_capture = args
        .calibration_capture
        .as_deref()
        .map(Capture::open)
        .transpose()?;
    let extrinsic = match (&args.calibration, &static_capture) {
        (Some(path), _) => {
            let Some(extrinsic) = Rig::read(path)?.extrinsic else {
                bail!("{}: the calibration file has no extrinsic", path.display());
            };
            ExtrinsicSource::Given {
                extrinsic,
                source: path.display().to_string(),
            }
        }
        (None, Some(static_capture)) => ExtrinsicSource::Calibrate(static_capture),
        (None, None) => ExtrinsicSource::Rig,
    };
    let given = args
        .trajectory
        .as_deref()
        .map(Trajectory::read_tum)
        .transpose()?;
    let request = RectifyRequest {
        capture: &capture,
        extrinsic,
        trajectory: given.as_ref(),
        baselines: args.baselines,
    };
    let bars = StageBars::new();
    let rectification = rectify::run(&request, &config, &|stage, f| {
        bars.stage(stage, f);
        GO_ON
    });
    bars.clear();
    let rectification = match rectification? {
        Verdict::Solved(r) => r,
        Verdict::NoSolution(n) => {
            // The folder says why there is no result; the exit code says there is none.
            write_no_solution(&args.output, &capture, &n, &config, args.overwrite)?;
            let report = args.output.join(REPORT_FILE);
            return Err(anyhow::Error::new(n).context(format!("{} says why", report.display())));
        }
    };
    let mut written = write_outputs(
        &args.output,
        &OutputRequest {
            capture: &capture,
            output: &rectification,
            config: &config,
            format,
            given_trajectory: args.trajectory.as_deref(),
        },
        args.overwrite,
    )?;
    if args.copc {
        let path = args.output.join(copc::copc_file_name("rectified"));
        copc::write(&path, &rectification.rectified, &|| GO_ON)?;
        written.push(path);
    }
    for w in &rectification.warnings {
        tracing::warn!("{w}");
    }
    for (kind, fitted) in &rectification.baselines {
        match fitted {
            Ok(Verdict::Solved(_)) => {}
            Ok(Verdict::NoSolution(n)) => tracing::warn!("baseline {kind}: {n}"),
            Err(e) => tracing::warn!("baseline {kind} failed: {e}"),
        }
    }
    let t = &rectification.timings;
    if args.baselines {
        println!("baselines {:.1} s", t.baselines_s);
    }
    println!(
        "rectified {} of {} points into {} ({} files); track {:.1} s, associate {:.1} s, motion {:.1} s, rectify {:.1} s, colour {:.1} s",
        rectification.rectify.points_out,
        rectification.rectify.points_in,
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
