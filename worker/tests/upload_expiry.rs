//! Upload expiry by the worker's maintenance removes everything of an upload: the multipart
//! parts, the data and the tails a PATCH cut short left (`tail-*`), on SQLite and PostgreSQL
//! over a local object store.
#![allow(clippy::unwrap_used)]

use bytes::Bytes;
use flyscan_store::testkit::{BlobBackend, DbBackend, test_blob, test_db};
use flyscan_store::*;
use flyscan_worker::*;
use std::collections::BTreeMap;
use std::time::Duration;

async fn expiry_removes_tails_too(backend: DbBackend) {
    let Some(db) = test_db(backend, "expiry_removes_tails_too").await else {
        return;
    };
    let Some(blob) = test_blob(BlobBackend::Local, "expiry_removes_tails_too") else {
        return;
    };
    let blob = &blob.blob;
    let project = db.store.project_create("p").await.unwrap();
    // The server's layout: `<prefix>/data`, and tails at the offsets PATCHes ended at.
    let key = "uploads/0123abcd/data";
    let multipart = blob.multipart_create(key).await.unwrap();
    blob.multipart_put_part(key, &multipart, 1, 0, Bytes::from_static(b"part"))
        .await
        .unwrap();
    for offset in [0, 4, 9] {
        blob.put(
            &format!("uploads/0123abcd/tail-{offset}"),
            Bytes::from_static(b"tail"),
        )
        .await
        .unwrap();
    }
    // Another upload whose prefix starts the same stays.
    blob.put("uploads/0123abcdef/tail-0", Bytes::from_static(b"keep"))
        .await
        .unwrap();
    db.store
        .upload_create(UploadCreate {
            project_id: project.id,
            length: 100,
            metadata: BTreeMap::new(),
            object_key: key.into(),
            multipart_id: Some(multipart),
            capture_id: None,
            file_path: None,
            expires_at: db.clock.now() + chrono::Duration::minutes(10),
        })
        .await
        .unwrap();
    let maintenance =
        Maintenance::new(db.store.clone(), blob.clone(), MaintenanceConfig::default());
    db.clock.advance(Duration::from_secs(11 * 60));
    let counts = maintenance.expire_uploads_once().await.unwrap();
    assert_eq!((counts.expired, counts.delete_errors), (1, 0));
    let left: Vec<String> = blob
        .list("")
        .await
        .unwrap()
        .into_iter()
        .map(|o| o.key)
        .collect();
    assert_eq!(left, ["uploads/0123abcdef/tail-0"]);
}

#[tokio::test]
async fn expiry_removes_tails_too_sqlite() {
    expiry_removes_tails_too(DbBackend::Sqlite).await;
}

#[tokio::test]
async fn expiry_removes_tails_too_postgres() {
    expiry_removes_tails_too(DbBackend::Postgres).await;
}
