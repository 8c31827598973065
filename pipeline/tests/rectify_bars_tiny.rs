//! The rectification issue's accuracy bar, at the tiny scale: for several seeds, scenes and
//! motions, the whole pipeline (as `flyscan rectify` runs it) against the truth and against
//! every baseline (as `flyscan eval` scores them). The small-scale bar is median ≤ 2 cm,
//! p95 ≤ 6 cm, ≥ 10x below raw; tiny captures have a quarter of the pixels and of the frames
//! and a 5 s scan, so the thresholds here are wider (measured figures in bench/RESULTS.md).

use flyscan_pipeline::Config;
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::eval_run::evaluate_output;
use flyscan_pipeline::formats::ScanFormat;
use flyscan_pipeline::outputs::{OutputRequest, write_outputs};
use flyscan_pipeline::progress::GO_ON;
use flyscan_pipeline::rectify::{self, ExtrinsicSource, RectifyRequest};
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};

/// Largest median point error of the method at tiny, metres.
const TINY_MEDIAN_M: f64 = 0.03;
/// Largest 95th percentile, metres.
const TINY_P95_M: f64 = 0.12;
/// The method's median is at least this many times below raw.
const TINY_BELOW_RAW: f64 = 10.0;

fn check(scene: SceneKind, motion: MotionKind, seed: u64) {
    let tmp = tempfile::tempdir().expect("tempdir");
    let cap_dir = tmp.path().join("capture");
    let config = SimConfig {
        give_extrinsic: true,
        ..SimConfig::new(scene, motion, Scale::Tiny, seed)
    };
    flyscan_sim::simulate(&config, &cap_dir, &|_| {}).expect("simulate");
    let capture = Capture::open(&cap_dir).expect("open capture");
    assert!(capture.rig.extrinsic.is_some(), "extrinsic given");
    let pipeline = Config::default();
    let request = RectifyRequest {
        capture: &capture,
        extrinsic: ExtrinsicSource::Rig,
        trajectory: None,
        baselines: false,
    };
    let output = rectify::run(&request, &pipeline, &|_, _| GO_ON)
        .expect("rectify")
        .expect_solved("rectify");
    let out_dir = tmp.path().join("out");
    write_outputs(
        &out_dir,
        &OutputRequest {
            capture: &capture,
            output: &output,
            config: &pipeline,
            format: ScanFormat::Ply,
            given_trajectory: None,
        },
        false,
    )
    .expect("write outputs");
    let metrics = evaluate_output(&out_dir, &cap_dir.join("truth"), None, 100_000).expect("eval");
    let method = &metrics
        .method
        .as_ref()
        .expect("truth metrics")
        .point_error_m;
    let mut lines = vec![format!(
        "{scene:?} {motion:?} seed {seed}: method median {:.1} mm, p95 {:.1} mm",
        method.median * 1e3,
        method.p95 * 1e3
    )];
    for (name, b) in &metrics.baselines {
        lines.push(format!(
            "  {name}: median {:.1} mm, p95 {:.1} mm",
            b.point_error_m.median * 1e3,
            b.point_error_m.p95 * 1e3
        ));
    }
    let report = lines.join("\n");
    eprintln!("{report}");
    assert!(
        metrics.baseline_failures.is_empty(),
        "{:?}",
        metrics.baseline_failures
    );
    assert!(
        method.median <= TINY_MEDIAN_M && method.p95 <= TINY_P95_M,
        "{report}"
    );
    let raw = &metrics.baselines["raw"].point_error_m;
    assert!(method.median * TINY_BELOW_RAW <= raw.median, "{report}");
    for (name, b) in &metrics.baselines {
        assert!(
            method.median < b.point_error_m.median,
            "the method is not below {name}:\n{report}"
        );
    }
}

#[test]
fn temple_balloon_seed_1_meets_the_tiny_bar() {
    check(SceneKind::Temple, MotionKind::Balloon, 1);
}

#[test]
fn temple_crane_seed_2_meets_the_tiny_bar() {
    check(SceneKind::Temple, MotionKind::Crane, 2);
}

#[test]
fn hall_balloon_seed_3_meets_the_tiny_bar() {
    check(SceneKind::Hall, MotionKind::Balloon, 3);
}

#[test]
fn hall_crane_seed_4_meets_the_tiny_bar() {
    check(SceneKind::Hall, MotionKind::Crane, 4);
}
