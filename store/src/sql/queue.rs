//! The worker's side of the queue: claim, heartbeat, progress, checkpoints, the ends of an
//! attempt, parking, and the rescue of expired leases. Every write is fenced by the attempt.
//! The SQL of both backends, written once: `impl_queue!` adds these methods to a backend type
//! (see `common.rs` for what the type provides), and `impl_store!` answers the `Store` trait
//! with them.

macro_rules! impl_queue {
    ($ty:ty, $conn:ty) => {
        impl $ty {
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
                    reason: None,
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

            pub(crate) async fn sql_job_claim(&self, params: JobClaim) -> Result<Option<Job>> {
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

            pub(crate) async fn sql_job_heartbeat(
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

            pub(crate) async fn sql_job_progress(&self, params: JobProgress) -> Result<()> {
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

            pub(crate) async fn sql_job_checkpoint_stage(&self, params: JobCheckpoint) -> Result<()> {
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

            pub(crate) async fn sql_job_complete(&self, attempt: Attempt, result: serde_json::Value) -> Result<Job> {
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

            pub(crate) async fn sql_job_fail(&self, params: JobFail) -> Result<Job> {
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

            pub(crate) async fn sql_job_cancel_confirm(&self, attempt: Attempt) -> Result<Job> {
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

            pub(crate) async fn sql_job_wait(&self, params: JobWait) -> Result<Job> {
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

            pub(crate) async fn sql_job_log_append(&self, attempt: Attempt, lines: &[String]) -> Result<()> {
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

            pub(crate) async fn sql_job_rescue_expired(&self, params: JobRescue) -> Result<RescueCounts> {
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
        }
    };
}

pub(crate) use impl_queue;
