//! Jobs as their users see them: creation (idempotent), reading, listing, cancel and retry,
//! logs and events, and the queue's counts for metrics. The SQL of both backends, written once:
//! `impl_jobs!` adds these methods to a backend type (see `common.rs` for what the type
//! provides), and `impl_store!` answers the `Store` trait with them.

macro_rules! impl_jobs {
    ($ty:ty, $conn:ty) => {
        impl $ty {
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

            /// Records what a new job reads (its captures and jobs, [`flyscan_api::JobInputs`])
            /// as rows, in the creating transaction: "in use" is then a lookup by id.
            async fn insert_inputs(
                tx: &mut $conn,
                job_id: &str,
                kind: &str,
                params: &serde_json::Value,
            ) -> Result<()> {
                let inputs = flyscan_api::JobInputs::of_stored(kind, params);
                let rows = inputs
                    .captures
                    .iter()
                    .map(|id| ("capture", id))
                    .chain(inputs.jobs.iter().map(|id| ("job", id)));
                for (input_kind, input_id) in rows {
                    sqlx::query(
                        "INSERT INTO job_inputs (job_id, input_kind, input_id) VALUES ($1, $2, $3) \
                         ON CONFLICT DO NOTHING",
                    )
                    .bind(job_id)
                    .bind(input_kind)
                    .bind(input_id.to_string())
                    .execute(&mut *tx)
                    .await?;
                }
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

            /// The cap on a project's jobs queued or running, checked inside the creating
            /// transaction after the project's row is written (which serialises creations in
            /// one project on PostgreSQL; SQLite has one writer). A repeated request (its
            /// idempotency key used) is never refused: it creates nothing.
            async fn check_active_jobs(tx: &mut $conn, params: &JobCreate, max: u32) -> Result<()> {
                let project = params.project_id.to_string();
                sqlx::query("UPDATE projects SET name = name WHERE id = $1")
                    .bind(&project)
                    .execute(&mut *tx)
                    .await?;
                if let Some(key) = &params.idempotency_key {
                    let existing: Option<(String,)> = sqlx::query_as(
                        "SELECT id FROM jobs WHERE project_id = $1 AND idempotency_key = $2",
                    )
                    .bind(&project)
                    .bind(key)
                    .fetch_optional(&mut *tx)
                    .await?;
                    if existing.is_some() {
                        return Ok(());
                    }
                }
                let (active,): (i64,) = sqlx::query_as(
                    "SELECT CAST(COUNT(*) AS BIGINT) FROM jobs \
                     WHERE project_id = $1 AND state IN ('queued', 'running')",
                )
                .bind(&project)
                .fetch_one(&mut *tx)
                .await?;
                if active >= i64::from(max) {
                    return Err(StoreError::OverLimit {
                        kind: LimitKind::ActiveJobs,
                        limit: u64::from(max),
                        detail: format!(
                            "the project has {active} jobs queued or running, its maximum is \
                             {max}: wait for some to finish"
                        ),
                    });
                }
                Ok(())
            }

            pub(crate) async fn sql_job_create(&self, params: JobCreate) -> Result<JobCreated> {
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
                if let Some(max) = params.max_active_in_project {
                    Self::check_active_jobs(&mut tx, &params, max).await?;
                }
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
                        Self::insert_inputs(&mut tx, &id, &params.kind, &params.params).await?;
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

            pub(crate) async fn sql_job_get(&self, id: JobId, project_id: Option<ProjectId>) -> Result<Job> {
                let mut conn = self.pool.acquire().await?;
                Self::load_job(&mut conn, &id.to_string(), opt_id(project_id)).await
            }

            pub(crate) async fn sql_job_list(&self, params: JobList) -> Result<Page<Job, JobId>> {
                let limit = clamp_limit(params.limit);
                let mut conn = self.pool.acquire().await?;
                let sql = format!(
                    "SELECT * FROM jobs WHERE project_id = $1 \
                       AND ($2 IS NULL OR state = $2) AND ($3 IS NULL OR kind = $3) \
                       AND ($4 IS NULL OR parent_id = $4) AND ($5 IS NULL OR id < $5) \
                       AND ($7 IS NULL OR {}) \
                       AND ($8 IS NULL OR created_at >= $8) AND ($9 IS NULL OR created_at < $9) \
                     ORDER BY id DESC LIMIT $6",
                    Self::PARAMS_CAPTURES_HOLD_7
                );
                // The one dynamic part is the backend's own constant.
                let rows: Vec<JobRow> = sqlx::query_as(sqlx::AssertSqlSafe(sql))
                    .bind(params.project_id.to_string())
                    .bind(params.state.map(|s| s.as_str()))
                    .bind(&params.kind)
                    .bind(opt_id(params.parent_id))
                    .bind(opt_id(params.before))
                    .bind(limit + 1)
                    .bind(params.capture.map(|c| c.to_string()))
                    .bind(params.created_after.map(to_ms))
                    .bind(params.created_before.map(to_ms))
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

            pub(crate) async fn sql_job_cancel(&self, params: JobCancel) -> Result<Job> {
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

            pub(crate) async fn sql_job_retry(&self, params: JobRetry) -> Result<Job> {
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
                       cancel_requested = FALSE, scheduled_at = $4, finished_at = NULL, swept_at = NULL, \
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
                       cancel_requested = FALSE, scheduled_at = $3, finished_at = NULL, swept_at = NULL, \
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

            pub(crate) async fn sql_job_log_read(&self, id: JobId, offset: i64, limit: u32) -> Result<LogChunk> {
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

            pub(crate) async fn sql_job_events(&self, id: JobId, after_seq: i64, limit: u32) -> Result<Vec<JobEvent>> {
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

            pub(crate) async fn sql_queue_stats(&self) -> Result<QueueStats> {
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

pub(crate) use impl_jobs;
