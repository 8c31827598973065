//! The typed async client of the flyscan API: one method per operation, resumable tus
//! uploads that pick up at the server's offset after a dropped connection, job watching over
//! SSE, and artifact downloads that resume with Range requests and verify SHA-256.

use std::path::{Path, PathBuf};
use std::time::Duration;

use futures_util::{Stream, StreamExt};
use reqwest::header::{self, HeaderMap, HeaderValue};
use reqwest::{Method, RequestBuilder, Response, StatusCode};
use sha2::Digest;
use tokio::io::{AsyncReadExt, AsyncSeekExt, AsyncWriteExt};
use uuid::Uuid;

use crate::tus;
use crate::types::*;

/// What can go wrong talking to the server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The server answered with a problem document.
    #[error("{}{}", .0.title, .0.detail.as_ref().map(|d| format!(": {d}")).unwrap_or_default())]
    Problem(Box<Problem>),
    /// The server answered an error without a problem document (a proxy, say).
    #[error("HTTP {status}: {body}")]
    Status { status: u16, body: String },
    /// The connection failed or timed out.
    #[error("network: {0}")]
    Network(#[from] reqwest::Error),
    /// A local file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The server's answer broke the protocol (a missing header, a bad offset).
    #[error("protocol: {0}")]
    Protocol(String),
    /// A downloaded or uploaded file's SHA-256 does not match.
    #[error("checksum mismatch for {name}: expected {expected}, got {actual}")]
    Checksum {
        name: String,
        expected: String,
        actual: String,
    },
}

impl ClientError {
    /// True when the failure is the network's (worth retrying; exit code "network").
    pub fn is_network(&self) -> bool {
        match self {
            ClientError::Network(_) => true,
            ClientError::Problem(problem) => problem.retryable && problem.status >= 500,
            ClientError::Status { status, .. } => *status >= 500,
            _ => false,
        }
    }

    /// The problem's stable code, when the server sent one.
    pub fn code(&self) -> Option<&str> {
        match self {
            ClientError::Problem(problem) => Some(&problem.code),
            _ => None,
        }
    }
}

/// Shorthand for client results.
pub type Result<T, E = ClientError> = std::result::Result<T, E>;

/// Tuning of [`Client::upload_file`].
#[derive(Debug, Clone)]
pub struct UploadOptions {
    /// Bytes per PATCH request (each carries its own checksum).
    pub chunk_size: usize,
    /// Consecutive failures of one chunk before giving up.
    pub max_retries: u32,
    /// Wait before the first retry; doubles up to 10 s.
    pub retry_delay: Duration,
    /// Continue this upload instead of creating one.
    pub resume: Option<Uuid>,
}

impl Default for UploadOptions {
    fn default() -> Self {
        UploadOptions {
            chunk_size: 8 << 20,
            max_retries: 8,
            retry_delay: Duration::from_millis(500),
            resume: None,
        }
    }
}

/// A job's status from a conditional GET.
#[derive(Debug, Clone, PartialEq)]
pub enum Conditional<T> {
    /// The resource is unchanged since the ETag given.
    NotModified,
    /// The resource and its new ETag.
    Modified(T, Option<String>),
}

/// A typed client of one flyscan server, authenticated by one token.
#[derive(Debug, Clone)]
pub struct Client {
    http: reqwest::Client,
    base: String,
    token: String,
}

impl Client {
    /// A client of the server at `base_url` (`http://host:port`), sending `token`.
    pub fn new(base_url: &str, token: &str) -> Result<Self> {
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(10))
            .read_timeout(Duration::from_secs(120))
            .build()?;
        Ok(Client::with_http(http, base_url, token))
    }

    /// A client over a configured reqwest client (timeouts, proxies, TLS roots).
    pub fn with_http(http: reqwest::Client, base_url: &str, token: &str) -> Self {
        Client {
            http,
            base: base_url.trim_end_matches('/').to_owned(),
            token: token.to_owned(),
        }
    }

    /// The server's base URL.
    pub fn base_url(&self) -> &str {
        &self.base
    }

    fn request(&self, method: Method, path: &str) -> RequestBuilder {
        self.http
            .request(method, format!("{}{path}", self.base))
            .bearer_auth(&self.token)
    }

    async fn json<T: serde::de::DeserializeOwned>(&self, builder: RequestBuilder) -> Result<T> {
        let response = check(builder.send().await?).await?;
        Ok(response.json().await?)
    }

    // ---- projects and tokens ----

    /// The projects the token sees (its own).
    pub async fn projects(&self) -> Result<Vec<Project>> {
        let list: ProjectList = self.json(self.request(Method::GET, "/v1/projects")).await?;
        Ok(list.projects)
    }

    /// Creates a project; answers with its first admin token.
    pub async fn create_project(&self, name: &str) -> Result<ProjectCreated> {
        let body = ProjectCreate {
            name: name.to_owned(),
        };
        self.json(self.request(Method::POST, "/v1/projects").json(&body))
            .await
    }

    /// The tokens of the caller's project.
    pub async fn tokens(&self) -> Result<Vec<TokenInfo>> {
        let list: TokenList = self.json(self.request(Method::GET, "/v1/tokens")).await?;
        Ok(list.tokens)
    }

    /// Creates a token in the caller's project.
    pub async fn create_token(&self, role: Role, name: &str) -> Result<TokenCreated> {
        let body = TokenCreate {
            role,
            name: name.to_owned(),
            expires_in_s: None,
        };
        self.json(self.request(Method::POST, "/v1/tokens").json(&body))
            .await
    }

    /// Revokes a token.
    pub async fn delete_token(&self, id: Uuid) -> Result<()> {
        let path = format!("/v1/tokens/{id}");
        check(self.request(Method::DELETE, &path).send().await?).await?;
        Ok(())
    }

    // ---- uploads (tus) ----

    /// Creates a tus upload of `length` bytes; `sha256` (hex) is verified by the server when
    /// the last byte arrives.
    pub async fn create_upload(
        &self,
        length: u64,
        filename: Option<&str>,
        sha256: Option<&str>,
    ) -> Result<Uuid> {
        let mut meta = Vec::new();
        if let Some(name) = filename {
            meta.push((tus::META_FILENAME, name));
        }
        if let Some(hash) = sha256 {
            meta.push((tus::META_SHA256, hash));
        }
        let response = self
            .request(Method::POST, "/v1/uploads")
            .header(tus::TUS_RESUMABLE, tus::VERSION)
            .header(tus::UPLOAD_LENGTH, length)
            .header(tus::UPLOAD_METADATA, tus::encode_metadata(meta))
            .send()
            .await?;
        let response = check(response).await?;
        let location = header_str(response.headers(), header::LOCATION.as_str())
            .ok_or_else(|| ClientError::Protocol("creation answered without Location".into()))?;
        location
            .rsplit('/')
            .next()
            .and_then(|id| id.parse().ok())
            .ok_or_else(|| ClientError::Protocol(format!("Location {location:?} has no upload id")))
    }

    /// The server's offset of an upload (tus HEAD).
    pub async fn upload_offset(&self, id: Uuid) -> Result<u64> {
        let path = format!("/v1/uploads/{id}");
        let response = self
            .request(Method::HEAD, &path)
            .header(tus::TUS_RESUMABLE, tus::VERSION)
            .send()
            .await?;
        let response = check(response).await?;
        parse_offset(response.headers())
    }

    /// Sends one chunk at `offset` with its SHA-256 checksum; returns the new offset.
    pub async fn upload_chunk(&self, id: Uuid, offset: u64, chunk: bytes::Bytes) -> Result<u64> {
        let digest = sha2::Sha256::digest(&chunk);
        let path = format!("/v1/uploads/{id}");
        let response = self
            .request(Method::PATCH, &path)
            .header(tus::TUS_RESUMABLE, tus::VERSION)
            .header(header::CONTENT_TYPE, tus::OFFSET_OCTET_STREAM)
            .header(tus::UPLOAD_OFFSET, offset)
            .header(
                tus::UPLOAD_CHECKSUM,
                tus::format_checksum(tus::ChecksumAlgorithm::Sha256, &digest),
            )
            .body(chunk)
            .send()
            .await?;
        let response = check(response).await?;
        parse_offset(response.headers())
    }

    /// The JSON record of an upload.
    pub async fn upload(&self, id: Uuid) -> Result<UploadInfo> {
        self.json(self.request(Method::GET, &format!("/v1/uploads/{id}")))
            .await
    }

    /// Terminates an upload (tus termination).
    pub async fn delete_upload(&self, id: Uuid) -> Result<()> {
        let response = self
            .request(Method::DELETE, &format!("/v1/uploads/{id}"))
            .header(tus::TUS_RESUMABLE, tus::VERSION)
            .send()
            .await?;
        check(response).await?;
        Ok(())
    }

    /// Uploads a file resumably: hashes it, creates the upload (or continues
    /// `options.resume`), sends checksummed chunks, and after a failure asks the server for
    /// its offset and goes on from there. `progress(sent, total)` is called after each chunk.
    pub async fn upload_file(
        &self,
        path: &Path,
        options: &UploadOptions,
        progress: &(dyn Fn(u64, u64) + Send + Sync),
    ) -> Result<UploadInfo> {
        let io = |source| ClientError::Io {
            path: path.to_owned(),
            source,
        };
        let length = tokio::fs::metadata(path).await.map_err(io)?.len();
        let sha256 = sha256_file(path).await?;
        let filename = path
            .file_name()
            .map(|name| name.to_string_lossy().into_owned());
        let id = match options.resume {
            Some(id) => id,
            None => {
                self.create_upload(length, filename.as_deref(), Some(&sha256))
                    .await?
            }
        };
        let mut file = tokio::fs::File::open(path).await.map_err(io)?;
        let chunk_size = options.chunk_size.max(1);
        let mut failures = 0u32;
        // Resuming starts from the server's offset, asked again after a failure like any
        // chunk (the server may be restarting, or have closed a connection the pool reuses).
        let mut offset = match options.resume {
            Some(id) => loop {
                match self.upload_offset(id).await {
                    Ok(offset) => break offset,
                    Err(error) if failures < options.max_retries && resumable(&error) => {
                        failures += 1;
                        tracing::warn!(%error, "upload offset unknown; asking again");
                        tokio::time::sleep(retry_delay(options, failures)).await;
                    }
                    Err(error) => return Err(error),
                }
            },
            None => 0,
        };
        failures = 0;
        progress(offset, length);
        while offset < length {
            let want =
                usize::try_from((length - offset).min(chunk_size as u64)).unwrap_or(chunk_size);
            let mut chunk = vec![0u8; want];
            file.seek(std::io::SeekFrom::Start(offset))
                .await
                .map_err(io)?;
            file.read_exact(&mut chunk).await.map_err(io)?;
            match self.upload_chunk(id, offset, chunk.into()).await {
                Ok(next) => {
                    if next <= offset || next > length {
                        return Err(ClientError::Protocol(format!(
                            "server offset went from {offset} to {next}"
                        )));
                    }
                    offset = next;
                    failures = 0;
                    progress(offset, length);
                }
                Err(error) if failures < options.max_retries && resumable(&error) => {
                    failures += 1;
                    let delay = retry_delay(options, failures);
                    tracing::warn!(%error, ?delay, offset, "upload chunk failed; resuming");
                    tokio::time::sleep(delay).await;
                    // The server may have stored part of the chunk: go on from its offset.
                    match self.upload_offset(id).await {
                        Ok(server_offset) => offset = server_offset,
                        Err(head_error) if resumable(&head_error) => {}
                        Err(head_error) => return Err(head_error),
                    }
                    progress(offset, length);
                }
                Err(error) => return Err(error),
            }
        }
        let info = self.upload(id).await?;
        if !info.complete || info.sha256.as_deref() != Some(sha256.as_str()) {
            return Err(ClientError::Checksum {
                name: path.display().to_string(),
                expected: sha256,
                actual: info.sha256.unwrap_or_default(),
            });
        }
        Ok(info)
    }

    // ---- captures ----

    /// Creates a capture from complete uploads.
    pub async fn create_capture(&self, body: &CaptureCreate) -> Result<Capture> {
        self.json(self.request(Method::POST, "/v1/captures").json(body))
            .await
    }

    /// One capture.
    pub async fn capture(&self, id: Uuid) -> Result<Capture> {
        self.json(self.request(Method::GET, &format!("/v1/captures/{id}")))
            .await
    }

    /// The capture once its archive is unpacked (at once for a capture that is not
    /// `unpacking`): polls with a growing delay, up to 2 s between looks.
    pub async fn capture_unpacked(&self, id: Uuid) -> Result<Capture> {
        let mut delay = std::time::Duration::from_millis(100);
        loop {
            let capture = self.capture(id).await?;
            if capture.state != crate::CaptureState::Unpacking {
                return Ok(capture);
            }
            tokio::time::sleep(delay).await;
            delay = (delay * 2).min(std::time::Duration::from_secs(2));
        }
    }

    /// The captures of the project, newest first.
    pub async fn captures(&self) -> Result<CaptureList> {
        self.json(self.request(Method::GET, "/v1/captures")).await
    }

    // ---- jobs ----

    /// Creates a job; with the same `idempotency_key` a repeated call answers the same job.
    pub async fn create_job(&self, body: &JobCreate, idempotency_key: Option<&str>) -> Result<Job> {
        let mut builder = self.request(Method::POST, "/v1/jobs").json(body);
        if let Some(key) = idempotency_key {
            builder = builder.header(crate::IDEMPOTENCY_KEY, key);
        }
        self.json(builder).await
    }

    /// One job.
    pub async fn job(&self, id: Uuid) -> Result<Job> {
        self.json(self.request(Method::GET, &format!("/v1/jobs/{id}")))
            .await
    }

    /// One job, unless it is unchanged since `etag`.
    pub async fn job_if_changed(&self, id: Uuid, etag: Option<&str>) -> Result<Conditional<Job>> {
        let mut builder = self.request(Method::GET, &format!("/v1/jobs/{id}"));
        if let Some(tag) = etag {
            builder = builder.header(header::IF_NONE_MATCH, tag);
        }
        let response = builder.send().await?;
        if response.status() == StatusCode::NOT_MODIFIED {
            return Ok(Conditional::NotModified);
        }
        let response = check(response).await?;
        let tag = header_str(response.headers(), header::ETAG.as_str()).map(str::to_owned);
        Ok(Conditional::Modified(response.json().await?, tag))
    }

    /// A page of jobs.
    pub async fn jobs(&self, query: &JobListQuery) -> Result<JobList> {
        self.json(self.request(Method::GET, "/v1/jobs").query(query))
            .await
    }

    /// Every child of a job (a survey's rectify jobs), newest first, over all pages.
    pub async fn job_children(&self, parent: Uuid) -> Result<Vec<Job>> {
        let mut children = Vec::new();
        let mut cursor = None;
        loop {
            let query = JobListQuery {
                parent: Some(parent),
                cursor: cursor.take(),
                limit: Some(200),
                ..Default::default()
            };
            let page = self.jobs(&query).await?;
            children.extend(page.jobs);
            match page.next_cursor {
                Some(next) => cursor = Some(next),
                None => return Ok(children),
            }
        }
    }

    /// A job's log from a byte offset.
    pub async fn job_log(&self, id: Uuid, offset: u64) -> Result<JobLog> {
        let query = LogQuery {
            offset,
            limit: None,
        };
        self.json(
            self.request(Method::GET, &format!("/v1/jobs/{id}/log"))
                .query(&query),
        )
        .await
    }

    /// Cancels a job.
    pub async fn cancel_job(&self, id: Uuid) -> Result<Job> {
        self.json(self.request(Method::POST, &format!("/v1/jobs/{id}/cancel")))
            .await
    }

    /// Deletes a finished job with its artifacts and its children (admin).
    pub async fn delete_job(&self, id: Uuid) -> Result<()> {
        let response = self
            .request(Method::DELETE, &format!("/v1/jobs/{id}"))
            .send()
            .await?;
        check(response).await?;
        Ok(())
    }

    /// Deletes a capture with its files and uploads (admin); a 409 problem while a job that
    /// has not finished uses it.
    pub async fn delete_capture(&self, id: Uuid) -> Result<()> {
        let response = self
            .request(Method::DELETE, &format!("/v1/captures/{id}"))
            .send()
            .await?;
        check(response).await?;
        Ok(())
    }

    /// Queues a failed or cancelled job again.
    pub async fn retry_job(&self, id: Uuid) -> Result<Job> {
        self.json(self.request(Method::POST, &format!("/v1/jobs/{id}/retry")))
            .await
    }

    /// The job's live events: one `Job` snapshot per change, ending after a terminal state.
    pub async fn job_events(&self, id: Uuid) -> Result<impl Stream<Item = Result<Job>> + use<>> {
        self.job_stream(&format!("/v1/jobs/{id}/events")).await
    }

    /// The project's live job changes (`GET /v1/events`): a `Job` snapshot each time any job
    /// of the token's project is created or changes. Never ends by itself.
    pub async fn events(&self) -> Result<impl Stream<Item = Result<Job>> + use<>> {
        self.job_stream("/v1/events").await
    }

    /// An SSE stream of `job` events at `path`, each decoded as a `Job`.
    async fn job_stream(&self, path: &str) -> Result<impl Stream<Item = Result<Job>> + use<>> {
        let response = self
            .request(Method::GET, path)
            .header(header::ACCEPT, "text/event-stream")
            .send()
            .await?;
        let response = check(response).await?;
        let events = crate::sse::events(Box::pin(response.bytes_stream()));
        Ok(events.filter_map(|event| async move {
            match event {
                Err(error) => Some(Err(ClientError::Protocol(format!("event stream: {error}")))),
                Ok(event) if event.event == "job" => Some(
                    serde_json::from_str::<Job>(&event.data)
                        .map_err(|error| ClientError::Protocol(format!("bad job event: {error}"))),
                ),
                Ok(_) => None,
            }
        }))
    }

    /// A one-time code that signs a browser in as this client's token (`/#signin=<code>`).
    pub async fn sign_in_code(&self) -> Result<SignInCode> {
        self.json(self.request(Method::POST, "/v1/signin-codes"))
            .await
    }

    /// The token's project and role.
    pub async fn me(&self) -> Result<Me> {
        self.json(self.request(Method::GET, "/v1/me")).await
    }

    /// Follows a job until it ends, calling `on_change` with every new snapshot; reconnects
    /// the event stream when it drops. Answers the final job.
    pub async fn watch_job(
        &self,
        id: Uuid,
        on_change: &(dyn Fn(&Job) + Send + Sync),
    ) -> Result<Job> {
        let mut failures = 0u32;
        loop {
            let job = self.job(id).await?;
            on_change(&job);
            if job.state.is_terminal() {
                return Ok(job);
            }
            match self.job_events(id).await {
                Ok(events) => {
                    let mut events = Box::pin(events);
                    while let Some(event) = events.next().await {
                        match event {
                            Ok(job) => {
                                failures = 0;
                                on_change(&job);
                                if job.state.is_terminal() {
                                    return Ok(job);
                                }
                            }
                            Err(error) => {
                                tracing::warn!(%error, "event stream broke; reconnecting");
                                break;
                            }
                        }
                    }
                }
                Err(error) if error.is_network() && failures < 10 => {
                    tracing::warn!(%error, "cannot open event stream; retrying");
                }
                Err(error) => return Err(error),
            }
            failures += 1;
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
    }

    // ---- artifacts ----

    /// The artifacts of a job.
    pub async fn artifacts(&self, job: Uuid) -> Result<Vec<Artifact>> {
        let list: ArtifactList = self
            .json(self.request(Method::GET, &format!("/v1/jobs/{job}/artifacts")))
            .await?;
        Ok(list.artifacts)
    }

    /// Downloads one artifact to `dest`, resuming a partial `dest.part` with a Range request,
    /// and verifies its SHA-256 before renaming it into place.
    pub async fn download_artifact(
        &self,
        job: Uuid,
        artifact: &Artifact,
        dest: &Path,
        progress: &(dyn Fn(u64, u64) + Send + Sync),
    ) -> Result<()> {
        let partial = dest.with_extension(match dest.extension() {
            Some(ext) => format!("{}.part", ext.to_string_lossy()),
            None => "part".to_owned(),
        });
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| ClientError::Io { path, source }
        };
        if let Some(parent) = dest.parent() {
            tokio::fs::create_dir_all(parent)
                .await
                .map_err(io(parent))?;
        }
        let path = format!(
            "/v1/jobs/{job}/artifacts/{}",
            encode_segment(&artifact.name)
        );
        let mut failures = 0u32;
        loop {
            let have = match tokio::fs::metadata(&partial).await {
                Ok(meta) if meta.len() <= artifact.size => meta.len(),
                _ => 0,
            };
            match self
                .fetch_range(&path, &partial, have, artifact.size, progress)
                .await
            {
                Ok(()) => break,
                Err(error) if error.is_network() && failures < 5 => {
                    failures += 1;
                    tracing::warn!(%error, name = %artifact.name, "download broke; resuming");
                    tokio::time::sleep(Duration::from_millis(500 << failures)).await;
                }
                Err(error) => return Err(error),
            }
        }
        let actual = sha256_file(&partial).await?;
        if actual != artifact.sha256 {
            let _ = tokio::fs::remove_file(&partial).await;
            return Err(ClientError::Checksum {
                name: artifact.name.clone(),
                expected: artifact.sha256.clone(),
                actual,
            });
        }
        tokio::fs::rename(&partial, dest).await.map_err(io(dest))?;
        Ok(())
    }

    async fn fetch_range(
        &self,
        path: &str,
        partial: &Path,
        have: u64,
        total: u64,
        progress: &(dyn Fn(u64, u64) + Send + Sync),
    ) -> Result<()> {
        let io = |source| ClientError::Io {
            path: partial.to_owned(),
            source,
        };
        if have == total && total > 0 {
            return Ok(());
        }
        let mut builder = self.request(Method::GET, path);
        if have > 0 {
            builder = builder.header(header::RANGE, format!("bytes={have}-"));
        }
        let response = check(builder.send().await?).await?;
        let append = response.status() == StatusCode::PARTIAL_CONTENT;
        let mut file = tokio::fs::OpenOptions::new()
            .create(true)
            .write(true)
            .append(append)
            .truncate(!append)
            .open(partial)
            .await
            .map_err(io)?;
        let mut written = if append { have } else { 0 };
        let mut body = response.bytes_stream();
        while let Some(chunk) = body.next().await {
            let chunk = chunk?;
            file.write_all(&chunk).await.map_err(io)?;
            written += chunk.len() as u64;
            progress(written, total);
        }
        file.flush().await.map_err(io)?;
        Ok(())
    }

    // ---- operations ----

    /// `GET /readyz`: whether the server's database and object store answer.
    pub async fn ready(&self) -> Result<Health> {
        self.json(self.http.get(format!("{}/readyz", self.base)))
            .await
    }
}

/// The wait before retry number `failures` of an upload: `retry_delay` doubling, at most 10 s.
fn retry_delay(options: &UploadOptions, failures: u32) -> Duration {
    options
        .retry_delay
        .saturating_mul(1 << failures.min(5))
        .min(Duration::from_secs(10))
}

/// Whether an upload failure is worth resuming after (network, 5xx, offset conflict,
/// checksum mismatch of the chunk in transit).
fn resumable(error: &ClientError) -> bool {
    error.is_network()
        || matches!(
            error.code(),
            Some("offset_mismatch" | "checksum_mismatch" | "upload_locked")
        )
}

/// Turns an error status into [`ClientError`], parsing a problem document when there is one.
async fn check(response: Response) -> Result<Response> {
    let status = response.status();
    if status.is_success() {
        return Ok(response);
    }
    let is_problem = header_str(response.headers(), header::CONTENT_TYPE.as_str())
        .is_some_and(|kind| kind.starts_with(crate::PROBLEM_JSON));
    let body = response.text().await.unwrap_or_default();
    if is_problem && let Ok(problem) = serde_json::from_str::<Problem>(&body) {
        return Err(ClientError::Problem(Box::new(problem)));
    }
    Err(ClientError::Status {
        status: status.as_u16(),
        body: body.chars().take(500).collect(),
    })
}

fn header_str<'a>(headers: &'a HeaderMap<HeaderValue>, name: &str) -> Option<&'a str> {
    headers.get(name).and_then(|value| value.to_str().ok())
}

fn parse_offset(headers: &HeaderMap<HeaderValue>) -> Result<u64> {
    header_str(headers, tus::UPLOAD_OFFSET)
        .and_then(|value| value.parse().ok())
        .ok_or_else(|| ClientError::Protocol("answer has no valid Upload-Offset".into()))
}

/// Percent-encodes one path segment (an artifact name may contain `/`).
fn encode_segment(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for byte in text.bytes() {
        if byte.is_ascii_alphanumeric() || matches!(byte, b'-' | b'.' | b'_' | b'~') {
            out.push(byte as char);
        } else {
            out.push_str(&format!("%{byte:02X}"));
        }
    }
    out
}

/// Hex SHA-256 of a file, read in 1 MiB pieces.
pub async fn sha256_file(path: &Path) -> Result<String> {
    let io = |source| ClientError::Io {
        path: path.to_owned(),
        source,
    };
    let mut file = tokio::fs::File::open(path).await.map_err(io)?;
    let mut hasher = sha2::Sha256::new();
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let read = file.read(&mut buffer).await.map_err(io)?;
        if read == 0 {
            break;
        }
        hasher.update(&buffer[..read]);
    }
    Ok(hex::encode(hasher.finalize()))
}
