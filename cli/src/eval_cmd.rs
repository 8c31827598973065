//! `flyscan eval`: scores a rectification against a simulated capture's truth (DESIGN §4 step 8)
//! and draws the point-error histograms beside metrics.json.

use clap::Args;
use flyscan_pipeline::eval_run::evaluate_and_plot;
use std::path::PathBuf;

/// Score a rectification output folder against the truth; writes OUT/metrics.json and
/// OUT/point_error_histogram.{png,svg}.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Output folder of `flyscan rectify`.
    output: PathBuf,
    /// The capture's truth folder (CAPTURE/truth).
    #[arg(long)]
    truth: PathBuf,
    /// The capture folder, when it is no longer where the rectification ran (e.g. results
    /// downloaded from the service).
    #[arg(long)]
    capture: Option<PathBuf>,
    /// Evaluate at most this many evenly spaced points (0 = all).
    #[arg(long, default_value_t = 0)]
    max_points: usize,
    /// A static capture of the same scene: register the rectified cloud (and each baseline's)
    /// to it and report the closest-point distance (C2C).
    #[arg(long)]
    reference: Option<PathBuf>,
}

/// Runs the command and prints a table.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let evaluation = evaluate_and_plot(
        &args.output,
        &args.truth,
        args.capture.as_deref(),
        args.max_points,
        args.reference.as_deref(),
    )?;
    let m = &evaluation.metrics;
    if let Some(c2c) = &m.c2c_to_reference_m {
        println!(
            "{:<20} {:>14} {:>14}",
            "C2C to reference", "median mm", "p95 mm"
        );
        for (name, s) in c2c {
            println!(
                "{:<20} {:>14.1} {:>14.1}",
                name,
                s.median * 1e3,
                s.p95 * 1e3
            );
        }
    }
    println!(
        "{:<20} {:>12} {:>12} {:>12} {:>10} {:>10}",
        "trajectory", "median mm", "p95 mm", "rmse mm", "ATE mm", "rot deg"
    );
    let rows = std::iter::once(("method", &m.method))
        .chain(m.baselines.iter().map(|(k, v)| (k.as_str(), v)));
    for (name, v) in rows {
        println!(
            "{:<20} {:>12.1} {:>12.1} {:>12.1} {:>10.1} {:>10.3}",
            name,
            v.point_error_m.median * 1e3,
            v.point_error_m.p95 * 1e3,
            v.point_error_m.rmse * 1e3,
            v.ate_m * 1e3,
            v.rotation_rmse_deg
        );
    }
    for (name, why) in &m.baseline_failures {
        println!("{name:<20} no solution: {why}");
    }
    let written: Vec<String> = evaluation
        .files
        .iter()
        .map(|f| args.output.join(f).display().to_string())
        .collect();
    println!("wrote {}", written.join(", "));
    Ok(())
}
