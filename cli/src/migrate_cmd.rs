//! `flyscan migrate`: applies the database's pending migrations and exits, so that a
//! deployment migrates once (a compose service, a Kubernetes Job) and its servers and workers
//! start on a current schema instead of each migrating on connect.

use anyhow::Context;
use flyscan_store::config;
use std::path::PathBuf;

/// Flags of `flyscan migrate`.
#[derive(Debug, clap::Args)]
pub struct MigrateArgs {
    /// Data folder of the embedded default (its SQLite file).
    #[arg(long, env = "FLYSCAN_DATA", default_value = "./flyscan-data")]
    data: PathBuf,
    /// Database URL (`sqlite://…` or `postgres://…`); default a SQLite file in the data folder.
    #[arg(long, env = "DATABASE_URL")]
    database_url: Option<String>,
}

pub fn run(args: MigrateArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("start the async runtime")?;
    runtime.block_on(migrate(args))
}

async fn migrate(args: MigrateArgs) -> anyhow::Result<()> {
    let url = match args.database_url.filter(|u| !u.trim().is_empty()) {
        Some(url) => url,
        None => {
            std::fs::create_dir_all(&args.data)
                .with_context(|| format!("create the data folder {}", args.data.display()))?;
            config::default_database_url(&args.data)
        }
    };
    let shown = config::redact_url(&url);
    let before = flyscan_store::migrate(&url)
        .await
        .with_context(|| format!("migrate the database {shown}"))?;
    let at = |versions: &[i64]| versions.iter().copied().max().unwrap_or(0);
    if before.pending.is_empty() {
        eprintln!(
            "{shown}: schema already current (version {})",
            at(&before.applied)
        );
    } else {
        eprintln!(
            "{shown}: applied migrations {:?}; schema now at version {}",
            before.pending,
            at(&before.pending).max(at(&before.applied))
        );
    }
    Ok(())
}
