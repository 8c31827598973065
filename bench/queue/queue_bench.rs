//! Queue benchmarks (not tests): claim latency, idle wake-up latency, and 1,000 no-op jobs
//! drained by 4 workers, on SQLite and PostgreSQL, each job checked done exactly once in the
//! database. Run by `bench/queue/run.sh`; prints a Markdown table.
#![allow(clippy::unwrap_used)]

use flyscan_store::testkit::{BlobBackend, DbBackend, test_blob, test_db};
use flyscan_store::{JobClaim, JobCreate, JobState, Store};
use flyscan_worker::testkit::Noop;
use flyscan_worker::{Registry, Worker, WorkerConfig};
use std::sync::Arc;
use std::time::{Duration, Instant};

const DRAIN_JOBS: usize = 1000;
const WORKERS: usize = 4;
const CLAIMS: usize = 300;
const WAKEUPS: usize = 20;

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn ms(d: Duration) -> String {
    format!("{:.2}", d.as_secs_f64() * 1e3)
}

async fn queue_n(store: &Arc<dyn Store>, project: flyscan_store::ProjectId, kind: &str, n: usize) {
    for _ in 0..n {
        store
            .job_create(JobCreate::new(project, kind, serde_json::json!({})))
            .await
            .unwrap();
    }
}

/// Count check through a separate connection: every job succeeded on its first attempt and
/// was claimed exactly once.
async fn check_exactly_once(url: &str, n: usize) -> (i64, i64) {
    const DONE: &str =
        "SELECT COUNT(*) FROM jobs WHERE kind = 'noop' AND state = 'succeeded' AND attempt = 1";
    const CLAIMED_NOT_ONCE: &str = "SELECT COUNT(*) FROM (SELECT job_id FROM job_events \
        WHERE kind = 'claimed' GROUP BY job_id HAVING COUNT(*) <> 1) t";
    let (done, bad): (i64, i64) = if url.starts_with("sqlite:") {
        let pool = sqlx::SqlitePool::connect(url).await.unwrap();
        let d: (i64,) = sqlx::query_as(DONE).fetch_one(&pool).await.unwrap();
        let b: (i64,) = sqlx::query_as(CLAIMED_NOT_ONCE)
            .fetch_one(&pool)
            .await
            .unwrap();
        (d.0, b.0)
    } else {
        let pool = sqlx::PgPool::connect(url).await.unwrap();
        let d: (i64,) = sqlx::query_as(DONE).fetch_one(&pool).await.unwrap();
        let b: (i64,) = sqlx::query_as(CLAIMED_NOT_ONCE)
            .fetch_one(&pool)
            .await
            .unwrap();
        (d.0, b.0)
    };
    assert_eq!(done as usize, n, "jobs done exactly once");
    assert_eq!(bad, 0, "jobs claimed other than once");
    (done, bad)
}

async fn bench(backend: DbBackend) -> Option<String> {
    let name = format!("{backend:?}");
    let db = test_db(backend, "queue_bench").await?;
    let blob = test_blob(BlobBackend::Local, "queue_bench")?;
    let project = db.store.project_create("bench").await.unwrap();
    let mut registry = Registry::new();
    registry.register(Noop);
    let registry = Arc::new(registry);

    // 1. Claim latency: one job_claim call on a queue of CLAIMS jobs.
    queue_n(&db.store, project.id, "claimbench", CLAIMS).await;
    let mut lat = Vec::with_capacity(CLAIMS);
    for _ in 0..CLAIMS {
        let t = Instant::now();
        let j = db
            .store
            .job_claim(JobClaim {
                worker_id: "bench".into(),
                kinds: vec!["claimbench".into()],
                lease: Duration::from_secs(30),
            })
            .await
            .unwrap();
        lat.push(t.elapsed());
        assert!(j.is_some());
    }
    lat.sort();

    // 2. Idle wake-up: a waiting worker (poll 60 s) until it has claimed a new job.
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let idle = Worker::new(
        db.store.clone(),
        blob.blob.clone(),
        registry.clone(),
        WorkerConfig {
            poll: Duration::from_secs(60),
            ..WorkerConfig::default()
        },
    );
    let idle_task = tokio::spawn(async move { idle.run(stop_rx).await });
    let mut wake = Vec::new();
    for _ in 0..WAKEUPS {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let t = Instant::now();
        let job = db
            .store
            .job_create(JobCreate::new(project.id, "noop", serde_json::json!({})))
            .await
            .unwrap()
            .job;
        loop {
            let j = db.store.job_get(job.id, None).await.unwrap();
            if j.state != JobState::Queued {
                break;
            }
            tokio::time::sleep(Duration::from_micros(500)).await;
        }
        wake.push(t.elapsed());
        while db.store.job_get(job.id, None).await.unwrap().state != JobState::Succeeded {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    }
    stop_tx.send(true).unwrap();
    idle_task.await.unwrap();
    wake.sort();

    // 3. Drain: DRAIN_JOBS no-op jobs, WORKERS workers.
    queue_n(&db.store, project.id, "noop", DRAIN_JOBS).await;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let t = Instant::now();
    let mut tasks = Vec::new();
    for i in 0..WORKERS {
        let w = Worker::new(
            db.store.clone(),
            blob.blob.clone(),
            registry.clone(),
            WorkerConfig {
                worker_id: format!("bench-{i}"),
                ..WorkerConfig::default()
            },
        );
        let rx = stop_rx.clone();
        tasks.push(tokio::spawn(async move { w.run(rx).await }));
    }
    let total = DRAIN_JOBS + WAKEUPS;
    loop {
        let s = db.store.queue_stats().await.unwrap();
        let done = s
            .counts
            .get(&("noop".to_string(), JobState::Succeeded))
            .copied()
            .unwrap_or(0);
        if done as usize >= total {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let drain = t.elapsed();
    stop_tx.send(true).unwrap();
    for task in tasks {
        task.await.unwrap();
    }
    check_exactly_once(&db.url, total).await;

    Some(format!(
        "| {name} | {} | {} | {} | {} | {} | {:.1} s | {:.0} | yes ({total} of {total}) |",
        ms(percentile(&lat, 0.5)),
        ms(percentile(&lat, 0.95)),
        ms(percentile(&wake, 0.5)),
        ms(percentile(&wake, 0.95)),
        ms(*wake.last().unwrap()),
        drain.as_secs_f64(),
        DRAIN_JOBS as f64 / drain.as_secs_f64(),
    ))
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    println!(
        "| backend | claim p50 ms | claim p95 ms | wake-up p50 ms | wake-up p95 ms | wake-up max ms | drain {DRAIN_JOBS} jobs, {WORKERS} workers | jobs/s | each done exactly once |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for backend in [DbBackend::Sqlite, DbBackend::Postgres] {
        if let Some(row) = bench(backend).await {
            println!("{row}");
        }
    }
}
