//! Maintenance of the queue and the uploads: requeue jobs whose worker vanished (lease
//! rescue); delete uploads that stopped before completing (tus expiration) and sign-in codes
//! nobody used in time; apply the retention policy (finished jobs' per-attempt objects,
//! completed uploads no capture uses, and, when configured, whole finished jobs); and retry
//! object deletes that failed (or that a process died before doing) until the objects are
//! gone. Each is a `*_once` pass that returns counts (tests call it directly,
//! [`Maintenance::run_once`] runs them all) inside a thin loop; time is the store's clock, so
//! tests move it. Running it in several processes at once is safe: every change is a
//! conditional update, and deletes of objects are idempotent.

use flyscan_store::purge;
use flyscan_store::{Backoff, BlobStore, JobRescue, RescueCounts, Store, StoreError};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// Intervals and batch sizes of the maintenance passes.
#[derive(Debug, Clone, Copy)]
pub struct MaintenanceConfig {
    /// How often expired leases are looked for.
    pub rescue_interval: Duration,
    /// Jobs rescued per pass at most.
    pub rescue_limit: u32,
    /// Backoff of a job whose worker vanished.
    pub rescue_backoff: Backoff,
    /// How often stale uploads are looked for.
    pub expiry_interval: Duration,
    /// Uploads expired per pass at most.
    pub expiry_limit: u32,
    /// What is kept how long after it is done with.
    pub retention: Retention,
}

/// The retention policy: how long after a job finished (or an upload completed) its data is
/// kept; None keeps it for ever.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Retention {
    /// A finished job's objects other than its artifacts (checkpoints, staged outputs of
    /// earlier attempts); a retry of the job then starts over.
    pub attempt_objects: Option<Duration>,
    /// A completed upload that no capture uses (its record and bytes).
    pub completed_uploads: Option<Duration>,
    /// A whole finished job, artifacts included (its children with it).
    pub jobs: Option<Duration>,
    /// How often the policy is applied.
    pub interval: Duration,
    /// Records handled per kind and pass at most.
    pub limit: u32,
}

impl Default for Retention {
    fn default() -> Self {
        Retention {
            attempt_objects: Some(Duration::from_secs(7 * 24 * 3600)),
            completed_uploads: Some(Duration::from_secs(7 * 24 * 3600)),
            jobs: None,
            interval: Duration::from_secs(600),
            limit: 100,
        }
    }
}

/// What one retention pass did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RetentionCounts {
    /// Finished jobs whose per-attempt objects were swept, and objects deleted by that.
    pub jobs_swept: u64,
    pub objects_swept: u64,
    /// Completed uploads removed.
    pub uploads_removed: u64,
    /// Whole jobs deleted (children included).
    pub jobs_deleted: u64,
    /// Deletes that failed (recorded; the maintenance tries them again).
    pub delete_errors: u64,
}

/// What one pass over the recorded object deletes did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeleteRetryCounts {
    /// Recorded deletes that were due and tried.
    pub tried: u64,
    /// Of those, the ones that went (their rows are forgotten).
    pub done: u64,
    /// Objects deleted by them.
    pub objects: u64,
}

/// What one [`Maintenance::run_once`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MaintenanceCounts {
    pub rescued: RescueCounts,
    pub expired: ExpiryCounts,
    /// Sign-in codes deleted unused after their expiry.
    pub signin_codes_expired: u64,
    pub retention: RetentionCounts,
    pub deletes: DeleteRetryCounts,
}

impl Default for MaintenanceConfig {
    fn default() -> Self {
        MaintenanceConfig {
            rescue_interval: Duration::from_secs(5),
            rescue_limit: 100,
            rescue_backoff: Backoff {
                base: Duration::from_secs(1),
                max: Duration::from_secs(60),
            },
            expiry_interval: Duration::from_secs(60),
            expiry_limit: 100,
            retention: Retention::default(),
        }
    }
}

/// What one upload-expiry pass did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ExpiryCounts {
    pub expired: u64,
    /// Deletes of their bytes that failed (recorded; tried again later).
    pub delete_errors: u64,
}

/// The maintenance services over one store and blob store.
#[derive(Debug, Clone)]
pub struct Maintenance {
    store: Arc<dyn Store>,
    blob: BlobStore,
    config: MaintenanceConfig,
}

impl Maintenance {
    pub fn new(store: Arc<dyn Store>, blob: BlobStore, config: MaintenanceConfig) -> Self {
        Maintenance {
            store,
            blob,
            config,
        }
    }

    /// One pass of the rescuer.
    pub async fn rescue_once(&self) -> Result<RescueCounts, StoreError> {
        let counts = self
            .store
            .job_rescue_expired(JobRescue {
                limit: self.config.rescue_limit,
                backoff: self.config.rescue_backoff,
            })
            .await?;
        if counts != RescueCounts::default() {
            tracing::info!(?counts, "rescued jobs with expired leases");
        }
        Ok(counts)
    }

    /// One pass of upload expiry: drops the records and deletes their bytes (the multipart
    /// upload, the data, and the tails).
    pub async fn expire_uploads_once(&self) -> Result<ExpiryCounts, StoreError> {
        let expired = self
            .store
            .upload_expire_stale(self.config.expiry_limit)
            .await?;
        let mut counts = ExpiryCounts::default();
        for u in expired {
            counts.expired += 1;
            counts.delete_errors += self.purge(&purge::upload_targets(&u)).await;
        }
        if counts.expired > 0 {
            tracing::info!(?counts, "expired stale uploads");
        }
        Ok(counts)
    }

    /// Deletes sign-in codes past their expiry (by the store's clock), at most the expiry
    /// limit per pass.
    pub async fn expire_signin_codes_once(&self) -> Result<u64, StoreError> {
        let n = self
            .store
            .signin_code_sweep(self.config.expiry_limit)
            .await?;
        if n > 0 {
            tracing::info!(codes = n, "deleted expired sign-in codes");
        }
        Ok(n)
    }

    /// One pass of the retention policy, by the store's clock.
    pub async fn retention_once(&self) -> Result<RetentionCounts, StoreError> {
        let policy = self.config.retention;
        let now = self.store.now();
        let before =
            |age: Duration| now - chrono::Duration::from_std(age).unwrap_or(chrono::Duration::MAX);
        let mut counts = RetentionCounts::default();
        if let Some(age) = policy.jobs {
            for id in self
                .store
                .job_list_finished_before(before(age), policy.limit)
                .await?
            {
                let ids = match self.store.job_delete(id, None).await {
                    Ok(ids) => ids,
                    // Still an input of a job under way (or gone meanwhile): a later pass.
                    Err(StoreError::Conflict(_) | StoreError::NotFound { .. }) => continue,
                    Err(e) => return Err(e),
                };
                for job in ids {
                    counts.jobs_deleted += 1;
                    counts.delete_errors += self.purge(&purge::job_targets(job)).await;
                }
            }
        }
        if let Some(age) = policy.attempt_objects {
            for swept in self
                .store
                .job_sweep_finished(before(age), policy.limit)
                .await?
            {
                counts.jobs_swept += 1;
                match purge::sweep_job(&self.blob, &swept).await {
                    Ok(n) => counts.objects_swept += n as u64,
                    Err(e) => {
                        counts.delete_errors += 1;
                        tracing::warn!(job = %swept.job_id, error = %e, "could not sweep a job's objects");
                    }
                }
            }
        }
        if let Some(age) = policy.completed_uploads {
            for u in self
                .store
                .upload_expire_completed(before(age), policy.limit)
                .await?
            {
                counts.uploads_removed += 1;
                counts.delete_errors += self.purge(&purge::upload_targets(&u)).await;
            }
        }
        if counts != RetentionCounts::default() {
            tracing::info!(?counts, "applied the retention policy");
        }
        Ok(counts)
    }

    /// Deletes `targets` now; answers how many failed (recorded for a retry).
    async fn purge(&self, targets: &[flyscan_store::DeleteTarget]) -> u64 {
        let report = purge::purge(self.store.as_ref(), &self.blob, targets).await;
        report.failed.len() as u64
    }

    /// One pass over the recorded object deletes that are due: each is tried again, and
    /// forgotten once it succeeds (a failure puts it off longer).
    pub async fn retry_deletes_once(&self) -> Result<DeleteRetryCounts, StoreError> {
        let due = self
            .store
            .object_deletes_due(self.config.expiry_limit)
            .await?;
        let targets: Vec<_> = due.into_iter().map(|d| d.target).collect();
        let report = purge::purge(self.store.as_ref(), &self.blob, &targets).await;
        let counts = DeleteRetryCounts {
            tried: targets.len() as u64,
            done: (targets.len() - report.failed.len()) as u64,
            objects: report.deleted as u64,
        };
        if counts.tried > 0 {
            tracing::info!(?counts, "retried recorded object deletes");
        }
        Ok(counts)
    }

    /// Every pass once: lease rescue, upload and sign-in code expiry, retention, recorded
    /// deletes.
    pub async fn run_once(&self) -> Result<MaintenanceCounts, StoreError> {
        Ok(MaintenanceCounts {
            rescued: self.rescue_once().await?,
            expired: self.expire_uploads_once().await?,
            signin_codes_expired: self.expire_signin_codes_once().await?,
            retention: self.retention_once().await?,
            deletes: self.retry_deletes_once().await?,
        })
    }

    /// Runs the passes at their intervals until `shutdown` becomes true.
    pub async fn run(&self, mut shutdown: watch::Receiver<bool>) {
        let mut rescue = tokio::time::interval(self.config.rescue_interval);
        let mut expiry = tokio::time::interval(self.config.expiry_interval);
        let mut retention = tokio::time::interval(self.config.retention.interval);
        rescue.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        expiry.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        retention.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        while !*shutdown.borrow() {
            tokio::select! {
                _ = rescue.tick() => {
                    if let Err(e) = self.rescue_once().await {
                        tracing::warn!(error = %e, "lease rescue failed");
                    }
                }
                _ = expiry.tick() => {
                    if let Err(e) = self.expire_uploads_once().await {
                        tracing::warn!(error = %e, "upload expiry failed");
                    }
                    if let Err(e) = self.retry_deletes_once().await {
                        tracing::warn!(error = %e, "retrying object deletes failed");
                    }
                    if let Err(e) = self.expire_signin_codes_once().await {
                        tracing::warn!(error = %e, "sign-in code expiry failed");
                    }
                }
                _ = retention.tick() => {
                    if let Err(e) = self.retention_once().await {
                        tracing::warn!(error = %e, "retention failed");
                    }
                }
                _ = shutdown.changed() => {}
            }
        }
    }
}
