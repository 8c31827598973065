//! Deleting and retention: a capture or a job deleted with what belongs to it (refused while a
//! job that has not finished uses it), finished jobs' per-attempt objects swept, completed
//! uploads no capture uses expired, and old finished jobs listed for deletion. The database
//! forgets first, in one transaction that also records the objects to delete
//! (`object_deletes`), and answers them; the caller deletes them (an object left by a failed
//! delete is unreachable, never half-visible, and its row makes the maintenance retry it).
//! A sweep's leftovers are not recorded: they stay under the job's prefix, which goes with
//! the job. The SQL of both
//! backends, written once: `impl_retention!` adds these methods to a backend type (see
//! `common.rs`), and `impl_store!` answers the `Store` trait with them.

macro_rules! impl_retention {
    ($ty:ty, $conn:ty) => {
        impl $ty {
            /// Ids of the project's jobs not finished yet that read `id` (a capture or a job,
            /// as `input_kind` says) by their `job_inputs` rows.
            async fn unfinished_users(
                conn: &mut $conn,
                project_id: &str,
                input_kind: &str,
                id: &str,
            ) -> Result<Vec<String>> {
                let rows: Vec<(String,)> = sqlx::query_as(
                    "SELECT j.id FROM job_inputs i JOIN jobs j ON j.id = i.job_id \
                     WHERE i.input_id = $1 AND i.input_kind = $2 AND j.project_id = $3 \
                       AND j.state IN ('queued', 'running') AND j.id <> $1 \
                     ORDER BY j.id LIMIT 10",
                )
                .bind(id)
                .bind(input_kind)
                .bind(project_id)
                .fetch_all(&mut *conn)
                .await?;
                Ok(rows.into_iter().map(|(id,)| id).collect())
            }

            /// Deletes finished jobs (rows, stages, logs, events, artifacts) and schedules their
            /// objects' deletion; the caller has checked they may go.
            async fn delete_job_rows(conn: &mut $conn, ids: &[String], now: i64) -> Result<()> {
                for id in ids {
                    Self::schedule_deletes(conn, &crate::purge::job_targets(JobId(parse_id(id)?)), now)
                        .await?;
                    sqlx::query("UPDATE captures SET validate_job_id = NULL WHERE validate_job_id = $1")
                        .bind(id)
                        .execute(&mut *conn)
                        .await?;
                    sqlx::query("UPDATE jobs SET parent_id = NULL WHERE parent_id = $1")
                        .bind(id)
                        .execute(&mut *conn)
                        .await?;
                    sqlx::query("DELETE FROM jobs WHERE id = $1")
                        .bind(id)
                        .execute(&mut *conn)
                        .await?;
                }
                Ok(())
            }

            /// The job and its descendants, if every one has finished and no unfinished job
            /// (nor an unfinished parent) uses them; Conflict otherwise.
            async fn deletable_jobs(
                conn: &mut $conn,
                id: &str,
                project_id: Option<String>,
            ) -> Result<Vec<String>> {
                let job = Self::load_job(conn, id, project_id).await?;
                if !job.state.is_terminal() {
                    return Err(StoreError::Conflict(format!(
                        "job {id} is {}: cancel it and wait for it to end before deleting it",
                        job.state
                    )));
                }
                if let Some(parent) = job.parent_id {
                    let parent = Self::load_job(conn, &parent.to_string(), None).await?;
                    if !parent.state.is_terminal() {
                        return Err(StoreError::Conflict(format!(
                            "job {id} belongs to job {}, which is {}",
                            parent.id, parent.state
                        )));
                    }
                }
                let project = job.project_id.to_string();
                let mut all = vec![id.to_string()];
                let mut next = 0;
                while next < all.len() {
                    let current = all[next].clone();
                    next += 1;
                    let children: Vec<(String, String)> =
                        sqlx::query_as("SELECT id, state FROM jobs WHERE parent_id = $1")
                            .bind(&current)
                            .fetch_all(&mut *conn)
                            .await?;
                    for (child, state) in children {
                        if state == "queued" || state == "running" {
                            return Err(StoreError::Conflict(format!(
                                "job {id}'s child job {child} is {state}"
                            )));
                        }
                        all.push(child);
                    }
                }
                for j in &all {
                    let users = Self::unfinished_users(conn, &project, "job", j).await?;
                    if !users.is_empty() {
                        return Err(StoreError::Conflict(format!(
                            "job {j} is an input of jobs that have not finished: {}",
                            users.join(", ")
                        )));
                    }
                }
                Ok(all)
            }

            pub(crate) async fn sql_job_delete(
                &self,
                id: JobId,
                project_id: Option<ProjectId>,
            ) -> Result<Vec<JobId>> {
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let ids = Self::deletable_jobs(&mut tx, &id.to_string(), opt_id(project_id)).await?;
                Self::delete_job_rows(&mut tx, &ids, now).await?;
                tx.commit().await?;
                ids.iter().map(|i| parse_id(i).map(JobId)).collect()
            }

            pub(crate) async fn sql_capture_delete(
                &self,
                id: CaptureId,
                project_id: Option<ProjectId>,
            ) -> Result<CaptureDeleted> {
                let sid = id.to_string();
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let capture = Self::load_capture(&mut tx, &sid, opt_id(project_id)).await?;
                if capture.state == CaptureState::Unpacking {
                    return Err(StoreError::Conflict(format!(
                        "capture {id} is being unpacked: delete it once it is open"
                    )));
                }
                let project = capture.project_id.to_string();
                let users: Vec<String> = Self::unfinished_users(&mut tx, &project, "capture", &sid)
                    .await?
                    .into_iter()
                    .filter(|j| capture.validate_job.is_none_or(|v| v.to_string() != *j))
                    .collect();
                if !users.is_empty() {
                    return Err(StoreError::Conflict(format!(
                        "capture {id} is an input of jobs that have not finished: {}",
                        users.join(", ")
                    )));
                }
                // Its own validation goes with it (cancelled if it has not run yet).
                let mut jobs = Vec::new();
                if let Some(validate) = capture.validate_job {
                    let v = validate.to_string();
                    match Self::load_job(&mut tx, &v, None).await {
                        Ok(job) if job.state == JobState::Running => {
                            return Err(StoreError::Conflict(format!(
                                "capture {id} is being validated (job {validate})"
                            )));
                        }
                        Ok(_) => jobs.push(v),
                        Err(StoreError::NotFound { .. }) => {}
                        Err(e) => return Err(e),
                    }
                }
                // Its uploads: those made for it, its archive, and those its files were
                // made of; an object another capture's file also uses stays.
                let upload_ids: Vec<(String,)> = sqlx::query_as(
                    "SELECT u.id FROM uploads u WHERE (u.capture_id = $1 OR u.id = $2 \
                       OR u.object_key IN (SELECT object_key FROM capture_files WHERE capture_id = $1)) \
                       AND NOT EXISTS (SELECT 1 FROM capture_files f \
                         WHERE f.object_key = u.object_key AND f.capture_id <> $1)",
                )
                .bind(&sid)
                .bind(opt_id(capture.archive_upload))
                .fetch_all(&mut *tx)
                .await?;
                let shared: Vec<(String,)> = sqlx::query_as(
                    "SELECT DISTINCT f.object_key FROM capture_files f \
                     JOIN capture_files g ON g.object_key = f.object_key AND g.capture_id <> f.capture_id \
                     WHERE f.capture_id = $1",
                )
                .bind(&sid)
                .fetch_all(&mut *tx)
                .await?;
                let uploads = Self::take_uploads(&mut tx, &upload_ids, now).await?;
                Self::delete_job_rows(&mut tx, &jobs, now).await?;
                sqlx::query("DELETE FROM captures WHERE id = $1")
                    .bind(&sid)
                    .execute(&mut *tx)
                    .await?;
                let mut object_keys: Vec<String> = capture
                    .files
                    .iter()
                    .map(|f| f.object_key.clone())
                    .filter(|k| !shared.iter().any(|(s,)| s == k))
                    .collect();
                object_keys.sort();
                object_keys.dedup();
                let files: Vec<DeleteTarget> =
                    object_keys.iter().cloned().map(DeleteTarget::Object).collect();
                Self::schedule_deletes(&mut tx, &files, now).await?;
                tx.commit().await?;
                Ok(CaptureDeleted {
                    capture_id: id,
                    object_keys,
                    uploads,
                    jobs: jobs.iter().map(|j| parse_id(j).map(JobId)).collect::<Result<_>>()?,
                })
            }

            pub(crate) async fn sql_job_sweep_finished(
                &self,
                finished_before: Timestamp,
                limit: u32,
            ) -> Result<Vec<SweptJob>> {
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let ids: Vec<(String,)> = sqlx::query_as(
                    "SELECT id FROM jobs WHERE state IN ('succeeded', 'failed', 'cancelled') \
                       AND finished_at < $1 AND swept_at IS NULL ORDER BY finished_at LIMIT $2",
                )
                .bind(to_ms(finished_before))
                .bind(clamp_limit(limit))
                .fetch_all(&mut *tx)
                .await?;
                let mut swept = Vec::with_capacity(ids.len());
                for (id,) in ids {
                    // Checkpoints go: a retry starts over instead of reading a deleted one.
                    sqlx::query("UPDATE job_stages SET checkpoint_key = NULL WHERE job_id = $1")
                        .bind(&id)
                        .execute(&mut *tx)
                        .await?;
                    sqlx::query("UPDATE jobs SET swept_at = $2 WHERE id = $1")
                        .bind(&id)
                        .bind(now)
                        .execute(&mut *tx)
                        .await?;
                    let keep: Vec<(String,)> =
                        sqlx::query_as("SELECT object_key FROM artifacts WHERE job_id = $1")
                            .bind(&id)
                            .fetch_all(&mut *tx)
                            .await?;
                    swept.push(SweptJob {
                        job_id: JobId(parse_id(&id)?),
                        keep: keep.into_iter().map(|(k,)| k).collect(),
                    });
                }
                tx.commit().await?;
                Ok(swept)
            }

            pub(crate) async fn sql_job_list_finished_before(
                &self,
                finished_before: Timestamp,
                limit: u32,
            ) -> Result<Vec<JobId>> {
                let ids: Vec<(String,)> = sqlx::query_as(
                    "SELECT id FROM jobs WHERE state IN ('succeeded', 'failed', 'cancelled') \
                       AND finished_at < $1 AND parent_id IS NULL ORDER BY finished_at LIMIT $2",
                )
                .bind(to_ms(finished_before))
                .bind(clamp_limit(limit))
                .fetch_all(&self.pool)
                .await?;
                ids.iter().map(|(i,)| parse_id(i).map(JobId)).collect()
            }

            pub(crate) async fn sql_upload_expire_completed(
                &self,
                completed_before: Timestamp,
                limit: u32,
            ) -> Result<Vec<Upload>> {
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let ids: Vec<(String,)> = sqlx::query_as(
                    "SELECT u.id FROM uploads u WHERE u.state = 'completed' \
                       AND u.updated_at < $1 AND u.capture_id IS NULL \
                       AND NOT EXISTS (SELECT 1 FROM capture_files f WHERE f.object_key = u.object_key) \
                       AND NOT EXISTS (SELECT 1 FROM captures c WHERE c.archive_upload_id = u.id) \
                     ORDER BY u.updated_at LIMIT $2",
                )
                .bind(to_ms(completed_before))
                .bind(clamp_limit(limit))
                .fetch_all(&mut *tx)
                .await?;
                let expired = Self::take_uploads(&mut tx, &ids, now).await?;
                tx.commit().await?;
                Ok(expired)
            }
        }
    };
}

pub(crate) use impl_retention;
