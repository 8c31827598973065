//! Captures: their files, validation, and the archive unpacking lease. The SQL of both
//! backends, written once: `impl_captures!` adds these methods to a backend type (see
//! `common.rs` for what the type provides), and `impl_store!` answers the `Store` trait with
//! them.

/// Files per INSERT statement (4 parameters each; well under both databases' limits).
pub(crate) const FILE_BATCH: usize = 200;

macro_rules! impl_captures {
    ($ty:ty, $conn:ty) => {
        impl $ty {
            /// Marks an open capture as changed at `now`; a capture that is no longer open takes
            /// no more files (a conflict, the caller's transaction then rolls back on drop).
            async fn touch_open_capture(conn: &mut $conn, id: &str, now: i64) -> Result<()> {
                let done = sqlx::query(
                    "UPDATE captures SET updated_at = $2 WHERE id = $1 AND state = 'open'",
                )
                .bind(id)
                .bind(now)
                .execute(&mut *conn)
                .await?;
                if done.rows_affected() == 0 {
                    let c = Self::load_capture(conn, id, None).await?;
                    return Err(StoreError::Conflict(format!(
                        "capture {} is {} and takes no more files",
                        c.id,
                        c.state.as_str()
                    )));
                }
                Ok(())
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

            pub(crate) async fn sql_capture_create(&self, params: CaptureCreate) -> Result<Capture> {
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

            pub(crate) async fn sql_capture_get(
                &self,
                id: CaptureId,
                project_id: Option<ProjectId>,
            ) -> Result<Capture> {
                let mut conn = self.pool.acquire().await?;
                Self::load_capture(&mut conn, &id.to_string(), opt_id(project_id)).await
            }

            pub(crate) async fn sql_capture_list(&self, params: CaptureList) -> Result<Page<Capture, CaptureId>> {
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

            pub(crate) async fn sql_capture_file_add(&self, params: CaptureFileAdd) -> Result<Capture> {
                check_name("file path", &params.path, 1000)?;
                let id = params.capture_id.to_string();
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                Self::touch_open_capture(&mut tx, &id, now).await?;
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

            /// Inserts files in batches of `FILE_BATCH` rows per statement (replacing by
            /// path), inside the caller's transaction.
            async fn insert_files(
                tx: &mut $conn,
                capture_id: &str,
                files: &[CaptureFileNew],
            ) -> Result<()> {
                for file in files {
                    check_name("file path", &file.path, 1000)?;
                    signed("file size", file.size)?;
                }
                for batch in files.chunks($crate::sql::captures::FILE_BATCH) {
                    let mut sql = String::from(
                        "INSERT INTO capture_files (capture_id, path, object_key, size, sha256, problems) VALUES ",
                    );
                    for i in 0..batch.len() {
                        if i > 0 {
                            sql.push_str(", ");
                        }
                        let b = i * 4 + 2;
                        sql.push_str(&format!("($1, ${b}, ${}, ${}, ${}, '[]')", b + 1, b + 2, b + 3));
                    }
                    sql.push_str(
                        " ON CONFLICT (capture_id, path) DO UPDATE SET object_key = excluded.object_key, \
                           size = excluded.size, sha256 = excluded.sha256, problems = '[]'",
                    );
                    // Built from placeholders only: no input reaches the text.
                    let mut query = sqlx::query(sqlx::AssertSqlSafe(sql)).bind(capture_id);
                    for file in batch {
                        query = query
                            .bind(&file.path)
                            .bind(&file.object_key)
                            .bind(signed("file size", file.size)?)
                            .bind(&file.sha256);
                    }
                    query.execute(&mut *tx).await?;
                }
                Ok(())
            }

            pub(crate) async fn sql_capture_create_with_files(
                &self,
                params: CaptureCreateWithFiles,
            ) -> Result<Capture> {
                check_name("capture name", &params.name, 200)?;
                check_name("capture kind", &params.kind, 50)?;
                check_name("job kind", &params.validate.kind, 50)?;
                if params.validate.project_id != params.project_id {
                    return Err(StoreError::Invalid(
                        "a capture's validation job belongs to its project".into(),
                    ));
                }
                let mut paths = std::collections::BTreeSet::new();
                for file in &params.files {
                    if !paths.insert(file.path.as_str()) {
                        return Err(StoreError::Invalid(format!("file {} named twice", file.path)));
                    }
                }
                let id = params.capture_id.to_string();
                let project = params.project_id.to_string();
                let job_id = JobId::new().to_string();
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let res = sqlx::query(
                    "INSERT INTO captures (id, project_id, name, kind, state, problems, \
                       created_at, updated_at, validate_job_id) \
                     VALUES ($1, $2, $3, $4, 'open', '[]', $5, $5, $6)",
                )
                .bind(&id)
                .bind(&project)
                .bind(&params.name)
                .bind(&params.kind)
                .bind(now)
                .bind(&job_id)
                .execute(&mut *tx)
                .await;
                match res {
                    Ok(_) => {}
                    Err(sqlx::Error::Database(d)) if d.is_foreign_key_violation() => {
                        return Err(StoreError::not_found(format!("project {project}")));
                    }
                    Err(e) if is_unique_violation(&e) => {
                        return Err(StoreError::Conflict(format!("capture {id} exists")));
                    }
                    Err(e) => return Err(e.into()),
                }
                Self::insert_files(&mut tx, &id, &params.files).await?;
                let job = &params.validate;
                sqlx::query(
                    "INSERT INTO jobs (id, project_id, kind, params, state, priority, attempt, \
                       max_attempts, idempotency_key, parent_id, cancel_requested, progress, \
                       created_at, scheduled_at, updated_at, version, log_lines) \
                     VALUES ($1, $2, $3, $4, 'queued', $5, 0, $6, $7, NULL, FALSE, 0, $8, $8, $8, 1, 0)",
                )
                .bind(&job_id)
                .bind(&project)
                .bind(&job.kind)
                .bind(to_json(&job.params))
                .bind(job.priority)
                .bind(job.max_attempts.max(1))
                .bind(&job.idempotency_key)
                .bind(now)
                .execute(&mut *tx)
                .await?;
                Self::insert_inputs(&mut tx, &job_id, &job.kind, &job.params).await?;
                Self::insert_event(&mut tx, &job_id, now, "created", json!({"kind": job.kind})).await?;
                let capture = Self::load_capture(&mut tx, &id, None).await?;
                tx.commit().await?;
                self.publish(vec![Notice::JobQueued { kind: job.kind.clone() }]).await;
                Ok(capture)
            }

            pub(crate) async fn sql_capture_files_add(
                &self,
                capture_id: CaptureId,
                files: Vec<CaptureFileNew>,
            ) -> Result<()> {
                let id = capture_id.to_string();
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                Self::touch_open_capture(&mut tx, &id, now).await?;
                Self::insert_files(&mut tx, &id, &files).await?;
                tx.commit().await?;
                Ok(())
            }

            pub(crate) async fn sql_capture_validation_set(&self, params: CaptureValidation) -> Result<Capture> {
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

            pub(crate) async fn sql_capture_unpack_claim(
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

            pub(crate) async fn sql_capture_unpack_renew(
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

            pub(crate) async fn sql_capture_ready(&self, params: CaptureReady) -> Result<Capture> {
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
        }
    };
}

pub(crate) use impl_captures;
