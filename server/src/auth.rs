//! Authentication as an extractor: `Authorization: Bearer <token>` becomes the caller's
//! project and role. Handlers take [`Caller`] and call [`Caller::require`]; a token only ever
//! sees its own project, because every store call is scoped by `caller.project_id`.

use axum::extract::FromRequestParts;
use axum::http::header;
use axum::http::request::Parts;
use flyscan_api::Role;
use flyscan_store::{Principal, ProjectId, StoreError, TokenId};

use crate::error::ApiError;
use crate::state::AppState;

/// The authenticated caller of a request.
#[derive(Debug, Clone)]
pub struct Caller {
    pub token_id: TokenId,
    pub project_id: ProjectId,
    pub project_name: String,
    pub role: Role,
}

impl Caller {
    /// Refuses the request (403) unless the caller's role includes `needed`.
    pub fn require(&self, needed: Role) -> Result<(), ApiError> {
        if self.role.allows(needed) {
            Ok(())
        } else {
            Err(ApiError::Forbidden(format!(
                "this needs the {} role; the token has {}",
                needed.as_str(),
                self.role.as_str()
            )))
        }
    }

    /// The project scope passed to every store read.
    pub fn scope(&self) -> Option<ProjectId> {
        Some(self.project_id)
    }
}

/// The bearer secret of a request (401 when there is none).
fn bearer(parts: &Parts) -> Result<&str, ApiError> {
    let value = parts
        .headers
        .get(header::AUTHORIZATION)
        .ok_or_else(|| ApiError::Unauthorized("send `Authorization: Bearer <token>`".into()))?;
    let text = value
        .to_str()
        .map_err(|_| ApiError::Unauthorized("the Authorization header is not text".into()))?;
    let secret = text
        .strip_prefix("Bearer ")
        .or_else(|| text.strip_prefix("bearer "))
        .map(str::trim)
        .filter(|secret| !secret.is_empty())
        .ok_or_else(|| ApiError::Unauthorized("the Authorization scheme must be Bearer".into()))?;
    if secret.len() > 256 {
        return Err(ApiError::Unauthorized("unknown or revoked token".into()));
    }
    Ok(secret)
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let secret = bearer(parts)?;
        let principal: Principal = match state.store.token_authenticate(secret).await {
            Ok(principal) => principal,
            Err(StoreError::NotFound { .. }) => {
                return Err(ApiError::Unauthorized(
                    "unknown, expired or revoked token".into(),
                ));
            }
            Err(other) => return Err(other.into()),
        };
        if let Some(limit) = &state.rate_limit {
            limit.check(principal.token_id)?;
        }
        Ok(Caller {
            token_id: principal.token_id,
            project_id: principal.project_id,
            project_name: principal.project_name,
            role: principal.role,
        })
    }
}

/// The operator, authenticated by the server's operator credential
/// (`FLYSCAN_OPERATOR_TOKEN`): operations across projects (creating projects, the queue in
/// `/metrics`). A project's token is refused (403) however high its role.
#[derive(Debug, Clone, Copy)]
pub struct Operator;

impl FromRequestParts<AppState> for Operator {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let secret = bearer(parts)?;
        if let Some(operator) = &state.limits.operator
            && operator.matches(secret)
        {
            return Ok(Operator);
        }
        // A project token gets 403 (it is known, it may not do this); anything else 401.
        match state.store.token_authenticate(secret).await {
            Ok(_) => Err(ApiError::Forbidden(if state.limits.operator.is_some() {
                "this needs the operator credential, not a project's token".into()
            } else {
                "this needs the operator credential, and this server has none configured \
                 (FLYSCAN_OPERATOR_TOKEN)"
                    .into()
            })),
            Err(StoreError::NotFound { .. }) => Err(ApiError::Unauthorized(
                "unknown, expired or revoked token".into(),
            )),
            Err(other) => Err(other.into()),
        }
    }
}

/// The operator if the request carries the operator credential, else None (never a refusal).
pub struct MaybeOperator(pub Option<Operator>);

impl FromRequestParts<AppState> for MaybeOperator {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &AppState,
    ) -> Result<Self, std::convert::Infallible> {
        let found = bearer(parts)
            .ok()
            .zip(state.limits.operator.as_ref())
            .is_some_and(|(secret, operator)| operator.matches(secret));
        Ok(MaybeOperator(found.then_some(Operator)))
    }
}
