//! The reading side of `GET /v1/jobs`: the store pages the project's jobs newest first by
//! state, kind and parent; the filters it does not index (a capture the job reads, a window
//! of creation time) are applied here over a bounded scan of the store's pages, so a page may
//! come back short with a `next_cursor` to read on from.

use flyscan_api::{JobList, JobListQuery};
use flyscan_store::JobId;

use crate::auth::Caller;
use crate::convert;
use crate::error::{ApiError, ApiResult};
use crate::state::AppState;

/// Most jobs one request examines for the capture and time filters.
const MAX_SCANNED: usize = 2000;

/// One page of the caller's jobs that match `query`.
pub async fn page(state: &AppState, caller: &Caller, query: &JobListQuery) -> ApiResult<JobList> {
    let limit = query.limit.unwrap_or(50).clamp(1, 200);
    let mut before = match &query.cursor {
        None => None,
        Some(cursor) => Some(cursor.parse::<JobId>().map_err(|_| {
            ApiError::bad_request("bad_cursor", "cursor is not one this server gave")
        })?),
    };
    let filtered =
        query.capture.is_some() || query.created_after.is_some() || query.created_before.is_some();
    let mut jobs = Vec::new();
    let mut scanned = 0usize;
    loop {
        let page = state
            .store
            .job_list(flyscan_store::JobList {
                project_id: caller.project_id,
                state: query.state,
                kind: query.kind.clone(),
                parent_id: query.parent.map(JobId),
                limit: if filtered { 200 } else { limit },
                before,
            })
            .await?;
        if !filtered {
            return Ok(JobList {
                jobs: page.items.into_iter().map(convert::job).collect(),
                next_cursor: page.next.map(|id| id.to_string()),
            });
        }
        let more = page.next.is_some();
        // Past the cap the scan stops where it is, and the cursor reads on from there.
        for job in page.items {
            scanned += 1;
            before = Some(job.id);
            // Newest first: once older than the window, nothing after can match.
            if query
                .created_after
                .is_some_and(|after| job.created_at < after)
            {
                return Ok(JobList {
                    jobs,
                    next_cursor: None,
                });
            }
            let in_window = query.created_before.is_none_or(|end| job.created_at < end);
            let reads_capture = query
                .capture
                .is_none_or(|id| convert::job_captures(&job.params).contains(&id));
            if in_window && reads_capture {
                jobs.push(convert::job(job));
                if jobs.len() == limit as usize {
                    return Ok(JobList {
                        jobs,
                        next_cursor: before.map(|id| id.to_string()),
                    });
                }
            }
            if scanned >= MAX_SCANNED {
                return Ok(JobList {
                    jobs,
                    next_cursor: before.map(|id| id.to_string()),
                });
            }
        }
        if !more {
            return Ok(JobList {
                jobs,
                next_cursor: None,
            });
        }
    }
}
