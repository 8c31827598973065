//! Test harness: each test spawns the app on port 0 with its own database (a fresh SQLite
//! file, or a PostgreSQL database from FLYSCAN_TEST_DATABASE_URL) and its own object folder,
//! and gets an admin token of a fresh project.
#![allow(dead_code)]

use std::sync::Arc;

use flyscan_api::client::Client;
use flyscan_server::{AppState, Limits, Running, ServerConfig};
use flyscan_store::{BlobStore, Clock, ManualClock, ProjectId, Role, Store, TokenCreate};

/// Which database a test runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Db {
    Sqlite,
    Postgres,
}

/// The PostgreSQL URL for tests; None (skip, recorded) only when the run opted out of
/// `postgres` (flyscan-testenv's rule: otherwise a missing one fails the test).
pub fn postgres_url() -> Option<String> {
    flyscan_testenv::service_var(
        "postgres",
        "FLYSCAN_TEST_DATABASE_URL",
        "the PostgreSQL variant",
    )
}

pub struct TestApp {
    pub base: String,
    pub state: AppState,
    pub clock: ManualClock,
    pub admin_token: String,
    pub project_id: ProjectId,
    pub dir: tempfile::TempDir,
    pub db_url: String,
    /// A job kind only this app knows: a fake worker claims it without taking other tests'
    /// jobs from a shared PostgreSQL database.
    pub private_kind: String,
    pub running: Running,
}

impl TestApp {
    /// A client with the project's admin token.
    pub fn admin(&self) -> Client {
        Client::new(&self.base, &self.admin_token).unwrap()
    }

    /// A client with the operator credential.
    pub fn operator(&self) -> Client {
        Client::new(&self.base, OPERATOR_SECRET).unwrap()
    }

    /// A client with a new token of `role` in the project.
    pub async fn client_with(&self, role: Role) -> Client {
        let token = self
            .state
            .store
            .token_create(TokenCreate {
                project_id: self.project_id,
                role,
                label: "test".into(),
                expires_at: None,
            })
            .await
            .unwrap();
        Client::new(&self.base, &token.secret).unwrap()
    }

    /// An admin client of another, fresh project on the same server.
    pub async fn other_project(&self) -> (ProjectId, Client) {
        let (project, token) = bootstrap(self.state.store.as_ref()).await;
        (project, Client::new(&self.base, &token).unwrap())
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Stops the server (its storage stays in `dir` / the database).
    pub fn stop(&self) {
        self.running.abort();
    }
}

/// A project and an admin token in it.
pub async fn bootstrap(store: &dyn Store) -> (ProjectId, String) {
    let name = format!("test-{}", uuid::Uuid::new_v4().simple());
    let project = store.project_create(&name).await.unwrap();
    let token = store
        .token_create(TokenCreate {
            project_id: project.id,
            role: Role::Admin,
            label: "bootstrap".into(),
            expires_at: None,
        })
        .await
        .unwrap();
    (project.id, token.secret)
}

/// The operator's secret of every test server.
pub const OPERATOR_SECRET: &str = "test-operator-secret";

/// Test limits: small parts so multi-part paths run on small files; the operator credential
/// is [`OPERATOR_SECRET`].
pub fn test_limits(dir: &std::path::Path) -> Limits {
    let mut config = ServerConfig::for_data(dir);
    config.operator_token = Some(OPERATOR_SECRET.into());
    let mut limits = config.limits();
    limits.part_size = 256 << 10;
    limits.min_free_bytes = 0;
    limits
}

/// Spawns the app on SQLite (or PostgreSQL) with default test limits.
pub async fn spawn(db: Db) -> Option<TestApp> {
    let dir = tempfile::tempdir().unwrap();
    let limits = test_limits(dir.path());
    spawn_in(db, dir, limits, None).await
}

/// Spawns the app with given limits, in `dir`, on `db_url` (re-opening an existing database
/// when given, to test restarts).
pub async fn spawn_in(
    db: Db,
    dir: tempfile::TempDir,
    limits: Limits,
    reuse: Option<(String, String, ProjectId)>,
) -> Option<TestApp> {
    spawn_with(db, dir, limits, reuse, None, std::future::pending()).await
}

/// [`spawn_in`] with an object store (default a folder in `dir`) and a shutdown signal.
pub async fn spawn_with(
    db: Db,
    dir: tempfile::TempDir,
    limits: Limits,
    reuse: Option<(String, String, ProjectId)>,
    blobs: Option<BlobStore>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Option<TestApp> {
    let db_url = match (&reuse, db) {
        (Some((url, _, _)), _) => url.clone(),
        (None, Db::Sqlite) => format!("sqlite://{}", dir.path().join("test.db").display()),
        (None, Db::Postgres) => postgres_url()?,
    };
    let clock = ManualClock::starting_now();
    let store = flyscan_store::connect(&db_url, Arc::new(clock.clone()) as Arc<dyn Clock>)
        .await
        .unwrap();
    let blobs = match blobs {
        Some(blobs) => blobs,
        None => BlobStore::local(&dir.path().join("objects")).unwrap(),
    };
    let private_kind = format!("test-{}", uuid::Uuid::new_v4().simple());
    let state = AppState::new(
        store,
        blobs,
        limits,
        dir.path().to_path_buf(),
        [private_kind.clone()],
    );
    let (project_id, admin_token) = match reuse {
        Some((_, token, project)) => (project, token),
        None => {
            let (project, token) = bootstrap(state.store.as_ref()).await;
            (project, token)
        }
    };
    let running = flyscan_server::start("127.0.0.1:0".parse().unwrap(), state.clone(), shutdown)
        .await
        .unwrap();
    Some(TestApp {
        base: format!("http://{}", running.addr),
        state,
        clock,
        admin_token,
        project_id,
        dir,
        db_url,
        private_kind,
        running,
    })
}

/// Deterministic pseudo-random bytes (xorshift), so tests need no data files.
pub fn bytes(len: usize, seed: u64) -> Vec<u8> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 24) as u8
        })
        .collect()
}

pub fn sha256_hex(data: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(data))
}

/// A static capture `name` of one 3-byte `scan.ply`, uploaded by `client`; answers the
/// upload's id beside the capture.
pub async fn static_capture(client: &Client, name: &str) -> (uuid::Uuid, flyscan_api::Capture) {
    let upload = client.create_upload(3, None, None).await.unwrap();
    client
        .upload_chunk(upload, 0, bytes::Bytes::from_static(b"ply"))
        .await
        .unwrap();
    let capture = client
        .create_capture(&flyscan_api::CaptureCreate {
            name: name.into(),
            kind: flyscan_api::CaptureKind::Static,
            files: vec![flyscan_api::CaptureFileRef {
                path: "scan.ply".into(),
                upload_id: upload,
            }],
            archive: None,
        })
        .await
        .unwrap();
    (upload, capture)
}
