//! `/v1/projects`: the caller's project, and creating new ones (the operator only; the answer
//! carries the new project's first admin token).

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use flyscan_api::{
    Problem, Project, ProjectCreate, ProjectCreated, ProjectList, Role, TokenCreated,
};
use flyscan_store::{ProjectId, TokenCreate};
use utoipa_axum::{router::OpenApiRouter, routes};
use uuid::Uuid;

use crate::auth::{Caller, Operator};
use crate::convert;
use crate::error::{ApiError, ApiResult};
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_projects, create_project))
        .routes(routes!(get_project))
}

/// The projects the token sees: its own.
#[utoipa::path(get, path = "/v1/projects", tag = "projects",
    responses((status = 200, body = ProjectList, description = "OK"), (status = 401, body = Problem, content_type = "application/problem+json", description = "No or unknown token")))]
pub async fn list_projects(
    State(state): State<AppState>,
    caller: Caller,
) -> ApiResult<Json<ProjectList>> {
    let project = state.store.project_get(caller.project_id).await?;
    Ok(Json(ProjectList {
        projects: vec![convert::project(project)],
    }))
}

/// Creates a project and its first admin token. Needs the operator credential (the server's
/// `FLYSCAN_OPERATOR_TOKEN` as the bearer token): a project's token, even an admin's, can
/// neither create projects nor learn which names other tenants use.
#[utoipa::path(post, path = "/v1/projects", tag = "projects", request_body = ProjectCreate,
    responses(
        (status = 201, body = ProjectCreated, description = "Created"),
        (status = 401, body = Problem, content_type = "application/problem+json", description = "No or unknown token"),
        (status = 403, body = Problem, content_type = "application/problem+json", description = "Not the operator credential"),
        (status = 409, body = Problem, content_type = "application/problem+json", description = "The name is taken"),
        (status = 422, body = Problem, content_type = "application/problem+json", description = "Unacceptable content"),
    ))]
pub async fn create_project(
    State(state): State<AppState>,
    _operator: Operator,
    Json(body): Json<ProjectCreate>,
) -> ApiResult<(StatusCode, Json<ProjectCreated>)> {
    let name = body.name.trim();
    if name.is_empty() || name.chars().count() > 100 || name.chars().any(char::is_control) {
        return Err(ApiError::invalid(
            "a project name has 1–100 printable characters",
        ));
    }
    let project = state.store.project_create(name).await?;
    let token = state
        .store
        .token_create(TokenCreate {
            project_id: project.id,
            role: Role::Admin,
            label: "created by the operator".into(),
            expires_at: None,
        })
        .await?;
    tracing::info!(project = %project.id, "project created by the operator");
    Ok((
        StatusCode::CREATED,
        Json(ProjectCreated {
            project: convert::project(project),
            token: TokenCreated {
                token: token.secret,
                info: convert::token(token.token),
            },
        }),
    ))
}

/// One project (only the caller's own exists for it).
#[utoipa::path(get, path = "/v1/projects/{id}", tag = "projects", params(("id" = Uuid, Path)),
    responses((status = 200, body = Project, description = "OK"), (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project")))]
pub async fn get_project(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<Json<Project>> {
    if ProjectId(id) != caller.project_id {
        return Err(ApiError::NotFound(format!("project {id} not found")));
    }
    Ok(Json(convert::project(
        state.store.project_get(caller.project_id).await?,
    )))
}
