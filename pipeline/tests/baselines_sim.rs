//! Every baseline on a simulated capture (tiny scale, generated here in a tempdir), on the same
//! tracks and 2D-3D pairs as the method, scored by `evaluate_trajectory` against the truth.
//! Prints one line of numbers per baseline (run with `--nocapture` to read them).

use flyscan_pipeline::associate::{AssociateConfig, associate};
use flyscan_pipeline::baselines::{BaselineConfig, BaselineKind, run_baseline};
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::evaluate::{Truth, evaluate_trajectory};
use flyscan_pipeline::frames::read_panorama_luma;
use flyscan_pipeline::motion::{MotionConfig, estimate_motion};
use flyscan_pipeline::track::{TrackConfig, track_panoramas};
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};

#[test]
fn baselines_run_and_score_on_a_tiny_balloon_capture() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = SimConfig {
        give_extrinsic: true,
        ..SimConfig::new(SceneKind::Temple, MotionKind::Balloon, Scale::Tiny, 1)
    };
    flyscan_sim::simulate(&config, dir.path(), &|_| {}).expect("simulate");
    let capture = Capture::open(dir.path()).expect("capture");
    let truth = Truth::read(&dir.path().join("truth")).expect("truth");
    let extrinsic = truth.extrinsic_camera_scanner;
    let frames = &capture.frames;
    let load = |k: usize| read_panorama_luma(&capture.frame_path(&frames[k]));
    let tracks =
        track_panoramas(frames.len(), &load, &TrackConfig::default(), &|_| {}).expect("track");
    let pairs = associate(
        &capture.scan,
        frames,
        &tracks,
        &extrinsic,
        &AssociateConfig::default(),
    )
    .expect("associate");
    let method = estimate_motion(frames, &tracks, &pairs, &MotionConfig::default(), &|_| {
        flyscan_pipeline::progress::GO_ON
    })
    .expect("motion")
    .expect_solved("motion");
    let score = |traj: &flyscan_pipeline::trajectory::Trajectory| {
        evaluate_trajectory(&capture.scan, traj, &extrinsic, &truth, 100_000).expect("evaluate")
    };
    let m = score(&method.refined);
    eprintln!(
        "method: point error median {:.4} m, p95 {:.4} m, ATE {:.4} m, rotation {:.3}°",
        m.point_error_m.median, m.point_error_m.p95, m.ate_m, m.rotation_rmse_deg
    );
    let mut medians = Vec::new();
    for kind in BaselineKind::ALL {
        let r = run_baseline(kind, frames, &tracks, &pairs, &BaselineConfig::default())
            .unwrap_or_else(|e| panic!("{kind}: {e}"))
            .expect_solved(kind.name());
        assert_eq!(r.trajectory.len(), frames.len(), "{kind}");
        let b = score(&r.trajectory);
        eprintln!(
            "{kind}: point error median {:.4} m, p95 {:.4} m, ATE {:.4} m, rotation {:.3}°; \
             pair RMS {:.3} px, {:.1} s",
            b.point_error_m.median,
            b.point_error_m.p95,
            b.ate_m,
            b.rotation_rmse_deg,
            r.diagnostics.pair_rms_px,
            r.diagnostics.seconds
        );
        assert!(
            b.point_error_m.median.is_finite() && b.points > 1000,
            "{kind}: {b:?}"
        );
        medians.push((kind, b.point_error_m.median));
    }
    let get = |k: BaselineKind| medians.iter().find(|x| x.0 == k).map_or(f64::NAN, |x| x.1);
    // The constraint-based and visual baselines correct a good part of the sway (whether the
    // method beats them is the method's own test, on the same numbers).
    assert!(
        get(BaselineKind::SmoothC2) < 0.5 * get(BaselineKind::Raw),
        "{medians:?}"
    );
    assert!(
        get(BaselineKind::VisualOdometry) < get(BaselineKind::Raw),
        "{medians:?}"
    );
    assert!(
        get(BaselineKind::ConstantVelocity) < get(BaselineKind::Raw),
        "{medians:?}"
    );
}
