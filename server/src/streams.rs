//! Long-lived responses (Server-Sent Events): the cap on open streams per token, answered
//! with a problem document naming the limit, and when a stream ends: the server shutting down
//! ([`crate::AppState::shutting_down`]), so that a stream never holds a shutdown up, or its
//! token becoming invalid (revoked, expired), so that a revoked token stops reading at once
//! rather than when its client leaves.

use std::time::Duration;

use axum::http::StatusCode;
use flyscan_store::{ProjectId, Store, TokenId};
use tokio::sync::broadcast::error::RecvError;

use crate::auth::Caller;
use crate::error::ApiError;
use crate::state::{AppState, EventStreamPermit};

/// Opens one event stream for the caller's token, or refuses it (429) when the token has
/// its maximum open. Keep the permit inside the stream: dropping it closes the stream's slot.
pub fn open(state: &AppState, caller: &Caller) -> Result<EventStreamPermit, ApiError> {
    state.open_event_stream(caller.token_id).map_err(|max| {
        ApiError::over_limit(
            StatusCode::TOO_MANY_REQUESTS,
            "too_many_streams",
            "max_event_streams_per_token",
            max as u64,
            format!("this token has its maximum of {max} event streams open; close one first"),
        )
    })
}

/// Resolves when a stream of `caller` must end: the server shuts down; its token is revoked
/// through this server (at once), or through another (at the next check, every
/// `limits.token_recheck`); or the token expires (at its expiry time).
pub fn ended(
    state: &AppState,
    caller: &Caller,
) -> impl std::future::Future<Output = ()> + Send + 'static + use<> {
    let shutdown = state.shutting_down();
    let mut revocations = state.revocations();
    let store = state.store.clone();
    let (token, project) = (caller.token_id, caller.project_id);
    let every = state.limits.token_recheck;
    async move {
        let revoked_here = async {
            loop {
                match revocations.recv().await {
                    Ok(revoked) if revoked == token => return,
                    Ok(_) => {}
                    // Missed announcements: the database check below decides.
                    Err(RecvError::Lagged(_)) => {}
                    Err(RecvError::Closed) => std::future::pending::<()>().await,
                }
            }
        };
        let invalid = async {
            loop {
                match token_valid_for(&*store, project, token).await {
                    Some(left) => tokio::time::sleep(left.min(every)).await,
                    None => return,
                }
            }
        };
        tokio::select! {
            _ = shutdown => {}
            _ = revoked_here => {}
            _ = invalid => {}
        }
    }
}

/// How much longer the token is valid (`Duration::MAX` without expiry); None once it is
/// revoked, expired or gone. A database error counts as valid (the next check decides).
async fn token_valid_for(
    store: &dyn Store,
    project: ProjectId,
    token: TokenId,
) -> Option<Duration> {
    let tokens = match store.token_list(project).await {
        Ok(tokens) => tokens,
        Err(error) => {
            tracing::warn!(%error, "an event stream could not check its token");
            return Some(Duration::MAX);
        }
    };
    let t = tokens.into_iter().find(|t| t.id == token)?;
    if t.revoked_at.is_some() {
        return None;
    }
    match t.expires_at {
        None => Some(Duration::MAX),
        Some(at) => {
            let left = (at - store.now()).to_std().ok()?;
            (!left.is_zero()).then_some(left)
        }
    }
}
