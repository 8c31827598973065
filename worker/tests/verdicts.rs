//! Issue 14's bad input through the job kinds, on SQLite and a local blob store, with tiny
//! captures simulated once for this file: frames taken at another time than the scan fail a
//! `rectify` job as `invalid_input`; a grey video, a black static panorama, a scan of one
//! intensity and scans that share nothing fail their jobs as `no_solution` with the reason
//! by name, on the first attempt and without retries; the rectification's report saying so is
//! published; and the same worker goes on to run the next job.
#![allow(clippy::unwrap_used)]

use flyscan_store::testkit::{BlobBackend, TestBlob, test_blob};
use flyscan_store::*;
use flyscan_worker::*;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

struct Sims {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

/// Overwrites every frame of a capture folder with one colour.
fn paint_frames(dir: &Path, rgb: [u8; 3]) {
    let capture = flyscan_pipeline::capture::Capture::open(dir).unwrap();
    let (w, h) = capture.camera.as_ref().unwrap().size();
    let flat = image::RgbImage::from_pixel(w, h, image::Rgb(rgb));
    for f in &capture.frames {
        flat.save(capture.frame_path(f)).unwrap();
    }
}

/// A static capture folder holding one PLY scan and an empty rig.
fn scan_only(dir: &Path, scan: &flyscan_pipeline::scan::Scan) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("rig.json"), "{}").unwrap();
    flyscan_pipeline::formats::write_scan(
        &dir.join("scan.ply"),
        scan,
        flyscan_pipeline::formats::ScanFormat::Ply,
    )
    .unwrap();
}

/// `late`: an aerial capture whose frames were taken an hour after its scan; `grey`: the same
/// with a grey video; `black`: a static capture with black panoramas; `flat`: a static capture
/// whose scan has one intensity; `floor` and `posts`: two scans with nothing in common.
fn sims() -> &'static Sims {
    static SIMS: OnceLock<Sims> = OnceLock::new();
    SIMS.get_or_init(|| {
        use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        let aerial = SimConfig {
            give_extrinsic: true,
            ..SimConfig::new(SceneKind::Temple, MotionKind::Balloon, Scale::Tiny, 1)
        };
        let statik = SimConfig {
            max_frames: Some(4),
            ..SimConfig::new(SceneKind::Temple, MotionKind::Static, Scale::Tiny, 1)
        };
        std::thread::scope(|s| {
            for (name, config) in [
                ("late", &aerial),
                ("grey", &aerial),
                ("black", &statik),
                ("flat", &statik),
            ] {
                let out = root.join(name);
                s.spawn(move || flyscan_sim::simulate(config, &out, &|_| {}).unwrap());
            }
        });
        let csv = root.join("late/frames.csv");
        let text = std::fs::read_to_string(&csv).unwrap();
        let mut frames = flyscan_pipeline::frames::parse_frames_csv(&text, &csv, 0.01).unwrap();
        for f in &mut frames {
            f.t_start_s += 3600.0;
        }
        std::fs::write(&csv, flyscan_pipeline::frames::frames_csv(&frames)).unwrap();
        paint_frames(&root.join("grey"), [128, 128, 128]);
        paint_frames(&root.join("black"), [0, 0, 0]);
        let scan_path = root.join("flat/scan.e57");
        let mut scan = flyscan_pipeline::formats::read_single_scan(&scan_path).unwrap();
        scan.intensity = Some(vec![0.25; scan.len()]);
        flyscan_pipeline::formats::write_scan(
            &scan_path,
            &scan,
            flyscan_pipeline::formats::ScanFormat::E57,
        )
        .unwrap();
        let floor = flyscan_pipeline::scan::Scan {
            name: "floor".into(),
            points: (0..2500)
                .map(|i| [f64::from(i % 50) * 0.1, f64::from(i / 50) * 0.1, 0.0])
                .collect(),
            ..Default::default()
        };
        let posts = flyscan_pipeline::scan::Scan {
            name: "posts".into(),
            points: (0..600)
                .map(|i| [f64::from(i / 60) * 2.0, 500.0, f64::from(i % 60) * 0.05])
                .collect(),
            ..Default::default()
        };
        scan_only(&root.join("floor"), &floor);
        scan_only(&root.join("posts"), &posts);
        Sims { _dir: dir, root }
    })
}

struct Env {
    store: Arc<dyn Store>,
    blob: TestBlob,
    project: Project,
    _dir: tempfile::TempDir,
}

async fn env(name: &str) -> Env {
    let dir = tempfile::tempdir().unwrap();
    let url = format!("sqlite://{}", dir.path().join("test.db").display());
    let store = flyscan_store::connect(&url, Arc::new(SystemClock))
        .await
        .unwrap();
    let blob = test_blob(BlobBackend::Local, name).unwrap();
    let project = store.project_create("p").await.unwrap();
    tokio::task::spawn_blocking(sims).await.unwrap();
    Env {
        store,
        blob,
        project,
        _dir: dir,
    }
}

fn worker(env: &Env) -> Worker {
    Worker::new(
        env.store.clone(),
        env.blob.blob.clone(),
        Arc::new(default_registry()),
        WorkerConfig {
            worker_id: "w".into(),
            heartbeat: Duration::from_millis(100),
            poll: Duration::from_millis(100),
            report_interval: Duration::from_millis(20),
            ..WorkerConfig::default()
        },
    )
}

/// Uploads every file of a folder of [`sims`] as a capture of `kind`.
async fn upload(env: &Env, name: &str, kind: &str) -> Capture {
    let dir = sims().root.join(name);
    let capture = env
        .store
        .capture_create(CaptureCreate {
            project_id: env.project.id,
            name: name.into(),
            archive: None,
            kind: kind.into(),
        })
        .await
        .unwrap();
    let mut stack = vec![dir.clone()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let path = e.unwrap().path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            let rel = path
                .strip_prefix(&dir)
                .unwrap()
                .to_string_lossy()
                .replace('\\', "/");
            let key = format!("captures/{}/{rel}", capture.id);
            let size = env.blob.blob.put_file(&key, &path).await.unwrap();
            let sha256 = flyscan_worker::kind::sha256_file(&path).await.unwrap();
            env.store
                .capture_file_add(CaptureFileAdd {
                    capture_id: capture.id,
                    path: rel,
                    object_key: key,
                    size,
                    sha256,
                })
                .await
                .unwrap();
        }
    }
    env.store.capture_get(capture.id, None).await.unwrap()
}

/// Creates a job and runs claimable jobs until it ends (at most 5 minutes).
async fn run(env: &Env, w: &Worker, kind: &str, params: serde_json::Value) -> Job {
    let job = env
        .store
        .job_create(JobCreate::new(env.project.id, kind, params))
        .await
        .unwrap()
        .job;
    let start = Instant::now();
    loop {
        let now = env.store.job_get(job.id, None).await.unwrap();
        if now.state.is_terminal() {
            return now;
        }
        assert!(start.elapsed() < Duration::from_secs(300), "{now:?}");
        if w.run_once().await.unwrap().is_none() {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

/// The job failed once, for good, with this code and reason; answers its error.
fn failed_with(job: &Job, code: &str, reason: Option<&str>) -> JobError {
    assert_eq!(job.state, JobState::Failed, "{job:?}");
    assert_eq!(
        job.attempt, 1,
        "a permanent failure is not retried: {job:?}"
    );
    let error = job.last_error.clone().unwrap();
    assert_eq!(error.code, code, "{error:?}");
    assert_eq!(error.reason.as_deref(), reason, "{error:?}");
    assert!(!error.retryable, "{error:?}");
    error
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_taken_at_another_time_fail_rectify_as_invalid_input() {
    let env = env("verdict-late").await;
    let w = worker(&env);
    let capture = upload(&env, "late", "aerial").await;
    let job = run(&env, &w, "rectify", json!({"captures": [capture.id]})).await;
    let error = failed_with(&job, "invalid_input", None);
    assert!(
        error.message.contains("do not overlap in time"),
        "{error:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grey_video_fails_rectify_with_no_solution_and_publishes_why() {
    let env = env("verdict-grey").await;
    let w = worker(&env);
    let capture = upload(&env, "grey", "aerial").await;
    let job = run(&env, &w, "rectify", json!({"captures": [capture.id]})).await;
    let error = failed_with(&job, "no_solution", Some("too_few_tracks"));
    assert!(
        error.message.contains("no feature could be tracked"),
        "{error:?}"
    );
    // The report of the verdict is the job's artifact.
    let report = env.store.artifact_get(job.id, "report.html").await.unwrap();
    let page = env.blob.blob.get(&report.object_key).await.unwrap();
    let page = String::from_utf8_lossy(&page);
    assert!(page.contains("No solution"), "{page}");
    assert!(page.contains("too_few_tracks"), "{page}");
    // Nothing else is affected: the same worker runs the next job.
    let floor = upload(&env, "floor", "static").await;
    let next = run(&env, &w, "validate", json!({"captures": [floor.id]})).await;
    assert_eq!(next.state, JobState::Succeeded, "{:?}", next.last_error);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_black_panorama_fails_calibrate_with_no_solution_and_publishes_why() {
    let env = env("verdict-black").await;
    let w = worker(&env);
    let capture = upload(&env, "black", "static").await;
    let job = run(&env, &w, "calibrate", json!({"captures": [capture.id]})).await;
    let error = failed_with(&job, "no_solution", Some("uniform_panorama"));
    assert!(error.message.contains("black"), "{error:?}");
    // No rig: the diagnostics folder beside it, with the report of the verdict.
    let names = artifact_names(&env, job.id).await;
    assert_eq!(
        names,
        [
            "rig.calibration/diagnostics.json",
            "rig.calibration/report.html"
        ],
        "{names:?}"
    );
}

/// A job's artifact names, sorted.
async fn artifact_names(env: &Env, job: JobId) -> Vec<String> {
    let mut names: Vec<String> = env
        .store
        .artifact_list(job)
        .await
        .unwrap()
        .into_iter()
        .map(|a| a.name)
        .collect();
    names.sort();
    names
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_of_one_intensity_fails_calibrate_with_no_solution() {
    let env = env("verdict-flat").await;
    let w = worker(&env);
    let capture = upload(&env, "flat", "static").await;
    let job = run(&env, &w, "calibrate", json!({"captures": [capture.id]})).await;
    let error = failed_with(&job, "no_solution", Some("constant_intensity"));
    assert!(error.message.contains("intensity is constant"), "{error:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scans_that_share_nothing_fail_align_with_no_solution() {
    let env = env("verdict-apart").await;
    let w = worker(&env);
    let floor = upload(&env, "floor", "static").await;
    let posts = upload(&env, "posts", "static").await;
    let job = run(&env, &w, "align", json!({"captures": [floor.id, posts.id]})).await;
    let error = failed_with(&job, "no_solution", Some("scans_do_not_overlap"));
    // The scan is named by its input folder (the second capture's).
    assert!(
        error.message.contains(&format!("capture-{}", posts.id)),
        "{error:?}"
    );
    // The report and the diagnostics (with what was measured) are the job's artifacts.
    let names = artifact_names(&env, job.id).await;
    assert_eq!(names, ["diagnostics.json", "report.html"], "{names:?}");
    let doc = env
        .store
        .artifact_get(job.id, "diagnostics.json")
        .await
        .unwrap();
    let doc = env.blob.blob.get(&doc.object_key).await.unwrap();
    let doc: serde_json::Value = serde_json::from_slice(&doc).unwrap();
    assert_eq!(doc["verdict"]["reason"], "scans_do_not_overlap");
    assert_eq!(
        doc["verdict"]["diagnostics"]["scans"][0]["points"], 2500,
        "{doc}"
    );
}
