//! Fixtures shared by the worker's maintenance tests (retention, failed deletes).

use flyscan_store::*;
use std::collections::BTreeMap;
use std::sync::Arc;

/// Every object key in `blob`.
pub async fn keys(blob: &BlobStore) -> Vec<String> {
    blob.list("")
        .await
        .unwrap()
        .into_iter()
        .map(|o| o.key)
        .collect()
}

/// A completed 3-byte upload whose data is `object_key` (the object itself is the caller's).
pub async fn completed_upload(
    store: &Arc<dyn Store>,
    project_id: ProjectId,
    object_key: &str,
    capture_id: Option<CaptureId>,
) -> Upload {
    let upload = store
        .upload_create(UploadCreate {
            project_id,
            length: 3,
            metadata: BTreeMap::new(),
            object_key: object_key.to_string(),
            multipart_id: None,
            capture_id,
            file_path: None,
            expires_at: store.now() + chrono::Duration::hours(24),
        })
        .await
        .unwrap();
    store
        .upload_append_progress(UploadAppend {
            id: upload.id,
            expected_offset: 0,
            new_offset: 3,
            part: None,
            checksum_state: None,
            expires_at: store.now() + chrono::Duration::hours(24),
        })
        .await
        .unwrap();
    store
        .upload_complete(UploadComplete {
            id: upload.id,
            sha256: "ab".repeat(32),
        })
        .await
        .unwrap();
    upload
}
