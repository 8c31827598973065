//! The pipeline job kinds on tiny simulated captures (generated once for this file):
//! `calibrate` finds the static rig's extrinsic; a `survey` of two aerial captures of one scene
//! rectifies each in a child job and aligns them with the true relative pose; `align` of the
//! same two results agrees; `evaluate` scores a rectification against the capture's truth; a
//! survey holding a static ground capture aligns it with the rectified one and measures the
//! rectification against it, and `evaluate` does the same without a truth; a failed child
//! fails its survey with the child's reason, and cancelling a survey cancels its children;
//! issue 14's five-capture survey, its aerial captures with their trajectories, lands every
//! scan within 1 cm and 0.05° of the truth.
//! Each rectification publishes the 3D viewer's files of its raw and rectified cloud and its
//! rectified cloud as COPC, the survey and the alignment those of their merged cloud.
#![allow(clippy::unwrap_used)]

use flyscan_pipeline::capture::Capture as PipelineCapture;
use flyscan_pipeline::evaluate::Truth;
use flyscan_pipeline::pose::{Camera, Input, Pose, Reference, World};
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

/// Two aerial captures of the temple 10 m and 90° apart (extrinsic given), a static one
/// without its extrinsic (for calibration) and a static ground scan with it (a reference),
/// simulated once in parallel.
fn sims() -> &'static Sims {
    static SIMS: OnceLock<Sims> = OnceLock::new();
    SIMS.get_or_init(|| {
        use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        let runs = [
            (
                "a1",
                SimConfig {
                    give_extrinsic: true,
                    ..SimConfig::new(SceneKind::Temple, MotionKind::Balloon, Scale::Tiny, 1)
                },
            ),
            (
                "a2",
                SimConfig {
                    give_extrinsic: true,
                    origin_s: Some([-26.0, -16.0, 17.0]),
                    heading_deg: 90.0,
                    ..SimConfig::new(SceneKind::Temple, MotionKind::Balloon, Scale::Tiny, 2)
                },
            ),
            (
                "g",
                SimConfig {
                    max_frames: Some(4),
                    ..SimConfig::new(SceneKind::Temple, MotionKind::Static, Scale::Tiny, 1)
                },
            ),
            (
                "ground",
                SimConfig {
                    give_extrinsic: true,
                    origin_s: Some([-30.0, -10.0, 1.6]),
                    max_frames: Some(4),
                    ..SimConfig::new(SceneKind::Temple, MotionKind::Static, Scale::Tiny, 1)
                },
            ),
        ];
        std::thread::scope(|s| {
            for (name, config) in &runs {
                let out = root.join(name);
                s.spawn(move || flyscan_sim::simulate(config, &out, &|_| {}).unwrap());
            }
        });
        Sims { _dir: dir, root }
    })
}

/// A store on SQLite with the system clock (parked jobs wake by real time here), a local
/// blob store, and a project.
struct Env {
    db: Db,
    blob: TestBlob,
    project: Project,
}

struct Db {
    store: Arc<dyn Store>,
    _dir: tempfile::TempDir,
}

async fn env(name: &str) -> Env {
    let dir = tempfile::tempdir().unwrap();
    let url = format!("sqlite://{}", dir.path().join("test.db").display());
    let store = flyscan_store::connect(&url, Arc::new(SystemClock))
        .await
        .unwrap();
    let db = Db { store, _dir: dir };
    let blob = test_blob(BlobBackend::Local, name).unwrap();
    let project = db.store.project_create("p").await.unwrap();
    // The simulations are shared by the tests of this file (whichever asks first makes them).
    tokio::task::spawn_blocking(sims).await.unwrap();
    Env { db, blob, project }
}

fn config(id: &str) -> WorkerConfig {
    WorkerConfig {
        worker_id: id.into(),
        heartbeat: Duration::from_millis(100),
        poll: Duration::from_millis(100),
        report_interval: Duration::from_millis(20),
        ..WorkerConfig::default()
    }
}

fn worker(env: &Env, registry: Registry, id: &str) -> Worker {
    Worker::new(
        env.db.store.clone(),
        env.blob.blob.clone(),
        Arc::new(registry),
        config(id),
    )
}

/// Uploads every file of a simulated capture folder (truth/ included) as an aerial capture.
async fn upload(env: &Env, name: &str) -> Capture {
    upload_as(env, name, "aerial", true).await
}

/// Uploads a simulated capture folder as a capture of `kind`, with or without its truth/.
async fn upload_as(env: &Env, name: &str, kind: &str, with_truth: bool) -> Capture {
    upload_dir(env, &sims().root.join(name), name, kind, with_truth).await
}

/// Uploads the capture folder `dir` as a capture `name` of `kind`, with or without truth/.
async fn upload_dir(env: &Env, dir: &Path, name: &str, kind: &str, with_truth: bool) -> Capture {
    let dir = dir.to_path_buf();
    let capture = env
        .db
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
                if with_truth || path.file_name().is_none_or(|n| n != "truth") {
                    stack.push(path);
                }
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
            env.db
                .store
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
    env.db.store.capture_get(capture.id, None).await.unwrap()
}

async fn create(env: &Env, kind: &str, params: serde_json::Value) -> Job {
    env.db
        .store
        .job_create(JobCreate::new(env.project.id, kind, params))
        .await
        .unwrap()
        .job
}

/// Runs claimable jobs on this task until `id` ends (at most 5 minutes).
async fn run_until_done(env: &Env, w: &Worker, id: JobId) -> Job {
    let start = Instant::now();
    loop {
        let job = env.db.store.job_get(id, None).await.unwrap();
        if job.state.is_terminal() {
            return job;
        }
        assert!(start.elapsed() < Duration::from_secs(300), "{job:?}");
        if w.run_once().await.unwrap().is_none() {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

async fn artifact_bytes(env: &Env, job: JobId, name: &str) -> Vec<u8> {
    let a = env.db.store.artifact_get(job, name).await.unwrap();
    let bytes = env.blob.blob.get(&a.object_key).await.unwrap();
    use sha2::Digest;
    assert_eq!(a.sha256, hex::encode(sha2::Sha256::digest(&bytes)));
    bytes.to_vec()
}

/// A job's viewer files of `cloud` are published, and every node of the index decodes from
/// its span of the data file (with `points` in all, when given); returns the point count.
async fn viewer_files(env: &Env, job: JobId, cloud: &str, points: Option<u64>) -> u64 {
    use flyscan_pipeline::lod::{LodIndex, decode_node};
    let index: LodIndex = serde_json::from_slice(
        &artifact_bytes(env, job, &format!("viewer/{cloud}.lod.json")).await,
    )
    .unwrap();
    let data = artifact_bytes(env, job, &format!("viewer/{}", index.data)).await;
    let mut decoded = 0u64;
    for node in &index.nodes {
        let span = &data[node.offset as usize..(node.offset + node.length) as usize];
        decoded += decode_node(&index, node, span).unwrap().points.len() as u64;
    }
    assert_eq!(decoded, index.points, "{cloud} of {job}");
    assert!(index.points > 1000, "{cloud}: {} points", index.points);
    if let Some(points) = points {
        assert_eq!(index.points, points, "{cloud}: every point once");
    }
    index.points
}

/// A job's `<cloud>.copc.laz` is published with its size and checksum, holds the COPC info
/// as its first VLR (right after the 375-byte LAS 1.4 header, as COPC requires) and reads
/// back as LAZ with `points` points.
async fn copc_file(env: &Env, job: JobId, cloud: &str, points: u64) {
    let name = format!("{cloud}.copc.laz");
    let bytes = artifact_bytes(env, job, &name).await;
    let artifact = env.db.store.artifact_get(job, &name).await.unwrap();
    assert_eq!(artifact.size, bytes.len() as u64, "{name}");
    assert_eq!(&bytes[0..4], b"LASF");
    assert_eq!(
        &bytes[377..382],
        b"copc\0",
        "{name}: no COPC info VLR first"
    );
    let scans = flyscan_pipeline::formats::las::read_from_reader(
        std::io::Cursor::new(bytes),
        Path::new(&name),
    )
    .unwrap();
    assert_eq!(
        scans[0].len() as u64,
        points,
        "{name} of {job}: every point once"
    );
}

fn artifact_names(artifacts: &[Artifact]) -> Vec<&str> {
    artifacts.iter().map(|a| a.name.as_str()).collect()
}

/// `T_W1_W2` from the truth: W = the camera at a capture's first frame exposure midpoint.
fn truth_between(first: &Path, second: &Path) -> Pose<Reference, Input> {
    let world = |dir: &Path| {
        let c = PipelineCapture::open(dir).unwrap();
        Truth::read(&dir.join("truth"))
            .unwrap()
            .t_scene_camera
            .pose_at(c.frames[0].t_mid_s())
            .unwrap()
    };
    // The first capture's W is the alignment's frame; the second's camera there is its W.
    let t: Pose<World, Camera> = Pose::world_at(&world(first)) * world(second);
    t.relabel_unchecked()
}

/// The second scan's transform in a transforms.json.
fn second_transform(bytes: &[u8]) -> Pose<Reference, Input> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("transforms.json");
    std::fs::write(&path, bytes).unwrap();
    let file = flyscan_pipeline::align::output::TransformsFile::read(&path).unwrap();
    assert_eq!(file.scans.len(), 2);
    file.poses()[1]
}

fn errors<A, B>(estimate: &Pose<A, B>, truth: &Pose<A, B>) -> (f64, f64) {
    (
        (estimate.translation() - truth.translation()).norm(),
        estimate.rotation().angle_to(truth.rotation()).to_degrees(),
    )
}

fn all_stages_checkpointed(job: &Job, names: &[&str]) {
    let got: Vec<&str> = job.stages.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(got, names, "{job:?}");
    assert!(job.stages.iter().all(|s| s.checkpoint_key.is_some()));
    assert!((job.progress - 1.0).abs() < 1e-9);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibrate_finds_the_extrinsic_of_a_static_capture() {
    let env = env("calibrate").await;
    let w = worker(&env, default_registry(), "w");
    let capture = upload(&env, "g").await;
    let job = create(&env, "calibrate", json!({"captures": [capture.id]})).await;
    let done = run_until_done(&env, &w, job.id).await;
    assert_eq!(done.state, JobState::Succeeded, "{:?}", done.last_error);
    all_stages_checkpointed(&done, &["calibrate", "publish"]);
    let artifacts = env.db.store.artifact_list(job.id).await.unwrap();
    let names = artifact_names(&artifacts);
    for f in [
        "rig.json",
        "rig.calibration/diagnostics.json",
        "rig.calibration/matches.png",
        "rig.calibration/overlay.png",
    ] {
        assert!(names.contains(&f), "{f} missing from {names:?}");
    }
    let dir = tempfile::tempdir().unwrap();
    let rig_path = dir.path().join("rig.json");
    std::fs::write(&rig_path, artifact_bytes(&env, job.id, "rig.json").await).unwrap();
    let estimated = flyscan_pipeline::rig::Rig::read(&rig_path)
        .unwrap()
        .extrinsic
        .unwrap()
        .camera_from_scanner();
    let truth = flyscan_pipeline::rig::Rig::read(&sims().root.join("g/truth/rig.json"))
        .unwrap()
        .extrinsic
        .unwrap()
        .camera_from_scanner();
    let (dt, dr) = errors(&estimated, &truth);
    assert!(dr < 0.3 && dt < 0.025, "{dr} deg, {dt} m");
    let result = done.result.unwrap();
    assert!(
        result["sigma_rotation_deg"].as_f64().unwrap() > 0.0,
        "{result}"
    );

    // Refining needs an extrinsic in the capture: a permanent failure naming the cause.
    let job = create(
        &env,
        "calibrate",
        json!({"captures": [capture.id], "refine": true}),
    )
    .await;
    let failed = run_until_done(&env, &w, job.id).await;
    assert_eq!(failed.state, JobState::Failed);
    let error = failed.last_error.unwrap();
    assert!(error.message.contains("no extrinsic"), "{error:?}");
    assert_eq!(failed.attempt, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_survey_rectifies_each_capture_then_aligns_them_and_evaluate_scores_one() {
    let env = env("survey").await;
    let a1 = upload(&env, "a1").await;
    let a2 = upload(&env, "a2").await;
    let survey = create(
        &env,
        "survey",
        json!({"captures": [a1.id, a2.id], "align": {"voxel": 0.2}}),
    )
    .await;
    // Two workers in the background, as a deployment runs them.
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut handles = Vec::new();
    for i in 0..2 {
        let w = worker(&env, default_registry(), &format!("w{i}"));
        let rx = stop_rx.clone();
        handles.push(tokio::spawn(async move { w.run(rx).await }));
    }
    let start = Instant::now();
    let done = loop {
        let j = env.db.store.job_get(survey.id, None).await.unwrap();
        if j.state.is_terminal() {
            break j;
        }
        assert!(start.elapsed() < Duration::from_secs(300), "{j:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(done.state, JobState::Succeeded, "{:?}", done.last_error);
    all_stages_checkpointed(&done, &["fanout", "wait", "align", "evaluate", "publish"]);
    let events = env.db.store.job_events(survey.id, 0, 500).await.unwrap();
    assert!(
        events.iter().any(|e| e.kind == "waiting"),
        "the survey waited parked, not on a worker"
    );

    let children = children_of(&env, survey.id).await;
    assert_eq!(children.len(), 2);
    assert!(
        children
            .iter()
            .all(|c| c.kind == "rectify" && c.state == JobState::Succeeded)
    );
    let artifacts = env.db.store.artifact_list(survey.id).await.unwrap();
    let names = artifact_names(&artifacts);
    for f in [
        "merged.e57",
        "transforms.json",
        "diagnostics.json",
        "top_view.png",
        "survey.json",
    ] {
        assert!(names.contains(&f), "{f} missing from {names:?}");
    }
    // The 3D viewer's files: the merged cloud's, and each rectification's raw and rectified;
    // and the same clouds as COPC.
    let merged = viewer_files(&env, survey.id, "merged", None).await;
    copc_file(&env, survey.id, "merged", merged).await;
    for child in &children {
        let points_out = child.result.as_ref().unwrap()["points_out"].as_u64();
        let rectified = viewer_files(&env, child.id, "rectified", points_out).await;
        viewer_files(&env, child.id, "raw", None).await;
        copc_file(&env, child.id, "rectified", rectified).await;
    }
    let truth = truth_between(&sims().root.join("a1"), &sims().root.join("a2"));
    let found = second_transform(&artifact_bytes(&env, survey.id, "transforms.json").await);
    let (dt, dr) = errors(&found, &truth);
    assert!(dt < 0.15 && dr < 0.6, "{dt} m, {dr} deg");

    // `align` of the same two results (in capture order) finds the same transform.
    let by_capture = |id: CaptureId| {
        children
            .iter()
            .find(|c| c.params["captures"][0] == json!(id))
            .unwrap()
            .id
    };
    let (r1, r2) = (by_capture(a1.id), by_capture(a2.id));
    let align = create(&env, "align", json!({"jobs": [r1, r2]})).await;
    // `evaluate` of the first rectification against its capture's truth.
    let eval = create(&env, "evaluate", json!({"job": r1, "max_points": 5000})).await;
    let start = Instant::now();
    for id in [align.id, eval.id] {
        loop {
            let j = env.db.store.job_get(id, None).await.unwrap();
            if j.state.is_terminal() {
                assert_eq!(j.state, JobState::Succeeded, "{:?}", j.last_error);
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(300), "{j:?}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
    stop_tx.send(true).unwrap();
    for h in handles {
        h.await.unwrap();
    }
    let merged_alone = viewer_files(&env, align.id, "merged", None).await;
    copc_file(&env, align.id, "merged", merged_alone).await;
    let again = second_transform(&artifact_bytes(&env, align.id, "transforms.json").await);
    let (dt, dr) = errors(&again, &found);
    assert!(dt < 1e-6 && dr < 1e-6, "align vs survey: {dt} m, {dr} deg");

    let eval_done = env.db.store.job_get(eval.id, None).await.unwrap();
    all_stages_checkpointed(&eval_done, &["evaluate", "publish"]);
    let metrics: serde_json::Value =
        serde_json::from_slice(&artifact_bytes(&env, eval.id, "metrics.json").await).unwrap();
    let median = |k: &str| metrics[k]["point_error_m"]["median"].as_f64().unwrap();
    assert!(median("method") < median("raw") / 4.0, "{metrics}");
    assert_eq!(eval_done.result.unwrap()["method"], metrics["method"]);
    let png = artifact_bytes(&env, eval.id, "point_error_histogram.png").await;
    assert!(png.starts_with(b"\x89PNG"));
    let names: Vec<String> = env
        .db
        .store
        .artifact_list(eval.id)
        .await
        .unwrap()
        .into_iter()
        .map(|a| a.name)
        .collect();
    assert!(!names.iter().any(|n| n == "rectified.e57"), "{names:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_child_fails_its_survey_and_a_cancel_reaches_the_children() {
    let env = env("survey_failures").await;
    let a1 = upload(&env, "a1").await;
    // The static capture has no extrinsic: its rectification fails for good at once.
    let g = upload(&env, "g").await;

    // Parked while the children run, without a worker: a worker of the survey kind alone
    // parks it and has nothing more to claim.
    let mut only_survey = Registry::new();
    only_survey.register(flyscan_worker::kinds::survey::Survey::default());
    let ws = worker(&env, only_survey, "ws");
    let survey = create(&env, "survey", json!({"captures": [a1.id, g.id]})).await;
    let r = ws.run_once().await.unwrap().unwrap();
    assert!(matches!(r.outcome, Outcome::Waiting(_)), "{r:?}");
    assert_eq!(r.stages_run, ["fanout", "wait"]);
    assert!(ws.run_once().await.unwrap().is_none());
    let parked = env.db.store.job_get(survey.id, None).await.unwrap();
    assert_eq!(parked.state, JobState::Queued);

    // The rectify worker fails the static capture's child; its end wakes the survey, which
    // fails with the child's reason and cancels the other child.
    let mut only_rectify = Registry::new();
    only_rectify.register(flyscan_worker::kinds::rectify::Rectify);
    let wr = worker(&env, only_rectify, "wr");
    let kids = children_of(&env, survey.id).await;
    let bad = kids
        .iter()
        .find(|c| c.params["captures"][0] == json!(g.id))
        .unwrap()
        .id;
    // Run just the failing child (the other stays queued).
    env.db
        .store
        .job_cancel(JobCancel {
            job_id: kids.iter().find(|c| c.id != bad).unwrap().id,
            project_id: None,
            reason: "keep this test short".into(),
        })
        .await
        .unwrap();
    let r = wr.run_once().await.unwrap().unwrap();
    assert_eq!(r.job_id, bad);
    assert!(matches!(r.outcome, Outcome::Failed(_)), "{r:?}");
    let r = ws.run_once().await.unwrap().unwrap();
    assert_eq!(r.job_id, survey.id);
    let failed = env.db.store.job_get(survey.id, None).await.unwrap();
    assert_eq!(failed.state, JobState::Failed);
    let error = failed.last_error.unwrap();
    assert!(
        error.code == "child_failed" || error.code == "child_cancelled",
        "{error:?}"
    );

    // A failed child is named with its reason.
    let survey = create(&env, "survey", json!({"captures": [g.id, a1.id]})).await;
    assert!(matches!(
        ws.run_once().await.unwrap().unwrap().outcome,
        Outcome::Waiting(_)
    ));
    let kids = children_of(&env, survey.id).await;
    let bad = kids
        .iter()
        .find(|c| c.params["captures"][0] == json!(g.id))
        .unwrap()
        .id;
    let r = wr.run_once().await.unwrap().unwrap();
    let first_rectify = r.job_id;
    if first_rectify != bad {
        // The aerial child went first: stop it here, the failing one is next.
        assert!(matches!(r.outcome, Outcome::Succeeded), "{r:?}");
        wr.run_once().await.unwrap().unwrap();
    }
    let r = ws.run_once().await.unwrap().unwrap();
    assert_eq!(r.job_id, survey.id);
    let failed = env.db.store.job_get(survey.id, None).await.unwrap();
    assert_eq!(failed.state, JobState::Failed);
    let error = failed.last_error.unwrap();
    assert_eq!(error.code, "child_failed");
    assert!(
        error.message.contains(&bad.to_string()) && error.message.contains("extrinsic"),
        "{error:?}"
    );

    // Cancelling a parked survey cancels its queued children.
    let survey = create(&env, "survey", json!({"captures": [a1.id, g.id]})).await;
    assert!(matches!(
        ws.run_once().await.unwrap().unwrap().outcome,
        Outcome::Waiting(_)
    ));
    env.db
        .store
        .job_cancel(JobCancel {
            job_id: survey.id,
            project_id: Some(env.project.id),
            reason: "user".into(),
        })
        .await
        .unwrap();
    let kids = children_of(&env, survey.id).await;
    assert_eq!(kids.len(), 2);
    assert!(
        kids.iter().all(|c| c.state == JobState::Cancelled),
        "{kids:?}"
    );
    assert!(wr.run_once().await.unwrap().is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_survey_with_a_ground_scan_measures_the_rectification_against_it() {
    let env = env("survey_ground").await;
    // The aerial capture without its truth, as a real survey has it.
    let a1 = upload_as(&env, "a1", "aerial", false).await;
    let ground = upload_as(&env, "ground", "static", false).await;
    let w = worker(&env, default_registry(), "w");
    let survey = create(
        &env,
        "survey",
        json!({"captures": [a1.id, ground.id], "align": {"voxel": 0.2}}),
    )
    .await;
    let done = run_until_done(&env, &w, survey.id).await;
    assert_eq!(done.state, JobState::Succeeded, "{:?}", done.last_error);
    all_stages_checkpointed(&done, &["fanout", "wait", "align", "evaluate", "publish"]);
    let children = children_of(&env, survey.id).await;
    assert_eq!(children.len(), 1, "only the aerial capture is rectified");
    let survey_doc: serde_json::Value =
        serde_json::from_slice(&artifact_bytes(&env, survey.id, "survey.json").await).unwrap();
    let pairs = survey_doc["evaluations"].as_array().unwrap();
    assert_eq!(pairs.len(), 1, "{survey_doc}");
    let pair = &pairs[0];
    assert_eq!(pair["registration"]["verdict"], "trusted", "{pair}");
    let median = pair["method"]["distance_m"]["median"].as_f64().unwrap();
    assert!(median > 0.0 && median < 0.03, "{pair}");
    let folder = pair["folder"].as_str().unwrap();
    let artifacts = env.db.store.artifact_list(survey.id).await.unwrap();
    let names = artifact_names(&artifacts);
    for f in [
        "metrics.json",
        "reference_distance_map_method.png",
        "evaluation.html",
    ] {
        let name = format!("{folder}/{f}");
        assert!(
            names.contains(&name.as_str()),
            "{name} missing from {names:?}"
        );
    }
    assert_eq!(done.result.unwrap()["evaluations"][0]["folder"], folder);

    // `evaluate` of the same rectification without a truth needs the reference, and with it
    // gives the same figures (within sampling: it measures the raw scan re-rectified, so
    // that the baselines share its points; the survey the published cloud).
    let rectified = children[0].id;
    let none = create(&env, "evaluate", json!({"job": rectified})).await;
    let failed = run_until_done(&env, &w, none.id).await;
    assert_eq!(failed.state, JobState::Failed);
    assert_eq!(failed.last_error.unwrap().code, "nothing_to_compare");
    let eval = create(
        &env,
        "evaluate",
        json!({"job": rectified, "reference": ground.id}),
    )
    .await;
    let eval_done = run_until_done(&env, &w, eval.id).await;
    assert_eq!(
        eval_done.state,
        JobState::Succeeded,
        "{:?}",
        eval_done.last_error
    );
    let metrics: serde_json::Value =
        serde_json::from_slice(&artifact_bytes(&env, eval.id, "metrics.json").await).unwrap();
    assert!(
        metrics.get("method").is_none(),
        "no truth, no truth metrics"
    );
    let series = &metrics["reference"]["series"];
    let method = series["method"]["distance_m"]["median"].as_f64().unwrap();
    assert!(
        (method - median).abs() < 0.15 * median,
        "{method} vs {median}"
    );
    let raw = series["raw"]["distance_m"]["median"].as_f64().unwrap();
    assert!(raw > method, "{series}");
    let names: Vec<String> = env
        .db
        .store
        .artifact_list(eval.id)
        .await
        .unwrap()
        .into_iter()
        .map(|a| a.name)
        .collect();
    for f in [
        "reference_distance_histogram.png",
        "reference_distance_histogram.svg",
        "reference_distance_map_raw.png",
        "evaluation.html",
    ] {
        assert!(names.iter().any(|n| n == f), "{f} missing from {names:?}");
    }
}

/// The name of the trajectory file each aerial capture of the survey carries.
const GIVEN_TRAJECTORY: &str = "trajectory.tum";

/// Simulates the survey preset (`flyscan_sim::survey`) under `root` and writes into each
/// aerial capture its true `t_world_camera` as a TUM file, as an INS would give it (W = the
/// camera at the first frame's exposure midpoint, the frame `flyscan rectify` works in).
fn simulate_five(root: &Path) -> Vec<PathBuf> {
    use flyscan_sim::MotionKind;
    use flyscan_sim::survey::{TEMPLE_SURVEY, simulate_survey};
    let dirs = simulate_survey(root).unwrap();
    for (capture, dir) in TEMPLE_SURVEY.iter().zip(&dirs) {
        if capture.motion == MotionKind::Static {
            continue;
        }
        let c = PipelineCapture::open(dir).unwrap();
        let truth = Truth::read(&dir.join("truth")).unwrap();
        let world = truth.t_scene_camera.pose_at(c.frames[0].t_mid_s()).unwrap();
        let w_inv = Pose::<World, flyscan_pipeline::pose::Scene>::world_at(&world);
        let poses = truth
            .t_scene_camera
            .poses
            .iter()
            .map(|p| w_inv * p)
            .collect();
        flyscan_pipeline::trajectory::Trajectory::new(truth.t_scene_camera.times_s.clone(), poses)
            .unwrap()
            .write_tum(&dir.join(GIVEN_TRAJECTORY))
            .unwrap();
    }
    dirs
}

/// Issue 14's survey through the API: five captures (three aerial, each with its INS-like
/// trajectory, two static ground scans, up to 29 m apart, headings over 360°) in one `survey`
/// job; every scan of its transforms.json within 1 cm and 0.05° of the truth. With the
/// trajectories given, the bar covers the survey job's alignment of the five clouds (and the
/// rectification's use of a given trajectory), not the method's motion estimation.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_five_capture_survey_with_given_trajectories_lands_every_scan_within_the_bar() {
    let env = env("survey_five").await;
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let started = Instant::now();
    let dirs = tokio::task::spawn_blocking(move || simulate_five(&root))
        .await
        .unwrap();
    eprintln!("simulated in {:.1} s", started.elapsed().as_secs_f64());
    let mut ids = Vec::new();
    let five = &flyscan_sim::survey::TEMPLE_SURVEY;
    for (capture, d) in five.iter().zip(&dirs) {
        let kind = if capture.motion == flyscan_sim::MotionKind::Static {
            "static"
        } else {
            "aerial"
        };
        // Without truth/, as a real survey has it.
        ids.push(upload_dir(&env, d, capture.name, kind, false).await.id);
    }
    let survey = create(
        &env,
        "survey",
        json!({"captures": ids, "trajectory": GIVEN_TRAJECTORY}),
    )
    .await;
    let w = worker(&env, default_registry(), "w");
    let started = Instant::now();
    let done = run_until_done(&env, &w, survey.id).await;
    eprintln!("survey job in {:.1} s", started.elapsed().as_secs_f64());
    assert_eq!(done.state, JobState::Succeeded, "{:?}", done.last_error);
    let children = children_of(&env, survey.id).await;
    assert_eq!(children.len(), 3, "one rectification per aerial capture");
    for child in &children {
        assert_eq!(child.params["trajectory"], GIVEN_TRAJECTORY);
        // Rectified with the given trajectory: nothing was tracked or estimated.
        let run: serde_json::Value =
            serde_json::from_slice(&artifact_bytes(&env, child.id, "run.json").await).unwrap();
        let given = run["given_trajectory"].as_str().unwrap_or_default();
        assert!(given.ends_with(GIVEN_TRAJECTORY), "{run}");
    }
    let bytes = artifact_bytes(&env, survey.id, "transforms.json").await;
    let file_dir = tempfile::tempdir().unwrap();
    let path = file_dir.path().join("transforms.json");
    std::fs::write(&path, bytes).unwrap();
    let poses = flyscan_pipeline::align::output::TransformsFile::read(&path)
        .unwrap()
        .poses();
    assert_eq!(poses.len(), 5);
    let mut worst = (0.0f64, 0.0f64);
    for (k, (capture, d)) in five.iter().zip(&dirs).enumerate().skip(1) {
        let (dt, dr) = errors(&poses[k], &truth_between(&dirs[0], d));
        eprintln!("{}: {:.2} mm, {dr:.4} deg", capture.name, dt * 1e3);
        worst = (worst.0.max(dt), worst.1.max(dr));
    }
    assert!(
        worst.0 < 0.01 && worst.1 < 0.05,
        "worst {:.2} mm, {:.4} deg",
        worst.0 * 1e3,
        worst.1
    );
}

/// The jobs whose parent is `parent` (a survey's rectifications).
async fn children_of(env: &Env, parent: JobId) -> Vec<Job> {
    env.db
        .store
        .job_list(JobList {
            parent_id: Some(parent),
            ..JobList::of_project(env.project.id, 10)
        })
        .await
        .unwrap()
        .items
}

/// Polls the job until `cond` holds (at most 5 minutes).
async fn wait_for_job(env: &Env, id: JobId, what: &str, cond: impl Fn(&Job) -> bool) -> Job {
    let start = Instant::now();
    loop {
        let job = env.db.store.job_get(id, None).await.unwrap();
        if cond(&job) {
            return job;
        }
        assert!(
            !job.state.is_terminal() && start.elapsed() < Duration::from_secs(300),
            "waiting for {what}: {job:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_rectify_frees_its_cpu_thread_within_seconds_and_the_next_job_runs() {
    let env = env("cancel-rectify").await;
    let capture = upload(&env, "a1").await;
    let w = worker(&env, default_registry(), "w");
    let job = create(&env, "rectify", json!({"captures": [capture.id]})).await;
    let running = {
        let w = w.clone();
        tokio::spawn(async move { w.run_once().await })
    };
    // Tracking has begun (the download is the stage's first tenth, of two stages).
    wait_for_job(&env, job.id, "tracking", |j| j.progress > 0.06).await;
    let started = Instant::now();
    env.db
        .store
        .job_cancel(JobCancel {
            job_id: job.id,
            project_id: Some(env.project.id),
            reason: "resubmitting".into(),
        })
        .await
        .unwrap();
    let report = running.await.unwrap().unwrap().unwrap();
    assert_eq!(report.outcome, Outcome::Cancelled);
    // The pipeline's thread stops at its next check point and gives the CPU slot back.
    w.cpu_free().await;
    let freed = started.elapsed();
    eprintln!("cancel to free CPU slot: {freed:?}");
    assert!(
        freed < Duration::from_secs(5),
        "the thread ran on for {freed:?}"
    );
    let cancelled = env.db.store.job_get(job.id, None).await.unwrap();
    assert_eq!(cancelled.state, JobState::Cancelled);
    assert!(cancelled.progress < 0.4, "{}", cancelled.progress);

    // The next job is claimed and runs to its end.
    let next = create(&env, "validate", json!({"captures": [capture.id]})).await;
    let done = run_until_done(&env, &w, next.id).await;
    assert_eq!(done.state, JobState::Succeeded, "{:?}", done.last_error);
}

/// The service's `rectify`, except that its worker dies in stage `publish` (the stage hangs
/// until the test aborts the worker's task).
struct DiesAtPublish;

#[async_trait::async_trait]
impl JobKind for DiesAtPublish {
    fn name(&self) -> &'static str {
        "rectify"
    }
    fn stages(&self, job: &ClaimedJob) -> Result<Vec<String>, JobFailure> {
        flyscan_worker::kinds::rectify::Rectify.stages(job)
    }
    async fn run_stage(&self, stage: &str, ctx: &StageContext) -> Result<bytes::Bytes, JobFailure> {
        if stage == "publish" {
            std::future::pending::<()>().await;
        }
        flyscan_worker::kinds::rectify::Rectify
            .run_stage(stage, ctx)
            .await
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_publish_resumed_on_another_worker_publishes_the_checkpointed_output() {
    let env = env("resume-publish").await;
    let capture = upload(&env, "a1").await;
    let job = create(&env, "rectify", json!({"captures": [capture.id]})).await;
    let mut dying = Registry::new();
    dying.register(DiesAtPublish);
    let w1 = Worker::new(
        env.db.store.clone(),
        env.blob.blob.clone(),
        Arc::new(dying),
        WorkerConfig {
            lease: Duration::from_secs(2),
            ..config("w1")
        },
    );
    let task = tokio::spawn(async move { w1.run_once().await });
    let checkpointed = wait_for_job(&env, job.id, "the rectify checkpoint", |j| {
        j.stages
            .iter()
            .any(|s| s.name == "rectify" && s.checkpoint_key.is_some())
    })
    .await;
    assert_eq!(checkpointed.state, JobState::Running);
    // The worker dies in `publish`, its scratch folder with it.
    task.abort();
    let _ = task.await;
    // Were the compute stage run again, it would find no capture to download.
    for f in &capture.files {
        env.blob.blob.delete(&f.object_key).await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let maintenance = Maintenance::new(
        env.db.store.clone(),
        env.blob.blob.clone(),
        MaintenanceConfig {
            rescue_backoff: Backoff {
                base: Duration::ZERO,
                max: Duration::ZERO,
            },
            ..MaintenanceConfig::default()
        },
    );
    assert_eq!(maintenance.rescue_once().await.unwrap().requeued, 1);

    let w2 = worker(&env, default_registry(), "w2");
    let report = loop {
        if let Some(r) = w2.run_once().await.unwrap() {
            break r;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(report.outcome, Outcome::Succeeded, "{report:?}");
    assert_eq!(report.attempt, 2);
    assert_eq!(report.stages_skipped, vec!["rectify".to_string()]);
    assert_eq!(report.stages_run, vec!["publish".to_string()]);
    let artifacts = env.db.store.artifact_list(job.id).await.unwrap();
    let names = artifact_names(&artifacts);
    for f in [
        "rectified.e57",
        "rectified.copc.laz",
        "trajectory.tum",
        "calibration.json",
        "diagnostics.json",
    ] {
        assert!(names.contains(&f), "{f} missing from {names:?}");
    }
    for a in &artifacts {
        // Attempt 1 computed and staged every file; attempt 2 only recorded them.
        assert!(a.object_key.contains("/a1/"), "{}", a.object_key);
        artifact_bytes(&env, job.id, &a.name).await;
    }
    let log = env.db.store.job_log_read(job.id, 0, 1000).await.unwrap();
    let second: Vec<&str> = log
        .lines
        .iter()
        .filter(|l| l.attempt == 2)
        .map(|l| l.line.as_str())
        .collect();
    assert!(
        !second.iter().any(|l| l.contains("downloaded")),
        "{second:?}"
    );
    let done = env.db.store.job_get(job.id, None).await.unwrap();
    assert_eq!(done.state, JobState::Succeeded);
    assert!(done.result.unwrap()["points_out"].as_u64().unwrap() > 0);
}
