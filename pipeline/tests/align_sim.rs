//! Alignment on simulated captures (tiny scale, generated here): aerial to aerial 10 m and
//! 90° apart, aerial to a static ground scan (the landmark route in the hall, the geometric
//! fallback in the temple), captures rectified by their true trajectory (alignment error
//! alone) and by the estimated one (with rectification's own error), and the output folder.
//!
//! Truth: `T_W1_W2 = T_SC1(t1_mid0)⁻¹ · T_SC2(t2_mid0)`, W = the camera at each capture's first
//! frame exposure midpoint (a static capture's W is its C).

use flyscan_pipeline::Config;
use flyscan_pipeline::align::inputs::load_input;
use flyscan_pipeline::align::output::{TransformsFile, diagnostics_json, write_alignment};
use flyscan_pipeline::align::{AlignCloud, AlignConfig, AlignRoute, Route, align_scans};
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::evaluate::Truth;
use flyscan_pipeline::landmarks::landmarks_with_trajectory;
use flyscan_pipeline::outputs::{OutputRequest, write_outputs};
use flyscan_pipeline::pose::{Camera, Input, Pose, Reference, Scene, World};
use flyscan_pipeline::progress::GO_ON;
use flyscan_pipeline::rectify::{
    self, ExtrinsicSource, RectifyConfig, RectifyRequest, move_points,
};
use flyscan_pipeline::track::TrackConfig;
use flyscan_pipeline::trajectory::Trajectory;
use flyscan_pipeline::verdict::NoSolutionReason;
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

struct Sims {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

/// The captures, simulated once for all tests of this file.
fn sims() -> &'static Sims {
    static SIMS: OnceLock<Sims> = OnceLock::new();
    SIMS.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path().to_path_buf();
        let runs: Vec<(&str, SimConfig)> = vec![
            (
                "a1",
                SimConfig::new(SceneKind::Temple, MotionKind::Balloon, Scale::Tiny, 1),
            ),
            (
                "a2",
                SimConfig {
                    origin_s: Some([-26.0, -16.0, 17.0]),
                    heading_deg: 90.0,
                    ..SimConfig::new(SceneKind::Temple, MotionKind::Balloon, Scale::Tiny, 2)
                },
            ),
            (
                "g",
                SimConfig {
                    origin_s: Some([-30.0, -10.0, 1.6]),
                    max_frames: Some(4),
                    ..SimConfig::new(SceneKind::Temple, MotionKind::Static, Scale::Tiny, 7)
                },
            ),
            (
                "h1",
                SimConfig::new(SceneKind::Hall, MotionKind::Crane, Scale::Tiny, 5),
            ),
            (
                "hg",
                SimConfig::new(SceneKind::Hall, MotionKind::Static, Scale::Tiny, 6),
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
        Sims { _dir: dir, root }
    })
}

fn world_of(capture: &Path) -> Pose<Scene, Camera> {
    let c = Capture::open(capture).expect("capture");
    let truth = Truth::read(&capture.join("truth")).expect("truth");
    truth
        .t_scene_camera
        .pose_at(c.frames[0].t_mid_s())
        .expect("truth covers the first frame")
}

/// The true `t_world_camera` of a capture.
fn true_trajectory(capture: &Path) -> Trajectory {
    let truth = Truth::read(&capture.join("truth")).expect("truth");
    let w_inv = Pose::<World, Scene>::world_at(&world_of(capture));
    let poses = truth
        .t_scene_camera
        .poses
        .iter()
        .map(|p| w_inv * p)
        .collect();
    Trajectory::new(truth.t_scene_camera.times_s.clone(), poses).expect("trajectory")
}

/// An aerial capture rectified by its true trajectory, with landmarks placed by it.
fn truly_rectified(capture: &Path) -> AlignCloud {
    let c = Capture::open(capture).expect("capture");
    let extrinsic = c.rig.extrinsic.expect("given").camera_from_scanner();
    let trajectory = true_trajectory(capture);
    let (cloud, _) =
        move_points(&c.scan, &trajectory, &extrinsic, &RectifyConfig::default()).expect("rectify");
    let config = Config::default();
    let landmarks = landmarks_with_trajectory(
        &c,
        &extrinsic,
        &trajectory,
        &config.track,
        &config.associate,
    )
    .expect("landmarks");
    AlignCloud {
        name: capture.display().to_string(),
        points: cloud.points,
        landmarks: Some(landmarks),
        viewpoint: [0.0; 3],
    }
}

/// Translation (m) and rotation (deg) error of `estimate` against `truth`.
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
fn aerial_to_aerial_ten_metres_and_ninety_degrees_apart() {
    let s = sims();
    let (a1, a2) = (s.root.join("a1"), s.root.join("a2"));
    let clouds = [truly_rectified(&a1), truly_rectified(&a2)];
    let truth = truth_between(&a1, &a2);
    assert!((truth.translation().norm() - 10.0).abs() < 1.5);
    for route in [
        AlignRoute::Auto,
        AlignRoute::Landmarks,
        AlignRoute::Geometric,
    ] {
        let config = AlignConfig {
            route,
            ..AlignConfig::default()
        };
        let a = align_scans(&clouds, None, &config, &|_| {})
            .expect("aligned")
            .expect_solved("aligned");
        let (dt, dr) = errors(&a.transforms[1], &truth);
        let (_, pair) = a.pairs[1].as_ref().expect("registered");
        eprintln!(
            "{route:?}: route {:?}, {:.1} mm, {dr:.4} deg",
            pair.route,
            dt * 1e3
        );
        // Tiny clouds (0.5 m point spacing) bound ICP; scale small reaches 1 mm.
        assert!(
            dt < 0.015 && dr < 0.05,
            "{route:?}: {:.1} mm, {dr:.4} deg",
            dt * 1e3
        );
        match route {
            AlignRoute::Landmarks => assert_eq!(pair.route, Route::Landmarks),
            AlignRoute::Geometric => assert_eq!(pair.route, Route::Geometric),
            AlignRoute::Auto => {}
        }
    }
}

#[test]
fn aerial_to_static_ground_scan_by_landmarks_in_the_hall() {
    let s = sims();
    let (h1, hg) = (s.root.join("h1"), s.root.join("hg"));
    let ground = load_input(&hg, &Config::default()).expect("static capture");
    assert!(
        ground
            .cloud
            .landmarks
            .as_ref()
            .is_some_and(|l| l.len() > 50)
    );
    let clouds = [truly_rectified(&h1), ground.cloud];
    let a = align_scans(&clouds, None, &AlignConfig::default(), &|_| {})
        .expect("aligned")
        .expect_solved("aligned");
    let (dt, dr) = errors(&a.transforms[1], &truth_between(&h1, &hg));
    let (_, pair) = a.pairs[1].as_ref().expect("registered");
    assert_eq!(pair.route, Route::Landmarks, "{:?}", pair.notes);
    assert!(dt < 0.01 && dr < 0.05, "{:.1} mm, {dr:.4} deg", dt * 1e3);
}

#[test]
fn aerial_to_static_ground_scan_by_the_geometric_fallback() {
    let s = sims();
    let (a1, g) = (s.root.join("a1"), s.root.join("g"));
    let ground = load_input(&g, &Config::default()).expect("static capture");
    let clouds = [truly_rectified(&a1), ground.cloud];
    let a = align_scans(&clouds, None, &AlignConfig::default(), &|_| {})
        .expect("aligned")
        .expect_solved("aligned");
    let (dt, dr) = errors(&a.transforms[1], &truth_between(&a1, &g));
    let (_, pair) = a.pairs[1].as_ref().expect("registered");
    assert!(
        dt < 0.015 && dr < 0.1,
        "{:?}: {:.1} mm, {dr:.4} deg",
        pair.route,
        dt * 1e3
    );
}

#[test]
fn estimated_rectifications_align_through_the_output_folders() {
    let s = sims();
    let out = tempfile::tempdir().expect("tempdir");
    let mut folders = Vec::new();
    for name in ["a1", "a2"] {
        let capture = Capture::open(&s.root.join(name)).expect("capture");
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
        let dir = out.path().join(format!("r{name}"));
        write_outputs(
            &dir,
            &OutputRequest {
                capture: &capture,
                output: &output,
                config: &config,
                format: flyscan_pipeline::formats::ScanFormat::E57,
                given_trajectory: None,
            },
            false,
        )
        .expect("outputs");
        assert!(
            dir.join(flyscan_pipeline::landmarks::LANDMARKS_FILE)
                .exists()
        );
        folders.push(dir);
    }
    let mut config = Config::default();
    config.align.retrack_missing = false;
    let inputs: Vec<_> = folders
        .iter()
        .map(|f| load_input(f, &config).expect("load"))
        .collect();
    assert!(inputs.iter().all(|i| i.landmark_source == "landmarks.bin"));
    let clouds: Vec<AlignCloud> = inputs.iter().map(|i| i.cloud.clone()).collect();
    let a = align_scans(&clouds, None, &config.align, &|_| {})
        .expect("aligned")
        .expect_solved("aligned");
    let (dt, dr) = errors(
        &a.transforms[1],
        &truth_between(&s.root.join("a1"), &s.root.join("a2")),
    );
    // The rectified clouds carry the motion estimate's own error (centimetres at tiny).
    assert!(dt < 0.15 && dr < 0.6, "{:.1} mm, {dr:.4} deg", dt * 1e3);

    // The output folder: transforms as computed, a merged cloud of both, a top view.
    let result = out.path().join("aligned");
    let diag = diagnostics_json(&inputs, &a);
    write_alignment(&result, &inputs, &a, &config, Some(0.2), &diag, false).expect("write");
    let file = TransformsFile::read(&result.join("transforms.json")).expect("transforms");
    assert_eq!(file.scans.len(), 2);
    let back = file.poses();
    assert!(errors(&back[1], &a.transforms[1]).0 < 1e-9);
    let merged =
        flyscan_pipeline::formats::read_single_scan(&result.join("merged.e57")).expect("merged");
    let total: usize = inputs.iter().map(|i| i.scan.len()).sum();
    assert!(
        !merged.is_empty() && merged.len() < total,
        "thinned: {} of {total}",
        merged.len()
    );
    assert!(image::image_dimensions(result.join("top_view.png")).is_ok());
    // ICP alone from the found transforms reproduces them.
    let again = align_scans(&clouds, Some(&a.transforms), &config.align, &|_| {})
        .expect("guess")
        .expect_solved("guess");
    assert_eq!(
        again.pairs[1].as_ref().map(|p| p.1.route),
        Some(Route::Guess)
    );
    assert!(errors(&again.transforms[1], &a.transforms[1]).0 < 0.01);
    // A non-empty output folder is not overwritten unless asked.
    assert!(write_alignment(&result, &inputs, &a, &config, None, &diag, false).is_err());
}

#[test]
fn inputs_that_cannot_be_aligned_are_errors_or_no_solution() {
    assert!(align_scans(&[], None, &AlignConfig::default(), &|_| {}).is_err());
    let empty = tempfile::tempdir().expect("tempdir");
    assert!(load_input(empty.path(), &Config::default()).is_err());
    assert!(load_input(&empty.path().join("missing.e57"), &Config::default()).is_err());
    // Two unrelated clouds: a plane and a line of points far away.
    let plane: Vec<[f64; 3]> = (0..400)
        .map(|i| [f64::from(i % 20) * 0.3, f64::from(i / 20) * 0.3, 0.0])
        .collect();
    let line: Vec<[f64; 3]> = (0..100).map(|i| [f64::from(i), 500.0, 3.0]).collect();
    let clouds = [
        AlignCloud {
            name: "plane".into(),
            points: plane,
            ..Default::default()
        },
        AlignCloud {
            name: "line".into(),
            points: line,
            ..Default::default()
        },
    ];
    let n = align_scans(&clouds, None, &AlignConfig::default(), &|_| {})
        .expect("valid input: a verdict")
        .into_result()
        .expect_err("no overlap");
    assert_eq!(n.reason, NoSolutionReason::ScansDoNotOverlap, "{n}");
    assert!(n.detail.contains("line"), "{n}");
    let _ = TrackConfig::default();
}
