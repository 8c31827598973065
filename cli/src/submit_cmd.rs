//! `flyscan submit`: the scripting client of the service, over the typed client in
//! flyscan-api. Uploads each capture resumably (a folder file by file, or one .zip/.tar),
//! creates the captures and the job, optionally follows it, downloads the artifacts with
//! checksum verification, and exits with a code per outcome.

use std::path::{Path, PathBuf};
use std::time::Duration;

use flyscan_api::client::{Client, ClientError, UploadOptions};
use flyscan_api::{CaptureCreate, CaptureFileRef, CaptureKind, Job, JobCreate, JobState};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

/// Exit codes of `flyscan submit`.
pub mod exit {
    /// The job(s) succeeded (or were queued, without `--watch` / `-o`).
    pub const SUCCEEDED: i32 = 0;
    /// A job failed.
    pub const FAILED: i32 = 1;
    /// Bad command line or local input (clap uses 2 too).
    pub const USAGE: i32 = 2;
    /// A job was cancelled.
    pub const CANCELLED: i32 = 3;
    /// The server could not be reached, or was unavailable.
    pub const NETWORK: i32 = 4;
    /// The server refused a request (a problem document: invalid capture, bad token, ...).
    pub const REJECTED: i32 = 5;
    /// A download did not match its checksum, or a local write failed.
    pub const LOCAL: i32 = 6;
}

/// What `flyscan submit` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SubmitKind {
    /// One rectify job per capture.
    Rectify,
    /// One survey job over all captures (rectify each, then align them).
    Survey,
}

/// Flags of `flyscan submit`.
#[derive(Debug, clap::Args)]
pub struct SubmitArgs {
    /// Capture folders (uploaded file by file) or .zip/.tar archives of them.
    #[arg(required = true)]
    captures: Vec<PathBuf>,
    /// The server's base URL.
    #[arg(long, env = "FLYSCAN_SERVER")]
    server: String,
    /// An API token (uploader or admin).
    #[arg(long, env = "FLYSCAN_TOKEN", hide_env_values = true)]
    token: String,
    /// What to run.
    #[arg(long, value_enum, default_value_t = SubmitKind::Rectify)]
    kind: SubmitKind,
    /// The captures are static (ground) scans rather than aerial ones.
    #[arg(long = "static")]
    static_captures: bool,
    /// One of the captures is a static (ground) scan: a survey of aerial and static captures,
    /// in the order given. Repeat for each.
    #[arg(
        long = "static-capture",
        value_name = "CAPTURE",
        conflicts_with = "static_captures"
    )]
    static_capture: Vec<PathBuf>,
    /// The path, inside each aerial capture, of its TUM trajectory of the camera (e.g. from an
    /// INS, as `flyscan rectify --trajectory` reads it): rectified with it, the motion not
    /// estimated.
    #[arg(long, value_name = "PATH")]
    trajectory: Option<String>,
    /// Follow the job(s) until they end.
    #[arg(long)]
    watch: bool,
    /// Download the artifacts into this folder (waits for the job(s) to end).
    #[arg(short = 'o', long)]
    output: Option<PathBuf>,
    /// Bytes per upload request.
    #[arg(long, default_value_t = 8 << 20)]
    chunk_size: usize,
}

/// A failure with the exit code it maps to.
struct Failure {
    code: i32,
    message: String,
}

impl From<ClientError> for Failure {
    fn from(error: ClientError) -> Self {
        let code = match &error {
            e if e.is_network() => exit::NETWORK,
            ClientError::Problem(_) | ClientError::Status { .. } => exit::REJECTED,
            ClientError::Protocol(_) => exit::NETWORK,
            ClientError::Io { .. } | ClientError::Checksum { .. } => exit::LOCAL,
            ClientError::Network(_) => exit::NETWORK,
        };
        let message = match &error {
            ClientError::Problem(problem) => {
                let mut text = error.to_string();
                for item in &problem.errors {
                    text.push_str(&format!("\n  {}: {}", item.path, item.message));
                }
                text
            }
            _ => error.to_string(),
        };
        Failure { code, message }
    }
}

fn usage(message: impl Into<String>) -> Failure {
    Failure {
        code: exit::USAGE,
        message: message.into(),
    }
}

pub fn run(args: SubmitArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new()?;
    let code = match runtime.block_on(submit(args)) {
        Ok(code) => code,
        Err(failure) => {
            eprintln!("flyscan submit: {}", failure.message);
            failure.code
        }
    };
    if code != exit::SUCCEEDED {
        std::process::exit(code);
    }
    Ok(())
}

async fn submit(args: SubmitArgs) -> Result<i32, Failure> {
    let client = Client::new(&args.server, &args.token)?;
    let bars = MultiProgress::new();
    if let Some(missing) = args
        .static_capture
        .iter()
        .find(|s| !args.captures.contains(s))
    {
        return Err(usage(format!(
            "--static-capture {}: not one of the captures given",
            missing.display()
        )));
    }
    let mut capture_ids = Vec::new();
    let mut capture_names = std::collections::BTreeMap::new();
    for path in &args.captures {
        let capture_kind = if args.static_captures || args.static_capture.contains(path) {
            CaptureKind::Static
        } else {
            CaptureKind::Aerial
        };
        let capture = upload_capture(&client, &bars, path, capture_kind, args.chunk_size).await?;
        eprintln!(
            "capture {} ({} files) from {}",
            capture.id,
            capture.files.len(),
            path.display()
        );
        capture_ids.push(capture.id);
        capture_names.insert(capture.id, capture.name.clone());
    }
    // One Idempotency-Key per job of this run: a retried creation cannot queue it twice.
    let run_key = uuid::Uuid::new_v4();
    let params = match &args.trajectory {
        Some(path) => serde_json::json!({ "trajectory": path }),
        None => serde_json::json!({}),
    };
    let requests: Vec<JobCreate> = match args.kind {
        SubmitKind::Rectify => capture_ids
            .iter()
            .map(|id| JobCreate {
                kind: "rectify".into(),
                captures: vec![*id],
                params: params.clone(),
            })
            .collect(),
        SubmitKind::Survey => vec![JobCreate {
            kind: "survey".into(),
            captures: capture_ids.clone(),
            params,
        }],
    };
    let mut jobs = Vec::new();
    for (index, request) in requests.iter().enumerate() {
        let key = format!("submit-{run_key}-{index}");
        let job = with_retries(|| client.create_job(request, Some(&key))).await?;
        println!("job {} ({}) queued", job.id, job.kind);
        jobs.push(job);
    }
    if !args.watch && args.output.is_none() {
        return Ok(exit::SUCCEEDED);
    }
    let mut finished = Vec::new();
    for job in &jobs {
        finished.push(watch(&client, &bars, job, args.watch).await?);
    }
    if let Some(dir) = &args.output {
        for job in finished.iter().filter(|j| j.state == JobState::Succeeded) {
            let target = if finished.len() == 1 {
                dir.clone()
            } else {
                dir.join(job.id.to_string())
            };
            download(&client, &bars, job, &target).await?;
            if job.kind == "survey" {
                download_children(&client, &bars, job, &target, &capture_names).await?;
            }
        }
    }
    let code = if finished.iter().any(|j| j.state == JobState::Failed) {
        exit::FAILED
    } else if finished.iter().any(|j| j.state == JobState::Cancelled) {
        exit::CANCELLED
    } else {
        exit::SUCCEEDED
    };
    for job in &finished {
        match (&job.state, &job.last_error) {
            (JobState::Failed, Some(error)) => {
                eprintln!("job {} failed: {} ({})", job.id, error.message, error.code)
            }
            (state, _) => println!("job {} {}", job.id, state.as_str()),
        }
    }
    Ok(code)
}

/// Retries a call a few times while the failure is the network's.
async fn with_retries<T, F, Fut>(mut call: F) -> Result<T, ClientError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, ClientError>>,
{
    let mut attempt = 0;
    loop {
        match call().await {
            Err(error) if error.is_network() && attempt < 5 => {
                attempt += 1;
                tracing::warn!(%error, attempt, "retrying");
                tokio::time::sleep(Duration::from_millis(500 << attempt)).await;
            }
            other => return other,
        }
    }
}

fn byte_bar(bars: &MultiProgress, total: u64, message: String) -> ProgressBar {
    let bar = bars.add(ProgressBar::new(total));
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:30!} [{elapsed_precise}] {wide_bar} {bytes}/{total_bytes} {bytes_per_sec}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message(message);
    bar
}

/// Uploads one capture (a folder's files, or one archive) and creates it on the server.
async fn upload_capture(
    client: &Client,
    bars: &MultiProgress,
    path: &Path,
    kind: CaptureKind,
    chunk_size: usize,
) -> Result<flyscan_api::Capture, Failure> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "capture".into());
    let options = UploadOptions {
        chunk_size,
        ..UploadOptions::default()
    };
    let meta = std::fs::metadata(path).map_err(|e| usage(format!("{}: {e}", path.display())))?;
    if meta.is_file() {
        let bar = byte_bar(bars, meta.len(), name.clone());
        let upload = client
            .upload_file(path, &options, &|sent, _| bar.set_position(sent))
            .await?;
        bar.finish();
        let body = CaptureCreate {
            name,
            kind,
            files: Vec::new(),
            archive: Some(upload.id),
        };
        let capture = with_retries(|| client.create_capture(&body)).await?;
        // The server unpacks the archive after answering: wait for the files.
        return Ok(with_retries(|| client.capture_unpacked(capture.id)).await?);
    }
    let files = list_files(path).map_err(|e| usage(format!("{}: {e}", path.display())))?;
    if files.is_empty() {
        return Err(usage(format!("{} holds no files", path.display())));
    }
    let total: u64 = files.iter().map(|(_, size)| size).sum();
    let bar = byte_bar(bars, total, format!("{name} ({} files)", files.len()));
    let mut done = 0u64;
    let mut refs = Vec::new();
    for (relative, size) in &files {
        let base = done;
        let upload = client
            .upload_file(&path.join(relative), &options, &|sent, _| {
                bar.set_position(base + sent)
            })
            .await?;
        done += size;
        refs.push(CaptureFileRef {
            path: relative.clone(),
            upload_id: upload.id,
        });
    }
    bar.finish();
    let body = CaptureCreate {
        name,
        kind,
        files: refs,
        archive: None,
    };
    Ok(with_retries(|| client.create_capture(&body)).await?)
}

/// The files under `root` with `/`-separated relative paths and sizes, sorted; hidden files
/// are skipped.
fn list_files(root: &Path) -> std::io::Result<Vec<(String, u64)>> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir)? {
            let entry = entry?;
            if entry.file_name().to_string_lossy().starts_with('.') {
                continue;
            }
            let kind = entry.file_type()?;
            if kind.is_dir() {
                stack.push(entry.path());
            } else if kind.is_file() {
                let relative = entry
                    .path()
                    .strip_prefix(root)
                    .map_err(std::io::Error::other)?
                    .components()
                    .map(|c| c.as_os_str().to_string_lossy().into_owned())
                    .collect::<Vec<_>>()
                    .join("/");
                out.push((relative, entry.metadata()?.len()));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Waits for a job to end, with a progress bar when `show` is set.
async fn watch(
    client: &Client,
    bars: &MultiProgress,
    job: &Job,
    show: bool,
) -> Result<Job, Failure> {
    let bar = bars.add(if show {
        ProgressBar::new(1000)
    } else {
        ProgressBar::hidden()
    });
    bar.set_style(
        ProgressStyle::with_template("{msg:40!} [{elapsed_precise}] {wide_bar} {percent:>3}%")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let update = |job: &Job| {
        bar.set_position((job.progress.clamp(0.0, 1.0) * 1000.0).round() as u64);
        let stage = job.stage.as_deref().unwrap_or("-");
        bar.set_message(format!(
            "{} {} {stage}",
            &job.id.to_string()[..8],
            job.state.as_str()
        ));
    };
    let mut failures = 0;
    let done = loop {
        match client.watch_job(job.id, &update).await {
            Ok(done) => break done,
            Err(error) if error.is_network() && failures < 10 => {
                failures += 1;
                tracing::warn!(%error, "lost the server; retrying");
                tokio::time::sleep(Duration::from_secs(2)).await;
            }
            Err(error) => return Err(error.into()),
        }
    };
    bar.finish();
    Ok(done)
}

/// A survey's rectifications go beside its alignment: `DIR/rectified/<capture name>/`.
async fn download_children(
    client: &Client,
    bars: &MultiProgress,
    survey: &Job,
    dir: &Path,
    names: &std::collections::BTreeMap<uuid::Uuid, String>,
) -> Result<(), Failure> {
    let children = with_retries(|| client.job_children(survey.id)).await?;
    let mut used = std::collections::BTreeSet::new();
    for child in children.iter().filter(|j| j.state == JobState::Succeeded) {
        let base = child
            .captures
            .first()
            .and_then(|c| names.get(c))
            .filter(|n| flyscan_server::capture_check::check_path(n).is_ok() && !n.contains('/'))
            .cloned()
            .unwrap_or_else(|| child.id.to_string());
        let name = if used.insert(base.clone()) {
            base
        } else {
            format!("{base}-{}", &child.id.to_string()[..8])
        };
        download(client, bars, child, &dir.join("rectified").join(name)).await?;
    }
    Ok(())
}

/// Downloads every artifact of a job into `dir`, verifying each SHA-256.
async fn download(
    client: &Client,
    bars: &MultiProgress,
    job: &Job,
    dir: &Path,
) -> Result<(), Failure> {
    let artifacts = with_retries(|| client.artifacts(job.id)).await?;
    let total: u64 = artifacts.iter().map(|a| a.size).sum();
    let bar = byte_bar(
        bars,
        total,
        format!("artifacts of {}", &job.id.to_string()[..8]),
    );
    let mut done = 0u64;
    for artifact in &artifacts {
        let relative =
            flyscan_server::capture_check::check_path(&artifact.name).map_err(|e| Failure {
                code: exit::REJECTED,
                message: format!("artifact name {:?}: {e}", artifact.name),
            })?;
        let base = done;
        client
            .download_artifact(job.id, artifact, &dir.join(&relative), &|got, _| {
                bar.set_position(base + got)
            })
            .await?;
        done += artifact.size;
    }
    bar.finish();
    println!("{} artifacts in {}", artifacts.len(), dir.display());
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn folders_list_relative_paths_without_hidden_files() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("frames")).unwrap();
        std::fs::write(dir.path().join("rig.json"), b"{}").unwrap();
        std::fs::write(dir.path().join("frames/000000.jpg"), b"jpg").unwrap();
        std::fs::write(dir.path().join(".DS_Store"), b"x").unwrap();
        let files = list_files(dir.path()).unwrap();
        assert_eq!(
            files,
            vec![
                ("frames/000000.jpg".to_string(), 3),
                ("rig.json".to_string(), 2)
            ]
        );
    }

    #[test]
    fn failures_map_to_exit_codes() {
        let problem = flyscan_api::Problem {
            type_uri: "about:blank".into(),
            title: "Unprocessable Entity".into(),
            status: 422,
            detail: None,
            instance: None,
            code: "invalid".into(),
            retryable: false,
            request_id: None,
            errors: vec![],
            limit: None,
        };
        let failure: Failure = ClientError::Problem(Box::new(problem)).into();
        assert_eq!(failure.code, exit::REJECTED);
        let failure: Failure = ClientError::Status {
            status: 503,
            body: String::new(),
        }
        .into();
        assert_eq!(failure.code, exit::NETWORK);
        let failure: Failure = ClientError::Checksum {
            name: "a".into(),
            expected: "1".into(),
            actual: "2".into(),
        }
        .into();
        assert_eq!(failure.code, exit::LOCAL);
    }
}
