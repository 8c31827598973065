//! Resumable uploads: creation, progress by compare-and-set on the offset, completion, expiry.
//! The SQL of both backends, written once: `impl_uploads!` adds these methods to a backend type
//! (see `common.rs` for what the type provides), and `impl_store!` answers the `Store` trait
//! with them.

macro_rules! impl_uploads {
    ($ty:ty, $conn:ty) => {
        impl $ty {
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

            /// Deletes the uploads `ids`, returning each as it
            /// was, so that the caller can remove its objects once the transaction commits.
            async fn take_uploads(conn: &mut $conn, ids: &[(String,)], now: i64) -> Result<Vec<Upload>> {
                let mut taken = Vec::with_capacity(ids.len());
                for (id,) in ids {
                    let upload = Self::load_upload(&mut *conn, id, None).await?;
                    Self::schedule_deletes(conn, &crate::purge::upload_targets(&upload), now).await?;
                    taken.push(upload);
                    sqlx::query("DELETE FROM uploads WHERE id = $1")
                        .bind(id)
                        .execute(&mut *conn)
                        .await?;
                }
                Ok(taken)
            }

            pub(crate) async fn sql_upload_create(&self, params: UploadCreate) -> Result<Upload> {
                self.sql_upload_create_within(params, UploadBudget::default()).await
            }

            /// Checks the budget inside the creating transaction: the project's row is
            /// written first, which serialises uploads created at once in one project on
            /// PostgreSQL, and the disk's reservations take one lock for the whole database
            /// (every project's uploads share the disk); SQLite has one writer anyway.
            async fn check_budget(
                tx: &mut $conn,
                params: &UploadCreate,
                budget: &UploadBudget,
            ) -> Result<()> {
                let length = signed("upload length", params.length)?;
                if let Some(quota) = budget.project_quota_bytes {
                    sqlx::query("UPDATE projects SET name = name WHERE id = $1")
                        .bind(params.project_id.to_string())
                        .execute(&mut *tx)
                        .await?;
                    let (used,): (i64,) = sqlx::query_as(
                        "SELECT CAST(COALESCE(SUM(length), 0) AS BIGINT) FROM uploads \
                         WHERE project_id = $1",
                    )
                    .bind(params.project_id.to_string())
                    .fetch_one(&mut *tx)
                    .await?;
                    let used = used.max(0) as u64;
                    if used.saturating_add(params.length) > quota {
                        return Err(StoreError::OverLimit {
                            kind: LimitKind::ProjectQuota,
                            limit: quota,
                            detail: format!(
                                "the project's uploads hold {used} bytes of its {quota}-byte quota: \
                                 {} more do not fit",
                                params.length
                            ),
                        });
                    }
                }
                if let Some(free) = budget.disk_free_bytes {
                    Self::lock_disk_budget(&mut *tx).await?;
                    let per_byte = budget.disk_bytes_per_byte.max(1) as i64;
                    let (lengths, offsets): (i64, i64) = sqlx::query_as(
                        "SELECT CAST(COALESCE(SUM(length), 0) AS BIGINT), \
                           CAST(COALESCE(SUM(upload_offset), 0) AS BIGINT) \
                         FROM uploads WHERE state = 'active'",
                    )
                    .fetch_one(&mut *tx)
                    .await?;
                    // What active uploads still need: their peak less what is on disk already.
                    let reserved = lengths.saturating_mul(per_byte).saturating_sub(offsets).max(0) as u64;
                    let needed = (length.saturating_mul(per_byte)) as u64;
                    if reserved.saturating_add(needed) > free {
                        return Err(StoreError::OverLimit {
                            kind: LimitKind::DiskSpace,
                            limit: free,
                            detail: format!(
                                "the server has {free} bytes free for uploads and {reserved} are \
                                 reserved by uploads under way: a {}-byte upload needs {needed}",
                                params.length
                            ),
                        });
                    }
                }
                Ok(())
            }

            pub(crate) async fn sql_upload_create_within(
                &self,
                params: UploadCreate,
                budget: UploadBudget,
            ) -> Result<Upload> {
                let id = UploadId::new().to_string();
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                Self::check_budget(&mut tx, &params, &budget).await?;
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

            pub(crate) async fn sql_upload_get(&self, id: UploadId, project_id: Option<ProjectId>) -> Result<Upload> {
                let mut conn = self.pool.acquire().await?;
                Self::load_upload(&mut conn, &id.to_string(), opt_id(project_id)).await
            }

            pub(crate) async fn sql_upload_append_progress(&self, params: UploadAppend) -> Result<Upload> {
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

            pub(crate) async fn sql_upload_complete(&self, params: UploadComplete) -> Result<Upload> {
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

            pub(crate) async fn sql_upload_delete(&self, id: UploadId, project_id: Option<ProjectId>) -> Result<()> {
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let owned: Option<(String,)> = sqlx::query_as(
                    "SELECT id FROM uploads WHERE id = $1 AND ($2 IS NULL OR project_id = $2)",
                )
                .bind(id.to_string())
                .bind(opt_id(project_id))
                .fetch_optional(&mut *tx)
                .await?;
                let Some(owned) = owned else {
                    return Err(StoreError::not_found(format!("upload {id}")));
                };
                Self::take_uploads(&mut tx, &[owned], now).await?;
                tx.commit().await?;
                Ok(())
            }

            pub(crate) async fn sql_upload_expire_stale(&self, limit: u32) -> Result<Vec<Upload>> {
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
                let expired = Self::take_uploads(&mut tx, &ids, now).await?;
                tx.commit().await?;
                Ok(expired)
            }
        }
    };
}

pub(crate) use impl_uploads;
