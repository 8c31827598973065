//! The retention policy's flags, shared by `serve` and `worker` (whichever runs the
//! maintenance passes applies it): how long finished jobs' per-attempt objects, completed
//! uploads no capture uses, and whole finished jobs are kept.

use flyscan_worker::Retention;
use std::time::Duration;

/// Flags (and environment) of the retention policy; 0 keeps for ever.
#[derive(Debug, Clone, clap::Args)]
pub struct RetentionArgs {
    /// Hours a finished job's checkpoints and other per-attempt objects (not its artifacts)
    /// are kept; a retry after that starts over.
    #[arg(
        long,
        env = "FLYSCAN_RETAIN_ATTEMPT_OBJECTS_HOURS",
        default_value_t = 168
    )]
    retain_attempt_objects_hours: u64,
    /// Hours a completed upload that no capture uses is kept.
    #[arg(
        long,
        env = "FLYSCAN_RETAIN_COMPLETED_UPLOADS_HOURS",
        default_value_t = 168
    )]
    retain_completed_uploads_hours: u64,
    /// Days a finished job is kept at all, artifacts included (0: for ever).
    #[arg(long, env = "FLYSCAN_RETAIN_JOBS_DAYS", default_value_t = 0)]
    retain_jobs_days: u64,
}

impl RetentionArgs {
    /// The policy these flags say.
    pub fn policy(&self) -> Retention {
        let hours = |h: u64| (h > 0).then(|| Duration::from_secs(h.saturating_mul(3600)));
        Retention {
            attempt_objects: hours(self.retain_attempt_objects_hours),
            completed_uploads: hours(self.retain_completed_uploads_hours),
            jobs: hours(self.retain_jobs_days.saturating_mul(24)),
            ..Retention::default()
        }
    }
}
