//! The job runner: claim a job, hold its lease by heartbeat, run its kind's unfinished stages
//! in order (checkpointing each), then complete, fail (retry with backoff) or confirm a cancel.
//! `run_once` is one claim-and-run; `run` is the thin loop around it that waits for a notice
//! (or a poll interval) when the queue is empty.

use crate::kind::{
    ClaimedJob, JobFailure, JobKind, Registry, Report, StageContext, checkpoint_key,
};
use bytes::Bytes;
use flyscan_store::{
    Attempt, Backoff, BlobStore, Job, JobClaim, JobFail, JobId, JobProgress, JobState, JobWait,
    Notice, Store, StoreError,
};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use tokio::sync::{mpsc, oneshot, watch};

/// How a worker behaves; the defaults suit both single machine and scale-out.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Names this worker in the jobs it holds (host and pid by default).
    pub worker_id: String,
    /// How long a claim holds without a heartbeat.
    pub lease: Duration,
    /// How often the lease is renewed and a cancel request looked for (a running job stops
    /// within about this long after a cancel).
    pub heartbeat: Duration,
    /// How long an idle worker waits for a notice before looking at the queue anyway.
    pub poll: Duration,
    /// How often progress and log lines are written.
    pub report_interval: Duration,
    /// Retry delays of retryable failures.
    pub backoff: Backoff,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        WorkerConfig {
            worker_id: default_worker_id(),
            lease: Duration::from_secs(30),
            heartbeat: Duration::from_secs(1),
            poll: Duration::from_secs(2),
            report_interval: Duration::from_millis(250),
            backoff: Backoff::default(),
        }
    }
}

impl WorkerConfig {
    /// The defaults with another lease, and a heartbeat well inside it (a fifth of the lease,
    /// at most the default's second) so that a slow renewal or two never lose the claim.
    pub fn with_lease(lease: Duration) -> Self {
        WorkerConfig {
            lease,
            heartbeat: (lease / 5).min(Duration::from_secs(1)),
            ..WorkerConfig::default()
        }
    }
}

/// `<hostname>-<pid>-<n>`: unique per worker in a process.
pub fn default_worker_id() -> String {
    use std::sync::atomic::AtomicU32;
    static N: AtomicU32 = AtomicU32::new(0);
    let host = std::env::var("HOSTNAME")
        .ok()
        .filter(|h| !h.is_empty())
        .or_else(|| {
            std::fs::read_to_string("/etc/hostname")
                .ok()
                .map(|h| h.trim().to_string())
        })
        .unwrap_or_else(|| "worker".into());
    format!(
        "{host}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// How an attempt ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    Succeeded,
    /// Failed with a retryable error; queued again after a backoff.
    Retrying(JobFailure),
    /// Failed for good.
    Failed(JobFailure),
    /// Stopped after a cancel request.
    Cancelled,
    /// A stage waits for other jobs: the job is parked (queued for later) without using up
    /// an attempt.
    Waiting(String),
    /// The attempt lost its lease (or the store refused its writes): another attempt owns
    /// the job now, or will after the rescuer requeues it. Nothing more was written.
    Lost(String),
}

/// What one `run_once` did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunReport {
    pub job_id: JobId,
    pub kind: String,
    pub attempt: i32,
    pub outcome: Outcome,
    /// Stages run by this attempt.
    pub stages_run: Vec<String>,
    /// Stages skipped because an earlier attempt had checkpointed them.
    pub stages_skipped: Vec<String>,
}

/// Sent by the reporter when the attempt must stop.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Stop {
    Running,
    Cancel,
    Lost(String),
}

/// A job runner over a store and a blob store. It runs one job at a time, and its stages'
/// blocking code on one CPU slot (shared by its clones).
#[derive(Debug, Clone)]
pub struct Worker {
    store: Arc<dyn Store>,
    blob: BlobStore,
    registry: Arc<Registry>,
    config: WorkerConfig,
    /// One permit: held by a stage's blocking code (see [`StageContext::run_blocking`]).
    cpu: Arc<tokio::sync::Semaphore>,
}

impl Worker {
    pub fn new(
        store: Arc<dyn Store>,
        blob: BlobStore,
        registry: Arc<Registry>,
        config: WorkerConfig,
    ) -> Self {
        Worker {
            store,
            blob,
            registry,
            config,
            cpu: Arc::new(tokio::sync::Semaphore::new(1)),
        }
    }

    /// Waits until no blocking code of this worker runs, as after a cancel until the stopped
    /// stage's thread has returned. `run_once` waits for this before it claims.
    pub async fn cpu_free(&self) {
        // The semaphore is never closed, so acquiring only fails never.
        let _ = self.cpu.acquire().await;
    }

    pub fn config(&self) -> &WorkerConfig {
        &self.config
    }

    /// Claims one job of a registered kind and runs it to the end of this attempt.
    /// `Ok(None)`: nothing was claimable. Errors are the claim's only (a job's own failures
    /// are in the report).
    pub async fn run_once(&self) -> Result<Option<RunReport>, StoreError> {
        // A cancelled job's thread may still be unwinding: claim only with a free CPU slot.
        self.cpu_free().await;
        let claimed = self
            .store
            .job_claim(JobClaim {
                worker_id: self.config.worker_id.clone(),
                kinds: self.registry.names(),
                lease: self.config.lease,
            })
            .await?;
        let Some(job) = claimed else {
            return Ok(None);
        };
        tracing::info!(job = %job.id, kind = %job.kind, attempt = job.attempt, "claimed");
        let report = self.run_job(job).await;
        tracing::info!(job = %report.job_id, outcome = ?report.outcome, "attempt ended");
        Ok(Some(report))
    }

    /// Runs jobs until `shutdown` becomes true (the current job is finished first). When the
    /// queue is empty it sleeps until a job of its kinds is announced, or `poll` passes.
    pub async fn run(&self, mut shutdown: watch::Receiver<bool>) {
        let mut notices = self.store.subscribe();
        let kinds = self.registry.names();
        while !*shutdown.borrow() {
            match self.run_once().await {
                Ok(Some(_)) => continue,
                Ok(None) => {}
                Err(e) => {
                    tracing::warn!(error = %e, "claim failed; retrying after the poll interval")
                }
            }
            let wait = async {
                loop {
                    match notices.recv().await {
                        Ok(Notice::JobQueued { kind }) if kinds.contains(&kind) => return,
                        Ok(_) => continue,
                        Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => return,
                        Err(tokio::sync::broadcast::error::RecvError::Closed) => {
                            std::future::pending::<()>().await
                        }
                    }
                }
            };
            tokio::select! {
                _ = wait => {}
                _ = tokio::time::sleep(self.config.poll) => {}
                _ = shutdown.changed() => {}
            }
        }
    }

    async fn run_job(&self, job: Job) -> RunReport {
        let mut report = RunReport {
            job_id: job.id,
            kind: job.kind.clone(),
            attempt: job.attempt,
            outcome: Outcome::Lost(String::new()),
            stages_run: Vec::new(),
            stages_skipped: Vec::new(),
        };
        let attempt = Attempt::of(&job);
        let prepared = self.prepare(job);
        let (job, kind, stages, workdir) = match prepared {
            Ok(p) => p,
            Err(failure) => {
                report.outcome = self.fail(attempt, failure).await;
                return report;
            }
        };

        let (reports_tx, reports_rx) = mpsc::unbounded_channel();
        let cancelled = Arc::new(AtomicBool::new(false));
        let checkpoints: BTreeMap<String, String> = job
            .stages
            .iter()
            .filter_map(|s| s.checkpoint_key.clone().map(|k| (s.name.clone(), k)))
            .collect();
        let ctx = Arc::new(StageContext {
            job: job.clone(),
            store: self.store.clone(),
            blob: self.blob.clone(),
            workdir: workdir.path().to_path_buf(),
            stage: std::sync::Mutex::new(String::new()),
            reports: reports_tx,
            cancelled: cancelled.clone(),
            checkpoints: std::sync::Mutex::new(checkpoints.clone()),
            cpu: self.cpu.clone(),
        });
        let (stop_tx, mut stop_rx) = watch::channel(Stop::Running);
        let (done_tx, done_rx) = oneshot::channel();
        let reporter = tokio::spawn(reporter(
            self.store.clone(),
            attempt,
            self.config.clone(),
            stages.clone(),
            reports_rx,
            done_rx,
            stop_tx,
            cancelled,
        ));

        let result = self
            .run_stages(
                &kind,
                &stages,
                &ctx,
                &checkpoints,
                &mut stop_rx,
                &mut report,
            )
            .await;
        // The one place a stage's failure becomes the job's: no scratch path reaches the API.
        let result = match result {
            Err(StageEnd::Failed(failure)) => Err(StageEnd::Failed(
                failure.relative_to_scratch(workdir.path()),
            )),
            other => other,
        };
        // Let the reporter write what is pending, then end the attempt.
        let _ = done_tx.send(());
        let _ = reporter.await;
        let stop = stop_rx.borrow().clone();
        report.outcome = match (result, stop) {
            (_, Stop::Lost(why)) => Outcome::Lost(why),
            (Err(StageEnd::Lost(why)), _) => Outcome::Lost(why),
            (Err(StageEnd::Cancelled), _) | (_, Stop::Cancel) => {
                match self.store.job_cancel_confirm(attempt).await {
                    Ok(_) => Outcome::Cancelled,
                    Err(e) => Outcome::Lost(e.to_string()),
                }
            }
            (Ok(value), Stop::Running) => match self.store.job_complete(attempt, value).await {
                Ok(_) => Outcome::Succeeded,
                Err(e) => Outcome::Lost(e.to_string()),
            },
            (Err(StageEnd::Failed(failure)), Stop::Running) if failure.is_waiting() => {
                let until = self.store.now()
                    + chrono::Duration::from_std(kind.recheck())
                        .unwrap_or(chrono::Duration::seconds(30));
                match self
                    .store
                    .job_wait(JobWait {
                        attempt,
                        until,
                        reason: failure.message.clone(),
                    })
                    .await
                {
                    Ok(job) if job.state == JobState::Cancelled => Outcome::Cancelled,
                    Ok(_) => Outcome::Waiting(failure.message),
                    Err(e) => Outcome::Lost(e.to_string()),
                }
            }
            (Err(StageEnd::Failed(failure)), Stop::Running) => self.fail(attempt, failure).await,
        };
        drop(ctx);
        if let Err(e) = workdir.close() {
            tracing::warn!(error = %e, "could not remove a job's scratch folder");
        }
        report
    }

    /// Reads the job's params into their type (once), picks its kind and lists its stages.
    fn prepare(&self, job: Job) -> Result<Prepared, JobFailure> {
        let job = ClaimedJob::read(job)?;
        let kind = self.registry.get(&job).ok_or_else(|| {
            JobFailure::permanent(
                "unknown_kind",
                format!("no worker kind {:?} is registered", job.kind),
            )
        })?;
        let stages = kind.stages(&job)?;
        let workdir = tempfile::Builder::new()
            .prefix("flyscan-job-")
            .tempdir()
            .map_err(JobFailure::from)?;
        Ok((job, kind, stages, workdir))
    }

    async fn fail(&self, attempt: Attempt, failure: JobFailure) -> Outcome {
        match self
            .store
            .job_fail(JobFail {
                attempt,
                error: failure.to_job_error(),
                backoff: self.config.backoff,
            })
            .await
        {
            Ok(job) if job.state == JobState::Queued => Outcome::Retrying(failure),
            Ok(_) => Outcome::Failed(failure),
            Err(e) => Outcome::Lost(e.to_string()),
        }
    }

    /// The stages an earlier attempt finished whose checkpoints this build reads: from the
    /// first one written in another format (an older build's, see
    /// [`JobKind::checkpoint_version`]), that stage and the ones after it run again, which
    /// the log says.
    async fn readable_checkpoints(
        &self,
        kind: &Arc<dyn JobKind>,
        stages: &[String],
        ctx: &StageContext,
        finished: &BTreeMap<String, String>,
    ) -> Result<BTreeMap<String, String>, StageEnd> {
        let want = kind.checkpoint_version();
        let mut readable = BTreeMap::new();
        for stage in stages {
            let Some(key) = finished.get(stage) else {
                break;
            };
            let head = match self.blob.head(key).await {
                Ok(Some(info)) => self
                    .blob
                    .get_range(key, 0..info.size.min(crate::kind::CHECKPOINT_HEAD_BYTES))
                    .await
                    .map(Some),
                Ok(None) => Ok(None),
                Err(e) => Err(e),
            }
            .map_err(|e| StageEnd::Failed(e.into()))?;
            let version = head
                .as_deref()
                .and_then(|h| crate::kind::checkpoint_version_of(&ctx.job.kind, h).0);
            if version != Some(want) {
                let found = match (head.is_some(), version) {
                    (false, _) => "is missing".to_string(),
                    (true, Some(v)) => format!("is in format v{v}"),
                    (true, None) => "names another kind".to_string(),
                };
                ctx.log(format!(
                    "the checkpoint of stage {stage} {found}, this build reads v{want}: running \
                     {stage} and the stages after it again"
                ));
                break;
            }
            readable.insert(stage.clone(), key.clone());
        }
        Ok(readable)
    }

    async fn run_stages(
        &self,
        kind: &Arc<dyn JobKind>,
        stages: &[String],
        ctx: &Arc<StageContext>,
        finished: &BTreeMap<String, String>,
        stop: &mut watch::Receiver<Stop>,
        report: &mut RunReport,
    ) -> Result<serde_json::Value, StageEnd> {
        let finished = self
            .readable_checkpoints(kind, stages, ctx, finished)
            .await?;
        if let Ok(mut c) = ctx.checkpoints.lock() {
            c.clone_from(&finished);
        }
        for stage in stages {
            if finished.contains_key(stage) {
                report.stages_skipped.push(stage.clone());
                continue;
            }
            if let Ok(mut s) = ctx.stage.lock() {
                s.clone_from(stage);
            }
            ctx.log(format!("attempt {}: {stage} started", ctx.job.attempt));
            ctx.progress(0.0);
            report.stages_run.push(stage.clone());
            let started = std::time::Instant::now();
            let task = {
                let (kind, ctx, stage) = (kind.clone(), ctx.clone(), stage.clone());
                tokio::spawn(async move { kind.run_stage(&stage, &ctx).await })
            };
            let bytes = until_stopped(task, stop).await?;
            let duration = started.elapsed();
            let key = checkpoint_key(&ctx.job, stage);
            let envelope =
                crate::kind::checkpoint_envelope(&ctx.job.kind, kind.checkpoint_version());
            let mut object = Vec::with_capacity(envelope.len() + bytes.len());
            object.extend_from_slice(envelope.as_bytes());
            object.extend_from_slice(&bytes);
            self.blob
                .put(&key, Bytes::from(object))
                .await
                .map_err(|e| StageEnd::Failed(e.into()))?;
            match self
                .store
                .job_checkpoint_stage(flyscan_store::JobCheckpoint {
                    attempt: ctx.attempt(),
                    stage: stage.clone(),
                    checkpoint_key: key.clone(),
                    duration,
                })
                .await
            {
                Ok(()) => {}
                Err(e @ StoreError::Fenced { .. }) => return Err(StageEnd::Lost(e.to_string())),
                Err(e) => return Err(StageEnd::Failed(e.into())),
            }
            if let Ok(mut c) = ctx.checkpoints.lock() {
                c.insert(stage.clone(), key);
            }
            ctx.log(format!("attempt {}: {stage} finished", ctx.job.attempt));
        }
        let task = {
            let (kind, ctx) = (kind.clone(), ctx.clone());
            tokio::spawn(async move { kind.finish(&ctx).await })
        };
        until_stopped(task, stop).await
    }
}

/// A claimed job ready to run: its typed params, its kind, its stages and a scratch folder.
type Prepared = (ClaimedJob, Arc<dyn JobKind>, Vec<String>, tempfile::TempDir);

/// How a stage sequence ended other than by success.
enum StageEnd {
    Failed(JobFailure),
    Cancelled,
    Lost(String),
}

/// Awaits a stage task unless a cancel or a lost lease comes first (then aborts it).
async fn until_stopped<T>(
    task: tokio::task::JoinHandle<Result<T, JobFailure>>,
    stop: &mut watch::Receiver<Stop>,
) -> Result<T, StageEnd> {
    // If the runner itself is dropped (its process shutting down), the stage goes with it.
    let mut task = AbortOnDrop(task);
    let task = &mut task.0;
    let stopped = async {
        // Clone out of the guard at once: it must not be held across an await.
        let seen = stop
            .wait_for(|s| *s != Stop::Running)
            .await
            .map(|s| s.clone());
        match seen {
            Ok(s) => s,
            Err(_) => std::future::pending().await,
        }
    };
    tokio::select! {
        joined = &mut *task => match joined {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(f)) => Err(StageEnd::Failed(f)),
            Err(e) if e.is_panic() => Err(StageEnd::Failed(JobFailure::permanent(
                "panic",
                "the stage panicked (a bug in the job kind)",
            ))),
            Err(_) => Err(StageEnd::Failed(JobFailure::retryable("aborted", "the stage was aborted"))),
        },
        s = stopped => {
            task.abort();
            Err(match s {
                Stop::Lost(why) => StageEnd::Lost(why),
                _ => StageEnd::Cancelled,
            })
        }
    }
}

/// Aborts a spawned task when dropped.
struct AbortOnDrop<T>(tokio::task::JoinHandle<T>);

impl<T> Drop for AbortOnDrop<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Renews the lease, looks for cancel requests, and writes progress and logs in batches,
/// until told the attempt is done (then flushes). Tells the runner to stop on a cancel
/// request or a lost lease.
#[allow(clippy::too_many_arguments)]
async fn reporter(
    store: Arc<dyn Store>,
    attempt: Attempt,
    config: WorkerConfig,
    stages: Vec<String>,
    mut reports: mpsc::UnboundedReceiver<Report>,
    mut done: oneshot::Receiver<()>,
    stop: watch::Sender<Stop>,
    cancelled: Arc<AtomicBool>,
) {
    let mut heartbeat = tokio::time::interval(config.heartbeat);
    heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    heartbeat.tick().await;
    let mut flush_tick = tokio::time::interval(config.report_interval);
    flush_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut pending = Pending::default();
    let lose = |why: String| {
        cancelled.store(true, Ordering::Relaxed);
        let _ = stop.send(Stop::Lost(why));
    };
    loop {
        tokio::select! {
            _ = heartbeat.tick() => match store.job_heartbeat(attempt, config.lease).await {
                Ok(hb) => {
                    if hb.cancel_requested && *stop.borrow() == Stop::Running {
                        cancelled.store(true, Ordering::Relaxed);
                        let _ = stop.send(Stop::Cancel);
                    }
                }
                Err(e @ StoreError::Fenced { .. }) => {
                    lose(e.to_string());
                    return;
                }
                Err(e) => tracing::warn!(error = %e, "heartbeat failed; the lease still runs"),
            },
            _ = flush_tick.tick() => {
                if let Err(why) = pending.flush(&*store, attempt, &stages).await {
                    lose(why);
                    return;
                }
            }
            msg = reports.recv() => match msg {
                Some(m) => pending.add(m),
                None => {
                    // Every sender is gone; wait for the end of the attempt.
                    let _ = (&mut done).await;
                    let _ = pending.flush(&*store, attempt, &stages).await;
                    return;
                }
            },
            _ = &mut done => {
                while let Ok(m) = reports.try_recv() {
                    pending.add(m);
                }
                if let Err(why) = pending.flush(&*store, attempt, &stages).await {
                    lose(why);
                }
                return;
            }
        }
    }
}

/// Progress and log lines not yet written.
#[derive(Default)]
struct Pending {
    logs: Vec<String>,
    /// Latest fraction per stage, in report order.
    progress: Vec<(String, f64)>,
}

impl Pending {
    fn add(&mut self, r: Report) {
        match r {
            Report::Log(l) => self.logs.push(l),
            Report::Progress { stage, fraction } => {
                match self.progress.iter_mut().find(|(s, _)| *s == stage) {
                    Some(p) => p.1 = p.1.max(fraction),
                    None => self.progress.push((stage, fraction)),
                }
            }
        }
    }

    /// Writes everything pending; Err(reason) when the attempt was fenced off.
    async fn flush(
        &mut self,
        store: &dyn Store,
        attempt: Attempt,
        stages: &[String],
    ) -> Result<(), String> {
        let outcome = |r: Result<(), StoreError>| match r {
            Ok(()) => Ok(()),
            Err(e @ StoreError::Fenced { .. }) => Err(e.to_string()),
            Err(e) => {
                tracing::warn!(error = %e, "could not write progress or logs");
                Ok(())
            }
        };
        if !self.logs.is_empty() {
            let lines = std::mem::take(&mut self.logs);
            outcome(store.job_log_append(attempt, &lines).await)?;
        }
        let n = stages.len().max(1) as f64;
        for (stage, fraction) in std::mem::take(&mut self.progress) {
            let index = stages.iter().position(|s| *s == stage).unwrap_or(0) as f64;
            let overall = ((index + fraction) / n).clamp(0.0, 1.0);
            outcome(
                store
                    .job_progress(JobProgress {
                        attempt,
                        stage,
                        stage_fraction: fraction,
                        overall_fraction: overall,
                    })
                    .await,
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod lease_tests {
    use super::*;

    #[test]
    fn the_heartbeat_stays_well_inside_any_lease() {
        assert_eq!(
            WorkerConfig::with_lease(Duration::from_secs(30)).heartbeat,
            WorkerConfig::default().heartbeat
        );
        let short = WorkerConfig::with_lease(Duration::from_secs(2));
        assert_eq!(short.lease, Duration::from_secs(2));
        assert_eq!(short.heartbeat, Duration::from_millis(400));
    }
}
