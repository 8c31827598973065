//! Assembles the application: the resource routers with their layers (body limits and
//! timeouts on JSON routes, tus headers on uploads, none on streams), request ids, tracing,
//! problem documents for every error response, the OpenAPI document; and serving it.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::Request;
use axum::http::{HeaderName, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::{Extension, Router};
use flyscan_api::{ApiDoc, PROBLEM_JSON, Problem, REQUEST_ID};
use flyscan_store::BlobStore;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;
use utoipa::OpenApi as _;
use utoipa_axum::router::OpenApiRouter;
use utoipa_scalar::Servable as _;

use crate::config::ServerConfig;
use crate::error::ApiError;
use crate::routes;
use crate::state::AppState;

/// The OpenAPI document and the router it describes, before state and outer layers.
pub fn documented_routes(state: &AppState) -> (Router<AppState>, utoipa::openapi::OpenApi) {
    let limits = &state.limits;
    let json_layers = tower::ServiceBuilder::new()
        .layer(tower_http::limit::RequestBodyLimitLayer::new(
            limits.max_body_bytes,
        ))
        .layer(tower_http::timeout::TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            limits.request_timeout,
        ));
    let json = OpenApiRouter::new()
        .merge(routes::projects::router())
        .merge(routes::tokens::router())
        .merge(routes::captures::router())
        .merge(routes::jobs::router())
        .merge(routes::ops::router())
        .merge(routes::me::router())
        .merge(routes::signin::router())
        .layer(json_layers);
    // Streams: uploads (limited by Upload-Length and idle time), downloads, events.
    let uploads =
        routes::uploads::router().layer(middleware::from_fn(routes::uploads::tus_headers));
    let streams = routes::artifacts::router().merge(routes::events::router());
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .merge(json)
        .merge(uploads)
        .merge(streams)
        .split_for_parts()
}

/// The whole application for `state`.
pub fn router(state: AppState) -> Router {
    let (routes, doc) = documented_routes(&state);
    let doc = Arc::new(doc);
    let request_id = HeaderName::from_static(REQUEST_ID);
    routes
        .merge(utoipa_scalar::Scalar::with_url(
            "/docs",
            doc.as_ref().clone(),
        ))
        .merge(crate::web::router())
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(Extension(doc))
        .layer(middleware::from_fn(problem_documents))
        .layer(
            TraceLayer::new_for_http().make_span_with(|request: &Request<Body>| {
                let id = request
                    .headers()
                    .get(REQUEST_ID)
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or("-");
                tracing::info_span!(
                    "request",
                    method = %request.method(),
                    path = %request.uri().path(),
                    request_id = %id,
                )
            }),
        )
        .layer(PropagateRequestIdLayer::new(request_id.clone()))
        .layer(SetRequestIdLayer::new(request_id, MakeRequestUuid))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            crate::cors::cors,
        ))
        .with_state(state)
}

async fn not_found() -> ApiError {
    ApiError::NotFound("no such route".into())
}

async fn method_not_allowed() -> Response {
    let mut problem = ApiError::bad_request("method_not_allowed", "").problem();
    problem.status = 405;
    problem.title = "Method Not Allowed".into();
    problem.detail = Some("this route does not take that method".into());
    crate::error::problem_response(&problem)
}

/// Largest non-problem error body turned into a problem document.
const MAX_PLAIN_ERROR: usize = 64 << 10;

/// Every error answer leaves as a problem document stamped with the request id and path:
/// ours carry their [`Problem`] in the response extensions; others (axum's extractor
/// rejections, body-limit and timeout layers) are wrapped here.
async fn problem_documents(request: Request, next: Next) -> Response {
    let request_id = request
        .headers()
        .get(REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned);
    let path = request.uri().path().to_owned();
    let is_head = request.method() == axum::http::Method::HEAD;
    let response = next.run(request).await;
    let status = response.status();
    metrics::counter!(crate::metrics::HTTP_REQUESTS, "status" => status.as_str().to_owned())
        .increment(1);
    if !(status.is_client_error() || status.is_server_error()) {
        return response;
    }
    let (mut parts, body) = response.into_parts();
    let mut problem = match parts.extensions.remove::<Problem>() {
        Some(problem) => problem,
        None => {
            let is_problem = parts
                .headers
                .get(header::CONTENT_TYPE)
                .and_then(|v| v.to_str().ok())
                .is_some_and(|v| v.starts_with(PROBLEM_JSON));
            if is_problem {
                return Response::from_parts(parts, body);
            }
            let text = axum::body::to_bytes(body, MAX_PLAIN_ERROR)
                .await
                .unwrap_or_default();
            crate::error::problem_for_status(status, &String::from_utf8_lossy(&text))
        }
    };
    problem.request_id = request_id;
    problem.instance = Some(path);
    let bytes = if is_head {
        Vec::new()
    } else {
        serde_json::to_vec(&problem).unwrap_or_default()
    };
    parts.headers.remove(header::CONTENT_LENGTH);
    parts.headers.insert(
        header::CONTENT_TYPE,
        header::HeaderValue::from_static(PROBLEM_JSON),
    );
    Response::from_parts(parts, Body::from(bytes))
}

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error("store: {0}")]
    Store(#[from] flyscan_store::StoreError),
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// Opens the database and the object store named by the configuration (defaults: a SQLite
/// file and a folder in the data folder) and builds the state; a configured database whose
/// schema is behind is refused unless `migrate` is set ([`flyscan_store::config::schema_policy`]). The server accepts the job
/// kinds of [`flyscan_api::JobParams`] and no others.
pub async fn open_state(config: &ServerConfig) -> Result<AppState, StartError> {
    tokio::fs::create_dir_all(&config.data).await?;
    let schema =
        flyscan_store::config::schema_policy(config.migrate, config.database_url.as_deref());
    let database_url = config
        .database_url
        .clone()
        .filter(|u| !u.trim().is_empty())
        .unwrap_or_else(|| flyscan_store::config::default_database_url(&config.data));
    let store_url = config
        .store_url
        .clone()
        .filter(|u| !u.trim().is_empty())
        .unwrap_or_else(|| flyscan_store::config::default_store_url(&config.data));
    let store =
        flyscan_store::connect_with(&database_url, Arc::new(flyscan_store::SystemClock), schema)
            .await?;
    let blobs = BlobStore::from_url(&store_url)?;
    tracing::info!(
        database = %flyscan_store::config::redact_url(&database_url),
        objects = %blobs.describe(),
        "storage opened"
    );
    Ok(AppState::new(
        store,
        blobs,
        config.limits(),
        config.data.clone(),
        [],
    ))
}

/// A running server.
#[derive(Debug)]
pub struct Running {
    /// The address it listens on (useful with port 0).
    pub addr: SocketAddr,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
    expiry: tokio::task::JoinHandle<()>,
    unpacker: tokio::task::JoinHandle<()>,
}

impl Running {
    /// Waits until the server stops (after its shutdown signal).
    pub async fn wait(self) -> std::io::Result<()> {
        let result = self.task.await.map_err(std::io::Error::other)?;
        self.expiry.abort();
        self.unpacker.abort();
        result
    }

    /// Stops the server at once (tests).
    pub fn abort(&self) {
        self.task.abort();
        self.expiry.abort();
        self.unpacker.abort();
    }
}

/// Binds `addr` and serves `state` until `shutdown` resolves (then stops within the shutdown
/// grace, event streams included), running upload expiry and the archive unpacker beside.
pub async fn start(
    addr: SocketAddr,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<Running> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let addr = listener.local_addr()?;
    let expiry = tokio::spawn(crate::upload_engine::expire_loop(
        state.clone(),
        Duration::from_secs(60),
    ));
    let unpacker = tokio::spawn(crate::unpacker::unpack_loop(state.clone()));
    let limits = state.limits.connections;
    let app = router(state.clone());
    let task = tokio::spawn(crate::serve::serve(listener, app, state, limits, shutdown));
    tracing::info!(%addr, "listening");
    Ok(Running {
        addr,
        task,
        expiry,
        unpacker,
    })
}
