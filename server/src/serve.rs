//! Serving connections: the accept loop under the server's connection limits. Owns the cap on
//! open connections (one over it is answered 503 with a problem document naming the limit,
//! and closed), the header-read timeout (a client that sends half a request is cut off), and
//! shutdown: stop accepting, tell event streams to end, let requests in flight finish within
//! a grace period, then close whatever is still open. axum's own `serve` has none of these
//! knobs, so the loop is hyper-util's connection builder driven here.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use hyper::body::Incoming;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use hyper_util::service::TowerToHyperService;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;
use tokio::task::JoinSet;
use tower::ServiceExt as _;

use crate::state::AppState;

/// The limits of the accept loop.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Most connections open at once.
    pub max_connections: usize,
    /// Time a client has to send a request's headers (also the idle time of a kept-alive
    /// connection between requests).
    pub header_read_timeout: Duration,
    /// Time requests in flight get to finish after the shutdown signal.
    pub shutdown_grace: Duration,
}

/// Serves `app` on `listener` until `shutdown` resolves, then shuts down within the grace
/// period (see the module comment). Answers once every connection is closed.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    state: AppState,
    limits: ConnectionLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    // Before routing: a method override changes which route a request takes.
    let app = tower::Layer::layer(
        &tower::util::MapRequestLayer::new(crate::cors::method_override),
        app,
    )
    .map_request(|request: http::Request<Incoming>| request.map(Body::new));
    let service = TowerToHyperService::new(app);
    let mut builder = Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout);
    builder.http2().timer(TokioTimer::new());
    let builder = Arc::new(builder);
    let slots = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let mut connections = JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            () = &mut shutdown => break,
            Some(_) = connections.join_next(), if !connections.is_empty() => {}
            accepted = listener.accept() => {
                let (stream, peer) = match accepted {
                    Ok(accepted) => accepted,
                    Err(error) => {
                        // Out of file descriptors and the like: wait a little, go on.
                        tracing::warn!(%error, "accepting a connection failed");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                };
                let Ok(slot) = slots.clone().try_acquire_owned() else {
                    metrics::counter!(crate::metrics::CONNECTIONS_REFUSED).increment(1);
                    tracing::debug!(%peer, "connection refused: at the connection cap");
                    connections.spawn(refuse(stream, limits.max_connections));
                    continue;
                };
                let connection = builder
                    .serve_connection_with_upgrades(TokioIo::new(stream), service.clone())
                    .into_owned();
                let connection = graceful.watch(connection);
                connections.spawn(async move {
                    if let Err(error) = connection.await {
                        tracing::debug!(%peer, %error, "connection ended with an error");
                    }
                    drop(slot);
                });
            }
        }
    }
    drop(listener);
    tracing::info!(
        open = connections.len(),
        "shutting down: no new connections; event streams end"
    );
    state.begin_shutdown();
    let finished = tokio::time::timeout(limits.shutdown_grace, async {
        graceful.shutdown().await;
        while connections.join_next().await.is_some() {}
    })
    .await;
    if finished.is_err() {
        tracing::warn!(
            open = connections.len(),
            grace_s = limits.shutdown_grace.as_secs_f64(),
            "connections still open after the shutdown grace: closed"
        );
        connections.shutdown().await;
    }
    Ok(())
}

/// Answers a connection over the cap with a 503 problem document naming the limit, and
/// closes it (without reading the request: the client retries after `Retry-After`).
async fn refuse(mut stream: TcpStream, max_connections: usize) {
    let problem = crate::error::ApiError::over_limit(
        http::StatusCode::SERVICE_UNAVAILABLE,
        "too_many_connections",
        "max_connections",
        max_connections as u64,
        format!("the server has its maximum of {max_connections} connections open; retry shortly"),
    )
    .problem();
    let body = serde_json::to_vec(&problem).unwrap_or_default();
    let head = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: {}\r\ncontent-length: {}\r\nretry-after: 1\r\nconnection: close\r\n\r\n",
        flyscan_api::PROBLEM_JSON,
        body.len()
    );
    let write = async {
        stream.write_all(head.as_bytes()).await?;
        stream.write_all(&body).await?;
        stream.shutdown().await
    };
    match tokio::time::timeout(Duration::from_secs(2), write).await {
        Ok(Ok(())) => {}
        Ok(Err(error)) => tracing::debug!(%error, "could not answer a refused connection"),
        Err(_) => tracing::debug!("a refused connection did not take its answer"),
    }
}
