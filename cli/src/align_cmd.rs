//! `flyscan align`: brings rectified scans, static captures and plain scan files into the
//! first one's frame (DESIGN §4 step 7) and writes the merged cloud, the transforms, the
//! diagnostics and a top view (and, with `--copc`, the merged cloud as COPC).

use crate::progress::StageBars;
use anyhow::bail;
use clap::Args;
use flyscan_pipeline::align::AlignRoute;
use flyscan_pipeline::align::output::TransformsFile;
use flyscan_pipeline::align::{self, AlignRequest, AlignRun};
use flyscan_pipeline::formats::copc;
use flyscan_pipeline::outputs::REPORT_FILE;
use flyscan_pipeline::progress::GO_ON;
use flyscan_pipeline::{Config, Verdict};
use std::path::PathBuf;

/// Align scans into the first one's frame, with no initial guess needed.
#[derive(Debug, Args)]
pub struct AlignArgs {
    /// Rectify output folders, static capture folders or scan files (the first is the frame).
    #[arg(required = true, num_args = 2..)]
    scans: Vec<PathBuf>,
    /// Output folder.
    #[arg(short = 'o', long = "output")]
    output: PathBuf,
    /// Thin the merged cloud to one point per voxel of this edge, metres.
    #[arg(long)]
    voxel: Option<f64>,
    /// A transforms.json with an initial transform per scan (into the first one's frame):
    /// ICP alone refines them.
    #[arg(long)]
    guess: Option<PathBuf>,
    /// Global registration: landmarks first with the geometric fallback, or one of them.
    #[arg(long, value_enum, default_value_t = AlignRoute::Auto)]
    route: AlignRoute,
    /// A JSON file of settings, every stage's section under one root (the `config` of a
    /// diagnostics.json; alignment reads `align`, and `track` / `associate` for inputs without
    /// stored landmarks); missing keys take defaults, unknown ones are refused.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Also write the merged cloud as COPC (OUT/merged.copc.laz, cloud-optimised LAZ), which
    /// QGIS, PDAL and Potree open level by level.
    #[arg(long)]
    copc: bool,
    /// Replace the output folder if it exists.
    #[arg(long)]
    overwrite: bool,
}

/// Runs the command.
pub fn run(args: AlignArgs) -> anyhow::Result<()> {
    let mut config = match &args.config {
        Some(path) => Config::read(path)?,
        None => Config::default(),
    };
    config.align.route = args.route;
    if let Some(v) = args.voxel
        && !(v.is_finite() && v > 0.0)
    {
        bail!("--voxel must be a positive length in metres, got {v}");
    }
    let guesses = match &args.guess {
        Some(path) => {
            let file = TransformsFile::read(path)?;
            if file.scans.len() != args.scans.len() {
                bail!(
                    "{}: {} transforms for {} scans",
                    path.display(),
                    file.scans.len(),
                    args.scans.len()
                );
            }
            Some(file.poses())
        }
        None => None,
    };
    let bars = StageBars::new();
    let run = align::run(
        &AlignRequest {
            inputs: &args.scans,
            guesses: guesses.as_deref(),
            config: &config,
            voxel_m: args.voxel,
            output: &args.output,
            overwrite: args.overwrite,
        },
        &|phase, f| bars.update(if phase == "load" { "load" } else { "align" }, f),
    );
    bars.clear();
    let run = match run? {
        Verdict::Solved(run) => run,
        Verdict::NoSolution(n) => {
            // The folder says why there is no result; the exit code says there is none.
            let report = args.output.join(REPORT_FILE);
            return Err(anyhow::Error::new(n).context(format!("{} says why", report.display())));
        }
    };
    let AlignRun {
        inputs,
        alignment,
        load_s,
        align_s,
        merged,
        ..
    } = run;
    println!(
        "{:<24} {:>10} {:>8} {:>8} {:>10} {:>10}  translation m / rotation wxyz",
        "scan", "route", "matches", "inliers", "overlap", "rmse mm"
    );
    for (k, input) in inputs.iter().enumerate() {
        let (q, t) = alignment.transforms[k].to_wxyz();
        let (route, matches, inliers, overlap, rmse) = match alignment.pairs[k].as_ref() {
            Some((_, r)) => {
                let (m, i) = match (&r.geometric, &r.landmarks) {
                    (Some(g), _) if r.route == flyscan_pipeline::align::Route::Geometric => {
                        (g.matches, g.inliers)
                    }
                    (_, Some(l)) => (l.matches, l.inliers),
                    _ => (0, 0),
                };
                (
                    format!("{:?}", r.route).to_lowercase(),
                    m,
                    i,
                    r.icp.overlap,
                    r.icp.rmse_m * 1e3,
                )
            }
            None => ("frame".into(), 0, 0, 1.0, 0.0),
        };
        println!(
            "{:<24} {:>10} {:>8} {:>8} {:>10.3} {:>10.2}  [{:.4}, {:.4}, {:.4}] / [{:.6}, {:.6}, {:.6}, {:.6}]",
            input.cloud.name,
            route,
            matches,
            inliers,
            overlap,
            rmse,
            t[0],
            t[1],
            t[2],
            q[0],
            q[1],
            q[2],
            q[3]
        );
    }
    if args.copc {
        let path = args.output.join(copc::copc_file_name("merged"));
        copc::write(&path, &merged, &|| GO_ON)?;
    }
    println!(
        "wrote {} (load {load_s:.1} s, align {align_s:.1} s)",
        args.output.display()
    );
    Ok(())
}
