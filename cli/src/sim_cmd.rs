//! `flyscan sim`: writes a simulated capture with its truth (DESIGN §5, §7).

use anyhow::Context as _;
use clap::Args;
use clap::builder::PossibleValuesParser;
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig, simulate};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

/// Simulate a capture (scan.e57, frames, rig.json) with ground truth in DIR/truth.
#[derive(Debug, Args)]
pub struct SimArgs {
    /// Scene to scan.
    #[arg(long, value_parser = PossibleValuesParser::new(["temple", "hall"]))]
    scene: String,
    /// Motion of the rig.
    #[arg(long, value_parser = PossibleValuesParser::new(["balloon", "crane", "static"]))]
    motion: String,
    /// Size preset (DESIGN §5).
    #[arg(long, value_parser = PossibleValuesParser::new(["tiny", "small", "standard", "full"]))]
    scale: String,
    /// Random seed: noise, motion and the extrinsic (the scene does not depend on it).
    #[arg(long)]
    seed: u64,
    /// Mean camera position in the scene frame, metres: X,Y,Z.
    #[arg(long, value_parser = parse_origin, allow_hyphen_values = true)]
    origin: Option<[f64; 3]>,
    /// Mean heading of the camera's x axis, degrees counter-clockwise from the scene's x axis.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    heading: f64,
    /// Put the true extrinsic into rig.json (otherwise only truth/rig.json has it).
    #[arg(long)]
    give_extrinsic: bool,
    /// Render only the first N frames (for quick looks and benchmarks).
    #[arg(long)]
    max_frames: Option<u32>,
    /// Output folder.
    #[arg(short = 'o', long = "output")]
    output: PathBuf,
}

fn parse_origin(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("origin must be X,Y,Z in metres: {e}"))?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
        _ => Err(format!(
            "origin must be three finite numbers X,Y,Z, got {s:?}"
        )),
    }
}

/// Runs the simulation with a progress bar.
pub fn run(args: SimArgs) -> anyhow::Result<()> {
    let scene: SceneKind = args.scene.parse().map_err(anyhow::Error::msg)?;
    let motion: MotionKind = args.motion.parse().map_err(anyhow::Error::msg)?;
    let scale: Scale = args.scale.parse().map_err(anyhow::Error::msg)?;
    let config = SimConfig {
        origin_s: args.origin,
        heading_deg: args.heading,
        give_extrinsic: args.give_extrinsic,
        max_frames: args.max_frames,
        ..SimConfig::new(scene, motion, scale, args.seed)
    };
    let bar = ProgressBar::new(1000);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{elapsed_precise}] {wide_bar} {percent}% (eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message(format!("sim {scene} {motion} {scale}"));
    let summary = simulate(&config, &args.output, &|f| {
        bar.set_position((f * 1000.0).round() as u64);
    })
    .with_context(|| format!("simulating into {}", args.output.display()))?;
    bar.finish_and_clear();
    println!(
        "wrote {}: {} points, {} frames, {} triangles; scan {:.2} s, frames {:.2} s, total {:.2} s",
        args.output.display(),
        summary.points,
        summary.frames,
        summary.triangles,
        summary.scan_s,
        summary.frames_s,
        summary.total_s
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origin_parsing() {
        assert_eq!(parse_origin("1,-2.5, 3"), Ok([1.0, -2.5, 3.0]));
        assert!(parse_origin("1,2").is_err());
        assert!(parse_origin("1,2,nan").is_err());
        assert!(parse_origin("a,b,c").is_err());
    }
}
