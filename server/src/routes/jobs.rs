//! `/v1/jobs`: create (with `Idempotency-Key`), list with filters and pagination, status with
//! ETag / If-None-Match, the log from an offset, live events over SSE, cancel and retry.
//! The server only queues and reports: workers run the jobs.

use std::convert::Infallible;
use std::time::Duration;

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use flyscan_api::{
    CAPTURES, IDEMPOTENCY_KEY, Job, JobCreate, JobList, JobListQuery, JobLog, JobParams, JobState,
    LogLine, LogQuery, Problem, Role,
};
use flyscan_store::{CaptureId, CaptureState, JobCancel, JobId, JobRetry, Notice, StoreError};
use futures_util::Stream;
use tokio::sync::broadcast::error::RecvError;
use utoipa_axum::{router::OpenApiRouter, routes};
use uuid::Uuid;

use crate::auth::Caller;
use crate::convert;
use crate::error::{ApiError, ApiResult};
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_job, list_jobs))
        .routes(routes!(get_job, delete_job))
        .routes(routes!(job_log))
        .routes(routes!(job_events))
        .routes(routes!(cancel_job))
        .routes(routes!(retry_job))
}

/// The SSE stream re-reads the job at least this often, for changes made by other
/// processes that this process is not notified of (SQLite).
const EVENT_POLL: Duration = Duration::from_millis(500);

/// Queues a job. With an `Idempotency-Key` header, repeating the request answers the job the
/// first one created (200 instead of 201); the same key with a different body is a 422.
/// The params are read into their kind's type (`flyscan_api::JobParams`, shape checked) and
/// the jobs they name (an `align`'s results, an `evaluate`'s rectification) must be
/// succeeded rectify jobs of the project; pipeline settings are the worker's to check.
#[utoipa::path(post, path = "/v1/jobs", tag = "jobs", request_body = JobCreate,
    params(("Idempotency-Key" = Option<String>, Header, description = "Makes the request safe to repeat (1–200 characters)")),
    responses(
        (status = 201, body = Job, description = "Queued"),
        (status = 200, body = Job, description = "The job an earlier request with this Idempotency-Key created"),
        (status = 403, body = Problem, content_type = "application/problem+json", description = "The role does not allow this"),
        (status = 422, body = Problem, content_type = "application/problem+json", description = "Unacceptable content: code `invalid_params` when the params do not fit the kind (see the `*Params` schemas), `invalid` for unknown kinds and unusable captures"),
        (status = 429, body = Problem, content_type = "application/problem+json", description = "The project has its maximum of jobs queued or running (code `too_many_jobs`, `limit` `max_active_jobs_per_project`), or the token its maximum of requests a minute (`rate_limited`, with `Retry-After`)"),
    ))]
pub async fn create_job(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
    Json(body): Json<JobCreate>,
) -> ApiResult<(StatusCode, Json<Job>)> {
    caller.require(Role::Uploader)?;
    if !JobParams::is_kind(&body.kind) && !state.extra_job_kinds.contains(&body.kind) {
        let known: Vec<&str> = JobParams::KINDS
            .into_iter()
            .chain(state.extra_job_kinds.iter().map(String::as_str))
            .collect();
        return Err(ApiError::invalid(format!(
            "unknown job kind {:?} (known: {})",
            body.kind,
            known.join(", ")
        )));
    }
    let key = match headers.get(IDEMPOTENCY_KEY) {
        None => None,
        Some(value) => {
            let key = value
                .to_str()
                .map_err(|_| {
                    ApiError::bad_request("bad_idempotency_key", "Idempotency-Key must be text")
                })?
                .trim()
                .trim_matches('"')
                .to_owned();
            if key.is_empty() || key.len() > 200 {
                return Err(ApiError::bad_request(
                    "bad_idempotency_key",
                    "Idempotency-Key has 1–200 characters",
                ));
            }
            Some(key)
        }
    };
    let mut params = match body.params {
        serde_json::Value::Object(map) => map,
        serde_json::Value::Null => serde_json::Map::new(),
        _ => {
            return Err(ApiError::InvalidParams {
                detail: "params must be a JSON object".into(),
                errors: Vec::new(),
            });
        }
    };
    // The request's captures are the params' `captures`. The params are read into their
    // kind's type here, once; a test's own kind (registered with the state) stays opaque.
    params.remove(CAPTURES);
    let typed = match JobParams::from_request(&body.kind, &body.captures, &params) {
        None => None,
        Some(Ok(typed)) => Some(typed),
        Some(Err(errors)) => {
            return Err(ApiError::InvalidParams {
                detail: format!("the params do not fit a {} job", body.kind),
                errors,
            });
        }
    };
    let mut captures = body.captures.clone();
    let mut extra_captures = Vec::new();
    if let Some(typed) = &typed {
        let referenced = referenced_jobs(&state, &caller, typed).await?;
        if let JobParams::Evaluate(p) = typed {
            // The truth is in the scored rectification's capture unless another one is named.
            if captures.is_empty()
                && let Some(job) = referenced.first()
            {
                captures = convert::job_captures(&job.params);
            }
            extra_captures.extend(p.reference);
        }
    }
    let mut problems = Vec::new();
    for id in captures.iter().chain(&extra_captures) {
        match state
            .store
            .capture_get(CaptureId(*id), caller.scope())
            .await
        {
            Ok(capture) if capture.state == CaptureState::Invalid => {
                problems.push(flyscan_api::ItemProblem {
                    path: id.to_string(),
                    message: "the capture failed validation".into(),
                })
            }
            Ok(capture) if capture.state == CaptureState::Unpacking => {
                problems.push(flyscan_api::ItemProblem {
                    path: id.to_string(),
                    message: "the capture's archive is still being unpacked: wait until the capture is open".into(),
                })
            }
            Ok(capture)
                if capture.state == CaptureState::Open && capture.validate_job.is_none() =>
            {
                problems.push(flyscan_api::ItemProblem {
                    path: id.to_string(),
                    message: "the capture is unfinished (its files are still being added)".into(),
                })
            }
            Ok(_) => {}
            Err(StoreError::NotFound { .. }) => problems.push(flyscan_api::ItemProblem {
                path: id.to_string(),
                message: "no such capture in this project".into(),
            }),
            Err(other) => return Err(other.into()),
        }
    }
    if !problems.is_empty() {
        return Err(ApiError::Invalid {
            detail: "some captures cannot be used".into(),
            errors: problems,
        });
    }
    // Stored as given (what `GET /v1/jobs/{id}` answers), with the captures the job reads.
    params.insert(
        CAPTURES.to_owned(),
        serde_json::Value::Array(captures.iter().map(|id| id.to_string().into()).collect()),
    );
    let mut create =
        flyscan_store::JobCreate::new(caller.project_id, body.kind.clone(), params.into());
    create.idempotency_key = key;
    create.max_active_in_project = state.limits.max_active_jobs_per_project;
    let created = state.store.job_create(create).await?;
    if !created.created && !created.same_request {
        return Err(ApiError::invalid(
            "this Idempotency-Key was used for a different request",
        ));
    }
    let status = if created.created {
        tracing::info!(job = %created.job.id, kind = %created.job.kind, "job queued");
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(convert::job(created.job))))
}

/// The jobs a new job reads (`align`'s `jobs`, `evaluate`'s `job`): each must be a succeeded
/// rectify job of the caller's project, else a 422 `invalid_params` naming it.
async fn referenced_jobs(
    state: &AppState,
    caller: &Caller,
    params: &JobParams,
) -> ApiResult<Vec<flyscan_store::Job>> {
    let (ids, field): (&[Uuid], &str) = match params {
        JobParams::Align(p) => (&p.jobs, "params.jobs"),
        JobParams::Evaluate(p) => (std::slice::from_ref(&p.job), "params.job"),
        _ => return Ok(Vec::new()),
    };
    let mut jobs = Vec::new();
    let mut errors = Vec::new();
    for &id in ids {
        let problem = match state.store.job_get(JobId(id), caller.scope()).await {
            Ok(job) if !is_rectify(&job) => {
                Some(format!("job {id} is a {} job, not rectify", job.kind))
            }
            Ok(job) if job.state != JobState::Succeeded => Some(format!(
                "job {id} is {}; only a succeeded rectify job has results",
                job.state
            )),
            Ok(job) => {
                jobs.push(job);
                None
            }
            Err(StoreError::NotFound { .. }) => Some(format!("no job {id} in this project")),
            Err(other) => return Err(other.into()),
        };
        if let Some(message) = problem {
            errors.push(flyscan_api::ItemProblem {
                path: field.to_owned(),
                message,
            });
        }
    }
    if errors.is_empty() {
        Ok(jobs)
    } else {
        Err(ApiError::InvalidParams {
            detail: "some referenced jobs cannot be used".into(),
            errors,
        })
    }
}

/// Whether a stored job is a rectification (its params read as rectify params).
fn is_rectify(job: &flyscan_store::Job) -> bool {
    matches!(
        JobParams::from_stored(&job.kind, &job.params),
        Some(Ok(JobParams::Rectify(_)))
    )
}

/// Jobs of the project, newest first, filtered by state, kind, parent, a capture they read
/// and when they were created (every filter applied by the database); `next_cursor` pages on.
#[utoipa::path(get, path = "/v1/jobs", tag = "jobs", params(JobListQuery),
    responses((status = 200, body = JobList, description = "OK"), (status = 400, body = Problem, content_type = "application/problem+json", description = "Bad request")))]
pub async fn list_jobs(
    State(state): State<AppState>,
    caller: Caller,
    Query(query): Query<JobListQuery>,
) -> ApiResult<Json<JobList>> {
    Ok(Json(super::job_query::page(&state, &caller, &query).await?))
}

/// A job's status. Its ETag changes with every change of the job: send it back in
/// `If-None-Match` to get a 304 while nothing changed.
#[utoipa::path(get, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = Uuid, Path), ("If-None-Match" = Option<String>, Header)),
    responses(
        (status = 200, body = Job, description = "The status", headers(("ETag" = String))),
        (status = 304, description = "Unchanged since the ETag given"),
        (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project"),
    ))]
pub async fn get_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let job = state.store.job_get(JobId(id), caller.scope()).await?;
    let etag = job.etag();
    let matches = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|value| {
            value
                .split(',')
                .map(|tag| tag.trim().trim_start_matches("W/"))
                .any(|tag| tag == etag || tag == "*")
        });
    let etag_value =
        HeaderValue::from_str(&etag).map_err(|_| ApiError::Internal("bad etag".into()))?;
    let mut response = if matches {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        Json(convert::job(job)).into_response()
    };
    response.headers_mut().insert(header::ETAG, etag_value);
    response
        .headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    Ok(response)
}

/// Lines of a job's log from line `offset`; read on from `next_offset`.
#[utoipa::path(get, path = "/v1/jobs/{id}/log", tag = "jobs", params(("id" = Uuid, Path), LogQuery),
    responses((status = 200, body = JobLog, description = "OK"), (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project")))]
pub async fn job_log(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
    Query(query): Query<LogQuery>,
) -> ApiResult<Json<JobLog>> {
    let job = state.store.job_get(JobId(id), caller.scope()).await?;
    let offset = i64::try_from(query.offset)
        .map_err(|_| ApiError::bad_request("bad_offset", "offset too large"))?;
    let limit = query.limit.unwrap_or(1000).clamp(1, 5000);
    let chunk = state.store.job_log_read(job.id, offset, limit).await?;
    Ok(Json(JobLog {
        lines: chunk
            .lines
            .into_iter()
            .map(|l| LogLine {
                seq: u64::try_from(l.seq).unwrap_or(0),
                attempt: u32::try_from(l.attempt).unwrap_or(0),
                at: l.at,
                line: l.line,
            })
            .collect(),
        next_offset: u64::try_from(chunk.next_offset).unwrap_or(query.offset),
    }))
}

/// Live events of a job (Server-Sent Events): an event `job` with the job's full status at
/// once and after every change, until the job ends.
#[utoipa::path(get, path = "/v1/jobs/{id}/events", tag = "jobs", params(("id" = Uuid, Path)),
    responses(
        (status = 200, content_type = "text/event-stream", description = "`event: job` with a Job as data, per change; `id` is the job's version"),
        (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project"),
        (status = 429, body = Problem, content_type = "application/problem+json", description = "The token has its maximum of event streams open (`limit` names it)"),
    ))]
pub async fn job_events(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    let notices = state.store.subscribe();
    let job = state.store.job_get(JobId(id), caller.scope()).await?;
    let permit = crate::streams::open(&state, &caller)?;
    let ended = crate::streams::ended(&state, &caller);
    let stream = futures_util::stream::unfold(
        EventState {
            state,
            caller,
            id: job.id,
            last_version: None,
            notices,
            done: false,
            _permit: permit,
        },
        next_event,
    );
    let stream = futures_util::StreamExt::take_until(stream, ended);
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}

struct EventState {
    state: AppState,
    caller: Caller,
    id: JobId,
    last_version: Option<i64>,
    notices: tokio::sync::broadcast::Receiver<Notice>,
    done: bool,
    /// Counts this stream against the token's cap until the stream is dropped.
    _permit: crate::state::EventStreamPermit,
}

async fn next_event(mut s: EventState) -> Option<(Result<Event, Infallible>, EventState)> {
    if s.done {
        return None;
    }
    loop {
        let job = match s.state.store.job_get(s.id, s.caller.scope()).await {
            Ok(job) => job,
            Err(error) => {
                tracing::warn!(job = %s.id, %error, "event stream cannot read the job");
                s.done = true;
                let event = Event::default()
                    .event("error")
                    .data("the job could not be read");
                return Some((Ok(event), s));
            }
        };
        if s.last_version != Some(job.version) {
            s.last_version = Some(job.version);
            s.done = job.state.is_terminal();
            let version = job.version;
            let body = serde_json::to_string(&convert::job(job)).unwrap_or_default();
            let event = Event::default()
                .event("job")
                .id(version.to_string())
                .data(body);
            return Some((Ok(event), s));
        }
        // Wait for a notice about this job, or poll.
        let deadline = tokio::time::Instant::now() + EVENT_POLL;
        loop {
            match tokio::time::timeout_at(deadline, s.notices.recv()).await {
                Err(_) => break,
                Ok(Ok(Notice::JobChanged { job_id })) if job_id == s.id => break,
                Ok(Ok(_)) => continue,
                Ok(Err(RecvError::Lagged(_))) => break,
                Ok(Err(RecvError::Closed)) => {
                    tokio::time::sleep_until(deadline).await;
                    break;
                }
            }
        }
    }
}

/// Cancels a job: a queued one at once, a running one as soon as its worker sees the
/// request (within seconds).
#[utoipa::path(post, path = "/v1/jobs/{id}/cancel", tag = "jobs", params(("id" = Uuid, Path)),
    responses(
        (status = 200, body = Job, description = "OK"),
        (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project"),
        (status = 409, body = Problem, content_type = "application/problem+json", description = "The job already ended"),
    ))]
pub async fn cancel_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<Json<Job>> {
    caller.require(Role::Uploader)?;
    let job = state
        .store
        .job_cancel(JobCancel {
            job_id: JobId(id),
            project_id: caller.scope(),
            reason: format!("cancelled by token {}", caller.token_id),
        })
        .await?;
    Ok(Json(convert::job(job)))
}

/// Queues a failed or cancelled job again.
#[utoipa::path(post, path = "/v1/jobs/{id}/retry", tag = "jobs", params(("id" = Uuid, Path)),
    responses(
        (status = 200, body = Job, description = "OK"),
        (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project"),
        (status = 409, body = Problem, content_type = "application/problem+json", description = "The job is not failed or cancelled"),
    ))]
pub async fn retry_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<Json<Job>> {
    caller.require(Role::Uploader)?;
    let job = state
        .store
        .job_retry(JobRetry {
            job_id: JobId(id),
            project_id: caller.scope(),
            extra_attempts: None,
        })
        .await?;
    Ok(Json(convert::job(job)))
}

/// Deletes a finished job (admin) with its artifacts, checkpoints, logs and every object its
/// attempts wrote, and its child jobs with theirs. A job that has not finished, or that a job
/// not yet finished reads, is a 409.
#[utoipa::path(delete, path = "/v1/jobs/{id}", tag = "jobs", params(("id" = Uuid, Path)),
    responses(
        (status = 204, description = "Deleted, with its artifacts"),
        (status = 403, body = Problem, content_type = "application/problem+json", description = "The role does not allow this"),
        (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project"),
        (status = 409, body = Problem, content_type = "application/problem+json", description = "Not finished, or in use by a job that has not finished (code `in_use`)"),
    ))]
pub async fn delete_job(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<StatusCode> {
    caller.require(Role::Admin)?;
    let deleted = match state.store.job_delete(JobId(id), caller.scope()).await {
        Ok(deleted) => deleted,
        Err(flyscan_store::StoreError::Conflict(detail)) => {
            return Err(ApiError::conflict("in_use", detail));
        }
        Err(other) => return Err(other.into()),
    };
    // A delete that fails is recorded and retried by the maintenance.
    let targets: Vec<_> = deleted
        .iter()
        .flat_map(|job| flyscan_store::purge::job_targets(*job))
        .collect();
    flyscan_store::purge::purge(state.store.as_ref(), &state.blobs, &targets).await;
    tracing::info!(job = %id, jobs = deleted.len(), "job deleted");
    Ok(StatusCode::NO_CONTENT)
}
