//! Limits, each refused with a problem document that names it: a project's storage quota and
//! the disk's free space (reserved when an upload is created, released when it is deleted or
//! expires), `Upload-Metadata` keys, the connection cap, the header-read timeout, the cap on
//! event streams per token, requests per token (with `Retry-After`), jobs queued or running
//! per project; and shutdown within its grace with event streams open. On SQLite and
//! PostgreSQL where the database takes part.

#![allow(clippy::unwrap_used)]
mod common;

use std::io::{Read as _, Write as _};
use std::time::{Duration, Instant};

use common::{Db, TestApp, spawn_in, spawn_with, test_limits};
use flyscan_api::client::{Client, ClientError};
use flyscan_api::{Problem, tus};

fn problem(error: ClientError) -> Problem {
    match error {
        ClientError::Problem(problem) => *problem,
        other => panic!("expected a problem document, got {other:?}"),
    }
}

fn limit_of(problem: &Problem) -> (&str, u64) {
    let limit = problem.limit.as_ref().expect("the problem names its limit");
    (limit.name.as_str(), limit.value)
}

async fn app_with(db: Db, change: impl FnOnce(&mut flyscan_server::Limits)) -> Option<TestApp> {
    let dir = tempfile::tempdir().unwrap();
    let mut limits = test_limits(dir.path());
    change(&mut limits);
    spawn_in(db, dir, limits, None).await
}

async fn the_project_quota_is_reserved_at_creation_and_released(db: Db) {
    let Some(app) = app_with(db, |l| l.project_quota_bytes = Some(1000)).await else {
        return;
    };
    let admin = app.admin();
    let first = admin.create_upload(600, None, None).await.unwrap();
    // Declared, not yet sent: the 600 bytes are reserved.
    let refused = problem(admin.create_upload(600, None, None).await.unwrap_err());
    assert_eq!(
        (refused.status, refused.code.as_str()),
        (413, "quota_exceeded")
    );
    assert_eq!(limit_of(&refused), ("project_quota_bytes", 1000));
    // Another project has its own quota.
    let (_, other) = app.other_project().await;
    other.create_upload(1000, None, None).await.unwrap();
    // A completed upload keeps its bytes counted.
    let small = admin.create_upload(400, None, None).await.unwrap();
    admin
        .upload_chunk(small, 0, bytes::Bytes::from(vec![7u8; 400]))
        .await
        .unwrap();
    assert_eq!(
        problem(admin.create_upload(1, None, None).await.unwrap_err()).status,
        413
    );
    // Terminating an upload releases its reservation.
    admin.delete_upload(first).await.unwrap();
    let second = admin.create_upload(600, None, None).await.unwrap();
    // So does expiry.
    app.clock
        .advance(app.state.limits.upload_expiry + Duration::from_secs(1));
    // (At least: a shared PostgreSQL database holds other tests' uploads too.)
    let expired = flyscan_server::upload_engine::expire_once(&app.state, 1000)
        .await
        .unwrap();
    assert!(
        expired >= 2,
        "the active uploads of both projects expire: {expired}"
    );
    assert!(admin.upload(second).await.is_err());
    admin.create_upload(600, None, None).await.unwrap();
}

#[tokio::test]
async fn the_project_quota_is_reserved_at_creation_and_released_sqlite() {
    the_project_quota_is_reserved_at_creation_and_released(Db::Sqlite).await;
}

#[tokio::test]
async fn the_project_quota_is_reserved_at_creation_and_released_postgres() {
    the_project_quota_is_reserved_at_creation_and_released(Db::Postgres).await;
}

async fn uploads_cannot_overcommit_the_disk(db: Db) {
    let Some(app) = app_with(db, |l| l.max_upload_bytes = u64::MAX).await else {
        return;
    };
    let free = fs4::available_space(app.dir.path()).unwrap();
    // A local upload takes twice its size at its peak: 0.4 of the free space fits once.
    let length = free / 10 * 4;
    let admin = app.admin();
    let first = admin.create_upload(length, None, None).await.unwrap();
    let refused = problem(admin.create_upload(length, None, None).await.unwrap_err());
    assert_eq!(
        (refused.status, refused.code.as_str(), refused.retryable),
        (507, "insufficient_storage", true),
        "{refused:?}"
    );
    assert_eq!(limit_of(&refused).0, "disk_free_bytes");
    // Another project shares the disk.
    let (_, other) = app.other_project().await;
    assert_eq!(
        problem(other.create_upload(length, None, None).await.unwrap_err()).status,
        507
    );
    admin.delete_upload(first).await.unwrap();
    let again = admin.create_upload(length, None, None).await.unwrap();
    // Leave no reservation behind in a shared database.
    admin.delete_upload(again).await.unwrap();
}

#[tokio::test]
async fn uploads_cannot_overcommit_the_disk_sqlite() {
    uploads_cannot_overcommit_the_disk(Db::Sqlite).await;
}

#[tokio::test]
async fn uploads_cannot_overcommit_the_disk_postgres() {
    uploads_cannot_overcommit_the_disk(Db::Postgres).await;
}

#[tokio::test]
async fn upload_metadata_limits_keys_as_well_as_values() {
    let app = app_with(Db::Sqlite, |_| {}).await.unwrap();
    let create = |metadata: String| {
        reqwest::Client::new()
            .post(app.url("/v1/uploads"))
            .bearer_auth(&app.admin_token)
            .header(tus::TUS_RESUMABLE, tus::VERSION)
            .header(tus::UPLOAD_LENGTH, "1")
            .header(tus::UPLOAD_METADATA, metadata)
            .send()
    };
    let long_key = "k".repeat(65);
    let many: Vec<(String, &str)> = (0..33).map(|i| (format!("k{i}"), "")).collect();
    let huge_keys: Vec<(String, &str)> = (0..30)
        .map(|i| (format!("{i:02}{}", "x".repeat(60)), ""))
        .collect();
    for (metadata, limit) in [
        (
            tus::encode_metadata([(long_key.as_str(), "v")]),
            "max_metadata_key_bytes",
        ),
        (
            tus::encode_metadata(many.iter().map(|(k, v)| (k.as_str(), *v))),
            "max_metadata_pairs",
        ),
    ] {
        let response = create(metadata).await.unwrap();
        assert_eq!(response.status(), 413);
        let problem: Problem = response.json().await.unwrap();
        assert_eq!(limit_of(&problem).0, limit);
    }
    // Thirty 62-byte keys with empty values are within every limit (1.8 KiB).
    let response = create(tus::encode_metadata(
        huge_keys.iter().map(|(k, v)| (k.as_str(), *v)),
    ))
    .await
    .unwrap();
    assert_eq!(response.status(), 201);
    // Keys count towards the total: 30 keys of 64 bytes with values of 600 bytes are over 16 KiB.
    let value = "v".repeat(600);
    let big: Vec<(String, &str)> = (0..30)
        .map(|i| (format!("{i:02}{}", "y".repeat(62)), value.as_str()))
        .collect();
    let response = create(tus::encode_metadata(
        big.iter().map(|(k, v)| (k.as_str(), *v)),
    ))
    .await
    .unwrap();
    assert_eq!(response.status(), 413);
    let problem: Problem = response.json().await.unwrap();
    assert_eq!(limit_of(&problem).0, "max_metadata_bytes");
}

/// Sends raw bytes on a new connection and reads what comes back until the server closes it
/// or `wait` passes.
fn raw(addr: std::net::SocketAddr, send: &[u8], wait: Duration) -> (String, Duration) {
    let started = Instant::now();
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(wait)).unwrap();
    stream.write_all(send).unwrap();
    let mut got = Vec::new();
    let mut buffer = [0u8; 4096];
    loop {
        match stream.read(&mut buffer) {
            Ok(0) | Err(_) => break,
            Ok(n) => got.extend_from_slice(&buffer[..n]),
        }
    }
    (
        String::from_utf8_lossy(&got).into_owned(),
        started.elapsed(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_half_sent_request_is_cut_off_at_the_header_timeout() {
    let app = app_with(Db::Sqlite, |l| {
        l.connections.header_read_timeout = Duration::from_secs(1);
    })
    .await
    .unwrap();
    let addr = app.running.addr;
    let (answer, took) = tokio::task::spawn_blocking(move || {
        raw(
            addr,
            b"GET /healthz HTTP/1.1\r\nHost: x\r\n",
            Duration::from_secs(10),
        )
    })
    .await
    .unwrap();
    assert!(
        took < Duration::from_secs(4),
        "held for {took:?}: {answer:?}"
    );
    assert!(!answer.contains("200 OK"), "{answer}");
    // A whole request is answered as usual.
    let (answer, _) = tokio::task::spawn_blocking(move || {
        raw(
            addr,
            b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
            Duration::from_secs(5),
        )
    })
    .await
    .unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_over_the_cap_are_refused_with_a_problem() {
    let app = app_with(Db::Sqlite, |l| l.connections.max_connections = 2)
        .await
        .unwrap();
    let addr = app.running.addr;
    let held: Vec<std::net::TcpStream> = (0..2)
        .map(|_| std::net::TcpStream::connect(addr).unwrap())
        .collect();
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (answer, _) = tokio::task::spawn_blocking(move || {
        raw(
            addr,
            b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n",
            Duration::from_secs(5),
        )
    })
    .await
    .unwrap();
    assert!(answer.starts_with("HTTP/1.1 503"), "{answer}");
    let body = &answer[answer.find("\r\n\r\n").unwrap() + 4..];
    let problem: Problem = serde_json::from_str(body).unwrap();
    assert_eq!(limit_of(&problem), ("max_connections", 2));
    assert!(problem.retryable);
    // A connection that closes frees its slot.
    drop(held);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let health = reqwest::get(app.url("/healthz")).await.unwrap();
    assert_eq!(health.status(), 200);
}

/// A running job of the app's private kind (its event stream stays open).
async fn running_job(app: &TestApp) -> uuid::Uuid {
    let job = app
        .admin()
        .create_job(
            &flyscan_api::JobCreate {
                kind: app.private_kind.clone(),
                captures: vec![],
                params: serde_json::json!({}),
            },
            None,
        )
        .await
        .unwrap();
    job.id
}

fn events(app: &TestApp, token: &str, job: uuid::Uuid) -> reqwest::RequestBuilder {
    reqwest::Client::new()
        .get(app.url(&format!("/v1/jobs/{job}/events")))
        .bearer_auth(token)
}

#[tokio::test]
async fn event_streams_per_token_are_capped() {
    let app = app_with(Db::Sqlite, |l| l.max_event_streams_per_token = 2)
        .await
        .unwrap();
    let job = running_job(&app).await;
    let first = events(&app, &app.admin_token, job).send().await.unwrap();
    let second = events(&app, &app.admin_token, job).send().await.unwrap();
    assert_eq!(
        (first.status().as_u16(), second.status().as_u16()),
        (200, 200)
    );
    let third = events(&app, &app.admin_token, job).send().await.unwrap();
    assert_eq!(third.status(), 429);
    let problem: Problem = third.json().await.unwrap();
    assert_eq!(limit_of(&problem), ("max_event_streams_per_token", 2));
    // The cap is per token: another token of the project still gets a stream.
    let viewer = app.client_with(flyscan_store::Role::Viewer).await;
    let mut stream = Box::pin(viewer.job_events(job).await.unwrap());
    let first_event = futures_util::StreamExt::next(&mut stream).await.unwrap();
    assert_eq!(first_event.unwrap().id, job);
}

async fn shutdown_ends_event_streams_within_the_grace(db: Db) {
    let dir = tempfile::tempdir().unwrap();
    let mut limits = test_limits(dir.path());
    limits.connections.shutdown_grace = Duration::from_secs(2);
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let Some(app) = spawn_with(db, dir, limits, None, None, async move {
        let _ = stopped.await;
    })
    .await
    else {
        return;
    };
    let job = running_job(&app).await;
    let client = Client::new(&app.base, &app.admin_token).unwrap();
    let mut stream = Box::pin(client.job_events(job).await.unwrap());
    assert!(futures_util::StreamExt::next(&mut stream).await.is_some());
    // A request that never finishes sending its body is held up to the grace, no longer.
    let upload = client.create_upload(1 << 20, None, None).await.unwrap();
    let body = reqwest::Body::wrap_stream(futures_util::StreamExt::chain(
        futures_util::stream::once(async {
            Ok::<_, std::io::Error>(bytes::Bytes::from_static(b"partial"))
        }),
        futures_util::stream::pending(),
    ));
    let stuck = reqwest::Client::new()
        .patch(app.url(&format!("/v1/uploads/{upload}")))
        .bearer_auth(&app.admin_token)
        .header(tus::TUS_RESUMABLE, tus::VERSION)
        .header("content-type", tus::OFFSET_OCTET_STREAM)
        .header(tus::UPLOAD_OFFSET, "0")
        .body(body)
        .send();
    let stuck = tokio::spawn(stuck);
    tokio::time::sleep(Duration::from_millis(300)).await;

    let started = Instant::now();
    stop.send(()).unwrap();
    let stream_end = tokio::time::timeout(Duration::from_secs(5), async {
        while futures_util::StreamExt::next(&mut stream).await.is_some() {}
    })
    .await;
    assert!(
        stream_end.is_ok(),
        "the event stream did not end on shutdown"
    );
    tokio::time::timeout(Duration::from_secs(6), app.running.wait())
        .await
        .expect("the server stopped within its grace")
        .unwrap();
    let took = started.elapsed();
    eprintln!("stopped in {took:?} with a stream and a stuck upload open");
    assert!(took < Duration::from_secs(4), "{took:?}");
    stuck.abort();
    // Nothing listens any more.
    assert!(reqwest::get(format!("{}/healthz", app.base)).await.is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_ends_event_streams_within_the_grace_sqlite() {
    shutdown_ends_event_streams_within_the_grace(Db::Sqlite).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_ends_event_streams_within_the_grace_postgres() {
    shutdown_ends_event_streams_within_the_grace(Db::Postgres).await;
}

#[tokio::test]
async fn requests_over_a_tokens_rate_are_refused_with_retry_after() {
    // 60 a minute: a burst of 10, then one a second.
    let app = app_with(Db::Sqlite, |l| {
        l.requests_per_minute_per_token = std::num::NonZeroU32::new(60)
    })
    .await
    .unwrap();
    let me = |token: &str| {
        reqwest::Client::new()
            .get(app.url("/v1/me"))
            .bearer_auth(token.to_owned())
            .send()
    };
    for _ in 0..10 {
        assert_eq!(me(&app.admin_token).await.unwrap().status(), 200);
    }
    let refused = me(&app.admin_token).await.unwrap();
    assert_eq!(refused.status(), 429);
    let retry_after: u64 = refused.headers()["retry-after"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!((1..=2).contains(&retry_after), "{retry_after}");
    let problem: Problem = refused.json().await.unwrap();
    assert_eq!(problem.code, "rate_limited");
    assert!(problem.retryable);
    assert_eq!(limit_of(&problem), ("requests_per_minute_per_token", 60));
    // Another token is not held back; the first passes again after Retry-After.
    let viewer = app
        .state
        .store
        .token_create(flyscan_store::TokenCreate {
            project_id: app.project_id,
            role: flyscan_store::Role::Viewer,
            label: "other".into(),
            expires_at: None,
        })
        .await
        .unwrap();
    assert_eq!(me(&viewer.secret).await.unwrap().status(), 200);
    tokio::time::sleep(Duration::from_secs(retry_after)).await;
    assert_eq!(me(&app.admin_token).await.unwrap().status(), 200);
}

async fn jobs_over_the_projects_cap_are_refused(db: Db) {
    let Some(app) = app_with(db, |l| l.max_active_jobs_per_project = Some(2)).await else {
        return;
    };
    let admin = app.admin();
    let job = flyscan_api::JobCreate {
        kind: app.private_kind.clone(),
        captures: vec![],
        params: serde_json::json!({}),
    };
    let first = admin.create_job(&job, Some("first")).await.unwrap();
    admin.create_job(&job, None).await.unwrap();
    let refused = problem(admin.create_job(&job, None).await.unwrap_err());
    assert_eq!(
        (refused.status, refused.code.as_str()),
        (429, "too_many_jobs")
    );
    assert!(refused.retryable);
    assert_eq!(limit_of(&refused), ("max_active_jobs_per_project", 2));
    // Repeating a request creates nothing, so the cap does not refuse it.
    assert_eq!(
        admin.create_job(&job, Some("first")).await.unwrap().id,
        first.id
    );
    // Another project has its own cap.
    let (_, other) = app.other_project().await;
    other.create_job(&job, None).await.unwrap();
    // A finished job frees its slot.
    admin.cancel_job(first.id).await.unwrap();
    admin.create_job(&job, None).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_over_the_projects_cap_are_refused_sqlite() {
    jobs_over_the_projects_cap_are_refused(Db::Sqlite).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_over_the_projects_cap_are_refused_postgres() {
    jobs_over_the_projects_cap_are_refused(Db::Postgres).await;
}
