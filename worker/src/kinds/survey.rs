//! `survey`: one child `rectify` job per aerial capture, then one alignment of all their
//! results and of the survey's static captures (DESIGN §6), and each rectified capture
//! measured against every static one. Params [`flyscan_api::SurveyParams`]: `{"captures":
//! [two or more, at least one aerial], "config"?: {rectify settings}, "align"?: {"voxel"?,
//! "route"?, "config"?}, "trajectory"?: "path of each aerial capture's TUM trajectory"}`
//! (given: every child rectifies with its capture's file there, no motion is estimated).
//! Stages:
//! - `fanout` creates a child per aerial capture (parent = the survey, idempotency key
//!   `survey-<id>-<index>`, so a rerun finds the same ones); checkpoint: every capture in
//!   order with its child's id (none for a static capture).
//! - `wait` looks at the children. Any failed (or cancelled by someone else): the survey
//!   fails with the child's reason and the other children are cancelled. All succeeded: done.
//!   Otherwise it returns [`JobFailure::waiting`]: the runner parks the survey
//!   (`Store::job_wait`) without holding a worker, and the store makes it claimable again
//!   the moment a child finishes (or after [`Survey::recheck`] at the latest).
//! - `align` downloads every child's results and the static captures and aligns them in
//!   capture order ([`super::align::align_folders`]).
//! - `evaluate` compares each rectified capture with each static capture
//!   ([`flyscan_pipeline::eval_run::compare_output_with_reference`]: the distance to the
//!   ground scan's local surface, or the reason the registration was not trusted) into
//!   `evaluation/<aerial>/<static>/`; nothing to do without static captures.
//! - `publish` makes the alignment's and the evaluations' files artifacts, with survey.json
//!   (the children and the evaluations).
//!
//! Cancelling the survey cancels its children (the store does it in the same transaction).

use crate::kinds;
use crate::{ClaimedJob, JobFailure, JobKind, StageContext};
use bytes::Bytes;
use flyscan_api::{JobParams, RectifyParams, SurveyParams};
use flyscan_store::{JobCancel, JobCreate, JobId, JobState};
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

/// One capture of a survey, as checkpointed: an aerial one with its child rectify job, a
/// static one without.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Child {
    capture: uuid::Uuid,
    #[serde(default)]
    job: Option<JobId>,
}

fn params(job: &ClaimedJob) -> Result<SurveyParams, JobFailure> {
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
        let found = ctx
            .store
            .capture_get(flyscan_store::CaptureId(*capture), Some(ctx.job.project_id))
            .await?;
        if found.kind == "static" {
            ctx.log(format!(
                "capture {capture} is static: aligned and compared with, not rectified"
            ));
            children.push(Child {
                capture: *capture,
                job: None,
            });
            continue;
        }
        let child = JobParams::Rectify(RectifyParams {
            captures: vec![*capture],
            config: p.config.clone(),
            baselines: false,
            trajectory: p.trajectory.clone(),
        });
        let mut create = JobCreate::typed(ctx.job.project_id, &child);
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
            job: Some(created.job.id),
        });
        ctx.progress((i + 1) as f64 / p.captures.len() as f64);
    }
    if children.iter().all(|c| c.job.is_none()) {
        return Err(JobFailure::permanent(
            "invalid_params",
            "a survey needs at least one aerial capture to rectify (all are static: use an \
             `align` job)",
        ));
    }
    Ok(Bytes::from(serde_json::to_vec(&children)?))
}

async fn wait(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let all: Vec<Child> = kinds::checkpoint_json(ctx, "fanout").await?;
    // The static captures have no child to wait for.
    let children: Vec<Child> = all.into_iter().filter(|c| c.job.is_some()).collect();
    let mut jobs = Vec::with_capacity(children.len());
    for id in children.iter().filter_map(|c| c.job) {
        jobs.push(ctx.store.job_get(id, Some(ctx.job.project_id)).await?);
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
        let mut failure = JobFailure::permanent(
            code,
            format!(
                "the rectification of capture {} (job {}) {}: {why}",
                child.capture, job.id, job.state
            ),
        );
        // A child without solution: the survey has none either, for the child's reason.
        failure.reason = job.last_error.as_ref().and_then(|e| e.reason.clone());
        return Err(failure);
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

/// Where a survey's capture `i` is downloaded for the alignment: its rectification's results
/// (aerial) or the capture itself (static).
fn input_dir(ctx: &StageContext, i: usize, name: &str) -> std::path::PathBuf {
    ctx.workdir.join("inputs").join(format!("{i:02}-{name}"))
}

async fn capture_name(ctx: &StageContext, capture: uuid::Uuid) -> String {
    match ctx
        .store
        .capture_get(flyscan_store::CaptureId(capture), Some(ctx.job.project_id))
        .await
    {
        Ok(capture) => sanitize(&capture.name),
        Err(_) => capture.to_string(),
    }
}

/// The survey's inputs in this worker's scratch folder, in the order of the captures: each
/// child's rectified results and each static capture, downloaded unless already there (a
/// stage resumed on another worker finds none), reporting progress over `0..share` of the
/// stage.
async fn fetch_inputs(
    ctx: &StageContext,
    children: &[Child],
    share: f64,
) -> Result<Vec<std::path::PathBuf>, JobFailure> {
    let n = children.len().max(1) as f64;
    let mut folders = Vec::new();
    for (i, c) in children.iter().enumerate() {
        let dir = input_dir(ctx, i, &capture_name(ctx, c.capture).await);
        let span = (share * i as f64 / n, share * (i + 1) as f64 / n);
        if !dir.exists() {
            match c.job {
                Some(job) => {
                    kinds::download_results(ctx, job, &dir, span).await?;
                }
                None => {
                    kinds::download_capture(ctx, flyscan_store::CaptureId(c.capture), &dir, span)
                        .await?
                        .require_clean()?;
                }
            }
        }
        folders.push(dir);
    }
    Ok(folders)
}

async fn align(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let p = params(&ctx.job)?;
    let children: Vec<Child> = kinds::checkpoint_json(ctx, "fanout").await?;
    let folders = fetch_inputs(ctx, &children, 0.2).await?;
    let out = kinds::align::out_dir(ctx);
    let summary = kinds::align::align_folders(ctx, folders, &p.align, &out, 0.2).await?;
    // Only the alignment's files: the evaluations land in the same folder later.
    let files: Vec<String> = kinds::list_files(&out)?
        .into_iter()
        .filter(|f| !f.starts_with(&format!("{EVALUATION_DIR}/")))
        .collect();
    let checkpoint = kinds::stage_outputs(ctx, &out, Some(files.as_slice()), summary).await?;
    ctx.progress(1.0);
    Ok(checkpoint)
}

/// The folder of the evaluations among the survey's outputs.
const EVALUATION_DIR: &str = "evaluation";

/// Each rectified capture against each static one; checkpoint: one entry per pair with the
/// registration's verdict and the method's figures, and the files written (staged). It
/// compares the inputs themselves, not the alignment (whose outputs are `align`'s checkpoint):
/// resumed on another worker it downloads the inputs it compares and never aligns again.
async fn evaluate(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let children: Vec<Child> = kinds::checkpoint_json(ctx, "fanout").await?;
    let out = kinds::align::out_dir(ctx);
    std::fs::create_dir_all(&out)?;
    fetch_inputs(ctx, &children, 0.0).await?;
    let mut named = Vec::new();
    for (i, c) in children.iter().enumerate() {
        let name = capture_name(ctx, c.capture).await;
        named.push((c.clone(), input_dir(ctx, i, &name), name));
    }
    let aerial: Vec<_> = named
        .iter()
        .filter(|c| c.0.job.is_some())
        .cloned()
        .collect();
    let statics: Vec<_> = named
        .iter()
        .filter(|c| c.0.job.is_none())
        .cloned()
        .collect();
    if statics.is_empty() {
        let none = serde_json::json!({ "pairs": [], "files": [] });
        return kinds::stage_outputs(ctx, &out, Some(&[]), none).await;
    }
    ctx.log(format!(
        "comparing {} rectified captures with {} static ones",
        aerial.len(),
        statics.len()
    ));
    let out_eval = out.join(EVALUATION_DIR);
    let done = ctx
        .run_blocking(
            move |progress, cancelled| -> Result<serde_json::Value, JobFailure> {
                let mut pairs = Vec::new();
                let mut files = Vec::new();
                let total = (aerial.len() * statics.len()).max(1) as f64;
                let mut k = 0.0;
                for (a, a_dir, a_name) in &aerial {
                    for (s, s_dir, s_name) in &statics {
                        if cancelled.load(std::sync::atomic::Ordering::Relaxed) {
                            return Err(kinds::cancelled());
                        }
                        let rel = format!("{EVALUATION_DIR}/{a_name}/{s_name}");
                        let dir = out_eval.join(a_name).join(s_name);
                        let e = flyscan_pipeline::eval_run::compare_output_with_reference(
                            a_dir, s_dir, &dir,
                        )?;
                        let reference = e.metrics.reference.as_ref();
                        pairs.push(serde_json::json!({
                            "capture": a.capture,
                            "reference": s.capture,
                            "folder": rel,
                            "registration": reference.map(|r| &r.registration),
                            "method": reference.and_then(|r| r.series.get("method")),
                            "refused": e.metrics.reference_refusal(),
                        }));
                        files.extend(e.files.iter().map(|f| format!("{rel}/{f}")));
                        k += 1.0;
                        progress(k / total);
                    }
                }
                Ok(serde_json::json!({ "pairs": pairs, "files": files }))
            },
        )
        .await??;
    let files: Vec<String> = serde_json::from_value(done["files"].clone())?;
    let checkpoint = kinds::stage_outputs(ctx, &out, Some(files.as_slice()), done).await?;
    ctx.progress(1.0);
    Ok(checkpoint)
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

/// survey.json, then the files `align` and `evaluate` staged (on any worker: nothing is
/// computed again).
async fn publish(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let evaluations: serde_json::Value = kinds::staged_summary(ctx, "evaluate").await?;
    let children = ctx.checkpoint("wait").await?;
    let doc: serde_json::Value = serde_json::from_slice(&children)?;
    let text = serde_json::to_vec_pretty(&serde_json::json!({
        "children": doc,
        "evaluations": evaluations["pairs"],
    }))?;
    let survey = ctx
        .publish_bytes(SURVEY_FILE, "application/json", Bytes::from(text))
        .await?;
    kinds::publish_stages(ctx, &["align", "evaluate"], vec![survey]).await
}

#[async_trait::async_trait]
impl JobKind for Survey {
    fn name(&self) -> &'static str {
        "survey"
    }

    fn stages(&self, job: &ClaimedJob) -> Result<Vec<String>, JobFailure> {
        params(job)?;
        Ok(["fanout", "wait", "align", "evaluate", "publish"]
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
            "evaluate" => evaluate(ctx).await,
            "publish" => publish(ctx).await,
            other => Err(JobFailure::permanent(
                "internal",
                format!("survey has no stage {other:?}"),
            )),
        }
    }

    async fn finish(&self, ctx: &StageContext) -> Result<serde_json::Value, JobFailure> {
        let children: serde_json::Value = kinds::checkpoint_json(ctx, "wait").await?;
        let alignment: serde_json::Value = kinds::staged_summary(ctx, "align").await?;
        let evaluations: serde_json::Value = kinds::staged_summary(ctx, "evaluate").await?;
        Ok(serde_json::json!({
            "children": children,
            "alignment": alignment,
            "evaluations": evaluations["pairs"],
        }))
    }
}
