//! `/v1/signin-codes`: one-time sign-in links for the dashboard. A client holding a token
//! (`flyscan demo`) asks for a code; a browser opening `/#signin=<code>` trades it, once and
//! within minutes, for that token, which it then keeps in the tab's session storage. The token
//! itself is never in a URL. Codes live in this server's memory only (a code asked of one
//! server of a scaled-out deployment is redeemed at the same one, or asked for again).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::{Extension, Json};
use flyscan_api::{Problem, SignInCode, SignInToken};
use utoipa_axum::{router::OpenApiRouter, routes};

use crate::auth::Caller;
use crate::error::{ApiError, ApiResult};
use crate::state::AppState;

/// How long a code may wait to be used.
pub const CODE_LIFETIME: Duration = Duration::from_secs(10 * 60);
/// Most codes waiting at once (the oldest are dropped first).
const MAX_CODES: usize = 1000;

/// The codes waiting to be used, each with the token it stands for and its deadline.
#[derive(Default)]
pub struct Codes(Mutex<HashMap<String, (String, Instant)>>);

impl Codes {
    fn issue(&self, secret: String) -> (String, Instant) {
        let code = format!(
            "{}{}",
            uuid::Uuid::new_v4().simple(),
            uuid::Uuid::new_v4().simple()
        );
        let deadline = Instant::now() + CODE_LIFETIME;
        let mut codes = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        codes.retain(|_, (_, until)| *until > now);
        if codes.len() >= MAX_CODES
            && let Some(oldest) = codes
                .iter()
                .min_by_key(|(_, (_, until))| *until)
                .map(|(k, _)| k.clone())
        {
            codes.remove(&oldest);
        }
        codes.insert(code.clone(), (secret, deadline));
        (code, deadline)
    }

    /// The token of a live code, which is used up by this call.
    fn redeem(&self, code: &str) -> Option<String> {
        let mut codes = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let (secret, until) = codes.remove(code)?;
        (until > Instant::now()).then_some(secret)
    }
}

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_code))
        .routes(routes!(redeem_code))
        .layer(Extension(Arc::new(Codes::default())))
}

/// A one-time code that signs a browser in as the token of this request: open
/// `/#signin=<code>` within ten minutes. Any role.
#[utoipa::path(post, path = "/v1/signin-codes", tag = "projects",
    responses(
        (status = 201, body = SignInCode, description = "Issued"),
        (status = 401, body = Problem, content_type = "application/problem+json", description = "No or unknown token"),
    ))]
pub async fn create_code(
    Extension(codes): Extension<Arc<Codes>>,
    _caller: Caller,
    headers: HeaderMap,
) -> ApiResult<(StatusCode, Json<SignInCode>)> {
    // The extractor above checked the token; this is its secret.
    let secret = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split_once(' ').map(|(_, s)| s.trim().to_owned()))
        .ok_or_else(|| ApiError::Unauthorized("send `Authorization: Bearer <token>`".into()))?;
    let (code, deadline) = codes.issue(secret);
    let left = deadline.saturating_duration_since(Instant::now());
    let expires_at = chrono::Utc::now()
        + chrono::Duration::from_std(left).unwrap_or_else(|_| chrono::Duration::zero());
    Ok((StatusCode::CREATED, Json(SignInCode { code, expires_at })))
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
    Extension(codes): Extension<Arc<Codes>>,
    Path(code): Path<String>,
) -> ApiResult<Json<SignInToken>> {
    let token = codes.redeem(&code).ok_or_else(|| {
        ApiError::NotFound("this sign-in code is unknown, used or expired".into())
    })?;
    // A token revoked since the code was issued signs nobody in.
    state
        .store
        .token_authenticate(&token)
        .await
        .map_err(|_| ApiError::NotFound("this sign-in code is unknown, used or expired".into()))?;
    Ok(Json(SignInToken { token }))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_code_is_redeemed_once() {
        let codes = Codes::default();
        let (code, _) = codes.issue("secret".into());
        assert_eq!(code.len(), 64);
        assert_eq!(codes.redeem(&code).as_deref(), Some("secret"));
        assert_eq!(codes.redeem(&code), None);
        assert_eq!(codes.redeem("nope"), None);
    }
}
