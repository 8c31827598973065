//! Calibration on simulated static captures (tiny scale, generated here): the estimate must
//! match truth/rig.json, from no initial guess, for both scenes and several seeds; bad inputs
//! fail with a named cause.

use flyscan_pipeline::calibrate::{CalibrateConfig, calibrate};
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::rig::Rig;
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
    let cal = calibrate(&capture, None, &CalibrateConfig::default(), &|_| {}).expect("calibrate");
    let truth = Rig::read(&dir.join("truth/rig.json"))
        .expect("truth")
        .extrinsic
        .expect("true extrinsic");
    let t = truth.camera_from_scanner();
    let e = cal.extrinsic_camera_scanner;
    let rot = e.rotation.angle_to(&t.rotation).to_degrees();
    let tr = (e.translation.vector - t.translation.vector).norm();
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
    let err =
        calibrate(&capture, None, &CalibrateConfig::default(), &|_| {}).expect_err("must fail");
    assert!(matches!(err, flyscan_pipeline::Error::Stage(_)), "{err}");
    // A scan without intensity has no reflectance image.
    let capture = Capture::open(&dir).expect("open");
    let mut s = capture.clone();
    s.scan.intensity = None;
    let err = calibrate(&s, None, &CalibrateConfig::default(), &|_| {}).expect_err("no intensity");
    assert!(err.to_string().contains("intensity"), "{err}");
}
