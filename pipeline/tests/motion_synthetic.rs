//! Association and motion estimation on seeded synthetic truth: a box-shaped hall with textured
//! points on its walls, a swaying rig, a 2-axis scanner that ray-casts the walls profile by
//! profile, and feature tracks that are the true projections of the wall points (with or without
//! noise). The estimate must recover the true motion.

use flyscan_pipeline::associate::{
    AssociateConfig, AssociationWindow, associate, associate_serial,
};
use flyscan_pipeline::frames::FrameInfo;
use flyscan_pipeline::geometry::{equirect_project, scanner_beam};
use flyscan_pipeline::motion::{MotionConfig, estimate_motion};
use flyscan_pipeline::pose::{Camera, Pose, Scanner, Scene, World};
use flyscan_pipeline::scan::Scan;
use flyscan_pipeline::track::{FeatureTrack, TrackDiagnostics, TrackObservation, TrackSet};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const W: u32 = 512;
const H: u32 = 256;
const FPS: f64 = 16.0;
const FRAMES: usize = 80;
const T0: f64 = 1_000.0;
const ROOM_MIN: [f64; 3] = [-14.0, -11.0, -4.0];
const ROOM_MAX: [f64; 3] = [16.0, 9.0, 10.0];

/// True camera pose in the scene at time t: decimetres of sway, degrees of tilt, yaw drift.
fn t_scene_camera(t: f64) -> Pose<Scene, Camera> {
    let s = t - T0;
    Pose::from_isometry_unchecked(Isometry3::from_parts(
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
    ))
}

fn extrinsic() -> Pose<Camera, Scanner> {
    Pose::identity().apply_increment(&[0.01, -0.02, 0.5, 0.05, -0.12, -0.25])
}

/// Distance along a ray from inside the room to its walls.
fn hit_room(o: &Vector3<f64>, d: &Vector3<f64>) -> f64 {
    let mut best = f64::INFINITY;
    for k in 0..3 {
        if d[k].abs() < 1e-12 {
            continue;
        }
        let bound = if d[k] > 0.0 { ROOM_MAX[k] } else { ROOM_MIN[k] };
        best = best.min((bound - o[k]) / d[k]);
    }
    best
}

fn frames() -> Vec<FrameInfo> {
    (0..FRAMES)
        .map(|i| FrameInfo {
            index: i as u32,
            file: format!("frames/{i:06}.jpg").into(),
            t_start_s: T0 + i as f64 / FPS,
            exposure_s: 0.01,
        })
        .collect()
}

/// A 256 x 120 scan over the 5 s of the frames, in the scanner frame L.
fn scan(rng: &mut ChaCha8Rng, range_noise_m: f64) -> Scan {
    let rows = 256u32;
    let profiles = 120u32;
    let period = FRAMES as f64 / FPS / f64::from(profiles);
    let t_cl = extrinsic();
    let mut s = Scan {
        name: "synthetic".into(),
        ..Default::default()
    };
    let (mut times, mut rws, mut cols, mut int) = (vec![], vec![], vec![], vec![]);
    for c in 0..profiles {
        for r in 0..rows {
            let phase = f64::from(c) + f64::from(r) / f64::from(rows);
            let t = T0 + phase * period;
            let mirror = (-160.0 + 320.0 * (f64::from(r) + 0.5) / f64::from(rows)).to_radians();
            let azimuth = std::f64::consts::PI * phase / f64::from(profiles);
            let d_l = scanner_beam(mirror, azimuth);
            let t_sl = t_scene_camera(t) * t_cl;
            let o = *t_sl.translation();
            let d = t_sl.rotation() * d_l;
            let range = hit_room(&o, &d) + range_noise_m * rng.random_range(-1.0..1.0);
            let p = d_l * range;
            s.points.push([p.x, p.y, p.z]);
            times.push(t);
            rws.push(r);
            cols.push(c);
            int.push(0.6f32);
        }
    }
    s.time_s = Some(times);
    s.row = Some(rws);
    s.column = Some(cols);
    s.intensity = Some(int);
    s
}

/// Features: random points on the walls, tracked in every frame that sees them away from the
/// poles, with pixel noise of `noise_px` (uniform, ± noise_px · √3, so its RMS is noise_px).
fn tracks(rng: &mut ChaCha8Rng, count: usize, noise_px: f64, frames: &[FrameInfo]) -> TrackSet {
    let mut out = Vec::new();
    for id in 0..count {
        let axis = rng.random_range(0..3usize);
        let side = rng.random_bool(0.5);
        let mut p = Vector3::new(
            rng.random_range(ROOM_MIN[0]..ROOM_MAX[0]),
            rng.random_range(ROOM_MIN[1]..ROOM_MAX[1]),
            rng.random_range(ROOM_MIN[2]..ROOM_MAX[2]),
        );
        p[axis] = if side { ROOM_MAX[axis] } else { ROOM_MIN[axis] };
        let mut observations = Vec::new();
        for f in frames {
            let q = t_scene_camera(f.t_mid_s()).inverse() * Point3::from(p);
            let (u, v) = equirect_project(&q.coords, f64::from(W), f64::from(H));
            if !(20.0..f64::from(H) - 20.0).contains(&v) {
                continue;
            }
            let a = noise_px * 3f64.sqrt();
            let (nu, nv) = if noise_px > 0.0 {
                (rng.random_range(-a..a), rng.random_range(-a..a))
            } else {
                (0.0, 0.0)
            };
            observations.push(TrackObservation {
                frame: f.index,
                u: (u + nu).rem_euclid(f64::from(W)),
                v: v + nv,
            });
        }
        if observations.len() >= 2 {
            out.push(FeatureTrack {
                id: id as u32,
                observations,
                descriptor: None,
            });
        }
    }
    TrackSet {
        width: W,
        height: H,
        tracks: out,
        diagnostics: TrackDiagnostics::default(),
    }
}

/// RMS and largest translation (m) and rotation (deg) errors of an estimate against the truth,
/// both with W = C at the first frame's exposure midpoint.
fn pose_errors(est: &flyscan_pipeline::trajectory::Trajectory, frames: &[FrameInfo]) -> [f64; 4] {
    let base = Pose::<World, Scene>::world_at(&t_scene_camera(frames[0].t_mid_s()));
    let (mut st, mut sr, mut mt, mut mr) = (0.0, 0.0, 0.0f64, 0.0f64);
    for (t, p) in est.times_s.iter().zip(&est.poses) {
        let truth = base * t_scene_camera(*t);
        let et = (truth.translation() - p.translation()).norm();
        let er = truth.rotation().angle_to(p.rotation()).to_degrees();
        st += et * et;
        sr += er * er;
        mt = mt.max(et);
        mr = mr.max(er);
    }
    let n = est.len().max(1) as f64;
    [(st / n).sqrt(), (sr / n).sqrt(), mt, mr]
}

/// Runs association and motion; returns the refined errors (RMS m, RMS deg, max m, max deg).
fn run(
    noise_px: f64,
    range_noise_m: f64,
    window: AssociationWindow,
    features: usize,
    seed: u64,
) -> [f64; 4] {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let frames = frames();
    let scan = scan(&mut rng, range_noise_m);
    let tracks = tracks(&mut rng, features, noise_px, &frames);
    let config = AssociateConfig {
        window,
        ..Default::default()
    };
    let assoc = associate(&scan, &frames, &tracks, &extrinsic(), &config).expect("associate");
    let est = estimate_motion(&frames, &tracks, &assoc, &MotionConfig::default(), &|_| {
        flyscan_pipeline::progress::GO_ON
    })
    .expect("motion")
    .expect_solved("motion");
    assert_eq!(est.refined.len(), FRAMES);
    if window == AssociationWindow::FrameInterval {
        assert!(
            est.diagnostics.failed_frames.is_empty(),
            "{:?}",
            est.diagnostics.failed_frames
        );
    }
    let seq = pose_errors(&est.sequential, &frames);
    let refined = pose_errors(&est.refined, &frames);
    eprintln!(
        "noise {noise_px} px, {window:?}: {} pairs; sequential {seq:.4?}, refined {refined:.4?} (m, deg RMS; m, deg max); rms {:.3} -> {:.3} px",
        assoc.pairs.len(),
        est.diagnostics.sequential_global_rms_px,
        est.diagnostics.refined_global_rms_px
    );
    refined
}

#[test]
fn noiseless_motion_is_recovered_closely() {
    let [rms_t, rms_r, max_t, max_r] = run(0.0, 0.0, AssociationWindow::FrameInterval, 700, 1);
    assert!(
        rms_t < 0.001 && max_t < 0.003,
        "translation error {rms_t} m RMS, {max_t} m max"
    );
    assert!(
        rms_r < 0.005 && max_r < 0.015,
        "rotation error {rms_r} deg RMS, {max_r} deg max"
    );
}

#[test]
fn noisy_motion_is_recovered_to_centimetres() {
    let [rms_t, rms_r, ..] = run(0.3, 0.002, AssociationWindow::FrameInterval, 700, 2);
    assert!(rms_t < 0.03, "translation error {rms_t} m RMS");
    assert!(rms_r < 0.12, "rotation error {rms_r} deg RMS");
}

#[test]
fn exposure_window_association_also_works() {
    let [rms_t, rms_r, ..] = run(0.3, 0.002, AssociationWindow::Exposure, 3000, 3);
    assert!(rms_t < 0.08, "translation error {rms_t} m RMS");
    assert!(rms_r < 0.5, "rotation error {rms_r} deg RMS");
}

/// Every pair's point, placed by the true pose at its time, lies on the walls along the
/// feature's ray and projects onto the feature in every frame that tracked it.
#[test]
fn association_anchors_lie_on_the_truth() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let frames = frames();
    let scan = scan(&mut rng, 0.0);
    let tracks = tracks(&mut rng, 700, 0.0, &frames);
    let assoc = associate(
        &scan,
        &frames,
        &tracks,
        &extrinsic(),
        &AssociateConfig::default(),
    )
    .expect("associate");
    assert_eq!(assoc.diagnostics.pairs, assoc.pairs.len());
    let mut reprojection_px = vec![];
    let mut range_m = vec![];
    for p in &assoc.pairs {
        let x = Point3::from(Vector3::from(p.point_camera));
        let pose = t_scene_camera(p.time_s);
        let world = pose * x;
        for o in &tracks.tracks[p.track as usize].observations {
            let q = t_scene_camera(frames[o.frame as usize].t_mid_s()).inverse() * world;
            let b = flyscan_pipeline::geometry::equirect_unproject(
                o.u,
                o.v,
                f64::from(W),
                f64::from(H),
            );
            reprojection_px.push(q.coords.angle(&b) / (std::f64::consts::PI / f64::from(H)));
        }
        let d = pose.rotation() * x.coords.normalize();
        range_m.push((hit_room(pose.translation(), &d) - x.coords.norm()).abs());
    }
    let q = |v: &mut Vec<f64>, f: f64| {
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * f) as usize]
    };
    let (rep50, rep95) = (q(&mut reprojection_px, 0.5), q(&mut reprojection_px, 0.95));
    let (r50, r95) = (q(&mut range_m, 0.5), q(&mut range_m, 0.95));
    eprintln!(
        "reprojection px median {rep50:.4} p95 {rep95:.4}; range m median {r50:.4} p95 {r95:.4}"
    );
    assert!(
        rep50 < 0.01 && rep95 < 0.05,
        "reprojection {rep50} / {rep95} px"
    );
    assert!(r50 < 0.01 && r95 < 0.1, "range {r50} / {r95} m");
}

/// The parallel association equals its serial reference exactly, in both window modes and
/// whatever the thread count.
#[test]
fn parallel_association_equals_the_serial_reference() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let frames = frames();
    let scan = scan(&mut rng, 0.002);
    let tracks = tracks(&mut rng, 700, 0.3, &frames);
    for window in [
        AssociationWindow::FrameInterval,
        AssociationWindow::Exposure,
    ] {
        let config = AssociateConfig {
            window,
            ..Default::default()
        };
        let serial =
            associate_serial(&scan, &frames, &tracks, &extrinsic(), &config).expect("serial");
        assert!(serial.pairs.len() > 100, "{}", serial.pairs.len());
        for threads in [1, 3, 8] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            let parallel = pool
                .install(|| associate(&scan, &frames, &tracks, &extrinsic(), &config))
                .expect("parallel");
            assert_eq!(parallel, serial, "{window:?}, {threads} threads");
        }
    }
}
