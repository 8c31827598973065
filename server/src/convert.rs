//! Store records to wire types: the one place the database's shape meets the API's.

use flyscan_api as api;
use flyscan_store as store;

pub fn project(p: store::Project) -> api::Project {
    api::Project {
        id: p.id.0,
        name: p.name,
        created_at: p.created_at,
    }
}

pub fn token(t: store::Token) -> api::TokenInfo {
    api::TokenInfo {
        id: t.id.0,
        project_id: t.project_id.0,
        role: t.role,
        name: t.label,
        created_at: t.created_at,
        expires_at: t.expires_at,
        last_used_at: t.last_used_at,
    }
}

pub fn upload(u: &store::Upload) -> api::UploadInfo {
    let complete = u.state == store::UploadState::Completed;
    api::UploadInfo {
        id: u.id.0,
        project_id: u.project_id.0,
        length: u.length,
        offset: u.offset,
        filename: u.metadata.get(flyscan_api::tus::META_FILENAME).cloned(),
        sha256: if complete {
            u.sha256.clone()
        } else {
            u.metadata.get(flyscan_api::tus::META_SHA256).cloned()
        },
        complete,
        created_at: u.created_at,
        expires_at: (!complete).then_some(u.expires_at),
    }
}

/// A capture kind from its stored text (unknown text reads as aerial, the common case).
pub fn capture_kind(kind: &str) -> api::CaptureKind {
    match kind {
        "static" => api::CaptureKind::Static,
        _ => api::CaptureKind::Aerial,
    }
}

pub fn capture(c: store::Capture) -> api::Capture {
    api::Capture {
        id: c.id.0,
        project_id: c.project_id.0,
        name: c.name,
        kind: capture_kind(&c.kind),
        state: match c.state {
            store::CaptureState::Unpacking => api::CaptureState::Unpacking,
            store::CaptureState::Open => api::CaptureState::Open,
            store::CaptureState::Valid => api::CaptureState::Valid,
            store::CaptureState::Invalid => api::CaptureState::Invalid,
        },
        files: c
            .files
            .into_iter()
            .map(|f| api::CaptureFile {
                path: f.path,
                size: f.size,
                sha256: f.sha256,
                problems: f.problems,
            })
            .collect(),
        problems: c.problems,
        validate_job: c.validate_job.map(|j| j.0),
        created_at: c.created_at,
        validated_at: c.validated_at,
    }
}

/// The capture ids a job's params name.
pub fn job_captures(params: &serde_json::Value) -> Vec<uuid::Uuid> {
    params
        .get(api::CAPTURES)
        .and_then(|v| v.as_array())
        .map(|items| {
            items
                .iter()
                .filter_map(|v| v.as_str().and_then(|s| s.parse().ok()))
                .collect()
        })
        .unwrap_or_default()
}

pub fn job(j: store::Job) -> api::Job {
    api::Job {
        id: j.id.0,
        project_id: j.project_id.0,
        kind: j.kind,
        state: j.state,
        captures: job_captures(&j.params),
        params: j.params,
        stage: j.stage,
        stages: j
            .stages
            .into_iter()
            .map(|s| api::StageProgress {
                name: s.name,
                progress: s.fraction,
                checkpointed: s.checkpoint_key.is_some(),
                started_at: s.started_at,
                finished_at: s.finished_at,
            })
            .collect(),
        progress: j.progress,
        attempts: u32::try_from(j.attempt).unwrap_or(0),
        max_attempts: u32::try_from(j.max_attempts).unwrap_or(0),
        cancel_requested: j.cancel_requested,
        last_error: j.last_error.map(|e| api::JobError {
            code: e.code,
            reason: e.reason,
            message: e.message,
            retryable: e.retryable,
        }),
        result: j.result,
        parent_id: j.parent_id.map(|p| p.0),
        log_lines: u64::try_from(j.log_lines).unwrap_or(0),
        created_at: j.created_at,
        scheduled_at: j.scheduled_at,
        started_at: j.started_at,
        finished_at: j.finished_at,
        updated_at: j.updated_at,
    }
}

pub fn artifact(a: store::Artifact) -> api::Artifact {
    api::Artifact {
        name: a.name,
        size: a.size,
        sha256: a.sha256,
        content_type: a.content_type,
        created_at: a.created_at,
    }
}
