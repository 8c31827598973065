//! Deleting the objects of records the database has forgotten (a deleted capture or job, an
//! expired upload, a swept job): the one place that knows which keys belong to what. Deletes
//! are idempotent, so a pass that fails halfway is simply run again.

use crate::blob::{BlobStore, upload_prefix};
use crate::error::Result;
use crate::types::{CaptureDeleted, JobId, SweptJob, Upload, UploadState};

/// The folder of every object a job's attempts wrote (`jobs/<id>/a<n>/...`: checkpoints,
/// staged outputs, artifacts).
pub fn job_prefix(id: JobId) -> String {
    format!("jobs/{id}/")
}

/// Deletes an upload's bytes: its multipart upload (while active), its data and every tail
/// of a PATCH cut short (`tail-*`, under the same prefix); a key of another layout is deleted
/// alone.
pub async fn purge_upload(blob: &BlobStore, upload: &Upload) -> Result<()> {
    if let (Some(id), UploadState::Active) = (&upload.multipart_id, upload.state) {
        blob.multipart_abort(&upload.object_key, id).await?;
    }
    match upload_prefix(&upload.object_key) {
        Some(prefix) => blob.delete_prefix(prefix).await.map(|_| ()),
        None => blob.delete(&upload.object_key).await,
    }
}

/// Deletes every object of a job; answers how many there were.
pub async fn purge_job(blob: &BlobStore, id: JobId) -> Result<usize> {
    blob.delete_prefix(&job_prefix(id)).await
}

/// Deletes what a deleted capture left: its files, its uploads' bytes, its validation job's
/// objects.
pub async fn purge_capture(blob: &BlobStore, deleted: &CaptureDeleted) -> Result<()> {
    for key in &deleted.object_keys {
        blob.delete(key).await?;
    }
    for upload in &deleted.uploads {
        purge_upload(blob, upload).await?;
    }
    for job in &deleted.jobs {
        purge_job(blob, *job).await?;
    }
    Ok(())
}

/// Deletes a swept job's objects other than its artifacts' (checkpoints, staged outputs of
/// earlier attempts, anything a stale attempt left); answers how many went.
pub async fn sweep_job(blob: &BlobStore, swept: &SweptJob) -> Result<usize> {
    let mut deleted = 0;
    for object in blob.list(&job_prefix(swept.job_id)).await? {
        if !swept.keep.contains(&object.key) {
            blob.delete(&object.key).await?;
            deleted += 1;
        }
    }
    Ok(deleted)
}
