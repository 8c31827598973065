//! `/v1/me`: the caller's project and role, read from its token (any role).

use axum::Json;
use axum::extract::State;
use flyscan_api::{Me, Problem};
use utoipa_axum::{router::OpenApiRouter, routes};

use crate::auth::Caller;
use crate::convert;
use crate::error::ApiResult;
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(get_me))
}

/// The project and role of the token sent, so a client can show what the role may do.
#[utoipa::path(get, path = "/v1/me", tag = "projects",
    responses((status = 200, body = Me, description = "OK"), (status = 401, body = Problem, content_type = "application/problem+json", description = "No or unknown token")))]
pub async fn get_me(State(state): State<AppState>, caller: Caller) -> ApiResult<Json<Me>> {
    let project = state.store.project_get(caller.project_id).await?;
    Ok(Json(Me {
        project: convert::project(project),
        role: caller.role,
        token_id: caller.token_id.0,
    }))
}
