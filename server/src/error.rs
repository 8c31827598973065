//! The server's one error type, and the ONE place errors become HTTP: every failure is an
//! RFC 9457 problem document (`application/problem+json`) with a stable `code` and a
//! `retryable` flag. Details of 5xx errors are logged here and never sent to the client.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use flyscan_api::{ItemProblem, PROBLEM_JSON, Problem};
use flyscan_store::error::StoreError;

/// Everything a request can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// No token, or an unknown or revoked one.
    #[error("{0}")]
    Unauthorized(String),
    /// The token's role does not allow the operation.
    #[error("{0}")]
    Forbidden(String),
    /// No such resource in the caller's project.
    #[error("{0}")]
    NotFound(String),
    /// Malformed request (headers, query, body).
    #[error("{detail}")]
    BadRequest { code: &'static str, detail: String },
    /// Well-formed but unacceptable content, with per-item problems.
    #[error("{detail}")]
    Invalid {
        detail: String,
        errors: Vec<ItemProblem>,
    },
    /// A job's params do not fit its kind (code `invalid_params`), with per-field problems.
    #[error("{detail}")]
    InvalidParams {
        detail: String,
        errors: Vec<ItemProblem>,
    },
    /// The request conflicts with the resource's state.
    #[error("{detail}")]
    Conflict { code: &'static str, detail: String },
    /// tus: the `Upload-Offset` sent is not the server's offset.
    #[error("Upload-Offset is {sent}, the upload is at {actual}")]
    OffsetMismatch { sent: u64, actual: u64 },
    /// tus checksum extension: the chunk's checksum does not match (status 460).
    #[error("{0}")]
    ChecksumMismatch(String),
    /// A tus client speaking another protocol version.
    #[error("unsupported Tus-Resumable version {0:?} (1.0.0 is supported)")]
    TusVersion(String),
    /// The request body's media type is not the one this route takes.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// The request or the file is larger than the limits allow.
    #[error("{0}")]
    TooLarge(String),
    /// The upload expired before it completed.
    #[error("{0}")]
    Gone(String),
    /// A Range the resource cannot satisfy; carries the resource's size.
    #[error("range not satisfiable (size {size})")]
    RangeNotSatisfiable { size: u64 },
    /// Not enough free disk space to accept the upload.
    #[error("{0}")]
    InsufficientStorage(String),
    /// A limit refused the request; the problem document names it (`limit`).
    #[error("{detail}")]
    OverLimit {
        status: StatusCode,
        code: &'static str,
        /// The limit's configuration name.
        limit: &'static str,
        value: u64,
        detail: String,
        retryable: bool,
        /// Seconds after which a retry may pass (sent as `Retry-After`).
        retry_after_s: Option<u64>,
    },
    /// A dependency is temporarily unavailable (logged, retryable).
    #[error("unavailable: {0}")]
    Unavailable(String),
    /// A bug or an unexpected failure (logged, not retryable).
    #[error("internal: {0}")]
    Internal(String),
}

/// Shorthand for handler results.
pub type ApiResult<T> = Result<T, ApiError>;

impl ApiError {
    /// A 400 with a code.
    pub fn bad_request(code: &'static str, detail: impl Into<String>) -> Self {
        ApiError::BadRequest {
            code,
            detail: detail.into(),
        }
    }

    /// A 422 without per-item problems.
    pub fn invalid(detail: impl Into<String>) -> Self {
        ApiError::Invalid {
            detail: detail.into(),
            errors: Vec::new(),
        }
    }

    /// A 409 with a code.
    pub fn conflict(code: &'static str, detail: impl Into<String>) -> Self {
        ApiError::Conflict {
            code,
            detail: detail.into(),
        }
    }

    /// Status, stable code, retryable flag and title of this error.
    fn parts(&self) -> (StatusCode, &'static str, bool) {
        let checksum = StatusCode::from_u16(460).unwrap_or(StatusCode::BAD_REQUEST);
        match self {
            ApiError::Unauthorized(_) => (StatusCode::UNAUTHORIZED, "unauthorized", false),
            ApiError::Forbidden(_) => (StatusCode::FORBIDDEN, "forbidden", false),
            ApiError::NotFound(_) => (StatusCode::NOT_FOUND, "not_found", false),
            ApiError::BadRequest { code, .. } => (StatusCode::BAD_REQUEST, code, false),
            ApiError::Invalid { .. } => (StatusCode::UNPROCESSABLE_ENTITY, "invalid", false),
            ApiError::InvalidParams { .. } => {
                (StatusCode::UNPROCESSABLE_ENTITY, "invalid_params", false)
            }
            ApiError::Conflict { code, .. } => (StatusCode::CONFLICT, code, false),
            ApiError::OffsetMismatch { .. } => (StatusCode::CONFLICT, "offset_mismatch", true),
            ApiError::ChecksumMismatch(_) => (checksum, "checksum_mismatch", true),
            ApiError::TusVersion(_) => (StatusCode::PRECONDITION_FAILED, "tus_version", false),
            ApiError::UnsupportedMediaType(_) => (
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                false,
            ),
            ApiError::TooLarge(_) => (StatusCode::PAYLOAD_TOO_LARGE, "too_large", false),
            ApiError::Gone(_) => (StatusCode::GONE, "gone", false),
            ApiError::RangeNotSatisfiable { .. } => (
                StatusCode::RANGE_NOT_SATISFIABLE,
                "range_not_satisfiable",
                false,
            ),
            ApiError::InsufficientStorage(_) => (
                StatusCode::INSUFFICIENT_STORAGE,
                "insufficient_storage",
                true,
            ),
            ApiError::OverLimit {
                status,
                code,
                retryable,
                ..
            } => (*status, code, *retryable),
            ApiError::Unavailable(_) => (StatusCode::SERVICE_UNAVAILABLE, "unavailable", true),
            ApiError::Internal(_) => (StatusCode::INTERNAL_SERVER_ERROR, "internal", false),
        }
    }

    /// The problem document of this error (5xx details replaced by a generic sentence).
    pub fn problem(&self) -> Problem {
        let (status, code, retryable) = self.parts();
        let detail = if status.is_server_error() {
            match self {
                ApiError::InsufficientStorage(detail) | ApiError::OverLimit { detail, .. } => {
                    Some(detail.clone())
                }
                _ => Some("the server could not complete the request; see its log".to_owned()),
            }
        } else {
            Some(self.to_string())
        };
        let errors = match self {
            ApiError::Invalid { errors, .. } | ApiError::InvalidParams { errors, .. } => {
                errors.clone()
            }
            _ => Vec::new(),
        };
        Problem {
            type_uri: "about:blank".to_owned(),
            title: status
                .canonical_reason()
                .unwrap_or("Checksum Mismatch")
                .to_owned(),
            status: status.as_u16(),
            detail,
            instance: None,
            code: code.to_owned(),
            retryable,
            request_id: None,
            errors,
            limit: match self {
                ApiError::OverLimit { limit, value, .. } => Some(flyscan_api::ProblemLimit {
                    name: (*limit).to_owned(),
                    value: *value,
                }),
                _ => None,
            },
        }
    }

    /// A refusal by a limit named `limit` of value `value`.
    pub fn over_limit(
        status: StatusCode,
        code: &'static str,
        limit: &'static str,
        value: u64,
        detail: impl Into<String>,
    ) -> Self {
        ApiError::OverLimit {
            status,
            code,
            limit,
            value,
            detail: detail.into(),
            retryable: status == StatusCode::INSUFFICIENT_STORAGE
                || status == StatusCode::TOO_MANY_REQUESTS
                || status == StatusCode::SERVICE_UNAVAILABLE,
            retry_after_s: None,
        }
    }

    /// [`Self::over_limit`] with the seconds after which a retry may pass (`Retry-After`).
    pub fn over_limit_for(
        status: StatusCode,
        code: &'static str,
        limit: &'static str,
        value: u64,
        retry_after: std::time::Duration,
        detail: impl Into<String>,
    ) -> Self {
        let mut error = Self::over_limit(status, code, limit, value, detail);
        if let ApiError::OverLimit { retry_after_s, .. } = &mut error {
            // Whole seconds, rounded up: a client that waits that long passes.
            *retry_after_s = Some(retry_after.as_secs_f64().ceil().max(1.0) as u64);
        }
        error
    }
}

/// Whether an error, or any error it wraps, is a full disk (or a file-system quota): the
/// object store's local backend buries the I/O error a few sources deep.
pub fn is_storage_full(error: &(dyn std::error::Error + 'static)) -> bool {
    let mut current = Some(error);
    while let Some(e) = current {
        if let Some(io) = e.downcast_ref::<std::io::Error>() {
            if io.kind() == std::io::ErrorKind::StorageFull
                || matches!(io.raw_os_error(), Some(ENOSPC | EDQUOT))
            {
                return true;
            }
            // An I/O error wrapping another: its `source` skips the one it wraps.
            if let Some(inner) = io.get_ref() {
                current = Some(inner);
                continue;
            }
        }
        current = e.source();
    }
    false
}

/// "No space left on device" and "disk quota exceeded" on Linux.
const ENOSPC: i32 = 28;
const EDQUOT: i32 = 122;

impl From<StoreError> for ApiError {
    fn from(error: StoreError) -> Self {
        if is_storage_full(&error) {
            return ApiError::InsufficientStorage("the server's disk is full".into());
        }
        match error {
            StoreError::OverLimit {
                kind: flyscan_store::LimitKind::ProjectQuota,
                limit,
                detail,
            } => ApiError::over_limit(
                StatusCode::PAYLOAD_TOO_LARGE,
                "quota_exceeded",
                "project_quota_bytes",
                limit,
                detail,
            ),
            StoreError::OverLimit {
                kind: flyscan_store::LimitKind::ActiveJobs,
                limit,
                detail,
            } => ApiError::over_limit(
                StatusCode::TOO_MANY_REQUESTS,
                "too_many_jobs",
                "max_active_jobs_per_project",
                limit,
                detail,
            ),
            StoreError::OverLimit {
                kind: flyscan_store::LimitKind::DiskSpace,
                limit,
                detail,
            } => ApiError::over_limit(
                StatusCode::INSUFFICIENT_STORAGE,
                "insufficient_storage",
                "disk_free_bytes",
                limit,
                detail,
            ),
            StoreError::NotFound { what } => ApiError::NotFound(format!("{what} not found")),
            StoreError::Conflict(detail) => ApiError::conflict("conflict", detail),
            StoreError::Invalid(detail) => ApiError::invalid(detail),
            other if other.is_retryable() => ApiError::Unavailable(other.to_string()),
            other => ApiError::Internal(other.to_string()),
        }
    }
}

impl From<std::io::Error> for ApiError {
    fn from(error: std::io::Error) -> Self {
        if is_storage_full(&error) {
            return ApiError::InsufficientStorage("the server's disk is full".into());
        }
        ApiError::Internal(format!("i/o: {error}"))
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let problem = self.problem();
        let status =
            StatusCode::from_u16(problem.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        if status.is_server_error() {
            tracing::error!(error = %self, code = problem.code, "request failed");
        } else {
            tracing::debug!(error = %self, code = problem.code, "request refused");
        }
        let mut response = problem_response(&problem);
        match &self {
            ApiError::TusVersion(_) => {
                response.headers_mut().insert(
                    flyscan_api::tus::TUS_VERSION,
                    HeaderValue::from_static(flyscan_api::tus::VERSION),
                );
            }
            ApiError::RangeNotSatisfiable { size } => {
                if let Ok(value) = HeaderValue::from_str(&format!("bytes */{size}")) {
                    response.headers_mut().insert(header::CONTENT_RANGE, value);
                }
            }
            ApiError::Unauthorized(_) => {
                response
                    .headers_mut()
                    .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            ApiError::OverLimit {
                retry_after_s: Some(seconds),
                ..
            } => {
                response
                    .headers_mut()
                    .insert(header::RETRY_AFTER, HeaderValue::from(*seconds));
            }
            _ => {}
        }
        response
    }
}

/// Renders a problem document; the problem also travels in the response's extensions so the
/// request-id middleware can stamp it.
pub fn problem_response(problem: &Problem) -> Response {
    let status = StatusCode::from_u16(problem.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
    let body = serde_json::to_vec(problem).unwrap_or_default();
    let mut response = (status, body).into_response();
    response
        .headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    response.extensions_mut().insert(problem.clone());
    response
}

/// A problem document for an error answer that was not made from [`ApiError`] (a framework
/// rejection, a layer's refusal): the code follows the status, the text becomes the detail
/// for 4xx.
pub fn problem_for_status(status: StatusCode, text: &str) -> Problem {
    let (code, retryable) = match status.as_u16() {
        400 => ("bad_request", false),
        401 => ("unauthorized", false),
        403 => ("forbidden", false),
        404 => ("not_found", false),
        405 => ("method_not_allowed", false),
        408 => ("timeout", true),
        413 => ("too_large", false),
        415 => ("unsupported_media_type", false),
        422 => ("invalid", false),
        429 => ("rate_limited", true),
        503 => ("unavailable", true),
        504 => ("timeout", true),
        s if s >= 500 => ("internal", false),
        _ => ("error", false),
    };
    if status.is_server_error() {
        tracing::error!(status = status.as_u16(), body = %text, "error answer from a layer");
    }
    let detail = if status.is_server_error() || text.trim().is_empty() {
        None
    } else {
        Some(text.trim().chars().take(1000).collect())
    };
    Problem {
        type_uri: "about:blank".to_owned(),
        title: status.canonical_reason().unwrap_or("Error").to_owned(),
        status: status.as_u16(),
        detail,
        instance: None,
        code: code.to_owned(),
        retryable,
        request_id: None,
        errors: Vec::new(),
        limit: None,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn server_errors_hide_details() {
        let problem = ApiError::Internal("password=hunter2 in DSN".into()).problem();
        assert_eq!(problem.status, 500);
        assert!(!problem.detail.unwrap_or_default().contains("hunter2"));
        let problem = ApiError::Unavailable("pool timed out at 10.0.0.1".into()).problem();
        assert!(problem.retryable);
        assert!(!problem.detail.unwrap_or_default().contains("10.0.0.1"));
    }

    #[test]
    fn client_errors_explain_themselves() {
        let problem = ApiError::OffsetMismatch { sent: 5, actual: 7 }.problem();
        assert_eq!(
            (problem.status, problem.code.as_str()),
            (409, "offset_mismatch")
        );
        assert!(problem.detail.unwrap_or_default().contains('7'));
        let problem = ApiError::ChecksumMismatch("chunk".into()).problem();
        assert_eq!(problem.status, 460);
        assert_eq!(problem.title, "Checksum Mismatch");
    }

    #[test]
    fn store_errors_map_by_fault() {
        let error: ApiError = StoreError::NotFound { what: "job".into() }.into();
        assert_eq!(error.problem().status, 404);
        let error: ApiError = StoreError::Conflict("running".into()).into();
        assert_eq!(error.problem().status, 409);
        let error: ApiError = StoreError::Io(std::io::Error::other("disk")).into();
        assert_eq!(error.problem().status, 503);
    }

    #[test]
    fn a_full_disk_is_507_however_deep_the_io_error_is() {
        let enospc = || std::io::Error::from_raw_os_error(28);
        let cases: Vec<StoreError> = vec![
            StoreError::Io(enospc()),
            StoreError::Io(std::io::Error::from(std::io::ErrorKind::StorageFull)),
            StoreError::Blob(object_store::Error::Generic {
                store: "LocalFileSystem",
                source: Box::new(enospc()),
            }),
            StoreError::Blob(object_store::Error::Generic {
                store: "LocalFileSystem",
                source: Box::new(std::io::Error::other(enospc())),
            }),
        ];
        for error in cases {
            let text = error.to_string();
            let problem = ApiError::from(error).problem();
            assert_eq!(
                (problem.status, problem.code.as_str(), problem.retryable),
                (507, "insufficient_storage", true),
                "{text}"
            );
        }
        let problem = ApiError::from(enospc()).problem();
        assert_eq!(problem.status, 507);
    }

    #[test]
    fn limits_are_named_in_the_problem() {
        let error: ApiError = StoreError::OverLimit {
            kind: flyscan_store::LimitKind::ProjectQuota,
            limit: 1000,
            detail: "over".into(),
        }
        .into();
        let problem = error.problem();
        assert_eq!(
            (problem.status, problem.code.as_str()),
            (413, "quota_exceeded")
        );
        let limit = problem.limit.unwrap();
        assert_eq!(
            (limit.name.as_str(), limit.value),
            ("project_quota_bytes", 1000)
        );
    }
}
