//! flyscan-server: the HTTP face of the processing service (DESIGN §6). Owns configuration,
//! shared state, authentication, the `/v1` routers (one per resource), the tus upload
//! engine, job event streams, metrics and the OpenAPI document. It never runs the pipeline:
//! jobs are queued in the store and run by workers (the CLI composes the two).

pub mod app;
pub mod auth;
/// Capture structure and archive checks (a crate of their own, for the fuzz targets).
pub use flyscan_capture_check as capture_check;
pub mod config;
pub mod convert;
pub mod cors;
pub mod error;
pub mod metrics;
pub mod rate_limit;
pub mod routes;
pub mod serve;
pub mod state;
pub mod streams;
pub mod unpacker;
pub mod upload_engine;
pub mod web;

pub use app::{Running, StartError, open_state, router, start};
pub use config::{Limits, ServerConfig};
pub use error::{ApiError, ApiResult};
pub use state::AppState;
