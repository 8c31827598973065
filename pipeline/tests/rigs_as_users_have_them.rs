//! Rigs as users have them (issue 14): a rig.json holding only what the user knows, on real
//! files written by other software (`tests/data`, provenance in its MANIFEST.tsv):
//! - PDAL's `autzen_trim.las` (a real airborne flight line, 110,000 points with gps_time over
//!   6.5 s, no camera) rectified with a given trajectory, its rig `{}` or extrinsic-only;
//! - the pump-room scan `pumpAVisualReferenceImage.e57` (a real structured terrestrial scan, no
//!   timestamps) cut into three static capture folders with `{}` and extrinsic-only rigs and
//!   aligned;
//! - bare scan files of every extension flyscan reads accepted where a static capture is.

use flyscan_pipeline::Config;
use flyscan_pipeline::align::AlignRoute;
use flyscan_pipeline::align::inputs::{InputKind, load_input};
use flyscan_pipeline::align::{self, AlignRequest};
use flyscan_pipeline::capture::{Capture, PointTimes};
use flyscan_pipeline::formats::{ScanFormat, read_single_scan, write_scan};
use flyscan_pipeline::geometry::isometry_to_wxyz;
use flyscan_pipeline::outputs::{OutputRequest, write_outputs};
use flyscan_pipeline::pose::Pose;
use flyscan_pipeline::progress::GO_ON;
use flyscan_pipeline::rectify::{
    self, ExtrinsicSource, Rectification, RectifyRequest, SCANNER_ONLY_SOURCE, rig_extrinsic,
};
use flyscan_pipeline::scan::Scan;
use flyscan_pipeline::trajectory::Trajectory;
use flyscan_pipeline::{Error, Step};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use std::path::PathBuf;

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data")).join(rel)
}

fn rig_text(extrinsic: Option<&Isometry3<f64>>) -> String {
    match extrinsic {
        None => "{}".to_string(),
        Some(e) => {
            let (q, t) = isometry_to_wxyz(e);
            serde_json::json!({"extrinsic": {"rotation_wxyz": q, "translation_m": t}}).to_string()
        }
    }
}

/// A trajectory over `[t0, t1]` (padded by a second) that moves 2 m along x per second and
/// turns 0.05 rad per second about z: `t_world_camera(t)`.
fn moving_trajectory(t0: f64, t1: f64) -> Trajectory {
    let pose = |t: f64| {
        let s = t - t0;
        Isometry3::from_parts(
            Translation3::new(2.0 * s, 0.5, -1.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.05 * s),
        )
    };
    let n = ((t1 - t0 + 2.0) * 50.0).ceil() as usize;
    let times: Vec<f64> = (0..=n).map(|i| t0 - 1.0 + i as f64 / 50.0).collect();
    let poses = times
        .iter()
        .map(|&t| Pose::from_isometry_unchecked(pose(t)))
        .collect();
    Trajectory::new(times, poses).expect("trajectory")
}

#[test]
fn a_scan_only_las_is_rectified_with_a_given_trajectory() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let extrinsic = Isometry3::from_parts(
        Translation3::new(0.1, -0.05, 0.3),
        UnitQuaternion::from_euler_angles(0.0, 0.0, 0.4),
    );
    for given in [None, Some(extrinsic)] {
        let cap = tmp
            .path()
            .join(if given.is_some() { "ex" } else { "empty" });
        std::fs::create_dir_all(&cap).expect("dir");
        std::fs::copy(data("las/pdal/autzen_trim.las"), cap.join("scan.las")).expect("copy");
        std::fs::write(cap.join("rig.json"), rig_text(given.as_ref())).expect("rig");
        let capture = Capture::open(&cap).expect("a scan-only capture opens");
        assert_eq!(capture.point_times, PointTimes::Measured);
        assert_eq!(capture.scan.len(), 110_000);
        let (t0, t1) = capture.scan.time_range().expect("gps_time");
        assert!((t1 - t0 - 6.513).abs() < 0.01, "span {}", t1 - t0);

        // Without a trajectory there is nothing to rectify with: the message says what to give.
        if given.is_none() {
            let e = rig_extrinsic(&capture, false).unwrap_err();
            assert!(
                matches!(
                    e,
                    Error::RigNeeds {
                        step: Step::Rectify,
                        field: "extrinsic",
                        ..
                    }
                ),
                "{e}"
            );
        }
        let (ex, source) = rig_extrinsic(&capture, true).expect("an extrinsic");
        match given {
            None => {
                assert_eq!(source, SCANNER_ONLY_SOURCE);
                assert_eq!(ex, Pose::identity());
            }
            Some(g) => {
                assert_eq!(source, "rig.json");
                assert!((ex.translation() - g.translation.vector).norm() < 1e-12);
            }
        }
        let trajectory = moving_trajectory(t0, t1);
        let tum = tmp.path().join("poses.tum");
        std::fs::write(&tum, trajectory.to_tum()).expect("tum");
        let trajectory = Trajectory::read_tum(&tum).expect("read back");
        let output = rectify_with(&capture, ExtrinsicSource::Rig, Some(&trajectory))
            .expect("rectified")
            .expect_solved("rectified");
        assert_eq!(output.rectify.points_out, 110_000);
        // Every point sits where the trajectory at its own time puts it: p_W = T(t) E p_L.
        let times = output.rectified.time_s.as_ref().expect("times kept");
        let raw_times = capture.scan.time_s.as_ref().expect("times");
        for k in (0..output.rectified.len()).step_by(997) {
            // The capture's scan is sorted by time, as is the output: the same order.
            assert_eq!(times[k], raw_times[k]);
            let pose = trajectory.pose_at(times[k]).expect("covered");
            let expected = pose * (ex * Point3::from(capture.scan.points[k]));
            let got = Point3::from(output.rectified.points[k]);
            assert!(
                (got - expected).norm() < 1e-6 * expected.coords.norm().max(1.0),
                "point {k}: {got} vs {expected}"
            );
        }
        let out = tmp.path().join(format!("out-{}", given.is_some()));
        let written = write_outputs(
            &out,
            &OutputRequest {
                capture: &capture,
                output: &output,
                config: &Config::default(),
                format: ScanFormat::Las,
                given_trajectory: Some(&tum),
            },
            false,
        )
        .expect("written");
        assert!(!written.is_empty());
        let back = read_single_scan(&out.join("rectified.las")).expect("rectified.las reads");
        assert_eq!(back.len(), 110_000);
        assert!(out.join("run.json").exists() && out.join("trajectory.tum").exists());
    }
}

#[test]
fn a_scan_that_cannot_be_dated_is_refused_by_rectify_only() {
    // The pump scan: structured, no timestamps, no acquisition span in the file.
    let tmp = tempfile::tempdir().expect("tempdir");
    let cap = tmp.path().join("pump");
    std::fs::create_dir_all(&cap).expect("dir");
    std::fs::copy(
        data("e57/pye57/pumpAVisualReferenceImage.e57"),
        cap.join("scan.e57"),
    )
    .expect("copy");
    // No rig.json at all: a bare scan in a folder is a static capture.
    let capture = Capture::open(&cap).expect("opens");
    assert!(matches!(capture.point_times, PointTimes::Unknown { .. }));
    let trajectory = moving_trajectory(0.0, 1.0);
    let e = rectify_with(&capture, identity(), Some(&trajectory))
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("rectify needs rig.json's scanner.start_time_s"),
        "{e}"
    );
    // With a start and a period the grid dates every point, and rectify runs.
    std::fs::write(
        cap.join("rig.json"),
        r#"{"scanner": {"start_time_s": 0.0, "profile_period_s": 0.002}}"#,
    )
    .expect("rig");
    let capture = Capture::open(&cap).expect("opens");
    let PointTimes::FromGrid(grid) = capture.point_times else {
        panic!("dated from the grid: {:?}", capture.point_times);
    };
    // rowIndex 0..1073 and columnIndex 0..344 (tests/data/README.md).
    assert_eq!((grid.rows, grid.profiles), (1074, 345));
    let out = rectify_with(&capture, identity(), Some(&trajectory))
        .expect("rectified")
        .expect_solved("rectified");
    assert_eq!(out.rectify.points_out, capture.scan.len());
}

/// The pump scan's points whose column lies in `[from, to]` (fractions of the sweep), moved by
/// `m_inverse`: what a scanner placed by `m_inverse⁻¹` would have recorded.
fn pump_part(scan: &Scan, from: f64, to: f64, m_inverse: &Isometry3<f64>) -> Scan {
    let columns = scan.column.as_ref().expect("columns");
    let last = f64::from(*columns.iter().max().expect("points"));
    let keep: Vec<usize> = (0..scan.len())
        .filter(|&i| {
            let c = f64::from(columns[i]) / last;
            c >= from && c <= to
        })
        .collect();
    Scan {
        name: format!("pump {from}-{to}"),
        points: keep
            .iter()
            .map(|&i| (m_inverse * Point3::from(scan.points[i])).coords.into())
            .collect(),
        intensity: scan
            .intensity
            .as_ref()
            .map(|v| keep.iter().map(|&i| v[i]).collect()),
        ..Default::default()
    }
}

#[test]
fn three_static_folders_with_empty_and_extrinsic_only_rigs_are_aligned() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let scan = read_single_scan(&data("e57/pye57/pumpAVisualReferenceImage.e57")).expect("reads");
    // Where each scanner stood in the room (M_k), and the rig's extrinsic E_k (None: `{}`).
    let placements = [
        ((0.2, 0.8), Isometry3::identity(), None::<Isometry3<f64>>),
        (
            (0.0, 0.5),
            Isometry3::from_parts(
                Translation3::new(3.0, -2.0, 0.5),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 110f64.to_radians()),
            ),
            Some(Isometry3::from_parts(
                Translation3::new(0.05, 0.0, 0.2),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3),
            )),
        ),
        (
            (0.5, 1.0),
            Isometry3::from_parts(
                Translation3::new(-1.5, 2.5, 0.0),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -70f64.to_radians()),
            ),
            Some(Isometry3::identity()),
        ),
    ];
    let mut folders = Vec::new();
    for (k, ((from, to), m, e)) in placements.iter().enumerate() {
        let dir = tmp.path().join(format!("static-{k}"));
        std::fs::create_dir_all(&dir).expect("dir");
        let part = pump_part(&scan, *from, *to, &m.inverse());
        write_scan(&dir.join("scan.e57"), &part, ScanFormat::E57).expect("scan");
        std::fs::write(dir.join("rig.json"), rig_text(e.as_ref())).expect("rig");
        let loaded = load_input(&dir, &Config::default()).expect("a static capture loads");
        assert_eq!(loaded.kind, InputKind::StaticCapture);
        assert!(loaded.cloud.landmarks.is_none());
        folders.push(dir);
    }
    let mut config = Config::default();
    config.align.route = AlignRoute::Auto;
    let out = tmp.path().join("aligned");
    let run = align::run(
        &AlignRequest {
            inputs: &folders,
            guesses: None,
            config: &config,
            voxel_m: Some(0.02),
            output: &out,
            overwrite: false,
        },
        &|_, _| {},
    )
    .expect("aligned")
    .expect_solved("aligned");
    // Cloud k is E_k M_k⁻¹ p_room; into cloud 0's frame: T_k = E_0 M_0⁻¹ M_k E_k⁻¹.
    let frame = |(m, e): (&Isometry3<f64>, &Option<Isometry3<f64>>)| {
        e.unwrap_or_else(Isometry3::identity) * m.inverse()
    };
    let f0 = frame((&placements[0].1, &placements[0].2));
    for (k, (_, m, e)) in placements.iter().enumerate().skip(1) {
        let truth = f0 * frame((m, e)).inverse();
        let error = run.alignment.transforms[k].isometry().inverse() * truth;
        let (t, r) = (
            error.translation.vector.norm(),
            error.rotation.angle().to_degrees(),
        );
        assert!(
            t < 0.02 && r < 0.2,
            "scan {k}: off by {:.1} mm, {r:.3} deg",
            t * 1e3
        );
    }
    assert!(out.join("merged.e57").exists() && out.join("transforms.json").exists());
}

#[test]
fn bare_scan_files_of_every_extension_are_accepted_as_static_scans() {
    let files: [(&str, Option<usize>); 7] = [
        ("e57/pye57/pumpAVisualReferenceImage.e57", Some(155_201)),
        ("las/pdal/autzen_trim.las", Some(110_000)),
        ("las/laspy/autzen_trim.laz", Some(110_000)),
        (
            "calib/pjlab/lidar2camera/manual_calib/data/0.pcd",
            Some(78_238),
        ),
        ("e57/cry-inc/tinyCartesianFloatRgb.e57", Some(2_090)),
        ("ply/pdal/simple_text.ply", None),
        ("ptx/pdal/1.2-with-color.ptx", None),
    ];
    for (rel, points) in files {
        let path = data(rel);
        assert!(path.exists(), "missing sample {}", path.display());
        let loaded = load_input(&path, &Config::default()).unwrap_or_else(|e| panic!("{rel}: {e}"));
        assert_eq!(loaded.kind, InputKind::ScanFile, "{rel}");
        assert!(!loaded.cloud.points.is_empty(), "{rel}");
        if let Some(n) = points {
            assert_eq!(loaded.cloud.points.len(), n, "{rel}");
        }
    }
    // The same files as the scan of a capture folder without rig.json open as static captures.
    let tmp = tempfile::tempdir().expect("tempdir");
    for (rel, name) in [
        ("las/laspy/autzen_trim.laz", "scan.laz"),
        (
            "calib/pjlab/lidar2camera/manual_calib/data/0.pcd",
            "scan.pcd",
        ),
    ] {
        let dir = tmp.path().join(name);
        std::fs::create_dir_all(&dir).expect("dir");
        std::fs::copy(data(rel), dir.join(name)).expect("copy");
        let loaded = load_input(&dir, &Config::default()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(loaded.kind, InputKind::StaticCapture);
        assert!(
            Capture::open(&dir).is_ok(),
            "{name}: a folder with a bare scan opens"
        );
    }
}

#[test]
fn an_aerial_capture_keeps_the_overlap_check() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("crane");
    let config = flyscan_sim::SimConfig {
        max_frames: Some(6),
        give_extrinsic: true,
        ..flyscan_sim::SimConfig::new(
            flyscan_sim::SceneKind::Temple,
            flyscan_sim::MotionKind::Crane,
            flyscan_sim::Scale::Tiny,
            7,
        )
    };
    flyscan_sim::simulate(&config, &dir, &|_| {}).expect("simulate");
    // The camera's clock is an hour off and rig.json does not say so.
    let csv = dir.join("frames.csv");
    let text = std::fs::read_to_string(&csv).expect("frames.csv");
    let mut frames = flyscan_pipeline::frames::parse_frames_csv(&text, &csv, 0.01).expect("csv");
    for f in &mut frames {
        f.t_start_s += 3600.0;
    }
    std::fs::write(&csv, flyscan_pipeline::frames::frames_csv(&frames)).expect("write");
    // It opens (as a static capture it would be fine) but is not rectifiable, with or without
    // a given trajectory.
    let capture = Capture::open(&dir).expect("opens");
    assert!(capture.rig.extrinsic.is_some(), "given");
    let (t0, t1) = capture.scan.time_range().expect("times");
    let trajectory = moving_trajectory(t0, t1);
    for given in [None, Some(&trajectory)] {
        let e = rectify_with(&capture, ExtrinsicSource::Rig, given)
            .unwrap_err()
            .to_string();
        assert!(e.contains("do not overlap in time"), "{e}");
    }
}

/// Rectifies with the default configuration, no baselines.
fn rectify_with(
    capture: &Capture,
    extrinsic: ExtrinsicSource<'_>,
    trajectory: Option<&Trajectory>,
) -> flyscan_pipeline::Result<flyscan_pipeline::Verdict<Rectification>> {
    let request = RectifyRequest {
        capture,
        extrinsic,
        trajectory,
        baselines: false,
    };
    rectify::run(&request, &Config::default(), &|_, _| GO_ON)
}

/// The identity extrinsic: a scanner alone, its trajectory its own pose.
fn identity() -> ExtrinsicSource<'static> {
    ExtrinsicSource::Given {
        extrinsic: flyscan_pipeline::rig::Extrinsic::from_pose(&Pose::identity()),
        source: "identity".into(),
    }
}
