//! The SQL shared by both backends: `impl_store!` writes the `Store` implementation once, for a
//! backend type that provides `begin_write` (a write transaction), `publish` (send notices
//! after commit) and `claim_row` (the one query that differs: the atomic claim).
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
        use $crate::clock::{duration_ms, to_ms};
        use $crate::error::{Result, StoreError};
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

            async fn insert_event(
                tx: &mut $conn,
                job_id: &str,
                now: i64,
                kind: &str,
                data: serde_json::Value,
            ) -> Result<()> {
                sqlx::query(
                    "INSERT INTO job_events (job_id, at, kind, data) VALUES ($1, $2, $3, $4)",
                )
                .bind(job_id)
                .bind(now)
                .bind(kind)
                .bind(to_json(&data))
                .execute(&mut *tx)
                .await?;
                Ok(())
            }

            async fn load_job(
                conn: &mut $conn,
                id: &str,
                project_id: Option<String>,
            ) -> Result<Job> {
                let row: Option<JobRow> = sqlx::query_as(
                    "SELECT * FROM jobs WHERE id = $1 AND ($2 IS NULL OR project_id = $2)",
                )
                .bind(id)
                .bind(project_id)
                .fetch_optional(&mut *conn)
                .await?;
                let row = row.ok_or_else(|| StoreError::not_found(format!("job {id}")))?;
                Self::finish_job(conn, row).await
            }

            async fn finish_job(conn: &mut $conn, row: JobRow) -> Result<Job> {
                let stages: Vec<StageRow> = sqlx::query_as(
                    "SELECT name, fraction, checkpoint_key, started_at, finished_at, duration_ms \
                     FROM job_stages WHERE job_id = $1 ORDER BY ord",
                )
                .bind(&row.id)
                .fetch_all(&mut *conn)
                .await?;
                row.into_job(stages)
            }

            /// Bumps a running job's version if `attempt` is its live attempt; Fenced otherwise.
            async fn fence(tx: &mut $conn, attempt: Attempt, now: i64) -> Result<()> {
                let done = sqlx::query(
                    "UPDATE jobs SET version = version + 1, updated_at = $3 \
                     WHERE id = $1 AND attempt = $2 AND state = 'running'",
                )
                .bind(attempt.job_id.to_string())
                .bind(attempt.attempt)
                .bind(now)
                .execute(&mut *tx)
                .await?;
                if done.rows_affected() == 0 {
                    return Err(StoreError::Fenced {
                        job_id: attempt.job_id,
                        attempt: attempt.attempt,
                    });
                }
                Ok(())
            }

            async fn load_upload(
                conn: &mut $conn,
                id: &str,
                project_id: Option<String>,
            ) -> Result<Upload> {
                let row: Option<UploadRow> = sqlx::query_as(
                    "SELECT * FROM uploads WHERE id = $1 AND ($2 IS NULL OR project_id = $2)",
                )
                .bind(id)
                .bind(project_id)
                .fetch_optional(&mut *conn)
                .await?;
                let row = row.ok_or_else(|| StoreError::not_found(format!("upload {id}")))?;
                let parts: Vec<UploadPartRow> = sqlx::query_as(
                    "SELECT number, etag, size FROM upload_parts WHERE upload_id = $1 \
                     ORDER BY number",
                )
                .bind(id)
                .fetch_all(&mut *conn)
                .await?;
                row.into_upload(parts)
            }

            async fn load_capture(
                conn: &mut $conn,
                id: &str,
                project_id: Option<String>,
            ) -> Result<Capture> {
                let row: Option<CaptureRow> = sqlx::query_as(
                    "SELECT * FROM captures WHERE id = $1 AND ($2 IS NULL OR project_id = $2)",
                )
                .bind(id)
                .bind(project_id)
                .fetch_optional(&mut *conn)
                .await?;
                let row = row.ok_or_else(|| StoreError::not_found(format!("capture {id}")))?;
                let files: Vec<CaptureFileRow> = sqlx::query_as(
                    "SELECT path, object_key, size, sha256, problems FROM capture_files \
                     WHERE capture_id = $1 ORDER BY path",
                )
                .bind(id)
                .fetch_all(&mut *conn)
                .await?;
                row.into_capture(files)
            }

            /// A child reached a final state: its parent, if queued (parked by `job_wait`, or
            /// in a backoff), becomes claimable now. Returns the notices to publish.
            async fn wake_parent(tx: &mut $conn, child_id: &str, now: i64) -> Result<Vec<Notice>> {
                let woke: Option<(String, String)> = sqlx::query_as(
                    "UPDATE jobs SET scheduled_at = $2, updated_at = $2, version = version + 1 \
                     WHERE id = (SELECT parent_id FROM jobs WHERE id = $1) \
                       AND state = 'queued' AND scheduled_at > $2 \
                     RETURNING id, kind",
                )
                .bind(child_id)
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
                let Some((parent, kind)) = woke else {
                    return Ok(Vec::new());
                };
                Self::insert_event(tx, &parent, now, "woken", json!({"child": child_id})).await?;
                let mut notices = vec![Notice::JobQueued { kind }];
                if let Ok(job_id) = parent.parse() {
                    notices.push(Notice::JobChanged { job_id });
                }
                Ok(notices)
            }

            /// Requeues, fails or cancels one running job whose lease ran out, if it still is
            /// that job on that attempt (a heartbeat may have renewed it meanwhile).
            async fn rescue_one(
                &self,
                id: &str,
                attempt: i32,
                backoff: Backoff,
                now: i64,
            ) -> Result<Option<(JobState, String)>> {
                let delay = duration_ms(backoff.delay(attempt, rand::random::<f64>()));
                let error = JobError {
                    code: "lease_expired".into(),
                    message: format!(
                        "the worker running attempt {attempt} stopped renewing its lease"
                    ),
                    retryable: true,
                };
                let mut tx: Tx = self.begin_write().await?;
                let row: Option<JobRow> = sqlx::query_as(
                    "UPDATE jobs SET \
                       state = CASE WHEN cancel_requested THEN 'cancelled' \
                                    WHEN attempt < max_attempts THEN 'queued' \
                                    ELSE 'failed' END, \
                       scheduled_at = CASE WHEN cancel_requested OR attempt >= max_attempts \
                                    THEN scheduled_at ELSE $4 END, \
                       finished_at = CASE WHEN cancel_requested OR attempt >= max_attempts \
                                    THEN $3 ELSE NULL END, \
                       last_error = CASE WHEN cancel_requested THEN last_error ELSE $5 END, \
                       worker_id = NULL, lease_expires_at = NULL, \
                       updated_at = $3, version = version + 1 \
                     WHERE id = $1 AND attempt = $2 AND state = 'running' \
                       AND lease_expires_at <= $3 \
                     RETURNING *",
                )
                .bind(id)
                .bind(attempt)
                .bind(now)
                .bind(now + delay)
                .bind(to_json(&error))
                .fetch_optional(&mut *tx)
                .await?;
                let Some(row) = row else {
                    tx.rollback().await?;
                    return Ok(None);
                };
                let state: JobState = row
                    .state
                    .parse()
                    .map_err(StoreError::Corrupt)?;
                let kind = match state {
                    JobState::Queued => "requeued",
                    JobState::Cancelled => "cancelled",
                    _ => "failed",
                };
                Self::insert_event(
                    &mut tx,
                    id,
                    now,
                    kind,
                    json!({"attempt": attempt, "reason": "lease_expired"}),
                )
                .await?;
                let woken = if state == JobState::Queued {
                    Vec::new()
                } else {
                    Self::wake_parent(&mut tx, id, now).await?
                };
                tx.commit().await?;
                self.publish(woken).await;
                Ok(Some((state, row.kind)))
            }
        }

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

            // --- projects and tokens ---------------------------------------------------------

            async fn project_create(&self, name: &str) -> Result<Project> {
                check_name("project name", name, 100)?;
                let row: std::result::Result<ProjectRow, sqlx::Error> = sqlx::query_as(
                    "INSERT INTO projects (id, name, created_at) VALUES ($1, $2, $3) RETURNING *",
                )
                .bind(ProjectId::new().to_string())
                .bind(name)
                .bind(self.now_ms())
                .fetch_one(&self.pool)
                .await;
                match row {
                    Ok(r) => r.into_project(),
                    Err(e) if is_unique_violation(&e) => Err(StoreError::Conflict(format!(
                        "a project named {name:?} exists"
                    ))),
                    Err(e) => Err(e.into()),
                }
            }

            async fn project_get(&self, id: ProjectId) -> Result<Project> {
                let row: Option<ProjectRow> =
                    sqlx::query_as("SELECT * FROM projects WHERE id = $1")
                        .bind(id.to_string())
                        .fetch_optional(&self.pool)
                        .await?;
                row.ok_or_else(|| StoreError::not_found(format!("project {id}")))?
                    .into_project()
            }

            async fn project_get_by_name(&self, name: &str) -> Result<Project> {
                let row: Option<ProjectRow> =
                    sqlx::query_as("SELECT * FROM projects WHERE name = $1")
                        .bind(name)
                        .fetch_optional(&self.pool)
                        .await?;
                row.ok_or_else(|| StoreError::not_found(format!("project {name:?}")))?
                    .into_project()
            }

            async fn token_create(&self, params: TokenCreate) -> Result<NewToken> {
                if params.label.len() > 200 {
                    return Err(StoreError::Invalid("token label over 200 characters".into()));
                }
                let secret = token_secret();
                let row: std::result::Result<TokenRow, sqlx::Error> = sqlx::query_as(
                    "INSERT INTO tokens (id, project_id, role, label, hash, created_at) \
                     VALUES ($1, $2, $3, $4, $5, $6) RETURNING *",
                )
                .bind(TokenId::new().to_string())
                .bind(params.project_id.to_string())
                .bind(params.role.as_str())
                .bind(&params.label)
                .bind(token_hash(&secret))
                .bind(self.now_ms())
                .fetch_one(&self.pool)
                .await;
                match row {
                    Ok(r) => Ok(NewToken {
                        token: r.into_token()?,
                        secret,
                    }),
                    Err(sqlx::Error::Database(d)) if d.is_foreign_key_violation() => Err(
                        StoreError::not_found(format!("project {}", params.project_id)),
                    ),
                    Err(e) => Err(e.into()),
                }
            }

            async fn token_authenticate(&self, secret: &str) -> Result<Principal> {
                let row: Option<PrincipalRow> = sqlx::query_as(
                    "SELECT t.id, t.project_id, p.name AS project_name, t.role \
                     FROM tokens t JOIN projects p ON p.id = t.project_id \
                     WHERE t.hash = $1 AND t.revoked_at IS NULL",
                )
                .bind(token_hash(secret))
                .fetch_optional(&self.pool)
                .await?;
                row.ok_or_else(|| StoreError::not_found("token"))?
                    .into_principal()
            }

            async fn token_list(&self, project_id: ProjectId) -> Result<Vec<Token>> {
                let rows: Vec<TokenRow> = sqlx::query_as(
                    "SELECT * FROM tokens WHERE project_id = $1 ORDER BY id",
                )
                .bind(project_id.to_string())
                .fetch_all(&self.pool)
                .await?;
                rows.into_iter().map(TokenRow::into_token).collect()
            }

            async fn token_revoke(&self, id: TokenId, project_id: Option<ProjectId>) -> Result<()> {
                let done = sqlx::query(
                    "UPDATE tokens SET revoked_at = COALESCE(revoked_at, $3) \
                     WHERE id = $1 AND ($2 IS NULL OR project_id = $2)",
                )
                .bind(id.to_string())
                .bind(opt_id(project_id))
                .bind(self.now_ms())
                .execute(&self.pool)
                .await?;
                if done.rows_affected() == 0 {
                    return Err(StoreError::not_found(format!("token {id}")));
                }
                Ok(())
            }

            // --- uploads ---------------------------------------------------------------------

            async fn upload_create(&self, params: UploadCreate) -> Result<Upload> {
                let id = UploadId::new().to_string();
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let res = sqlx::query(
                    "INSERT INTO uploads (id, project_id, state, length, upload_offset, metadata, \
                       object_key, multipart_id, capture_id, file_path, created_at, updated_at, \
                       expires_at) \
                     VALUES ($1, $2, 'active', $3, 0, $4, $5, $6, $7, $8, $9, $9, $10)",
                )
                .bind(&id)
                .bind(params.project_id.to_string())
                .bind(signed("upload length", params.length)?)
                .bind(to_json(&params.metadata))
                .bind(&params.object_key)
                .bind(&params.multipart_id)
                .bind(opt_id(params.capture_id))
                .bind(&params.file_path)
                .bind(now)
                .bind(to_ms(params.expires_at))
                .execute(&mut *tx)
                .await;
                match res {
                    Ok(_) => {}
                    Err(sqlx::Error::Database(d)) if d.is_foreign_key_violation() => {
                        return Err(StoreError::not_found("project or capture of the upload"));
                    }
                    Err(e) => return Err(e.into()),
                }
                let upload = Self::load_upload(&mut tx, &id, None).await?;
                tx.commit().await?;
                Ok(upload)
            }

            async fn upload_get(&self, id: UploadId, project_id: Option<ProjectId>) -> Result<Upload> {
                let mut conn = self.pool.acquire().await?;
                Self::load_upload(&mut conn, &id.to_string(), opt_id(project_id)).await
            }

            async fn upload_append_progress(&self, params: UploadAppend) -> Result<Upload> {
                let id = params.id.to_string();
                if params.new_offset < params.expected_offset {
                    return Err(StoreError::Invalid("an upload's offset cannot go back".into()));
                }
                let mut tx: Tx = self.begin_write().await?;
                let done = sqlx::query(
                    "UPDATE uploads SET upload_offset = $3, checksum_state = $4, updated_at = $5, \
                       expires_at = $6 \
                     WHERE id = $1 AND upload_offset = $2 AND state = 'active' AND $3 <= length",
                )
                .bind(&id)
                .bind(signed("offset", params.expected_offset)?)
                .bind(signed("offset", params.new_offset)?)
                .bind(&params.checksum_state)
                .bind(self.now_ms())
                .bind(to_ms(params.expires_at))
                .execute(&mut *tx)
                .await?;
                if done.rows_affected() == 0 {
                    let current = Self::load_upload(&mut tx, &id, None).await?;
                    tx.rollback().await?;
                    return Err(if current.state != UploadState::Active {
                        StoreError::Conflict(format!("upload {id} is already complete"))
                    } else if params.new_offset > current.length {
                        StoreError::Invalid(format!(
                            "offset {} is past the upload's length {}",
                            params.new_offset, current.length
                        ))
                    } else {
                        StoreError::Conflict(format!(
                            "upload {id} is at offset {}, not {}",
                            current.offset, params.expected_offset
                        ))
                    });
                }
                if let Some(part) = &params.part {
                    sqlx::query(
                        "INSERT INTO upload_parts (upload_id, number, etag, size) \
                         VALUES ($1, $2, $3, $4) \
                         ON CONFLICT (upload_id, number) DO UPDATE \
                         SET etag = excluded.etag, size = excluded.size",
                    )
                    .bind(&id)
                    .bind(i32::try_from(part.number).map_err(|_| {
                        StoreError::Invalid(format!("part number {} too large", part.number))
                    })?)
                    .bind(&part.etag)
                    .bind(signed("part size", part.size)?)
                    .execute(&mut *tx)
                    .await?;
                }
                let upload = Self::load_upload(&mut tx, &id, None).await?;
                tx.commit().await?;
                Ok(upload)
            }

            async fn upload_complete(&self, params: UploadComplete) -> Result<Upload> {
                let id = params.id.to_string();
                let mut tx: Tx = self.begin_write().await?;
                let done = sqlx::query(
                    "UPDATE uploads SET state = 'completed', sha256 = $2, updated_at = $3, \
                       checksum_state = NULL \
                     WHERE id = $1 AND state = 'active' AND upload_offset = length",
                )
                .bind(&id)
                .bind(&params.sha256)
                .bind(self.now_ms())
                .execute(&mut *tx)
                .await?;
                let upload = Self::load_upload(&mut tx, &id, None).await?;
                if done.rows_affected() == 0 {
                    tx.rollback().await?;
                    return Err(StoreError::Conflict(if upload.state == UploadState::Completed {
                        format!("upload {id} is already complete")
                    } else {
                        format!(
                            "upload {id} has {} of {} bytes",
                            upload.offset, upload.length
                        )
                    }));
                }
                tx.commit().await?;
                Ok(upload)
            }

            async fn upload_delete(&self, id: UploadId, project_id: Option<ProjectId>) -> Result<()> {
                let done = sqlx::query(
                    "DELETE FROM uploads WHERE id = $1 AND ($2 IS NULL OR project_id = $2)",
                )
                .bind(id.to_string())
                .bind(opt_id(project_id))
                .execute(&self.pool)
                .await?;
                if done.rows_affected() == 0 {
                    return Err(StoreError::not_found(format!("upload {id}")));
                }
                Ok(())
            }

            async fn upload_expire_stale(&self, limit: u32) -> Result<Vec<Upload>> {
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let ids: Vec<(String,)> = sqlx::query_as(
                    "SELECT id FROM uploads WHERE state = 'active' AND expires_at <= $1 \
                     ORDER BY expires_at LIMIT $2",
                )
                .bind(now)
                .bind(clamp_limit(limit))
                .fetch_all(&mut *tx)
                .await?;
                let mut expired = Vec::with_capacity(ids.len());
                for (id,) in ids {
                    expired.push(Self::load_upload(&mut tx, &id, None).await?);
                    sqlx::query("DELETE FROM uploads WHERE id = $1")
                        .bind(&id)
                        .execute(&mut *tx)
                        .await?;
                }
                tx.commit().await?;
                Ok(expired)
            }

            // --- captures --------------------------------------------------------------------

            async fn capture_create(&self, params: CaptureCreate) -> Result<Capture> {
                check_name("capture name", &params.name, 200)?;
                check_name("capture kind", &params.kind, 50)?;
                let id = CaptureId::new().to_string();
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let res = sqlx::query(
                    "INSERT INTO captures (id, project_id, name, kind, state, problems, \
                       created_at, updated_at, archive_upload_id) \
                     VALUES ($1, $2, $3, $4, 'open', '[]', $5, $5, $6)",
                )
                .bind(&id)
                .bind(params.project_id.to_string())
                .bind(&params.name)
                .bind(&params.kind)
                .bind(now)
                .bind(opt_id(params.archive))
                .execute(&mut *tx)
                .await;
                match res {
                    Ok(_) => {}
                    Err(sqlx::Error::Database(d)) if d.is_foreign_key_violation() => {
                        return Err(StoreError::not_found(format!(
                            "project {}",
                            params.project_id
                        )));
                    }
                    Err(e) => return Err(e.into()),
                }
                let capture = Self::load_capture(&mut tx, &id, None).await?;
                tx.commit().await?;
                Ok(capture)
            }

            async fn capture_get(
                &self,
                id: CaptureId,
                project_id: Option<ProjectId>,
            ) -> Result<Capture> {
                let mut conn = self.pool.acquire().await?;
                Self::load_capture(&mut conn, &id.to_string(), opt_id(project_id)).await
            }

            async fn capture_list(&self, params: CaptureList) -> Result<Page<Capture, CaptureId>> {
                let limit = clamp_limit(params.limit);
                let mut conn = self.pool.acquire().await?;
                let ids: Vec<(String,)> = sqlx::query_as(
                    "SELECT id FROM captures WHERE project_id = $1 AND ($2 IS NULL OR id < $2) \
                     ORDER BY id DESC LIMIT $3",
                )
                .bind(params.project_id.to_string())
                .bind(opt_id(params.after))
                .bind(limit + 1)
                .fetch_all(&mut *conn)
                .await?;
                let more = ids.len() as i64 > limit;
                let mut items = Vec::new();
                for (id,) in ids.into_iter().take(limit as usize) {
                    items.push(Self::load_capture(&mut conn, &id, None).await?);
                }
                let next = if more { items.last().map(|c| c.id) } else { None };
                Ok(Page { items, next })
            }

            async fn capture_file_add(&self, params: CaptureFileAdd) -> Result<Capture> {
                check_name("file path", &params.path, 1000)?;
                let id = params.capture_id.to_string();
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let done = sqlx::query(
                    "UPDATE captures SET updated_at = $2 WHERE id = $1 AND state = 'open'",
                )
                .bind(&id)
                .bind(now)
                .execute(&mut *tx)
                .await?;
                if done.rows_affected() == 0 {
                    let c = Self::load_capture(&mut tx, &id, None).await?;
                    tx.rollback().await?;
                    return Err(StoreError::Conflict(format!(
                        "capture {} is {} and takes no more files",
                        c.id,
                        c.state.as_str()
                    )));
                }
                sqlx::query(
                    "INSERT INTO capture_files (capture_id, path, object_key, size, sha256, problems) \
                     VALUES ($1, $2, $3, $4, $5, '[]') \
                     ON CONFLICT (capture_id, path) DO UPDATE SET object_key = excluded.object_key, \
                       size = excluded.size, sha256 = excluded.sha256, problems = '[]'",
                )
                .bind(&id)
                .bind(&params.path)
                .bind(&params.object_key)
                .bind(signed("file size", params.size)?)
                .bind(&params.sha256)
                .execute(&mut *tx)
                .await?;
                let capture = Self::load_capture(&mut tx, &id, None).await?;
                tx.commit().await?;
                Ok(capture)
            }

            async fn capture_validation_set(&self, params: CaptureValidation) -> Result<Capture> {
                let id = params.capture_id.to_string();
                let now = self.now_ms();
                let valid = params.problems.is_empty()
                    && params.file_problems.values().all(|p| p.is_empty());
                let mut tx: Tx = self.begin_write().await?;
                let done = sqlx::query(
                    "UPDATE captures SET state = $2, problems = $3, updated_at = $4, \
                       validated_at = $4 WHERE id = $1",
                )
                .bind(&id)
                .bind(if valid { "valid" } else { "invalid" })
                .bind(to_json(&params.problems))
                .bind(now)
                .execute(&mut *tx)
                .await?;
                if done.rows_affected() == 0 {
                    return Err(StoreError::not_found(format!("capture {id}")));
                }
                sqlx::query("UPDATE capture_files SET problems = '[]' WHERE capture_id = $1")
                    .bind(&id)
                    .execute(&mut *tx)
                    .await?;
                for (path, problems) in &params.file_problems {
                    sqlx::query(
                        "UPDATE capture_files SET problems = $3 WHERE capture_id = $1 AND path = $2",
                    )
                    .bind(&id)
                    .bind(path)
                    .bind(to_json(problems))
                    .execute(&mut *tx)
                    .await?;
                }
                let capture = Self::load_capture(&mut tx, &id, None).await?;
                tx.commit().await?;
                Ok(capture)
            }

            async fn capture_unpack_claim(
                &self,
                lease: std::time::Duration,
            ) -> Result<Option<Capture>> {
                let now = self.now_ms();
                let until = now.saturating_add(duration_ms(lease));
                let mut tx: Tx = self.begin_write().await?;
                // A compare-and-set on the lease: of two servers reading the same candidate,
                // one updates it and the other finds nothing changed.
                let candidate: Option<(String,)> = sqlx::query_as(
                    "SELECT id FROM captures WHERE archive_upload_id IS NOT NULL \
                       AND state = 'open' \
                       AND (unpack_lease_until IS NULL OR unpack_lease_until < $1) \
                     ORDER BY created_at, id LIMIT 1",
                )
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
                let Some((id,)) = candidate else {
                    tx.rollback().await?;
                    return Ok(None);
                };
                let done = sqlx::query(
                    "UPDATE captures SET unpack_lease_until = $2, updated_at = $3 \
                     WHERE id = $1 AND archive_upload_id IS NOT NULL AND state = 'open' \
                       AND (unpack_lease_until IS NULL OR unpack_lease_until < $3)",
                )
                .bind(&id)
                .bind(until)
                .bind(now)
                .execute(&mut *tx)
                .await?;
                if done.rows_affected() == 0 {
                    tx.rollback().await?;
                    return Ok(None);
                }
                let capture = Self::load_capture(&mut tx, &id, None).await?;
                tx.commit().await?;
                Ok(Some(capture))
            }

            async fn capture_unpack_renew(
                &self,
                id: CaptureId,
                lease: std::time::Duration,
            ) -> Result<bool> {
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let done = sqlx::query(
                    "UPDATE captures SET unpack_lease_until = $2 \
                     WHERE id = $1 AND archive_upload_id IS NOT NULL AND state = 'open'",
                )
                .bind(id.to_string())
                .bind(now.saturating_add(duration_ms(lease)))
                .execute(&mut *tx)
                .await?;
                tx.commit().await?;
                Ok(done.rows_affected() > 0)
            }

            async fn capture_ready(&self, params: CaptureReady) -> Result<Capture> {
                let id = params.capture_id.to_string();
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let done = if params.problems.is_empty() {
                    sqlx::query(
                        "UPDATE captures SET archive_upload_id = NULL, unpack_lease_until = NULL, \
                           validate_job_id = COALESCE($2, validate_job_id), updated_at = $3 \
                         WHERE id = $1",
                    )
                    .bind(&id)
                    .bind(opt_id(params.validate_job))
                    .bind(now)
                    .execute(&mut *tx)
                    .await?
                } else {
                    sqlx::query(
                        "UPDATE captures SET archive_upload_id = NULL, unpack_lease_until = NULL, \
                           state = 'invalid', problems = $2, updated_at = $3, validated_at = $3 \
                         WHERE id = $1",
                    )
                    .bind(&id)
                    .bind(to_json(&params.problems))
                    .bind(now)
                    .execute(&mut *tx)
                    .await?
                };
                if done.rows_affected() == 0 {
                    return Err(StoreError::not_found(format!("capture {id}")));
                }
                let capture = Self::load_capture(&mut tx, &id, None).await?;
                tx.commit().await?;
                Ok(capture)
            }

            // --- jobs: create and read -------------------------------------------------------

            async fn job_create(&self, params: JobCreate) -> Result<JobCreated> {
                check_name("job kind", &params.kind, 50)?;
                if params.max_attempts < 1 {
                    return Err(StoreError::Invalid("max_attempts must be at least 1".into()));
                }
                if let Some(k) = &params.idempotency_key {
                    check_name("idempotency key", k, 255)?;
                }
                let now = self.now_ms();
                let id = JobId::new().to_string();
                let params_json = to_json(&params.params);
                let mut tx: Tx = self.begin_write().await?;
                let res: std::result::Result<Option<JobRow>, sqlx::Error> = sqlx::query_as(
                    "INSERT INTO jobs (id, project_id, kind, params, state, priority, attempt, \
                       max_attempts, idempotency_key, parent_id, cancel_requested, progress, \
                       created_at, scheduled_at, updated_at, version, log_lines) \
                     VALUES ($1, $2, $3, $4, 'queued', $5, 0, $6, $7, $8, FALSE, 0, $9, $10, $9, 1, 0) \
                     ON CONFLICT (project_id, idempotency_key) DO NOTHING RETURNING *",
                )
                .bind(&id)
                .bind(params.project_id.to_string())
                .bind(&params.kind)
                .bind(&params_json)
                .bind(params.priority)
                .bind(params.max_attempts)
                .bind(&params.idempotency_key)
                .bind(opt_id(params.parent_id))
                .bind(now)
                .bind(params.scheduled_at.map(to_ms).unwrap_or(now))
                .fetch_optional(&mut *tx)
                .await;
                let row = match res {
                    Ok(r) => r,
                    Err(sqlx::Error::Database(d)) if d.is_foreign_key_violation() => {
                        return Err(StoreError::not_found("project or parent job"));
                    }
                    Err(e) => return Err(e.into()),
                };
                match row {
                    Some(row) => {
                        Self::insert_event(
                            &mut tx,
                            &id,
                            now,
                            "created",
                            json!({"kind": params.kind}),
                        )
                        .await?;
                        let job = Self::finish_job(&mut tx, row).await?;
                        tx.commit().await?;
                        self.publish(vec![Notice::JobQueued {
                            kind: job.kind.clone(),
                        }])
                        .await;
                        Ok(JobCreated {
                            job,
                            created: true,
                            same_request: true,
                        })
                    }
                    None => {
                        let existing: Option<JobRow> = sqlx::query_as(
                            "SELECT * FROM jobs WHERE project_id = $1 AND idempotency_key = $2",
                        )
                        .bind(params.project_id.to_string())
                        .bind(&params.idempotency_key)
                        .fetch_optional(&mut *tx)
                        .await?;
                        let existing = existing.ok_or_else(|| {
                            StoreError::Conflict("idempotency key raced with a delete".into())
                        })?;
                        let job = Self::finish_job(&mut tx, existing).await?;
                        tx.commit().await?;
                        let same_request = job.kind == params.kind && job.params == params.params;
                        Ok(JobCreated {
                            job,
                            created: false,
                            same_request,
                        })
                    }
                }
            }

            async fn job_get(&self, id: JobId, project_id: Option<ProjectId>) -> Result<Job> {
                let mut conn = self.pool.acquire().await?;
                Self::load_job(&mut conn, &id.to_string(), opt_id(project_id)).await
            }

            async fn job_list(&self, params: JobList) -> Result<Page<Job, JobId>> {
                let limit = clamp_limit(params.limit);
                let mut conn = self.pool.acquire().await?;
                let rows: Vec<JobRow> = sqlx::query_as(
                    "SELECT * FROM jobs WHERE project_id = $1 \
                       AND ($2 IS NULL OR state = $2) AND ($3 IS NULL OR kind = $3) \
                       AND ($4 IS NULL OR parent_id = $4) AND ($5 IS NULL OR id < $5) \
                     ORDER BY id DESC LIMIT $6",
                )
                .bind(params.project_id.to_string())
                .bind(params.state.map(|s| s.as_str()))
                .bind(&params.kind)
                .bind(opt_id(params.parent_id))
                .bind(opt_id(params.before))
                .bind(limit + 1)
                .fetch_all(&mut *conn)
                .await?;
                let more = rows.len() as i64 > limit;
                let mut items = Vec::new();
                for row in rows.into_iter().take(limit as usize) {
                    items.push(Self::finish_job(&mut conn, row).await?);
                }
                let next = if more { items.last().map(|j| j.id) } else { None };
                Ok(Page { items, next })
            }

            // --- jobs: the worker's side -----------------------------------------------------

            async fn job_claim(&self, params: JobClaim) -> Result<Option<Job>> {
                check_name("worker id", &params.worker_id, 200)?;
                let now = self.now_ms();
                let lease_end = now + duration_ms(params.lease);
                let mut tx: Tx = self.begin_write().await?;
                let Some(row) = Self::claim_row(&mut tx, &params, now, lease_end).await? else {
                    tx.rollback().await?;
                    return Ok(None);
                };
                Self::insert_event(
                    &mut tx,
                    &row.id,
                    now,
                    "claimed",
                    json!({"attempt": row.attempt, "worker_id": params.worker_id}),
                )
                .await?;
                let job = Self::finish_job(&mut tx, row).await?;
                tx.commit().await?;
                self.publish(vec![Notice::JobChanged { job_id: job.id }]).await;
                Ok(Some(job))
            }

            async fn job_heartbeat(
                &self,
                attempt: Attempt,
                lease: std::time::Duration,
            ) -> Result<Heartbeat> {
                let now = self.now_ms();
                let lease_end = now + duration_ms(lease);
                let row: Option<(bool,)> = sqlx::query_as(
                    "UPDATE jobs SET lease_expires_at = $3 \
                     WHERE id = $1 AND attempt = $2 AND state = 'running' \
                     RETURNING cancel_requested",
                )
                .bind(attempt.job_id.to_string())
                .bind(attempt.attempt)
                .bind(lease_end)
                .fetch_optional(&self.pool)
                .await?;
                match row {
                    Some((cancel_requested,)) => Ok(Heartbeat {
                        lease_expires_at: $crate::clock::from_ms(lease_end),
                        cancel_requested,
                    }),
                    None => Err(StoreError::Fenced {
                        job_id: attempt.job_id,
                        attempt: attempt.attempt,
                    }),
                }
            }

            async fn job_progress(&self, params: JobProgress) -> Result<()> {
                check_name("stage name", &params.stage, 100)?;
                let stage_fraction = check_fraction("stage fraction", params.stage_fraction)?;
                let overall = check_fraction("overall fraction", params.overall_fraction)?;
                let now = self.now_ms();
                let id = params.attempt.job_id.to_string();
                let mut tx: Tx = self.begin_write().await?;
                Self::fence(&mut tx, params.attempt, now).await?;
                sqlx::query(
                    "UPDATE jobs SET stage = $2, \
                       progress = CASE WHEN $3 > progress THEN $3 ELSE progress END \
                     WHERE id = $1",
                )
                .bind(&id)
                .bind(&params.stage)
                .bind(overall)
                .execute(&mut *tx)
                .await?;
                sqlx::query(
                    "INSERT INTO job_stages (job_id, name, ord, fraction, started_at) \
                     VALUES ($1, $2, (SELECT COUNT(*) FROM job_stages WHERE job_id = $1), $3, $4) \
                     ON CONFLICT (job_id, name) DO UPDATE SET fraction = \
                       CASE WHEN excluded.fraction > job_stages.fraction \
                       THEN excluded.fraction ELSE job_stages.fraction END",
                )
                .bind(&id)
                .bind(&params.stage)
                .bind(stage_fraction)
                .bind(now)
                .execute(&mut *tx)
                .await?;
                Self::insert_event(
                    &mut tx,
                    &id,
                    now,
                    "progress",
                    json!({"stage": params.stage, "stage_fraction": stage_fraction,
                           "overall_fraction": overall}),
                )
                .await?;
                tx.commit().await?;
                self.publish(vec![Notice::JobChanged {
                    job_id: params.attempt.job_id,
                }])
                .await;
                Ok(())
            }

            async fn job_checkpoint_stage(&self, params: JobCheckpoint) -> Result<()> {
                check_name("stage name", &params.stage, 100)?;
                let now = self.now_ms();
                let id = params.attempt.job_id.to_string();
                let mut tx: Tx = self.begin_write().await?;
                Self::fence(&mut tx, params.attempt, now).await?;
                sqlx::query(
                    "INSERT INTO job_stages (job_id, name, ord, fraction, checkpoint_key, \
                       started_at, finished_at, duration_ms) \
                     VALUES ($1, $2, (SELECT COUNT(*) FROM job_stages WHERE job_id = $1), 1, $3, \
                       $4, $4, $5) \
                     ON CONFLICT (job_id, name) DO UPDATE SET fraction = 1, \
                       checkpoint_key = excluded.checkpoint_key, finished_at = excluded.finished_at, \
                       duration_ms = excluded.duration_ms",
                )
                .bind(&id)
                .bind(&params.stage)
                .bind(&params.checkpoint_key)
                .bind(now)
                .bind(duration_ms(params.duration))
                .execute(&mut *tx)
                .await?;
                Self::insert_event(
                    &mut tx,
                    &id,
                    now,
                    "stage_finished",
                    json!({"stage": params.stage, "attempt": params.attempt.attempt}),
                )
                .await?;
                tx.commit().await?;
                self.publish(vec![Notice::JobChanged {
                    job_id: params.attempt.job_id,
                }])
                .await;
                Ok(())
            }

            async fn job_complete(&self, attempt: Attempt, result: serde_json::Value) -> Result<Job> {
                let now = self.now_ms();
                let id = attempt.job_id.to_string();
                let mut tx: Tx = self.begin_write().await?;
                let row: Option<JobRow> = sqlx::query_as(
                    "UPDATE jobs SET state = 'succeeded', result = $3, progress = 1, \
                       finished_at = $4, worker_id = NULL, lease_expires_at = NULL, \
                       updated_at = $4, version = version + 1 \
                     WHERE id = $1 AND attempt = $2 AND state = 'running' RETURNING *",
                )
                .bind(&id)
                .bind(attempt.attempt)
                .bind(to_json(&result))
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
                let row = row.ok_or(StoreError::Fenced {
                    job_id: attempt.job_id,
                    attempt: attempt.attempt,
                })?;
                Self::insert_event(&mut tx, &id, now, "succeeded", json!({"attempt": attempt.attempt}))
                    .await?;
                let mut notices = Self::wake_parent(&mut tx, &id, now).await?;
                let job = Self::finish_job(&mut tx, row).await?;
                tx.commit().await?;
                notices.push(Notice::JobChanged { job_id: job.id });
                self.publish(notices).await;
                Ok(job)
            }

            async fn job_fail(&self, params: JobFail) -> Result<Job> {
                let now = self.now_ms();
                let attempt = params.attempt;
                let id = attempt.job_id.to_string();
                let delay = duration_ms(
                    params
                        .backoff
                        .delay(attempt.attempt, rand::random::<f64>()),
                );
                let mut tx: Tx = self.begin_write().await?;
                let row: Option<JobRow> = sqlx::query_as(
                    "UPDATE jobs SET \
                       state = CASE WHEN $3 AND attempt < max_attempts THEN 'queued' \
                                    ELSE 'failed' END, \
                       scheduled_at = CASE WHEN $3 AND attempt < max_attempts THEN $5 \
                                    ELSE scheduled_at END, \
                       finished_at = CASE WHEN $3 AND attempt < max_attempts THEN NULL \
                                    ELSE $4 END, \
                       last_error = $6, worker_id = NULL, lease_expires_at = NULL, \
                       updated_at = $4, version = version + 1 \
                     WHERE id = $1 AND attempt = $2 AND state = 'running' RETURNING *",
                )
                .bind(&id)
                .bind(attempt.attempt)
                .bind(params.error.retryable)
                .bind(now)
                .bind(now + delay)
                .bind(to_json(&params.error))
                .fetch_optional(&mut *tx)
                .await?;
                let row = row.ok_or(StoreError::Fenced {
                    job_id: attempt.job_id,
                    attempt: attempt.attempt,
                })?;
                let requeued = row.state == "queued";
                Self::insert_event(
                    &mut tx,
                    &id,
                    now,
                    if requeued { "retrying" } else { "failed" },
                    json!({"attempt": attempt.attempt, "error": params.error}),
                )
                .await?;
                let mut notices = if requeued {
                    Vec::new()
                } else {
                    Self::wake_parent(&mut tx, &id, now).await?
                };
                let job = Self::finish_job(&mut tx, row).await?;
                tx.commit().await?;
                notices.push(Notice::JobChanged { job_id: job.id });
                if requeued {
                    notices.push(Notice::JobQueued {
                        kind: job.kind.clone(),
                    });
                }
                self.publish(notices).await;
                Ok(job)
            }

            async fn job_cancel_confirm(&self, attempt: Attempt) -> Result<Job> {
                let now = self.now_ms();
                let id = attempt.job_id.to_string();
                let mut tx: Tx = self.begin_write().await?;
                let row: Option<JobRow> = sqlx::query_as(
                    "UPDATE jobs SET state = 'cancelled', finished_at = $3, worker_id = NULL, \
                       lease_expires_at = NULL, updated_at = $3, version = version + 1 \
                     WHERE id = $1 AND attempt = $2 AND state = 'running' RETURNING *",
                )
                .bind(&id)
                .bind(attempt.attempt)
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
                let row = row.ok_or(StoreError::Fenced {
                    job_id: attempt.job_id,
                    attempt: attempt.attempt,
                })?;
                Self::insert_event(&mut tx, &id, now, "cancelled", json!({"attempt": attempt.attempt}))
                    .await?;
                let mut notices = Self::wake_parent(&mut tx, &id, now).await?;
                let job = Self::finish_job(&mut tx, row).await?;
                tx.commit().await?;
                notices.push(Notice::JobChanged { job_id: job.id });
                self.publish(notices).await;
                Ok(job)
            }

            async fn job_wait(&self, params: JobWait) -> Result<Job> {
                check_name("wait reason", &params.reason, 500)?;
                let now = self.now_ms();
                let attempt = params.attempt;
                let id = attempt.job_id.to_string();
                let until = to_ms(params.until).max(now);
                let mut tx: Tx = self.begin_write().await?;
                // A child that finished after this attempt was claimed may have found the job
                // running (no wake-up): then the job is claimable at once instead of at `until`.
                let row: Option<JobRow> = sqlx::query_as(
                    "UPDATE jobs SET \
                       state = CASE WHEN cancel_requested THEN 'cancelled' ELSE 'queued' END, \
                       scheduled_at = CASE WHEN cancel_requested THEN scheduled_at \
                         WHEN EXISTS (SELECT 1 FROM jobs c WHERE c.parent_id = jobs.id \
                           AND c.finished_at >= jobs.attempted_at) THEN $4 \
                         ELSE $3 END, \
                       finished_at = CASE WHEN cancel_requested THEN $4 ELSE NULL END, \
                       max_attempts = CASE WHEN cancel_requested THEN max_attempts \
                         ELSE max_attempts + 1 END, \
                       worker_id = NULL, lease_expires_at = NULL, \
                       updated_at = $4, version = version + 1 \
                     WHERE id = $1 AND attempt = $2 AND state = 'running' RETURNING *",
                )
                .bind(&id)
                .bind(attempt.attempt)
                .bind(until)
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
                let row = row.ok_or(StoreError::Fenced {
                    job_id: attempt.job_id,
                    attempt: attempt.attempt,
                })?;
                let cancelled = row.state == "cancelled";
                let job = Self::finish_job(&mut tx, row).await?;
                Self::insert_event(
                    &mut tx,
                    &id,
                    now,
                    if cancelled { "cancelled" } else { "waiting" },
                    json!({"attempt": attempt.attempt, "reason": params.reason,
                           "until": to_ms(job.scheduled_at)}),
                )
                .await?;
                tx.commit().await?;
                let mut notices = vec![Notice::JobChanged { job_id: job.id }];
                if !cancelled && to_ms(job.scheduled_at) <= now {
                    notices.push(Notice::JobQueued {
                        kind: job.kind.clone(),
                    });
                }
                self.publish(notices).await;
                Ok(job)
            }

            async fn job_log_append(&self, attempt: Attempt, lines: &[String]) -> Result<()> {
                if lines.is_empty() {
                    return Ok(());
                }
                let now = self.now_ms();
                let id = attempt.job_id.to_string();
                let n = i64::try_from(lines.len())
                    .map_err(|_| StoreError::Invalid("too many log lines".into()))?;
                let mut tx: Tx = self.begin_write().await?;
                let row: Option<(i64,)> = sqlx::query_as(
                    "UPDATE jobs SET log_lines = log_lines + $3, version = version + 1, \
                       updated_at = $4 \
                     WHERE id = $1 AND attempt = $2 AND state = 'running' RETURNING log_lines",
                )
                .bind(&id)
                .bind(attempt.attempt)
                .bind(n)
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
                let (total,) = row.ok_or(StoreError::Fenced {
                    job_id: attempt.job_id,
                    attempt: attempt.attempt,
                })?;
                for (i, line) in lines.iter().enumerate() {
                    sqlx::query(
                        "INSERT INTO job_logs (job_id, seq, attempt, at, line) \
                         VALUES ($1, $2, $3, $4, $5)",
                    )
                    .bind(&id)
                    .bind(total - n + i as i64)
                    .bind(attempt.attempt)
                    .bind(now)
                    .bind(cut_line(line))
                    .execute(&mut *tx)
                    .await?;
                }
                tx.commit().await?;
                self.publish(vec![Notice::JobChanged {
                    job_id: attempt.job_id,
                }])
                .await;
                Ok(())
            }

            async fn artifact_put(&self, params: ArtifactPut) -> Result<Artifact> {
                check_name("artifact name", &params.name, 255)?;
                let now = self.now_ms();
                let id = params.attempt.job_id.to_string();
                let mut tx: Tx = self.begin_write().await?;
                Self::fence(&mut tx, params.attempt, now).await?;
                let row: ArtifactRow = sqlx::query_as(
                    "INSERT INTO artifacts (job_id, name, size, sha256, object_key, content_type, \
                       created_at) VALUES ($1, $2, $3, $4, $5, $6, $7) \
                     ON CONFLICT (job_id, name) DO UPDATE SET size = excluded.size, \
                       sha256 = excluded.sha256, object_key = excluded.object_key, \
                       content_type = excluded.content_type, created_at = excluded.created_at \
                     RETURNING *",
                )
                .bind(&id)
                .bind(&params.name)
                .bind(signed("artifact size", params.size)?)
                .bind(&params.sha256)
                .bind(&params.object_key)
                .bind(&params.content_type)
                .bind(now)
                .fetch_one(&mut *tx)
                .await?;
                Self::insert_event(
                    &mut tx,
                    &id,
                    now,
                    "artifact",
                    json!({"name": params.name, "size": params.size}),
                )
                .await?;
                tx.commit().await?;
                self.publish(vec![Notice::JobChanged {
                    job_id: params.attempt.job_id,
                }])
                .await;
                row.into_artifact()
            }

            // --- jobs: the user's side -------------------------------------------------------

            async fn job_cancel(&self, params: JobCancel) -> Result<Job> {
                let now = self.now_ms();
                let id = params.job_id.to_string();
                let project = opt_id(params.project_id);
                let mut tx: Tx = self.begin_write().await?;
                let row: Option<JobRow> = sqlx::query_as(
                    "UPDATE jobs SET \
                       state = CASE WHEN state = 'queued' THEN 'cancelled' ELSE state END, \
                       cancel_requested = TRUE, \
                       finished_at = CASE WHEN state = 'queued' THEN $3 ELSE finished_at END, \
                       updated_at = $3, version = version + 1 \
                     WHERE id = $1 AND ($2 IS NULL OR project_id = $2) \
                       AND state IN ('queued', 'running') RETURNING *",
                )
                .bind(&id)
                .bind(&project)
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
                let Some(row) = row else {
                    let job = Self::load_job(&mut tx, &id, project).await?;
                    tx.rollback().await?;
                    return Err(StoreError::Conflict(format!(
                        "job {id} is already {}",
                        job.state
                    )));
                };
                let kind = if row.state == "cancelled" {
                    "cancelled"
                } else {
                    "cancel_requested"
                };
                Self::insert_event(&mut tx, &id, now, kind, json!({"reason": params.reason}))
                    .await?;
                let mut notices = if row.state == "cancelled" {
                    Self::wake_parent(&mut tx, &id, now).await?
                } else {
                    Vec::new()
                };
                // The children go with their parent (a survey's rectify jobs).
                let children: Vec<(String, String)> = sqlx::query_as(
                    "UPDATE jobs SET \
                       state = CASE WHEN state = 'queued' THEN 'cancelled' ELSE state END, \
                       cancel_requested = TRUE, \
                       finished_at = CASE WHEN state = 'queued' THEN $2 ELSE finished_at END, \
                       updated_at = $2, version = version + 1 \
                     WHERE parent_id = $1 AND state IN ('queued', 'running') \
                     RETURNING id, state",
                )
                .bind(&id)
                .bind(now)
                .fetch_all(&mut *tx)
                .await?;
                for (child, state) in &children {
                    let kind = if state == "cancelled" {
                        "cancelled"
                    } else {
                        "cancel_requested"
                    };
                    Self::insert_event(
                        &mut tx,
                        child,
                        now,
                        kind,
                        json!({"reason": format!("parent {id} cancelled: {}", params.reason)}),
                    )
                    .await?;
                    if let Ok(job_id) = child.parse() {
                        notices.push(Notice::JobChanged { job_id });
                    }
                }
                let job = Self::finish_job(&mut tx, row).await?;
                tx.commit().await?;
                notices.push(Notice::JobChanged { job_id: job.id });
                self.publish(notices).await;
                Ok(job)
            }

            async fn job_retry(&self, params: JobRetry) -> Result<Job> {
                let extra = params.extra_attempts.unwrap_or(DEFAULT_MAX_ATTEMPTS);
                if extra < 1 {
                    return Err(StoreError::Invalid("extra_attempts must be at least 1".into()));
                }
                let now = self.now_ms();
                let id = params.job_id.to_string();
                let project = opt_id(params.project_id);
                let mut tx: Tx = self.begin_write().await?;
                let row: Option<JobRow> = sqlx::query_as(
                    "UPDATE jobs SET state = 'queued', max_attempts = attempt + $3, \
                       cancel_requested = FALSE, scheduled_at = $4, finished_at = NULL, \
                       updated_at = $4, version = version + 1 \
                     WHERE id = $1 AND ($2 IS NULL OR project_id = $2) \
                       AND state IN ('failed', 'cancelled') RETURNING *",
                )
                .bind(&id)
                .bind(&project)
                .bind(extra)
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
                let Some(row) = row else {
                    let job = Self::load_job(&mut tx, &id, project).await?;
                    tx.rollback().await?;
                    return Err(StoreError::Conflict(format!(
                        "job {id} is {}; only failed or cancelled jobs can be retried",
                        job.state
                    )));
                };
                Self::insert_event(&mut tx, &id, now, "retried", json!({"extra_attempts": extra}))
                    .await?;
                // Failed or cancelled children are retried with their parent.
                let children: Vec<(String, String)> = sqlx::query_as(
                    "UPDATE jobs SET state = 'queued', max_attempts = attempt + $2, \
                       cancel_requested = FALSE, scheduled_at = $3, finished_at = NULL, \
                       updated_at = $3, version = version + 1 \
                     WHERE parent_id = $1 AND state IN ('failed', 'cancelled') \
                     RETURNING id, kind",
                )
                .bind(&id)
                .bind(extra)
                .bind(now)
                .fetch_all(&mut *tx)
                .await?;
                let mut notices = Vec::new();
                for (child, kind) in children {
                    Self::insert_event(
                        &mut tx,
                        &child,
                        now,
                        "retried",
                        json!({"extra_attempts": extra, "with_parent": id}),
                    )
                    .await?;
                    if let Ok(job_id) = child.parse() {
                        notices.push(Notice::JobChanged { job_id });
                    }
                    notices.push(Notice::JobQueued { kind });
                }
                let job = Self::finish_job(&mut tx, row).await?;
                tx.commit().await?;
                notices.push(Notice::JobChanged { job_id: job.id });
                notices.push(Notice::JobQueued {
                    kind: job.kind.clone(),
                });
                self.publish(notices).await;
                Ok(job)
            }

            // --- maintenance -----------------------------------------------------------------

            async fn job_rescue_expired(&self, params: JobRescue) -> Result<RescueCounts> {
                let now = self.now_ms();
                let expired: Vec<(String, i32)> = sqlx::query_as(
                    "SELECT id, attempt FROM jobs WHERE state = 'running' \
                       AND lease_expires_at <= $1 ORDER BY lease_expires_at LIMIT $2",
                )
                .bind(now)
                .bind(clamp_limit(params.limit))
                .fetch_all(&self.pool)
                .await?;
                let mut counts = RescueCounts::default();
                let mut notices = Vec::new();
                for (id, attempt) in expired {
                    let Some((state, kind)) =
                        self.rescue_one(&id, attempt, params.backoff, now).await?
                    else {
                        continue;
                    };
                    match state {
                        JobState::Queued => {
                            counts.requeued += 1;
                            notices.push(Notice::JobQueued { kind });
                        }
                        JobState::Cancelled => counts.cancelled += 1,
                        _ => counts.failed += 1,
                    }
                    if let Ok(job_id) = id.parse() {
                        notices.push(Notice::JobChanged { job_id });
                    }
                }
                self.publish(notices).await;
                Ok(counts)
            }

            // --- logs, events, artifacts, metrics --------------------------------------------

            async fn job_log_read(&self, id: JobId, offset: i64, limit: u32) -> Result<LogChunk> {
                let offset = offset.max(0);
                let rows: Vec<LogRow> = sqlx::query_as(
                    "SELECT seq, attempt, at, line FROM job_logs WHERE job_id = $1 AND seq >= $2 \
                     ORDER BY seq LIMIT $3",
                )
                .bind(id.to_string())
                .bind(offset)
                .bind(clamp_limit(limit))
                .fetch_all(&self.pool)
                .await?;
                let lines: Vec<LogLine> = rows.into_iter().map(LogRow::into_line).collect();
                let next_offset = lines.last().map_or(offset, |l| l.seq + 1);
                Ok(LogChunk { lines, next_offset })
            }

            async fn job_events(&self, id: JobId, after_seq: i64, limit: u32) -> Result<Vec<JobEvent>> {
                let rows: Vec<EventRow> = sqlx::query_as(
                    "SELECT * FROM job_events WHERE job_id = $1 AND seq > $2 ORDER BY seq LIMIT $3",
                )
                .bind(id.to_string())
                .bind(after_seq)
                .bind(clamp_limit(limit))
                .fetch_all(&self.pool)
                .await?;
                rows.into_iter().map(EventRow::into_event).collect()
            }

            async fn artifact_list(&self, job_id: JobId) -> Result<Vec<Artifact>> {
                let rows: Vec<ArtifactRow> =
                    sqlx::query_as("SELECT * FROM artifacts WHERE job_id = $1 ORDER BY name")
                        .bind(job_id.to_string())
                        .fetch_all(&self.pool)
                        .await?;
                rows.into_iter().map(ArtifactRow::into_artifact).collect()
            }

            async fn artifact_get(&self, job_id: JobId, name: &str) -> Result<Artifact> {
                let row: Option<ArtifactRow> =
                    sqlx::query_as("SELECT * FROM artifacts WHERE job_id = $1 AND name = $2")
                        .bind(job_id.to_string())
                        .bind(name)
                        .fetch_optional(&self.pool)
                        .await?;
                row.ok_or_else(|| StoreError::not_found(format!("artifact {name:?} of job {job_id}")))?
                    .into_artifact()
            }

            async fn queue_stats(&self) -> Result<QueueStats> {
                let now = self.now_ms();
                let rows: Vec<CountRow> = sqlx::query_as(
                    "SELECT kind, state, COUNT(*) AS n FROM jobs GROUP BY kind, state",
                )
                .fetch_all(&self.pool)
                .await?;
                let mut stats = QueueStats::default();
                for r in rows {
                    let state: JobState = r.state.parse().map_err(StoreError::Corrupt)?;
                    stats.counts.insert((r.kind, state), r.n.max(0) as u64);
                }
                let (ready, oldest): (i64, Option<i64>) = sqlx::query_as(
                    "SELECT COUNT(*), MIN(scheduled_at) FROM jobs \
                     WHERE state = 'queued' AND scheduled_at <= $1",
                )
                .bind(now)
                .fetch_one(&self.pool)
                .await?;
                stats.ready = ready.max(0) as u64;
                stats.oldest_ready_age =
                    oldest.map(|t| std::time::Duration::from_millis((now - t).max(0) as u64));
                let rows = sqlx::query(sqlx::AssertSqlSafe(stage_durations_sql()))
                    .fetch_all(&self.pool)
                    .await?;
                for row in rows {
                    use sqlx::Row as _;
                    let count: i64 = row.try_get(2)?;
                    let sum_ms: i64 = row.try_get(3)?;
                    let mut buckets = Vec::with_capacity(STAGE_DURATION_BUCKETS.len());
                    for i in 0..STAGE_DURATION_BUCKETS.len() {
                        let n: i64 = row.try_get(4 + i)?;
                        buckets.push(n.max(0) as u64);
                    }
                    stats.stage_durations.push(StageDurations {
                        kind: row.try_get(0)?,
                        stage: row.try_get(1)?,
                        count: count.max(0) as u64,
                        sum_seconds: sum_ms as f64 / 1000.0,
                        buckets,
                    });
                }
                Ok(stats)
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
