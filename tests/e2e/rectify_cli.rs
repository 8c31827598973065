//! The command line end to end on tiny simulated captures: `flyscan sim`, `flyscan rectify`,
//! `flyscan eval`, and the failures a user meets with bad captures.

use std::path::Path;
use std::process::Command;

fn flyscan(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_flyscan"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("the flyscan binary runs")
}

fn ok(args: &[&str]) -> String {
    let out = flyscan(args);
    assert!(
        out.status.success(),
        "flyscan {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn sim(dir: &Path, scene: &str, motion: &str, seed: u64) -> String {
    let cap = dir.join(format!("{scene}-{motion}-{seed}"));
    let cap_s = cap.to_string_lossy().into_owned();
    let seed = seed.to_string();
    ok(&[
        "sim",
        "--scene",
        scene,
        "--motion",
        motion,
        "--scale",
        "tiny",
        "--seed",
        &seed,
        "--give-extrinsic",
        "-o",
        &cap_s,
    ]);
    cap_s
}

fn metrics(out: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(Path::new(out).join("metrics.json")).expect("metrics.json");
    serde_json::from_str(&text).expect("json")
}

fn median(m: &serde_json::Value, name: &str) -> f64 {
    m[name]["point_error_m"]["median"]
        .as_f64()
        .expect("a median")
}

#[test]
fn rectify_and_eval_a_balloon_capture() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cap = sim(dir.path(), "temple", "balloon", 3);
    let out = dir.path().join("out").to_string_lossy().into_owned();
    ok(&["rectify", &cap, "-o", &out]);
    for f in [
        "rectified.e57",
        "trajectory.tum",
        "calibration.json",
        "diagnostics.json",
        "run.json",
        "report.html",
        "views.png",
    ] {
        assert!(Path::new(&out).join(f).exists(), "{f} missing");
    }
    let truth = format!("{cap}/truth");
    ok(&["eval", &out, "--truth", &truth]);
    let m = metrics(&out);
    let (method, raw) = (median(&m, "method"), median(&m, "raw"));
    assert!(method < raw / 4.0, "method {method} m vs raw {raw} m");
    for baseline in ["constant_velocity", "smooth_c2", "visual_odometry"] {
        let listed = m.get(baseline).is_some() || m["baseline_failures"].get(baseline).is_some();
        assert!(listed, "{baseline} is neither scored nor explained: {m}");
    }
    // Nothing to evaluate against is a usage error; a ground scan of another site is
    // refused with the registration's reason, after metrics.json records the verdict.
    let neither = flyscan(&["eval", &out]);
    assert_eq!(neither.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&neither.stderr).contains("--truth"));
    let elsewhere = dir
        .path()
        .join("hall-ground")
        .to_string_lossy()
        .into_owned();
    ok(&[
        "sim",
        "--scene",
        "hall",
        "--motion",
        "static",
        "--scale",
        "tiny",
        "--seed",
        "1",
        "--max-frames",
        "2",
        "--give-extrinsic",
        "-o",
        &elsewhere,
    ]);
    let refused = flyscan(&["eval", &out, "--reference", &elsewhere]);
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("not trusted"), "{stderr}");
    let m = metrics(&out);
    assert_eq!(m["reference"]["registration"]["verdict"], "refused", "{m}");
    // A second run into the same folder is refused without --overwrite.
    let again = flyscan(&["rectify", &cap, "-o", &out]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("not empty"));
}

#[test]
fn a_rig_without_extrinsic_is_refused_with_the_cause() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cap = dir.path().join("cap");
    let cap_s = cap.to_string_lossy().into_owned();
    ok(&[
        "sim",
        "--scene",
        "hall",
        "--motion",
        "crane",
        "--scale",
        "tiny",
        "--seed",
        "2",
        "--max-frames",
        "4",
        "-o",
        &cap_s,
    ]);
    let out = dir.path().join("out").to_string_lossy().into_owned();
    let r = flyscan(&["rectify", &cap_s, "-o", &out]);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("rectify needs rig.json's extrinsic"), "{err}");
    assert!(
        !Path::new(&out).exists(),
        "nothing may be written on failure"
    );
}

#[test]
fn frames_that_stop_early_are_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cap = sim(dir.path(), "temple", "crane", 5);
    // Keep only the first 20 of 80 frames: the video stops a quarter into the scan.
    let csv = Path::new(&cap).join("frames.csv");
    let text = std::fs::read_to_string(&csv).expect("frames.csv");
    let short: Vec<&str> = text.lines().take(21).collect();
    std::fs::write(&csv, short.join("\n") + "\n").expect("write");
    let out = dir.path().join("out").to_string_lossy().into_owned();
    let r = flyscan(&["rectify", &cap, "-o", &out]);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("stop early"), "{err}");
    assert!(!Path::new(&out).exists());
}

/// A real airborne LAS (PDAL's `autzen_trim.las`, in `tests/data`) with no camera: rig.json `{}`, a trajectory covering its
/// gps_time, no frames.
#[test]
fn a_scan_only_capture_rectifies_with_a_given_trajectory() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cap = dir.path().join("autzen");
    std::fs::create_dir_all(&cap).expect("dir");
    let las = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/data/las/pdal/autzen_trim.las"
    );
    std::fs::copy(las, cap.join("scan.las")).expect("copy");
    std::fs::write(cap.join("rig.json"), "{}").expect("rig");
    // gps_time runs from about 247,000 s over 6.5 s: cover it, moving 1 m/s along x.
    let scan = flyscan_pipeline::formats::read_single_scan(&cap.join("scan.las")).expect("las");
    let (t0, t1) = scan.time_range().expect("gps_time");
    let mut tum = String::new();
    let mut t = t0 - 0.5;
    while t < t1 + 0.5 {
        tum += &format!("{t:.6} {:.6} 0 0 0 0 0 1\n", t - t0);
        t += 0.05;
    }
    let poses = dir.path().join("poses.tum");
    std::fs::write(&poses, tum).expect("tum");
    let cap_s = cap.to_string_lossy().into_owned();
    let out = dir.path().join("out");
    let out_s = out.to_string_lossy().into_owned();
    let poses_s = poses.to_string_lossy().into_owned();
    // Without the trajectory the command says what is missing.
    let r = flyscan(&["rectify", &cap_s, "-o", &out_s]);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("rectify needs rig.json's extrinsic"), "{err}");
    let stdout = ok(&[
        "rectify",
        &cap_s,
        "--trajectory",
        &poses_s,
        "--format",
        "las",
        "--copc",
        "-o",
        &out_s,
    ]);
    assert!(
        stdout.contains("rectified 110000 of 110000 points"),
        "{stdout}"
    );
    let rectified =
        flyscan_pipeline::formats::read_single_scan(&out.join("rectified.las")).expect("output");
    assert_eq!(rectified.len(), 110_000);
    // The file's times are monotonic, so the output keeps its order: every point moved by
    // (t - t0, 0, 0), to the LAS writer's millimetre.
    let times = rectified.time_s.as_ref().expect("times kept");
    for k in (0..rectified.len()).step_by(101) {
        let d: Vec<f64> = (0..3)
            .map(|i| rectified.points[k][i] - scan.points[k][i])
            .collect();
        let expected = [times[k] - t0, 0.0, 0.0];
        for i in 0..3 {
            assert!(
                (d[i] - expected[i]).abs() < 2e-3,
                "point {k}: moved by {d:?}"
            );
        }
    }
    let cal = std::fs::read_to_string(out.join("calibration.json")).expect("calibration.json");
    assert!(cal.contains("identity extrinsic"), "{cal}");
    // `--copc`: the same points as COPC (in octree order), read back as the LAZ it is.
    let copc = flyscan_pipeline::formats::read_single_scan(&out.join("rectified.copc.laz"))
        .expect("rectified.copc.laz");
    let sorted = |s: &flyscan_pipeline::scan::Scan| {
        let mut t = s.time_s.clone().expect("times");
        t.sort_by(f64::total_cmp);
        t
    };
    assert_eq!(sorted(&copc), sorted(&rectified));
}

/// The server checks capture layouts without the pipeline: both must accept the same scans.
#[test]
fn the_server_and_the_pipeline_accept_the_same_scan_files() {
    assert_eq!(
        flyscan_server::capture_check::SCAN_FILES,
        flyscan_pipeline::capture::SCAN_FILES
    );
}
