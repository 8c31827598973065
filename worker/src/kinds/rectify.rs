//! `rectify`: the rectification pipeline on an uploaded capture (DESIGN §4 steps 3–6).
//! Params `{"captures": ["<id>"]}`, optionally `"config"` (the configuration root, as
//! `flyscan rectify --config` reads it) and `"baselines": true`. Stage `rectify` downloads the
//! capture into the scratch folder, runs [`flyscan_pipeline::rectify::run`] on the blocking
//! pool and writes the output folder exactly as `flyscan rectify` does; stage `publish` uploads
//! every output file as an artifact. Both are idempotent: a rerun replaces what an earlier
//! attempt left. When the capture admits no solution, stage `rectify` publishes the folder
//! that says so (report.html with the verdict, diagnostics.json) and fails the job with code
//! `no_solution` and the reason.

use crate::kinds;
use crate::{ClaimedJob, JobFailure, JobKind, StageContext};
use bytes::Bytes;
use flyscan_api::RectifyParams;
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::formats::ScanFormat;
use flyscan_pipeline::outputs::{OutputRequest, write_no_solution, write_outputs};
use flyscan_pipeline::rectify::{self, ExtrinsicSource, RectifyRequest, Stage};
use flyscan_pipeline::{Config, NoSolution, Verdict};
use flyscan_store::CaptureId;
use std::path::PathBuf;
use std::sync::atomic::Ordering;

/// The `rectify` kind.
#[derive(Debug, Clone, Copy)]
pub struct Rectify;

fn params(job: &ClaimedJob) -> Result<(CaptureId, Config, bool), JobFailure> {
    let p: RectifyParams = kinds::params(job)?;
    let capture = kinds::one(&p.captures, "rectify", "capture")?;
    let config = kinds::config(&p.config)?;
    Ok((CaptureId(capture), config, p.baselines))
}

/// The share of the job stage each pipeline stage takes (downloading is the first 10%), so
/// the reported fraction only grows.
fn stage_span(stage: Stage) -> (f64, f64) {
    match stage {
        Stage::Calibrate => (0.1, 0.1),
        Stage::Track => (0.1, 0.5),
        Stage::Associate => (0.5, 0.55),
        Stage::Motion => (0.55, 0.8),
        Stage::Rectify => (0.8, 0.85),
        Stage::Colour => (0.85, 0.9),
        Stage::Baselines => (0.9, 1.0),
    }
}

fn out_dir(ctx: &StageContext) -> PathBuf {
    ctx.workdir.join("out")
}

async fn rectify(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let (capture_id, config, baselines) = params(&ctx.job)?;
    let root = ctx.workdir.join(crate::kind::CAPTURE_DIR);
    kinds::download_capture(ctx, capture_id, &root, (0.0, 0.1))
        .await?
        .require_clean()?;
    let out = out_dir(ctx);
    let written = out.clone();
    let summary = ctx
        .run_blocking(
            move |progress,
                  cancelled|
                  -> Result<Result<serde_json::Value, NoSolution>, JobFailure> {
                let capture = Capture::open(&root)?;
                let request = RectifyRequest {
                    capture: &capture,
                    extrinsic: ExtrinsicSource::Rig,
                    trajectory: None,
                    baselines,
                };
                let verdict = rectify::run(&request, &config, &|stage, f| {
                    let (start, end) = stage_span(stage);
                    progress(start + (end - start) * f.clamp(0.0, 1.0));
                })?;
                let output = match verdict {
                    Verdict::Solved(output) => output,
                    Verdict::NoSolution(n) => {
                        write_no_solution(&out, &capture, &n, &config, true)?;
                        return Ok(Err(n));
                    }
                };
                if cancelled.load(Ordering::Relaxed) {
                    return Err(kinds::cancelled());
                }
                write_outputs(
                    &out,
                    &OutputRequest {
                        capture: &capture,
                        output: &output,
                        config: &config,
                        format: ScanFormat::E57,
                        given_trajectory: None,
                    },
                    true,
                )?;
                Ok(Ok(serde_json::json!({
                    "points_in": output.rectify.points_in,
                    "points_out": output.rectify.points_out,
                    "timings_s": output.timings,
                    "warnings": output.warnings,
                })))
            },
        )
        .await??;
    let summary = match summary {
        Ok(summary) => summary,
        Err(no_solution) => {
            ctx.log(format!("no solution: {no_solution}"));
            kinds::publish_dir(ctx, &written).await?;
            return Err(no_solution.into());
        }
    };
    ctx.progress(1.0);
    Ok(Bytes::from(serde_json::to_vec(&summary)?))
}

#[async_trait::async_trait]
impl JobKind for Rectify {
    fn name(&self) -> &'static str {
        "rectify"
    }

    fn stages(&self, job: &ClaimedJob) -> Result<Vec<String>, JobFailure> {
        params(job)?;
        Ok(vec!["rectify".into(), "publish".into()])
    }

    async fn run_stage(&self, stage: &str, ctx: &StageContext) -> Result<Bytes, JobFailure> {
        match stage {
            "rectify" => rectify(ctx).await,
            // Another worker may have run `rectify` (its scratch folder is gone): run it again.
            "publish" => kinds::publish_output(ctx, &out_dir(ctx), rectify(ctx)).await,
            other => Err(JobFailure::permanent(
                "internal",
                format!("rectify has no stage {other:?}"),
            )),
        }
    }

    async fn finish(&self, ctx: &StageContext) -> Result<serde_json::Value, JobFailure> {
        let summary: serde_json::Value = serde_json::from_slice(&ctx.checkpoint("rectify").await?)?;
        Ok(summary)
    }
}
