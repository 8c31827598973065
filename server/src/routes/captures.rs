//! `/v1/captures`: a set of complete uploads (one per file, or one .zip/.tar unpacked here)
//! forming one capture folder. The server checks the structure and archive safety; the
//! content is validated by a `validate` job that a worker runs (the server never runs the
//! pipeline).

use std::collections::BTreeMap;

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use flyscan_api::{Capture, CaptureCreate, CaptureList, ItemProblem, Problem, Role};
use flyscan_store::{CaptureFileAdd, CaptureId, StoreError, Upload, UploadId, UploadState};
use serde::Deserialize;
use utoipa::IntoParams;
use utoipa_axum::{router::OpenApiRouter, routes};
use uuid::Uuid;

use crate::auth::Caller;
use crate::capture_check::{self, ArchiveLimits};
use crate::convert::{self, CAPTURES_PARAM};
use crate::error::{ApiError, ApiResult};
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_capture, list_captures))
        .routes(routes!(get_capture))
}

/// A file going into a new capture.
struct Entry {
    path: String,
    object_key: String,
    size: u64,
    sha256: String,
}

/// Creates a capture from complete uploads and queues its `validate` job. Problems with the
/// structure (missing files, unsafe archive entries) are a 422 listing them per file.
#[utoipa::path(post, path = "/v1/captures", tag = "captures", request_body = CaptureCreate,
    responses(
        (status = 201, body = Capture, description = "Created"),
        (status = 403, body = Problem, content_type = "application/problem+json", description = "The role does not allow this"),
        (status = 422, body = Problem, content_type = "application/problem+json", description = "Structure problems, per file in `errors`"),
    ))]
pub async fn create_capture(
    State(state): State<AppState>,
    caller: Caller,
    Json(body): Json<CaptureCreate>,
) -> ApiResult<(StatusCode, Json<Capture>)> {
    caller.require(Role::Uploader)?;
    let name = body.name.trim().to_owned();
    if name.is_empty() || name.chars().count() > 200 || name.chars().any(char::is_control) {
        return Err(ApiError::invalid(
            "a capture name has 1–200 printable characters",
        ));
    }
    let capture_id_hint = Uuid::new_v4().simple().to_string();
    let (entries, from_archive_upload) = match (&body.archive, body.files.is_empty()) {
        (Some(_), false) => {
            return Err(ApiError::invalid(
                "send either files or an archive, not both",
            ));
        }
        (None, true) => return Err(ApiError::invalid("a capture needs files or an archive")),
        (None, false) => (from_files(&state, &caller, &body).await?, false),
        (Some(archive), true) => (
            from_archive(&state, &caller, *archive, &capture_id_hint).await?,
            true,
        ),
    };
    let sizes: BTreeMap<String, u64> = entries.iter().map(|e| (e.path.clone(), e.size)).collect();
    let problems = capture_check::check_structure(body.kind, &sizes);
    if !problems.is_empty() {
        if from_archive_upload {
            let _ = state
                .blobs
                .delete_prefix(&format!("captures/{capture_id_hint}"))
                .await;
        }
        return Err(ApiError::Invalid {
            detail: "the files do not form a capture".into(),
            errors: problems,
        });
    }
    let capture = state
        .store
        .capture_create(flyscan_store::CaptureCreate {
            project_id: caller.project_id,
            name,
            kind: body.kind.as_str().to_owned(),
        })
        .await?;
    for entry in entries {
        state
            .store
            .capture_file_add(CaptureFileAdd {
                capture_id: capture.id,
                path: entry.path,
                object_key: entry.object_key,
                size: entry.size,
                sha256: entry.sha256,
            })
            .await?;
    }
    let validate_job = if state.job_kinds.contains("validate") {
        let params = serde_json::json!({ CAPTURES_PARAM: [capture.id.to_string()] });
        let mut create = flyscan_store::JobCreate::new(caller.project_id, "validate", params);
        create.idempotency_key = Some(format!("validate:{}", capture.id));
        Some(state.store.job_create(create).await?.job.id.0)
    } else {
        None
    };
    let capture = state.store.capture_get(capture.id, caller.scope()).await?;
    tracing::info!(capture = %capture.id, files = capture.files.len(), "capture created");
    Ok((
        StatusCode::CREATED,
        Json(convert::capture(capture, validate_job)),
    ))
}

/// Collects the uploads named by `files`: each complete and of the caller's project.
async fn from_files(
    state: &AppState,
    caller: &Caller,
    body: &CaptureCreate,
) -> ApiResult<Vec<Entry>> {
    if body.files.len() > state.limits.max_capture_files {
        return Err(ApiError::invalid(format!(
            "a capture has at most {} files",
            state.limits.max_capture_files
        )));
    }
    let mut problems = Vec::new();
    let mut entries = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    for file in &body.files {
        let path = match capture_check::check_path(&file.path) {
            Ok(path) => path,
            Err(message) => {
                problems.push(ItemProblem {
                    path: file.path.clone(),
                    message,
                });
                continue;
            }
        };
        if !seen.insert(path.clone()) {
            problems.push(ItemProblem {
                path,
                message: "named twice".into(),
            });
            continue;
        }
        match complete_upload(state, caller, file.upload_id).await {
            Ok(upload) => entries.push(Entry {
                path,
                object_key: upload.object_key,
                size: upload.length,
                sha256: upload.sha256.unwrap_or_default(),
            }),
            Err(message) => problems.push(ItemProblem { path, message }),
        }
    }
    if !problems.is_empty() {
        return Err(ApiError::Invalid {
            detail: "some files cannot be used".into(),
            errors: problems,
        });
    }
    Ok(entries)
}

async fn complete_upload(state: &AppState, caller: &Caller, id: Uuid) -> Result<Upload, String> {
    match state.store.upload_get(UploadId(id), caller.scope()).await {
        Ok(upload) if upload.state == UploadState::Completed => Ok(upload),
        Ok(upload) => Err(format!(
            "upload {id} is not complete ({} of {} bytes)",
            upload.offset, upload.length
        )),
        Err(StoreError::NotFound { .. }) => Err(format!("no upload {id} in this project")),
        Err(other) => {
            tracing::error!(%other, "reading an upload failed");
            Err("the upload could not be read; try again".into())
        }
    }
}

/// Spools an archive upload to the data folder, checks and unpacks it, and stores each file
/// under `captures/<hint>/files/`.
async fn from_archive(
    state: &AppState,
    caller: &Caller,
    archive: Uuid,
    hint: &str,
) -> ApiResult<Vec<Entry>> {
    let upload = complete_upload(state, caller, archive)
        .await
        .map_err(|message| ApiError::Invalid {
            detail: "the archive cannot be used".into(),
            errors: vec![ItemProblem {
                path: "archive".into(),
                message,
            }],
        })?;
    let spool_root = state.data_dir.join("spool");
    tokio::fs::create_dir_all(&spool_root).await?;
    let available = fs4::available_space(&spool_root).unwrap_or(u64::MAX);
    let needed = upload
        .length
        .saturating_mul(2)
        .saturating_add(state.limits.min_free_bytes);
    if available < needed {
        return Err(ApiError::InsufficientStorage(
            "not enough free space on the server to unpack the archive".into(),
        ));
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
    let unpacked = tokio::task::spawn_blocking(move || {
        let kind = capture_check::sniff_archive(&archive_file)
            .map_err(|e| ApiError::Internal(format!("reading the spooled archive: {e}")))?
            .ok_or_else(|| ApiError::Invalid {
                detail: "the archive is neither a zip nor a tar".into(),
                errors: Vec::new(),
            })?;
        capture_check::unpack(&archive_file, kind, &out, limits).map_err(|refusal| {
            ApiError::Invalid {
                detail: "the archive is not a safe capture archive".into(),
                errors: refusal.problems,
            }
        })
    })
    .await
    .map_err(|e| ApiError::Internal(format!("unpacking task: {e}")))??;
    let mut entries = Vec::with_capacity(unpacked.len());
    for file in unpacked {
        let object_key = format!("captures/{hint}/files/{}", file.path);
        state.blobs.put_file(&object_key, &file.file).await?;
        entries.push(Entry {
            path: file.path,
            object_key,
            size: file.size,
            sha256: file.sha256,
        });
    }
    drop(spool);
    Ok(entries)
}

/// Query of `GET /v1/captures`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct CaptureListQuery {
    /// Page size, 1–200 (default 50).
    pub limit: Option<u32>,
    /// The `next_cursor` of the previous page.
    pub cursor: Option<String>,
}

/// Captures of the project, newest first.
#[utoipa::path(get, path = "/v1/captures", tag = "captures", params(CaptureListQuery),
    responses((status = 200, body = CaptureList, description = "OK"), (status = 400, body = Problem, content_type = "application/problem+json", description = "Bad request")))]
pub async fn list_captures(
    State(state): State<AppState>,
    caller: Caller,
    Query(query): Query<CaptureListQuery>,
) -> ApiResult<Json<CaptureList>> {
    let after = match &query.cursor {
        None => None,
        Some(cursor) => Some(cursor.parse::<CaptureId>().map_err(|_| {
            ApiError::bad_request("bad_cursor", "cursor is not one this server gave")
        })?),
    };
    let page = state
        .store
        .capture_list(flyscan_store::CaptureList {
            project_id: caller.project_id,
            limit: query.limit.unwrap_or(50).clamp(1, 200),
            after,
        })
        .await?;
    Ok(Json(CaptureList {
        captures: page
            .items
            .into_iter()
            .map(|c| convert::capture(c, None))
            .collect(),
        next_cursor: page.next.map(|id| id.to_string()),
    }))
}

/// One capture with its files and validation state.
#[utoipa::path(get, path = "/v1/captures/{id}", tag = "captures", params(("id" = Uuid, Path)),
    responses((status = 200, body = Capture, description = "OK"), (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project")))]
pub async fn get_capture(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<Json<Capture>> {
    let capture = state
        .store
        .capture_get(CaptureId(id), caller.scope())
        .await?;
    Ok(Json(convert::capture(capture, None)))
}
