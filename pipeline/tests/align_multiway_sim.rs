//! Multiway alignment of a simulated survey (generated here): five captures of the temple,
//! three aerial (balloon, rectified by their true trajectories so that the errors are the
//! alignment's alone) and two static ground scans, up to 29 m apart, headings spread over
//! 360°, the last one overlapping the first little (the survey of bench/multiway/run.sh).
//! Aligned with no guess, every pair registered and the poses solved jointly; each scan must
//! land within the bar of the truth (1 cm, 0.05°), and the report must say, per pair
//! and per scan, what the graph made of it.
//!
//! The captures are `tiny` (5 s, two frames: no landmarks are used) with a denser scan grid
//! than tiny's 256 × 120 (`flyscan_sim::survey`): tiny's own clouds (about 0.5 m point spacing at 20 m)
//! bound each pair to about 1.5 cm and 0.05°, and the survey's worst scan was 57.6 mm and
//! 0.059° off (bench/RESULTS.md, "Multiway alignment").
//!
//! Truth: `T_0k = T_SC0(t0)⁻¹ · T_SCk(tk)`, W = the camera at each capture's first frame
//! exposure midpoint (a static capture's frame is its C).

use flyscan_pipeline::align::output::{
    MULTIWAY_REPORT_FILE, TransformsFile, diagnostics_json, write_alignment,
};
use flyscan_pipeline::align::pose_graph::EdgeVerdict;
use flyscan_pipeline::align::{AlignCloud, AlignConfig, align_multiway};
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::evaluate::Truth;
use flyscan_pipeline::pose::{Camera, Input, Pose, Reference, Scene, World};
use flyscan_pipeline::rectify::{RectifyConfig, move_points};
use flyscan_pipeline::trajectory::Trajectory;
use flyscan_sim::MotionKind;
use flyscan_sim::survey::{TEMPLE_SURVEY, simulate_survey};
use std::path::Path;

fn world_of(capture: &Path) -> Pose<Scene, Camera> {
    let c = Capture::open(capture).expect("capture");
    let truth = Truth::read(&capture.join("truth")).expect("truth");
    truth
        .t_scene_camera
        .pose_at(c.frames[0].t_mid_s())
        .expect("truth covers the first frame")
}

/// The capture's cloud in its W: rectified by the true trajectory (aerial), or moved into C by
/// the extrinsic (static). No landmarks: the geometric route registers every pair.
fn cloud_of(capture: &Path, aerial: bool) -> AlignCloud {
    let c = Capture::open(capture).expect("capture");
    let extrinsic = c.rig.extrinsic.expect("given").camera_from_scanner();
    let points = if aerial {
        let truth = Truth::read(&capture.join("truth")).expect("truth");
        let w_inv = Pose::<World, Scene>::world_at(&world_of(capture));
        let poses = truth
            .t_scene_camera
            .poses
            .iter()
            .map(|p| w_inv * p)
            .collect();
        let trajectory =
            Trajectory::new(truth.t_scene_camera.times_s.clone(), poses).expect("trajectory");
        move_points(&c.scan, &trajectory, &extrinsic, &RectifyConfig::default())
            .expect("rectify")
            .0
            .points
    } else {
        c.scan
            .points
            .iter()
            .map(|p| extrinsic.transform_array(p))
            .collect()
    };
    AlignCloud {
        name: capture
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        points,
        landmarks: None,
        viewpoint: if aerial {
            [0.0; 3]
        } else {
            (*extrinsic.translation()).into()
        },
    }
}

fn errors<A, B>(estimate: &Pose<A, B>, truth: &Pose<A, B>) -> (f64, f64) {
    (
        (estimate.translation() - truth.translation()).norm(),
        estimate.rotation().angle_to(truth.rotation()).to_degrees(),
    )
}

/// `t_first_other`: the first capture's W is the alignment's frame, the other's its input frame.
fn truth_between(first: &Path, other: &Path) -> Pose<Reference, Input> {
    let t: Pose<World, Camera> = Pose::world_at(&world_of(first)) * world_of(other);
    t.relabel_unchecked()
}

#[test]
fn a_five_capture_survey_is_aligned_jointly_within_the_bar() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let started = std::time::Instant::now();
    let dirs = simulate_survey(tmp.path()).expect("simulate");
    let clouds: Vec<AlignCloud> = dirs
        .iter()
        .zip(&TEMPLE_SURVEY)
        .map(|(d, s)| cloud_of(d, s.motion != MotionKind::Static))
        .collect();
    let truth: Vec<Pose<Reference, Input>> =
        dirs.iter().map(|d| truth_between(&dirs[0], d)).collect();
    let far = truth[4].translation().norm();
    assert!(
        far > 25.0 && far < 31.0,
        "the last capture is {far:.1} m from the first"
    );
    eprintln!(
        "simulated and rectified in {:.1} s: {:?} points",
        started.elapsed().as_secs_f64(),
        clouds.iter().map(|c| c.points.len()).collect::<Vec<_>>()
    );
    let config = AlignConfig::default();
    let started = std::time::Instant::now();
    let a = align_multiway(&clouds, None, &config, &|_| {})
        .expect("aligned")
        .into_result()
        .expect("a solution");
    let seconds = started.elapsed().as_secs_f64();
    let m = a.multiway.as_ref().expect("a multiway report");
    for p in &m.pairs {
        eprintln!(
            "{} -> {}: {:?} overlap {:.3} residual {:.2} mm inliers {} disagreement {:?} {:?}",
            p.source_name,
            p.target_name,
            p.route,
            p.overlap,
            p.residual_m * 1e3,
            p.inliers,
            p.graph_displacement_m.map(|d| d * 1e3),
            p.verdict
        );
    }
    let mut worst = (0.0f64, 0.0f64);
    for ((t, want), s) in a.transforms.iter().zip(&truth).zip(&m.scans).skip(1) {
        let (dt, dr) = errors(t, want);
        eprintln!(
            "{}: {:.2} mm, {:.4} deg (sigma {:?} mm, {:?} deg)",
            s.name,
            dt * 1e3,
            dr,
            s.sigma_translation_m.map(|v| v.map(|x| x * 1e3)),
            s.sigma_rotation_deg
        );
        worst = (worst.0.max(dt), worst.1.max(dr));
    }
    eprintln!(
        "multiway: worst {:.2} mm, {:.4} deg in {seconds:.1} s",
        worst.0 * 1e3,
        worst.1
    );
    // Every pair of five was a candidate; every scan is in the graph, the first its gauge.
    assert_eq!(m.candidate_pairs, 10);
    assert_eq!(m.pairs.len(), 10);
    assert_eq!(m.scans.len(), 5);
    assert!(
        m.registered_pairs >= 6,
        "{} pairs registered",
        m.registered_pairs
    );
    assert!(m.scans.iter().all(|s| s.pairs_kept >= 1));
    assert_eq!(m.scans[0].sigma_translation_m, Some([0.0; 3]));
    for s in &m.scans[1..] {
        let st = s.sigma_translation_m.expect("an uncertainty");
        assert!(st.iter().all(|v| *v > 0.0 && *v < 0.01), "{st:?}");
    }
    for p in m.pairs.iter().filter(|p| p.registered) {
        // Every registration was checked against what the other scan saw through.
        let conflicts = p.free_space_conflicts.expect("a free-space check");
        assert!((0.0..=2.0).contains(&conflicts), "{conflicts}");
        assert!(p.verdict.is_some() && !p.reason.is_empty());
        assert!(p.inliers > 0 && p.residual_m.is_finite() && p.overlap > 0.0);
        assert!(p.information[3][3] > 0.0);
    }
    assert!(a.pairs[0].is_none() && a.pairs[1..].iter().all(Option::is_some));
    // The bar: every scan within 1 cm and 0.05 degrees of the truth.
    assert!(
        worst.0 < 0.01 && worst.1 < 0.05,
        "worst {:.2} mm, {:.4} deg",
        worst.0 * 1e3,
        worst.1
    );

    // The output folder carries the report and the diagnostics.
    let inputs: Vec<flyscan_pipeline::align::inputs::LoadedScan> = clouds
        .iter()
        .map(|c| flyscan_pipeline::align::inputs::LoadedScan {
            kind: flyscan_pipeline::align::inputs::InputKind::ScanFile,
            cloud: c.clone(),
            scan: flyscan_pipeline::scan::Scan {
                name: c.name.clone(),
                points: c.points.iter().step_by(50).copied().collect(),
                ..Default::default()
            },
            landmark_source: "none".into(),
        })
        .collect();
    let out = tmp.path().join("aligned");
    let diag = diagnostics_json(&inputs, &a);
    let cfg = flyscan_pipeline::Config::default();
    write_alignment(&out, &inputs, &a, &cfg, None, &diag, false).expect("written");
    let report = std::fs::read_to_string(out.join(MULTIWAY_REPORT_FILE)).expect("report");
    assert!(
        report.contains("| a4 → a0 |") && report.contains("σ rotation"),
        "{report}"
    );
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("diagnostics.json")).expect("diagnostics"),
    )
    .expect("json");
    assert_eq!(json["multiway"]["pairs"].as_array().map(Vec::len), Some(10));
    let verdict = json["multiway"]["pairs"][0]["verdict"]
        .as_str()
        .unwrap_or("none");
    assert!(["kept", "kept_bridge", "cut", "none"].contains(&verdict));
    let kept = m
        .pairs
        .iter()
        .filter(|p| matches!(p.verdict, Some(EdgeVerdict::Kept | EdgeVerdict::KeptBridge)))
        .count();
    assert!(kept >= 4);
    let file = TransformsFile::read(&out.join("transforms.json")).expect("transforms");
    assert_eq!(file.scans.len(), 5);
}
