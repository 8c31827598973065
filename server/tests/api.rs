//! The REST API end to end over HTTP: auth and project isolation, problem documents,
//! captures (files and archives), job idempotency, ETag 304, SSE state changes, log,
//! cancel/retry, Range downloads, metrics, and the OpenAPI document.

#![allow(clippy::unwrap_used)]
mod common;

use std::time::Duration;

use common::{Db, TestApp, bytes, sha256_hex, spawn};
use flyscan_api::client::{Client, ClientError, Conditional, UploadOptions};
use flyscan_api::{
    CaptureCreate, CaptureFileRef, CaptureKind, CaptureState, JobCreate, JobListQuery, JobState,
};
use flyscan_store::{ArtifactPut, Attempt, JobCheckpoint, JobClaim, JobProgress, Role};
use futures_util::StreamExt;
use uuid::Uuid;

async fn upload(app: &TestApp, client: &Client, name: &str, data: &[u8]) -> Uuid {
    let path = app
        .dir
        .path()
        .join(format!("up-{}-{name}", Uuid::new_v4().simple()));
    std::fs::write(&path, data).unwrap();
    client
        .upload_file(&path, &UploadOptions::default(), &|_, _| {})
        .await
        .unwrap()
        .id
}

/// A structurally complete aerial capture made of small fake files.
async fn capture(app: &TestApp, client: &Client) -> flyscan_api::Capture {
    let mut files = Vec::new();
    for (path, data) in [
        ("rig.json", b"{}".to_vec()),
        ("scan.e57", bytes(5000, 1)),
        ("frames.csv", b"index,file,t_start,exposure_s\n".to_vec()),
        ("frames/000000.jpg", bytes(100, 2)),
    ] {
        let id = upload(app, client, path.rsplit('/').next().unwrap(), &data).await;
        files.push(CaptureFileRef {
            path: path.into(),
            upload_id: id,
        });
    }
    client
        .create_capture(&CaptureCreate {
            name: "c1".into(),
            kind: CaptureKind::Aerial,
            files,
            archive: None,
        })
        .await
        .unwrap()
}

fn as_problem(error: ClientError) -> flyscan_api::Problem {
    match error {
        ClientError::Problem(problem) => *problem,
        other => panic!("expected a problem document, got {other:?}"),
    }
}

fn rectify(capture: Uuid) -> JobCreate {
    JobCreate {
        kind: "rectify".into(),
        captures: vec![capture],
        params: serde_json::json!({}),
    }
}

/// Claims the next job of the app's private kind as a fake worker.
async fn claim(app: &TestApp) -> flyscan_store::Job {
    app.state
        .store
        .job_claim(JobClaim {
            worker_id: "test-worker".into(),
            kinds: vec![app.private_kind.clone()],
            lease: Duration::from_secs(60),
        })
        .await
        .unwrap()
        .expect("a queued job")
}

async fn auth_and_isolation(db: Db) {
    let Some(app) = spawn(db).await else { return };
    let admin = app.admin();
    let cap = capture(&app, &admin).await;
    let job = admin.create_job(&rectify(cap.id), None).await.unwrap();

    // No token, a bad token.
    let response = reqwest::get(app.url("/v1/jobs")).await.unwrap();
    assert_eq!(response.status(), 401);
    assert_eq!(response.headers()["www-authenticate"], "Bearer");
    let bad = Client::new(&app.base, "fls_nonsense").unwrap();
    assert_eq!(
        as_problem(bad.jobs(&JobListQuery::default()).await.unwrap_err()).status,
        401
    );

    // A viewer reads but cannot write.
    let viewer = app.client_with(Role::Viewer).await;
    assert_eq!(viewer.job(job.id).await.unwrap().id, job.id);
    let refused = as_problem(viewer.create_job(&rectify(cap.id), None).await.unwrap_err());
    assert_eq!((refused.status, refused.code.as_str()), (403, "forbidden"));
    let path = app.dir.path().join("v.bin");
    std::fs::write(&path, b"abc").unwrap();
    assert!(
        viewer
            .upload_file(&path, &UploadOptions::default(), &|_, _| {})
            .await
            .is_err()
    );
    // An uploader cannot manage tokens.
    let uploader = app.client_with(Role::Uploader).await;
    assert_eq!(as_problem(uploader.tokens().await.unwrap_err()).status, 403);

    // Another project sees none of it.
    let (_, other) = app.other_project().await;
    assert_eq!(as_problem(other.job(job.id).await.unwrap_err()).status, 404);
    assert_eq!(
        as_problem(other.capture(cap.id).await.unwrap_err()).status,
        404
    );
    let mine = upload(&app, &admin, "u.bin", b"x").await;
    assert_eq!(
        as_problem(other.upload(mine).await.unwrap_err()).status,
        404
    );
    assert!(
        other
            .jobs(&JobListQuery::default())
            .await
            .unwrap()
            .jobs
            .is_empty()
    );
    assert_eq!(
        as_problem(other.cancel_job(job.id).await.unwrap_err()).status,
        404
    );
    let refused = as_problem(other.create_job(&rectify(cap.id), None).await.unwrap_err());
    assert_eq!(refused.status, 422);
    assert_eq!(refused.errors[0].path, cap.id.to_string());
    let projects = other.projects().await.unwrap();
    assert_eq!(projects.len(), 1);
    assert_ne!(projects[0].id, app.project_id.0);

    // Token management within the project; a revoked token stops working.
    let created = admin
        .create_token(flyscan_api::Role::Viewer, "laptop")
        .await
        .unwrap();
    let fresh = Client::new(&app.base, &created.token).unwrap();
    assert!(fresh.job(job.id).await.is_ok());
    admin.delete_token(created.info.id).await.unwrap();
    assert_eq!(as_problem(fresh.job(job.id).await.unwrap_err()).status, 401);
}

#[tokio::test]
async fn auth_and_isolation_sqlite() {
    auth_and_isolation(Db::Sqlite).await;
}

#[tokio::test]
async fn auth_and_isolation_postgres() {
    auth_and_isolation(Db::Postgres).await;
}

#[tokio::test]
async fn errors_are_problem_documents() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let http = reqwest::Client::new();
    for (method, path, body, status, code) in [
        (
            "GET",
            "/v1/jobs/00000000-0000-0000-0000-000000000000",
            None,
            404,
            "not_found",
        ),
        ("GET", "/v1/jobs/not-a-uuid", None, 400, "bad_request"),
        ("GET", "/v1/nothing-here", None, 404, "not_found"),
        ("DELETE", "/v1/projects", None, 405, "method_not_allowed"),
        ("POST", "/v1/jobs", Some("{not json"), 400, "bad_request"),
        (
            "POST",
            "/v1/jobs",
            Some(r#"{"kind":"teleport","captures":[]}"#),
            422,
            "invalid",
        ),
        // `noop` is a kind of the worker's tests only.
        (
            "POST",
            "/v1/jobs",
            Some(r#"{"kind":"noop","captures":[]}"#),
            422,
            "invalid",
        ),
    ] {
        let mut request = http
            .request(method.parse().unwrap(), app.url(path))
            .bearer_auth(&app.admin_token);
        if let Some(body) = body {
            request = request
                .header("content-type", "application/json")
                .body(body);
        }
        let response = request.send().await.unwrap();
        assert_eq!(response.status(), status, "{method} {path}");
        assert_eq!(
            response.headers()["content-type"],
            "application/problem+json",
            "{method} {path}"
        );
        let request_id = response.headers()["x-request-id"]
            .to_str()
            .unwrap()
            .to_owned();
        let problem: flyscan_api::Problem = response.json().await.unwrap();
        assert_eq!(problem.status, status);
        assert_eq!(problem.code, code, "{method} {path}");
        assert_eq!(problem.request_id.as_deref(), Some(request_id.as_str()));
        assert_eq!(problem.instance.as_deref(), Some(path));
        assert!(!problem.retryable);
    }
    // A body over the JSON limit.
    let big = format!(r#"{{"name":"{}"}}"#, "x".repeat(2 << 20));
    let response = http
        .post(app.url("/v1/projects"))
        .bearer_auth(&app.admin_token)
        .header("content-type", "application/json")
        .body(big)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 413);
    let problem: flyscan_api::Problem = response.json().await.unwrap();
    assert_eq!(problem.code, "too_large");
}

#[tokio::test]
async fn captures_check_structure_per_file() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let admin = app.admin();
    let cap = capture(&app, &admin).await;
    assert_eq!(cap.files.len(), 4);
    assert_eq!(cap.state, flyscan_api::CaptureState::Open);
    assert!(cap.validate_job.is_some(), "a validate job is queued");
    let validate = admin.job(cap.validate_job.unwrap()).await.unwrap();
    assert_eq!(validate.kind, "validate");
    assert_eq!(validate.captures, vec![cap.id]);
    let listed = admin.captures().await.unwrap();
    assert_eq!(listed.captures[0].id, cap.id);

    // Missing files and unsafe paths are named one by one.
    let rig = upload(&app, &admin, "rig.json", b"{}").await;
    let error = admin
        .create_capture(&CaptureCreate {
            name: "bad".into(),
            kind: CaptureKind::Aerial,
            files: vec![CaptureFileRef {
                path: "rig.json".into(),
                upload_id: rig,
            }],
            archive: None,
        })
        .await
        .unwrap_err();
    let problem = as_problem(error);
    assert_eq!(problem.status, 422);
    let paths: Vec<&str> = problem.errors.iter().map(|e| e.path.as_str()).collect();
    assert!(
        paths.contains(&"scan.e57") && paths.contains(&"frames.csv"),
        "{paths:?}"
    );
    let error = admin
        .create_capture(&CaptureCreate {
            name: "evil".into(),
            kind: CaptureKind::Static,
            files: vec![CaptureFileRef {
                path: "../../etc/passwd".into(),
                upload_id: rig,
            }],
            archive: None,
        })
        .await
        .unwrap_err();
    assert_eq!(as_problem(error).errors[0].path, "../../etc/passwd");
}

fn tar_of(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut builder = tar::Builder::new(Vec::new());
    for (name, data) in entries {
        let mut header = tar::Header::new_gnu();
        header.set_size(data.len() as u64);
        header.set_mode(0o644);
        header.set_entry_type(tar::EntryType::Regular);
        let raw = name.as_bytes();
        header.as_old_mut().name[..raw.len()].copy_from_slice(raw);
        header.set_cksum();
        builder.append(&header, *data).unwrap();
    }
    builder.into_inner().unwrap()
}

/// Creates a capture of one archive upload: answered at once, `unpacking`.
async fn archive_capture(admin: &Client, name: &str, archive: Uuid) -> flyscan_api::Capture {
    let cap = admin
        .create_capture(&CaptureCreate {
            name: name.into(),
            kind: CaptureKind::Static,
            files: vec![],
            archive: Some(archive),
        })
        .await
        .unwrap();
    assert_eq!(cap.state, CaptureState::Unpacking);
    assert!(cap.files.is_empty() && cap.validate_job.is_none());
    cap
}

async fn unpacked(admin: &Client, id: Uuid) -> flyscan_api::Capture {
    tokio::time::timeout(Duration::from_secs(60), admin.capture_unpacked(id))
        .await
        .expect("the archive is unpacked within a minute")
        .unwrap()
}

#[tokio::test]
async fn archive_captures_are_unpacked_safely() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let admin = app.admin();
    let scan = bytes(3000, 3);
    let archive = tar_of(&[("site7/rig.json", b"{}"), ("site7/scan.las", &scan)]);
    let id = upload(&app, &admin, "site7.tar", &archive).await;
    let cap = archive_capture(&admin, "site7", id).await;
    let cap = unpacked(&admin, cap.id).await;
    assert_eq!(cap.state, CaptureState::Open);
    let scan_file = cap
        .files
        .iter()
        .find(|f| f.path == "scan.las")
        .expect("scan.las");
    assert_eq!(scan_file.sha256, sha256_hex(&scan));
    assert_eq!(scan_file.size, 3000);
    let validate = admin
        .job(cap.validate_job.expect("validate job"))
        .await
        .unwrap();
    assert_eq!(validate.captures, vec![cap.id]);

    // Refused archives end `invalid`, saying why; nothing of them is left in storage.
    let evil = tar_of(&[("rig.json", b"{}"), ("../outside", b"x")]);
    let id = upload(&app, &admin, "evil.tar", &evil).await;
    let cap = archive_capture(&admin, "evil", id).await;
    let cap = unpacked(&admin, cap.id).await;
    assert_eq!(cap.state, CaptureState::Invalid);
    assert!(
        cap.problems[0].starts_with("../outside:"),
        "{:?}",
        cap.problems
    );
    assert!(cap.files.is_empty() && cap.validate_job.is_none());
    let garbage = upload(&app, &admin, "junk.zip", &bytes(1000, 4)).await;
    let cap = unpacked(&admin, archive_capture(&admin, "junk", garbage).await.id).await;
    assert_eq!(cap.state, CaptureState::Invalid);
    assert!(cap.problems[0].contains("zip"), "{:?}", cap.problems);
    let no_scan = upload(&app, &admin, "noscan.tar", &tar_of(&[("rig.json", b"{}")])).await;
    let cap = unpacked(&admin, archive_capture(&admin, "noscan", no_scan).await.id).await;
    assert_eq!(cap.state, CaptureState::Invalid);
    assert!(
        cap.problems[0].starts_with("scan.e57: missing"),
        "{:?}",
        cap.problems
    );
    let leftover = app
        .dir
        .path()
        .join(format!("objects/captures/{}", cap.id.simple()));
    assert!(!leftover.join("files/rig.json").exists());
    // An archive that is not a complete upload is refused in the request.
    let error = admin
        .create_capture(&CaptureCreate {
            name: "nothing".into(),
            kind: CaptureKind::Static,
            files: vec![],
            archive: Some(Uuid::new_v4()),
        })
        .await
        .unwrap_err();
    assert_eq!(as_problem(error).status, 422);
}

#[tokio::test]
async fn a_large_archive_is_unpacked_after_the_request() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let admin = app.admin();
    // 48 MiB of scan and 200 frames: well past what a request should spend unpacking.
    let scan = bytes(48 << 20, 11);
    let frames: Vec<(String, Vec<u8>)> = (0..200)
        .map(|i| (format!("big/frames/{i:06}.jpg"), bytes(20_000, 100 + i)))
        .collect();
    let mut entries: Vec<(&str, &[u8])> = vec![
        ("big/rig.json", b"{}".as_slice()),
        ("big/scan.las", &scan),
        (
            "big/frames.csv",
            b"index,file,t_start,exposure_s\n".as_slice(),
        ),
    ];
    entries.extend(frames.iter().map(|(p, d)| (p.as_str(), d.as_slice())));
    let archive = tar_of(&entries);
    let id = upload(&app, &admin, "big.tar", &archive).await;
    let asked = std::time::Instant::now();
    let cap = archive_capture(&admin, "big", id).await;
    let answered = asked.elapsed();
    let cap = unpacked(&admin, cap.id).await;
    let ready = asked.elapsed();
    eprintln!("answered in {answered:?}, unpacked in {ready:?}");
    assert_eq!(cap.state, CaptureState::Open, "{:?}", cap.problems);
    assert_eq!(cap.files.len(), 203);
    let scan_file = cap.files.iter().find(|f| f.path == "scan.las").unwrap();
    assert_eq!(scan_file.sha256, sha256_hex(&scan));
    assert!(cap.validate_job.is_some());
}

#[tokio::test]
async fn a_dead_unpacker_hands_the_archive_on_after_its_lease() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let admin = app.admin();
    let archive = tar_of(&[("rig.json", b"{}"), ("scan.ply", b"ply")]);
    let id = upload(&app, &admin, "a.tar", &archive).await;
    let store = &app.state.store;
    let cap = store
        .capture_create(flyscan_store::CaptureCreate {
            project_id: app.project_id,
            name: "handover".into(),
            kind: "static".into(),
            archive: Some(flyscan_store::UploadId(id)),
        })
        .await
        .unwrap();
    // Another server claims it and dies (the claim is never renewed).
    let Some(claimed) = store
        .capture_unpack_claim(flyscan_server::unpacker::LEASE)
        .await
        .unwrap()
    else {
        panic!("the running server took the capture between its creation and the claim");
    };
    assert_eq!(claimed.id, cap.id);
    app.state.unpack_wakeup.notify_one();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let held = admin.capture(cap.id.0).await.unwrap();
    assert_eq!(
        held.state,
        CaptureState::Unpacking,
        "the lease keeps others off"
    );
    // No job may use it before its files are there.
    let error = admin.create_job(&rectify(held.id), None).await.unwrap_err();
    let problem = as_problem(error);
    assert_eq!(problem.status, 422);
    assert!(
        problem.errors[0].message.contains("unpacked"),
        "{problem:?}"
    );
    app.clock
        .advance(flyscan_server::unpacker::LEASE + Duration::from_secs(1));
    app.state.unpack_wakeup.notify_one();
    let cap = unpacked(&admin, cap.id.0).await;
    assert_eq!(cap.state, CaptureState::Open);
    assert_eq!(cap.files.len(), 2);
}

async fn idempotency_and_etag(db: Db) {
    let Some(app) = spawn(db).await else { return };
    let admin = app.admin();
    let cap = capture(&app, &admin).await;
    let first = admin
        .create_job(&rectify(cap.id), Some("key-1"))
        .await
        .unwrap();
    let again = admin
        .create_job(&rectify(cap.id), Some("key-1"))
        .await
        .unwrap();
    assert_eq!(first.id, again.id);
    let mut different = rectify(cap.id);
    different.params = serde_json::json!({"baselines": true});
    let refused = as_problem(
        admin
            .create_job(&different, Some("key-1"))
            .await
            .unwrap_err(),
    );
    assert_eq!(refused.status, 422);
    let other = admin
        .create_job(&rectify(cap.id), Some("key-2"))
        .await
        .unwrap();
    assert_ne!(other.id, first.id);
    assert_eq!(first.captures, vec![cap.id]);
    assert_eq!(first.state, JobState::Queued);

    // ETag: unchanged → 304; after a change → the new status.
    let Conditional::Modified(job, Some(etag)) =
        admin.job_if_changed(first.id, None).await.unwrap()
    else {
        panic!("expected a status with an ETag")
    };
    assert_eq!(job.id, first.id);
    assert_eq!(
        admin.job_if_changed(first.id, Some(&etag)).await.unwrap(),
        Conditional::NotModified
    );
    admin.cancel_job(first.id).await.unwrap();
    match admin.job_if_changed(first.id, Some(&etag)).await.unwrap() {
        Conditional::Modified(job, Some(new)) => {
            assert_eq!(job.state, JobState::Cancelled);
            assert_ne!(new, etag);
        }
        other => panic!("expected a change, got {other:?}"),
    }
    // Retry, list with filters and pagination.
    assert_eq!(
        admin.retry_job(first.id).await.unwrap().state,
        JobState::Queued
    );
    let conflict = as_problem(admin.retry_job(first.id).await.unwrap_err());
    assert_eq!(conflict.status, 409);
    let page = admin
        .jobs(&JobListQuery {
            kind: Some("rectify".into()),
            limit: Some(1),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(page.jobs.len(), 1);
    let next = admin
        .jobs(&JobListQuery {
            kind: Some("rectify".into()),
            limit: Some(1),
            cursor: page.next_cursor.clone(),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(next.jobs.len(), 1);
    assert_ne!(next.jobs[0].id, page.jobs[0].id);
    let validates = admin
        .jobs(&JobListQuery {
            kind: Some("validate".into()),
            ..Default::default()
        })
        .await
        .unwrap();
    assert!(validates.jobs.iter().all(|j| j.kind == "validate"));
}

#[tokio::test]
async fn job_params_are_checked_per_kind() {
    let Some(app) = spawn(Db::Sqlite).await else {
        return;
    };
    let admin = app.admin();
    let a = capture(&app, &admin).await.id;
    let b = capture(&app, &admin).await.id;
    let refused = |kind: &str, captures: Vec<Uuid>, params: serde_json::Value| JobCreate {
        kind: kind.into(),
        captures,
        params,
    };
    for (request, path) in [
        (
            refused("rectify", vec![a, b], serde_json::json!({})),
            "captures",
        ),
        (
            refused("rectify", vec![a], serde_json::json!({"formt": "e57"})),
            "params",
        ),
        (
            refused("survey", vec![a], serde_json::json!({})),
            "captures",
        ),
        (
            refused(
                "survey",
                vec![a, b],
                serde_json::json!({"align": {"voxel": 0}}),
            ),
            "params.align.voxel",
        ),
        (refused("align", vec![a], serde_json::json!({})), "captures"),
        (
            refused(
                "align",
                vec![a],
                serde_json::json!({"jobs": [Uuid::new_v4()]}),
            ),
            "params.jobs",
        ),
        (refused("evaluate", vec![], serde_json::json!({})), "params"),
        (
            refused("calibrate", vec![], serde_json::json!({})),
            "captures",
        ),
        (refused("rectify", vec![a], serde_json::json!([1, 2])), ""),
    ] {
        let problem = as_problem(admin.create_job(&request, None).await.unwrap_err());
        assert_eq!(problem.status, 422, "{request:?}");
        assert_eq!(problem.code, "invalid_params", "{request:?}");
        assert!(!problem.retryable);
        if !path.is_empty() {
            assert!(
                problem.errors.iter().any(|e| e.path == path),
                "{request:?}: {problem:?}"
            );
        }
    }
    // A queued rectify job has no results to align or evaluate yet.
    let r = admin.create_job(&rectify(a), None).await.unwrap();
    let problem = as_problem(
        admin
            .create_job(
                &refused("evaluate", vec![], serde_json::json!({"job": r.id})),
                None,
            )
            .await
            .unwrap_err(),
    );
    assert_eq!(problem.code, "invalid_params");
    assert!(problem.errors[0].message.contains("queued"), "{problem:?}");
    // Well-formed jobs are queued with their captures in the params.
    let survey = admin
        .create_job(
            &refused(
                "survey",
                vec![a, b],
                serde_json::json!({"align": {"route": "geometric"}}),
            ),
            None,
        )
        .await
        .unwrap();
    assert_eq!(survey.captures, vec![a, b]);
    assert_eq!(survey.params["align"]["route"], "geometric");
    let calibrate = admin
        .create_job(
            &refused("calibrate", vec![a], serde_json::json!({"refine": true})),
            None,
        )
        .await
        .unwrap();
    assert_eq!(calibrate.state, JobState::Queued);
}

#[tokio::test]
async fn idempotency_and_etag_sqlite() {
    idempotency_and_etag(Db::Sqlite).await;
}

#[tokio::test]
async fn idempotency_and_etag_postgres() {
    idempotency_and_etag(Db::Postgres).await;
}

async fn events_log_and_artifacts(db: Db) {
    let Some(app) = spawn(db).await else { return };
    let admin = app.admin();
    let cap = capture(&app, &admin).await;
    let mut create = rectify(cap.id);
    create.kind = app.private_kind.clone();
    let job = admin.create_job(&create, None).await.unwrap();
    let mut events = Box::pin(admin.job_events(job.id).await.unwrap());
    let first = events.next().await.unwrap().unwrap();
    assert_eq!(first.state, JobState::Queued);

    // A fake worker moves the job on.
    let claimed = claim(&app).await;
    assert_eq!(claimed.id.0, job.id);
    let attempt = Attempt::of(&claimed);
    let running = tokio::time::timeout(Duration::from_secs(5), events.next())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert_eq!(running.state, JobState::Running);
    app.state
        .store
        .job_progress(JobProgress {
            attempt,
            stage: "track".into(),
            stage_fraction: 0.5,
            overall_fraction: 0.25,
        })
        .await
        .unwrap();
    // The worker measures each finished stage; /metrics reads it from the database.
    app.state
        .store
        .job_checkpoint_stage(JobCheckpoint {
            attempt,
            stage: "track".into(),
            checkpoint_key: format!("jobs/{}/checkpoints/track", job.id),
            duration: Duration::from_millis(1200),
        })
        .await
        .unwrap();
    app.state
        .store
        .job_log_append(attempt, &["tracking 80 frames".into(), "done".into()])
        .await
        .unwrap();
    let content = bytes(1_234_567, 5);
    app.state
        .blobs
        .put("artifacts/t/rectified.e57", content.clone().into())
        .await
        .unwrap();
    app.state
        .store
        .artifact_put(ArtifactPut {
            attempt,
            name: "report/rectified.e57".into(),
            size: content.len() as u64,
            sha256: sha256_hex(&content),
            object_key: "artifacts/t/rectified.e57".into(),
            content_type: "application/octet-stream".into(),
        })
        .await
        .unwrap();
    app.state
        .store
        .job_complete(attempt, serde_json::json!({"points": 10}))
        .await
        .unwrap();
    let mut last = running;
    let mut saw_progress = false;
    while let Some(event) = tokio::time::timeout(Duration::from_secs(5), events.next())
        .await
        .unwrap()
    {
        let event = event.unwrap();
        saw_progress |= event.stage.as_deref() == Some("track");
        last = event;
    }
    assert!(saw_progress || last.stages.iter().any(|s| s.name == "track"));
    assert_eq!(
        last.state,
        JobState::Succeeded,
        "the stream ends after the terminal state"
    );
    assert_eq!(last.result, Some(serde_json::json!({"points": 10})));

    // watch_job returns at once for a finished job.
    let watched = admin.watch_job(job.id, &|_| {}).await.unwrap();
    assert_eq!(watched.state, JobState::Succeeded);

    // The log from an offset.
    let log = admin.job_log(job.id, 1).await.unwrap();
    assert_eq!(log.lines.len(), 1);
    assert_eq!(log.lines[0].line, "done");
    assert_eq!(log.next_offset, 2);

    // Artifacts: list, whole download with verification, ranges.
    let artifacts = admin.artifacts(job.id).await.unwrap();
    assert_eq!(artifacts.len(), 1);
    assert_eq!(artifacts[0].size, 1_234_567);
    let dest = app.dir.path().join("out/rectified.e57");
    admin
        .download_artifact(job.id, &artifacts[0], &dest, &|_, _| {})
        .await
        .unwrap();
    assert_eq!(std::fs::read(&dest).unwrap(), content);
    let url = app.url(&format!(
        "/v1/jobs/{}/artifacts/report%2Frectified.e57",
        job.id
    ));
    let http = reqwest::Client::new();
    let response = http
        .get(&url)
        .bearer_auth(&app.admin_token)
        .header("range", "bytes=1000-1999")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 206);
    assert_eq!(
        response.headers()["content-range"],
        "bytes 1000-1999/1234567"
    );
    assert_eq!(
        response.bytes().await.unwrap().as_ref(),
        &content[1000..2000]
    );
    let response = http
        .get(&url)
        .bearer_auth(&app.admin_token)
        .header("range", "bytes=-7")
        .send()
        .await
        .unwrap();
    assert_eq!(
        response.bytes().await.unwrap().as_ref(),
        &content[content.len() - 7..]
    );
    let response = http
        .get(&url)
        .bearer_auth(&app.admin_token)
        .header("range", "bytes=5000000-")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 416);
    assert_eq!(response.headers()["content-range"], "bytes */1234567");
    // A partial file on disk is resumed with a Range request and verified.
    let partial = app.dir.path().join("out/resumed.e57.part");
    std::fs::write(&partial, &content[..500_000]).unwrap();
    let resumed = app.dir.path().join("out/resumed.e57");
    admin
        .download_artifact(job.id, &artifacts[0], &resumed, &|_, _| {})
        .await
        .unwrap();
    assert_eq!(std::fs::read(&resumed).unwrap(), content);
    // A corrupt partial file is caught by the checksum.
    std::fs::write(&partial, vec![0u8; 500_000]).unwrap();
    let error = admin
        .download_artifact(job.id, &artifacts[0], &resumed, &|_, _| {})
        .await
        .unwrap_err();
    assert!(matches!(error, ClientError::Checksum { .. }), "{error:?}");

    // Metrics report the queue and the upload bytes, to the operator only.
    let anonymous = reqwest::get(app.url("/metrics")).await.unwrap();
    assert_eq!(anonymous.status(), 401);
    let as_admin = reqwest::Client::new()
        .get(app.url("/metrics"))
        .bearer_auth(&app.admin_token)
        .send()
        .await
        .unwrap();
    assert_eq!(
        as_admin.status(),
        401,
        "a project token is not the operator"
    );
    let text = reqwest::Client::new()
        .get(app.url("/metrics"))
        .bearer_auth(common::OPERATOR_SECRET)
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(text.contains("flyscan_jobs{"), "{text}");
    assert!(text.contains("flyscan_queue_depth"));
    assert!(text.contains("flyscan_upload_bytes_total"));
    assert!(text.contains("# TYPE flyscan_stage_duration_seconds histogram"));
    let labels = format!("kind=\"{}\",stage=\"track\"", app.private_kind);
    for line in [
        format!("flyscan_stage_duration_seconds_bucket{{{labels},le=\"1\"}} 0"),
        format!("flyscan_stage_duration_seconds_bucket{{{labels},le=\"2.5\"}} 1"),
        format!("flyscan_stage_duration_seconds_count{{{labels}}} 1"),
        format!("flyscan_stage_duration_seconds_sum{{{labels}}} 1.2"),
    ] {
        assert!(text.lines().any(|l| l == line), "no {line:?} in\n{text}");
    }
}

#[tokio::test]
async fn events_log_and_artifacts_sqlite() {
    events_log_and_artifacts(Db::Sqlite).await;
}

#[tokio::test]
async fn events_log_and_artifacts_postgres() {
    events_log_and_artifacts(Db::Postgres).await;
}

#[tokio::test]
async fn health_and_readiness() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let health: flyscan_api::Health = reqwest::get(app.url("/healthz"))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(health.status, "ok");
    let ready = app.admin().ready().await.unwrap();
    assert_eq!(ready.checks["database"], "ok");
    assert_eq!(ready.checks["objects"], "ok");
}

#[tokio::test]
async fn projects_are_created_by_the_operator_with_an_admin_token() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let created = app.operator().create_project("survey-2027").await.unwrap();
    let client = Client::new(&app.base, &created.token.token).unwrap();
    let projects = client.projects().await.unwrap();
    assert_eq!(projects[0].name, "survey-2027");
    assert_eq!(
        as_problem(
            app.operator()
                .create_project("survey-2027")
                .await
                .unwrap_err()
        )
        .status,
        409
    );
    // No project's token creates projects or learns whether a name is taken.
    for client in [app.admin(), app.client_with(Role::Viewer).await, client] {
        for name in ["survey-2027", "x"] {
            assert_eq!(
                as_problem(client.create_project(name).await.unwrap_err()).status,
                403
            );
        }
    }
    let stranger = Client::new(&app.base, "fs_not_a_token").unwrap();
    assert_eq!(
        as_problem(stranger.create_project("y").await.unwrap_err()).status,
        401
    );
}
