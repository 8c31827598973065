//! Calibration on simulated static captures (tiny scale, generated here): the estimate must
//! match truth/rig.json, from no initial guess, for both scenes and several seeds; bad inputs
//! fail with a named cause.

use flyscan_pipeline::calibrate::{CalibrateConfig, calibrate};
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::rig::Rig;
use flyscan_pipeline::verdict::{NoSolutionReason, Stage};
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};
use std::path::Path;

/// Tiny-scale bounds (measured errors are listed in bench/RESULTS.md; these leave margin).
const MAX_ROTATION_DEG: f64 = 0.3;
const MAX_TRANSLATION_M: f64 = 0.025;

fn simulate(scene: SceneKind, seed: u64, dir: &Path) {
    let config = SimConfig {
        max_frames: Some(4),
        ..SimConfig::new(scene, MotionKind::Static, Scale::Tiny, seed)
    };
    flyscan_sim::simulate(&config, dir, &|_| {}).expect("simulate");
}

fn errors(dir: &Path) -> (f64, f64, flyscan_pipeline::calibrate::Calibration) {
    let capture = Capture::open(dir).expect("open");
    assert!(
        capture.rig.extrinsic.is_none(),
        "the capture must not give the extrinsic away"
    );
    let cal = calibrate(&capture, None, &CalibrateConfig::default(), &|_| {})
        .expect("calibrate")
        .expect_solved("calibrate");
    let truth = Rig::read(&dir.join("truth/rig.json"))
        .expect("truth")
        .extrinsic
        .expect("true extrinsic");
    let t = truth.camera_from_scanner();
    let e = cal.extrinsic_camera_scanner;
    let rot = e.rotation().angle_to(t.rotation()).to_degrees();
    let tr = (e.translation() - t.translation()).norm();
    eprintln!(
        "{}: rotation error {rot:.4} deg, translation error {:.4} m, diag {:?}",
        dir.display(),
        tr,
        cal.diagnostics
    );
    (rot, tr, cal)
}

#[test]
fn calibrates_temple_and_hall_from_scratch() {
    let tmp = tempfile::tempdir().expect("tempdir");
    for (scene, seed) in [
        (SceneKind::Temple, 1),
        (SceneKind::Hall, 2),
        (SceneKind::Temple, 3),
        (SceneKind::Hall, 4),
    ] {
        let dir = tmp.path().join(format!("{scene:?}-{seed}"));
        simulate(scene, seed, &dir);
        let (rot, tr, cal) = errors(&dir);
        assert!(
            rot <= MAX_ROTATION_DEG,
            "{scene:?} seed {seed}: rotation error {rot} deg"
        );
        assert!(
            tr <= MAX_TRANSLATION_M,
            "{scene:?} seed {seed}: translation error {tr} m"
        );
        let d = &cal.diagnostics;
        assert!(d.matches_after_ransac >= 12 && d.matches_after_ransac <= d.matches_before_ransac);
        assert!(d.sigma_rotation_deg > 0.0 && d.sigma_translation_m > 0.0);
    }
}

#[test]
fn fails_clearly_without_texture_to_match() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("hall");
    simulate(SceneKind::Hall, 5, &dir);
    let capture = Capture::open(&dir).expect("open");
    // Frames that show nothing: no cross-modal match can exist.
    let (w, h) = capture.camera.as_ref().expect("a camera").size();
    let grey = image::RgbImage::from_pixel(w, h, image::Rgb([128, 128, 128]));
    for f in &capture.frames {
        grey.save(capture.frame_path(f)).expect("overwrite frame");
    }
    let no_solution = |capture: &Capture| {
        calibrate(capture, None, &CalibrateConfig::default(), &|_| {})
            .expect("valid input: a verdict, not an error")
            .into_result()
            .expect_err("no calibration can exist")
    };
    let n = no_solution(&capture);
    assert_eq!(n.stage, Stage::Calibrate);
    assert_eq!(n.reason, NoSolutionReason::UniformPanorama, "{n}");
    assert!(n.detail.contains("camera image is uniform"), "{n}");
    // A black panorama is named as such.
    let black = image::RgbImage::new(w, h);
    for f in &capture.frames {
        black.save(capture.frame_path(f)).expect("overwrite frame");
    }
    let n = no_solution(&capture);
    assert_eq!(n.reason, NoSolutionReason::UniformPanorama, "{n}");
    assert!(n.detail.contains("camera image is black"), "{n}");
    // A scan without intensity is bad input for calibration: it has no reflectance image.
    let capture = Capture::open(&dir).expect("open");
    let mut s = capture.clone();
    s.scan.intensity = None;
    let err = calibrate(&s, None, &CalibrateConfig::default(), &|_| {}).expect_err("no intensity");
    assert!(
        matches!(err, flyscan_pipeline::Error::Input { .. }),
        "{err}"
    );
    assert!(err.to_string().contains("intensity"), "{err}");
    // One whose intensity is the same everywhere has nothing to match (checked before the
    // frames are looked at).
    let count = s.scan.len();
    s.scan.intensity = Some(vec![0.4; count]);
    let n = no_solution(&s);
    assert_eq!(n.reason, NoSolutionReason::ConstantIntensity, "{n}");
    assert!(n.detail.contains("intensity is constant (0.400"), "{n}");
}

#[test]
fn a_static_capture_calibrates_with_frames_taken_before_the_scan_and_an_empty_rig() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("temple");
    simulate(SceneKind::Temple, 1, &dir);
    // The panoramas were taken an hour before the scan, and rig.json says nothing: the camera's
    // size comes from the first frame, the scanner's spacing from the scan.
    let csv = dir.join("frames.csv");
    let text = std::fs::read_to_string(&csv).expect("frames.csv");
    let mut frames = flyscan_pipeline::frames::parse_frames_csv(&text, &csv, 0.01).expect("parse");
    for f in &mut frames {
        f.t_start_s -= 3600.0;
    }
    std::fs::write(&csv, flyscan_pipeline::frames::frames_csv(&frames)).expect("write");
    std::fs::write(dir.join("rig.json"), "{}").expect("rig");
    let capture = Capture::open(&dir).expect("a static capture's frames may be taken any time");
    let (s0, _) = capture.scan.time_range().expect("times");
    assert!(capture.frames.last().expect("frames").t_start_s < s0 - 3000.0);
    // As an aerial capture it would be refused.
    let e = capture.check_frames_overlap_scan().unwrap_err().to_string();
    assert!(e.contains("do not overlap"), "{e}");
    let (rot, tr, _) = errors(&dir);
    assert!(rot <= MAX_ROTATION_DEG, "rotation error {rot} deg");
    assert!(tr <= MAX_TRANSLATION_M, "translation error {tr} m");
}
