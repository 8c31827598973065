//! The state every handler shares: the store, the object store, the limits, the extra job
//! kinds accepted (tests'), the metrics handle, and the per-upload locks. Explicit and cheap
//! to clone.

use std::collections::{BTreeSet, HashMap};
use std::ops::Deref;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use flyscan_store::{BlobStore, Store, TokenId, UploadId};
use metrics_exporter_prometheus::PrometheusHandle;

use crate::config::Limits;

/// Handle to the shared state (an `Arc`).
#[derive(Clone)]
pub struct AppState(Arc<Shared>);

/// What the handlers share.
pub struct Shared {
    pub store: Arc<dyn Store>,
    pub blobs: BlobStore,
    pub limits: Limits,
    /// The data folder: free-space checks and the spool for archives.
    pub data_dir: PathBuf,
    /// Kinds `POST /v1/jobs` accepts besides [`flyscan_api::JobParams::KINDS`], with opaque
    /// params: a test's own kinds, which a test worker claims.
    pub extra_job_kinds: BTreeSet<String>,
    pub metrics: PrometheusHandle,
    /// Wakes the archive unpacker when a capture starts `unpacking`.
    pub unpack_wakeup: tokio::sync::Notify,
    /// One lock per upload being written, so two PATCHes of one upload never interleave in
    /// this process (the store's compare-and-set guards across processes).
    upload_locks: Mutex<HashMap<UploadId, Arc<tokio::sync::Mutex<()>>>>,
    /// Open event streams per token (for the cap on streams per token).
    event_streams: Mutex<HashMap<TokenId, usize>>,
    /// Becomes true when the server starts shutting down: event streams end.
    shutdown: tokio::sync::watch::Sender<bool>,
    /// Tokens revoked through this server: their event streams end at once.
    revocations: tokio::sync::broadcast::Sender<TokenId>,
    /// Requests per token (None: no limit).
    pub rate_limit: Option<crate::rate_limit::RateLimit>,
}

impl Deref for AppState {
    type Target = Shared;
    fn deref(&self) -> &Shared {
        &self.0
    }
}

impl std::fmt::Debug for AppState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AppState")
            .field("store", &self.store.backend())
            .field("blobs", &self.blobs.describe())
            .field("limits", &self.limits)
            .finish_non_exhaustive()
    }
}

impl AppState {
    /// Builds the state; `extra_job_kinds` extends the kinds of DESIGN §6 (tests' own; the
    /// names of those kinds are ignored).
    pub fn new(
        store: Arc<dyn Store>,
        blobs: BlobStore,
        limits: Limits,
        data_dir: PathBuf,
        extra_job_kinds: impl IntoIterator<Item = String>,
    ) -> Self {
        let kinds: BTreeSet<String> = extra_job_kinds
            .into_iter()
            .filter(|k| !flyscan_api::JobParams::is_kind(k))
            .collect();
        let rate_limit = limits
            .requests_per_minute_per_token
            .map(crate::rate_limit::RateLimit::new);
        AppState(Arc::new(Shared {
            rate_limit,
            store,
            blobs,
            limits,
            data_dir,
            extra_job_kinds: kinds,
            metrics: crate::metrics::handle(),
            unpack_wakeup: tokio::sync::Notify::new(),
            upload_locks: Mutex::new(HashMap::new()),
            event_streams: Mutex::new(HashMap::new()),
            shutdown: tokio::sync::watch::Sender::new(false),
            revocations: tokio::sync::broadcast::Sender::new(64),
        }))
    }

    /// Tells this server's open event streams of `token` that it was revoked.
    pub fn token_revoked(&self, token: TokenId) {
        // No receiver (no stream open) is fine.
        let _ = self.revocations.send(token);
    }

    /// Revocations announced by [`Self::token_revoked`] from now on.
    pub fn revocations(&self) -> tokio::sync::broadcast::Receiver<TokenId> {
        self.revocations.subscribe()
    }

    /// Tells long-lived responses (event streams) that the server is shutting down.
    pub fn begin_shutdown(&self) {
        self.shutdown.send_replace(true);
    }

    /// Resolves once the server is shutting down (at once if it is).
    pub fn shutting_down(&self) -> impl std::future::Future<Output = ()> + Send + 'static + use<> {
        let mut receiver = self.shutdown.subscribe();
        async move {
            // An error means the state is gone: the server is gone too.
            let _ = receiver.wait_for(|down| *down).await;
        }
    }

    /// Opens one event stream for `token`, or refuses it when the token has its maximum
    /// open (each stream polls the database). The permit closes it when dropped.
    pub fn open_event_stream(&self, token: TokenId) -> Result<EventStreamPermit, usize> {
        let max = self.limits.max_event_streams_per_token;
        let mut open = self
            .event_streams
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        let count = open.entry(token).or_default();
        if *count >= max {
            return Err(max);
        }
        *count += 1;
        Ok(EventStreamPermit {
            state: self.clone(),
            token,
        })
    }

    /// The lock of one upload (created on first use, dropped when nobody holds it).
    pub fn upload_lock(&self, id: UploadId) -> Arc<tokio::sync::Mutex<()>> {
        let mut locks = self
            .upload_locks
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        locks.retain(|_, lock| Arc::strong_count(lock) > 1);
        locks.entry(id).or_default().clone()
    }
}

/// One open event stream of a token (see [`AppState::open_event_stream`]).
pub struct EventStreamPermit {
    state: AppState,
    token: TokenId,
}

impl Drop for EventStreamPermit {
    fn drop(&mut self) {
        let mut open = self
            .state
            .event_streams
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(count) = open.get_mut(&self.token) {
            *count = count.saturating_sub(1);
            if *count == 0 {
                open.remove(&self.token);
            }
        }
    }
}
