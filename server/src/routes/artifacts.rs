//! `/v1/jobs/{id}/artifacts`: a job's output files with size and SHA-256, and downloads that
//! honour single `Range` requests (resumable downloads), streamed from the object store.

use std::ops::Range;

use axum::Json;
use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use flyscan_api::{ArtifactList, Problem};
use flyscan_store::{BlobStore, JobId};
use futures_util::StreamExt;
use utoipa_axum::{router::OpenApiRouter, routes};
use uuid::Uuid;

use crate::auth::Caller;
use crate::convert;
use crate::error::{ApiError, ApiResult};
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_artifacts))
        .routes(routes!(download_artifact))
}

/// Bytes read from the object store per request while serving a range.
const RANGE_SLICE: u64 = 4 << 20;

/// The artifacts of a job.
#[utoipa::path(get, path = "/v1/jobs/{id}/artifacts", tag = "artifacts", params(("id" = Uuid, Path)),
    responses((status = 200, body = ArtifactList, description = "OK"), (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project")))]
pub async fn list_artifacts(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<Json<ArtifactList>> {
    let job = state.store.job_get(JobId(id), caller.scope()).await?;
    let artifacts = state.store.artifact_list(job.id).await?;
    Ok(Json(ArtifactList {
        artifacts: artifacts.into_iter().map(convert::artifact).collect(),
    }))
}

/// Downloads an artifact (`name` URL-encoded when it contains `/`). Honours one
/// `Range: bytes=…` (206 with `Content-Range`); `ETag` is the content's SHA-256.
#[utoipa::path(get, path = "/v1/jobs/{id}/artifacts/{name}", tag = "artifacts",
    params(("id" = Uuid, Path), ("name" = String, Path), ("Range" = Option<String>, Header, description = "bytes=START-[END] or bytes=-SUFFIX")),
    responses(
        (status = 200, content_type = "application/octet-stream", description = "The whole file"),
        (status = 206, content_type = "application/octet-stream", description = "The requested range"),
        (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project"),
        (status = 416, body = Problem, content_type = "application/problem+json", description = "Range not satisfiable"),
    ))]
pub async fn download_artifact(
    State(state): State<AppState>,
    caller: Caller,
    Path((id, name)): Path<(Uuid, String)>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let job = state.store.job_get(JobId(id), caller.scope()).await?;
    let artifact = state.store.artifact_get(job.id, &name).await?;
    let size = artifact.size;
    let range = match headers.get(header::RANGE).and_then(|v| v.to_str().ok()) {
        None => None,
        Some(text) => parse_range(text, size)?,
    };
    let etag = format!("\"{}\"", artifact.sha256);
    // If-Range: serve the range only if the file is still the one the client started on.
    let range = match headers.get(header::IF_RANGE).and_then(|v| v.to_str().ok()) {
        Some(tag) if tag != etag => None,
        _ => range,
    };
    let (status, span) = match range {
        Some(span) => (StatusCode::PARTIAL_CONTENT, span),
        None => (StatusCode::OK, 0..size),
    };
    let body = if status == StatusCode::OK {
        let (_, stream) = state.blobs.get_stream(&artifact.object_key).await?;
        Body::from_stream(stream.map(|chunk| chunk.map_err(std::io::Error::other)))
    } else {
        Body::from_stream(range_stream(
            state.blobs.clone(),
            artifact.object_key.clone(),
            span.clone(),
        ))
    };
    let mut response = (status, body).into_response();
    let headers = response.headers_mut();
    let content_type = HeaderValue::from_str(&artifact.content_type)
        .unwrap_or_else(|_| HeaderValue::from_static("application/octet-stream"));
    headers.insert(header::CONTENT_TYPE, content_type);
    protect(headers, &artifact.name, &artifact.content_type);
    headers.insert(header::ACCEPT_RANGES, HeaderValue::from_static("bytes"));
    insert(
        headers,
        header::CONTENT_LENGTH,
        (span.end - span.start).to_string(),
    );
    insert(headers, header::ETAG, etag);
    if status == StatusCode::PARTIAL_CONTENT {
        insert(
            headers,
            header::CONTENT_RANGE,
            format!("bytes {}-{}/{size}", span.start, span.end.saturating_sub(1)),
        );
    }
    Ok(response)
}

/// A policy under which nothing an artifact holds runs as the API's origin: no scripts, no
/// plugins, no requests; the document is its own opaque origin (`sandbox`).
const ARTIFACT_CSP: &str = "sandbox; default-src 'none'; img-src data:; style-src 'unsafe-inline'";

/// Whether a content type is a document a browser would run scripts in.
fn is_active(content_type: &str) -> bool {
    let essence = content_type
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    matches!(
        essence.as_str(),
        "text/html"
            | "application/xhtml+xml"
            | "image/svg+xml"
            | "text/xml"
            | "application/xml"
            | "text/javascript"
            | "application/javascript"
    ) || essence.ends_with("+xml")
}

/// Artifacts are a job's output, written from uploaded input: the browser must neither sniff
/// them into something else nor run them from the API's origin. Every artifact gets
/// `nosniff` and a sandboxing policy; HTML, SVG and other active documents are attachments.
fn protect(headers: &mut HeaderMap, name: &str, content_type: &str) {
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    headers.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(ARTIFACT_CSP),
    );
    let file = name.rsplit('/').next().unwrap_or(name);
    let ascii: String = file
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    let disposition = if is_active(content_type) {
        "attachment"
    } else {
        "inline"
    };
    insert(
        headers,
        header::CONTENT_DISPOSITION,
        format!("{disposition}; filename=\"{ascii}\""),
    );
}

fn insert(headers: &mut HeaderMap, name: header::HeaderName, value: String) {
    if let Ok(value) = HeaderValue::from_str(&value) {
        headers.insert(name, value);
    }
}

/// Streams `span` of an object in slices, so a large range never sits whole in memory.
fn range_stream(
    blobs: BlobStore,
    key: String,
    span: Range<u64>,
) -> impl futures_util::Stream<Item = Result<Bytes, std::io::Error>> {
    futures_util::stream::try_unfold(span.start, move |at| {
        let blobs = blobs.clone();
        let key = key.clone();
        let end = span.end;
        async move {
            if at >= end {
                return Ok(None);
            }
            let to = (at + RANGE_SLICE).min(end);
            let bytes = blobs
                .get_range(&key, at..to)
                .await
                .map_err(std::io::Error::other)?;
            Ok(Some((bytes, to)))
        }
    })
}

/// Parses a `Range` header for a resource of `size` bytes into a byte span
/// ([`flyscan_api::range::parse_byte_range`]); a range it cannot satisfy is a 416.
pub fn parse_range(text: &str, size: u64) -> ApiResult<Option<Range<u64>>> {
    flyscan_api::range::parse_byte_range(text, size)
        .map_err(|e| ApiError::RangeNotSatisfiable { size: e.size })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn active_documents_are_attachments_and_nothing_is_sniffed() {
        for (name, content_type, disposition) in [
            ("report.html", "text/html; charset=utf-8", "attachment"),
            ("plot.svg", "image/svg+xml", "attachment"),
            ("x.xhtml", "application/xhtml+xml", "attachment"),
            ("feed", "application/atom+xml", "attachment"),
            ("scan.e57", "application/octet-stream", "inline"),
            ("frames/a b\"c.png", "image/png", "inline"),
        ] {
            let mut headers = HeaderMap::new();
            protect(&mut headers, name, content_type);
            assert_eq!(headers[header::X_CONTENT_TYPE_OPTIONS], "nosniff");
            let csp = headers[header::CONTENT_SECURITY_POLICY].to_str().unwrap();
            assert!(csp.starts_with("sandbox"), "{csp}");
            let value = headers[header::CONTENT_DISPOSITION].to_str().unwrap();
            assert!(value.starts_with(disposition), "{name}: {value}");
            assert!(!value[value.find('"').unwrap() + 1..value.len() - 1].contains('"'));
        }
    }

    #[test]
    fn an_unsatisfiable_range_is_a_416() {
        assert_eq!(parse_range("bytes=0-9", 100).unwrap(), Some(0..10));
        assert!(matches!(
            parse_range("bytes=100-", 100),
            Err(ApiError::RangeNotSatisfiable { size: 100 })
        ));
    }
}
