//! Deleting the objects of records the database has forgotten (a deleted capture or job, an
//! expired upload, a swept job): the one place that knows which keys belong to what. The
//! transaction that forgets a record also writes its [`DeleteTarget`]s to `object_deletes`;
//! [`purge`] deletes them and forgets the rows that went, and records each failure, so the
//! maintenance ([`crate::Store::object_deletes_due`]) tries it again later. Deletes are
//! idempotent, so a pass that fails halfway is simply run again.

use crate::Store;
use crate::blob::{BlobStore, upload_prefix};
use crate::error::Result;
use crate::types::{CaptureDeleted, DeleteTarget, JobId, SweptJob, Upload, UploadState};

/// The folder of every object a job's attempts wrote (`jobs/<id>/a<n>/...`: checkpoints,
/// staged outputs, artifacts).
pub fn job_prefix(id: JobId) -> String {
    format!("jobs/{id}/")
}

/// An upload's bytes: its multipart upload (while active), its data and every tail of a
/// PATCH cut short (`tail-*`, under the same prefix); a key of another layout alone.
pub fn upload_targets(upload: &Upload) -> Vec<DeleteTarget> {
    let mut targets = Vec::new();
    if let (Some(id), UploadState::Active) = (&upload.multipart_id, upload.state) {
        targets.push(DeleteTarget::Multipart {
            key: upload.object_key.clone(),
            upload_id: id.clone(),
        });
    }
    targets.push(match upload_prefix(&upload.object_key) {
        Some(prefix) => DeleteTarget::Prefix(prefix.to_string()),
        None => DeleteTarget::Object(upload.object_key.clone()),
    });
    targets
}

/// Every object of a job.
pub fn job_targets(id: JobId) -> Vec<DeleteTarget> {
    vec![DeleteTarget::Prefix(job_prefix(id))]
}

/// What a deleted capture left: its files, its uploads' bytes, its validation job's objects.
pub fn capture_targets(deleted: &CaptureDeleted) -> Vec<DeleteTarget> {
    let mut targets: Vec<DeleteTarget> = deleted
        .object_keys
        .iter()
        .cloned()
        .map(DeleteTarget::Object)
        .collect();
    targets.extend(deleted.uploads.iter().flat_map(upload_targets));
    targets.extend(deleted.jobs.iter().flat_map(|id| job_targets(*id)));
    targets
}

/// Deletes what one target names; answers how many objects went (an abort counts none).
pub async fn delete_target(blob: &BlobStore, target: &DeleteTarget) -> Result<usize> {
    match target {
        DeleteTarget::Object(key) => blob.delete(key).await.map(|()| 1),
        DeleteTarget::Prefix(prefix) => blob.delete_prefix(prefix).await,
        DeleteTarget::Multipart { key, upload_id } => {
            blob.multipart_abort(key, upload_id).await.map(|()| 0)
        }
    }
}

/// What a [`purge`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PurgeReport {
    /// Objects deleted.
    pub deleted: usize,
    /// Targets whose delete failed (recorded for a retry), with the error.
    pub failed: Vec<(DeleteTarget, String)>,
}

/// Deletes `targets`, forgets the recorded deletes that succeeded and records the failures
/// (each is logged; a failure to record one leaves its row as the forgetting transaction
/// wrote it, due after the grace).
pub async fn purge(store: &dyn Store, blob: &BlobStore, targets: &[DeleteTarget]) -> PurgeReport {
    let mut report = PurgeReport::default();
    let mut done = Vec::new();
    for target in targets {
        match delete_target(blob, target).await {
            Ok(n) => {
                report.deleted += n;
                done.push(target.clone());
            }
            Err(e) => {
                let error = e.to_string();
                tracing::warn!(%target, %error, "could not delete; will try again");
                if let Err(e) = store.object_delete_failed(target, &error).await {
                    tracing::warn!(%target, error = %e, "could not record a failed delete");
                }
                report.failed.push((target.clone(), error));
            }
        }
    }
    if let Err(e) = store.object_deletes_done(&done).await {
        // The rows stay; the maintenance deletes again (harmless) and then forgets them.
        tracing::warn!(error = %e, "could not forget finished deletes");
    }
    report
}

/// Deletes a swept job's objects other than its artifacts' (checkpoints, staged outputs of
/// earlier attempts, anything a stale attempt left); answers how many went. What a failure
/// leaves stays under the job's prefix, which goes when the job is deleted.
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
