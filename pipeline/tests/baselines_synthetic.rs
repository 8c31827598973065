//! The baselines on seeded synthetic truth: textured points on the walls of a box-shaped hall,
//! a rig moving by a known law, feature tracks that are the true projections of the points
//! (with pixel noise and a few outliers where said), and 2D-3D pairs that are the points in
//! the camera frame at their own time. Each baseline must recover the motion its model can
//! represent.

use flyscan_pipeline::associate::{AssociateDiagnostics, Associations, Pair};
use flyscan_pipeline::baselines::{
    BaselineConfig, BaselineDetails, BaselineKind, constant_velocity::se3_exp, run_baseline,
};
use flyscan_pipeline::frames::FrameInfo;
use flyscan_pipeline::geometry::equirect_project;
use flyscan_pipeline::pose::{Camera, Frame, Pose, Scene};
use flyscan_pipeline::track::{FeatureTrack, TrackDiagnostics, TrackObservation, TrackSet};
use flyscan_pipeline::trajectory::Trajectory;
use flyscan_pipeline::verdict::{NoSolutionReason, Stage};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3, Vector6};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

const FPS: f64 = 16.0;
const FRAMES: usize = 80;
const T0: f64 = 500.0;
const ROOM_MIN: [f64; 3] = [-14.0, -11.0, -4.0];
const ROOM_MAX: [f64; 3] = [16.0, 9.0, 10.0];

fn frames() -> Vec<FrameInfo> {
    (0..FRAMES)
        .map(|i| FrameInfo {
            index: i as u32,
            file: format!("frames/{i:06}.jpg").into(),
            t_start_s: T0 + i as f64 / FPS,
            exposure_s: 0.008,
        })
        .collect()
}

fn t_mid(i: usize) -> f64 {
    T0 + i as f64 / FPS + 0.004
}

/// Points spread over the six walls of the room.
fn wall_points(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vector3<f64>> {
    (0..n)
        .map(|k| {
            let axis = k % 3;
            let side = (k / 3) % 2;
            let mut p = Vector3::zeros();
            for d in 0..3 {
                p[d] = rng.random_range(ROOM_MIN[d] + 0.5..ROOM_MAX[d] - 0.5);
            }
            p[axis] = if side == 0 {
                ROOM_MIN[axis]
            } else {
                ROOM_MAX[axis]
            };
            p
        })
        .collect()
}

struct Synthetic {
    frames: Vec<FrameInfo>,
    tracks: TrackSet,
    associations: Associations,
}

/// Tracks and pairs for the world points under the motion `t_world_camera(t)`: each point is
/// tracked over a window of frames (features come and go), with Gaussian pixel noise and a
/// fraction of gross outliers; every second track has a pair at a time inside its window.
fn synthesize(
    motion: &dyn Fn(f64) -> Isometry3<f64>,
    (width, height): (u32, u32),
    noise_px: f64,
    outlier_fraction: f64,
    seed: u64,
) -> Synthetic {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let points = wall_points(&mut rng, 900);
    let noise = Normal::new(0.0, noise_px.max(1e-12)).expect("normal");
    let (w, h) = (f64::from(width), f64::from(height));
    let mut tracks = Vec::new();
    let mut pairs = Vec::new();
    for (k, x) in points.iter().enumerate() {
        let len = rng.random_range(24..FRAMES + 1);
        let first = rng.random_range(0..FRAMES + 1 - len);
        let mut observations = Vec::new();
        for i in first..first + len {
            let pose = motion(t_mid(i));
            let b = (pose.inverse() * Point3::from(*x)).coords;
            if b.z.abs() > 0.85 * b.norm() {
                continue; // near the poles, where the tracker does not follow features
            }
            let (mut u, mut v) = equirect_project(&b, w, h);
            if noise_px > 0.0 {
                u += noise.sample(&mut rng);
                v += noise.sample(&mut rng);
            }
            if rng.random_bool(outlier_fraction) {
                u += rng.random_range(5.0..20.0);
                v += rng.random_range(-10.0..10.0);
            }
            observations.push(TrackObservation {
                frame: i as u32,
                u: u.rem_euclid(w),
                v,
            });
        }
        if observations.len() < 8 {
            continue;
        }
        let track = tracks.len() as u32;
        if k % 2 == 0 {
            let f0 = observations[0].frame as usize;
            let f1 = observations[observations.len() - 1].frame as usize;
            let t = rng.random_range(t_mid(f0)..t_mid(f1));
            let p_c = motion(t).inverse() * Point3::from(*x);
            pairs.push(Pair {
                track,
                time_s: t,
                point_camera: [p_c.x, p_c.y, p_c.z],
                scan_index: k as u32,
                frame_slot: ((t - T0) * FPS).round() as u32,
                distance_px: 0.0,
            });
        }
        tracks.push(FeatureTrack {
            id: track,
            observations,
            descriptor: None,
        });
    }
    pairs.sort_by(|a, b| a.time_s.total_cmp(&b.time_s));
    Synthetic {
        frames: frames(),
        tracks: TrackSet {
            width,
            height,
            tracks,
            diagnostics: TrackDiagnostics::default(),
        },
        associations: Associations {
            diagnostics: AssociateDiagnostics {
                pairs: pairs.len(),
                ..Default::default()
            },
            pairs,
        },
    }
}

/// RMS position (m) and largest rotation (degrees) error over the frames, against the motion
/// re-based to W = C at the first frame.
fn errors(traj: &Trajectory, motion: &dyn Fn(f64) -> Isometry3<f64>) -> (f64, f64) {
    let base = motion(t_mid(0)).inverse();
    let (mut sq, mut worst) = (0.0f64, 0.0f64);
    for (t, p) in traj.times_s.iter().zip(&traj.poses) {
        let truth = base * motion(*t);
        sq += (p.translation() - truth.translation.vector).norm_squared();
        worst = worst.max(p.rotation().angle_to(&truth.rotation).to_degrees());
    }
    ((sq / traj.len().max(1) as f64).sqrt(), worst)
}

fn constant_twist() -> Vector6<f64> {
    Vector6::new(0.012, -0.008, 0.05, 0.12, -0.05, 0.03)
}

fn constant_velocity_motion(t: f64) -> Isometry3<f64> {
    se3_exp(&(constant_twist() * (t - T0)))
}

/// A sway: decimetres and degrees, far from constant velocity.
fn sway(t: f64) -> Isometry3<f64> {
    let s = t - T0;
    Isometry3::from_parts(
        Translation3::new(
            0.35 * (0.9 * s).sin() + 0.04 * s,
            0.25 * (1.3 * s + 1.0).sin(),
            0.06 * (2.1 * s).sin(),
        ),
        UnitQuaternion::from_euler_angles(
            0.03 * (1.1 * s + 0.3).sin(),
            0.025 * (0.7 * s).sin(),
            0.3 + 0.02 * s + 0.01 * (1.7 * s).sin(),
        ),
    )
}

#[test]
fn constant_velocity_recovers_a_constant_twist_to_a_millimetre() {
    let s = synthesize(&constant_velocity_motion, (1024, 512), 0.1, 0.01, 1);
    let r = run_baseline(
        BaselineKind::ConstantVelocity,
        &s.frames,
        &s.tracks,
        &s.associations,
        &BaselineConfig::default(),
    )
    .expect("constant velocity")
    .expect_solved("constant velocity");
    let (pos, rot) = errors(&r.trajectory, &constant_velocity_motion);
    assert!(
        pos < 1e-3 && rot < 0.01,
        "position {pos} m, rotation {rot}°"
    );
    let BaselineDetails::ConstantVelocity { twist, fit } = &r.diagnostics.details else {
        panic!("details of another kind: {:?}", r.diagnostics.details);
    };
    let truth = constant_twist();
    for d in 0..6 {
        assert!((twist[d] - truth[d]).abs() < 5e-4, "{twist:?} vs {truth:?}");
    }
    assert!(fit.inliers > 0 && fit.rms_final_px < 0.3, "{fit:?}");
    assert_eq!(r.trajectory.len(), FRAMES);
    assert!(r.trajectory.poses[0].translation().norm() < 1e-12);
}

#[test]
fn constraint_baselines_follow_only_what_their_models_can() {
    let s = synthesize(&sway, (512, 256), 0.1, 0.0, 2);
    let config = BaselineConfig::default();
    let run = |kind| {
        run_baseline(kind, &s.frames, &s.tracks, &s.associations, &config)
            .expect("baseline")
            .expect_solved(kind.name())
    };
    let raw = run(BaselineKind::Raw);
    let cv = run(BaselineKind::ConstantVelocity);
    let c2 = run(BaselineKind::SmoothC2);
    let raw_err = errors(&raw.trajectory, &sway);
    let cv_err = errors(&cv.trajectory, &sway);
    let c2_err = errors(&c2.trajectory, &sway);
    let rms = |r: &flyscan_pipeline::baselines::BaselineResult| r.diagnostics.pair_rms_px;
    eprintln!(
        "sway (RMS position m, largest rotation deg; pair RMS px): raw {raw_err:?} {:.3}, \
         constant_velocity {cv_err:?} {:.3}, smooth_c2 {c2_err:?} {:.3}",
        rms(&raw),
        rms(&cv),
        rms(&c2)
    );
    // A sway is no constant velocity (its positions may even be worse than standing still),
    // but the fit explains the constraints better than no motion, and a smooth curve with 1 s
    // knots follows most of the sway.
    assert!(
        rms(&cv) < 0.75 * rms(&raw) && cv_err.1 < raw_err.1,
        "{cv_err:?} {raw_err:?}"
    );
    assert!(rms(&c2) < 0.5 * rms(&cv), "{} vs {}", rms(&c2), rms(&cv));
    assert!(
        c2_err.0 < 0.25 * cv_err.0 && c2_err.1 < 0.25 * cv_err.1,
        "{c2_err:?}"
    );
    // Denser knots follow the sway closely: the baseline is limited by its knots, not its fit.
    let mut dense = BaselineConfig::default();
    dense.smooth_c2.knot_spacing_s = 0.25;
    let fine = run_baseline(
        BaselineKind::SmoothC2,
        &s.frames,
        &s.tracks,
        &s.associations,
        &dense,
    )
    .expect("dense spline")
    .expect_solved("dense spline");
    let fine_err = errors(&fine.trajectory, &sway);
    assert!(fine_err.0 < 0.01 && fine_err.1 < 0.05, "{fine_err:?}");
}

#[test]
fn visual_odometry_recovers_rotations_to_a_tenth_of_a_degree() {
    let s = synthesize(&sway, (1024, 512), 0.15, 0.02, 3);
    let r = run_baseline(
        BaselineKind::VisualOdometry,
        &s.frames,
        &s.tracks,
        &s.associations,
        &BaselineConfig::default(),
    )
    .expect("visual odometry")
    .expect_solved("visual odometry");
    let (pos, rot) = errors(&r.trajectory, &sway);
    let BaselineDetails::VisualOdometry(d) = &r.diagnostics.details else {
        panic!("details of another kind");
    };
    eprintln!("visual odometry: position {pos:.4} m, rotation {rot:.4}°, {d:?}");
    assert!(rot < 0.1, "rotation error {rot}°");
    // Scale from the scan: the path length agrees with the truth within a few tens of percent
    // (monocular translation between close frames is weak by nature).
    fn length<A: Frame, B: Frame>(traj: &Trajectory<A, B>) -> f64 {
        traj.poses
            .windows(2)
            .map(|w| (w[1].translation() - w[0].translation()).norm())
            .sum::<f64>()
    }
    let truth: Trajectory<Scene, Camera> = Trajectory::new(
        s.frames.iter().map(FrameInfo::t_mid_s).collect(),
        (0..FRAMES)
            .map(|i| Pose::from_isometry_unchecked(sway(t_mid(i))))
            .collect(),
    )
    .expect("truth");
    let ratio = length(&r.trajectory) / length(&truth);
    assert!((0.5..2.0).contains(&ratio), "path length ratio {ratio}");
    assert!(
        d.scale > 0.0 && d.scale_samples > 10 && d.keyframes.len() >= 2,
        "{d:?}"
    );
}

#[test]
fn no_solution_names_the_cause() {
    let s = synthesize(&sway, (512, 256), 0.1, 0.0, 4);
    let config = BaselineConfig::default();
    // No 2D-3D pairs: the constraint baselines have nothing to fit.
    let empty = Associations::default();
    for kind in [BaselineKind::ConstantVelocity, BaselineKind::SmoothC2] {
        let n = run_baseline(kind, &s.frames, &s.tracks, &empty, &config)
            .expect("valid input")
            .into_result()
            .expect_err("no pairs");
        assert_eq!(
            n.reason,
            NoSolutionReason::TooFewCorrespondences,
            "{kind}: {n}"
        );
        assert_eq!(n.stage, Stage::Baseline);
        assert!(n.detail.contains("bearing constraints"), "{kind}: {n}");
    }
    // Frames that share no features: the odometry breaks and says where.
    let mut cut = s.tracks.clone();
    for t in &mut cut.tracks {
        t.observations.retain(|o| o.frame < 40);
    }
    let n = run_baseline(
        BaselineKind::VisualOdometry,
        &s.frames,
        &cut,
        &s.associations,
        &config,
    )
    .expect("valid input")
    .into_result()
    .expect_err("broken sequence");
    assert_eq!(n.reason, NoSolutionReason::TooFewTracks, "{n}");
    assert!(n.detail.contains("frames 39 and 40"), "{n}");
    // One frame is not a trajectory: bad input, not an outcome.
    let e = run_baseline(
        BaselineKind::Raw,
        &s.frames[..1],
        &s.tracks,
        &s.associations,
        &config,
    )
    .expect_err("one frame");
    assert!(matches!(e, flyscan_pipeline::Error::Input { .. }), "{e}");
    assert!(e.to_string().contains("frame"), "{e}");
}
