//! flyscan-worker: the job runner (DESIGN §6). Claims jobs from the store, holds their lease
//! by heartbeat, runs each kind's stages in order with a checkpoint in object storage after
//! every stage (so another worker resumes a dead worker's job at its first unfinished stage),
//! publishes artifacts with SHA-256, honours cancels, and classifies failures for retry.
//! Maintenance (lease rescue, upload expiry) lives here too. Never serves HTTP.

pub mod kind;
pub mod kinds;
pub mod maintenance;
pub mod runner;
#[cfg(feature = "testkit")]
pub mod testkit;

pub use kind::{
    ClaimedJob, JobFailure, JobKind, Registry, StageContext, StagedFile, WAITING, artifact_key,
    checkpoint_envelope, checkpoint_key, checkpoint_version_of,
};
pub use kinds::default_registry;
pub use maintenance::{
    DeleteRetryCounts, ExpiryCounts, Maintenance, MaintenanceConfig, MaintenanceCounts, Retention,
    RetentionCounts,
};
pub use runner::{Outcome, RunReport, Worker, WorkerConfig, default_worker_id};
