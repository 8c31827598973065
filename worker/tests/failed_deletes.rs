//! Objects whose records are gone but whose delete failed (or never ran: the process died
//! first) are recorded and retried by `Maintenance::run_once` until they go: with an object
//! store whose deletes fail on demand, on SQLite and PostgreSQL.
#![allow(clippy::unwrap_used)]

mod common;

use bytes::Bytes;
use flyscan_store::testkit::{BlobBackend, DbBackend, test_blob, test_db};
use flyscan_store::*;
use flyscan_worker::*;
use serde_json::json;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqlite() {
    failed_deletes_are_retried_until_the_objects_go(DbBackend::Sqlite, "failed_deletes_sqlite")
        .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres() {
    failed_deletes_are_retried_until_the_objects_go(DbBackend::Postgres, "failed_deletes_postgres")
        .await;
}

const HOUR: Duration = Duration::from_secs(3600);

/// A finished job of kind `kind` with one artifact object.
async fn finished_job(store: &Arc<dyn Store>, blob: &BlobStore, p: ProjectId, kind: &str) -> Job {
    store
        .job_create(JobCreate::new(p, kind, json!({})))
        .await
        .unwrap();
    let claimed = store
        .job_claim(JobClaim {
            worker_id: "w".into(),
            kinds: vec![kind.into()],
            lease: Duration::from_secs(60),
        })
        .await
        .unwrap()
        .unwrap();
    let key = artifact_key(&claimed, "out.txt");
    blob.put(&key, Bytes::from_static(b"abc")).await.unwrap();
    store
        .artifact_put(ArtifactPut {
            attempt: Attempt::of(&claimed),
            name: "out.txt".into(),
            size: 3,
            sha256: "ab".repeat(32),
            object_key: key,
            content_type: "text/plain".into(),
        })
        .await
        .unwrap();
    store
        .job_complete(Attempt::of(&claimed), json!({}))
        .await
        .unwrap()
}

async fn failed_deletes_are_retried_until_the_objects_go(backend: DbBackend, name: &str) {
    let Some(db) = test_db(backend, name).await else {
        return;
    };
    let Some(local) = test_blob(BlobBackend::Local, name) else {
        return;
    };
    let store = db.store.clone();
    let failing = Arc::new(AtomicBool::new(true));
    let blob = local.blob.with_failing_deletes(failing.clone());
    let p = store.project_create("p").await.unwrap().id;

    // A capture of one uploaded file.
    let capture = store
        .capture_create(CaptureCreate {
            project_id: p,
            name: "c".into(),
            kind: "aerial".into(),
            archive: None,
        })
        .await
        .unwrap();
    let key = "uploads/u1/data".to_string();
    blob.put(&key, Bytes::from_static(b"abc")).await.unwrap();
    common::completed_upload(&store, p, &key, Some(capture.id)).await;
    store
        .capture_file_add(CaptureFileAdd {
            capture_id: capture.id,
            path: "scan.e57".into(),
            object_key: key.clone(),
            size: 3,
            sha256: "ab".repeat(32),
        })
        .await
        .unwrap();
    // Two finished jobs: one deleted by the retention, one by a process that dies before it
    // deletes the objects.
    let aged = finished_job(&store, &blob, p, "aged").await;
    let orphaned = finished_job(&store, &blob, p, "orphaned").await;
    let before = common::keys(&blob).await;
    assert_eq!(before.len(), 3, "{before:?}");

    // The capture's delete fails: the record is gone, the failure recorded.
    let deleted = store.capture_delete(capture.id, Some(p)).await.unwrap();
    let report = purge::purge(store.as_ref(), &blob, &purge::capture_targets(&deleted)).await;
    assert_eq!(report.deleted, 0);
    assert!(!report.failed.is_empty(), "{report:?}");
    let pending = store.object_deletes_pending(100).await.unwrap();
    assert!(
        pending.iter().any(|d| d.attempts == 1
            && d.last_error
                .as_deref()
                .is_some_and(|e| e.contains("injected"))),
        "{pending:?}"
    );
    // The dying process: the job's record goes, its delete never runs.
    assert_eq!(
        store.job_delete(orphaned.id, Some(p)).await.unwrap(),
        vec![orphaned.id]
    );
    assert_eq!(common::keys(&blob).await, before);

    let maintenance = Maintenance::new(
        store.clone(),
        blob.clone(),
        MaintenanceConfig {
            retention: Retention {
                jobs: Some(HOUR),
                attempt_objects: None,
                completed_uploads: None,
                ..Retention::default()
            },
            ..MaintenanceConfig::default()
        },
    );
    // Nothing is due yet: the failures wait their retry delay, the orphan the grace.
    let counts = maintenance.run_once().await.unwrap();
    assert_eq!(counts.deletes, DeleteRetryCounts::default());

    // Later, still failing: the retention deletes the aged job and fails to delete its
    // objects; every recorded delete is tried and fails again; nothing is lost.
    db.clock.advance(2 * HOUR);
    let counts = maintenance.run_once().await.unwrap();
    assert_eq!(counts.retention.jobs_deleted, 1, "{counts:?}");
    assert_eq!(counts.retention.delete_errors, 1, "{counts:?}");
    assert!(counts.deletes.tried >= 2, "{counts:?}");
    assert_eq!(counts.deletes.done, 0, "{counts:?}");
    assert!(matches!(
        store.job_get(aged.id, None).await,
        Err(StoreError::NotFound { .. })
    ));
    assert_eq!(common::keys(&blob).await, before);
    let pending = store.object_deletes_pending(100).await.unwrap();
    let targets: Vec<_> = pending.iter().map(|d| d.target.clone()).collect();
    for expected in [
        DeleteTarget::Object(key.clone()),
        DeleteTarget::Prefix("uploads/u1".into()),
        DeleteTarget::Prefix(purge::job_prefix(aged.id)),
        DeleteTarget::Prefix(purge::job_prefix(orphaned.id)),
    ] {
        assert!(
            targets.contains(&expected),
            "{expected:?} not in {targets:?}"
        );
    }

    // The store recovers: the next passes delete everything and forget the rows.
    failing.store(false, Ordering::SeqCst);
    db.clock.advance(2 * HOUR);
    let counts = maintenance.run_once().await.unwrap();
    assert_eq!(counts.deletes.tried, pending.len() as u64, "{counts:?}");
    assert_eq!(counts.deletes.done, counts.deletes.tried, "{counts:?}");
    assert!(
        common::keys(&blob).await.is_empty(),
        "{:?}",
        common::keys(&blob).await
    );
    assert!(store.object_deletes_pending(100).await.unwrap().is_empty());
    // And nothing is left to do.
    db.clock.advance(2 * HOUR);
    assert_eq!(
        maintenance.run_once().await.unwrap().deletes,
        DeleteRetryCounts::default()
    );
}
