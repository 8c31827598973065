//! `rectify`: the rectification pipeline on an uploaded capture (DESIGN §4 steps 3–6).
//! Params `{"captures": ["<id>"]}`, optionally `"config"` (the configuration root, as
//! `flyscan rectify --config` reads it), `"baselines": true` and `"trajectory"` (the path of a
//! TUM trajectory among the capture's files, as `flyscan rectify --trajectory` reads it: the
//! motion is then not estimated). Stage `rectify` downloads the
//! capture into the scratch folder, runs [`flyscan_pipeline::rectify::run`] on the blocking
//! pool, writes the output folder exactly as `flyscan rectify` does, with the 3D viewer's
//! level-of-detail files of the raw and the rectified cloud (`viewer/raw.lod.*`,
//! `viewer/rectified.lod.*`) and the rectified cloud as COPC (`rectified.copc.laz`, for QGIS,
//! PDAL and Potree), and stages its files in object storage; stage `publish` makes
//! every staged file an artifact (on any worker, without the scratch folder). Both are
//! idempotent: a rerun replaces what an earlier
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
use flyscan_pipeline::trajectory::Trajectory;
use flyscan_pipeline::{Config, NoSolution, Verdict};
use flyscan_store::CaptureId;
use std::path::PathBuf;
use std::sync::atomic::Ordering;

/// The `rectify` kind.
#[derive(Debug, Clone, Copy)]
pub struct Rectify;

/// What a rectify job was asked for.
struct Request {
    capture: CaptureId,
    config: Config,
    baselines: bool,
    /// The given trajectory's path among the capture's files.
    trajectory: Option<PathBuf>,
}

fn params(job: &ClaimedJob) -> Result<Request, JobFailure> {
    let p: RectifyParams = kinds::params(job)?;
    let capture = kinds::one(&p.captures, "rectify", "capture")?;
    let config = kinds::config(&p.config)?;
    let trajectory = p
        .trajectory
        .as_deref()
        .map(|path| {
            flyscan_layout::relative_path(path).map_err(|why| {
                JobFailure::permanent("invalid_params", format!("trajectory {path:?}: {why}"))
            })
        })
        .transpose()?;
    Ok(Request {
        capture: CaptureId(capture),
        config,
        baselines: p.baselines,
        trajectory,
    })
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
    let Request {
        capture: capture_id,
        config,
        baselines,
        trajectory,
    } = params(&ctx.job)?;
    let root = ctx.workdir.join(crate::kind::CAPTURE_DIR);
    kinds::download_capture(ctx, capture_id, &root, (0.0, 0.1))
        .await?
        .require_clean()?;
    let trajectory = trajectory.map(|rel| root.join(rel));
    if let Some(path) = &trajectory
        && !path.is_file()
    {
        return Err(JobFailure::permanent(
            "invalid_params",
            format!(
                "capture {capture_id} has no file {} (params.trajectory)",
                path.strip_prefix(&root).unwrap_or(path).display()
            ),
        ));
    }
    let out = out_dir(ctx);
    let written = out.clone();
    let summary = ctx
        .run_blocking(
            move |progress,
                  cancelled|
                  -> Result<Result<serde_json::Value, NoSolution>, JobFailure> {
                let capture = Capture::open(&root)?;
                let given = trajectory
                    .as_deref()
                    .map(Trajectory::read_tum)
                    .transpose()?;
                let request = RectifyRequest {
                    capture: &capture,
                    extrinsic: ExtrinsicSource::Rig,
                    trajectory: given.as_ref(),
                    baselines,
                };
                // The pipeline stops at its next check point once the job is cancelled, so
                // a cancel frees this thread within about one frame's work.
                let verdict = rectify::run(&request, &config, &|stage, f| {
                    let (start, end) = stage_span(stage);
                    progress(start + (end - start) * f.clamp(0.0, 1.0));
                    kinds::flow_of(cancelled)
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
                        given_trajectory: trajectory.as_deref(),
                    },
                    true,
                )?;
                let raw = flyscan_pipeline::lod::raw_view(
                    &capture.scan,
                    &output.extrinsic_camera_scanner,
                );
                kinds::write_views(&out, &[("rectified", &output.rectified), ("raw", &raw)])?;
                kinds::write_copc(&out, "rectified", &output.rectified, cancelled)?;
                Ok(Ok(serde_json::json!({
                    "points_in": output.rectify.points_in,
                    "points_out": output.rectify.points_out,
                    "timings_s": output.timings,
                    "warnings": output.warnings,
                })))
            },
        )
        .await??;
    let summary = kinds::summary_or_no_solution(ctx, &written, summary).await?;
    let checkpoint = kinds::stage_outputs(ctx, &written, None, summary).await?;
    ctx.progress(1.0);
    Ok(checkpoint)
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
            // The outputs are in `rectify`'s checkpoint, whichever worker ran it.
            "publish" => kinds::publish_staged(ctx, "rectify").await,
            other => Err(JobFailure::permanent(
                "internal",
                format!("rectify has no stage {other:?}"),
            )),
        }
    }

    async fn finish(&self, ctx: &StageContext) -> Result<serde_json::Value, JobFailure> {
        kinds::staged_summary(ctx, "rectify").await
    }
}
