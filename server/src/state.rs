//! The state every handler shares: the store, the object store, the limits, the extra job
//! kinds accepted (tests'), the metrics handle, and the per-upload locks. Explicit and cheap
//! to clone.

use std::collections::{BTreeSet, HashMap};
use std::ops::Deref;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use flyscan_store::{BlobStore, Store, UploadId};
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
        AppState(Arc::new(Shared {
            store,
            blobs,
            limits,
            data_dir,
            extra_job_kinds: kinds,
            metrics: crate::metrics::handle(),
            unpack_wakeup: tokio::sync::Notify::new(),
            upload_locks: Mutex::new(HashMap::new()),
        }))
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
