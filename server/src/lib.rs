//! flyscan-server: the HTTP face of the processing service (DESIGN §6). Owns configuration,
//! shared state, authentication, the `/v1` routers (one per resource), the tus upload
//! engine, job event streams, metrics and the OpenAPI document. It never runs the pipeline:
//! jobs are queued in the store and run by workers (the CLI composes the two).

pub mod config;
pub mod error;

pub use config::{Limits, ServerConfig};
pub use error::{ApiError, ApiResult};
