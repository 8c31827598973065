//! flyscan-store: persistence of the processing service (DESIGN §6) — projects, tokens,
//! uploads, captures and the job queue on SQLite or PostgreSQL behind one [`Store`] trait, and
//! object storage ([`BlobStore`]: local folder or S3). See store/README.md for the job states.

pub mod blob;
pub mod clock;
pub mod config;
pub mod error;
pub mod notify;
pub mod purge;
mod signin;
pub mod sql;
pub mod store;
pub mod types;

pub use blob::{BlobStore, ObjectInfo, S3Config, upload_prefix};
pub use clock::{Clock, ManualClock, SystemClock};
pub use error::{LimitKind, Result, StoreError};
pub use notify::Notice;
pub use sql::postgres::PgStore;
pub use sql::sqlite::SqliteStore;
pub use store::Store;
pub use types::*;

use std::sync::Arc;

/// Opens the database named by `url` (`sqlite:…` or `postgres://…`), applies migrations, and
/// returns the store behind the trait.
pub async fn connect(url: &str, clock: Arc<dyn Clock>) -> Result<Arc<dyn Store>> {
    if url.starts_with("sqlite:") {
        Ok(Arc::new(SqliteStore::connect(url, clock).await?))
    } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
        Ok(Arc::new(PgStore::connect(url, clock).await?))
    } else {
        Err(StoreError::Invalid(format!(
            "unsupported database URL {:?} (use sqlite:… or postgres://…)",
            config::redact_url(url)
        )))
    }
}

#[cfg(feature = "testkit")]
pub mod testkit;
