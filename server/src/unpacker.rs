//! Archive captures, unpacked off the request path. `POST /v1/captures` with an archive only
//! records the capture (state `unpacking`) and wakes this task; the task, running beside every
//! server, leases one waiting capture at a time in the database (a server that dies half-way
//! hands the capture on when its lease runs out), spools the archive, checks and unpacks it
//! with [`capture_check`] (no traversal, no links, bounded count, size and compression
//! ratio), stores each file, checks the structure and queues the `validate` job, or marks the
//! capture `invalid` with the reasons. Reading a zip or tar is not the pipeline: the content
//! is still validated by a worker.

use std::collections::BTreeMap;
use std::time::Duration;

use flyscan_api::ItemProblem;
use flyscan_store::{
    Capture, CaptureFileNew, CaptureId, CaptureReady, ProjectId, StoreError, UploadState,
};

use crate::capture_check::{self, ArchiveLimits};
use crate::convert;
use crate::error::ApiError;
use crate::state::AppState;
use flyscan_api::{JobParams, ValidateParams};

/// How long a claim on a capture holds without renewal.
pub const LEASE: Duration = Duration::from_secs(300);
/// How often a server that is unpacking renews its lease.
const RENEW_EVERY: Duration = Duration::from_secs(60);
/// How often the task looks for waiting captures without being woken (captures created on
/// other servers, leases that ran out).
const POLL: Duration = Duration::from_secs(5);

/// Why unpacking stopped.
enum Failure {
    /// The archive does not form a capture: final, the capture becomes `invalid`.
    Refused(Vec<String>),
    /// Storage trouble: the lease runs out and a server tries again later.
    Transient(ApiError),
}

impl From<ApiError> for Failure {
    fn from(error: ApiError) -> Self {
        Failure::Transient(error)
    }
}

impl From<StoreError> for Failure {
    fn from(error: StoreError) -> Self {
        Failure::Transient(error.into())
    }
}

impl From<std::io::Error> for Failure {
    fn from(error: std::io::Error) -> Self {
        Failure::Transient(error.into())
    }
}

fn describe(problems: Vec<ItemProblem>) -> Vec<String> {
    problems
        .into_iter()
        .map(|p| {
            if p.path.is_empty() {
                p.message
            } else {
                format!("{}: {}", p.path, p.message)
            }
        })
        .collect()
}

/// Unpacks waiting captures until the task is dropped: woken by new archive captures, and
/// every few seconds regardless.
pub async fn unpack_loop(state: AppState) {
    loop {
        match unpack_next(&state).await {
            Ok(true) => continue,
            Ok(false) => {}
            Err(error) => {
                tracing::warn!(%error, "unpacking a capture archive failed; retried after its lease")
            }
        }
        tokio::select! {
            () = state.unpack_wakeup.notified() => {}
            () = tokio::time::sleep(POLL) => {}
        }
    }
}

/// Unpacks one waiting capture, if there is one whose lease is free; answers whether there
/// was. A storage error leaves the capture leased, to be tried again after the lease.
pub async fn unpack_next(state: &AppState) -> Result<bool, ApiError> {
    let Some(capture) = state.store.capture_unpack_claim(LEASE).await? else {
        return Ok(false);
    };
    let id = capture.id;
    let started = std::time::Instant::now();
    let renew = tokio::spawn({
        let store = state.store.clone();
        async move {
            let mut ticker = tokio::time::interval(RENEW_EVERY);
            ticker.tick().await;
            loop {
                ticker.tick().await;
                match store.capture_unpack_renew(id, LEASE).await {
                    Ok(true) => {}
                    Ok(false) => break,
                    Err(error) => {
                        tracing::warn!(%error, capture = %id, "could not renew the unpacking lease")
                    }
                }
            }
        }
    });
    let outcome = unpack(state, &capture).await;
    renew.abort();
    let problems = match outcome {
        Ok(()) => return Ok(true),
        Err(Failure::Refused(problems)) => problems,
        Err(Failure::Transient(error)) => return Err(error),
    };
    if let Err(error) = state
        .blobs
        .delete_prefix(&format!("captures/{}/files/", capture.id.0.simple()))
        .await
    {
        tracing::warn!(%error, capture = %id, "could not delete a refused archive's files");
    }
    tracing::info!(capture = %id, problems = problems.len(), "capture archive refused");
    state
        .store
        .capture_ready(CaptureReady {
            capture_id: id,
            validate_job: None,
            problems,
        })
        .await?;
    tracing::debug!(capture = %id, seconds = started.elapsed().as_secs_f64(), "unpacking ended");
    Ok(true)
}

async fn unpack(state: &AppState, capture: &Capture) -> Result<(), Failure> {
    let Some(archive_id) = capture.archive_upload else {
        return Err(Failure::Refused(vec![
            "the capture names no archive".into(),
        ]));
    };
    let upload = match state
        .store
        .upload_get(archive_id, Some(capture.project_id))
        .await
    {
        Ok(upload) if upload.state == UploadState::Completed => upload,
        Ok(_) => {
            return Err(Failure::Refused(vec![format!(
                "archive upload {archive_id} is not complete"
            )]));
        }
        Err(StoreError::NotFound { .. }) => {
            return Err(Failure::Refused(vec![format!(
                "archive upload {archive_id} is gone"
            )]));
        }
        Err(other) => return Err(other.into()),
    };
    let spool_root = state.data_dir.join("spool");
    tokio::fs::create_dir_all(&spool_root).await?;
    // The archive itself first; what it unpacks to is checked once it can be read.
    let needed = upload.length.saturating_add(state.limits.min_free_bytes);
    let available = fs4::available_space(&spool_root).unwrap_or(u64::MAX);
    if available < needed {
        return Err(Failure::Transient(ApiError::InsufficientStorage(format!(
            "the server has {available} bytes free: a {}-byte archive does not fit",
            upload.length
        ))));
    }
    let spool = tempfile::Builder::new()
        .prefix("archive-")
        .tempdir_in(&spool_root)?;
    let archive_file = spool.path().join("archive");
    state
        .blobs
        .get_to_file(&upload.object_key, &archive_file)
        .await?;
    let out = spool.path().join("files");
    let limits = ArchiveLimits {
        max_total_bytes: state.limits.max_archive_bytes,
        max_entries: state.limits.max_capture_files,
    };
    let kind = match capture_check::sniff_archive(&archive_file)? {
        Some(kind) => kind,
        None => {
            return Err(Failure::Refused(vec![
                "the archive is neither a zip nor a tar".into(),
            ]));
        }
    };
    let declared = {
        let archive_file = archive_file.clone();
        tokio::task::spawn_blocking(move || capture_check::declared(&archive_file, kind, limits))
            .await
            .map_err(|e| ApiError::Internal(format!("listing task: {e}")))?
            .map_err(|refusal| Failure::Refused(describe(refusal.problems)))?
    };
    // The unpacked files sit in the spool and, with a local object store, once more in it.
    let copies = if state.blobs.local_root().is_some() {
        2
    } else {
        1
    };
    let needed = declared
        .unpacked_bytes
        .saturating_mul(copies)
        .saturating_add(state.limits.min_free_bytes);
    let available = fs4::available_space(&spool_root).unwrap_or(u64::MAX);
    if available < needed {
        return Err(Failure::Transient(ApiError::InsufficientStorage(format!(
            "the archive unpacks to {} bytes; the server has {available} bytes free",
            declared.unpacked_bytes
        ))));
    }
    let unpacked = tokio::task::spawn_blocking(move || {
        capture_check::unpack(&archive_file, kind, &out, limits)
            .map_err(|refusal| Failure::Refused(describe(refusal.problems)))
    })
    .await
    .map_err(|e| ApiError::Internal(format!("unpacking task: {e}")))??;

    let mut sizes = BTreeMap::new();
    let mut files = Vec::with_capacity(unpacked.len());
    for file in unpacked {
        let object_key = format!("captures/{}/files/{}", capture.id.0.simple(), file.path);
        state.blobs.put_file(&object_key, &file.file).await?;
        sizes.insert(file.path.clone(), file.size);
        files.push(CaptureFileNew {
            path: file.path,
            object_key,
            size: file.size,
            sha256: file.sha256,
        });
    }
    state.store.capture_files_add(capture.id, files).await?;
    drop(spool);
    let problems = capture_check::check_structure(convert::capture_kind(&capture.kind), &sizes);
    if !problems.is_empty() {
        return Err(Failure::Refused(describe(problems)));
    }
    let validate_job = queue_validation(state, capture).await?;
    state
        .store
        .capture_ready(CaptureReady {
            capture_id: capture.id,
            validate_job,
            problems: Vec::new(),
        })
        .await?;
    tracing::info!(capture = %capture.id, files = sizes.len(), "capture archive unpacked");
    Ok(())
}

/// The `validate` job of a capture (once: the idempotency key is the capture).
pub fn validation_job(project_id: ProjectId, capture_id: CaptureId) -> flyscan_store::JobCreate {
    let params = JobParams::Validate(ValidateParams {
        captures: vec![capture_id.0],
        capture_id: None,
    });
    let mut create = flyscan_store::JobCreate::typed(project_id, &params);
    create.idempotency_key = Some(format!("validate:{capture_id}"));
    create
}

/// Queues the `validate` job of a capture whose files are all there.
pub async fn queue_validation(
    state: &AppState,
    capture: &Capture,
) -> Result<Option<flyscan_store::JobId>, StoreError> {
    let create = validation_job(capture.project_id, capture.id);
    Ok(Some(state.store.job_create(create).await?.job.id))
}
