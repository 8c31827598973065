//! `flyscan eval`: scores a rectification against a simulated capture's truth, a ground scan
//! of the same site, or both (DESIGN §4 step 8), and draws the histograms, the distance
//! pictures and evaluation.html beside metrics.json.

use anyhow::bail;
use clap::Args;
use flyscan_pipeline::Config;
use flyscan_pipeline::eval_run::{EvalRequest, evaluate_and_plot};
use std::path::PathBuf;

/// Score a rectification output folder against the truth and/or a reference ground scan;
/// writes OUT/metrics.json, the histograms and OUT/evaluation.html.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Output folder of `flyscan rectify`.
    output: PathBuf,
    /// The capture's truth folder (CAPTURE/truth), for simulated captures.
    #[arg(long, required_unless_present = "reference")]
    truth: Option<PathBuf>,
    /// The capture folder, when it is no longer where the rectification ran (e.g. results
    /// downloaded from the service).
    #[arg(long)]
    capture: Option<PathBuf>,
    /// Evaluate at most this many evenly spaced points (0 = all against the truth, 200,000
    /// against a reference).
    #[arg(long, default_value_t = 0)]
    max_points: usize,
    /// A ground scan of the same site (a static capture folder or a scan file): register the
    /// rectified cloud (and each baseline's) to it and report each one's distance to its
    /// local surface, where the reference is dense enough to have one.
    #[arg(long)]
    reference: Option<PathBuf>,
    /// A JSON file of settings (the configuration root; `compare` for the comparison with the
    /// reference, `baselines` for baselines fitted here); without it, those the rectification
    /// ran with.
    #[arg(long)]
    config: Option<PathBuf>,
}

/// Runs the command and prints tables; fails (after writing metrics.json) when the
/// registration onto the reference is not trusted.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let config = args.config.as_deref().map(Config::read).transpose()?;
    let evaluation = evaluate_and_plot(&EvalRequest {
        out_dir: &args.output,
        truth_dir: args.truth.as_deref(),
        capture_dir: args.capture.as_deref(),
        reference: args.reference.as_deref(),
        max_points: args.max_points,
        config: config.as_ref(),
    })?;
    let m = &evaluation.metrics;
    if let Some(method) = &m.method {
        println!(
            "{:<20} {:>12} {:>12} {:>12} {:>10} {:>10}",
            "against the truth", "median mm", "p95 mm", "rmse mm", "ATE mm", "rot deg"
        );
        let rows = std::iter::once(("method", method))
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
    }
    if let Some(r) = &m.reference {
        let g = &r.registration;
        println!(
            "registered to {} ({}, {:?}): {} inliers, overlap {:.1} % of the cloud and {:.1} % \
             of the reference, residual {:.1} mm RMS",
            r.reference,
            g.direction,
            g.route,
            g.inliers,
            g.overlap_cloud * 100.0,
            g.overlap_reference * 100.0,
            g.rmse_m * 1e3
        );
        if !r.series.is_empty() {
            println!(
                "{:<20} {:>10} {:>10} {:>10} {:>10} {:>9} {:>11} {:>11}",
                "against the reference",
                "3D est mm",
                "median mm",
                "p95 mm",
                "signed mm",
                "compared",
                "M3C2 mm",
                "nearest mm"
            );
            let order = std::iter::once("method").chain(
                r.series
                    .keys()
                    .map(String::as_str)
                    .filter(|k| *k != "method"),
            );
            for name in order {
                let Some(s) = r.series.get(name) else {
                    continue;
                };
                let estimate = s
                    .paired
                    .as_ref()
                    .and_then(|p| p.error_3d_median_m)
                    .map_or("beyond".to_string(), |e| format!("{:.1}", e * 1e3));
                println!(
                    "{:<20} {:>10} {:>10.1} {:>10.1} {:>10.1} {:>8.1}% {:>11.1} {:>11.1}",
                    name,
                    estimate,
                    s.distance_m.median * 1e3,
                    s.distance_m.p95 * 1e3,
                    s.signed_median_m * 1e3,
                    s.share_compared * 100.0,
                    s.m3c2.distance_m.median * 1e3,
                    s.nearest_point_m.median * 1e3
                );
            }
        }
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
    if let Some(why) = m.reference_refusal() {
        bail!("no comparison with the reference: {why}");
    }
    Ok(())
}
