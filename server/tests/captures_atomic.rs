//! `POST /v1/captures` with thousands of files creates the whole capture with its validation
//! job, or nothing: quickly, and also when the request times out or the client goes away
//! half-way. A job naming an unfinished capture is refused. On SQLite and PostgreSQL.

#![allow(clippy::unwrap_used)]
mod common;

use std::time::{Duration, Instant};

use common::{Db, TestApp, spawn, spawn_in, test_limits};
use flyscan_api::client::Client;
use flyscan_api::{CaptureCreate, CaptureFileRef, CaptureKind, JobCreate};
use uuid::Uuid;

/// A complete upload of `data`.
async fn upload(client: &Client, data: &[u8]) -> Uuid {
    let id = client
        .create_upload(data.len() as u64, None, None)
        .await
        .unwrap();
    client
        .upload_chunk(id, 0, bytes::Bytes::copy_from_slice(data))
        .await
        .unwrap();
    id
}

/// An aerial capture body of `frames` frames (all pointing at one frame upload: the server
/// checks each reference, which is what costs).
async fn body(client: &Client, name: &str, frames: usize) -> CaptureCreate {
    let rig = upload(client, b"{}").await;
    let scan = upload(client, b"scan").await;
    let csv = upload(client, b"frame,t\n").await;
    let frame = upload(client, b"jpeg").await;
    let mut files = vec![
        CaptureFileRef {
            path: "rig.json".into(),
            upload_id: rig,
        },
        CaptureFileRef {
            path: "scan.e57".into(),
            upload_id: scan,
        },
        CaptureFileRef {
            path: "frames.csv".into(),
            upload_id: csv,
        },
    ];
    files.extend((0..frames).map(|i| CaptureFileRef {
        path: format!("frames/{i:06}.jpg"),
        upload_id: frame,
    }));
    CaptureCreate {
        name: name.into(),
        kind: CaptureKind::Aerial,
        files,
        archive: None,
    }
}

/// Every capture of the project is whole (all its files and its validate job) and the
/// number of validate jobs equals the number of captures.
async fn all_whole(app: &TestApp, expected_files: &[(String, usize)]) -> usize {
    let admin = app.admin();
    let captures = admin.captures().await.unwrap().captures;
    for capture in &captures {
        let want = expected_files
            .iter()
            .find(|(name, _)| *name == capture.name)
            .map(|(_, n)| *n)
            .unwrap();
        assert_eq!(capture.files.len(), want, "{} is partial", capture.name);
        assert!(
            capture.validate_job.is_some(),
            "{} has no job",
            capture.name
        );
    }
    let jobs = admin
        .jobs(&flyscan_api::JobListQuery {
            kind: Some("validate".into()),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(jobs.jobs.len(), captures.len(), "a job without its capture");
    captures.len()
}

async fn three_thousand_files_are_created_whole_and_fast(db: Db) {
    let Some(app) = spawn(db).await else { return };
    let admin = app.admin();
    let request = body(&admin, "big", 3000).await;
    let started = Instant::now();
    let capture = admin.create_capture(&request).await.unwrap();
    let took = started.elapsed();
    eprintln!("3,003 files: {took:?}");
    assert!(took < Duration::from_secs(10), "took {took:?}");
    assert_eq!(capture.files.len(), 3003);
    assert!(capture.validate_job.is_some());
    assert_eq!(all_whole(&app, &[("big".into(), 3003)]).await, 1);
}

#[tokio::test]
async fn three_thousand_files_are_created_whole_and_fast_sqlite() {
    three_thousand_files_are_created_whole_and_fast(Db::Sqlite).await;
}

#[tokio::test]
async fn three_thousand_files_are_created_whole_and_fast_postgres() {
    three_thousand_files_are_created_whole_and_fast(Db::Postgres).await;
}

async fn a_timeout_or_a_client_gone_half_way_leaves_nothing(db: Db) {
    let dir = tempfile::tempdir().unwrap();
    let mut limits = test_limits(dir.path());
    limits.request_timeout = Duration::from_millis(300);
    let Some(app) = spawn_in(db, dir, limits, None).await else {
        return;
    };
    let admin = app.admin();
    let request = body(&admin, "cut", 9000).await;
    // The server's own timeout cuts some requests (408); clients that give up cut others.
    let mut names = Vec::new();
    for (i, give_up_ms) in [None, Some(5), Some(50), Some(150), Some(250)]
        .into_iter()
        .enumerate()
    {
        let mut request = request.clone();
        request.name = format!("cut-{i}");
        names.push((request.name.clone(), 9003));
        let http = reqwest::Client::new();
        let send = http
            .post(app.url("/v1/captures"))
            .bearer_auth(&app.admin_token)
            .json(&request)
            .send();
        match give_up_ms {
            None => {
                let status = send.await.unwrap().status().as_u16();
                assert!(status == 201 || status == 408, "{status}");
            }
            Some(ms) => {
                let _ = tokio::time::timeout(Duration::from_millis(ms), send).await;
            }
        }
    }
    // Whatever was cut is rolled back; whatever finished is whole.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let count = all_whole(&app, &names).await;
    eprintln!("{count} of 5 cut requests finished");
}

#[tokio::test]
async fn a_timeout_or_a_client_gone_half_way_leaves_nothing_sqlite() {
    a_timeout_or_a_client_gone_half_way_leaves_nothing(Db::Sqlite).await;
}

#[tokio::test]
async fn a_timeout_or_a_client_gone_half_way_leaves_nothing_postgres() {
    a_timeout_or_a_client_gone_half_way_leaves_nothing(Db::Postgres).await;
}

#[tokio::test]
async fn a_job_on_an_unfinished_capture_is_refused() {
    let app = spawn(Db::Sqlite).await.unwrap();
    // A capture whose files are still being added (as a store client may leave one).
    let capture = app
        .state
        .store
        .capture_create(flyscan_store::CaptureCreate {
            project_id: app.project_id,
            name: "unfinished".into(),
            kind: "static".into(),
            archive: None,
        })
        .await
        .unwrap();
    let job = JobCreate {
        kind: "rectify".into(),
        captures: vec![capture.id.0],
        params: serde_json::json!({}),
    };
    let error = app.admin().create_job(&job, None).await.unwrap_err();
    let flyscan_api::client::ClientError::Problem(problem) = error else {
        panic!("{error:?}");
    };
    assert_eq!(problem.status, 422);
    assert!(
        problem.errors[0].message.contains("unfinished"),
        "{problem:?}"
    );
}
