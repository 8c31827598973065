//! The SQL shared by both backends: `impl_store!` writes the `Store` implementation once, for a
//! backend type that provides `begin_write` (a write transaction), `publish` (send notices
//! after commit) and `claim_row` (the one query that differs: the atomic claim). The SQL of
//! each noun is in its own file (`impl_projects!`, ...); here are the helpers they share and
//! the trait, each of whose operations is one call into them.
//! A macro rather than generics because sqlx's per-backend bounds on generic executors make
//! every function signature several lines of `where` clauses; the SQL text is the same.

/// Longest log line kept (longer lines are cut, with a marker).
pub(crate) const MAX_LOG_LINE: usize = 8 * 1024;
/// Largest page a listing returns.
pub(crate) const MAX_PAGE: u32 = 500;

pub(crate) fn clamp_limit(limit: u32) -> i64 {
    i64::from(limit.clamp(1, MAX_PAGE))
}

pub(crate) fn cut_line(line: &str) -> String {
    if line.len() <= MAX_LOG_LINE {
        return line.to_string();
    }
    let mut end = MAX_LOG_LINE;
    while !line.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}… [cut]", &line[..end])
}

pub(crate) fn check_fraction(what: &str, f: f64) -> crate::Result<f64> {
    if f.is_finite() && (0.0..=1.0 + 1e-9).contains(&f) {
        Ok(f.min(1.0))
    } else {
        Err(crate::StoreError::Invalid(format!(
            "{what} {f} is not a fraction in [0, 1]"
        )))
    }
}

pub(crate) fn check_name(what: &str, s: &str, max: usize) -> crate::Result<()> {
    if s.is_empty() || s.len() > max || s.chars().any(char::is_control) {
        Err(crate::StoreError::Invalid(format!(
            "{what} must be 1–{max} characters without control characters"
        )))
    } else {
        Ok(())
    }
}

/// The query of per-(kind, stage) duration histograms: count, sum and one cumulative count
/// per bucket bound of [`crate::types::STAGE_DURATION_BUCKETS`] (our constants, written into
/// the SQL as integers of milliseconds). Casts keep every column BIGINT on PostgreSQL.
pub(crate) fn stage_durations_sql() -> String {
    let buckets: Vec<String> = crate::types::STAGE_DURATION_BUCKETS
        .iter()
        .map(|bound| {
            let ms = (bound * 1000.0).round() as i64;
            format!("CAST(SUM(CASE WHEN s.duration_ms <= {ms} THEN 1 ELSE 0 END) AS BIGINT)")
        })
        .collect();
    format!(
        "SELECT j.kind, s.name, CAST(COUNT(*) AS BIGINT), CAST(SUM(s.duration_ms) AS BIGINT), {} \
         FROM job_stages s JOIN jobs j ON j.id = s.job_id \
         WHERE s.duration_ms IS NOT NULL GROUP BY j.kind, s.name ORDER BY j.kind, s.name",
        buckets.join(", ")
    )
}

/// SHA-256 (hex) of a token secret: the only form stored.
pub(crate) fn token_hash(secret: &str) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(secret.as_bytes()))
}

/// A new token secret: `fls_` and 32 random bytes in hex.
pub(crate) fn token_secret() -> String {
    let bytes: [u8; 32] = rand::random();
    format!("fls_{}", hex::encode(bytes))
}

macro_rules! impl_store {
    ($ty:ty, $db:ty, $conn:ty, $backend:literal) => {
        use $crate::clock::{duration_ms, from_ms, to_ms};
        use $crate::error::{LimitKind, Result, StoreError};
        use $crate::sql::common::*;
        use $crate::sql::rows::*;
        use $crate::types::*;
        use serde_json::json;

        type Tx = sqlx::Transaction<'static, $db>;

        fn opt_id<T: ToString>(id: Option<T>) -> Option<String> {
            id.map(|i| i.to_string())
        }

        fn is_unique_violation(e: &sqlx::Error) -> bool {
            matches!(e, sqlx::Error::Database(d) if d.is_unique_violation())
        }

        impl $ty {
            fn now_ms(&self) -> i64 {
                to_ms(self.clock.now())
            }
        }

        $crate::sql::projects::impl_projects!($ty, $conn);
        $crate::sql::uploads::impl_uploads!($ty, $conn);
        $crate::sql::captures::impl_captures!($ty, $conn);
        $crate::sql::jobs::impl_jobs!($ty, $conn);
        $crate::sql::queue::impl_queue!($ty, $conn);
        $crate::sql::artifacts::impl_artifacts!($ty, $conn);
        $crate::sql::retention::impl_retention!($ty, $conn);
        $crate::sql::deletes::impl_deletes!($ty, $conn);

        #[async_trait::async_trait]
        impl $crate::Store for $ty {
            fn backend(&self) -> &'static str {
                $backend
            }

            fn now(&self) -> Timestamp {
                self.clock.now()
            }

            fn subscribe(&self) -> tokio::sync::broadcast::Receiver<Notice> {
                self.notifier.subscribe()
            }

            async fn ping(&self) -> Result<()> {
                sqlx::query("SELECT 1").execute(&self.pool).await?;
                Ok(())
            }

            async fn project_create(&self, name: &str) -> Result<Project> {
                self.sql_project_create(name).await
            }

            async fn project_get(&self, id: ProjectId) -> Result<Project> {
                self.sql_project_get(id).await
            }

            async fn project_get_by_name(&self, name: &str) -> Result<Project> {
                self.sql_project_get_by_name(name).await
            }

            async fn token_create(&self, params: TokenCreate) -> Result<NewToken> {
                self.sql_token_create(params).await
            }

            async fn token_authenticate(&self, secret: &str) -> Result<Principal> {
                self.sql_token_authenticate(secret).await
            }

            async fn token_list(&self, project_id: ProjectId) -> Result<Vec<Token>> {
                self.sql_token_list(project_id).await
            }

            async fn token_revoke(&self, id: TokenId, project_id: Option<ProjectId>) -> Result<()> {
                self.sql_token_revoke(id, project_id).await
            }

            async fn signin_code_issue(
                &self,
                secret: &str,
                lifetime: std::time::Duration,
            ) -> Result<SignInCodeIssued> {
                self.sql_signin_code_issue(secret, lifetime).await
            }

            async fn signin_code_redeem(&self, code: &str) -> Result<String> {
                self.sql_signin_code_redeem(code).await
            }

            async fn signin_code_sweep(&self, limit: u32) -> Result<u64> {
                self.sql_signin_code_sweep(limit).await
            }

            async fn capture_delete(
                &self,
                id: CaptureId,
                project_id: Option<ProjectId>,
            ) -> Result<CaptureDeleted> {
                self.sql_capture_delete(id, project_id).await
            }

            async fn job_delete(&self, id: JobId, project_id: Option<ProjectId>) -> Result<Vec<JobId>> {
                self.sql_job_delete(id, project_id).await
            }

            async fn job_sweep_finished(
                &self,
                finished_before: Timestamp,
                limit: u32,
            ) -> Result<Vec<SweptJob>> {
                self.sql_job_sweep_finished(finished_before, limit).await
            }

            async fn job_list_finished_before(
                &self,
                finished_before: Timestamp,
                limit: u32,
            ) -> Result<Vec<JobId>> {
                self.sql_job_list_finished_before(finished_before, limit).await
            }

            async fn upload_expire_completed(
                &self,
                completed_before: Timestamp,
                limit: u32,
            ) -> Result<Vec<Upload>> {
                self.sql_upload_expire_completed(completed_before, limit).await
            }

            async fn object_deletes_due(&self, limit: u32) -> Result<Vec<PendingDelete>> {
                self.sql_object_deletes_due(limit).await
            }

            async fn object_deletes_pending(&self, limit: u32) -> Result<Vec<PendingDelete>> {
                self.sql_object_deletes_pending(limit).await
            }

            async fn object_deletes_done(&self, targets: &[DeleteTarget]) -> Result<()> {
                self.sql_object_deletes_done(targets).await
            }

            async fn object_delete_failed(&self, target: &DeleteTarget, error: &str) -> Result<()> {
                self.sql_object_delete_failed(target, error).await
            }

            async fn upload_create(&self, params: UploadCreate) -> Result<Upload> {
                self.sql_upload_create(params).await
            }

            async fn upload_create_within(&self, params: UploadCreate, budget: UploadBudget) -> Result<Upload> {
                self.sql_upload_create_within(params, budget).await
            }
            async fn upload_get(&self, id: UploadId, project_id: Option<ProjectId>) -> Result<Upload> {
                self.sql_upload_get(id, project_id).await
            }

            async fn upload_append_progress(&self, params: UploadAppend) -> Result<Upload> {
                self.sql_upload_append_progress(params).await
            }

            async fn upload_complete(&self, params: UploadComplete) -> Result<Upload> {
                self.sql_upload_complete(params).await
            }

            async fn upload_delete(&self, id: UploadId, project_id: Option<ProjectId>) -> Result<()> {
                self.sql_upload_delete(id, project_id).await
            }

            async fn upload_expire_stale(&self, limit: u32) -> Result<Vec<Upload>> {
                self.sql_upload_expire_stale(limit).await
            }

            async fn capture_create(&self, params: CaptureCreate) -> Result<Capture> {
                self.sql_capture_create(params).await
            }

            async fn capture_get(
                &self,
                id: CaptureId,
                project_id: Option<ProjectId>,
            ) -> Result<Capture> {
                self.sql_capture_get(id, project_id).await
            }

            async fn capture_list(&self, params: CaptureList) -> Result<Page<Capture, CaptureId>> {
                self.sql_capture_list(params).await
            }

            async fn capture_create_with_files(&self, params: CaptureCreateWithFiles) -> Result<Capture> {
                self.sql_capture_create_with_files(params).await
            }
            async fn capture_files_add(&self, capture_id: CaptureId, files: Vec<CaptureFileNew>) -> Result<()> {
                self.sql_capture_files_add(capture_id, files).await
            }
            async fn capture_file_add(&self, params: CaptureFileAdd) -> Result<Capture> {
                self.sql_capture_file_add(params).await
            }

            async fn capture_validation_set(&self, params: CaptureValidation) -> Result<Capture> {
                self.sql_capture_validation_set(params).await
            }

            async fn capture_unpack_claim(
                &self,
                lease: std::time::Duration,
            ) -> Result<Option<Capture>> {
                self.sql_capture_unpack_claim(lease).await
            }

            async fn capture_unpack_renew(
                &self,
                id: CaptureId,
                lease: std::time::Duration,
            ) -> Result<bool> {
                self.sql_capture_unpack_renew(id, lease).await
            }

            async fn capture_ready(&self, params: CaptureReady) -> Result<Capture> {
                self.sql_capture_ready(params).await
            }

            async fn job_create(&self, params: JobCreate) -> Result<JobCreated> {
                self.sql_job_create(params).await
            }

            async fn job_get(&self, id: JobId, project_id: Option<ProjectId>) -> Result<Job> {
                self.sql_job_get(id, project_id).await
            }

            async fn job_list(&self, params: JobList) -> Result<Page<Job, JobId>> {
                self.sql_job_list(params).await
            }

            async fn job_claim(&self, params: JobClaim) -> Result<Option<Job>> {
                self.sql_job_claim(params).await
            }

            async fn job_heartbeat(
                &self,
                attempt: Attempt,
                lease: std::time::Duration,
            ) -> Result<Heartbeat> {
                self.sql_job_heartbeat(attempt, lease).await
            }

            async fn job_progress(&self, params: JobProgress) -> Result<()> {
                self.sql_job_progress(params).await
            }

            async fn job_checkpoint_stage(&self, params: JobCheckpoint) -> Result<()> {
                self.sql_job_checkpoint_stage(params).await
            }

            async fn job_complete(&self, attempt: Attempt, result: serde_json::Value) -> Result<Job> {
                self.sql_job_complete(attempt, result).await
            }

            async fn job_fail(&self, params: JobFail) -> Result<Job> {
                self.sql_job_fail(params).await
            }

            async fn job_cancel_confirm(&self, attempt: Attempt) -> Result<Job> {
                self.sql_job_cancel_confirm(attempt).await
            }

            async fn job_wait(&self, params: JobWait) -> Result<Job> {
                self.sql_job_wait(params).await
            }

            async fn job_log_append(&self, attempt: Attempt, lines: &[String]) -> Result<()> {
                self.sql_job_log_append(attempt, lines).await
            }

            async fn artifact_put(&self, params: ArtifactPut) -> Result<Artifact> {
                self.sql_artifact_put(params).await
            }

            async fn job_cancel(&self, params: JobCancel) -> Result<Job> {
                self.sql_job_cancel(params).await
            }

            async fn job_retry(&self, params: JobRetry) -> Result<Job> {
                self.sql_job_retry(params).await
            }

            async fn job_rescue_expired(&self, params: JobRescue) -> Result<RescueCounts> {
                self.sql_job_rescue_expired(params).await
            }

            async fn job_log_read(&self, id: JobId, offset: i64, limit: u32) -> Result<LogChunk> {
                self.sql_job_log_read(id, offset, limit).await
            }

            async fn job_events(&self, id: JobId, after_seq: i64, limit: u32) -> Result<Vec<JobEvent>> {
                self.sql_job_events(id, after_seq, limit).await
            }

            async fn artifact_list(&self, job_id: JobId) -> Result<Vec<Artifact>> {
                self.sql_artifact_list(job_id).await
            }

            async fn artifact_get(&self, job_id: JobId, name: &str) -> Result<Artifact> {
                self.sql_artifact_get(job_id, name).await
            }

            async fn queue_stats(&self) -> Result<QueueStats> {
                self.sql_queue_stats().await
            }
        }
    };
}

pub(crate) use impl_store;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_log_lines_are_cut_on_a_char_boundary() {
        let line = "é".repeat(MAX_LOG_LINE);
        let cut = cut_line(&line);
        assert!(cut.len() < line.len());
        assert!(cut.ends_with("[cut]"));
        assert_eq!(cut_line("short"), "short");
    }

    #[test]
    fn fractions_outside_zero_one_are_refused() {
        assert!(check_fraction("f", 0.5).is_ok());
        assert!(check_fraction("f", 1.0).is_ok());
        assert!(check_fraction("f", -0.1).is_err());
        assert!(check_fraction("f", f64::NAN).is_err());
        assert!(check_fraction("f", 1.5).is_err());
    }

    #[test]
    fn token_hash_is_sha256_hex_and_secrets_differ() {
        assert_eq!(
            token_hash("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert_ne!(token_secret(), token_secret());
        assert!(token_secret().starts_with("fls_"));
    }
}
