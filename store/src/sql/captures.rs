//! Captures: their files, validation, and the archive unpacking lease. The SQL of both
//! backends, written once: `impl_captures!` adds these methods to a backend type (see
//! `common.rs` for what the type provides), and `impl_store!` answers the `Store` trait with
//! them.

macro_rules! impl_captures {
    ($ty:ty, $conn:ty) => {
        impl $ty {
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
