//! End-to-end checks of simulated captures at the tiny scale: read back through the
//! pipeline's own readers, compared with the truth and with the scene's mesh.

use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::geometry::equirect_project;
use flyscan_pipeline::pose::{Camera, Scene as SceneFrame};
use flyscan_pipeline::rig::Rig;
use flyscan_pipeline::trajectory::Trajectory;
use flyscan_sim::scanner::{RANGE_NOISE_M, RANGE_NOISE_PER_M};
use flyscan_sim::{MotionKind, Scale, Scene, SceneKind, SimConfig, simulate};
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

struct Captures {
    _dir: tempfile::TempDir,
    static_temple: PathBuf,
    balloon_temple: PathBuf,
}

/// Two captures of the temple with one seed, made once for all tests of this file.
fn captures() -> &'static Captures {
    static C: OnceLock<Captures> = OnceLock::new();
    C.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let make = |motion, name: &str| {
            let mut cfg = SimConfig::new(SceneKind::Temple, motion, Scale::Tiny, 7);
            cfg.max_frames = Some(3);
            let out = dir.path().join(name);
            simulate(&cfg, &out, &|_| {}).expect("simulate");
            out
        };
        Captures {
            static_temple: make(MotionKind::Static, "static"),
            balloon_temple: make(MotionKind::Balloon, "balloon"),
            _dir: dir,
        }
    })
}

fn scene() -> &'static Scene {
    static S: OnceLock<Scene> = OnceLock::new();
    S.get_or_init(|| Scene::build(SceneKind::Temple))
}

/// Each point's position in S: moved by the true pose at its own time, or (`raw`) by the pose
/// at the scan's first time, as an uncorrected scan would be. With its range.
fn points_in_scene(dir: &Path, raw: bool) -> Vec<(Vector3<f64>, f64)> {
    let cap = Capture::open(dir).expect("capture opens");
    let truth = Rig::read(&dir.join("truth/rig.json")).expect("truth rig");
    let ext = truth
        .extrinsic
        .expect("truth has the extrinsic")
        .camera_from_scanner();
    let traj: Trajectory<SceneFrame, Camera> =
        Trajectory::read_tum(&dir.join("truth/trajectory.tum")).expect("truth tum");
    let times = cap.scan.time_s.as_ref().expect("times");
    let t_first = times[0];
    cap.scan
        .points
        .iter()
        .zip(times)
        .step_by(3)
        .map(|(p, &t)| {
            let pose = traj
                .pose_at(if raw { t_first } else { t })
                .expect("truth covers the scan");
            let q = pose * ext * Point3::from(*p);
            (q.coords, Vector3::from(*p).norm())
        })
        .collect()
}

/// Fraction of points within `k` range-noise sigmas of the mesh, and the median distance.
fn on_mesh(points: &[(Vector3<f64>, f64)], k: f64) -> (f64, f64) {
    let mut d: Vec<f64> = points
        .iter()
        .map(|(p, _)| scene().distance_to_surface(p, 5.0).unwrap_or(5.0))
        .collect();
    let within = points
        .iter()
        .zip(&d)
        .filter(|((_, r), d)| **d <= k * (RANGE_NOISE_M + RANGE_NOISE_PER_M * r))
        .count();
    d.sort_by(f64::total_cmp);
    (within as f64 / points.len() as f64, d[d.len() / 2])
}

#[test]
fn static_points_lie_on_the_mesh_within_noise() {
    let pts = points_in_scene(&captures().static_temple, false);
    assert!(pts.len() > 3000, "{} points", pts.len());
    let (within, median) = on_mesh(&pts, 3.0);
    assert!(within > 0.995, "{within} within 3 sigma");
    // The noise is there: points are not exactly on the surfaces.
    assert!(median > 2e-4 && median < 4e-3, "median {median}");
}

#[test]
fn balloon_raw_points_are_off_by_decimetres_and_truth_puts_them_back() {
    let raw = points_in_scene(&captures().balloon_temple, true);
    let (_, median_raw) = on_mesh(&raw, 3.0);
    assert!(median_raw > 0.1, "raw median off the mesh {median_raw} m");
    let moved = points_in_scene(&captures().balloon_temple, false);
    let (within, median) = on_mesh(&moved, 3.0);
    assert!(within > 0.995, "{within} within 3 sigma");
    assert!(median < 4e-3, "median {median}");
}

#[test]
fn static_and_balloon_with_one_seed_share_the_rig() {
    let c = captures();
    let a = Rig::read(&c.static_temple.join("truth/rig.json")).expect("rig");
    let b = Rig::read(&c.balloon_temple.join("truth/rig.json")).expect("rig");
    assert!(a.extrinsic.is_some());
    assert_eq!(a.extrinsic, b.extrinsic);
    // Without --give-extrinsic the capture's own rig.json does not carry it.
    let own = Rig::read(&c.static_temple.join("rig.json")).expect("rig");
    assert!(own.extrinsic.is_none());
    assert_eq!(own.scanner, a.scanner);
    assert_eq!(own.camera_time_offset_s, 0.0);
    let cap = Capture::open(&c.balloon_temple).expect("opens");
    assert_eq!(cap.frames.len(), 3);
    let times = cap.scan.time_s.as_ref().expect("times");
    assert!(times[0] > 1.6e9, "absolute times");
    let s = cap.rig.scanner.as_ref().expect("the sim gives the scanner");
    let period = s.profile_period_s.expect("period");
    assert!((cap.frames[0].t_start_s - times[0]).abs() < period);
    let rows = cap.scan.row.as_ref().expect("rows");
    let cols = cap.scan.column.as_ref().expect("columns");
    // Every point's time follows its grid position: t = t0 + (column + row / rows) period.
    let t0 = t0_of(times[0], rows[0], cols[0], s);
    for k in (0..times.len()).step_by(97) {
        assert!(
            (t0_of(times[k], rows[k], cols[k], s) - t0).abs() < 1e-6,
            "point {k}"
        );
    }
}

/// The scan start implied by a point's time and grid position.
fn t0_of(t: f64, row: u32, col: u32, s: &flyscan_pipeline::rig::ScannerModel) -> f64 {
    let rows = s.points_per_profile.expect("rows");
    t - (f64::from(col) + f64::from(row) / f64::from(rows)) * s.profile_period_s.expect("period")
}

#[test]
fn a_marker_corner_renders_where_the_projection_says() {
    let scene = Scene::build(SceneKind::Hall);
    let (w, h) = (2048u32, 1024u32);
    let mk = scene
        .markers
        .iter()
        .find(|m| m.normal_s[0] > 0.5)
        .expect("a board facing +x");
    let corner = Vector3::from(mk.corner_s);
    let normal = Vector3::from(mk.normal_s);
    // Several camera attitudes, one putting the corner across the panorama's seam.
    let attitudes = [
        (0.0, 0.0, 0.0),
        (0.2, -0.1, 2.0),
        (-0.15, 0.25, -0.7),
        (0.1, 0.1, 0.3),
    ];
    for (roll, pitch, yaw) in attitudes {
        let pose = Isometry3::from_parts(
            (corner + normal * 2.5 + Vector3::new(0.0, 0.37, -0.23)).into(),
            UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        );
        let img = flyscan_sim::camera::render(&scene, &pose, w, h, 1, 0);
        let b = pose.rotation.inverse() * (corner - pose.translation.vector);
        let (u, v) = equirect_project(&b, f64::from(w), f64::from(h));
        assert!(
            is_checker_corner(&img, u, v),
            "attitude {roll},{pitch},{yaw}: no corner at ({u:.1}, {v:.1})"
        );
        // The mirrored projection (lon -> -lon) does not land on a corner (where it differs).
        let (um, vm) = equirect_project(&Vector3::new(b.x, -b.y, b.z), f64::from(w), f64::from(h));
        let du = (u - um).abs().min(f64::from(w) - (u - um).abs());
        if du > 40.0 {
            assert!(
                !is_checker_corner(&img, um, vm),
                "mirrored ({um:.1}, {vm:.1}) also looks like a corner (true ({u:.1}, {v:.1}), attitude {roll},{pitch},{yaw})"
            );
        }
    }
}

/// Around (u, v) on a circle of 5 px, brightness crosses its mean exactly four times, with
/// high contrast: the saddle of a checkerboard corner.
fn is_checker_corner(img: &image::RgbImage, u: f64, v: f64) -> bool {
    let (w, h) = img.dimensions();
    let samples: Vec<f64> = (0..32)
        .map(|k| {
            let a = std::f64::consts::TAU * f64::from(k) / 32.0;
            let x = (u + 5.0 * a.cos()).floor().rem_euclid(f64::from(w)) as u32;
            let y = (v + 5.0 * a.sin()).floor().clamp(0.0, f64::from(h - 1)) as u32;
            let p = img.get_pixel(x, y);
            (f64::from(p[0]) + f64::from(p[1]) + f64::from(p[2])) / 3.0
        })
        .collect();
    let lo = samples.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = samples.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mid = 0.5 * (lo + hi);
    let crossings = (0..samples.len())
        .filter(|&k| (samples[k] > mid) != (samples[(k + 1) % samples.len()] > mid))
        .count();
    hi - lo > 80.0 && crossings == 4
}

#[test]
fn the_same_arguments_give_the_same_bytes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut cfg = SimConfig::new(SceneKind::Hall, MotionKind::Balloon, Scale::Tiny, 11);
    cfg.max_frames = Some(4);
    cfg.give_extrinsic = true;
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    simulate(&cfg, &a, &|_| {}).expect("a");
    simulate(&cfg, &b, &|_| {}).expect("b");
    let files = [
        "rig.json",
        "scan.e57",
        "frames.csv",
        "frames/000000.jpg",
        "frames/000003.jpg",
        "preview.png",
        "truth/trajectory.tum",
        "truth/rig.json",
        "truth/scene.json",
    ];
    for f in files {
        let x = std::fs::read(a.join(f)).expect("read a");
        let y = std::fs::read(b.join(f)).expect("read b");
        assert!(x == y, "{f} differs between two runs");
    }
    let rig = Rig::read(&a.join("rig.json")).expect("rig");
    assert!(
        rig.extrinsic.is_some(),
        "--give-extrinsic puts it in rig.json"
    );
    // Another seed changes the noise and the motion, not the scene.
    let mut other = cfg.clone();
    other.seed = 12;
    let c = dir.path().join("c");
    simulate(&other, &c, &|_| {}).expect("c");
    assert_ne!(
        std::fs::read(a.join("scan.e57")).ok(),
        std::fs::read(c.join("scan.e57")).ok()
    );
}
