//! Test fixtures (feature `testkit`): a fresh store on SQLite (a temp file) or PostgreSQL (a
//! schema of its own in `FLYSCAN_TEST_DATABASE_URL`), and a blob store in a temp folder or
//! under a fresh prefix of the moto bucket. A service that is not configured fails the test,
//! unless the run opted out of it (`FLYSCAN_TEST_SKIP`, see flyscan-testenv).

use crate::{BlobStore, Clock, ManualClock, S3Config, Store};
use std::sync::Arc;

/// Database backends of the conformance suite.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DbBackend {
    Sqlite,
    Postgres,
}

/// Object-store backends of the conformance suite.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlobBackend {
    Local,
    S3,
}

/// A store for one test, with its controllable clock and the URL another process could use.
pub struct TestDb {
    pub store: Arc<dyn Store>,
    pub clock: ManualClock,
    pub url: String,
    _dir: Option<tempfile::TempDir>,
}

/// The value of a service variable (`FLYSCAN_TEST_DATABASE_URL`, `FLYSCAN_TEST_S3_ENDPOINT`),
/// or None (skip, recorded) when it is unset and the run opted out of the service; the rule is
/// [`flyscan_testenv::service_var`]'s.
///
/// # Panics
/// When the variable is unset and the run did not opt out: a test needing a service must not
/// pass by skipping.
pub fn service_var(var: &str, test: &str) -> Option<String> {
    let service = match var {
        "FLYSCAN_TEST_DATABASE_URL" => "postgres",
        "FLYSCAN_TEST_S3_ENDPOINT" => "s3",
        other => other,
    };
    flyscan_testenv::service_var(service, var, test)
}

/// Appends `options[search_path]=schema` to a PostgreSQL URL.
fn with_search_path(url: &str, schema: &str) -> String {
    let sep = if url.contains('?') { '&' } else { '?' };
    format!("{url}{sep}options[search_path]={schema}")
}

/// An empty database for one test (a SQLite file not yet created, or a fresh PostgreSQL
/// schema), not migrated: for tests of the migrations themselves.
pub struct EmptyDb {
    pub url: String,
    _dir: Option<tempfile::TempDir>,
}

/// A fresh empty database on `backend`; None if the backend is not available here (see
/// [`service_var`]).
///
/// # Panics
/// When the database server cannot be reached although configured (a broken test machine).
pub async fn empty_db(backend: DbBackend, test: &str) -> Option<EmptyDb> {
    match backend {
        DbBackend::Sqlite => {
            let dir = tempfile::tempdir().ok()?;
            let url = format!("sqlite://{}", dir.path().join("test.db").display());
            Some(EmptyDb {
                url,
                _dir: Some(dir),
            })
        }
        DbBackend::Postgres => {
            let base = service_var("FLYSCAN_TEST_DATABASE_URL", test)?;
            let schema = format!("t_{}", uuid::Uuid::new_v4().simple());
            let admin = sqlx::PgPool::connect(&base)
                .await
                .unwrap_or_else(|e| panic!("connect to the test database: {e}"));
            sqlx::query(sqlx::AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
                .execute(&admin)
                .await
                .unwrap_or_else(|e| panic!("create schema: {e}"));
            admin.close().await;
            Some(EmptyDb {
                url: with_search_path(&base, &schema),
                _dir: None,
            })
        }
    }
}

/// A fresh, migrated store on `backend` with a manual clock; None if the backend is not
/// available here (see [`service_var`]).
///
/// # Panics
/// When the database cannot be opened (a broken test machine).
pub async fn test_db(backend: DbBackend, test: &str) -> Option<TestDb> {
    let clock = ManualClock::starting_now();
    let dyn_clock: Arc<dyn Clock> = Arc::new(clock.clone());
    let empty = empty_db(backend, test).await?;
    let store = crate::connect(&empty.url, dyn_clock)
        .await
        .unwrap_or_else(|e| panic!("open {}: {e}", empty.url));
    Some(TestDb {
        store,
        clock,
        url: empty.url,
        _dir: empty._dir,
    })
}

/// A blob store for one test; the TempDir (local) must outlive it.
pub struct TestBlob {
    pub blob: BlobStore,
    _dir: Option<tempfile::TempDir>,
}

/// A fresh blob store on `backend`: a temp folder, or a new prefix in the moto bucket.
///
/// # Panics
/// When the store cannot be built.
pub fn test_blob(backend: BlobBackend, test: &str) -> Option<TestBlob> {
    match backend {
        BlobBackend::Local => {
            let dir = tempfile::tempdir().ok()?;
            let blob = BlobStore::local(dir.path()).unwrap_or_else(|e| panic!("local store: {e}"));
            Some(TestBlob {
                blob,
                _dir: Some(dir),
            })
        }
        BlobBackend::S3 => {
            let endpoint = service_var("FLYSCAN_TEST_S3_ENDPOINT", test)?;
            let bucket =
                std::env::var("FLYSCAN_TEST_S3_BUCKET").unwrap_or_else(|_| "flyscan-test".into());
            let config = S3Config {
                bucket,
                prefix: format!("t-{}", uuid::Uuid::new_v4().simple()),
                endpoint: Some(endpoint),
                region: std::env::var("AWS_REGION").unwrap_or_else(|_| "us-east-1".into()),
                access_key_id: Some(
                    std::env::var("AWS_ACCESS_KEY_ID").unwrap_or_else(|_| "testing".into()),
                ),
                secret_access_key: Some(
                    std::env::var("AWS_SECRET_ACCESS_KEY").unwrap_or_else(|_| "testing".into()),
                ),
            };
            let blob = BlobStore::s3(&config).unwrap_or_else(|e| panic!("s3 store: {e}"));
            Some(TestBlob { blob, _dir: None })
        }
    }
}

/// An object store whose deletes fail while its switch is on (everything else passes
/// through): the "object storage refuses to delete" fault, for tests of what a failed delete
/// leaves and how it is retried. Build one with [`BlobStore::with_failing_deletes`].
#[derive(Debug)]
pub struct FailingDeletes {
    inner: Arc<dyn object_store::ObjectStore>,
    failing: Arc<std::sync::atomic::AtomicBool>,
}

impl FailingDeletes {
    pub(crate) fn wrap(
        inner: Arc<dyn object_store::ObjectStore>,
        failing: Arc<std::sync::atomic::AtomicBool>,
    ) -> Self {
        FailingDeletes { inner, failing }
    }
}

impl std::fmt::Display for FailingDeletes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "FailingDeletes({})", self.inner)
    }
}

#[async_trait::async_trait]
impl object_store::ObjectStore for FailingDeletes {
    async fn put_opts(
        &self,
        location: &object_store::path::Path,
        payload: object_store::PutPayload,
        opts: object_store::PutOptions,
    ) -> object_store::Result<object_store::PutResult> {
        self.inner.put_opts(location, payload, opts).await
    }

    async fn put_multipart_opts(
        &self,
        location: &object_store::path::Path,
        opts: object_store::PutMultipartOptions,
    ) -> object_store::Result<Box<dyn object_store::MultipartUpload>> {
        self.inner.put_multipart_opts(location, opts).await
    }

    async fn get_opts(
        &self,
        location: &object_store::path::Path,
        options: object_store::GetOptions,
    ) -> object_store::Result<object_store::GetResult> {
        self.inner.get_opts(location, options).await
    }

    fn delete_stream(
        &self,
        locations: futures_util::stream::BoxStream<
            'static,
            object_store::Result<object_store::path::Path>,
        >,
    ) -> futures_util::stream::BoxStream<'static, object_store::Result<object_store::path::Path>>
    {
        use futures_util::StreamExt;
        if self.failing.load(std::sync::atomic::Ordering::SeqCst) {
            locations
                .map(|location| {
                    Err(object_store::Error::Generic {
                        store: "FailingDeletes",
                        source: format!("injected delete failure ({location:?})").into(),
                    })
                })
                .boxed()
        } else {
            self.inner.delete_stream(locations)
        }
    }

    fn list(
        &self,
        prefix: Option<&object_store::path::Path>,
    ) -> futures_util::stream::BoxStream<'static, object_store::Result<object_store::ObjectMeta>>
    {
        self.inner.list(prefix)
    }

    async fn list_with_delimiter(
        &self,
        prefix: Option<&object_store::path::Path>,
    ) -> object_store::Result<object_store::ListResult> {
        self.inner.list_with_delimiter(prefix).await
    }

    async fn copy_opts(
        &self,
        from: &object_store::path::Path,
        to: &object_store::path::Path,
        options: object_store::CopyOptions,
    ) -> object_store::Result<()> {
        self.inner.copy_opts(from, to, options).await
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn search_path_is_appended_as_a_query_option() {
        assert_eq!(
            super::with_search_path("postgres://u@h/db", "s1"),
            "postgres://u@h/db?options[search_path]=s1"
        );
        assert_eq!(
            super::with_search_path("postgres://u@h/db?sslmode=disable", "s1"),
            "postgres://u@h/db?sslmode=disable&options[search_path]=s1"
        );
    }
}
