//! `flyscan serve`: the HTTP service, and (unless `--workers 0`) N workers in the same
//! process. The server crate never runs the pipeline; this command composes it with the
//! worker crate. The embedded default is SQLite + a local folder in `--data`.

use std::sync::Arc;

use anyhow::Context;
use flyscan_server::ServerConfig;
use flyscan_worker::{
    Maintenance, MaintenanceConfig, Worker, WorkerConfig, default_registry, default_worker_id,
};

/// Flags of `flyscan serve` (every one also read from the environment).
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    server: ServerConfig,
    /// Workers run inside this process (0: queue only, for scale-out with `flyscan worker`).
    #[arg(long, env = "FLYSCAN_WORKERS", default_value_t = 1)]
    workers: usize,
    #[command(flatten)]
    retention: crate::retention_args::RetentionArgs,
    #[command(flatten)]
    lease: crate::lease_arg::LeaseArg,
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("start the async runtime")?;
    runtime.block_on(serve(args))
}

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let registry = Arc::new(default_registry());
    let state = flyscan_server::open_state(&args.server)
        .await
        .context("open the database and the object store")?;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut tasks = tokio::task::JoinSet::new();
    for index in 0..args.workers {
        let config = WorkerConfig {
            worker_id: format!("{}-{index}", default_worker_id()),
            ..WorkerConfig::with_lease(args.lease.lease())
        };
        let worker = Worker::new(
            state.store.clone(),
            state.blobs.clone(),
            registry.clone(),
            config,
        );
        let rx = stop_rx.clone();
        tasks.spawn(async move { worker.run(rx).await });
    }
    if args.workers > 0 {
        // Lease rescue (a job whose in-process worker died is queued again), upload expiry
        // and retention.
        let maintenance = Maintenance::new(
            state.store.clone(),
            state.blobs.clone(),
            MaintenanceConfig {
                retention: args.retention.policy(),
                ..MaintenanceConfig::default()
            },
        );
        let rx = stop_rx.clone();
        tasks.spawn(async move { maintenance.run(rx).await });
    }
    let mut server_stop = stop_rx.clone();
    let running = flyscan_server::start(args.server.listen, state, async move {
        let _ = server_stop.wait_for(|stop| *stop).await;
    })
    .await
    .with_context(|| format!("listen on {}", args.server.listen))?;
    eprintln!(
        "flyscan serving on http://{} ({} in-process worker{}); API docs at /docs, OpenAPI at /openapi.json",
        running.addr,
        args.workers,
        if args.workers == 1 { "" } else { "s" }
    );
    shutdown_signal().await;
    tracing::info!("stopping: finishing requests and the jobs in hand");
    let _ = stop_tx.send(true);
    running.wait().await.context("the server failed")?;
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
            Ok(mut signal) => {
                signal.recv().await;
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
