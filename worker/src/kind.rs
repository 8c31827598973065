//! What a job kind is to the runner: an ordered list of stages, each run with a context that
//! gives it the job, the stores, a scratch folder, progress and log sinks, the cancel flag, the
//! outputs of earlier stages (checkpoints) and artifact publishing. Pipeline stages plug in by
//! implementing [`JobKind`] and registering in a [`Registry`].

use bytes::Bytes;
use flyscan_api::JobParams;
use flyscan_store::{Artifact, ArtifactPut, Attempt, BlobStore, Job, JobError, Store, StoreError};
use sha2::Digest;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use tokio::sync::mpsc;

/// The code of [`JobFailure::waiting`].
pub const WAITING: &str = "waiting";

/// The code of a stage whose valid data admits no answer ([`flyscan_pipeline::NoSolution`]);
/// the failure's `reason` names why.
pub const NO_SOLUTION: &str = "no_solution";

/// The folder inside an attempt's scratch folder where a kind puts the capture it reads: the
/// root that the failures' paths are named relative to.
pub const CAPTURE_DIR: &str = "capture";

/// Why a stage failed, and whether another attempt may succeed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{code}: {message}")]
pub struct JobFailure {
    /// Stable machine code (`invalid_input`, `no_solution`, `io`, `store`, `unknown_kind`,
    /// `panic`, ...).
    pub code: String,
    /// With [`NO_SOLUTION`]: the named reason (`too_few_solved_frames`, ...).
    pub reason: Option<String>,
    pub message: String,
    pub retryable: bool,
}

impl JobFailure {
    /// A failure that another attempt will not fix (bad input, a bug).
    pub fn permanent(code: &str, message: impl Into<String>) -> Self {
        JobFailure {
            code: code.into(),
            reason: None,
            message: message.into(),
            retryable: false,
        }
    }

    /// A failure of the infrastructure that may pass (I/O, a database hiccup).
    pub fn retryable(code: &str, message: impl Into<String>) -> Self {
        JobFailure {
            code: code.into(),
            reason: None,
            message: message.into(),
            retryable: true,
        }
    }

    /// Not a failure: the stage waits for other jobs (a survey's children). The runner parks
    /// the job (`Store::job_wait`) until one of them ends or [`JobKind::recheck`] passes, then
    /// the stage runs again on whichever worker claims it; no attempt is used up.
    pub fn waiting(message: impl Into<String>) -> Self {
        JobFailure::retryable(WAITING, message)
    }

    /// Whether this is [`JobFailure::waiting`].
    pub fn is_waiting(&self) -> bool {
        self.code == WAITING
    }

    /// The failure with every path under the attempt's scratch folder named as the job's
    /// user knows it: relative to the capture (`frames/0001.jpg`), or else to the scratch
    /// folder (`out/rectified.e57`). The scratch folder is a detail of one worker host that
    /// must not reach the API. Both the folder's given and canonical spellings are replaced.
    pub fn relative_to_scratch(mut self, scratch: &Path) -> Self {
        self.message = relative_to_scratch(&self.message, scratch);
        self
    }

    /// The form the store keeps.
    pub fn to_job_error(&self) -> JobError {
        JobError {
            code: self.code.clone(),
            reason: self.reason.clone(),
            message: self.message.clone(),
            retryable: self.retryable,
        }
    }
}

/// `text` with the scratch folder's paths made relative (see
/// [`JobFailure::relative_to_scratch`]).
pub(crate) fn relative_to_scratch(text: &str, scratch: &Path) -> String {
    let mut roots = vec![scratch.to_path_buf()];
    if let Ok(canonical) = scratch.canonicalize()
        && canonical != scratch
    {
        roots.push(canonical);
    }
    let mut out = text.to_owned();
    for root in roots {
        let root = root.to_string_lossy();
        let root = root.trim_end_matches('/');
        if root.is_empty() {
            continue;
        }
        // The longest spelling first: inside the capture, then inside the scratch folder,
        // then the folder itself.
        out = out
            .replace(&format!("{root}/{CAPTURE_DIR}/"), "")
            .replace(&format!("{root}/"), "")
            .replace(root, ".");
    }
    out
}

impl From<StoreError> for JobFailure {
    fn from(e: StoreError) -> Self {
        let retryable = e.is_retryable();
        let code = match e {
            StoreError::NotFound { .. } => "not_found",
            StoreError::Invalid(_) => "invalid_input",
            StoreError::Blob(_) => "object_store",
            StoreError::Io(_) => "io",
            _ => "store",
        };
        JobFailure {
            code: code.into(),
            reason: None,
            message: e.to_string(),
            retryable,
        }
    }
}

/// The one mapping of the pipeline's errors to job failures: whose fault, and whether another
/// attempt may help (only I/O may pass).
impl From<flyscan_pipeline::Error> for JobFailure {
    fn from(e: flyscan_pipeline::Error) -> Self {
        use flyscan_pipeline::Error as E;
        let (code, retryable) = match &e {
            E::Io { .. } => ("io", true),
            // The capture (a file, or what it holds) breaks a rule: the user's to fix.
            E::Invalid { .. } | E::Input { .. } => ("invalid_input", false),
            E::Unsupported { .. } => ("unsupported", false),
            E::Config { .. } => ("invalid_params", false),
            // The capture's rig.json lacks what the step needs: the user's to fix.
            E::RigNeeds { .. } => ("invalid_input", false),
            E::Internal(_) => ("internal", false),
            // The stage heard the job's cancel (or its lost lease) and stopped early.
            E::Cancelled => return crate::kinds::cancelled(),
        };
        JobFailure {
            code: code.into(),
            reason: None,
            message: e.to_string(),
            retryable,
        }
    }
}

/// The one mapping of a pipeline verdict without solution to a job failure: code
/// [`NO_SOLUTION`], the reason by name, permanent (the same data gives the same verdict).
impl From<flyscan_pipeline::NoSolution> for JobFailure {
    fn from(n: flyscan_pipeline::NoSolution) -> Self {
        JobFailure {
            code: NO_SOLUTION.into(),
            reason: Some(n.reason.as_str().into()),
            message: n.to_string(),
            retryable: false,
        }
    }
}

impl From<std::io::Error> for JobFailure {
    fn from(e: std::io::Error) -> Self {
        JobFailure::retryable("io", e.to_string())
    }
}

impl From<serde_json::Error> for JobFailure {
    fn from(e: serde_json::Error) -> Self {
        JobFailure::permanent("invalid_input", e.to_string())
    }
}

/// A claimed job with its params read once, when the worker claimed it: typed for the kinds
/// of [`JobParams`], `None` for a test's own kind (whose params stay in `job.params`). Reads
/// as the stored [`Job`] it wraps.
#[derive(Debug, Clone, PartialEq)]
pub struct ClaimedJob {
    pub job: Job,
    pub typed: Option<JobParams>,
}

impl ClaimedJob {
    /// Reads the params of a job of the service's kinds; a permanent `invalid_params` failure
    /// when they do not fit the kind.
    pub fn read(job: Job) -> Result<Self, JobFailure> {
        let typed = match JobParams::from_stored(&job.kind, &job.params) {
            None => None,
            Some(Ok(typed)) => Some(typed),
            Some(Err(e)) => return Err(JobFailure::permanent("invalid_params", e.to_string())),
        };
        Ok(ClaimedJob { job, typed })
    }
}

impl std::ops::Deref for ClaimedJob {
    type Target = Job;
    fn deref(&self) -> &Job {
        &self.job
    }
}

/// A kind of job: its stages and how to run each.
///
/// Contract: stages are idempotent. A stage may be run again after a crash (at-least-once),
/// so it writes its outputs under fixed keys (its checkpoint, `ctx.publish_*` artifacts) and
/// replaces whatever a previous attempt left.
#[async_trait::async_trait]
pub trait JobKind: Send + Sync + 'static {
    /// The kind's name in the queue (`validate`, `rectify`, ...).
    fn name(&self) -> &'static str;

    /// The stages this job runs, in order (may depend on the params, e.g. a survey's size).
    fn stages(&self, job: &ClaimedJob) -> Result<Vec<String>, JobFailure>;

    /// Runs one stage; the returned bytes are its checkpoint, stored in object storage and
    /// handed to later stages (also on another worker after a crash) by
    /// [`StageContext::checkpoint`].
    async fn run_stage(&self, stage: &str, ctx: &StageContext) -> Result<Bytes, JobFailure>;

    /// The format of this kind's checkpoints: bump it when what a stage returns changes
    /// meaning, so that a job resumed by the new code runs again from the first stage whose
    /// checkpoint an older build wrote, instead of failing to read it
    /// ([`checkpoint_envelope`]).
    fn checkpoint_version(&self) -> u32 {
        1
    }

    /// Longest a job parked by a [`JobFailure::waiting`] stage stays parked before the stage
    /// looks again (the end of a child job wakes it sooner).
    fn recheck(&self) -> std::time::Duration {
        std::time::Duration::from_secs(30)
    }

    /// After the last stage: the result summary stored with the job.
    async fn finish(&self, ctx: &StageContext) -> Result<serde_json::Value, JobFailure> {
        let _ = ctx;
        Ok(serde_json::json!({}))
    }
}

/// The kinds a worker can run: the service's own (chosen by a job's typed params, see
/// [`crate::kinds::builtin`]) when built with [`Registry::service`], and kinds registered by
/// name (a test's own, or one of the service's alone or with other settings), which win.
#[derive(Default, Clone)]
pub struct Registry {
    service: bool,
    kinds: BTreeMap<&'static str, Arc<dyn JobKind>>,
}

impl std::fmt::Debug for Registry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.names()).finish()
    }
}

impl Registry {
    /// No kinds: register the ones to run.
    pub fn new() -> Self {
        Self::default()
    }

    /// Every kind of [`JobParams`], what `flyscan worker` runs.
    pub fn service() -> Self {
        Registry {
            service: true,
            kinds: BTreeMap::new(),
        }
    }

    /// Adds (or replaces) a kind by its name.
    pub fn register(&mut self, kind: impl JobKind) -> &mut Self {
        self.kinds.insert(kind.name(), Arc::new(kind));
        self
    }

    /// The kind that runs a claimed job, if this registry has it.
    pub fn get(&self, job: &ClaimedJob) -> Option<Arc<dyn JobKind>> {
        if let Some(kind) = self.kinds.get(job.kind.as_str()) {
            return Some(kind.clone());
        }
        match &job.typed {
            Some(params) if self.service => Some(crate::kinds::builtin(params)),
            _ => None,
        }
    }

    /// Names to claim with.
    pub fn names(&self) -> Vec<String> {
        let service = if self.service {
            JobParams::KINDS.as_slice()
        } else {
            &[]
        };
        let mut names: Vec<String> = service
            .iter()
            .chain(self.kinds.keys())
            .map(|k| k.to_string())
            .collect();
        names.sort();
        names.dedup();
        names
    }
}

/// A message from a stage to the runner's reporter (written to the store in batches).
#[derive(Debug)]
pub(crate) enum Report {
    Progress { stage: String, fraction: f64 },
    Log(String),
}

/// The first line of every checkpoint object: the kind and its [`JobKind::checkpoint_version`]
/// (`flyscan-checkpoint <kind> v<n>`). A checkpoint without it was written before versions
/// were (version 0).
pub fn checkpoint_envelope(kind: &str, version: u32) -> String {
    format!("flyscan-checkpoint {kind} v{version}\n")
}

/// The version of a checkpoint from its first bytes (0 without the envelope, None if the
/// envelope names another kind) and where the stage's own bytes start.
pub fn checkpoint_version_of(kind: &str, head: &[u8]) -> (Option<u32>, usize) {
    let Some(rest) = head.strip_prefix(b"flyscan-checkpoint ") else {
        return (Some(0), 0);
    };
    let Some(end) = rest.iter().position(|b| *b == b'\n') else {
        return (None, 0);
    };
    let line = String::from_utf8_lossy(&rest[..end]);
    let version = line
        .strip_prefix(kind)
        .and_then(|v| v.strip_prefix(" v"))
        .and_then(|v| v.parse().ok());
    (version, "flyscan-checkpoint ".len() + end + 1)
}

/// How many bytes of a checkpoint hold its envelope at most.
pub(crate) const CHECKPOINT_HEAD_BYTES: u64 = 128;

/// Object key of a stage checkpoint written by the job's current attempt. Keys differ per
/// attempt so that a stale attempt (its lease lost, still running somewhere) can never
/// overwrite an object its successor recorded; the database says which key counts.
pub fn checkpoint_key(job: &Job, stage: &str) -> String {
    format!("jobs/{}/a{}/checkpoints/{stage}", job.id, job.attempt)
}

/// Object key of an artifact written by the job's current attempt (per attempt, as above).
pub fn artifact_key(job: &Job, name: &str) -> String {
    format!("jobs/{}/a{}/artifacts/{name}", job.id, job.attempt)
}

/// An output file in object storage, not yet an artifact ([`StageContext::stage_file`]).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct StagedFile {
    /// The artifact's name (its path in the output folder).
    pub name: String,
    /// Where the bytes are (the staging attempt's artifact key).
    pub object_key: String,
    pub size: u64,
    pub sha256: String,
    pub content_type: String,
}

/// What a stage sees of its job and the world.
pub struct StageContext {
    pub job: ClaimedJob,
    pub store: Arc<dyn Store>,
    pub blob: BlobStore,
    /// A scratch folder for this attempt, removed afterwards.
    pub workdir: PathBuf,
    pub(crate) stage: std::sync::Mutex<String>,
    pub(crate) reports: mpsc::UnboundedSender<Report>,
    pub(crate) cancelled: Arc<AtomicBool>,
    /// Checkpoint keys of stages finished by this or an earlier attempt.
    pub(crate) checkpoints: std::sync::Mutex<BTreeMap<String, String>>,
    /// The worker's CPU slot: held by blocking code for as long as it runs, also after the
    /// attempt gave up on it (a cancel), so the worker claims no other job meanwhile.
    pub(crate) cpu: Arc<tokio::sync::Semaphore>,
}

impl std::fmt::Debug for StageContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StageContext")
            .field("job", &self.job.id)
            .field("workdir", &self.workdir)
            .finish()
    }
}

impl StageContext {
    /// The attempt this context writes as (every write is fenced by it).
    pub fn attempt(&self) -> Attempt {
        Attempt::of(&self.job)
    }

    /// The stage now running.
    pub fn stage(&self) -> String {
        self.stage
            .lock()
            .map(|s| s.clone())
            .unwrap_or_else(|p| p.into_inner().clone())
    }

    /// Reports the current stage's fraction done (0–1); cheap, batched by the runner.
    pub fn progress(&self, fraction: f64) {
        let _ = self.reports.send(Report::Progress {
            stage: self.stage(),
            fraction: if fraction.is_finite() {
                fraction.clamp(0.0, 1.0)
            } else {
                0.0
            },
        });
    }

    /// Appends a line to the job's log; cheap, batched by the runner.
    pub fn log(&self, line: impl Into<String>) {
        let line = relative_to_scratch(&line.into(), &self.workdir);
        let _ = self.reports.send(Report::Log(line));
    }

    /// Whether the job was cancelled or the attempt lost its lease: long loops check this and
    /// return early (the runner drops their result anyway).
    pub fn is_cancelled(&self) -> bool {
        self.cancelled.load(Ordering::Relaxed)
    }

    /// The flag behind [`Self::is_cancelled`], for blocking code on other threads.
    pub fn cancel_flag(&self) -> Arc<AtomicBool> {
        self.cancelled.clone()
    }

    /// The output of an earlier finished stage of this job (without its envelope: the runner
    /// checked its version before skipping the stage).
    pub async fn checkpoint(&self, stage: &str) -> Result<Bytes, JobFailure> {
        let key = self
            .checkpoints
            .lock()
            .map(|c| c.get(stage).cloned())
            .unwrap_or(None)
            .ok_or_else(|| {
                JobFailure::permanent(
                    "internal",
                    format!("stage {stage:?} has no checkpoint (not finished yet?)"),
                )
            })?;
        let bytes = self.blob.get(&key).await?;
        let (_, start) = checkpoint_version_of(&self.job.kind, &bytes);
        Ok(bytes.slice(start..))
    }

    /// Runs CPU-bound synchronous code (a pipeline stage) on the blocking pool, with a
    /// progress callback for the current stage and the cancel flag. The code holds the
    /// worker's CPU slot until it returns: on a cancel the runner stops waiting for it at once,
    /// but claims its next job only when this thread is free (so `f` should look at the flag,
    /// as the pipeline does through its progress sink).
    pub async fn run_blocking<T, F>(&self, f: F) -> Result<T, JobFailure>
    where
        T: Send + 'static,
        F: FnOnce(&(dyn Fn(f64) + Sync), &AtomicBool) -> T + Send + 'static,
    {
        let reports = self.reports.clone();
        let stage = self.stage();
        let cancelled = self.cancelled.clone();
        let slot = self
            .cpu
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| JobFailure::retryable("aborted", "the worker is stopping"))?;
        tokio::task::spawn_blocking(move || {
            let _slot = slot;
            let reports = std::sync::Mutex::new(reports);
            let progress = |f: f64| {
                if let Ok(r) = reports.lock() {
                    let _ = r.send(Report::Progress {
                        stage: stage.clone(),
                        fraction: if f.is_finite() {
                            f.clamp(0.0, 1.0)
                        } else {
                            0.0
                        },
                    });
                }
            };
            f(&progress, &cancelled)
        })
        .await
        .map_err(|e| {
            if e.is_panic() {
                JobFailure::permanent("panic", "the stage panicked (a bug)")
            } else {
                JobFailure::retryable("aborted", "the stage was aborted")
            }
        })
    }

    /// Publishes bytes as an artifact (SHA-256 recorded), replacing one of the same name.
    pub async fn publish_bytes(
        &self,
        name: &str,
        content_type: &str,
        bytes: Bytes,
    ) -> Result<Artifact, JobFailure> {
        let sha256 = hex::encode(sha2::Sha256::digest(&bytes));
        let key = artifact_key(&self.job, name);
        let size = bytes.len() as u64;
        self.blob.put(&key, bytes).await?;
        self.record_artifact(name, content_type, size, sha256, key)
            .await
    }

    /// Publishes a local file as an artifact, streaming it (any size).
    pub async fn publish_file(
        &self,
        name: &str,
        content_type: &str,
        path: &Path,
    ) -> Result<Artifact, JobFailure> {
        let staged = self.stage_file(name, content_type, path).await?;
        self.publish_staged(&staged).await
    }

    /// Uploads a local file under this attempt's artifact key without making it an artifact
    /// yet: a compute stage stages its outputs so that its checkpoint holds them, and a
    /// `publish` resumed on another worker records them ([`Self::publish_staged`]) instead of
    /// computing them again.
    pub async fn stage_file(
        &self,
        name: &str,
        content_type: &str,
        path: &Path,
    ) -> Result<StagedFile, JobFailure> {
        let sha256 = sha256_file(path).await?;
        let object_key = artifact_key(&self.job, name);
        let size = self.blob.put_file(&object_key, path).await?;
        Ok(StagedFile {
            name: name.to_string(),
            object_key,
            size,
            sha256,
            content_type: content_type.to_string(),
        })
    }

    /// Makes a staged file (of this or an earlier attempt) an artifact of the job.
    pub async fn publish_staged(&self, staged: &StagedFile) -> Result<Artifact, JobFailure> {
        self.record_artifact(
            &staged.name,
            &staged.content_type,
            staged.size,
            staged.sha256.clone(),
            staged.object_key.clone(),
        )
        .await
    }

    async fn record_artifact(
        &self,
        name: &str,
        content_type: &str,
        size: u64,
        sha256: String,
        object_key: String,
    ) -> Result<Artifact, JobFailure> {
        Ok(self
            .store
            .artifact_put(ArtifactPut {
                attempt: self.attempt(),
                name: name.to_string(),
                size,
                sha256,
                object_key,
                content_type: content_type.to_string(),
            })
            .await?)
    }
}

/// SHA-256 (hex) of a file, read in 1 MiB blocks on the blocking pool.
pub async fn sha256_file(path: &Path) -> Result<String, JobFailure> {
    let path = path.to_path_buf();
    tokio::task::spawn_blocking(move || -> std::io::Result<String> {
        use std::io::Read;
        let mut f = std::fs::File::open(&path)?;
        let mut h = sha2::Sha256::new();
        let mut buf = vec![0u8; 1 << 20];
        loop {
            let n = f.read(&mut buf)?;
            if n == 0 {
                break;
            }
            h.update(&buf[..n]);
        }
        Ok(hex::encode(h.finalize()))
    })
    .await
    .map_err(|_| JobFailure::permanent("panic", "hashing panicked"))?
    .map_err(JobFailure::from)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scratch_paths_are_named_relative_to_the_capture() {
        let scratch = Path::new("/tmp/flyscan-job-AbC123");
        let failure = JobFailure::permanent(
            "invalid_input",
            "/tmp/flyscan-job-AbC123/capture/frames/0001.jpg: image does not decode; \
             /tmp/flyscan-job-AbC123/capture: frames span 2 s; \
             wrote /tmp/flyscan-job-AbC123/out/rectified.e57 in /tmp/flyscan-job-AbC123",
        )
        .relative_to_scratch(scratch);
        assert_eq!(
            failure.message,
            "frames/0001.jpg: image does not decode; capture: frames span 2 s; \
             wrote out/rectified.e57 in ."
        );
    }

    #[cfg(unix)]
    #[test]
    fn the_canonical_spelling_of_the_scratch_folder_is_replaced_too() {
        let base = tempfile::tempdir().expect("tempdir");
        let real = base.path().join("real");
        std::fs::create_dir_all(real.join(CAPTURE_DIR)).expect("dir");
        let link = base.path().join("link");
        std::os::unix::fs::symlink(&real, &link).expect("symlink");
        let canonical = real.canonicalize().expect("canonical");
        let text = format!("{}/capture/scan.ply: truncated", canonical.display());
        assert_eq!(relative_to_scratch(&text, &link), "scan.ply: truncated");
    }

    #[test]
    fn messages_without_scratch_paths_are_unchanged() {
        let scratch = Path::new("/tmp/flyscan-job-x");
        let text = "frames.csv names frames/0009.jpg, which is missing";
        assert_eq!(relative_to_scratch(text, scratch), text);
    }

    #[test]
    fn a_checkpoint_envelope_names_its_kind_and_version() {
        let envelope = checkpoint_envelope("survey", 3);
        let mut bytes = envelope.clone().into_bytes();
        bytes.extend_from_slice(b"{}");
        assert_eq!(
            checkpoint_version_of("survey", &bytes),
            (Some(3), envelope.len())
        );
        assert_eq!(checkpoint_version_of("rectify", &bytes).0, None);
        assert_eq!(
            checkpoint_version_of("survey", b"{\"summary\": 1}"),
            (Some(0), 0)
        );
        assert_eq!(
            checkpoint_version_of("survey", b"flyscan-checkpoint survey v"),
            (None, 0)
        );
    }
}
