//! A job's artifacts: recorded by its live attempt, listed and read by its users. The SQL of
//! both backends, written once: `impl_artifacts!` adds these methods to a backend type (see
//! `common.rs` for what the type provides), and `impl_store!` answers the `Store` trait with
//! them.

macro_rules! impl_artifacts {
    ($ty:ty, $conn:ty) => {
        impl $ty {
            pub(crate) async fn sql_artifact_put(&self, params: ArtifactPut) -> Result<Artifact> {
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

            pub(crate) async fn sql_artifact_list(&self, job_id: JobId) -> Result<Vec<Artifact>> {
                let rows: Vec<ArtifactRow> =
                    sqlx::query_as("SELECT * FROM artifacts WHERE job_id = $1 ORDER BY name")
                        .bind(job_id.to_string())
                        .fetch_all(&self.pool)
                        .await?;
                rows.into_iter().map(ArtifactRow::into_artifact).collect()
            }

            pub(crate) async fn sql_artifact_get(&self, job_id: JobId, name: &str) -> Result<Artifact> {
                let row: Option<ArtifactRow> =
                    sqlx::query_as("SELECT * FROM artifacts WHERE job_id = $1 AND name = $2")
                        .bind(job_id.to_string())
                        .bind(name)
                        .fetch_optional(&self.pool)
                        .await?;
                row.ok_or_else(|| StoreError::not_found(format!("artifact {name:?} of job {job_id}")))?
                    .into_artifact()
            }
        }
    };
}

pub(crate) use impl_artifacts;
