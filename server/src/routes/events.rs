//! `/v1/events`: the project's job changes as one Server-Sent Events stream, so a dashboard
//! (or a script) watching many jobs holds one connection instead of one per job. It reuses
//! the per-job stream's machinery: the store's notices wake it, and a periodic re-read of the
//! project's newest jobs catches changes made by processes this one hears nothing from
//! (SQLite with out-of-process workers). Every read is scoped by the caller's project, so a
//! notice about another project's job is dropped unseen.

use std::collections::HashMap;
use std::convert::Infallible;
use std::time::Duration;

use axum::extract::State;
use axum::response::sse::{Event, KeepAlive, Sse};
use flyscan_api::Problem;
use flyscan_store::{JobId, Notice, StoreError};
use futures_util::Stream;
use tokio::sync::broadcast::error::RecvError;
use utoipa_axum::{router::OpenApiRouter, routes};

use crate::auth::Caller;
use crate::convert;
use crate::error::ApiResult;
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(project_events))
}

/// How often the stream re-reads the project's newest jobs without a notice.
const EVENT_POLL: Duration = Duration::from_secs(1);
/// How many of the newest jobs each re-read compares.
const POLL_WINDOW: u32 = 100;
/// Most job versions remembered per stream (older entries are forgotten first).
const MAX_KNOWN: usize = 5000;

/// Live changes of the caller's project's jobs (Server-Sent Events): an event `job` with the
/// job's full status each time one is created or changes (state, stage, progress, log,
/// cancel request); `id` is `<job id>:<version>`. Jobs that exist when the stream opens are
/// not sent until they change: list them with `GET /v1/jobs` after the stream opened. Any
/// role may read it; jobs of other projects never appear.
#[utoipa::path(get, path = "/v1/events", tag = "jobs",
    responses(
        (status = 200, content_type = "text/event-stream", description = "`event: job` with a Job as data, per change of any job of the project"),
        (status = 401, body = Problem, content_type = "application/problem+json", description = "No or unknown token"),
        (status = 429, body = Problem, content_type = "application/problem+json", description = "The token has its maximum of event streams open"),
    ))]
pub async fn project_events(
    State(state): State<AppState>,
    caller: Caller,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    let notices = state.store.subscribe();
    let permit = crate::streams::open(&state, &caller)?;
    let ended = crate::streams::ended(&state, &caller);
    let mut known = HashMap::new();
    // The versions as the stream opens: changes after this point are sent.
    for job in newest_jobs(&state, &caller).await? {
        known.insert(job.id, job.version);
    }
    let stream = futures_util::stream::unfold(
        Watch {
            state,
            caller,
            known,
            pending: Vec::new(),
            notices,
            next_poll: tokio::time::Instant::now() + EVENT_POLL,
            _permit: permit,
        },
        next_event,
    );
    let stream = futures_util::StreamExt::take_until(stream, ended);
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}

async fn newest_jobs(
    state: &AppState,
    caller: &Caller,
) -> Result<Vec<flyscan_store::Job>, StoreError> {
    let page = state
        .store
        .job_list(flyscan_store::JobList::of_project(
            caller.project_id,
            POLL_WINDOW,
        ))
        .await?;
    Ok(page.items)
}

struct Watch {
    state: AppState,
    caller: Caller,
    /// The last version sent (or seen at the start) per job.
    known: HashMap<JobId, i64>,
    /// Changed jobs found but not sent yet, sent oldest change first.
    pending: Vec<flyscan_store::Job>,
    notices: tokio::sync::broadcast::Receiver<Notice>,
    next_poll: tokio::time::Instant,
    /// This stream's slot among its token's open streams.
    _permit: crate::state::EventStreamPermit,
}

impl Watch {
    /// Queues `job` if it changed since it was last sent.
    fn offer(&mut self, job: flyscan_store::Job) {
        if self.known.get(&job.id) == Some(&job.version) {
            return;
        }
        if self.known.len() >= MAX_KNOWN {
            self.known.clear();
        }
        self.known.insert(job.id, job.version);
        self.pending.retain(|p| p.id != job.id);
        self.pending.push(job);
    }

    /// Re-reads the project's newest jobs.
    async fn poll(&mut self) {
        match newest_jobs(&self.state, &self.caller).await {
            Ok(jobs) => {
                // Oldest first, so a parent created before its children is sent first.
                for job in jobs.into_iter().rev() {
                    self.offer(job);
                }
            }
            Err(error) => tracing::warn!(%error, "project event stream cannot list jobs"),
        }
    }

    /// Reads one job a notice named; another project's job reads as NotFound and is dropped.
    async fn read(&mut self, id: JobId) {
        match self.state.store.job_get(id, self.caller.scope()).await {
            Ok(job) => self.offer(job),
            Err(StoreError::NotFound { .. }) => {}
            Err(error) => {
                tracing::warn!(job = %id, %error, "project event stream cannot read a job")
            }
        }
    }
}

async fn next_event(mut w: Watch) -> Option<(Result<Event, Infallible>, Watch)> {
    loop {
        if !w.pending.is_empty() {
            let job = w.pending.remove(0);
            let id = format!("{}:{}", job.id, job.version);
            let body = serde_json::to_string(&convert::job(job)).unwrap_or_default();
            let event = Event::default().event("job").id(id).data(body);
            return Some((Ok(event), w));
        }
        match tokio::time::timeout_at(w.next_poll, w.notices.recv()).await {
            Ok(Ok(Notice::JobChanged { job_id })) => w.read(job_id).await,
            Ok(Ok(Notice::JobQueued { .. })) => {}
            Ok(Err(RecvError::Lagged(_))) => {
                w.poll().await;
                w.next_poll = tokio::time::Instant::now() + EVENT_POLL;
            }
            Ok(Err(RecvError::Closed)) => {
                tokio::time::sleep_until(w.next_poll).await;
                w.poll().await;
                w.next_poll = tokio::time::Instant::now() + EVENT_POLL;
            }
            Err(_) => {
                w.poll().await;
                w.next_poll = tokio::time::Instant::now() + EVENT_POLL;
            }
        }
    }
}
