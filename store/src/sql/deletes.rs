//! The object deletes still to do (`object_deletes`): written in the transaction that forgets
//! a record (a capture, a job, an upload), removed once the objects are gone, retried by the
//! maintenance with a growing delay while they fail. The SQL of both backends, written once
//! (`impl_deletes!`, see `common.rs`).

macro_rules! impl_deletes {
    ($ty:ty, $conn:ty) => {
        impl $ty {
            /// Records deletes to do, due after [`DELETE_GRACE`] (the caller tries at once).
            async fn schedule_deletes(
                conn: &mut $conn,
                targets: &[DeleteTarget],
                now: i64,
            ) -> Result<()> {
                let due = now + duration_ms(DELETE_GRACE);
                for target in targets {
                    let (kind, key, upload_id) = target.columns();
                    sqlx::query(
                        "INSERT INTO object_deletes (kind, object_key, multipart_id, attempts, \
                           created_at, next_at) VALUES ($1, $2, $3, 0, $4, $5) \
                         ON CONFLICT DO NOTHING",
                    )
                    .bind(kind)
                    .bind(key)
                    .bind(upload_id)
                    .bind(now)
                    .bind(due)
                    .execute(&mut *conn)
                    .await?;
                }
                Ok(())
            }

            fn pending_of(
                rows: Vec<(String, String, String, i32, Option<String>, i64)>,
            ) -> Result<Vec<PendingDelete>> {
                rows.into_iter()
                    .map(|(kind, key, upload_id, attempts, last_error, created_at)| {
                        Ok(PendingDelete {
                            target: DeleteTarget::from_columns(&kind, key, upload_id).ok_or_else(
                                || StoreError::Corrupt(format!("object delete of kind {kind:?}")),
                            )?,
                            attempts,
                            last_error,
                            created_at: $crate::clock::from_ms(created_at),
                        })
                    })
                    .collect()
            }

            pub(crate) async fn sql_object_deletes_due(&self, limit: u32) -> Result<Vec<PendingDelete>> {
                let now = self.now_ms();
                let mut tx: Tx = self.begin_write().await?;
                let rows: Vec<(String, String, String, i32, Option<String>, i64)> = sqlx::query_as(
                    "SELECT kind, object_key, multipart_id, attempts, last_error, created_at \
                     FROM object_deletes WHERE next_at <= $1 ORDER BY next_at LIMIT $2",
                )
                .bind(now)
                .bind(clamp_limit(limit))
                .fetch_all(&mut *tx)
                .await?;
                // Taken: another maintenance pass leaves them alone until this one is overdue.
                for (kind, key, upload_id, attempts, _, _) in &rows {
                    sqlx::query(
                        "UPDATE object_deletes SET next_at = $4 \
                         WHERE kind = $1 AND object_key = $2 AND multipart_id = $3",
                    )
                    .bind(kind)
                    .bind(key)
                    .bind(upload_id)
                    .bind(now + duration_ms(delete_retry_after(*attempts)))
                    .execute(&mut *tx)
                    .await?;
                }
                tx.commit().await?;
                Self::pending_of(rows)
            }

            pub(crate) async fn sql_object_deletes_pending(&self, limit: u32) -> Result<Vec<PendingDelete>> {
                let rows: Vec<(String, String, String, i32, Option<String>, i64)> = sqlx::query_as(
                    "SELECT kind, object_key, multipart_id, attempts, last_error, created_at \
                     FROM object_deletes ORDER BY created_at, kind, object_key LIMIT $1",
                )
                .bind(clamp_limit(limit))
                .fetch_all(&self.pool)
                .await?;
                Self::pending_of(rows)
            }

            pub(crate) async fn sql_object_deletes_done(&self, targets: &[DeleteTarget]) -> Result<()> {
                if targets.is_empty() {
                    return Ok(());
                }
                let mut tx: Tx = self.begin_write().await?;
                for target in targets {
                    let (kind, key, upload_id) = target.columns();
                    sqlx::query(
                        "DELETE FROM object_deletes \
                         WHERE kind = $1 AND object_key = $2 AND multipart_id = $3",
                    )
                    .bind(kind)
                    .bind(key)
                    .bind(upload_id)
                    .execute(&mut *tx)
                    .await?;
                }
                tx.commit().await?;
                Ok(())
            }

            pub(crate) async fn sql_object_delete_failed(
                &self,
                target: &DeleteTarget,
                error: &str,
            ) -> Result<()> {
                let now = self.now_ms();
                let (kind, key, upload_id) = target.columns();
                let mut tx: Tx = self.begin_write().await?;
                let attempts: Option<(i32,)> = sqlx::query_as(
                    "SELECT attempts FROM object_deletes \
                     WHERE kind = $1 AND object_key = $2 AND multipart_id = $3",
                )
                .bind(kind)
                .bind(key)
                .bind(upload_id)
                .fetch_optional(&mut *tx)
                .await?;
                let attempts = attempts.map_or(0, |(a,)| a) + 1;
                sqlx::query(
                    "INSERT INTO object_deletes (kind, object_key, multipart_id, attempts, \
                       last_error, created_at, next_at) VALUES ($1, $2, $3, $4, $5, $6, $7) \
                     ON CONFLICT (kind, object_key, multipart_id) DO UPDATE SET \
                       attempts = excluded.attempts, last_error = excluded.last_error, \
                       next_at = excluded.next_at",
                )
                .bind(kind)
                .bind(key)
                .bind(upload_id)
                .bind(attempts)
                .bind(cut_line(error))
                .bind(now)
                .bind(now + duration_ms(delete_retry_after(attempts)))
                .execute(&mut *tx)
                .await?;
                tx.commit().await?;
                Ok(())
            }
        }
    };
}

pub(crate) use impl_deletes;
