//! Long-lived responses (Server-Sent Events): the cap on open streams per token, answered
//! with a problem document naming the limit. Each stream also ends when the server shuts
//! down ([`crate::AppState::shutting_down`]), so that a stream never holds a shutdown up.

use axum::http::StatusCode;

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
