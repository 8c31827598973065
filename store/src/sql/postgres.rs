//! `Store` on PostgreSQL: claims with `FOR UPDATE SKIP LOCKED`, so any number of workers on
//! any number of machines claim different jobs without waiting on each other; notices travel
//! by LISTEN/NOTIFY so every process hears them.

use crate::clock::Clock;
use crate::notify::{Notice, Notifier, PG_CHANNEL};
use crate::schema::{self, SchemaPolicy, SchemaStatus};
use crate::sql::common::impl_store;
use sqlx::postgres::{PgListener, PgPoolOptions};
use std::sync::Arc;
use std::time::Duration;

/// The PostgreSQL store.
#[derive(Debug)]
pub struct PgStore {
    pool: sqlx::PgPool,
    clock: Arc<dyn Clock>,
    notifier: Notifier,
    listener: tokio::task::JoinHandle<()>,
}

impl Drop for PgStore {
    fn drop(&mut self) {
        self.listener.abort();
    }
}

impl PgStore {
    /// Connects to `url` (`postgres://…`), applies the migrations in `migrations/postgres`
    /// and starts listening for notices.
    pub async fn connect(url: &str, clock: Arc<dyn Clock>) -> crate::Result<PgStore> {
        Self::open(url, clock, SchemaPolicy::Migrate).await
    }

    /// Applies the migrations the database at `url` lacks (sqlx takes an advisory lock, so
    /// two at once take turns); answers where it stood before.
    pub async fn migrate(url: &str) -> crate::Result<SchemaStatus> {
        let pool = PgPoolOptions::new()
            .max_connections(1)
            .acquire_timeout(Duration::from_secs(10))
            .connect(url)
            .await?;
        let before = SchemaStatus::of(&schema::POSTGRES, schema::postgres_applied(&pool).await?);
        schema::POSTGRES.run(&pool).await?;
        pool.close().await;
        Ok(before)
    }

    /// Connects to `url`, migrating or requiring a current schema as `policy` says, and starts
    /// listening for notices.
    pub async fn open(
        url: &str,
        clock: Arc<dyn Clock>,
        policy: SchemaPolicy,
    ) -> crate::Result<PgStore> {
        let pool = PgPoolOptions::new()
            .max_connections(16)
            .acquire_timeout(Duration::from_secs(10))
            .connect(url)
            .await?;
        match policy {
            SchemaPolicy::Migrate => schema::POSTGRES.run(&pool).await?,
            SchemaPolicy::RequireCurrent => {
                SchemaStatus::of(&schema::POSTGRES, schema::postgres_applied(&pool).await?)
                    .require_current()?
            }
        }
        let notifier = Notifier::default();
        let mut listener = PgListener::connect_with(&pool).await?;
        listener.listen(PG_CHANNEL).await?;
        let forward = notifier.clone();
        let listener = tokio::spawn(async move {
            loop {
                match listener.recv().await {
                    Ok(n) => {
                        if let Some(notice) = Notice::from_payload(n.payload()) {
                            forward.send(notice);
                        }
                    }
                    Err(e) => {
                        // PgListener reconnects on the next recv; notices sent meanwhile are
                        // lost, which only delays wake-ups until the next poll.
                        tracing::warn!(error = %e, "LISTEN connection failed; reconnecting");
                        tokio::time::sleep(Duration::from_millis(500)).await;
                    }
                }
            }
        });
        Ok(PgStore {
            pool,
            clock,
            notifier,
            listener,
        })
    }

    /// The pool, for tests and benchmarks that check the database directly.
    pub fn pool(&self) -> &sqlx::PgPool {
        &self.pool
    }

    /// The job list's condition "the job's params' `captures` name the capture bound as
    /// `$7`" (JSONB containment: an array contains a string it holds).
    const PARAMS_CAPTURES_HOLD_7: &'static str =
        "(jobs.params::jsonb -> 'captures') @> to_jsonb($7::text)";

    async fn begin_write(&self) -> crate::Result<sqlx::Transaction<'static, sqlx::Postgres>> {
        Ok(self.pool.begin().await?)
    }

    /// Serialises reservations against the machine's free disk: uploads of every project
    /// draw on one disk, so two transactions must not both read the same sum of reservations
    /// (a transaction-scoped advisory lock, released at commit or rollback).
    async fn lock_disk_budget(tx: &mut sqlx::PgConnection) -> crate::Result<()> {
        sqlx::query("SELECT pg_advisory_xact_lock($1)")
            .bind(DISK_BUDGET_LOCK)
            .execute(&mut *tx)
            .await?;
        Ok(())
    }

    async fn publish(&self, notices: Vec<Notice>) {
        for n in notices {
            let sent = sqlx::query("SELECT pg_notify($1, $2)")
                .bind(PG_CHANNEL)
                .bind(n.to_payload())
                .execute(&self.pool)
                .await;
            if let Err(e) = sent {
                // A lost wake-up only delays a worker until its next poll.
                tracing::warn!(error = %e, "NOTIFY failed");
            }
        }
    }

    /// The claim: lock the first claimable row nobody else has locked, and take it.
    async fn claim_row(
        tx: &mut sqlx::PgConnection,
        params: &crate::types::JobClaim,
        now: i64,
        lease_end: i64,
    ) -> crate::Result<Option<crate::sql::rows::JobRow>> {
        Ok(sqlx::query_as(
            "UPDATE jobs SET state = 'running', attempt = attempt + 1, worker_id = $1, \
               lease_expires_at = $2, started_at = COALESCE(started_at, $3), attempted_at = $3, \
               updated_at = $3, version = version + 1 \
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' AND scheduled_at <= $3 \
               AND (cardinality($4::text[]) = 0 OR kind = ANY($4)) \
               ORDER BY priority DESC, scheduled_at, id LIMIT 1 FOR UPDATE SKIP LOCKED) \
             RETURNING *",
        )
        .bind(&params.worker_id)
        .bind(lease_end)
        .bind(now)
        .bind(&params.kinds)
        .fetch_optional(&mut *tx)
        .await?)
    }
}

/// The advisory lock key of disk reservations ("flyscan" and 1).
const DISK_BUDGET_LOCK: i64 = 0x666c_7973_6361_6e01;

impl_store!(PgStore, sqlx::Postgres, sqlx::PgConnection, "postgres");
