//! `survey`: one child `rectify` job per capture, then one alignment of all their results
//! (DESIGN §6). Params [`flyscan_api::SurveyParams`]: `{"captures": [two or more], "config"?:
//! {rectify settings}, "align"?: {"voxel"?, "route"?, "config"?}}`. Stages:
//! - `fanout` creates the children (parent = the survey, idempotency key
//!   `survey-<id>-<index>`, so a rerun finds the same ones); checkpoint: their ids in capture
//!   order.
//! - `wait` looks at the children. Any failed (or cancelled by someone else): the survey
//!   fails with the child's reason and the other children are cancelled. All succeeded: done.
//!   Otherwise it returns [`JobFailure::waiting`]: the runner parks the survey
//!   (`Store::job_wait`) without holding a worker, and the store makes it claimable again
//!   the moment a child finishes (or after [`Survey::recheck`] at the latest).
//! - `align` downloads every child's results and aligns them ([`super::align::align_folders`]);
//!   `publish` makes the alignment's files artifacts, with survey.json (the children).
//!
//! Cancelling the survey cancels its children (the store does it in the same transaction).

use crate::kinds;
use crate::{JobFailure, JobKind, StageContext};
use bytes::Bytes;
use flyscan_api::SurveyParams;
use flyscan_store::{Job, JobCancel, JobCreate, JobId, JobState};
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// The `survey` kind.
#[derive(Debug, Clone, Copy)]
pub struct Survey {
    /// Longest a parked survey waits before looking at its children again (a child's end
    /// wakes it sooner; this bounds a wake-up lost to a race).
    pub recheck: Duration,
}

impl Default for Survey {
    fn default() -> Self {
        Survey {
            recheck: Duration::from_secs(30),
        }
    }
}

/// One child of a survey, as checkpointed.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Child {
    capture: uuid::Uuid,
    job: JobId,
}

fn params(job: &Job) -> Result<SurveyParams, JobFailure> {
    let p: SurveyParams = kinds::params(job)?;
    if p.captures.len() < 2 {
        return Err(JobFailure::permanent(
            "invalid_params",
            format!(
                "a survey needs at least two captures, got {}",
                p.captures.len()
            ),
        ));
    }
    Ok(p)
}

async fn fanout(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let p = params(&ctx.job)?;
    let mut children = Vec::new();
    for (i, capture) in p.captures.iter().enumerate() {
        let mut child_params = serde_json::json!({ "captures": [capture] });
        if let Some(config) = &p.config {
            child_params["config"] = config.clone();
        }
        let mut create = JobCreate::new(ctx.job.project_id, "rectify", child_params);
        create.parent_id = Some(ctx.job.id);
        create.priority = ctx.job.priority;
        create.idempotency_key = Some(format!("survey-{}-{i}", ctx.job.id));
        let created = ctx.store.job_create(create).await?;
        ctx.log(format!(
            "rectify job {} for capture {capture}{}",
            created.job.id,
            if created.created {
                ""
            } else {
                " (created earlier)"
            }
        ));
        children.push(Child {
            capture: *capture,
            job: created.job.id,
        });
        ctx.progress((i + 1) as f64 / p.captures.len() as f64);
    }
    Ok(Bytes::from(serde_json::to_vec(&children)?))
}

async fn wait(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let children: Vec<Child> = kinds::checkpoint_json(ctx, "fanout").await?;
    let mut jobs = Vec::with_capacity(children.len());
    for c in &children {
        jobs.push(ctx.store.job_get(c.job, Some(ctx.job.project_id)).await?);
    }
    let bad = jobs
        .iter()
        .zip(&children)
        .find(|(j, _)| matches!(j.state, JobState::Failed | JobState::Cancelled));
    if let Some((job, child)) = bad {
        let why = match &job.last_error {
            Some(e) => format!("{}: {}", e.code, e.message),
            None => job.state.to_string(),
        };
        for other in jobs.iter().filter(|j| !j.state.is_terminal()) {
            let cancel = ctx
                .store
                .job_cancel(JobCancel {
                    job_id: other.id,
                    project_id: Some(ctx.job.project_id),
                    reason: format!("survey {}: job {} {}", ctx.job.id, job.id, job.state),
                })
                .await;
            if let Err(e) = cancel {
                ctx.log(format!("could not cancel job {}: {e}", other.id));
            }
        }
        let code = if job.state == JobState::Failed {
            "child_failed"
        } else {
            "child_cancelled"
        };
        return Err(JobFailure::permanent(
            code,
            format!(
                "the rectification of capture {} (job {}) {}: {why}",
                child.capture, job.id, job.state
            ),
        ));
    }
    let done = jobs
        .iter()
        .filter(|j| j.state == JobState::Succeeded)
        .count();
    ctx.progress(done as f64 / jobs.len().max(1) as f64);
    if done < jobs.len() {
        return Err(JobFailure::waiting(format!(
            "{done} of {} rectifications done",
            jobs.len()
        )));
    }
    ctx.log(format!("all {} rectifications succeeded", jobs.len()));
    let summary: Vec<serde_json::Value> = jobs
        .iter()
        .zip(&children)
        .map(|(j, c)| serde_json::json!({"capture": c.capture, "job": j.id, "result": j.result}))
        .collect();
    Ok(Bytes::from(serde_json::to_vec(&summary)?))
}

async fn align(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let p = params(&ctx.job)?;
    let children: Vec<Child> = kinds::checkpoint_json(ctx, "fanout").await?;
    let inputs = ctx.workdir.join("inputs");
    let n = children.len().max(1) as f64;
    let mut folders = Vec::new();
    for (i, c) in children.iter().enumerate() {
        let name = match ctx
            .store
            .capture_get(
                flyscan_store::CaptureId(c.capture),
                Some(ctx.job.project_id),
            )
            .await
        {
            Ok(capture) => sanitize(&capture.name),
            Err(_) => c.capture.to_string(),
        };
        let dir = inputs.join(format!("{i:02}-{name}"));
        let span = (0.2 * i as f64 / n, 0.2 * (i + 1) as f64 / n);
        kinds::download_results(ctx, c.job, &dir, span).await?;
        folders.push(dir);
    }
    let out = kinds::align::out_dir(ctx);
    let summary = kinds::align::align_folders(ctx, folders, &p.align, &out, 0.2).await?;
    ctx.progress(1.0);
    Ok(Bytes::from(serde_json::to_vec(&summary)?))
}

/// A capture name as one safe path component.
fn sanitize(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .take(60)
        .collect();
    if s.is_empty() { "capture".into() } else { s }
}

/// The file naming the survey's children among its artifacts.
pub const SURVEY_FILE: &str = "survey.json";

async fn publish(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let out = kinds::align::out_dir(ctx);
    if !out.exists() {
        align(ctx).await?;
    }
    let children = ctx.checkpoint("wait").await?;
    let doc: serde_json::Value = serde_json::from_slice(&children)?;
    let text = serde_json::to_vec_pretty(&serde_json::json!({ "children": doc }))?;
    tokio::fs::write(out.join(SURVEY_FILE), text).await?;
    kinds::publish_dir(ctx, &out).await
}

#[async_trait::async_trait]
impl JobKind for Survey {
    fn name(&self) -> &'static str {
        "survey"
    }

    fn stages(&self, job: &Job) -> Result<Vec<String>, JobFailure> {
        params(job)?;
        Ok(["fanout", "wait", "align", "publish"]
            .map(String::from)
            .to_vec())
    }

    fn recheck(&self) -> Duration {
        self.recheck
    }

    async fn run_stage(&self, stage: &str, ctx: &StageContext) -> Result<Bytes, JobFailure> {
        match stage {
            "fanout" => fanout(ctx).await,
            "wait" => wait(ctx).await,
            "align" => align(ctx).await,
            "publish" => publish(ctx).await,
            other => Err(JobFailure::permanent(
                "internal",
                format!("survey has no stage {other:?}"),
            )),
        }
    }

    async fn finish(&self, ctx: &StageContext) -> Result<serde_json::Value, JobFailure> {
        let children: serde_json::Value = kinds::checkpoint_json(ctx, "wait").await?;
        let alignment: serde_json::Value = kinds::checkpoint_json(ctx, "align").await?;
        Ok(serde_json::json!({ "children": children, "alignment": alignment }))
    }
}
