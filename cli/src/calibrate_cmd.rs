//! `flyscan calibrate`: estimates the rig's extrinsic from a static capture (DESIGN §4 step 2,
//! §7) and writes it as a rig.json, with diagnostics and pictures beside it.

use anyhow::bail;
use clap::Args;
use flyscan_pipeline::calibrate::{self, CalibrateRequest, CalibrationRun};
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::outputs::REPORT_FILE;
use flyscan_pipeline::rig::Rig;
use flyscan_pipeline::{Config, Verdict};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

/// Calibrate the rig (camera ↔ scanner extrinsic) from a static capture, without targets.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Static capture folder (rig.json, scan, frames.csv, frames/).
    capture: PathBuf,
    /// The rig.json to write (the capture's rig with the estimated extrinsic).
    #[arg(short = 'o', long = "output")]
    output: PathBuf,
    /// A rig.json whose extrinsic is refined instead of searched for from scratch.
    #[arg(long)]
    init: Option<PathBuf>,
    /// A JSON file of settings (the configuration root; calibration reads its `calibrate`
    /// section); missing keys take defaults, unknown ones are refused.
    #[arg(long)]
    config: Option<PathBuf>,
}

/// Runs the command.
pub fn run(args: CalibrateArgs) -> anyhow::Result<()> {
    let config = match &args.config {
        Some(path) => Config::read(path)?,
        None => Config::default(),
    };
    let capture = Capture::open(&args.capture)?;
    let init = match &args.init {
        Some(path) => {
            let rig = Rig::read(path)?;
            let Some(ex) = rig.extrinsic else {
                bail!("{}: the --init rig file has no extrinsic", path.display());
            };
            Some(ex.camera_from_scanner())
        }
        None => None,
    };
    let bar = ProgressBar::new(1000);
    bar.set_style(
        ProgressStyle::with_template("calibrate [{elapsed_precise}] {wide_bar} {percent:>3}%")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let request = CalibrateRequest {
        capture: &capture,
        init: init.as_ref(),
        output: &args.output,
    };
    let run = calibrate::run(&request, &config, &|f| {
        bar.set_position((f.clamp(0.0, 1.0) * 1000.0) as u64)
    });
    bar.finish_and_clear();
    let CalibrationRun {
        calibration: cal,
        diagnostics_dir: dir,
    } = match run? {
        Verdict::Solved(run) => run,
        Verdict::NoSolution(n) => {
            // No rig: the diagnostics folder beside it says why; the exit code says there is none.
            let report = calibrate::diagnostics_dir(&args.output).join(REPORT_FILE);
            return Err(anyhow::Error::new(n).context(format!("{} says why", report.display())));
        }
    };
    let d = &cal.diagnostics;
    for w in &d.warnings {
        tracing::warn!("{w}");
    }
    let (q, t) = cal.extrinsic_camera_scanner.to_wxyz();
    println!(
        "wrote {} (diagnostics in {}): rotation wxyz [{:.6}, {:.6}, {:.6}, {:.6}], translation [{:.4}, {:.4}, {:.4}] m; \
         1σ {:.3}° / {:.4} m; matches {} → {} after RANSAC, {} patches refined, residual rms {:.3}°",
        args.output.display(),
        dir.display(),
        q[0],
        q[1],
        q[2],
        q[3],
        t[0],
        t[1],
        t[2],
        d.sigma_rotation_deg,
        d.sigma_translation_m,
        d.matches_before_ransac,
        d.matches_after_ransac,
        d.refine_patches,
        d.residual_rms_deg
    );
    Ok(())
}
