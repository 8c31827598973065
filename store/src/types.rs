//! The store's records and the parameter structs of its operations (one struct per operation
//! that takes more than an id, River style), shared by every backend.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;
use std::time::Duration;

/// Wall-clock instant as stored (milliseconds since the Unix epoch in the database).
pub type Timestamp = DateTime<Utc>;

macro_rules! id_type {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        #[serde(transparent)]
        pub struct $name(pub uuid::Uuid);

        impl $name {
            /// A fresh, time-ordered id (UUID v7), so ids sort by creation time.
            pub fn new() -> Self {
                Self(uuid::Uuid::now_v7())
            }
        }

        impl Default for $name {
            fn default() -> Self {
                Self::new()
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                self.0.fmt(f)
            }
        }

        impl FromStr for $name {
            type Err = uuid::Error;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                uuid::Uuid::parse_str(s).map(Self)
            }
        }
    };
}

id_type!(
    /// A project: the unit of tenancy; every other record belongs to one.
    ProjectId
);
id_type!(
    /// An API token (its id, not its secret).
    TokenId
);
id_type!(
    /// A resumable upload.
    UploadId
);
id_type!(
    /// A capture: a set of uploaded files that forms one capture.
    CaptureId
);
id_type!(
    /// A job in the queue.
    JobId
);

/// A project.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Project {
    pub id: ProjectId,
    pub name: String,
    pub created_at: Timestamp,
}

/// What a token may do inside its project: the wire's [`flyscan_api::Role`] (one definition,
/// stored by its name).
pub use flyscan_api::Role;

/// Parameters of [`crate::Store::token_create`].
#[derive(Debug, Clone)]
pub struct TokenCreate {
    pub project_id: ProjectId,
    pub role: Role,
    /// Free text shown in listings ("field laptop 3").
    pub label: String,
    /// When the token stops working; None for never.
    pub expires_at: Option<Timestamp>,
}

/// A token's record; the secret itself is never stored (only its SHA-256).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Token {
    pub id: TokenId,
    pub project_id: ProjectId,
    pub role: Role,
    pub label: String,
    pub created_at: Timestamp,
    pub revoked_at: Option<Timestamp>,
    /// After this the token no longer authenticates; None for never.
    pub expires_at: Option<Timestamp>,
    /// When it last authenticated a request (to the minute).
    pub last_used_at: Option<Timestamp>,
}

/// A token just created, with its secret: shown once, then only its hash exists.
#[derive(Debug, Clone)]
pub struct NewToken {
    pub token: Token,
    pub secret: String,
}

/// Most live sign-in codes one token holds at once.
pub const MAX_SIGNIN_CODES_PER_TOKEN: u32 = 20;

/// A one-time sign-in code just issued ([`crate::Store::signin_code_issue`]): the code itself
/// exists only here (the database keeps a hash of it).
#[derive(Debug, Clone)]
pub struct SignInCodeIssued {
    pub code: String,
    pub expires_at: Timestamp,
}

/// Who a request is: the result of [`crate::Store::token_authenticate`].
#[derive(Debug, Clone, PartialEq)]
pub struct Principal {
    pub token_id: TokenId,
    pub project_id: ProjectId,
    pub project_name: String,
    pub role: Role,
}

// ---------------------------------------------------------------------------------------------
// Uploads (tus)

/// What [`crate::Store::upload_create_within`] checks a new upload against, inside the
/// transaction that creates it (two uploads created at once cannot both take the last bytes).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct UploadBudget {
    /// Most bytes a project's uploads may hold: active uploads count with their declared
    /// length (reserved at creation), completed ones with their size; expired and deleted
    /// ones not at all.
    pub project_quota_bytes: Option<u64>,
    /// Free bytes on the disk uploads are assembled on, above the reserve to keep; None when
    /// uploads do not take local disk (S3).
    pub disk_free_bytes: Option<u64>,
    /// Bytes of disk one byte of an upload takes at its peak (2 for a local store, which
    /// keeps the parts until the assembled file is written).
    pub disk_bytes_per_byte: u64,
}

/// Parameters of [`crate::Store::upload_create`].
#[derive(Debug, Clone)]
pub struct UploadCreate {
    pub project_id: ProjectId,
    /// Total length in bytes (tus `Upload-Length`).
    pub length: u64,
    /// tus `Upload-Metadata`, decoded.
    pub metadata: BTreeMap<String, String>,
    /// Where the bytes go in object storage.
    pub object_key: String,
    /// The multipart upload id from [`crate::BlobStore::multipart_create`], when streaming.
    pub multipart_id: Option<String>,
    /// The capture this file belongs to, and its path inside the capture folder.
    pub capture_id: Option<CaptureId>,
    pub file_path: Option<String>,
    /// When the upload expires if it does not complete (tus expiration).
    pub expires_at: Timestamp,
}

/// State of an upload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum UploadState {
    /// Receiving bytes.
    Active,
    /// All bytes received and verified; the object exists under `object_key`.
    Completed,
}

impl UploadState {
    pub fn as_str(self) -> &'static str {
        match self {
            UploadState::Active => "active",
            UploadState::Completed => "completed",
        }
    }
}

/// One finished multipart part: its number (from 1) and the ETag the object store returned.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UploadPart {
    pub number: u32,
    pub etag: String,
    pub size: u64,
}

/// A resumable upload's state, enough to resume after a server restart.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Upload {
    pub id: UploadId,
    pub project_id: ProjectId,
    pub state: UploadState,
    pub length: u64,
    /// Bytes acknowledged so far (tus `Upload-Offset`).
    pub offset: u64,
    pub metadata: BTreeMap<String, String>,
    pub object_key: String,
    pub multipart_id: Option<String>,
    /// Finished parts, in part-number order (S3 has no ListParts, so they live here).
    pub parts: Vec<UploadPart>,
    /// Opaque running-checksum state chosen by the server (e.g. bytes not yet in a part, or a
    /// serialised hasher), saved with each acknowledged offset.
    pub checksum_state: Option<Vec<u8>>,
    /// SHA-256 (hex) of the whole file, set on completion.
    pub sha256: Option<String>,
    pub capture_id: Option<CaptureId>,
    pub file_path: Option<String>,
    pub created_at: Timestamp,
    pub updated_at: Timestamp,
    pub expires_at: Timestamp,
}

/// Parameters of [`crate::Store::upload_append_progress`]: moves the offset from
/// `expected_offset` to `new_offset` only if nobody else moved it (optimistic concurrency).
#[derive(Debug, Clone)]
pub struct UploadAppend {
    pub id: UploadId,
    pub expected_offset: u64,
    pub new_offset: u64,
    /// A multipart part finished by this append, if any.
    pub part: Option<UploadPart>,
    pub checksum_state: Option<Vec<u8>>,
    /// Pushes the expiry on (activity keeps an upload alive).
    pub expires_at: Timestamp,
}

/// Parameters of [`crate::Store::upload_complete`].
#[derive(Debug, Clone)]
pub struct UploadComplete {
    pub id: UploadId,
    pub sha256: String,
}

// ---------------------------------------------------------------------------------------------
// Captures

/// Parameters of [`crate::Store::capture_create`].
#[derive(Debug, Clone)]
pub struct CaptureCreate {
    pub project_id: ProjectId,
    pub name: String,
    /// `aerial` or `static` (DESIGN §3); free text for the store.
    pub kind: String,
    /// A complete upload holding a .zip/.tar of the capture: the capture starts
    /// [`CaptureState::Unpacking`] and the server's unpacker adds its files later, so a large
    /// archive never holds up the request that created the capture.
    pub archive: Option<UploadId>,
}

/// State of a capture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CaptureState {
    /// Its archive is waiting to be (or being) unpacked; no files yet.
    Unpacking,
    /// Files are being added.
    Open,
    /// Validated without problems; jobs may use it.
    Valid,
    /// Validated with problems (see the files' and the capture's problems).
    Invalid,
}

impl CaptureState {
    pub fn as_str(self) -> &'static str {
        match self {
            CaptureState::Unpacking => "unpacking",
            CaptureState::Open => "open",
            CaptureState::Valid => "valid",
            CaptureState::Invalid => "invalid",
        }
    }
}

/// One file of a capture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaptureFile {
    /// Path inside the capture folder, with `/` separators (`frames/000001.jpg`).
    pub path: String,
    pub object_key: String,
    pub size: u64,
    pub sha256: String,
    /// Problems found by validation for this file (empty when fine or not yet validated).
    pub problems: Vec<String>,
}

/// A capture and its files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Capture {
    pub id: CaptureId,
    pub project_id: ProjectId,
    pub name: String,
    pub kind: String,
    pub state: CaptureState,
    pub files: Vec<CaptureFile>,
    /// Problems not tied to one file (e.g. "no scan file").
    pub problems: Vec<String>,
    /// The archive upload it is unpacked from, while [`CaptureState::Unpacking`].
    pub archive_upload: Option<UploadId>,
    /// The `validate` job queued for it, once there is one.
    pub validate_job: Option<JobId>,
    pub created_at: Timestamp,
    pub updated_at: Timestamp,
    pub validated_at: Option<Timestamp>,
}

/// Parameters of [`crate::Store::capture_file_add`] (adds or replaces by path).
#[derive(Debug, Clone)]
pub struct CaptureFileAdd {
    pub capture_id: CaptureId,
    pub path: String,
    pub object_key: String,
    pub size: u64,
    pub sha256: String,
}

/// One file of a capture being created whole (see [`CaptureCreateWithFiles`]).
#[derive(Debug, Clone)]
pub struct CaptureFileNew {
    pub path: String,
    pub object_key: String,
    pub size: u64,
    pub sha256: String,
}

/// Parameters of [`crate::Store::capture_create_with_files`]: a capture, all its files and
/// its validation job, written in one transaction (all or nothing). The caller picks the id,
/// so that the job's params can name the capture.
#[derive(Debug, Clone)]
pub struct CaptureCreateWithFiles {
    pub capture_id: CaptureId,
    pub project_id: ProjectId,
    pub name: String,
    pub kind: String,
    /// Distinct paths.
    pub files: Vec<CaptureFileNew>,
    /// The `validate` job queued with it (its project must be the capture's).
    pub validate: JobCreate,
}

/// Parameters of [`crate::Store::capture_validation_set`]: the outcome of validation.
#[derive(Debug, Clone)]
pub struct CaptureValidation {
    pub capture_id: CaptureId,
    /// Problems per file path; paths not named have none.
    pub file_problems: BTreeMap<String, Vec<String>>,
    pub problems: Vec<String>,
}

/// Parameters of [`crate::Store::capture_ready`]: how unpacking (if any) ended and which
/// job validates the content.
#[derive(Debug, Clone)]
pub struct CaptureReady {
    pub capture_id: CaptureId,
    /// The queued `validate` job, when the files form a capture.
    pub validate_job: Option<JobId>,
    /// Why the files do not form a capture: non-empty makes it `invalid` at once.
    pub problems: Vec<String>,
}

/// Parameters of [`crate::Store::capture_list`].
#[derive(Debug, Clone)]
pub struct CaptureList {
    pub project_id: ProjectId,
    pub limit: u32,
    /// Cursor from a previous page's `next`.
    pub after: Option<CaptureId>,
}

/// One page of a listing; `next` is the cursor of the following page, if any.
#[derive(Debug, Clone, PartialEq)]
pub struct Page<T, C> {
    pub items: Vec<T>,
    pub next: Option<C>,
}

// ---------------------------------------------------------------------------------------------
// Jobs

/// A job's life is the wire's [`flyscan_api::JobState`] (one definition): see store/README.md
/// for who moves a job from one state to the next.
pub use flyscan_api::JobState;

/// Why an attempt failed: a stable machine code, a human message, and whether trying again
/// may help (I/O hiccup) or not (bad input). `reason` names why a stage found no solution
/// (code `no_solution`), as the wire's [`flyscan_api::JobError`] documents.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct JobError {
    pub code: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub message: String,
    pub retryable: bool,
}

/// Progress of one stage of a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageProgress {
    pub name: String,
    /// 0–1, never decreasing (a resumed attempt does not move it back).
    pub fraction: f64,
    /// Set once the stage's output is checkpointed: a later attempt skips the stage.
    pub checkpoint_key: Option<String>,
    pub started_at: Timestamp,
    pub finished_at: Option<Timestamp>,
    /// The run time of the attempt that finished it.
    #[serde(default)]
    pub duration: Option<Duration>,
}

/// A job as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Job {
    pub id: JobId,
    pub project_id: ProjectId,
    pub kind: String,
    /// Kind-specific parameters (capture ids, configuration), as given at creation.
    pub params: serde_json::Value,
    pub state: JobState,
    /// Higher runs first.
    pub priority: i32,
    /// Attempts started so far; also the fencing token of the current attempt.
    pub attempt: i32,
    /// The job fails for good when an attempt numbered `max_attempts` fails.
    pub max_attempts: i32,
    pub idempotency_key: Option<String>,
    /// The job that created this one (survey fan-out).
    pub parent_id: Option<JobId>,
    /// The worker holding the current attempt (while running).
    pub worker_id: Option<String>,
    /// Set by a cancel of a running job; the worker stops and confirms.
    pub cancel_requested: bool,
    /// Stage most recently reported.
    pub stage: Option<String>,
    /// Overall fraction 0–1, never decreasing.
    pub progress: f64,
    /// Per-stage progress in the order stages started (filled by `job_get`; `job_list` too).
    pub stages: Vec<StageProgress>,
    pub last_error: Option<JobError>,
    /// What the job kind returned on success (a summary; files are artifacts).
    pub result: Option<serde_json::Value>,
    pub created_at: Timestamp,
    /// Not claimed before this instant (creation time, or the end of a retry backoff).
    pub scheduled_at: Timestamp,
    /// First attempt's start.
    pub started_at: Option<Timestamp>,
    /// Current or last attempt's start.
    pub attempted_at: Option<Timestamp>,
    pub finished_at: Option<Timestamp>,
    pub lease_expires_at: Option<Timestamp>,
    pub updated_at: Timestamp,
    /// Bumped by every change: the ETag of the job's status.
    pub version: i64,
    /// Number of log lines so far.
    pub log_lines: i64,
}

impl Job {
    /// Strong ETag of the job's status representation.
    pub fn etag(&self) -> String {
        format!("\"{}-{}\"", self.id, self.version)
    }
}

/// Parameters of [`crate::Store::job_create`].
#[derive(Debug, Clone)]
pub struct JobCreate {
    pub project_id: ProjectId,
    pub kind: String,
    pub params: serde_json::Value,
    pub priority: i32,
    pub max_attempts: i32,
    /// Same key + same project → the same job, not a new one.
    pub idempotency_key: Option<String>,
    pub parent_id: Option<JobId>,
    /// Not before (defaults to now).
    pub scheduled_at: Option<Timestamp>,
    /// Refuse ([`crate::StoreError::OverLimit`], [`crate::LimitKind::ActiveJobs`]) when the
    /// project already has this many jobs queued or running; None for no cap (a survey's
    /// children, which their parent creates).
    pub max_active_in_project: Option<u32>,
}

impl JobCreate {
    /// A job of `kind` with default priority (0) and attempts (3).
    pub fn new(project_id: ProjectId, kind: impl Into<String>, params: serde_json::Value) -> Self {
        JobCreate {
            project_id,
            kind: kind.into(),
            params,
            priority: 0,
            max_attempts: DEFAULT_MAX_ATTEMPTS,
            idempotency_key: None,
            parent_id: None,
            scheduled_at: None,
            max_active_in_project: None,
        }
    }

    /// A job of one of the service's kinds, from its typed params (`captures` included).
    pub fn typed(project_id: ProjectId, params: &flyscan_api::JobParams) -> Self {
        Self::new(project_id, params.kind(), params.to_stored())
    }
}

/// Attempts a job gets unless its creator says otherwise.
pub const DEFAULT_MAX_ATTEMPTS: i32 = 3;

/// What [`crate::Store::job_create`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct JobCreated {
    pub job: Job,
    /// False when the idempotency key matched an existing job (which is returned).
    pub created: bool,
    /// With `created == false`: whether the existing job has the same kind and params (a
    /// server answers a mismatch with 422, per the Idempotency-Key draft).
    pub same_request: bool,
}

/// Parameters of [`crate::Store::job_list`]; newest first.
#[derive(Debug, Clone)]
pub struct JobList {
    pub project_id: ProjectId,
    pub state: Option<JobState>,
    pub kind: Option<String>,
    pub parent_id: Option<JobId>,
    /// Only jobs whose params' `captures` name this capture.
    pub capture: Option<CaptureId>,
    /// Only jobs created at or after this instant.
    pub created_after: Option<Timestamp>,
    /// Only jobs created before this instant.
    pub created_before: Option<Timestamp>,
    pub limit: u32,
    /// Cursor: the last id of the previous page.
    pub before: Option<JobId>,
}

impl JobList {
    /// The newest `limit` jobs of a project, unfiltered.
    pub fn of_project(project_id: ProjectId, limit: u32) -> Self {
        Self {
            project_id,
            state: None,
            kind: None,
            parent_id: None,
            capture: None,
            created_after: None,
            created_before: None,
            limit,
            before: None,
        }
    }
}

/// Parameters of [`crate::Store::job_claim`].
#[derive(Debug, Clone)]
pub struct JobClaim {
    pub worker_id: String,
    /// Kinds this worker can run; empty means any.
    pub kinds: Vec<String>,
    pub lease: Duration,
}

/// Identifies one attempt of a job: every write by a worker carries it, and the store refuses
/// it ([`crate::StoreError::Fenced`]) once the attempt is no longer the live one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Attempt {
    pub job_id: JobId,
    pub attempt: i32,
}

impl Attempt {
    /// The attempt a claimed job is on.
    pub fn of(job: &Job) -> Attempt {
        Attempt {
            job_id: job.id,
            attempt: job.attempt,
        }
    }
}

/// Answer to a heartbeat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Heartbeat {
    pub lease_expires_at: Timestamp,
    /// Someone asked to cancel: stop and call `job_cancel_confirm`.
    pub cancel_requested: bool,
}

/// Parameters of [`crate::Store::job_progress`].
#[derive(Debug, Clone)]
pub struct JobProgress {
    pub attempt: Attempt,
    pub stage: String,
    pub stage_fraction: f64,
    pub overall_fraction: f64,
}

/// Parameters of [`crate::Store::job_checkpoint_stage`]: the stage finished and its output
/// is in object storage under `checkpoint_key`.
#[derive(Debug, Clone)]
pub struct JobCheckpoint {
    pub attempt: Attempt,
    pub stage: String,
    pub checkpoint_key: String,
    /// How long the stage ran in this attempt (measured by the worker; `/metrics` reads it).
    pub duration: Duration,
}

/// Retry delays: attempt n waits a random time in `[d/2, d]`, `d = min(max, base · 2^(n-1))`
/// ("equal jitter"), so a burst of failures does not retry in lockstep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Backoff {
    pub base: Duration,
    pub max: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Backoff {
            base: Duration::from_secs(5),
            max: Duration::from_secs(600),
        }
    }
}

impl Backoff {
    /// The upper bound of the delay after attempt `attempt` (1-based) failed.
    pub fn ceiling(&self, attempt: i32) -> Duration {
        let exp = attempt.clamp(1, 31) as u32 - 1;
        self.base
            .checked_mul(1u32 << exp.min(30))
            .unwrap_or(self.max)
            .min(self.max)
    }

    /// A delay drawn in `[ceiling/2, ceiling]` from `unit` in [0, 1).
    pub fn delay(&self, attempt: i32, unit: f64) -> Duration {
        let d = self.ceiling(attempt);
        d.mul_f64(0.5 + 0.5 * unit.clamp(0.0, 1.0))
    }
}

/// Parameters of [`crate::Store::job_fail`].
#[derive(Debug, Clone)]
pub struct JobFail {
    pub attempt: Attempt,
    pub error: JobError,
    pub backoff: Backoff,
}

/// Parameters of [`crate::Store::job_wait`]: the attempt ends without counting against the
/// job's attempts, and the job is queued again for `until` (or sooner, when one of its
/// children reaches a final state).
#[derive(Debug, Clone)]
pub struct JobWait {
    pub attempt: Attempt,
    /// Claimable again from this instant at the latest.
    pub until: Timestamp,
    /// What the job waits for (recorded in its events).
    pub reason: String,
}

/// Parameters of [`crate::Store::job_cancel`] (a user's request).
#[derive(Debug, Clone)]
pub struct JobCancel {
    pub job_id: JobId,
    /// Scope: refuse jobs of other projects (None: any, for admin tools).
    pub project_id: Option<ProjectId>,
    pub reason: String,
}

/// Parameters of [`crate::Store::job_retry`] (a user's request on a failed/cancelled job).
#[derive(Debug, Clone)]
pub struct JobRetry {
    pub job_id: JobId,
    pub project_id: Option<ProjectId>,
    /// Further attempts granted (defaults to the job's original budget).
    pub extra_attempts: Option<i32>,
}

/// Parameters of [`crate::Store::job_rescue_expired`].
#[derive(Debug, Clone, Copy)]
pub struct JobRescue {
    /// At most this many jobs per pass.
    pub limit: u32,
    /// Backoff for jobs whose worker vanished (counted as a retryable failure).
    pub backoff: Backoff,
}

/// What one rescue pass did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RescueCounts {
    pub requeued: u64,
    pub failed: u64,
    pub cancelled: u64,
}

/// A job log line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogLine {
    /// 0-based line number within the job's log (the offset to read from).
    pub seq: i64,
    pub attempt: i32,
    pub at: Timestamp,
    pub line: String,
}

/// Lines read from a log, and the offset to read from next.
#[derive(Debug, Clone, PartialEq)]
pub struct LogChunk {
    pub lines: Vec<LogLine>,
    pub next_offset: i64,
}

/// Something that happened to a job: the feed behind the SSE stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobEvent {
    /// Global, increasing: use as the SSE event id (`Last-Event-ID`).
    pub seq: i64,
    pub job_id: JobId,
    pub at: Timestamp,
    /// `created`, `claimed`, `progress`, `stage_finished`, `cancel_requested`, `succeeded`,
    /// `failed`, `retrying`, `cancelled`, `requeued`, `artifact`.
    pub kind: String,
    pub data: serde_json::Value,
}

/// A file a job produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Artifact {
    pub job_id: JobId,
    pub name: String,
    pub size: u64,
    pub sha256: String,
    pub object_key: String,
    pub content_type: String,
    pub created_at: Timestamp,
}

/// Parameters of [`crate::Store::artifact_put`] (replaces one of the same name).
#[derive(Debug, Clone)]
pub struct ArtifactPut {
    pub attempt: Attempt,
    pub name: String,
    pub size: u64,
    pub sha256: String,
    pub object_key: String,
    pub content_type: String,
}

/// Upper bounds (seconds) of the stage-duration histogram buckets in `/metrics`.
pub const STAGE_DURATION_BUCKETS: [f64; 12] = [
    0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0, 1800.0,
];

/// The finished stages of one (job kind, stage): a Prometheus histogram.
#[derive(Debug, Clone, PartialEq)]
pub struct StageDurations {
    pub kind: String,
    pub stage: String,
    pub count: u64,
    pub sum_seconds: f64,
    /// Cumulative counts per bound of [`STAGE_DURATION_BUCKETS`].
    pub buckets: Vec<u64>,
}

/// Counts for metrics and `/readyz`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct QueueStats {
    /// Jobs per (kind, state).
    pub counts: BTreeMap<(String, JobState), u64>,
    /// Queued jobs whose `scheduled_at` has passed (claimable now).
    pub ready: u64,
    /// Age of the oldest claimable job.
    pub oldest_ready_age: Option<Duration>,
    /// Durations of finished stages per kind and stage.
    pub stage_durations: Vec<StageDurations>,
}

impl QueueStats {
    /// Jobs in `state`, all kinds together.
    pub fn in_state(&self, state: JobState) -> u64 {
        self.counts
            .iter()
            .filter(|((_, s), _)| *s == state)
            .map(|(_, n)| n)
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_up_to_the_cap_and_jitters_in_the_upper_half() {
        let b = Backoff {
            base: Duration::from_secs(2),
            max: Duration::from_secs(20),
        };
        assert_eq!(b.ceiling(1), Duration::from_secs(2));
        assert_eq!(b.ceiling(2), Duration::from_secs(4));
        assert_eq!(b.ceiling(4), Duration::from_secs(16));
        assert_eq!(b.ceiling(5), Duration::from_secs(20));
        assert_eq!(b.ceiling(1000), Duration::from_secs(20));
        assert_eq!(b.delay(2, 0.0), Duration::from_secs(2));
        assert_eq!(b.delay(2, 1.0), Duration::from_secs(4));
    }

    #[test]
    fn states_and_roles_round_trip_through_text() {
        for s in JobState::ALL {
            assert_eq!(s.as_str().parse::<JobState>(), Ok(s));
        }
        for r in [Role::Uploader, Role::Viewer, Role::Admin] {
            assert_eq!(r.as_str().parse::<Role>(), Ok(r));
        }
        assert!("root".parse::<Role>().is_err());
    }
}

// ---------------------------------------------------------------------------------------------
// Deleting and retention

/// What [`crate::Store::capture_delete`] removed, and the objects the caller deletes.
#[derive(Debug, Clone)]
pub struct CaptureDeleted {
    pub capture_id: CaptureId,
    /// The capture's files.
    pub object_keys: Vec<String>,
    /// Its uploads (their objects, multipart uploads and tails go too).
    pub uploads: Vec<Upload>,
    /// Its validation job (whose `jobs/<id>/` objects go too).
    pub jobs: Vec<JobId>,
}

/// A finished job swept by [`crate::Store::job_sweep_finished`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SweptJob {
    pub job_id: JobId,
    /// Object keys its artifacts use: everything else under `jobs/<id>/` may go.
    pub keep: Vec<String>,
}

/// Objects a forgotten record leaves behind, as [`crate::purge`] deletes them: one object,
/// every object under a prefix, or a multipart upload to abort. The transaction that forgets
/// the record also writes these (`object_deletes`), so a delete that fails, or a process that
/// dies before it, leaves a row the maintenance retries until the objects are gone.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DeleteTarget {
    Object(String),
    Prefix(String),
    Multipart { key: String, upload_id: String },
}

impl DeleteTarget {
    /// The row's `(kind, object_key, multipart_id)`.
    pub(crate) fn columns(&self) -> (&'static str, &str, &str) {
        match self {
            DeleteTarget::Object(key) => ("object", key, ""),
            DeleteTarget::Prefix(prefix) => ("prefix", prefix, ""),
            DeleteTarget::Multipart { key, upload_id } => ("multipart", key, upload_id),
        }
    }

    /// Back from a row's columns.
    pub(crate) fn from_columns(kind: &str, key: String, upload_id: String) -> Option<Self> {
        match kind {
            "object" => Some(DeleteTarget::Object(key)),
            "prefix" => Some(DeleteTarget::Prefix(key)),
            "multipart" => Some(DeleteTarget::Multipart { key, upload_id }),
            _ => None,
        }
    }
}

impl fmt::Display for DeleteTarget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeleteTarget::Object(key) => write!(f, "object {key}"),
            DeleteTarget::Prefix(prefix) => write!(f, "objects under {prefix}"),
            DeleteTarget::Multipart { key, upload_id } => {
                write!(f, "multipart upload {upload_id} of {key}")
            }
        }
    }
}

/// An object delete not done yet ([`crate::Store::object_deletes_due`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PendingDelete {
    pub target: DeleteTarget,
    /// Tries that failed so far.
    pub attempts: i32,
    pub last_error: Option<String>,
    pub created_at: Timestamp,
}

/// How long after its record is forgotten a delete is left to the process that forgot it,
/// before the maintenance takes it up (the process normally deletes at once).
pub const DELETE_GRACE: Duration = Duration::from_secs(5 * 60);

/// When a failed delete is tried again: a minute, doubling per failure, at most an hour.
pub fn delete_retry_after(attempts: i32) -> Duration {
    let doublings = attempts.clamp(0, 6) as u32;
    Duration::from_secs(60 * 2u64.pow(doublings)).min(Duration::from_secs(3600))
}
