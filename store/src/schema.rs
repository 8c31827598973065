//! The database schema's version: the migrations this build carries (migrations/sqlite and
//! migrations/postgres), applying them (`flyscan migrate`, or a process told to migrate), and
//! checking that a database is not behind before a server or worker uses it, so that in a
//! deployment migrations run once, from one place, instead of in every process at start.

use crate::error::{Result, StoreError};
use sqlx::migrate::Migrator;

/// The migrations of the SQLite schema.
pub static SQLITE: Migrator = sqlx::migrate!("../migrations/sqlite");
/// The migrations of the PostgreSQL schema.
pub static POSTGRES: Migrator = sqlx::migrate!("../migrations/postgres");

/// What opening a store does about the schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SchemaPolicy {
    /// Apply pending migrations (under sqlx's lock, so concurrent processes take turns).
    Migrate,
    /// Refuse ([`StoreError::SchemaBehind`]) a database missing a migration of this build.
    RequireCurrent,
}

/// Where a database's schema stands against this build.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaStatus {
    /// Versions recorded as applied in the database.
    pub applied: Vec<i64>,
    /// Versions this build carries that the database lacks.
    pub pending: Vec<i64>,
}

impl SchemaStatus {
    /// The versions `migrator` carries that `applied` lacks.
    pub(crate) fn of(migrator: &Migrator, applied: Vec<i64>) -> SchemaStatus {
        let pending = migrator
            .iter()
            .filter(|m| m.migration_type.is_up_migration() && !applied.contains(&m.version))
            .map(|m| m.version)
            .collect();
        SchemaStatus { applied, pending }
    }

    /// Ok when nothing is pending, else the error that says how to migrate.
    pub fn require_current(&self) -> Result<()> {
        if self.pending.is_empty() {
            Ok(())
        } else {
            Err(StoreError::SchemaBehind {
                applied: self.applied.iter().copied().max(),
                pending: self.pending.clone(),
            })
        }
    }
}

/// The latest version a migrator carries.
pub fn latest(migrator: &Migrator) -> i64 {
    migrator.iter().map(|m| m.version).max().unwrap_or(0)
}

/// Versions applied in a SQLite database (none when it has no migrations table yet).
pub(crate) async fn sqlite_applied(pool: &sqlx::SqlitePool) -> Result<Vec<i64>> {
    let (tables,): (i64,) = sqlx::query_as(
        "SELECT COUNT(*) FROM sqlite_master WHERE type = 'table' AND name = '_sqlx_migrations'",
    )
    .fetch_one(pool)
    .await?;
    if tables == 0 {
        return Ok(Vec::new());
    }
    let rows: Vec<(i64,)> = sqlx::query_as(APPLIED_SQL).fetch_all(pool).await?;
    Ok(rows.into_iter().map(|(v,)| v).collect())
}

/// Versions applied in a PostgreSQL database's schema (none without a migrations table).
pub(crate) async fn postgres_applied(pool: &sqlx::PgPool) -> Result<Vec<i64>> {
    let (exists,): (bool,) = sqlx::query_as("SELECT to_regclass('_sqlx_migrations') IS NOT NULL")
        .fetch_one(pool)
        .await?;
    if !exists {
        return Ok(Vec::new());
    }
    let rows: Vec<(i64,)> = sqlx::query_as(APPLIED_SQL).fetch_all(pool).await?;
    Ok(rows.into_iter().map(|(v,)| v).collect())
}

/// The versions recorded as applied (both backends spell it the same).
const APPLIED_SQL: &str = "SELECT version FROM _sqlx_migrations WHERE success ORDER BY version";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_backends_carry_the_same_versions() {
        let versions = |m: &Migrator| m.iter().map(|m| m.version).collect::<Vec<_>>();
        assert_eq!(versions(&SQLITE), versions(&POSTGRES));
        assert!(latest(&SQLITE) >= 5);
    }

    #[test]
    fn a_database_missing_a_version_is_behind() {
        let all: Vec<i64> = SQLITE.iter().map(|m| m.version).collect();
        let current = SchemaStatus::of(&SQLITE, all.clone());
        assert!(current.pending.is_empty());
        assert!(current.require_current().is_ok());
        let behind = SchemaStatus::of(&SQLITE, all[..all.len() - 1].to_vec());
        assert_eq!(behind.pending, vec![latest(&SQLITE)]);
        let e = behind.require_current().unwrap_err().to_string();
        assert!(e.contains("flyscan migrate"), "{e}");
        let fresh = SchemaStatus::of(&SQLITE, Vec::new());
        assert_eq!(fresh.pending.len(), all.len());
    }
}
