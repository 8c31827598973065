//! The reading side of `GET /v1/jobs`: the query's filters (state, kind, parent, a capture the
//! job reads, a window of creation time) and its cursor, handed to the store, which applies
//! them all in SQL.

use flyscan_api::{JobList, JobListQuery};
use flyscan_store::{CaptureId, JobId};

use crate::auth::Caller;
use crate::convert;
use crate::error::{ApiError, ApiResult};
use crate::state::AppState;

/// One page of the caller's jobs that match `query`.
pub async fn page(state: &AppState, caller: &Caller, query: &JobListQuery) -> ApiResult<JobList> {
    let before = match &query.cursor {
        None => None,
        Some(cursor) => Some(cursor.parse::<JobId>().map_err(|_| {
            ApiError::bad_request("bad_cursor", "cursor is not one this server gave")
        })?),
    };
    let page = state
        .store
        .job_list(flyscan_store::JobList {
            project_id: caller.project_id,
            state: query.state,
            kind: query.kind.clone(),
            parent_id: query.parent.map(JobId),
            capture: query.capture.map(CaptureId),
            created_after: query.created_after,
            created_before: query.created_before,
            limit: query.limit.unwrap_or(50).clamp(1, 200),
            before,
        })
        .await?;
    Ok(JobList {
        jobs: page.items.into_iter().map(convert::job).collect(),
        next_cursor: page.next.map(|id| id.to_string()),
    })
}
