//! `Store` on SQLite: one file, WAL journal, a busy timeout, and write transactions that take
//! the write lock up front (`BEGIN IMMEDIATE`), so concurrent writers queue instead of failing.
//! Notices go through an in-process channel.

use crate::clock::Clock;
use crate::notify::{Notice, Notifier};
use crate::schema::{self, SchemaPolicy, SchemaStatus};
use crate::sql::common::impl_store;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

/// How long a writer waits for the database lock before giving up.
pub const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

/// The SQLite store.
#[derive(Debug, Clone)]
pub struct SqliteStore {
    pool: sqlx::SqlitePool,
    clock: Arc<dyn Clock>,
    notifier: Notifier,
}

impl SqliteStore {
    /// Opens (creating if missing) the database at `url` (`sqlite://path`, `sqlite::memory:`)
    /// and applies the migrations in `migrations/sqlite`.
    pub async fn connect(url: &str, clock: Arc<dyn Clock>) -> crate::Result<SqliteStore> {
        Self::open(url, clock, SchemaPolicy::Migrate).await
    }

    /// Applies the migrations the database at `url` lacks; answers where it stood before.
    pub async fn migrate(url: &str) -> crate::Result<SchemaStatus> {
        let pool = Self::pool_for(url).await?;
        let before = SchemaStatus::of(&schema::SQLITE, schema::sqlite_applied(&pool).await?);
        schema::SQLITE.run(&pool).await?;
        pool.close().await;
        Ok(before)
    }

    /// Opens the database at `url`, migrating it or requiring it current as `policy` says.
    pub async fn open(
        url: &str,
        clock: Arc<dyn Clock>,
        policy: SchemaPolicy,
    ) -> crate::Result<SqliteStore> {
        let pool = Self::pool_for(url).await?;
        match policy {
            SchemaPolicy::Migrate => schema::SQLITE.run(&pool).await?,
            SchemaPolicy::RequireCurrent => {
                SchemaStatus::of(&schema::SQLITE, schema::sqlite_applied(&pool).await?)
                    .require_current()?
            }
        }
        Ok(SqliteStore {
            pool,
            clock,
            notifier: Notifier::default(),
        })
    }

    async fn pool_for(url: &str) -> crate::Result<sqlx::SqlitePool> {
        let memory = url.contains(":memory:") || url.contains("mode=memory");
        let options = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(if memory {
                SqliteJournalMode::Memory
            } else {
                SqliteJournalMode::Wal
            })
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(BUSY_TIMEOUT)
            .foreign_keys(true);
        // An in-memory database lives in one connection; a file takes a few readers.
        let pool = SqlitePoolOptions::new()
            .max_connections(if memory { 1 } else { 8 })
            .min_connections(if memory { 1 } else { 0 })
            .idle_timeout(if memory {
                None
            } else {
                Some(Duration::from_secs(600))
            })
            .max_lifetime(if memory {
                None
            } else {
                Some(Duration::from_secs(3600))
            })
            .connect_with(options)
            .await?;
        Ok(pool)
    }

    /// The pool, for tests and benchmarks that check the database directly.
    pub fn pool(&self) -> &sqlx::SqlitePool {
        &self.pool
    }

    /// The job list's condition "the job's params' `captures` name the capture bound as
    /// `$7`" (SQLite's JSON table function).
    const PARAMS_CAPTURES_HOLD_7: &'static str =
        "EXISTS (SELECT 1 FROM json_each(jobs.params, '$.captures') WHERE value = $7)";

    async fn begin_write(&self) -> crate::Result<sqlx::Transaction<'static, sqlx::Sqlite>> {
        Ok(self.pool.begin_with("BEGIN IMMEDIATE").await?)
    }

    /// Reservations against the free disk need no lock of their own: every write
    /// transaction holds the database's one write lock.
    async fn lock_disk_budget(_tx: &mut sqlx::SqliteConnection) -> crate::Result<()> {
        Ok(())
    }

    async fn publish(&self, notices: Vec<Notice>) {
        for n in notices {
            self.notifier.send(n);
        }
    }

    /// The claim: one `UPDATE … WHERE id = (SELECT … LIMIT 1) RETURNING *` inside the
    /// write transaction (SQLite has one writer, so no two claimers see the same row).
    async fn claim_row(
        tx: &mut sqlx::SqliteConnection,
        params: &crate::types::JobClaim,
        now: i64,
        lease_end: i64,
    ) -> crate::Result<Option<crate::sql::rows::JobRow>> {
        let kinds = serde_json::to_string(&params.kinds).unwrap_or_else(|_| "[]".into());
        Ok(sqlx::query_as(
            "UPDATE jobs SET state = 'running', attempt = attempt + 1, worker_id = $1, \
               lease_expires_at = $2, started_at = COALESCE(started_at, $3), attempted_at = $3, \
               updated_at = $3, version = version + 1 \
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' AND scheduled_at <= $3 \
               AND ($4 = '[]' OR kind IN (SELECT value FROM json_each($4))) \
               ORDER BY priority DESC, scheduled_at, id LIMIT 1) \
             RETURNING *",
        )
        .bind(&params.worker_id)
        .bind(lease_end)
        .bind(now)
        .bind(kinds)
        .fetch_optional(&mut *tx)
        .await?)
    }
}

impl_store!(SqliteStore, sqlx::Sqlite, sqlx::SqliteConnection, "sqlite");
