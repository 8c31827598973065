//! The store's one error type: says whose fault a failure is (the caller's request, a lost
//! race, a stale attempt, or the infrastructure).

use crate::types::JobId;

/// Result alias of the store.
pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// Everything a store or blob-store operation can fail with.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The record does not exist (or belongs to another project).
    #[error("{what} not found")]
    NotFound { what: String },
    /// The request conflicts with the record's current state (e.g. retrying a running job,
    /// an upload offset that moved).
    #[error("conflict: {0}")]
    Conflict(String),
    /// A write by an attempt that is no longer the live one: its lease ran out and the job was
    /// rescued, cancelled or claimed again. The worker must stop working on the job.
    #[error("job {job_id} attempt {attempt} is no longer the live attempt")]
    Fenced { job_id: JobId, attempt: i32 },
    /// The caller's input is invalid (bad URL, bad name, out-of-range value).
    #[error("invalid: {0}")]
    Invalid(String),
    /// The database failed.
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    /// Applying migrations failed.
    #[error("migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The database lacks migrations this build needs, and this process was not told to
    /// apply them.
    #[error(
        "the database schema is behind this flyscan (at version {}, missing {pending:?}): \
         run `flyscan migrate` (or start with --migrate / FLYSCAN_MIGRATE=true)",
        applied.map_or_else(|| "none".to_string(), |v| v.to_string())
    )]
    SchemaBehind {
        applied: Option<i64>,
        pending: Vec<i64>,
    },
    /// The object store failed.
    #[error("object store: {0}")]
    Blob(#[from] object_store::Error),
    /// Local file I/O failed.
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    /// Stored data does not decode (a bug or a hand-edited database).
    #[error("corrupt record: {0}")]
    Corrupt(String),
    /// The request would go over a limit (a project's storage quota, the disk's free space).
    #[error("{detail}")]
    OverLimit {
        kind: LimitKind,
        /// The limit's value (bytes).
        limit: u64,
        detail: String,
    },
}

/// Which limit refused a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LimitKind {
    /// Bytes a project's uploads may hold (active ones by their declared length).
    ProjectQuota,
    /// Free bytes on the disk uploads are assembled on, less the other uploads' reservations.
    DiskSpace,
    /// Jobs of one project queued or running at once.
    ActiveJobs,
}

impl StoreError {
    pub(crate) fn not_found(what: impl Into<String>) -> Self {
        StoreError::NotFound { what: what.into() }
    }

    /// Whether trying the same operation again later may succeed (infrastructure trouble),
    /// as opposed to a request that will fail the same way again.
    pub fn is_retryable(&self) -> bool {
        match self {
            StoreError::Database(e) => !matches!(
                e,
                sqlx::Error::RowNotFound
                    | sqlx::Error::ColumnDecode { .. }
                    | sqlx::Error::Decode(_)
                    | sqlx::Error::TypeNotFound { .. }
            ),
            StoreError::Blob(e) => !matches!(
                e,
                object_store::Error::NotFound { .. }
                    | object_store::Error::InvalidPath { .. }
                    | object_store::Error::NotSupported { .. }
                    | object_store::Error::NotImplemented { .. }
            ),
            StoreError::Io(_) => true,
            // Space frees up as other uploads complete or expire, and slots as jobs end; a
            // quota does not move.
            StoreError::OverLimit { kind, .. } => {
                matches!(kind, LimitKind::DiskSpace | LimitKind::ActiveJobs)
            }
            StoreError::NotFound { .. }
            | StoreError::Conflict(_)
            | StoreError::Fenced { .. }
            | StoreError::Invalid(_)
            | StoreError::Migrate(_)
            | StoreError::SchemaBehind { .. }
            | StoreError::Corrupt(_) => false,
        }
    }
}
