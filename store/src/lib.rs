//! flyscan-store: persistence of the processing service (DESIGN §6) — projects, tokens,
//! uploads, captures and the job queue on SQLite or PostgreSQL behind one [`Store`] trait, and
//! object storage ([`BlobStore`]: local folder or S3). See store/README.md for the job states.

pub mod blob;
pub mod clock;
pub mod config;
pub mod error;
pub mod notify;
pub mod purge;
pub mod schema;
mod signin;
pub mod sql;
pub mod store;
pub mod types;

pub use blob::{BlobStore, ObjectInfo, S3Config, upload_prefix};
pub use clock::{Clock, ManualClock, SystemClock};
pub use error::{LimitKind, Result, StoreError};
pub use notify::Notice;
pub use schema::{SchemaPolicy, SchemaStatus};
pub use sql::postgres::PgStore;
pub use sql::sqlite::SqliteStore;
pub use store::Store;
pub use types::*;

use std::sync::Arc;

/// Opens the database named by `url` (`sqlite:…` or `postgres://…`), applies migrations, and
/// returns the store behind the trait.
pub async fn connect(url: &str, clock: Arc<dyn Clock>) -> Result<Arc<dyn Store>> {
    connect_with(url, clock, SchemaPolicy::Migrate).await
}

/// Opens the database named by `url`, doing what `schema` says about its migrations (a
/// server or worker of a deployment requires a current schema; `flyscan migrate` applies it).
pub async fn connect_with(
    url: &str,
    clock: Arc<dyn Clock>,
    schema: SchemaPolicy,
) -> Result<Arc<dyn Store>> {
    match backend_of(url)? {
        Backend::Sqlite => Ok(Arc::new(SqliteStore::open(url, clock, schema).await?)),
        Backend::Postgres => Ok(Arc::new(PgStore::open(url, clock, schema).await?)),
    }
}

/// Applies the migrations the database at `url` lacks (`flyscan migrate`); answers where its
/// schema stood before (`pending` lists the versions this call applied).
pub async fn migrate(url: &str) -> Result<SchemaStatus> {
    match backend_of(url)? {
        Backend::Sqlite => SqliteStore::migrate(url).await,
        Backend::Postgres => PgStore::migrate(url).await,
    }
}

enum Backend {
    Sqlite,
    Postgres,
}

fn backend_of(url: &str) -> Result<Backend> {
    if url.starts_with("sqlite:") {
        Ok(Backend::Sqlite)
    } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
        Ok(Backend::Postgres)
    } else {
        Err(StoreError::Invalid(format!(
            "unsupported database URL {:?} (use sqlite:… or postgres://…)",
            config::redact_url(url)
        )))
    }
}

#[cfg(feature = "testkit")]
pub mod testkit;
