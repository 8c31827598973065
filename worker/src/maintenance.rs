//! Maintenance of the queue and the uploads: requeue jobs whose worker vanished (lease
//! rescue) and delete uploads that stopped before completing (tus expiration). Each is a
//! `*_once` pass that returns counts (tests call it directly) inside a thin loop.
//! Running it in several processes at once is safe: every change is a conditional update.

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
        }
    }
}

/// What one upload-expiry pass did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ExpiryCounts {
    pub expired: u64,
    /// Uploads whose bytes could not be deleted (logged; the record is gone).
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
            let deleted = match &u.multipart_id {
                Some(id) => self.blob.multipart_abort(&u.object_key, id).await,
                None => Ok(()),
            };
            // The data and every tail of a PATCH cut short (`tail-*`) share the upload's
            // prefix; a key of another layout is deleted alone.
            let deleted = match (deleted, flyscan_store::upload_prefix(&u.object_key)) {
                (Ok(()), Some(prefix)) => self.blob.delete_prefix(prefix).await.map(|_| ()),
                (Ok(()), None) => self.blob.delete(&u.object_key).await,
                (Err(e), _) => Err(e),
            };
            if let Err(e) = deleted {
                counts.delete_errors += 1;
                tracing::warn!(upload = %u.id, error = %e, "could not delete an expired upload's bytes");
            }
        }
        if counts.expired > 0 {
            tracing::info!(?counts, "expired stale uploads");
        }
        Ok(counts)
    }

    /// Runs both passes at their intervals until `shutdown` becomes true.
    pub async fn run(&self, mut shutdown: watch::Receiver<bool>) {
        let mut rescue = tokio::time::interval(self.config.rescue_interval);
        let mut expiry = tokio::time::interval(self.config.expiry_interval);
        rescue.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        expiry.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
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
                }
                _ = shutdown.changed() => {}
            }
        }
    }
}
