//! The `Store` trait: every database operation of the service, noun first, implemented once
//! per backend (SQLite, PostgreSQL) and checked by one conformance suite (store/tests).

use crate::error::Result;
use crate::notify::Notice;
use crate::types::*;
use async_trait::async_trait;
use tokio::sync::broadcast;

/// Persistence of projects, tokens, uploads, captures, jobs (the queue), logs, events and
/// artifacts. Writes made by a worker on a job carry its [`Attempt`] and fail with
/// [`crate::StoreError::Fenced`] once that attempt is no longer the live one.
///
/// Scoping: operations taking `project_id: Option<ProjectId>` return NotFound for records of
/// other projects when it is `Some` (the server always passes the token's project; workers and
/// admin tools pass `None`).
#[async_trait]
pub trait Store: Send + Sync + std::fmt::Debug {
    /// `sqlite` or `postgres`.
    fn backend(&self) -> &'static str;

    /// The store's notion of now (injectable for tests).
    fn now(&self) -> Timestamp;

    /// Notices of queued and changed jobs (across processes on PostgreSQL).
    fn subscribe(&self) -> broadcast::Receiver<Notice>;

    /// Checks the database answers (for `/readyz`).
    async fn ping(&self) -> Result<()>;

    // --- projects and tokens ---------------------------------------------------------------

    /// Creates a project; Conflict if the name is taken.
    async fn project_create(&self, name: &str) -> Result<Project>;
    async fn project_get(&self, id: ProjectId) -> Result<Project>;
    /// NotFound if no project has that name.
    async fn project_get_by_name(&self, name: &str) -> Result<Project>;

    /// Creates a token and returns its secret (the only time it exists outside the caller).
    async fn token_create(&self, params: TokenCreate) -> Result<NewToken>;
    /// The principal of a secret; NotFound for unknown or revoked tokens.
    async fn token_authenticate(&self, secret: &str) -> Result<Principal>;
    async fn token_list(&self, project_id: ProjectId) -> Result<Vec<Token>>;
    async fn token_revoke(&self, id: TokenId, project_id: Option<ProjectId>) -> Result<()>;

    /// Issues a one-time code that stands for the live token `secret`, usable for `lifetime`
    /// by the store's clock, by any server on this database (a token's oldest codes beyond
    /// [`crate::MAX_SIGNIN_CODES_PER_TOKEN`] are dropped); NotFound for an unknown, revoked
    /// or expired token.
    async fn signin_code_issue(
        &self,
        secret: &str,
        lifetime: std::time::Duration,
    ) -> Result<SignInCodeIssued>;
    /// The token secret a live code stands for; the code is used up by this call (of any
    /// number of callers trading the same code at once, exactly one gets it). NotFound for
    /// an unknown, used or expired code.
    async fn signin_code_redeem(&self, code: &str) -> Result<String>;
    /// Deletes expired codes, at most `limit`, and says how many.
    async fn signin_code_sweep(&self, limit: u32) -> Result<u64>;

    // --- uploads (tus) -----------------------------------------------------------------------

    async fn upload_create(&self, params: UploadCreate) -> Result<Upload>;
    /// Creates an upload if it fits the budget (the project's quota, the disk's free space
    /// less what active uploads reserved); [`crate::StoreError::OverLimit`] otherwise.
    async fn upload_create_within(
        &self,
        params: UploadCreate,
        budget: UploadBudget,
    ) -> Result<Upload>;
    async fn upload_get(&self, id: UploadId, project_id: Option<ProjectId>) -> Result<Upload>;
    /// Records acknowledged bytes: moves the offset only from `expected_offset` (Conflict
    /// otherwise, tus 409) and never past the length; stores the finished part, if any.
    async fn upload_append_progress(&self, params: UploadAppend) -> Result<Upload>;
    /// Marks an upload whose offset reached its length as completed with its SHA-256.
    async fn upload_complete(&self, params: UploadComplete) -> Result<Upload>;
    /// Deletes the record (tus termination), recording its objects' deletion. The caller
    /// deletes the object / aborts the multipart upload (`purge::upload_targets`).
    async fn upload_delete(&self, id: UploadId, project_id: Option<ProjectId>) -> Result<()>;
    /// Removes active uploads whose `expires_at` has passed, at most `limit`, and returns them
    /// so the caller can delete their bytes.
    async fn upload_expire_stale(&self, limit: u32) -> Result<Vec<Upload>>;

    // --- captures ----------------------------------------------------------------------------

    async fn capture_create(&self, params: CaptureCreate) -> Result<Capture>;
    async fn capture_get(&self, id: CaptureId, project_id: Option<ProjectId>) -> Result<Capture>;
    /// Newest first.
    async fn capture_list(&self, params: CaptureList) -> Result<Page<Capture, CaptureId>>;
    /// Creates a capture with all its files and queues its validation job, in one
    /// transaction: a failure (or a caller that goes away) leaves nothing behind. The capture
    /// is `open` with `validate_job` set. Invalid if two files share a path.
    async fn capture_create_with_files(&self, params: CaptureCreateWithFiles) -> Result<Capture>;
    /// Adds (or replaces, by path) files of an open capture in one transaction (the unpacker's
    /// batch); Conflict once validated.
    async fn capture_files_add(
        &self,
        capture_id: CaptureId,
        files: Vec<CaptureFileNew>,
    ) -> Result<()>;
    /// Adds (or replaces, by path) a file of an open capture; Conflict once validated.
    async fn capture_file_add(&self, params: CaptureFileAdd) -> Result<Capture>;
    /// Stores the validation outcome: `valid` if there are no problems, else `invalid`.
    async fn capture_validation_set(&self, params: CaptureValidation) -> Result<Capture>;
    /// Takes one capture waiting to be unpacked whose lease is free or ran out, leasing it
    /// for `lease` (another server takes it over if this one dies).
    async fn capture_unpack_claim(&self, lease: std::time::Duration) -> Result<Option<Capture>>;
    /// Extends the unpacking lease of a capture still unpacking; false if it is not.
    async fn capture_unpack_renew(&self, id: CaptureId, lease: std::time::Duration)
    -> Result<bool>;
    /// Ends unpacking (if it was) and records the validate job, or the problems that make the
    /// capture `invalid`.
    async fn capture_ready(&self, params: CaptureReady) -> Result<Capture>;

    // --- jobs: creating and reading ----------------------------------------------------------

    /// Queues a job; with an idempotency key already used in the project, returns that job.
    async fn job_create(&self, params: JobCreate) -> Result<JobCreated>;
    async fn job_get(&self, id: JobId, project_id: Option<ProjectId>) -> Result<Job>;
    /// Newest first; `next` is the `before` cursor of the following page.
    async fn job_list(&self, params: JobList) -> Result<Page<Job, JobId>>;

    // --- jobs: the worker's side (all fenced by the attempt) ---------------------------------

    /// Atomically claims the most urgent claimable job (priority desc, scheduled_at, id):
    /// it becomes `running` with a new attempt number and a lease. None if nothing is ready.
    async fn job_claim(&self, params: JobClaim) -> Result<Option<Job>>;
    /// Renews the lease; tells whether a cancel was requested.
    async fn job_heartbeat(
        &self,
        attempt: Attempt,
        lease: std::time::Duration,
    ) -> Result<Heartbeat>;
    /// Reports progress; fractions never move backwards.
    async fn job_progress(&self, params: JobProgress) -> Result<()>;
    /// Records a finished stage whose output is in object storage.
    async fn job_checkpoint_stage(&self, params: JobCheckpoint) -> Result<()>;
    /// The attempt succeeded: `succeeded` with its result summary.
    async fn job_complete(&self, attempt: Attempt, result: serde_json::Value) -> Result<Job>;
    /// The attempt failed: back to `queued` after a backoff if the error is retryable and
    /// attempts remain, else `failed` with the error.
    async fn job_fail(&self, params: JobFail) -> Result<Job>;
    /// The worker stopped after a cancel request: `cancelled`.
    async fn job_cancel_confirm(&self, attempt: Attempt) -> Result<Job>;
    /// The attempt parks the job until `until` (a survey waiting for its children): back to
    /// `queued` with `scheduled_at = until`, and `max_attempts` raised by one so a wait never
    /// uses up an attempt. A child reaching a final state makes its queued parent claimable at
    /// once (see store/README.md, "Parents and children").
    async fn job_wait(&self, params: JobWait) -> Result<Job>;
    /// Appends log lines to the job's log.
    async fn job_log_append(&self, attempt: Attempt, lines: &[String]) -> Result<()>;
    /// Records an artifact (replacing one of the same name).
    async fn artifact_put(&self, params: ArtifactPut) -> Result<Artifact>;

    // --- jobs: the user's side ---------------------------------------------------------------

    /// Cancels: a queued job at once; a running one is asked to stop (the worker confirms, or
    /// the rescuer cancels it if the worker is gone). Conflict on finished jobs. The job's
    /// unfinished children are cancelled with it, in the same transaction.
    async fn job_cancel(&self, params: JobCancel) -> Result<Job>;
    /// Queues a failed or cancelled job again with more attempts, and with it its failed or
    /// cancelled children; Conflict otherwise.
    async fn job_retry(&self, params: JobRetry) -> Result<Job>;

    // --- jobs: maintenance -------------------------------------------------------------------

    /// Running jobs whose lease ran out: requeued (with backoff) if attempts remain, cancelled
    /// if a cancel was requested, else failed ("lease expired").
    async fn job_rescue_expired(&self, params: JobRescue) -> Result<RescueCounts>;

    // --- jobs: logs, events, artifacts, metrics ----------------------------------------------

    /// Up to `limit` lines from line `offset`.
    async fn job_log_read(&self, id: JobId, offset: i64, limit: u32) -> Result<LogChunk>;
    /// Events of a job after `after_seq` (0 for all), oldest first.
    async fn job_events(&self, id: JobId, after_seq: i64, limit: u32) -> Result<Vec<JobEvent>>;
    async fn artifact_list(&self, job_id: JobId) -> Result<Vec<Artifact>>;
    async fn artifact_get(&self, job_id: JobId, name: &str) -> Result<Artifact>;
    /// Jobs per kind and state, claimable count and age, stage durations (for `/metrics`).
    async fn queue_stats(&self) -> Result<QueueStats>;

    // --- deleting and retention ---------------------------------------------------------------
    // The caller deletes the objects named (crate::purge); the same transaction recorded them
    // in `object_deletes`, so what a failed delete leaves is retried (object_deletes_due).

    /// Deletes a capture with its files' records, its uploads and its validation job; answers
    /// the objects to delete. Conflict while it is unpacked or validated, or while a job that
    /// has not finished names it.
    async fn capture_delete(
        &self,
        id: CaptureId,
        project_id: Option<ProjectId>,
    ) -> Result<CaptureDeleted>;
    /// Deletes a finished job and its descendants (stages, logs, events, artifacts); answers
    /// their ids, whose `jobs/<id>/` objects the caller deletes. Conflict while it, a child or
    /// its parent has not finished, or a job that has not finished names it.
    async fn job_delete(&self, id: JobId, project_id: Option<ProjectId>) -> Result<Vec<JobId>>;
    /// Marks up to `limit` jobs that finished before `finished_before` as swept (once each;
    /// a retry makes a job sweepable again) and forgets their checkpoints; answers which
    /// objects each keeps (its artifacts'): the rest under `jobs/<id>/` may go.
    async fn job_sweep_finished(
        &self,
        finished_before: Timestamp,
        limit: u32,
    ) -> Result<Vec<SweptJob>>;
    /// Top-level jobs that finished before `finished_before`, oldest first (to delete).
    async fn job_list_finished_before(
        &self,
        finished_before: Timestamp,
        limit: u32,
    ) -> Result<Vec<JobId>>;
    /// Up to `limit` object deletes whose time has come (left by a failed delete or a process
    /// that died before deleting, [`DELETE_GRACE`] after their record went), each then put off
    /// by [`delete_retry_after`] so that concurrent passes do not share them.
    async fn object_deletes_due(&self, limit: u32) -> Result<Vec<PendingDelete>>;
    /// Every object delete not done yet, oldest first (operators, tests).
    async fn object_deletes_pending(&self, limit: u32) -> Result<Vec<PendingDelete>>;
    /// Forgets deletes that succeeded.
    async fn object_deletes_done(&self, targets: &[DeleteTarget]) -> Result<()>;
    /// Records a failed delete (recording it if it was not), to be tried again later.
    async fn object_delete_failed(&self, target: &DeleteTarget, error: &str) -> Result<()>;
    /// Removes up to `limit` completed uploads last changed before `completed_before` that no
    /// capture uses, and returns them so the caller can delete their bytes.
    async fn upload_expire_completed(
        &self,
        completed_before: Timestamp,
        limit: u32,
    ) -> Result<Vec<Upload>>;
}
