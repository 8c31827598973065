//! `evaluate`: scores a succeeded rectify job against the truth of a simulated capture, a
//! static ground capture of the same site, or both (DESIGN §4 step 8), as `flyscan eval
//! RESULTS [--truth CAPTURE/truth] --capture CAPTURE [--reference STATIC]` does, through
//! [`flyscan_pipeline::eval_run::evaluate_and_plot`]. Params [`flyscan_api::EvaluateParams`]:
//! `{"job": "<rectify job>", "captures"?: [the capture, by default the job's own],
//! "reference"?: "<static capture>", "max_points"?: n}`. The capture's `truth/` is used when
//! it has one; without it the reference is required. Stage `evaluate` downloads the results,
//! the capture and the reference and writes metrics.json, the histograms, the distance
//! pictures, evaluation.html and the 3D viewer's files of the method's evaluated points with
//! each one's error (`viewer/evaluated.lod.*`: against the truth where the capture has one,
//! else the signed distance to the reference's surface); stage `publish` makes those
//! artifacts (the rectify job's own files stay with that job). A registration onto the reference that is not trusted fails the
//! job with code `reference_not_trusted` and the reason.

use crate::kinds;
use crate::{ClaimedJob, JobFailure, JobKind, StageContext};
use bytes::Bytes;
use flyscan_api::{EvaluateParams, JobParams};
use flyscan_pipeline::eval_run::{EvalRequest, evaluate_and_plot};
use flyscan_store::{CaptureId, JobId};
use std::path::PathBuf;

/// The viewer's cloud of an evaluation (`viewer/evaluated.lod.*`): the method's evaluated
/// points, each with its error (against the truth where the capture has one, else its signed
/// distance to the reference's surface).
pub const EVALUATED_CLOUD: &str = "evaluated";

/// The `evaluate` kind.
#[derive(Debug, Clone, Copy)]
pub struct Evaluate;

fn params(job: &ClaimedJob) -> Result<EvaluateParams, JobFailure> {
    let p: EvaluateParams = kinds::params(job)?;
    if p.captures.len() > 1 {
        return Err(JobFailure::permanent(
            "invalid_params",
            format!(
                "evaluate takes at most one capture, got {}",
                p.captures.len()
            ),
        ));
    }
    Ok(p)
}

fn results_dir(ctx: &StageContext) -> PathBuf {
    ctx.workdir.join("results")
}

/// What stage `evaluate` computed: the metrics and the files to publish (its checkpoint
/// stages them, with the metrics as the summary).
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct Done {
    metrics: serde_json::Value,
    files: Vec<String>,
}

async fn run(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let p = params(&ctx.job)?;
    let results = results_dir(ctx);
    let rectified = kinds::download_results(ctx, JobId(p.job), &results, (0.0, 0.3)).await?;
    let rectified = ClaimedJob::read(rectified)?;
    let Some(JobParams::Rectify(theirs)) = &rectified.typed else {
        return Err(JobFailure::permanent(
            "invalid_params",
            format!("job {} is a {} job, not rectify", p.job, rectified.kind),
        ));
    };
    let capture_id = match p.captures.first() {
        Some(id) => *id,
        None => kinds::one(&theirs.captures, "rectify", "capture")?,
    };
    let capture = ctx.workdir.join(crate::kind::CAPTURE_DIR);
    kinds::download_capture(ctx, CaptureId(capture_id), &capture, (0.3, 0.6))
        .await?
        .require_clean()?;
    let has_truth = capture.join("truth").is_dir();
    if !has_truth && p.reference.is_none() {
        return Err(JobFailure::permanent(
            "nothing_to_compare",
            format!(
                "capture {capture_id} has no truth/ folder and no reference was given: give \
                 a static capture of the same site as `reference` (or evaluate a simulated \
                 capture uploaded with its truth)"
            ),
        ));
    }
    let reference = match p.reference {
        Some(id) => {
            let dir = ctx.workdir.join("reference");
            kinds::download_capture(ctx, CaptureId(id), &dir, (0.6, 0.7))
                .await?
                .require_clean()?;
            Some(dir)
        }
        None => None,
    };
    let max_points = p.max_points;
    let out = results.clone();
    let done = ctx
        .run_blocking(move |progress, _cancelled| -> Result<Done, JobFailure> {
            progress(0.7);
            let truth = capture.join("truth");
            let e = evaluate_and_plot(&EvalRequest {
                out_dir: &out,
                truth_dir: has_truth.then_some(truth.as_path()),
                capture_dir: Some(&capture),
                reference: reference.as_deref(),
                max_points,
                config: None,
            })?;
            if let Some(why) = e.metrics.reference_refusal() {
                return Err(JobFailure::permanent("reference_not_trusted", why));
            }
            let mut files = e.files;
            if let Some(p) = &e.point_errors {
                files.extend(kinds::write_view(
                    &out,
                    EVALUATED_CLOUD,
                    &p.cloud,
                    Some(&p.error_m),
                )?);
            }
            Ok(Done {
                metrics: serde_json::to_value(&e.metrics)?,
                files,
            })
        })
        .await??;
    let checkpoint = kinds::stage_outputs(
        ctx,
        &results_dir(ctx),
        Some(done.files.as_slice()),
        done.metrics,
    )
    .await?;
    ctx.progress(1.0);
    Ok(checkpoint)
}

#[async_trait::async_trait]
impl JobKind for Evaluate {
    fn name(&self) -> &'static str {
        "evaluate"
    }

    fn stages(&self, job: &ClaimedJob) -> Result<Vec<String>, JobFailure> {
        params(job)?;
        Ok(vec!["evaluate".into(), "publish".into()])
    }

    async fn run_stage(&self, stage: &str, ctx: &StageContext) -> Result<Bytes, JobFailure> {
        match stage {
            "evaluate" => run(ctx).await,
            "publish" => kinds::publish_staged(ctx, "evaluate").await,
            other => Err(JobFailure::permanent(
                "internal",
                format!("evaluate has no stage {other:?}"),
            )),
        }
    }

    async fn finish(&self, ctx: &StageContext) -> Result<serde_json::Value, JobFailure> {
        kinds::staged_summary(ctx, "evaluate").await
    }
}
