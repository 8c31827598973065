//! `/v1/uploads`: the tus 1.0 protocol (core, creation, creation-with-upload, checksum,
//! termination, expiration) over the upload engine, plus a JSON view of an upload.

use axum::Json;
use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderName, HeaderValue, Method, Request, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use flyscan_api::{Role, UploadInfo, tus};
use flyscan_store::{Upload, UploadBudget, UploadCreate, UploadId, UploadState};
use utoipa_axum::{router::OpenApiRouter, routes};
use uuid::Uuid;

use crate::auth::Caller;
use crate::convert;
use crate::error::{ApiError, ApiResult};
use crate::state::AppState;
use crate::upload_engine;

/// The uploads router (tus headers checked and stamped on every response).
pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(options_uploads, create_upload))
        .routes(routes!(
            options_upload,
            head_upload,
            patch_upload,
            delete_upload,
            get_upload
        ))
}

/// Checks `Tus-Resumable` on tus requests (412 otherwise) and adds it to every answer.
pub async fn tus_headers(request: Request<Body>, next: Next) -> Response {
    let needs_version = matches!(
        *request.method(),
        Method::POST | Method::HEAD | Method::PATCH | Method::DELETE
    );
    if needs_version {
        let sent = request
            .headers()
            .get(tus::TUS_RESUMABLE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("");
        if sent != tus::VERSION {
            let mut response = ApiError::TusVersion(sent.to_owned()).into_response();
            stamp(&mut response);
            return response;
        }
    }
    let mut response = next.run(request).await;
    stamp(&mut response);
    response
}

fn stamp(response: &mut Response) {
    response
        .headers_mut()
        .insert(tus::TUS_RESUMABLE, HeaderValue::from_static(tus::VERSION));
}

fn header_str<'a>(headers: &'a HeaderMap, name: &str) -> Option<&'a str> {
    headers.get(name).and_then(|v| v.to_str().ok())
}

/// The request body's Content-Length (hyper holds the body to it), which lets the upload
/// engine plan its parts.
fn content_length(headers: &HeaderMap) -> Option<u64> {
    header_str(headers, header::CONTENT_LENGTH.as_str()).and_then(|text| text.parse().ok())
}

fn set(response: &mut Response, name: &'static str, value: impl ToString) {
    if let Ok(value) = HeaderValue::from_str(&value.to_string()) {
        response
            .headers_mut()
            .insert(HeaderName::from_static(name), value);
    }
}

/// An HTTP-date (RFC 9110), as `Upload-Expires` needs.
fn http_date(at: chrono::DateTime<chrono::Utc>) -> String {
    at.format("%a, %d %b %Y %H:%M:%S GMT").to_string()
}

fn upload_headers(response: &mut Response, upload: &Upload) {
    set(response, tus::UPLOAD_OFFSET, upload.offset);
    set(response, tus::UPLOAD_LENGTH, upload.length);
    if upload.state == UploadState::Active {
        set(response, tus::UPLOAD_EXPIRES, http_date(upload.expires_at));
    }
    response
        .headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
}

/// Loads an upload of the caller's project that may still receive bytes.
async fn load_active(state: &AppState, caller: &Caller, id: Uuid) -> ApiResult<Upload> {
    let upload = state.store.upload_get(UploadId(id), caller.scope()).await?;
    if upload.state == UploadState::Active && upload.expires_at < state.store.now() {
        return Err(ApiError::Gone(format!("upload {id} expired")));
    }
    Ok(upload)
}

/// Server capabilities (tus discovery). Needs no token.
#[utoipa::path(
    options, path = "/v1/uploads", tag = "uploads", security(()),
    responses((status = 204, description = "Tus-Version, Tus-Extension, Tus-Max-Size, Tus-Checksum-Algorithm headers"))
)]
pub async fn options_uploads(State(state): State<AppState>) -> Response {
    let mut response = StatusCode::NO_CONTENT.into_response();
    set(&mut response, tus::TUS_VERSION, tus::VERSION);
    set(&mut response, tus::TUS_EXTENSION, tus::EXTENSIONS);
    set(
        &mut response,
        tus::TUS_MAX_SIZE,
        state.limits.max_upload_bytes,
    );
    set(
        &mut response,
        tus::TUS_CHECKSUM_ALGORITHM,
        tus::CHECKSUM_ALGORITHMS,
    );
    response
}

/// Server capabilities, asked of an upload's URL (tus allows either). Needs no token.
#[utoipa::path(
    options, path = "/v1/uploads/{id}", tag = "uploads", security(()),
    params(("id" = Uuid, Path)),
    responses((status = 204, description = "Tus-Version, Tus-Extension, Tus-Max-Size, Tus-Checksum-Algorithm headers"))
)]
pub async fn options_upload(State(state): State<AppState>, Path(_id): Path<Uuid>) -> Response {
    options_uploads(State(state)).await
}

/// Creates an upload (tus creation). `Upload-Length` is required; `Upload-Metadata` may
/// carry `filename` and `sha256` (hex, verified when the last byte arrives). A body of type
/// `application/offset+octet-stream` is appended at once (creation-with-upload).
#[utoipa::path(
    post, path = "/v1/uploads", tag = "uploads",
    params(
        ("Tus-Resumable" = String, Header, description = "1.0.0"),
        ("Upload-Length" = u64, Header, description = "Total size in bytes"),
        ("Upload-Metadata" = Option<String>, Header, description = "tus metadata: filename, sha256"),
    ),
    responses(
        (status = 201, description = "Created; Location names the upload, Upload-Offset and Upload-Expires are set"),
        (status = 400, body = flyscan_api::Problem, content_type = "application/problem+json", description = "Bad request"),
        (status = 413, body = flyscan_api::Problem, content_type = "application/problem+json", description = "Too large"),
        (status = 507, body = flyscan_api::Problem, content_type = "application/problem+json", description = "Not enough free space"),
    )
)]
pub async fn create_upload(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    caller.require(Role::Uploader)?;
    if headers.contains_key(tus::UPLOAD_DEFER_LENGTH) {
        return Err(ApiError::bad_request(
            "defer_length_unsupported",
            "Upload-Defer-Length is not supported: send Upload-Length",
        ));
    }
    let length: u64 = header_str(&headers, tus::UPLOAD_LENGTH)
        .ok_or_else(|| ApiError::bad_request("missing_length", "Upload-Length is required"))
        .and_then(|text| {
            tus::parse_byte_count(text).ok_or_else(|| {
                ApiError::bad_request("bad_length", "Upload-Length must be a non-negative integer")
            })
        })?;
    if length > state.limits.max_upload_bytes {
        return Err(ApiError::TooLarge(format!(
            "Upload-Length {length} is over the limit of {} bytes",
            state.limits.max_upload_bytes
        )));
    }
    let metadata = match header_str(&headers, tus::UPLOAD_METADATA) {
        Some(text) => {
            tus::decode_metadata(text).map_err(|e| ApiError::bad_request("bad_metadata", e))?
        }
        None => Vec::new(),
    };
    let metadata: std::collections::BTreeMap<String, String> = metadata.into_iter().collect();
    if let Some(sha) = metadata.get(tus::META_SHA256)
        && (sha.len() != 64 || !sha.bytes().all(|b| b.is_ascii_hexdigit()))
    {
        return Err(ApiError::bad_request(
            "bad_metadata",
            "metadata sha256 must be 64 hex digits",
        ));
    }
    check_metadata(&metadata)?;
    let budget = budget(&state);

    let prefix = format!("uploads/{}", Uuid::new_v4().simple());
    let object_key = upload_engine::data_key(&prefix);
    let multipart_id = state.blobs.multipart_create(&object_key).await?;
    let created = state
        .store
        .upload_create_within(
            UploadCreate {
                project_id: caller.project_id,
                length,
                metadata,
                object_key: object_key.clone(),
                multipart_id: Some(multipart_id.clone()),
                capture_id: None,
                file_path: None,
                expires_at: upload_engine::expiry(&state),
            },
            budget,
        )
        .await;
    let mut upload = match created {
        Ok(upload) => upload,
        Err(error) => {
            // Nothing of it exists: drop the multipart upload just started.
            if let Err(abort) = state
                .blobs
                .multipart_abort(&object_key, &multipart_id)
                .await
            {
                tracing::debug!(%abort, "could not abort a refused upload's multipart upload");
            }
            return Err(error.into());
        }
    };
    tracing::info!(upload = %upload.id, length, "upload created");
    if length == 0 {
        upload = upload_engine::finalize(&state, upload).await?;
    } else if header_str(&headers, header::CONTENT_TYPE.as_str()) == Some(tus::OFFSET_OCTET_STREAM)
    {
        let checksum = parse_checksum(&headers)?;
        let held = state.upload_lock(upload.id).lock_owned().await;
        upload = upload_engine::append_detached(
            &state,
            upload,
            body,
            content_length(&headers),
            checksum,
            held,
        )
        .await?;
    }
    let mut response = StatusCode::CREATED.into_response();
    set(
        &mut response,
        "location",
        format!("/v1/uploads/{}", upload.id),
    );
    upload_headers(&mut response, &upload);
    Ok(response)
}

/// Most `Upload-Metadata` pairs.
const MAX_METADATA_PAIRS: usize = 32;
/// Longest `Upload-Metadata` key.
const MAX_METADATA_KEY: usize = 64;
/// Most bytes of `Upload-Metadata`, keys and values together.
const MAX_METADATA_BYTES: usize = 16 << 10;

/// Bounds what an upload's metadata stores: the number of pairs, each key, and the keys and
/// values together.
fn check_metadata(metadata: &std::collections::BTreeMap<String, String>) -> ApiResult<()> {
    if metadata.len() > MAX_METADATA_PAIRS {
        return Err(ApiError::over_limit(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too_large",
            "max_metadata_pairs",
            MAX_METADATA_PAIRS as u64,
            format!("Upload-Metadata has more than {MAX_METADATA_PAIRS} keys"),
        ));
    }
    if let Some(key) = metadata.keys().find(|k| k.len() > MAX_METADATA_KEY) {
        return Err(ApiError::over_limit(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too_large",
            "max_metadata_key_bytes",
            MAX_METADATA_KEY as u64,
            format!(
                "Upload-Metadata key {:?}… is over {MAX_METADATA_KEY} bytes",
                key.chars().take(16).collect::<String>()
            ),
        ));
    }
    let total: usize = metadata.iter().map(|(k, v)| k.len() + v.len()).sum();
    if total > MAX_METADATA_BYTES {
        return Err(ApiError::over_limit(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too_large",
            "max_metadata_bytes",
            MAX_METADATA_BYTES as u64,
            "Upload-Metadata is over 16 KiB (keys and values)",
        ));
    }
    Ok(())
}

/// What a new upload is checked against: the project's quota, and with a local object store
/// the data disk's free space above the reserve (a local upload takes twice its size at its
/// peak: the parts, then the assembled file beside them until they are deleted).
fn budget(state: &AppState) -> UploadBudget {
    let mut budget = UploadBudget {
        project_quota_bytes: state.limits.project_quota_bytes,
        disk_free_bytes: None,
        disk_bytes_per_byte: 2,
    };
    let Some(root) = state.blobs.local_root() else {
        return budget;
    };
    let probe = if root.exists() {
        root
    } else {
        state.data_dir.clone()
    };
    match fs4::available_space(&probe) {
        Ok(available) => {
            budget.disk_free_bytes = Some(available.saturating_sub(state.limits.min_free_bytes));
        }
        Err(error) => {
            tracing::warn!(%error, path = %probe.display(), "cannot read free space");
        }
    }
    budget
}

fn parse_checksum(headers: &HeaderMap) -> ApiResult<Option<(tus::ChecksumAlgorithm, Vec<u8>)>> {
    match header_str(headers, tus::UPLOAD_CHECKSUM) {
        None => Ok(None),
        Some(text) => match tus::parse_checksum(text) {
            Ok(parsed) => Ok(Some(parsed)),
            Err(None) => Err(ApiError::bad_request(
                "unsupported_checksum",
                format!(
                    "Upload-Checksum algorithm not supported (use {})",
                    tus::CHECKSUM_ALGORITHMS
                ),
            )),
            Err(Some(detail)) => Err(ApiError::bad_request("bad_checksum", detail)),
        },
    }
}

/// How long a HEAD waits for a PATCH of the same upload still in progress on this server
/// (typically one whose client has just gone away, whose received bytes are being kept).
const HEAD_WAITS_FOR_PATCH: std::time::Duration = std::time::Duration::from_secs(5);

/// The upload's offset (tus HEAD). A PATCH of the upload still in progress here is waited
/// for (up to [`HEAD_WAITS_FOR_PATCH`]): a client that lost its connection mid-PATCH and asks
/// where to resume learns the offset including what that PATCH kept, so its next PATCH
/// neither meets the upload still locked nor sends a stale offset (both a 409).
#[utoipa::path(
    head, path = "/v1/uploads/{id}", tag = "uploads",
    params(("id" = Uuid, Path), ("Tus-Resumable" = String, Header, description = "1.0.0")),
    responses(
        (status = 200, description = "Upload-Offset, Upload-Length, Upload-Expires, Upload-Metadata headers"),
        (status = 404, description = "No such upload"),
        (status = 410, description = "The upload expired"),
    )
)]
pub async fn head_upload(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<Response> {
    let mut upload = load_active(&state, &caller, id).await?;
    if upload.state == UploadState::Active {
        let lock = state.upload_lock(upload.id);
        let held = tokio::time::timeout(HEAD_WAITS_FOR_PATCH, lock.lock()).await;
        // Read again: a PATCH that was in progress may have moved it.
        upload = load_active(&state, &caller, id).await?;
        if held.is_ok() && upload.state == UploadState::Active && upload.offset == upload.length {
            upload = upload_engine::finalize(&state, upload).await?;
        }
    }
    let mut response = StatusCode::OK.into_response();
    upload_headers(&mut response, &upload);
    let meta = tus::encode_metadata(
        upload
            .metadata
            .iter()
            .map(|(k, v)| (k.as_str(), v.as_str())),
    );
    if !meta.is_empty() {
        set(&mut response, tus::UPLOAD_METADATA, meta);
    }
    Ok(response)
}

/// Appends bytes at `Upload-Offset` (tus core); `Upload-Checksum` (sha1 or sha256) makes the
/// server verify the body and keep none of it on mismatch (460).
#[utoipa::path(
    patch, path = "/v1/uploads/{id}", tag = "uploads",
    params(
        ("id" = Uuid, Path),
        ("Tus-Resumable" = String, Header, description = "1.0.0"),
        ("Upload-Offset" = u64, Header, description = "The offset the body starts at"),
        ("Upload-Checksum" = Option<String>, Header, description = "`sha1|sha256 <base64 digest>` of the body"),
    ),
    request_body(content = Vec<u8>, content_type = "application/offset+octet-stream"),
    responses(
        (status = 204, description = "Stored; Upload-Offset is the new offset"),
        (status = 409, body = flyscan_api::Problem, content_type = "application/problem+json", description = "Upload-Offset is not the server's offset"),
        (status = 410, body = flyscan_api::Problem, content_type = "application/problem+json", description = "Expired"),
        (status = 415, body = flyscan_api::Problem, content_type = "application/problem+json", description = "Wrong content type"),
        (status = 460, body = flyscan_api::Problem, content_type = "application/problem+json", description = "Checksum mismatch"),
    )
)]
pub async fn patch_upload(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    caller.require(Role::Uploader)?;
    if header_str(&headers, header::CONTENT_TYPE.as_str()) != Some(tus::OFFSET_OCTET_STREAM) {
        return Err(ApiError::UnsupportedMediaType(format!(
            "PATCH bodies must be {}",
            tus::OFFSET_OCTET_STREAM
        )));
    }
    let sent: u64 = header_str(&headers, tus::UPLOAD_OFFSET)
        .ok_or_else(|| ApiError::bad_request("missing_offset", "Upload-Offset is required"))
        .and_then(|text| {
            tus::parse_byte_count(text).ok_or_else(|| {
                ApiError::bad_request("bad_offset", "Upload-Offset must be a non-negative integer")
            })
        })?;
    let checksum = parse_checksum(&headers)?;
    let held = match state.upload_lock(UploadId(id)).try_lock_owned() {
        Ok(held) => held,
        Err(_) => {
            return Err(ApiError::conflict(
                "upload_locked",
                "another request is writing this upload",
            ));
        }
    };
    let upload = load_active(&state, &caller, id).await?;
    if sent != upload.offset {
        return Err(ApiError::OffsetMismatch {
            sent,
            actual: upload.offset,
        });
    }
    if upload.state == UploadState::Completed {
        return Err(ApiError::conflict(
            "upload_complete",
            "the upload is already complete",
        ));
    }
    let upload = upload_engine::append_detached(
        &state,
        upload,
        body,
        content_length(&headers),
        checksum,
        held,
    )
    .await?;
    let mut response = StatusCode::NO_CONTENT.into_response();
    upload_headers(&mut response, &upload);
    Ok(response)
}

/// Terminates an incomplete upload and deletes its bytes (tus termination). A completed
/// upload is an input of captures and cannot be terminated.
#[utoipa::path(
    delete, path = "/v1/uploads/{id}", tag = "uploads",
    params(("id" = Uuid, Path), ("Tus-Resumable" = String, Header, description = "1.0.0")),
    responses(
        (status = 204, description = "Terminated"),
        (status = 404, body = flyscan_api::Problem, content_type = "application/problem+json", description = "Not found in the caller's project"),
        (status = 409, body = flyscan_api::Problem, content_type = "application/problem+json", description = "Conflict with the resource's state"),
    )
)]
pub async fn delete_upload(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<Response> {
    caller.require(Role::Uploader)?;
    let lock = state.upload_lock(UploadId(id));
    let _held = lock.lock().await;
    let upload = state.store.upload_get(UploadId(id), caller.scope()).await?;
    if upload.state == UploadState::Completed {
        return Err(ApiError::conflict(
            "upload_complete",
            "a completed upload cannot be terminated",
        ));
    }
    state.store.upload_delete(upload.id, caller.scope()).await?;
    upload_engine::discard(&state, &upload).await;
    tracing::info!(upload = %upload.id, "upload terminated");
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// An upload's record: offset, length, and the verified SHA-256 once complete.
#[utoipa::path(
    get, path = "/v1/uploads/{id}", tag = "uploads",
    params(("id" = Uuid, Path)),
    responses(
        (status = 200, body = UploadInfo, description = "OK"),
        (status = 404, body = flyscan_api::Problem, content_type = "application/problem+json", description = "Not found in the caller's project"),
    )
)]
pub async fn get_upload(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<Json<UploadInfo>> {
    let mut upload = state.store.upload_get(UploadId(id), caller.scope()).await?;
    if upload.state == UploadState::Active && upload.offset == upload.length {
        let lock = state.upload_lock(upload.id);
        let _held = lock.lock().await;
        upload = upload_engine::finalize(&state, upload).await?;
    }
    Ok(Json(convert::upload(&upload)))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn http_dates_are_imf_fixdate() {
        let at = chrono::DateTime::parse_from_rfc3339("1994-11-06T08:49:37Z")
            .unwrap()
            .with_timezone(&chrono::Utc);
        assert_eq!(http_date(at), "Sun, 06 Nov 1994 08:49:37 GMT");
    }
}
