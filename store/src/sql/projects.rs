//! Projects and their API tokens (stored as SHA-256 hashes of the secrets). The SQL of both
//! backends, written once: `impl_projects!` adds these methods to a backend type (see
//! `common.rs` for what the type provides), and `impl_store!` answers the `Store` trait with
//! them.

/// How stale a token's `last_used_at` may be (one write per token per minute at most).
pub(crate) const LAST_USED_RESOLUTION_MS: i64 = 60_000;

macro_rules! impl_projects {
    ($ty:ty, $conn:ty) => {
        impl $ty {
            pub(crate) async fn sql_project_create(&self, name: &str) -> Result<Project> {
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

            pub(crate) async fn sql_project_get(&self, id: ProjectId) -> Result<Project> {
                let row: Option<ProjectRow> =
                    sqlx::query_as("SELECT * FROM projects WHERE id = $1")
                        .bind(id.to_string())
                        .fetch_optional(&self.pool)
                        .await?;
                row.ok_or_else(|| StoreError::not_found(format!("project {id}")))?
                    .into_project()
            }

            pub(crate) async fn sql_project_get_by_name(&self, name: &str) -> Result<Project> {
                let row: Option<ProjectRow> =
                    sqlx::query_as("SELECT * FROM projects WHERE name = $1")
                        .bind(name)
                        .fetch_optional(&self.pool)
                        .await?;
                row.ok_or_else(|| StoreError::not_found(format!("project {name:?}")))?
                    .into_project()
            }

            pub(crate) async fn sql_token_create(&self, params: TokenCreate) -> Result<NewToken> {
                if params.label.len() > 200 {
                    return Err(StoreError::Invalid(
                        "token label over 200 characters".into(),
                    ));
                }
                let secret = token_secret();
                let row: std::result::Result<TokenRow, sqlx::Error> = sqlx::query_as(
                    "INSERT INTO tokens (id, project_id, role, label, hash, created_at, expires_at) \
                     VALUES ($1, $2, $3, $4, $5, $6, $7) RETURNING *",
                )
                .bind(TokenId::new().to_string())
                .bind(params.project_id.to_string())
                .bind(params.role.as_str())
                .bind(&params.label)
                .bind(token_hash(&secret))
                .bind(self.now_ms())
                .bind(params.expires_at.map(to_ms))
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

            pub(crate) async fn sql_token_authenticate(&self, secret: &str) -> Result<Principal> {
                let now = self.now_ms();
                let row: Option<PrincipalRow> = sqlx::query_as(
                    "SELECT t.id, t.project_id, p.name AS project_name, t.role \
                     FROM tokens t JOIN projects p ON p.id = t.project_id \
                     WHERE t.hash = $1 AND t.revoked_at IS NULL \
                       AND (t.expires_at IS NULL OR t.expires_at > $2)",
                )
                .bind(token_hash(secret))
                .bind(now)
                .fetch_optional(&self.pool)
                .await?;
                let principal = row.ok_or_else(|| StoreError::not_found("token"))?.into_principal()?;
                // The last use, to the minute: at most one write per token and minute, and
                // a failed write never fails the request it authenticates.
                let written = sqlx::query(
                    "UPDATE tokens SET last_used_at = $2 \
                     WHERE id = $1 AND (last_used_at IS NULL OR last_used_at < $3)",
                )
                .bind(principal.token_id.to_string())
                .bind(now)
                .bind(now.saturating_sub($crate::sql::projects::LAST_USED_RESOLUTION_MS))
                .execute(&self.pool)
                .await;
                if let Err(error) = written {
                    tracing::debug!(%error, "could not record a token's last use");
                }
                Ok(principal)
            }

            pub(crate) async fn sql_token_list(&self, project_id: ProjectId) -> Result<Vec<Token>> {
                let rows: Vec<TokenRow> =
                    sqlx::query_as("SELECT * FROM tokens WHERE project_id = $1 ORDER BY id")
                        .bind(project_id.to_string())
                        .fetch_all(&self.pool)
                        .await?;
                rows.into_iter().map(TokenRow::into_token).collect()
            }

            pub(crate) async fn sql_token_revoke(
                &self,
                id: TokenId,
                project_id: Option<ProjectId>,
            ) -> Result<()> {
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
                // Its sign-in codes stand for nothing now (trading one also checks the token).
                sqlx::query("DELETE FROM signin_codes WHERE token_id = $1")
                    .bind(id.to_string())
                    .execute(&self.pool)
                    .await?;
                Ok(())
            }

            pub(crate) async fn sql_signin_code_issue(
                &self,
                secret: &str,
                lifetime: std::time::Duration,
            ) -> Result<SignInCodeIssued> {
                let now = self.now_ms();
                let expires = now.saturating_add(duration_ms(lifetime));
                let code = $crate::signin::new_code();
                let lookup = $crate::signin::lookup(&code);
                let mut tx = self.begin_write().await?;
                // Only a live token's secret: the row names the token found by its hash.
                let token: Option<(String,)> = sqlx::query_as(
                    "INSERT INTO signin_codes (lookup, token_id, sealed, created_at, expires_at) \
                     SELECT $1, id, $2, $3, $4 FROM tokens \
                     WHERE hash = $5 AND revoked_at IS NULL \
                       AND (expires_at IS NULL OR expires_at > $3) \
                     RETURNING token_id",
                )
                .bind(&lookup)
                .bind($crate::signin::seal(&code, secret)?)
                .bind(now)
                .bind(expires)
                .bind(token_hash(secret))
                .fetch_optional(&mut *tx)
                .await?;
                let Some((token_id,)) = token else {
                    tx.rollback().await?;
                    return Err(StoreError::not_found("token"));
                };
                // A token's oldest codes beyond the cap go first.
                sqlx::query(
                    "DELETE FROM signin_codes WHERE token_id = $1 AND lookup <> $2 \
                       AND lookup NOT IN (SELECT lookup FROM signin_codes \
                         WHERE token_id = $1 AND lookup <> $2 \
                         ORDER BY created_at DESC, lookup LIMIT $3)",
                )
                .bind(&token_id)
                .bind(&lookup)
                .bind(i64::from(MAX_SIGNIN_CODES_PER_TOKEN) - 1)
                .execute(&mut *tx)
                .await?;
                tx.commit().await?;
                Ok(SignInCodeIssued {
                    code,
                    expires_at: from_ms(expires),
                })
            }

            pub(crate) async fn sql_signin_code_redeem(&self, code: &str) -> Result<String> {
                // One statement takes the row, live or not: of two redeeming at once, one
                // deletes it and the other finds nothing.
                let row: Option<(String, i64)> = sqlx::query_as(
                    "DELETE FROM signin_codes WHERE lookup = $1 RETURNING sealed, expires_at",
                )
                .bind($crate::signin::lookup(code))
                .fetch_optional(&self.pool)
                .await?;
                let now = self.now_ms();
                row.filter(|(_, expires)| *expires > now)
                    .and_then(|(sealed, _)| $crate::signin::open(code, &sealed))
                    .ok_or_else(|| StoreError::not_found("sign-in code"))
            }

            pub(crate) async fn sql_signin_code_sweep(&self, limit: u32) -> Result<u64> {
                let done = sqlx::query(
                    "DELETE FROM signin_codes WHERE lookup IN \
                       (SELECT lookup FROM signin_codes WHERE expires_at <= $1 LIMIT $2)",
                )
                .bind(self.now_ms())
                .bind(clamp_limit(limit))
                .execute(&self.pool)
                .await?;
                Ok(done.rows_affected())
            }
        }
    };
}

pub(crate) use impl_projects;
