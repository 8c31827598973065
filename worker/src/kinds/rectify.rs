//! `rectify`: the rectification pipeline on an uploaded capture (DESIGN §4 steps 3–6).
//! Params `{"captures": ["<id>"]}`, optionally `"config"` (a pipeline config object) and
//! `"baselines": true`. Stage `rectify` downloads the capture into the scratch folder, runs
//! [`flyscan_pipeline::rectify_capture::rectify_capture`] on the blocking pool and writes the
//! output folder exactly as `flyscan rectify` does; stage `publish` uploads every output file as
//! an artifact. Both are idempotent: a rerun replaces what an earlier attempt left.

use crate::kinds::validate::safe_relative;
use crate::{JobFailure, JobKind, StageContext};
use bytes::Bytes;
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::eval_run::run_fitted_baselines;
use flyscan_pipeline::formats::ScanFormat;
use flyscan_pipeline::outputs::{BASELINES_DIR, OutputRequest, write_outputs};
use flyscan_pipeline::rectify_capture::{PipelineConfig, Stage, rectify_capture};
use flyscan_store::{CaptureId, Job};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;

/// The `rectify` kind.
#[derive(Debug, Clone, Copy)]
pub struct Rectify;

#[derive(Debug, Deserialize)]
struct Params {
    captures: Vec<CaptureId>,
    #[serde(default)]
    config: Option<PipelineConfig>,
    #[serde(default)]
    baselines: bool,
}

fn params(job: &Job) -> Result<(CaptureId, PipelineConfig, bool), JobFailure> {
    let bad = |why: String| {
        JobFailure::permanent(
            "invalid_params",
            format!(
                "rectify takes {{\"captures\": [one capture id], \"config\"?: {{...}}}}: {why}"
            ),
        )
    };
    let p: Params = serde_json::from_value(job.params.clone()).map_err(|e| bad(e.to_string()))?;
    match p.captures.as_slice() {
        [one] => Ok((*one, p.config.unwrap_or_default(), p.baselines)),
        other => Err(bad(format!("got {} capture ids", other.len()))),
    }
}

/// Downloads a capture's files into `root`, refusing unsafe paths.
async fn download_capture(
    ctx: &StageContext,
    id: CaptureId,
    root: &Path,
) -> Result<(), JobFailure> {
    let capture = ctx.store.capture_get(id, Some(ctx.job.project_id)).await?;
    tokio::fs::create_dir_all(root).await?;
    let total: u64 = capture.files.iter().map(|f| f.size).sum::<u64>().max(1);
    let mut done = 0u64;
    for f in &capture.files {
        if ctx.is_cancelled() {
            return Err(JobFailure::retryable("cancelled", "cancelled"));
        }
        let rel = safe_relative(&f.path).ok_or_else(|| {
            JobFailure::permanent(
                "invalid_input",
                format!("{}: the path must be relative, without '..'", f.path),
            )
        })?;
        ctx.blob.get_to_file(&f.object_key, &root.join(rel)).await?;
        done += f.size;
        ctx.progress(0.1 * done as f64 / total as f64);
    }
    ctx.log(format!(
        "downloaded {} files ({total} bytes)",
        capture.files.len()
    ));
    Ok(())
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
    download_capture(ctx, capture_id, &root).await?;
    let out = out_dir(ctx);
    let summary = ctx
        .run_blocking(move |progress, cancelled| -> Result<serde_json::Value, JobFailure> {
            let capture = Capture::open(&root)?;
            let Some(extrinsic) = capture.rig.extrinsic else {
                return Err(JobFailure::permanent(
                    "stage",
                    "rig.json has no extrinsic: calibrate the rig first (a calibrate job) or upload a rig.json with one",
                ));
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
                return Err(JobFailure::retryable("cancelled", "cancelled"));
            }
            let mut extra_files = Vec::new();
            if baselines
                && let (Some(tracks), Some(associations)) = (&output.tracks, &output.associations)
            {
                for (kind, result) in run_fitted_baselines(&capture, tracks, associations) {
                    if let Ok(t) = result {
                        extra_files.push((format!("{BASELINES_DIR}/{kind}.tum"), t.to_tum().into_bytes()));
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
        })
        .await??;
    ctx.progress(1.0);
    Ok(Bytes::from(serde_json::to_vec(&summary)?))
}

fn content_type(name: &str) -> &'static str {
    match name.rsplit('.').next() {
        Some("json") => "application/json",
        Some("html") => "text/html",
        Some("png") => "image/png",
        Some("svg") => "image/svg+xml",
        Some("tum") => "text/plain",
        _ => "application/octet-stream",
    }
}

async fn publish(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let out = out_dir(ctx);
    if !out.exists() {
        // Another worker ran `rectify` (its scratch folder is gone): run it again here.
        rectify(ctx).await?;
    }
    let mut files = Vec::new();
    collect_files(&out, &out, &mut files)?;
    files.sort();
    let total = files.len().max(1);
    let mut published = Vec::new();
    for (i, rel) in files.iter().enumerate() {
        let artifact = ctx
            .publish_file(rel, content_type(rel), &out.join(rel))
            .await?;
        published.push(artifact);
        ctx.progress((i + 1) as f64 / total as f64);
    }
    Ok(Bytes::from(serde_json::to_vec(&published)?))
}

fn collect_files(root: &Path, dir: &Path, out: &mut Vec<String>) -> Result<(), JobFailure> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_dir() {
            collect_files(root, &path, out)?;
        } else if let Ok(rel) = path.strip_prefix(root) {
            out.push(rel.to_string_lossy().replace('\\', "/"));
        }
    }
    Ok(())
}

#[async_trait::async_trait]
impl JobKind for Rectify {
    fn name(&self) -> &'static str {
        "rectify"
    }

    fn stages(&self, job: &Job) -> Result<Vec<String>, JobFailure> {
        params(job)?;
        Ok(vec!["rectify".into(), "publish".into()])
    }

    async fn run_stage(&self, stage: &str, ctx: &StageContext) -> Result<Bytes, JobFailure> {
        match stage {
            "rectify" => rectify(ctx).await,
            "publish" => publish(ctx).await,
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
