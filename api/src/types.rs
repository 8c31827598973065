//! The wire types of the flyscan HTTP API: every request and response body, with the serde
//! shape clients see and the utoipa schema the OpenAPI document is generated from.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

/// What a token may do. Ordered: each role includes the ones before it.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Read projects, captures, jobs, artifacts.
    Viewer,
    /// Also upload files, create captures and jobs, cancel and retry jobs.
    Uploader,
    /// Also manage tokens and create projects.
    Admin,
}

impl Role {
    /// True when this role includes `needed`.
    pub fn allows(self, needed: Role) -> bool {
        self >= needed
    }

    /// The wire name (`viewer`, `uploader`, `admin`).
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Uploader => "uploader",
            Role::Admin => "admin",
        }
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Role {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "viewer" => Ok(Role::Viewer),
            "uploader" => Ok(Role::Uploader),
            "admin" => Ok(Role::Admin),
            other => Err(format!("unknown role {other:?} (viewer, uploader, admin)")),
        }
    }
}

/// An RFC 9457 problem document: every error response has this body
/// (`application/problem+json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Problem {
    /// A URI naming the problem type (`about:blank` when only the status matters).
    #[serde(rename = "type", default = "about_blank")]
    pub type_uri: String,
    /// Short human summary of the problem type.
    pub title: String,
    /// The HTTP status code.
    pub status: u16,
    /// Human explanation of this occurrence (never internal details for 5xx).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detail: Option<String>,
    /// The request path this occurrence belongs to.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instance: Option<String>,
    /// Stable machine-readable code (`not_found`, `checksum_mismatch`, ...).
    pub code: String,
    /// Whether the same request may succeed if sent again later.
    pub retryable: bool,
    /// The request id, to find the server's log lines for this occurrence.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub request_id: Option<String>,
    /// Per-item problems (per file of a capture, per field of a request).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub errors: Vec<ItemProblem>,
    /// The limit the request ran into, when a limit refused it (a quota, free disk space, a
    /// cap on connections or event streams).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub limit: Option<ProblemLimit>,
}

/// A limit that refused a request: which one, and its value.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct ProblemLimit {
    /// The limit's name, as the server's configuration calls it (`project_quota_bytes`,
    /// `disk_free_bytes`, `max_connections`, `max_event_streams_per_token`, ...).
    pub name: String,
    /// The limit's value, in the unit its name says (bytes, or a count).
    pub value: u64,
}

fn about_blank() -> String {
    "about:blank".to_owned()
}

/// One problem with one item of a request: a file of a capture, a field.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct ItemProblem {
    /// The item (a file path inside the capture, or a field name).
    pub path: String,
    /// What is wrong with it.
    pub message: String,
}

/// A project: every other resource belongs to exactly one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Project {
    pub id: Uuid,
    pub name: String,
    pub created_at: DateTime<Utc>,
}

/// Answer to `GET /v1/me`: whom the token speaks for, so that a client (the dashboard) shows
/// only the controls the role allows (the API refuses the others anyway).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Me {
    pub project: Project,
    pub role: Role,
    /// The id of the token the request carried.
    pub token_id: Uuid,
}

/// Answer to `POST /v1/signin-codes`: a one-time code that signs a browser in as the token
/// that asked for it, without the token ever being in a URL (`/#signin=<code>`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SignInCode {
    pub code: String,
    /// After this instant the code is refused; it is also refused once used.
    pub expires_at: DateTime<Utc>,
}

/// Answer to `POST /v1/signin-codes/{code}`: the token the code stood for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SignInToken {
    pub token: String,
}

/// Body of `POST /v1/projects`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ProjectCreate {
    /// Unique name, 1–100 characters.
    pub name: String,
}

/// Answer to `POST /v1/projects`: the project and its first admin token (shown once).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ProjectCreated {
    pub project: Project,
    pub token: TokenCreated,
}

/// An API token's public record (the secret is never shown again after creation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TokenInfo {
    pub id: Uuid,
    pub project_id: Uuid,
    pub role: Role,
    pub name: String,
    pub created_at: DateTime<Utc>,
    /// When the token stops working; absent for never.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expires_at: Option<DateTime<Utc>>,
    /// When it last authenticated a request (to the minute); absent if never.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last_used_at: Option<DateTime<Utc>>,
}

/// Body of `POST /v1/tokens`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TokenCreate {
    pub role: Role,
    /// A label for people (who or what uses the token).
    #[serde(default)]
    pub name: String,
    /// Seconds until the token stops working (1 to 10 years' worth); absent for never.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expires_in_s: Option<u64>,
}

/// A new token: `token` is the bearer secret, shown only in this answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TokenCreated {
    pub token: String,
    pub info: TokenInfo,
}

/// A list of tokens of the caller's project.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TokenList {
    pub tokens: Vec<TokenInfo>,
}

/// A list of projects the caller sees (its own).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ProjectList {
    pub projects: Vec<Project>,
}

/// A resumable (tus 1.0) upload, as `GET /v1/uploads/{id}` reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct UploadInfo {
    pub id: Uuid,
    pub project_id: Uuid,
    /// Total size in bytes, declared at creation.
    pub length: u64,
    /// Bytes received and stored so far.
    pub offset: u64,
    /// The file name the client gave in `Upload-Metadata` (`filename`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub filename: Option<String>,
    /// Hex SHA-256 of the whole file: the expected one while running, the verified one when
    /// complete.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sha256: Option<String>,
    /// All bytes received and the whole-file checksum verified.
    pub complete: bool,
    pub created_at: DateTime<Utc>,
    /// When an incomplete upload is deleted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expires_at: Option<DateTime<Utc>>,
}

/// What a capture holds (DESIGN §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum CaptureKind {
    /// Taken from the moving rig: to rectify.
    Aerial,
    /// A ground scan: a reference, and input to calibration.
    Static,
}

impl CaptureKind {
    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            CaptureKind::Aerial => "aerial",
            CaptureKind::Static => "static",
        }
    }
}

/// Where a capture is in its validation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum CaptureState {
    /// An archive capture whose archive the server is still unpacking (after the request
    /// that created it): no files yet. It becomes `open`, or `invalid` if the archive is
    /// refused.
    Unpacking,
    /// Structure checked by the server; the worker's `validate` job reads the content.
    Open,
    /// Content validated: usable by jobs.
    Valid,
    /// Validation found problems: see `problems` and each file's.
    Invalid,
}

/// One file of a capture, by its path inside the capture folder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct CaptureFileRef {
    /// Relative path inside the capture (`rig.json`, `frames/000000.jpg`).
    pub path: String,
    /// A complete upload of the caller's project.
    pub upload_id: Uuid,
}

/// Body of `POST /v1/captures`: either `files` (one upload per file) or `archive` (one
/// upload of a .zip or .tar of the capture folder, unpacked by the server after the request:
/// the capture is `unpacking` until then).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CaptureCreate {
    pub name: String,
    pub kind: CaptureKind,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub files: Vec<CaptureFileRef>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub archive: Option<Uuid>,
}

/// One file of a capture as stored.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct CaptureFile {
    pub path: String,
    pub size: u64,
    /// Hex SHA-256.
    pub sha256: String,
    /// What validation found wrong with this file.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub problems: Vec<String>,
}

/// A capture: a set of files forming one capture folder (DESIGN §3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Capture {
    pub id: Uuid,
    pub project_id: Uuid,
    pub name: String,
    pub kind: CaptureKind,
    pub state: CaptureState,
    pub files: Vec<CaptureFile>,
    /// Problems not tied to one file.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub problems: Vec<String>,
    /// The `validate` job that checks the content, when one was queued.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validate_job: Option<Uuid>,
    pub created_at: DateTime<Utc>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validated_at: Option<DateTime<Utc>>,
}

/// A page of captures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CaptureList {
    pub captures: Vec<Capture>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub next_cursor: Option<String>,
}

/// A job's state (DESIGN §6): `queued → running → succeeded | failed | cancelled`.
/// The one definition of the states: the store keeps jobs in them, the wire reports them.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Waiting for a worker (possibly not before `scheduled_at`, after a retryable failure).
    Queued,
    /// Claimed by a worker that holds a lease on it.
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// True for the states a job never leaves (except by retry).
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }

    /// Every state, in lifecycle order.
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
    ];
}

impl std::fmt::Display for JobState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for JobState {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        JobState::ALL
            .into_iter()
            .find(|state| state.as_str() == s)
            .ok_or_else(|| format!("unknown job state {s:?}"))
    }
}

/// Progress of one stage of a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StageProgress {
    pub name: String,
    /// 0–1, monotonic.
    pub progress: f64,
    /// The stage's output is checkpointed: a later attempt skips it.
    pub checkpointed: bool,
    pub started_at: DateTime<Utc>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub finished_at: Option<DateTime<Utc>>,
}

/// Why a job's last attempt failed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct JobError {
    /// Stable machine code: `invalid_input` (the capture breaks a rule), `invalid_params`,
    /// `unsupported`, `no_solution` (valid data that admits no answer, see `reason`), `io`,
    /// `internal`, `cancelled`, `lease_expired`, ...
    pub code: String,
    /// With `no_solution`: why, as a stable name (`too_few_tracks`, `too_few_solved_frames`,
    /// `uniform_panorama`, `constant_intensity`, `scans_do_not_overlap`, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// For people: what failed and the numbers behind it.
    pub message: String,
    /// Whether another attempt may succeed.
    pub retryable: bool,
}

/// A job and everything known about its progress.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Job {
    pub id: Uuid,
    pub project_id: Uuid,
    /// `rectify`, `calibrate`, `align`, `evaluate`, `survey`, `validate`, ...
    pub kind: String,
    pub state: JobState,
    /// The captures the job reads (`params.captures`).
    pub captures: Vec<Uuid>,
    /// Kind-specific parameters as given at creation, `captures` included.
    #[schema(value_type = Object)]
    pub params: serde_json::Value,
    /// The stage running now (or the last one run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage: Option<String>,
    /// Every stage started so far, in order.
    #[serde(default)]
    pub stages: Vec<StageProgress>,
    /// Overall fraction done, 0–1.
    pub progress: f64,
    /// Attempts started so far.
    pub attempts: u32,
    pub max_attempts: u32,
    /// A cancel was asked for and the worker has not stopped yet.
    pub cancel_requested: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last_error: Option<JobError>,
    /// The kind's summary on success (files are artifacts).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub result: Option<serde_json::Value>,
    /// The job that created this one (a survey's children).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent_id: Option<Uuid>,
    /// Lines in the job's log so far.
    pub log_lines: u64,
    pub created_at: DateTime<Utc>,
    /// Not started before this instant (creation, or the end of a retry backoff).
    pub scheduled_at: DateTime<Utc>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub started_at: Option<DateTime<Utc>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub finished_at: Option<DateTime<Utc>>,
    pub updated_at: DateTime<Utc>,
}

/// Body of `POST /v1/jobs` (send an `Idempotency-Key` header to make retries safe).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobCreate {
    pub kind: String,
    pub captures: Vec<Uuid>,
    /// Per kind: `RectifyParams`, `CalibrateParams`, `AlignParams`, `EvaluateParams`,
    /// `SurveyParams` (without `captures`, which the server fills in).
    #[serde(default = "empty_object")]
    #[schema(value_type = Object)]
    pub params: serde_json::Value,
}

fn empty_object() -> serde_json::Value {
    serde_json::Value::Object(serde_json::Map::new())
}

/// Query of `GET /v1/jobs`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct JobListQuery {
    /// Only jobs in this state.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<JobState>,
    /// Only jobs of this kind.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<String>,
    /// Only children of this job (a survey's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent: Option<Uuid>,
    /// Only jobs that read this capture.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capture: Option<Uuid>,
    /// Only jobs created at or after this instant (RFC 3339).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub created_after: Option<DateTime<Utc>>,
    /// Only jobs created before this instant (RFC 3339).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub created_before: Option<DateTime<Utc>>,
    /// Page size, 1–200 (default 50).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub limit: Option<u32>,
    /// The `next_cursor` of the previous page.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cursor: Option<String>,
}

/// A page of jobs, newest first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobList {
    pub jobs: Vec<Job>,
    /// Pass as `cursor` for the next page; absent on the last page.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub next_cursor: Option<String>,
}

/// Query of `GET /v1/jobs/{id}/log`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct LogQuery {
    /// Line number to read from (the `next_offset` of the previous read).
    #[serde(default)]
    pub offset: u64,
    /// Most lines to return, 1–5000 (default 1000).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub limit: Option<u32>,
}

/// One line of a job's log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LogLine {
    /// 0-based line number.
    pub seq: u64,
    /// The attempt that wrote it.
    pub attempt: u32,
    pub at: DateTime<Utc>,
    pub line: String,
}

/// A piece of a job's log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobLog {
    pub lines: Vec<LogLine>,
    /// Pass as `offset` to read on.
    pub next_offset: u64,
}

/// An output file of a job.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct Artifact {
    /// Relative name (`rectified.e57`, `report/trajectory.svg`).
    pub name: String,
    pub size: u64,
    /// Hex SHA-256 of the content.
    pub sha256: String,
    pub content_type: String,
    pub created_at: DateTime<Utc>,
}

/// The artifacts of one job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ArtifactList {
    pub artifacts: Vec<Artifact>,
}

/// Answer of `/healthz` and `/readyz`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// `ok`, or `unavailable` when a dependency check failed.
    pub status: String,
    /// Per dependency (`database`, `objects`): `ok` or what failed.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub checks: std::collections::BTreeMap<String, String>,
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn roles_are_ordered_by_power() {
        assert!(Role::Admin.allows(Role::Uploader));
        assert!(Role::Uploader.allows(Role::Viewer));
        assert!(!Role::Viewer.allows(Role::Uploader));
        assert!(!Role::Uploader.allows(Role::Admin));
        assert_eq!("uploader".parse::<Role>(), Ok(Role::Uploader));
        assert!("root".parse::<Role>().is_err());
    }

    #[test]
    fn problem_round_trips_with_type_field() {
        let json = r#"{"type":"about:blank","title":"Not Found","status":404,"code":"not_found","retryable":false}"#;
        let problem: Problem = serde_json::from_str(json).unwrap();
        assert_eq!(problem.status, 404);
        let back = serde_json::to_value(&problem).unwrap();
        assert_eq!(back["type"], "about:blank");
        assert!(back.get("detail").is_none());
    }

    #[test]
    fn job_state_names_round_trip() {
        for state in JobState::ALL {
            assert_eq!(state.as_str().parse::<JobState>(), Ok(state));
            let json = serde_json::to_string(&state).unwrap();
            assert_eq!(json, format!("\"{}\"", state.as_str()));
        }
        assert!(JobState::Cancelled.is_terminal());
        assert!(!JobState::Running.is_terminal());
    }
}
