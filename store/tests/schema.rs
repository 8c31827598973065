//! The schema's migrations on SQLite and PostgreSQL: a process that must not migrate refuses
//! a database that is behind, naming `flyscan migrate`; `migrate` applies what is missing
//! once; and the migration that made jobs' inputs rows backfills them from the params of
//! jobs created before it, so "in use" holds across the upgrade.
#![allow(clippy::unwrap_used)]

use flyscan_store::testkit::{DbBackend, empty_db};
use flyscan_store::*;
use std::sync::Arc;

/// The last version before jobs' inputs became rows.
const BEFORE_INPUTS: i64 = 4;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqlite() {
    migrations_run_once_and_backfill_job_inputs(DbBackend::Sqlite, "schema_sqlite").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres() {
    migrations_run_once_and_backfill_job_inputs(DbBackend::Postgres, "schema_postgres").await;
}

enum Pool {
    Sqlite(sqlx::SqlitePool),
    Postgres(sqlx::PgPool),
}

impl Pool {
    /// The database at `url` migrated up to `version`, as an older flyscan left it.
    async fn at_version(url: &str, version: i64) -> Pool {
        if url.starts_with("sqlite:") {
            let pool = sqlx::SqlitePool::connect(&format!("{url}?mode=rwc"))
                .await
                .unwrap();
            schema::SQLITE.run_to(version, &pool).await.unwrap();
            Pool::Sqlite(pool)
        } else {
            let pool = sqlx::PgPool::connect(url).await.unwrap();
            schema::POSTGRES.run_to(version, &pool).await.unwrap();
            Pool::Postgres(pool)
        }
    }

    async fn exec(&self, sql: String) {
        match self {
            Pool::Sqlite(p) => {
                sqlx::query(sqlx::AssertSqlSafe(sql))
                    .execute(p)
                    .await
                    .unwrap();
            }
            Pool::Postgres(p) => {
                sqlx::query(sqlx::AssertSqlSafe(sql))
                    .execute(p)
                    .await
                    .unwrap();
            }
        }
    }

    async fn close(self) {
        match self {
            Pool::Sqlite(p) => p.close().await,
            Pool::Postgres(p) => p.close().await,
        }
    }
}

fn id() -> uuid::Uuid {
    uuid::Uuid::now_v7()
}

async fn migrations_run_once_and_backfill_job_inputs(backend: DbBackend, name: &str) {
    let Some(db) = empty_db(backend, name).await else {
        return;
    };
    let clock: Arc<dyn Clock> = Arc::new(SystemClock);
    let latest = schema::latest(if backend == DbBackend::Sqlite {
        &schema::SQLITE
    } else {
        &schema::POSTGRES
    });

    // A server or worker on an empty database refuses, and says what to do.
    let refused = connect_with(&db.url, clock.clone(), SchemaPolicy::RequireCurrent)
        .await
        .unwrap_err();
    assert!(
        matches!(refused, StoreError::SchemaBehind { applied: None, .. }),
        "{refused}"
    );
    assert!(refused.to_string().contains("flyscan migrate"), "{refused}");

    // An older flyscan's database, with jobs that name captures and jobs in their params.
    let pool = Pool::at_version(&db.url, BEFORE_INPUTS).await;
    let project = id();
    let [used, reference, mentioned, validated] = [id(), id(), id(), id()];
    let [scored, aligned, noted] = [id(), id(), id()];
    pool.exec(format!(
        "INSERT INTO projects (id, name, created_at) VALUES ('{project}', 'p', 0)"
    ))
    .await;
    for c in [used, reference, mentioned, validated] {
        pool.exec(format!(
            "INSERT INTO captures (id, project_id, name, kind, state, created_at, updated_at) \
             VALUES ('{c}', '{project}', '{c}', 'aerial', 'open', 0, 0)"
        ))
        .await;
    }
    let job = |id: uuid::Uuid, kind: &str, state: &str, params: serde_json::Value| {
        format!(
            "INSERT INTO jobs (id, project_id, kind, params, state, priority, attempt, \
               max_attempts, cancel_requested, progress, created_at, scheduled_at, updated_at, \
               version, log_lines) \
             VALUES ('{id}', '{project}', '{kind}', '{params}', '{state}', 0, 0, 3, FALSE, 0, \
               0, 0, 0, 1, 0)"
        )
    };
    for done in [scored, aligned, noted] {
        pool.exec(job(done, "rectify", "succeeded", serde_json::json!({})))
            .await;
    }
    let queued = [
        job(
            id(),
            "evaluate",
            "queued",
            serde_json::json!({"job": scored, "reference": reference}),
        ),
        job(
            id(),
            "align",
            "queued",
            serde_json::json!({"captures": [used], "jobs": [aligned]}),
        ),
        job(
            id(),
            "validate",
            "queued",
            serde_json::json!({"capture_id": validated}),
        ),
        job(
            id(),
            "noop",
            "queued",
            serde_json::json!({"note": format!("{mentioned} {noted}")}),
        ),
    ];
    for sql in queued {
        pool.exec(sql).await;
    }
    pool.close().await;
    let behind = connect_with(&db.url, clock.clone(), SchemaPolicy::RequireCurrent)
        .await
        .unwrap_err();
    assert!(
        matches!(&behind, StoreError::SchemaBehind { applied: Some(BEFORE_INPUTS), pending }
            if pending.first() == Some(&(BEFORE_INPUTS + 1)) && pending.last() == Some(&latest)),
        "{behind}"
    );

    // `flyscan migrate`: applies what is missing, once.
    let first = migrate(&db.url).await.unwrap();
    assert_eq!(first.applied.last(), Some(&BEFORE_INPUTS));
    assert_eq!(first.pending.last(), Some(&latest));
    let again = migrate(&db.url).await.unwrap();
    assert!(again.pending.is_empty(), "{again:?}");
    assert_eq!(again.applied.last(), Some(&latest));

    // Now current: opened without migrating, with the old jobs' inputs backfilled.
    let store = connect_with(&db.url, clock, SchemaPolicy::RequireCurrent)
        .await
        .unwrap();
    let p = Some(ProjectId(project));
    for c in [used, reference, validated] {
        let r = store.capture_delete(CaptureId(c), p).await;
        assert!(matches!(r, Err(StoreError::Conflict(_))), "{c}: {r:?}");
    }
    for j in [scored, aligned] {
        let r = store.job_delete(JobId(j), p).await;
        assert!(matches!(r, Err(StoreError::Conflict(_))), "{j}: {r:?}");
    }
    store.capture_delete(CaptureId(mentioned), p).await.unwrap();
    store.job_delete(JobId(noted), p).await.unwrap();
}
