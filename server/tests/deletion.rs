//! `DELETE /v1/captures/{id}` and `DELETE /v1/jobs/{id}`: admin only, within the project;
//! refused with a 409 problem (`in_use`) while a job that has not finished uses the capture or
//! the job; once deleted, the records answer 404 and the objects are gone from the store. On
//! SQLite and PostgreSQL.

#![allow(clippy::unwrap_used)]
mod common;

use std::time::Duration;

use common::{Db, TestApp, spawn};
use flyscan_api::client::ClientError;
use flyscan_store::{ArtifactPut, Attempt, JobClaim, Role};
use serde_json::json;

fn status_of<T: std::fmt::Debug>(r: Result<T, ClientError>) -> (u16, String) {
    match r {
        Err(ClientError::Problem(p)) => (p.status, p.code),
        other => panic!("expected a problem, got {other:?}"),
    }
}

async fn object_keys(app: &TestApp) -> Vec<String> {
    app.state
        .blobs
        .list("")
        .await
        .unwrap()
        .into_iter()
        .map(|o| o.key)
        .collect()
}

async fn captures_and_jobs_are_deleted_with_their_objects(db: Db) {
    let Some(app) = spawn(db).await else { return };
    let admin = app.admin();
    let uploader = app.client_with(Role::Uploader).await;
    let (_, other) = app.other_project().await;

    let (upload, capture) = common::static_capture(&admin, "to-delete").await;
    let file_key = app
        .state
        .store
        .capture_get(flyscan_store::CaptureId(capture.id), None)
        .await
        .unwrap()
        .files[0]
        .object_key
        .clone();
    assert!(object_keys(&app).await.contains(&file_key));
    let user = admin
        .create_job(
            &flyscan_api::JobCreate {
                kind: "rectify".into(),
                captures: vec![capture.id],
                params: json!({}),
            },
            None,
        )
        .await
        .unwrap();
    assert_eq!(
        status_of(admin.delete_capture(capture.id).await),
        (409, "in_use".into())
    );
    assert_eq!(status_of(uploader.delete_capture(capture.id).await).0, 403);
    assert_eq!(status_of(other.delete_capture(capture.id).await).0, 404);
    admin.cancel_job(user.id).await.unwrap();
    admin.delete_capture(capture.id).await.unwrap();
    assert_eq!(status_of(admin.capture(capture.id).await).0, 404);
    assert_eq!(status_of(admin.upload(upload).await).0, 404);
    assert!(!object_keys(&app).await.contains(&file_key));

    // A job of the app's private kind, run as a worker would, with an artifact.
    let job = admin
        .create_job(
            &flyscan_api::JobCreate {
                kind: app.private_kind.clone(),
                captures: vec![],
                params: json!({}),
            },
            None,
        )
        .await
        .unwrap();
    let claimed = app
        .state
        .store
        .job_claim(JobClaim {
            worker_id: "w".into(),
            kinds: vec![app.private_kind.clone()],
            lease: Duration::from_secs(600),
        })
        .await
        .unwrap()
        .unwrap();
    let key = format!("jobs/{}/a1/artifacts/out.txt", job.id);
    let checkpoint = format!("jobs/{}/a1/checkpoints/s", job.id);
    for k in [&key, &checkpoint] {
        app.state
            .blobs
            .put(k, bytes::Bytes::from_static(b"out"))
            .await
            .unwrap();
    }
    app.state
        .store
        .artifact_put(ArtifactPut {
            attempt: Attempt::of(&claimed),
            name: "out.txt".into(),
            size: 3,
            sha256: common::sha256_hex(b"out"),
            object_key: key.clone(),
            content_type: "text/plain".into(),
        })
        .await
        .unwrap();
    assert_eq!(
        status_of(admin.delete_job(job.id).await),
        (409, "in_use".into())
    );
    app.state
        .store
        .job_complete(Attempt::of(&claimed), json!({}))
        .await
        .unwrap();
    assert_eq!(status_of(uploader.delete_job(job.id).await).0, 403);
    assert_eq!(status_of(other.delete_job(job.id).await).0, 404);
    admin.delete_job(job.id).await.unwrap();
    assert_eq!(status_of(admin.job(job.id).await).0, 404);
    let left = object_keys(&app).await;
    assert!(
        !left
            .iter()
            .any(|k| k.starts_with(&format!("jobs/{}/", job.id))),
        "{left:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn captures_and_jobs_are_deleted_with_their_objects_sqlite() {
    captures_and_jobs_are_deleted_with_their_objects(Db::Sqlite).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn captures_and_jobs_are_deleted_with_their_objects_postgres() {
    captures_and_jobs_are_deleted_with_their_objects(Db::Postgres).await;
}
