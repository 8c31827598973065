//! `flyscan worker`: runs jobs from the queue (and the maintenance passes) until Ctrl-C or
//! SIGTERM, configured like `serve` by flags and environment.

use anyhow::Context;
use flyscan_store::{BlobStore, SystemClock, config};
use flyscan_worker::{Maintenance, MaintenanceConfig, Worker, WorkerConfig, default_registry};
use std::path::PathBuf;
use std::sync::Arc;

/// Flags of `flyscan worker`.
#[derive(Debug, clap::Args)]
pub struct WorkerArgs {
    /// Data folder of the embedded default (SQLite file and local object store).
    #[arg(long, env = "FLYSCAN_DATA", default_value = "./flyscan-data")]
    data: PathBuf,
    /// Database URL (`sqlite://…` or `postgres://…`); default a SQLite file in the data folder.
    #[arg(long, env = "DATABASE_URL")]
    database_url: Option<String>,
    /// Object store: a local path or `s3://bucket/prefix`; default `<data>/objects`.
    #[arg(long, env = "FLYSCAN_STORE_URL")]
    store_url: Option<String>,
    /// Jobs this process runs at once.
    #[arg(long, env = "FLYSCAN_WORKER_CONCURRENCY", default_value_t = 1)]
    concurrency: usize,
    #[command(flatten)]
    lease: crate::lease_arg::LeaseArg,
    /// Apply the database's pending migrations at start. Without it a configured database
    /// whose schema is behind is refused (run `flyscan migrate` once, before the workers);
    /// the embedded default SQLite file is always migrated.
    #[arg(long, env = "FLYSCAN_MIGRATE")]
    migrate: bool,
    /// Do not run lease rescue, upload expiry and retention in this process.
    #[arg(long)]
    no_maintenance: bool,
    #[command(flatten)]
    retention: crate::retention_args::RetentionArgs,
}

pub fn run(args: WorkerArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("start the async runtime")?;
    runtime.block_on(serve_jobs(args))
}

async fn serve_jobs(args: WorkerArgs) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.data)
        .with_context(|| format!("create the data folder {}", args.data.display()))?;
    let schema = config::schema_policy(args.migrate, args.database_url.as_deref());
    let database_url = args
        .database_url
        .clone()
        .filter(|u| !u.trim().is_empty())
        .unwrap_or_else(|| config::default_database_url(&args.data));
    let store_url = args
        .store_url
        .clone()
        .unwrap_or_else(|| config::default_store_url(&args.data));
    let store = flyscan_store::connect_with(&database_url, Arc::new(SystemClock), schema)
        .await
        .with_context(|| format!("open the database {}", config::redact_url(&database_url)))?;
    let blob = BlobStore::from_url(&store_url)
        .with_context(|| format!("open the object store {store_url}"))?;
    let registry = Arc::new(default_registry());
    tracing::info!(
        database = %config::redact_url(&database_url),
        objects = %blob.describe(),
        kinds = ?registry.names(),
        concurrency = args.concurrency,
        lease_s = args.lease.lease().as_secs(),
        "worker started"
    );

    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut tasks = tokio::task::JoinSet::new();
    for _ in 0..args.concurrency.max(1) {
        let worker = Worker::new(
            store.clone(),
            blob.clone(),
            registry.clone(),
            WorkerConfig::with_lease(args.lease.lease()),
        );
        let rx = stop_rx.clone();
        tasks.spawn(async move { worker.run(rx).await });
    }
    if !args.no_maintenance {
        let maintenance = Maintenance::new(
            store.clone(),
            blob.clone(),
            MaintenanceConfig {
                retention: args.retention.policy(),
                ..MaintenanceConfig::default()
            },
        );
        let rx = stop_rx.clone();
        tasks.spawn(async move { maintenance.run(rx).await });
    }
    shutdown_signal().await;
    tracing::info!("stopping: finishing the jobs in hand");
    let _ = stop_tx.send(true);
    while tasks.join_next().await.is_some() {}
    Ok(())
}

/// Ctrl-C, or SIGTERM (how containers are stopped).
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}
