//! `/v1/captures`: a set of complete uploads (one per file, or one .zip/.tar) forming one
//! capture folder. The server checks the structure; an archive is unpacked after the request,
//! by the [`crate::unpacker`] (the capture is `unpacking` until then); the content is
//! validated by a `validate` job that a worker runs (the server never runs the pipeline).

use std::collections::BTreeMap;

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use flyscan_api::{Capture, CaptureCreate, CaptureList, ItemProblem, Problem, Role};
use flyscan_store::{CaptureFileNew, CaptureId, StoreError, Upload, UploadId, UploadState};
use serde::Deserialize;
use utoipa::IntoParams;
use utoipa_axum::{router::OpenApiRouter, routes};
use uuid::Uuid;

use crate::auth::Caller;
use crate::capture_check;
use crate::convert;
use crate::error::{ApiError, ApiResult};
use crate::state::AppState;
use crate::unpacker;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_capture, list_captures))
        .routes(routes!(get_capture, delete_capture))
}

/// A file going into a new capture.
struct Entry {
    path: String,
    object_key: String,
    size: u64,
    sha256: String,
}

/// Creates a capture from complete uploads and queues its `validate` job. Problems with the
/// structure (missing files, unsafe paths) are a 422 listing them per file. With an
/// `archive`, the answer is 202 at once with the capture `unpacking`: poll it (its
/// `Location`) until it is `open` (files listed, `validate_job` queued) or `invalid`
/// (`problems` say why the archive was refused).
#[utoipa::path(post, path = "/v1/captures", tag = "captures", request_body = CaptureCreate,
    responses(
        (status = 201, body = Capture, description = "Created from files"),
        (status = 202, body = Capture, description = "Created from an archive, which is being unpacked (state `unpacking`); Location names the capture", headers(("Location" = String))),
        (status = 403, body = Problem, content_type = "application/problem+json", description = "The role does not allow this"),
        (status = 422, body = Problem, content_type = "application/problem+json", description = "Structure problems, per file in `errors`"),
        (status = 507, body = Problem, content_type = "application/problem+json", description = "Not enough free space to unpack the archive"),
    ))]
pub async fn create_capture(
    State(state): State<AppState>,
    caller: Caller,
    Json(body): Json<CaptureCreate>,
) -> ApiResult<Response> {
    caller.require(Role::Uploader)?;
    let name = body.name.trim().to_owned();
    if name.is_empty() || name.chars().count() > 200 || name.chars().any(char::is_control) {
        return Err(ApiError::invalid(
            "a capture name has 1–200 printable characters",
        ));
    }
    match (&body.archive, body.files.is_empty()) {
        (Some(_), false) => Err(ApiError::invalid(
            "send either files or an archive, not both",
        )),
        (None, true) => Err(ApiError::invalid("a capture needs files or an archive")),
        (None, false) => from_files(&state, &caller, &body, name).await,
        (Some(archive), true) => from_archive(&state, &caller, &body, *archive, name).await,
    }
}

/// A capture of uploads named by `files`: each complete and of the caller's project.
async fn from_files(
    state: &AppState,
    caller: &Caller,
    body: &CaptureCreate,
    name: String,
) -> ApiResult<Response> {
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
            Err(why) => {
                problems.push(ItemProblem {
                    path: file.path.clone(),
                    message: why.to_string(),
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
    let sizes: BTreeMap<String, u64> = entries.iter().map(|e| (e.path.clone(), e.size)).collect();
    let problems = capture_check::check_structure(body.kind, &sizes);
    if !problems.is_empty() {
        return Err(ApiError::Invalid {
            detail: "the files do not form a capture".into(),
            errors: problems,
        });
    }
    // The capture, its files and its validation job in one transaction: a request that
    // fails, times out or loses its client half-way leaves nothing behind.
    let capture_id = CaptureId::new();
    let capture = state
        .store
        .capture_create_with_files(flyscan_store::CaptureCreateWithFiles {
            capture_id,
            project_id: caller.project_id,
            name,
            kind: body.kind.as_str().to_owned(),
            files: entries
                .into_iter()
                .map(|e| CaptureFileNew {
                    path: e.path,
                    object_key: e.object_key,
                    size: e.size,
                    sha256: e.sha256,
                })
                .collect(),
            validate: unpacker::validation_job(caller.project_id, capture_id),
        })
        .await?;
    tracing::info!(capture = %capture.id, files = capture.files.len(), "capture created");
    Ok((StatusCode::CREATED, Json(convert::capture(capture))).into_response())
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

/// A capture of one archive upload: recorded `unpacking` and handed to the unpacker, which
/// checks and unpacks it after this request.
async fn from_archive(
    state: &AppState,
    caller: &Caller,
    body: &CaptureCreate,
    archive: Uuid,
    name: String,
) -> ApiResult<Response> {
    let upload = complete_upload(state, caller, archive)
        .await
        .map_err(|message| ApiError::Invalid {
            detail: "the archive cannot be used".into(),
            errors: vec![ItemProblem {
                path: "archive".into(),
                message,
            }],
        })?;
    // Refuse at once what could not be unpacked here anyway.
    let spool_root = state.data_dir.join("spool");
    tokio::fs::create_dir_all(&spool_root).await?;
    let available = fs4::available_space(&spool_root).unwrap_or(u64::MAX);
    // The archive is spooled first; what it unpacks to is checked by the unpacker against
    // the archive's declared total (unknown until the archive is read).
    let needed = upload.length.saturating_add(state.limits.min_free_bytes);
    if available < needed {
        return Err(ApiError::InsufficientStorage(format!(
            "the server has {available} bytes free: spooling a {}-byte archive does not fit",
            upload.length
        )));
    }
    let capture = state
        .store
        .capture_create(flyscan_store::CaptureCreate {
            project_id: caller.project_id,
            name,
            kind: body.kind.as_str().to_owned(),
            archive: Some(upload.id),
        })
        .await?;
    state.unpack_wakeup.notify_one();
    tracing::info!(capture = %capture.id, archive = %upload.id, bytes = upload.length, "capture created; unpacking");
    let location = format!("/v1/captures/{}", capture.id);
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        Json(convert::capture(capture)),
    )
        .into_response())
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
        captures: page.items.into_iter().map(convert::capture).collect(),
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
    Ok(Json(convert::capture(capture)))
}

/// Deletes a capture (admin) with its files, the uploads it was made of and its validation
/// job. A capture that a job not yet finished uses (or that is being unpacked or validated)
/// is a 409: cancel the job, or wait for it.
#[utoipa::path(delete, path = "/v1/captures/{id}", tag = "captures", params(("id" = Uuid, Path)),
    responses(
        (status = 204, description = "Deleted, with its files"),
        (status = 403, body = Problem, content_type = "application/problem+json", description = "The role does not allow this"),
        (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project"),
        (status = 409, body = Problem, content_type = "application/problem+json", description = "In use by a job that has not finished (code `in_use`)"),
    ))]
pub async fn delete_capture(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<StatusCode> {
    caller.require(Role::Admin)?;
    let deleted = match state
        .store
        .capture_delete(CaptureId(id), caller.scope())
        .await
    {
        Ok(deleted) => deleted,
        Err(StoreError::Conflict(detail)) => return Err(ApiError::conflict("in_use", detail)),
        Err(other) => return Err(other.into()),
    };
    // The records are gone; a delete that fails is recorded and retried by the maintenance.
    let targets = flyscan_store::purge::capture_targets(&deleted);
    flyscan_store::purge::purge(state.store.as_ref(), &state.blobs, &targets).await;
    tracing::info!(capture = %id, files = deleted.object_keys.len(), "capture deleted");
    Ok(StatusCode::NO_CONTENT)
}
