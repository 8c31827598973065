//! Issue 14's bad input, each on a tiny simulated capture made here: a scan whose frames were
//! taken at another time is refused as bad input before any step runs; panoramas that are
//! uniform or black, a scan of one intensity and scans that share nothing are valid data that
//! admit no answer, so each ends in a typed verdict (stage and reason), and the folder of a
//! rectification, a calibration or an alignment then says so in plain words.

use flyscan_pipeline::align::{self, AlignRequest};
use flyscan_pipeline::calibrate::{self, CalibrateRequest};
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::formats::{ScanFormat, read_single_scan, write_scan};
use flyscan_pipeline::outputs::{DIAGNOSTICS_FILE, REPORT_FILE, write_no_solution};
use flyscan_pipeline::progress::GO_ON;
use flyscan_pipeline::rectify::{self, ExtrinsicSource, RectifyRequest};
use flyscan_pipeline::scan::Scan;
use flyscan_pipeline::verdict::{NoSolution, NoSolutionReason, Stage};
use flyscan_pipeline::{Config, Error};
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};
use std::path::Path;

/// A tiny temple capture: aerial (balloon, extrinsic given, the whole video) or static (four
/// frames, no extrinsic).
fn simulate(motion: MotionKind, dir: &Path) {
    let config = match motion {
        MotionKind::Static => SimConfig {
            max_frames: Some(4),
            ..SimConfig::new(SceneKind::Temple, motion, Scale::Tiny, 1)
        },
        _ => SimConfig {
            give_extrinsic: true,
            ..SimConfig::new(SceneKind::Temple, motion, Scale::Tiny, 1)
        },
    };
    flyscan_sim::simulate(&config, dir, &|_| {}).expect("simulate");
}

/// Overwrites every frame of the capture with one colour.
fn paint_frames(capture: &Capture, rgb: [u8; 3]) {
    let (w, h) = capture.camera.as_ref().expect("a camera").size();
    let flat = image::RgbImage::from_pixel(w, h, image::Rgb(rgb));
    for f in &capture.frames {
        flat.save(capture.frame_path(f)).expect("overwrite frame");
    }
}

fn rectify_capture(
    capture: &Capture,
    extrinsic: ExtrinsicSource<'_>,
) -> flyscan_pipeline::Result<flyscan_pipeline::Verdict<rectify::Rectification>> {
    let request = RectifyRequest {
        capture,
        extrinsic,
        trajectory: None,
        baselines: false,
    };
    rectify::run(&request, &Config::default(), &|_, _| GO_ON)
}

fn no_solution<T: std::fmt::Debug>(
    result: flyscan_pipeline::Result<flyscan_pipeline::Verdict<T>>,
) -> NoSolution {
    result
        .expect("valid input: a verdict, not an error")
        .into_result()
        .expect_err("the data admits no answer")
}

#[test]
fn frames_taken_at_another_time_are_bad_input() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("late");
    simulate(MotionKind::Balloon, &dir);
    let csv = dir.join("frames.csv");
    let text = std::fs::read_to_string(&csv).expect("frames.csv");
    let mut frames = flyscan_pipeline::frames::parse_frames_csv(&text, &csv, 0.01).expect("csv");
    for f in &mut frames {
        f.t_start_s += 3600.0;
    }
    std::fs::write(&csv, flyscan_pipeline::frames::frames_csv(&frames)).expect("write");
    let capture = Capture::open(&dir).expect("opens");
    let e = rectify_capture(&capture, ExtrinsicSource::Rig).expect_err("refused");
    assert!(matches!(e, Error::Invalid { .. }), "{e:?}");
    assert!(e.to_string().contains("do not overlap in time"), "{e}");
}

#[test]
fn uniform_and_black_panoramas_end_in_no_solution_and_the_folder_says_why() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let aerial = tmp.path().join("aerial");
    let ground = tmp.path().join("ground");
    std::thread::scope(|s| {
        s.spawn(|| simulate(MotionKind::Balloon, &aerial));
        s.spawn(|| simulate(MotionKind::Static, &ground));
    });
    // Grey video: nothing to track.
    let capture = Capture::open(&aerial).expect("open");
    paint_frames(&capture, [128, 128, 128]);
    let n = no_solution(rectify_capture(&capture, ExtrinsicSource::Rig));
    assert_eq!(
        (n.stage, n.reason),
        (Stage::Track, NoSolutionReason::TooFewTracks),
        "{n}"
    );
    // The folder written for it states the verdict in plain words.
    let out = tmp.path().join("out");
    let written = write_no_solution(&out, &capture, &n, &Config::default(), false).expect("write");
    assert_eq!(written.len(), 3, "{written:?}");
    let page = std::fs::read_to_string(out.join(REPORT_FILE)).expect("report");
    assert!(page.contains("No solution"), "{page}");
    assert!(page.contains("The track step found no solution"), "{page}");
    assert!(page.contains("too_few_tracks"), "{page}");
    let diagnostics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join(DIAGNOSTICS_FILE)).expect("json"))
            .expect("json");
    assert_eq!(diagnostics["verdict"]["reason"], "too_few_tracks");
    assert_eq!(diagnostics["verdict"]["stage"], "track");

    // A black static panorama: calibrating from it (as `rectify --calibration-capture` does)
    // finds no extrinsic.
    let statik = Capture::open(&ground).expect("open");
    paint_frames(&statik, [0, 0, 0]);
    let capture = Capture::open(&aerial).expect("open");
    let n = no_solution(rectify_capture(
        &capture,
        ExtrinsicSource::Calibrate(&statik),
    ));
    assert_eq!(
        (n.stage, n.reason),
        (Stage::Calibrate, NoSolutionReason::UniformPanorama),
        "{n}"
    );
    assert!(n.detail.contains("black"), "{n}");
}

#[test]
fn a_scan_of_one_intensity_ends_in_no_solution_and_writes_no_rig_but_the_report() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("flat");
    simulate(MotionKind::Static, &dir);
    let capture = Capture::open(&dir).expect("open");
    let mut scan = read_single_scan(&capture.scan_path).expect("scan");
    scan.intensity = Some(vec![0.25; scan.len()]);
    write_scan(&capture.scan_path, &scan, ScanFormat::E57).expect("rewrite");
    let capture = Capture::open(&dir).expect("open");
    let rig = tmp.path().join("rig.json");
    let request = CalibrateRequest {
        capture: &capture,
        init: None,
        output: &rig,
    };
    let n = no_solution(calibrate::run(&request, &Config::default(), &|_| {}));
    assert_eq!(
        (n.stage, n.reason),
        (Stage::Calibrate, NoSolutionReason::ConstantIntensity),
        "{n}"
    );
    assert!(!rig.exists(), "no rig may be written without a solution");
    // Beside where it would be, the diagnostics folder says why, with the configuration.
    let dir = calibrate::diagnostics_dir(&rig);
    let page = std::fs::read_to_string(dir.join(REPORT_FILE)).expect("report");
    assert!(
        page.contains("The calibrate step found no solution"),
        "{page}"
    );
    assert!(page.contains("constant_intensity"), "{page}");
    let diagnostics = read_json(&dir.join(DIAGNOSTICS_FILE));
    assert_eq!(diagnostics["verdict"]["reason"], "constant_intensity");
    assert!(
        diagnostics["config"]["calibrate"].is_object(),
        "{diagnostics}"
    );
    assert!(!dir.join("overlay.png").exists());
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("read")).expect("json")
}

#[test]
fn scans_that_share_nothing_end_in_no_solution_and_write_the_report_only() {
    let tmp = tempfile::tempdir().expect("tempdir");
    // A floor and, far away, a row of posts: no part of one is in the other.
    let floor = Scan {
        name: "floor".into(),
        points: (0..2500)
            .map(|i| [f64::from(i % 50) * 0.1, f64::from(i / 50) * 0.1, 0.0])
            .collect(),
        ..Scan::default()
    };
    let posts = Scan {
        name: "posts".into(),
        points: (0..600)
            .map(|i| {
                let (post, k) = (i / 60, i % 60);
                [f64::from(post) * 2.0, 500.0, f64::from(k) * 0.05]
            })
            .collect(),
        ..Scan::default()
    };
    let inputs: Vec<_> = [floor, posts]
        .iter()
        .map(|s| {
            let path = tmp.path().join(format!("{}.ply", s.name));
            write_scan(&path, s, ScanFormat::Ply).expect("ply");
            path
        })
        .collect();
    let out = tmp.path().join("aligned");
    let config = Config::default();
    let n = no_solution(align::run(
        &AlignRequest {
            inputs: &inputs,
            guesses: None,
            config: &config,
            voxel_m: None,
            output: &out,
            overwrite: false,
        },
        &|_, _| {},
    ));
    assert_eq!(
        (n.stage, n.reason),
        (Stage::Align, NoSolutionReason::ScansDoNotOverlap),
        "{n}"
    );
    assert!(n.detail.contains("posts"), "{n}");
    // What the alignment had measured comes with the verdict: the inputs and their pairs.
    let measured = n.diagnostics.as_ref().expect("diagnostics");
    let second = measured["scans"][1]["name"].as_str().unwrap_or_default();
    assert!(second.contains("posts"), "{measured}");
    assert_eq!(measured["scans"][0]["points"], 2500, "{measured}");
    assert!(measured["align"]["pairs"].is_array(), "{measured}");
    // The folder holds the report and the diagnostics, no cloud and no transforms.
    let mut names: Vec<String> = std::fs::read_dir(&out)
        .expect("the output folder")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, [DIAGNOSTICS_FILE, REPORT_FILE]);
    let page = std::fs::read_to_string(out.join(REPORT_FILE)).expect("report");
    assert!(page.contains("The align step found no solution"), "{page}");
    assert!(page.contains("Measured before the stop"), "{page}");
    let diagnostics = read_json(&out.join(DIAGNOSTICS_FILE));
    assert_eq!(diagnostics["verdict"]["reason"], "scans_do_not_overlap");
    // The same measurements (serde_json reads floats back to within a unit of the last digit).
    let written = &diagnostics["verdict"]["diagnostics"];
    assert_eq!(written["scans"], measured["scans"], "{written}");
    assert_eq!(
        written["align"]["pairs"], measured["align"]["pairs"],
        "{written}"
    );
    assert!(diagnostics["config"]["align"].is_object(), "{diagnostics}");
}
