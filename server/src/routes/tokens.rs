//! `/v1/tokens`: API tokens of the caller's project (admin only). Secrets are shown once, in
//! the creation answer; the store keeps only their hashes.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use flyscan_api::{Problem, Role, TokenCreate, TokenCreated, TokenList};
use flyscan_store::TokenId;
use utoipa_axum::{router::OpenApiRouter, routes};
use uuid::Uuid;

use crate::auth::Caller;
use crate::convert;
use crate::error::{ApiError, ApiResult};
use crate::state::AppState;

/// Longest lifetime a token can be given (ten years).
const MAX_TOKEN_LIFETIME_S: u64 = 10 * 366 * 24 * 3600;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_tokens, create_token))
        .routes(routes!(revoke_token))
}

/// The project's live tokens (admin).
#[utoipa::path(get, path = "/v1/tokens", tag = "tokens",
    responses((status = 200, body = TokenList, description = "OK"), (status = 403, body = Problem, content_type = "application/problem+json", description = "The role does not allow this")))]
pub async fn list_tokens(
    State(state): State<AppState>,
    caller: Caller,
) -> ApiResult<Json<TokenList>> {
    caller.require(Role::Admin)?;
    let tokens = state.store.token_list(caller.project_id).await?;
    Ok(Json(TokenList {
        tokens: tokens
            .into_iter()
            .filter(|t| t.revoked_at.is_none())
            .map(convert::token)
            .collect(),
    }))
}

/// Creates a token in the caller's project (admin), optionally expiring; the secret is in
/// this answer only.
#[utoipa::path(post, path = "/v1/tokens", tag = "tokens", request_body = TokenCreate,
    responses((status = 201, body = TokenCreated, description = "Created"), (status = 403, body = Problem, content_type = "application/problem+json", description = "The role does not allow this")))]
pub async fn create_token(
    State(state): State<AppState>,
    caller: Caller,
    Json(body): Json<TokenCreate>,
) -> ApiResult<(StatusCode, Json<TokenCreated>)> {
    caller.require(Role::Admin)?;
    if body.name.chars().count() > 200 {
        return Err(ApiError::invalid("a token name has at most 200 characters"));
    }
    let expires_at = match body.expires_in_s {
        None => None,
        Some(seconds) if (1..=MAX_TOKEN_LIFETIME_S).contains(&seconds) => {
            Some(state.store.now() + chrono::Duration::seconds(seconds as i64))
        }
        Some(_) => {
            return Err(ApiError::invalid(format!(
                "expires_in_s is 1 to {MAX_TOKEN_LIFETIME_S} seconds"
            )));
        }
    };
    let token = state
        .store
        .token_create(flyscan_store::TokenCreate {
            project_id: caller.project_id,
            role: body.role,
            label: body.name,
            expires_at,
        })
        .await?;
    tracing::info!(token = %token.token.id, role = body.role.as_str(), "token created");
    Ok((
        StatusCode::CREATED,
        Json(TokenCreated {
            token: token.secret,
            info: convert::token(token.token),
        }),
    ))
}

/// Revokes a token of the caller's project (admin); its open event streams end.
#[utoipa::path(delete, path = "/v1/tokens/{id}", tag = "tokens", params(("id" = Uuid, Path)),
    responses((status = 204, description = "Revoked"), (status = 404, body = Problem, content_type = "application/problem+json", description = "Not found in the caller's project")))]
pub async fn revoke_token(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<Uuid>,
) -> ApiResult<StatusCode> {
    caller.require(Role::Admin)?;
    state
        .store
        .token_revoke(TokenId(id), caller.scope())
        .await?;
    state.token_revoked(TokenId(id));
    Ok(StatusCode::NO_CONTENT)
}
