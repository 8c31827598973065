//! The retention policy applied by `Maintenance::run_once`, by the store's clock: a finished
//! job's per-attempt objects other than its artifacts go after their age, completed uploads
//! no capture uses go, and with a job age set the whole job goes, artifacts included; the
//! objects are really removed. On SQLite and PostgreSQL, over a local folder and S3 (moto).
#![allow(clippy::unwrap_used)]

mod common;

use bytes::Bytes;
use flyscan_store::testkit::{BlobBackend, test_blob, test_db};
use flyscan_store::*;
use flyscan_worker::*;
use serde_json::json;
use std::time::Duration;

macro_rules! matrix {
    ($($name:ident: $db:ident, $blob:ident;)*) => {$(
        #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
        async fn $name() {
            retention_removes_what_has_aged(DbBackend::$db, BlobBackend::$blob, stringify!($name)).await;
        }
    )*};
}

use flyscan_store::testkit::DbBackend;

matrix! {
    sqlite_local: Sqlite, Local;
    postgres_local: Postgres, Local;
    sqlite_s3: Sqlite, S3;
    postgres_s3: Postgres, S3;
}

const HOUR: Duration = Duration::from_secs(3600);

async fn retention_removes_what_has_aged(db: DbBackend, blob: BlobBackend, name: &str) {
    let Some(db) = test_db(db, name).await else {
        return;
    };
    let Some(blob) = test_blob(blob, name) else {
        return;
    };
    let (store, blob) = (db.store.clone(), blob.blob.clone());
    let project = store.project_create("p").await.unwrap();

    // A job that checkpointed a stage, published one artifact and left a stray object.
    let job = store
        .job_create(JobCreate::new(project.id, "ret", json!({})))
        .await
        .unwrap()
        .job;
    let claimed = store
        .job_claim(JobClaim {
            worker_id: "w".into(),
            kinds: vec!["ret".into()],
            lease: Duration::from_secs(60),
        })
        .await
        .unwrap()
        .unwrap();
    let attempt = Attempt::of(&claimed);
    let checkpoint = checkpoint_key(&claimed, "s");
    let artifact = artifact_key(&claimed, "out.txt");
    let stray = artifact_key(&claimed, "half-written.tmp");
    for key in [&checkpoint, &artifact, &stray] {
        blob.put(key, Bytes::from_static(b"abc")).await.unwrap();
    }
    store
        .job_checkpoint_stage(JobCheckpoint {
            attempt,
            stage: "s".into(),
            checkpoint_key: checkpoint.clone(),
            duration: Duration::from_millis(1),
        })
        .await
        .unwrap();
    store
        .artifact_put(ArtifactPut {
            attempt,
            name: "out.txt".into(),
            size: 3,
            sha256: "ab".repeat(32),
            object_key: artifact.clone(),
            content_type: "text/plain".into(),
        })
        .await
        .unwrap();
    store.job_complete(attempt, json!({})).await.unwrap();

    // A completed upload no capture uses, its data and a tail under its prefix.
    let upload_key = "uploads/u1/data".to_string();
    blob.put(&upload_key, Bytes::from_static(b"abc"))
        .await
        .unwrap();
    blob.put("uploads/u1/tail-0", Bytes::from_static(b"a"))
        .await
        .unwrap();
    let upload = common::completed_upload(&store, project.id, &upload_key, None).await;

    let maintenance = Maintenance::new(
        store.clone(),
        blob.clone(),
        MaintenanceConfig {
            retention: Retention {
                attempt_objects: Some(HOUR),
                completed_uploads: Some(HOUR),
                jobs: Some(48 * HOUR),
                ..Retention::default()
            },
            ..MaintenanceConfig::default()
        },
    );
    let all = common::keys(&blob).await;
    assert_eq!(all.len(), 5, "{all:?}");
    // Young: nothing goes.
    let counts = maintenance.run_once().await.unwrap();
    assert_eq!(counts.retention, RetentionCounts::default());
    assert_eq!(common::keys(&blob).await, all);

    db.clock.advance(2 * HOUR);
    let counts = maintenance.run_once().await.unwrap();
    assert_eq!(
        counts.retention,
        RetentionCounts {
            jobs_swept: 1,
            objects_swept: 2,
            uploads_removed: 1,
            jobs_deleted: 0,
            delete_errors: 0,
        }
    );
    assert_eq!(common::keys(&blob).await, vec![artifact.clone()]);
    assert!(store.upload_get(upload.id, None).await.is_err());
    let swept = store.job_get(job.id, None).await.unwrap();
    assert_eq!(swept.state, JobState::Succeeded);
    assert!(swept.stages.iter().all(|s| s.checkpoint_key.is_none()));
    assert_eq!(store.artifact_list(job.id).await.unwrap().len(), 1);
    // Nothing more to do until the job itself is old.
    assert_eq!(
        maintenance.run_once().await.unwrap().retention,
        RetentionCounts::default()
    );

    db.clock.advance(48 * HOUR);
    let counts = maintenance.run_once().await.unwrap();
    assert_eq!(counts.retention.jobs_deleted, 1, "{counts:?}");
    assert!(common::keys(&blob).await.is_empty());
    assert!(matches!(
        store.job_get(job.id, None).await,
        Err(StoreError::NotFound { .. })
    ));
}
