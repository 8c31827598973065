//! `/v1/signin-codes`: one-time sign-in links for the dashboard. A client holding a token
//! (`flyscan demo`) asks for a code; a browser opening `/#signin=<code>` trades it, once and
//! within minutes, for that token, which it then keeps in the tab's session storage. The token
//! itself is never in a URL. Codes live in the database (the store's `signin_code_*`), so a
//! code asked of one server of a scaled-out deployment is traded at any other, exactly once.

use std::time::Duration;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use flyscan_api::{Problem, SignInCode, SignInToken};
use flyscan_store::StoreError;
use utoipa_axum::{router::OpenApiRouter, routes};

use crate::auth::Caller;
use crate::error::{ApiError, ApiResult};
use crate::state::AppState;

/// How long a code may wait to be used.
pub const CODE_LIFETIME: Duration = Duration::from_secs(10 * 60);

const UNKNOWN_CODE: &str = "this sign-in code is unknown, used or expired";

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_code))
        .routes(routes!(redeem_code))
}

/// A one-time code that signs a browser in as the token of this request: open
/// `/#signin=<code>` within ten minutes. Any role.
#[utoipa::path(post, path = "/v1/signin-codes", tag = "projects",
    responses(
        (status = 201, body = SignInCode, description = "Issued"),
        (status = 401, body = Problem, content_type = "application/problem+json", description = "No or unknown token"),
    ))]
pub async fn create_code(
    State(state): State<AppState>,
    _caller: Caller,
    headers: HeaderMap,
) -> ApiResult<(StatusCode, Json<SignInCode>)> {
    // The extractor above checked the token; this is its secret.
    let secret = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split_once(' ').map(|(_, s)| s.trim().to_owned()))
        .ok_or_else(|| ApiError::Unauthorized("send `Authorization: Bearer <token>`".into()))?;
    let issued = state
        .store
        .signin_code_issue(&secret, CODE_LIFETIME)
        .await?;
    Ok((
        StatusCode::CREATED,
        Json(SignInCode {
            code: issued.code,
            expires_at: issued.expires_at,
        }),
    ))
}

/// Trades a code for the token it stands for, once. No token needed: the code is the proof.
#[utoipa::path(post, path = "/v1/signin-codes/{code}", tag = "projects", security(()),
    params(("code" = String, Path)),
    responses(
        (status = 200, body = SignInToken, description = "The token"),
        (status = 404, body = Problem, content_type = "application/problem+json", description = "Unknown, used or expired code"),
    ))]
pub async fn redeem_code(
    State(state): State<AppState>,
    Path(code): Path<String>,
) -> ApiResult<Json<SignInToken>> {
    let unknown = |e: StoreError| match e {
        StoreError::NotFound { .. } => ApiError::NotFound(UNKNOWN_CODE.into()),
        other => other.into(),
    };
    let token = state
        .store
        .signin_code_redeem(&code)
        .await
        .map_err(unknown)?;
    // A token revoked since the code was issued signs nobody in.
    state
        .store
        .token_authenticate(&token)
        .await
        .map_err(unknown)?;
    Ok(Json(SignInToken { token }))
}
