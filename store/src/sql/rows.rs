//! Database rows as sqlx decodes them (one struct per table, generic over the backend through
//! `FromRow`), and their conversion into the public records.

use crate::clock::from_ms;
use crate::error::{Result, StoreError};
use crate::types::*;
use std::str::FromStr;

fn parse<T: FromStr>(what: &str, s: &str) -> Result<T>
where
    T::Err: std::fmt::Display,
{
    s.parse()
        .map_err(|e| StoreError::Corrupt(format!("{what} {s:?}: {e}")))
}

/// A UUID column (an id) read back.
pub(crate) fn parse_id(s: &str) -> Result<uuid::Uuid> {
    parse("id", s)
}

fn json<T: serde::de::DeserializeOwned>(what: &str, s: &str) -> Result<T> {
    serde_json::from_str(s).map_err(|e| StoreError::Corrupt(format!("{what}: {e}")))
}

fn unsigned(what: &str, v: i64) -> Result<u64> {
    u64::try_from(v).map_err(|_| StoreError::Corrupt(format!("{what} is negative ({v})")))
}

/// Converts a size for storage; sizes above i64::MAX are refused as invalid input.
pub(crate) fn signed(what: &str, v: u64) -> Result<i64> {
    i64::try_from(v).map_err(|_| StoreError::Invalid(format!("{what} {v} is too large")))
}

pub(crate) fn to_json<T: serde::Serialize>(v: &T) -> String {
    // Serialising our own plain types cannot fail (no maps with non-string keys).
    serde_json::to_string(v).unwrap_or_else(|_| "null".to_string())
}

#[derive(sqlx::FromRow)]
pub(crate) struct ProjectRow {
    id: String,
    name: String,
    created_at: i64,
}

impl ProjectRow {
    pub(crate) fn into_project(self) -> Result<Project> {
        Ok(Project {
            id: parse("project id", &self.id)?,
            name: self.name,
            created_at: from_ms(self.created_at),
        })
    }
}

#[derive(sqlx::FromRow)]
pub(crate) struct TokenRow {
    id: String,
    project_id: String,
    role: String,
    label: String,
    created_at: i64,
    revoked_at: Option<i64>,
    expires_at: Option<i64>,
    last_used_at: Option<i64>,
}

impl TokenRow {
    pub(crate) fn into_token(self) -> Result<Token> {
        Ok(Token {
            id: parse("token id", &self.id)?,
            project_id: parse("project id", &self.project_id)?,
            role: parse("role", &self.role)?,
            label: self.label,
            created_at: from_ms(self.created_at),
            revoked_at: self.revoked_at.map(from_ms),
            expires_at: self.expires_at.map(from_ms),
            last_used_at: self.last_used_at.map(from_ms),
        })
    }
}

#[derive(sqlx::FromRow)]
pub(crate) struct PrincipalRow {
    id: String,
    project_id: String,
    project_name: String,
    role: String,
}

impl PrincipalRow {
    pub(crate) fn into_principal(self) -> Result<Principal> {
        Ok(Principal {
            token_id: parse("token id", &self.id)?,
            project_id: parse("project id", &self.project_id)?,
            project_name: self.project_name,
            role: parse("role", &self.role)?,
        })
    }
}

#[derive(sqlx::FromRow)]
pub(crate) struct UploadRow {
    id: String,
    project_id: String,
    state: String,
    length: i64,
    upload_offset: i64,
    metadata: String,
    object_key: String,
    multipart_id: Option<String>,
    checksum_state: Option<Vec<u8>>,
    sha256: Option<String>,
    capture_id: Option<String>,
    file_path: Option<String>,
    created_at: i64,
    updated_at: i64,
    expires_at: i64,
}

#[derive(sqlx::FromRow)]
pub(crate) struct UploadPartRow {
    number: i32,
    etag: String,
    size: i64,
}

impl UploadRow {
    pub(crate) fn into_upload(self, parts: Vec<UploadPartRow>) -> Result<Upload> {
        Ok(Upload {
            id: parse("upload id", &self.id)?,
            project_id: parse("project id", &self.project_id)?,
            state: match self.state.as_str() {
                "active" => UploadState::Active,
                "completed" => UploadState::Completed,
                s => return Err(StoreError::Corrupt(format!("upload state {s:?}"))),
            },
            length: unsigned("upload length", self.length)?,
            offset: unsigned("upload offset", self.upload_offset)?,
            metadata: json("upload metadata", &self.metadata)?,
            object_key: self.object_key,
            multipart_id: self.multipart_id,
            parts: parts
                .into_iter()
                .map(|p| {
                    Ok(UploadPart {
                        number: u32::try_from(p.number)
                            .map_err(|_| StoreError::Corrupt("part number".into()))?,
                        etag: p.etag,
                        size: unsigned("part size", p.size)?,
                    })
                })
                .collect::<Result<_>>()?,
            checksum_state: self.checksum_state,
            sha256: self.sha256,
            capture_id: self
                .capture_id
                .map(|c| parse("capture id", &c))
                .transpose()?,
            file_path: self.file_path,
            created_at: from_ms(self.created_at),
            updated_at: from_ms(self.updated_at),
            expires_at: from_ms(self.expires_at),
        })
    }
}

#[derive(sqlx::FromRow)]
pub(crate) struct CaptureRow {
    id: String,
    project_id: String,
    name: String,
    kind: String,
    state: String,
    problems: String,
    created_at: i64,
    updated_at: i64,
    validated_at: Option<i64>,
    archive_upload_id: Option<String>,
    validate_job_id: Option<String>,
}

#[derive(sqlx::FromRow)]
pub(crate) struct CaptureFileRow {
    path: String,
    object_key: String,
    size: i64,
    sha256: String,
    problems: String,
}

impl CaptureRow {
    pub(crate) fn into_capture(self, files: Vec<CaptureFileRow>) -> Result<Capture> {
        Ok(Capture {
            id: parse("capture id", &self.id)?,
            project_id: parse("project id", &self.project_id)?,
            name: self.name,
            kind: self.kind,
            state: match self.state.as_str() {
                "open" if self.archive_upload_id.is_some() => CaptureState::Unpacking,
                "open" => CaptureState::Open,
                "valid" => CaptureState::Valid,
                "invalid" => CaptureState::Invalid,
                s => return Err(StoreError::Corrupt(format!("capture state {s:?}"))),
            },
            files: files
                .into_iter()
                .map(|f| {
                    Ok(CaptureFile {
                        path: f.path,
                        object_key: f.object_key,
                        size: unsigned("file size", f.size)?,
                        sha256: f.sha256,
                        problems: json("file problems", &f.problems)?,
                    })
                })
                .collect::<Result<_>>()?,
            problems: json("capture problems", &self.problems)?,
            archive_upload: self
                .archive_upload_id
                .map(|u| parse("archive upload id", &u))
                .transpose()?,
            validate_job: self
                .validate_job_id
                .map(|j| parse("validate job id", &j))
                .transpose()?,
            created_at: from_ms(self.created_at),
            updated_at: from_ms(self.updated_at),
            validated_at: self.validated_at.map(from_ms),
        })
    }
}

#[derive(sqlx::FromRow)]
pub(crate) struct JobRow {
    pub(crate) id: String,
    project_id: String,
    pub(crate) kind: String,
    params: String,
    pub(crate) state: String,
    priority: i32,
    pub(crate) attempt: i32,
    max_attempts: i32,
    idempotency_key: Option<String>,
    parent_id: Option<String>,
    worker_id: Option<String>,
    cancel_requested: bool,
    stage: Option<String>,
    progress: f64,
    last_error: Option<String>,
    result: Option<String>,
    created_at: i64,
    scheduled_at: i64,
    started_at: Option<i64>,
    attempted_at: Option<i64>,
    finished_at: Option<i64>,
    lease_expires_at: Option<i64>,
    updated_at: i64,
    version: i64,
    log_lines: i64,
}

#[derive(sqlx::FromRow)]
pub(crate) struct StageRow {
    name: String,
    fraction: f64,
    checkpoint_key: Option<String>,
    started_at: i64,
    finished_at: Option<i64>,
    duration_ms: Option<i64>,
}

impl JobRow {
    pub(crate) fn into_job(self, stages: Vec<StageRow>) -> Result<Job> {
        Ok(Job {
            id: parse("job id", &self.id)?,
            project_id: parse("project id", &self.project_id)?,
            kind: self.kind,
            params: json("job params", &self.params)?,
            state: parse("job state", &self.state)?,
            priority: self.priority,
            attempt: self.attempt,
            max_attempts: self.max_attempts,
            idempotency_key: self.idempotency_key,
            parent_id: self.parent_id.map(|p| parse("parent id", &p)).transpose()?,
            worker_id: self.worker_id,
            cancel_requested: self.cancel_requested,
            stage: self.stage,
            progress: self.progress,
            stages: stages
                .into_iter()
                .map(|s| StageProgress {
                    name: s.name,
                    fraction: s.fraction,
                    checkpoint_key: s.checkpoint_key,
                    started_at: from_ms(s.started_at),
                    finished_at: s.finished_at.map(from_ms),
                    duration: s
                        .duration_ms
                        .map(|ms| std::time::Duration::from_millis(ms.max(0) as u64)),
                })
                .collect(),
            last_error: self.last_error.map(|e| json("job error", &e)).transpose()?,
            result: self.result.map(|r| json("job result", &r)).transpose()?,
            created_at: from_ms(self.created_at),
            scheduled_at: from_ms(self.scheduled_at),
            started_at: self.started_at.map(from_ms),
            attempted_at: self.attempted_at.map(from_ms),
            finished_at: self.finished_at.map(from_ms),
            lease_expires_at: self.lease_expires_at.map(from_ms),
            updated_at: from_ms(self.updated_at),
            version: self.version,
            log_lines: self.log_lines,
        })
    }
}

#[derive(sqlx::FromRow)]
pub(crate) struct LogRow {
    seq: i64,
    attempt: i32,
    at: i64,
    line: String,
}

impl LogRow {
    pub(crate) fn into_line(self) -> LogLine {
        LogLine {
            seq: self.seq,
            attempt: self.attempt,
            at: from_ms(self.at),
            line: self.line,
        }
    }
}

#[derive(sqlx::FromRow)]
pub(crate) struct EventRow {
    seq: i64,
    job_id: String,
    at: i64,
    kind: String,
    data: String,
}

impl EventRow {
    pub(crate) fn into_event(self) -> Result<JobEvent> {
        Ok(JobEvent {
            seq: self.seq,
            job_id: parse("job id", &self.job_id)?,
            at: from_ms(self.at),
            kind: self.kind,
            data: json("event data", &self.data)?,
        })
    }
}

#[derive(sqlx::FromRow)]
pub(crate) struct ArtifactRow {
    job_id: String,
    name: String,
    size: i64,
    sha256: String,
    object_key: String,
    content_type: String,
    created_at: i64,
}

impl ArtifactRow {
    pub(crate) fn into_artifact(self) -> Result<Artifact> {
        Ok(Artifact {
            job_id: parse("job id", &self.job_id)?,
            name: self.name,
            size: unsigned("artifact size", self.size)?,
            sha256: self.sha256,
            object_key: self.object_key,
            content_type: self.content_type,
            created_at: from_ms(self.created_at),
        })
    }
}

#[derive(sqlx::FromRow)]
pub(crate) struct CountRow {
    pub(crate) kind: String,
    pub(crate) state: String,
    pub(crate) n: i64,
}
