//! Accuracy without ground truth (the paper's Fig. 8) on simulated pairs of both scenes,
//! generated here: a tiny aerial capture rectified by the whole pipeline, and a static ground
//! capture of the same scene as the reference (a terrestrial scanner samples far more densely
//! than the tiny aerial one: at the temple's distances a tiny ground scan is dense nowhere, so
//! its ground scan is at the small scale). Where the truth exists, the
//! reference-based estimate of the method's median error must agree with its per-point truth
//! error (within 1.5x, or 2 mm), and the method and the baselines must come out in the same
//! order by both measures (series whose truth medians lie within 25 % of each other are a
//! tie). A reference of another scene is refused with its reason.

use flyscan_pipeline::Config;
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::eval_run::{
    EVALUATION_PAGE, EvalRequest, REFERENCE_HISTOGRAM_STEM, evaluate_and_plot,
};
use flyscan_pipeline::evaluate::Truth;
use flyscan_pipeline::formats::ScanFormat;
use flyscan_pipeline::outputs::{OutputRequest, write_outputs};
use flyscan_pipeline::progress::GO_ON;
use flyscan_pipeline::rectify::{self, ExtrinsicSource, RectifyRequest};
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

struct Sims {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

/// The captures, simulated and rectified once for all tests of this file: `<scene>-aerial`
/// (with its rectification in `<scene>-out`) and `<scene>-ground`.
fn sims() -> &'static Sims {
    static SIMS: OnceLock<Sims> = OnceLock::new();
    SIMS.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path().to_path_buf();
        let runs: Vec<(&str, SimConfig)> = vec![
            (
                "temple-aerial",
                SimConfig::new(SceneKind::Temple, MotionKind::Balloon, Scale::Tiny, 1),
            ),
            (
                "temple-ground",
                SimConfig {
                    origin_s: Some([-30.0, -10.0, 1.6]),
                    max_frames: Some(4),
                    ..SimConfig::new(SceneKind::Temple, MotionKind::Static, Scale::Small, 1)
                },
            ),
            (
                "hall-aerial",
                SimConfig::new(SceneKind::Hall, MotionKind::Balloon, Scale::Tiny, 3),
            ),
            (
                "hall-ground",
                SimConfig {
                    max_frames: Some(4),
                    ..SimConfig::new(SceneKind::Hall, MotionKind::Static, Scale::Tiny, 3)
                },
            ),
        ];
        std::thread::scope(|s| {
            for (name, config) in &runs {
                let out = root.join(name);
                s.spawn(move || {
                    let config = SimConfig {
                        give_extrinsic: true,
                        ..config.clone()
                    };
                    flyscan_sim::simulate(&config, &out, &|_| {}).expect("simulate");
                });
            }
        });
        for scene in ["temple", "hall"] {
            rectify(
                &root.join(format!("{scene}-aerial")),
                &root.join(format!("{scene}-out")),
            );
        }
        Sims { _dir: dir, root }
    })
}

fn rectify(capture_dir: &Path, out_dir: &Path) {
    let capture = Capture::open(capture_dir).expect("open capture");
    assert!(capture.rig.extrinsic.is_some(), "extrinsic given");
    let config = Config::default();
    let request = RectifyRequest {
        capture: &capture,
        extrinsic: ExtrinsicSource::Rig,
        trajectory: None,
        baselines: false,
    };
    let output = rectify::run(&request, &config, &|_, _| GO_ON)
        .expect("rectify")
        .expect_solved("rectify");
    write_outputs(
        out_dir,
        &OutputRequest {
            capture: &capture,
            output: &output,
            config: &config,
            format: ScanFormat::Ply,
            given_trajectory: None,
        },
        false,
    )
    .expect("write outputs");
}

/// Truth medians closer than this ratio are a tie that no measurement along surface normals
/// resolves. Not tightened (issue 20, bench/RESULTS.md): the 3D estimate sees only each
/// error's component along the reference's normal and assumes errors point every way alike,
/// and how far they do differs per series. The true errors' own normal components (no
/// measurement noise), scaled as the estimate scales them, already swap what the estimate
/// swaps: on the tiny hall 22.2 mm for smooth_c2 and 20.8 mm for visual_odometry (3D 19.2
/// and 21.1 mm on the same cores), on the small hall 182 mm for raw and 185 mm for
/// constant_velocity (3D 500 and 440 mm). A local 3D displacement (neighbouring cores' M3C2
/// distances solved for one translation) was tried and read the method at over 100x its
/// truth.
const TIE_RATIO: f64 = 1.25;

/// Pairs of series that the reference-based estimate orders otherwise than the truth, among
/// those whose truth medians are not a tie.
fn misordered(truth: &[(String, f64)], reference: &[(String, f64)]) -> Vec<String> {
    let mut out = Vec::new();
    for (i, (a, ta)) in truth.iter().enumerate() {
        for (b, tb) in &truth[i + 1..] {
            if ta.max(*tb) < TIE_RATIO * ta.min(*tb) {
                continue;
            }
            let ra = reference
                .iter()
                .find(|r| &r.0 == a)
                .map_or(f64::NAN, |r| r.1);
            let rb = reference
                .iter()
                .find(|r| &r.0 == b)
                .map_or(f64::NAN, |r| r.1);
            if (ta < tb) != (ra < rb) {
                out.push(format!("{a} vs {b}"));
            }
        }
    }
    out
}

fn check_scene(scene: &str) {
    let root = &sims().root;
    let out = root.join(format!("{scene}-out"));
    let capture = root.join(format!("{scene}-aerial"));
    let e = evaluate_and_plot(&EvalRequest {
        out_dir: &out,
        truth_dir: Some(&capture.join("truth")),
        capture_dir: Some(&capture),
        reference: Some(&root.join(format!("{scene}-ground"))),
        max_points: 0,
        config: None,
    })
    .expect("evaluate");
    let m = &e.metrics;
    let r = m.reference.as_ref().expect("a reference comparison");
    assert!(
        r.registration.verdict.is_trusted(),
        "{scene}: {:?}",
        r.registration
    );
    // The registration against the truth: T_ref_world = T_SC(ground)⁻¹ · T_SC(aerial, t0).
    let ground = root.join(format!("{scene}-ground"));
    let truth_pose = |dir: &Path| {
        let c = Capture::open(dir).expect("capture");
        Truth::read(&dir.join("truth"))
            .expect("truth")
            .t_scene_camera
            .pose_at(c.frames[0].t_mid_s())
            .expect("pose")
    };
    let expected = *(truth_pose(&ground).inverse() * truth_pose(&capture)).isometry();
    let found = r.registration.t_reference_cloud;
    let dt = (found.translation.vector - expected.translation.vector).norm();
    let dr = found.rotation.angle_to(&expected.rotation).to_degrees();
    assert!(
        dt < 0.05 && dr < 0.2,
        "{scene}: registration off by {dt} m, {dr} deg"
    );
    let truth_method = m.method.as_ref().expect("truth").point_error_m.median;
    let estimate = |name: &str| {
        r.series[name]
            .paired
            .as_ref()
            .and_then(|p| p.error_3d_median_m)
            .unwrap_or(f64::INFINITY)
    };
    let by_reference = estimate("method");
    let mut lines = vec![format!(
        "{scene}: registration off by {:.1} mm, {:.3} deg; {} inliers, overlap {:.2}/{:.2}, \
         rmse {:.1} mm",
        dt * 1e3,
        dr,
        r.registration.inliers,
        r.registration.overlap_cloud,
        r.registration.overlap_reference,
        r.registration.rmse_m * 1e3
    )];
    let mut truth_scores = Vec::new();
    let mut reference_scores = Vec::new();
    for (name, s) in &r.series {
        let truth = if name == "method" {
            truth_method
        } else {
            m.baselines[name].point_error_m.median
        };
        let p = s.paired.as_ref().expect("paired figures");
        let mm = |v: Option<f64>| v.map_or("beyond".to_string(), |v| format!("{:.1}", v * 1e3));
        lines.push(format!(
            "  {name:<18} truth {:7.1} mm | 3D estimate {:>7} mm | on the method's points: \
             surface {:>7} mm ({:.0} % beyond), M3C2 {:>7} mm ({:.0} % beyond) | own points: \
             surface {:6.1} mm ({:4.1} % compared), M3C2 {:6.1} mm, closest point {:6.1} mm",
            truth * 1e3,
            mm(p.error_3d_median_m),
            mm(p.point_median_m),
            p.point_share_beyond * 100.0,
            mm(p.m3c2_median_m),
            p.m3c2_share_beyond * 100.0,
            s.distance_m.median * 1e3,
            s.share_compared * 100.0,
            s.m3c2.distance_m.median * 1e3,
            s.nearest_point_m.median * 1e3,
        ));
        truth_scores.push((name.clone(), truth));
        reference_scores.push((name.clone(), estimate(name)));
    }
    let report = lines.join("\n");
    eprintln!("{report}");
    let within = by_reference <= (1.5 * truth_method).max(truth_method + 0.002)
        && by_reference >= (truth_method / 1.5).min(truth_method - 0.002);
    assert!(within, "{report}");
    let wrong = misordered(&truth_scores, &reference_scores);
    assert!(wrong.is_empty(), "misordered {wrong:?}\n{report}");
    for f in [
        "metrics.json".to_string(),
        format!("{REFERENCE_HISTOGRAM_STEM}.png"),
        format!("{REFERENCE_HISTOGRAM_STEM}.svg"),
        "reference_distance_map_method.png".into(),
        "reference_distance_map_raw.png".into(),
        EVALUATION_PAGE.into(),
    ] {
        assert!(e.files.contains(&f), "{f} not in {:?}", e.files);
        assert!(out.join(&f).is_file(), "{f}");
    }
}

#[test]
fn temple_by_its_ground_scan_as_by_the_truth() {
    check_scene("temple");
}

#[test]
fn hall_by_its_ground_scan_as_by_the_truth() {
    check_scene("hall");
}

#[test]
fn a_ground_scan_of_another_site_is_refused_with_its_reason() {
    let root = &sims().root;
    // A copy, so that the hall test's files are not overwritten meanwhile.
    let out = root.join("hall-out-elsewhere");
    std::fs::create_dir_all(&out).expect("mkdir");
    for entry in std::fs::read_dir(root.join("hall-out")).expect("read_dir") {
        let path = entry.expect("entry").path();
        if path.is_file() {
            std::fs::copy(&path, out.join(path.file_name().expect("name"))).expect("copy");
        }
    }
    let e = evaluate_and_plot(&EvalRequest {
        out_dir: &out,
        truth_dir: None,
        capture_dir: Some(&root.join("hall-aerial")),
        reference: Some(&root.join("temple-ground")),
        max_points: 0,
        config: None,
    })
    .expect("an evaluation with a verdict");
    let why = e.metrics.reference_refusal().expect("refused");
    assert!(e.metrics.method.is_none());
    let r = e.metrics.reference.as_ref().expect("reference");
    assert!(r.series.is_empty());
    assert!(why.contains("not trusted"), "{why}");
    let page = std::fs::read_to_string(out.join(EVALUATION_PAGE)).expect("page");
    assert!(page.contains("No comparison"), "{page}");
}
