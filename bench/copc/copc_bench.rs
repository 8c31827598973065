//! Time to write a cloud as COPC (`flyscan_pipeline::formats::copc`, what rectify, align and
//! survey jobs publish as `*.copc.laz`): reads a scan file (a rectification's
//! `rectified.e57`, any format flyscan reads) or, given `sim:SCENE:SCALE`, simulates that
//! capture's scan (one frame: only the cloud matters) moved into W by the rig's extrinsic, as
//! the dashboard's viewer bench does; then writes it RUNS times, timing each, and leaves the
//! last file at OUT for the Python check (bench/copc/check_laspy.py).
//!
//!   cargo run --example copc_bench -- SOURCE OUT [RUNS]      (bench/copc/run.sh)

use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::formats::{copc, read_single_scan};
use flyscan_pipeline::lod::raw_view;
use flyscan_pipeline::progress::GO_ON;
use flyscan_pipeline::scan::Scan;
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The cloud to write: a scan file, or a simulated scan in W.
fn cloud(source: &str, work: &Path) -> anyhow::Result<Scan> {
    let Some(spec) = source.strip_prefix("sim:") else {
        return Ok(read_single_scan(Path::new(source))?);
    };
    let mut parts = spec.split(':');
    let scene = match parts.next() {
        Some("temple") => SceneKind::Temple,
        _ => SceneKind::Hall,
    };
    let scale = match parts.next() {
        Some("tiny") => Scale::Tiny,
        Some("small") => Scale::Small,
        _ => Scale::Standard,
    };
    let dir = work.join("capture");
    let config = SimConfig {
        give_extrinsic: true,
        max_frames: Some(1),
        ..SimConfig::new(scene, MotionKind::Balloon, scale, 1)
    };
    flyscan_sim::simulate(&config, &dir, &|_| {})?;
    let capture = Capture::open(&dir)?;
    let Some(extrinsic) = capture.rig.extrinsic.as_ref() else {
        anyhow::bail!("the simulated rig has no extrinsic");
    };
    Ok(raw_view(&capture.scan, &extrinsic.camera_from_scanner()))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(source), Some(out)) = (args.first(), args.get(1)) else {
        anyhow::bail!("usage: copc_bench SOURCE OUT [RUNS]");
    };
    let out = PathBuf::from(out);
    let runs: usize = args.get(2).and_then(|r| r.parse().ok()).unwrap_or(3);
    let work = tempfile::tempdir()?;
    let loaded = Instant::now();
    let scan = cloud(source, work.path())?;
    eprintln!(
        "{} points from {source} in {:.1} s",
        scan.len(),
        loaded.elapsed().as_secs_f64()
    );
    let mut times = Vec::new();
    for _ in 0..runs.max(1) {
        let started = Instant::now();
        copc::write(&out, &scan, &|| GO_ON)?;
        times.push(started.elapsed().as_secs_f64());
    }
    let size = std::fs::metadata(&out)?.len();
    println!(
        "source: {source}; {} points (time {}, intensity {}, colour {}); {:.1} MiB ({:.2} bytes a point)",
        scan.len(),
        scan.time_s.is_some(),
        scan.intensity.is_some(),
        scan.color.is_some(),
        size as f64 / (1 << 20) as f64,
        size as f64 / scan.len().max(1) as f64
    );
    println!();
    println!("| run | write s | points/s |");
    println!("|---|---|---|");
    for (i, t) in times.iter().enumerate() {
        println!(
            "| {} | {t:.2} | {:.2} M |",
            i + 1,
            scan.len() as f64 / t / 1e6
        );
    }
    Ok(())
}
