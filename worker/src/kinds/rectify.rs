//! `rectify`: the rectification pipeline on an uploaded capture (DESIGN §4 steps 3–6).
//! Params `{"captures": ["<id>"]}`, optionally `"config"` (a pipeline config object) and
//! `"baselines": true`. Stage `rectify` downloads the capture into the scratch folder, runs
//! [`flyscan_pipeline::rectify_capture::rectify_capture`] on the blocking pool and writes the
//! output folder exactly as `flyscan rectify` does; stage `publish` uploads every output file as
//! an artifact. Both are idempotent: a rerun replaces what an earlier attempt left.

use crate::kinds;
use crate::{ClaimedJob, JobFailure, JobKind, StageContext};
use bytes::Bytes;
use flyscan_api::RectifyParams;
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::eval_run::run_fitted_baselines;
use flyscan_pipeline::formats::ScanFormat;
use flyscan_pipeline::outputs::{BASELINES_DIR, OutputRequest, write_outputs};
use flyscan_pipeline::rectify_capture::{PipelineConfig, Stage, rectify_capture};
use flyscan_store::CaptureId;
use std::path::PathBuf;
use std::sync::atomic::Ordering;

/// The `rectify` kind.
#[derive(Debug, Clone, Copy)]
pub struct Rectify;

fn params(job: &ClaimedJob) -> Result<(CaptureId, PipelineConfig, bool), JobFailure> {
    let p: RectifyParams = kinds::params(job)?;
    let capture = kinds::one(&p.captures, "rectify", "capture")?;
    let config = kinds::config(&p.config, "rectify")?;
    Ok((CaptureId(capture), config, p.baselines))
}

/// The share of the job stage each pipeline stage takes (downloading is the first 10%), so
/// the reported fraction only grows.
fn stage_span(stage: Stage) -> (f64, f64) {
    match stage {
        Stage::Track => (0.1, 0.5),
        Stage::Associate => (0.5, 0.55),
        Stage::Motion => (0.55, 0.85),
        Stage::Rectify => (0.85, 0.9),
        Stage::Colour => (0.9, 1.0),
    }
}

fn out_dir(ctx: &StageContext) -> PathBuf {
    ctx.workdir.join("out")
}

async fn rectify(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let (capture_id, config, baselines) = params(&ctx.job)?;
    let root = ctx.workdir.join("capture");
    kinds::download_capture(ctx, capture_id, &root, (0.0, 0.1))
        .await?
        .require_clean()?;
    let out = out_dir(ctx);
    let summary = ctx
        .run_blocking(
            move |progress, cancelled| -> Result<serde_json::Value, JobFailure> {
                let capture = Capture::open(&root)?;
                let Some(extrinsic) = capture.rig.extrinsic else {
                    return Err(flyscan_pipeline::Error::rig_needs(
                        flyscan_pipeline::Step::Rectify,
                        "extrinsic",
                        "calibrate the rig first (a calibrate job) or upload a rig.json with one",
                    )
                    .into());
                };
                let output = rectify_capture(
                    &capture,
                    &extrinsic.camera_from_scanner(),
                    None,
                    &config,
                    &|stage, f| {
                        let (start, end) = stage_span(stage);
                        progress(start + (end - start) * f.clamp(0.0, 1.0));
                    },
                )?;
                if cancelled.load(Ordering::Relaxed) {
                    return Err(kinds::cancelled());
                }
                let mut extra_files = Vec::new();
                if baselines
                    && let (Some(tracks), Some(associations)) =
                        (&output.tracks, &output.associations)
                {
                    for (kind, result) in run_fitted_baselines(&capture, tracks, associations) {
                        if let Ok(t) = result {
                            extra_files.push((
                                format!("{BASELINES_DIR}/{kind}.tum"),
                                t.to_tum().into_bytes(),
                            ));
                        }
                    }
                }
                write_outputs(
                    &out,
                    &OutputRequest {
                        capture: &capture,
                        output: &output,
                        config: &config,
                        format: ScanFormat::E57,
                        calibration_source: "rig.json".into(),
                        given_trajectory: None,
                        extra_files,
                    },
                    true,
                )?;
                Ok(serde_json::json!({
                    "points_in": output.rectify.points_in,
                    "points_out": output.rectify.points_out,
                    "timings_s": output.timings,
                    "warnings": output.warnings,
                }))
            },
        )
        .await??;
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
