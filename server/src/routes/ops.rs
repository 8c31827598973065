//! Operations endpoints: liveness, readiness (database and object store answer), Prometheus
//! metrics, and the OpenAPI document generated from the routes.

use std::sync::Arc;

use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};
use flyscan_api::Health;
use utoipa_axum::{router::OpenApiRouter, routes};

use crate::auth::MaybeOperator;
use crate::error::ApiError;
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
        .routes(routes!(openapi_json))
}

/// The process is up.
#[utoipa::path(get, path = "/healthz", tag = "ops", security(()), responses((status = 200, body = Health, description = "OK")))]
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok".into(),
        checks: Default::default(),
    })
}

/// The database and the object store answer (503 otherwise).
#[utoipa::path(get, path = "/readyz", tag = "ops", security(()),
    responses((status = 200, body = Health, description = "OK"), (status = 503, body = Health, description = "Unavailable")))]
pub async fn readyz(State(state): State<AppState>) -> (StatusCode, Json<Health>) {
    let mut checks = std::collections::BTreeMap::new();
    let database = state.store.ping().await;
    let objects = state.blobs.head("readyz-probe").await;
    let mut ok = true;
    match database {
        Ok(()) => checks.insert("database".into(), "ok".into()),
        Err(error) => {
            tracing::warn!(%error, "readiness: database");
            ok = false;
            checks.insert("database".into(), "unavailable".into())
        }
    };
    match objects {
        Ok(_) => checks.insert("objects".into(), "ok".into()),
        Err(error) => {
            tracing::warn!(%error, "readiness: object store");
            ok = false;
            checks.insert("objects".into(), "unavailable".into())
        }
    };
    let status = if ok {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    let health = Health {
        status: if ok { "ok" } else { "unavailable" }.into(),
        checks,
    };
    (status, Json(health))
}

/// Prometheus metrics: this process's requests and upload bytes; with the operator
/// credential as the bearer token also the queue of every project (depth, jobs by kind and
/// state, stage durations). Without it the answer counts nothing of other tenants; with an
/// operator credential configured, a request without it is refused.
#[utoipa::path(get, path = "/metrics", tag = "ops", security((), ("bearer" = [])),
    responses(
        (status = 200, content_type = "text/plain", description = "Prometheus text format"),
        (status = 401, body = flyscan_api::Problem, content_type = "application/problem+json", description = "An operator credential is configured and the request does not carry it"),
    ))]
pub async fn metrics(
    State(state): State<AppState>,
    MaybeOperator(operator): MaybeOperator,
) -> Result<Response, ApiError> {
    if operator.is_none() && state.limits.operator.is_some() {
        return Err(ApiError::Unauthorized(
            "/metrics needs the operator credential as the bearer token".into(),
        ));
    }
    if operator.is_none() {
        // The process's own counters only: the queue gauges an operator's scrape set stay out.
        let text = crate::metrics::without_queue(&state.metrics.render());
        return Ok(prometheus_text(text));
    }
    let stages = match state.store.queue_stats().await {
        Ok(stats) => {
            crate::metrics::record_queue(&stats);
            crate::metrics::render_stage_durations(&stats.stage_durations)
        }
        Err(error) => {
            tracing::warn!(%error, "metrics: queue stats unavailable");
            String::new()
        }
    };
    let mut text = state.metrics.render();
    text.push_str(&stages);
    Ok(prometheus_text(text))
}

fn prometheus_text(text: String) -> Response {
    let mut response = text.into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4"),
    );
    response
}

/// This document (OpenAPI 3.1, generated from the code).
#[utoipa::path(get, path = "/openapi.json", tag = "ops", security(()),
    responses((status = 200, content_type = "application/json", description = "The OpenAPI document")))]
pub async fn openapi_json(Extension(doc): Extension<Arc<utoipa::openapi::OpenApi>>) -> Response {
    Json(doc.as_ref().clone()).into_response()
}
