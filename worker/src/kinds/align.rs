//! `align`: static captures and rectify results brought into the first input's frame
//! (DESIGN §4 step 7), as `flyscan align` does, through
//! [`flyscan_pipeline::align::run()`]. Params [`flyscan_api::AlignParams`]:
//! `{"captures": [static capture ids], "jobs": [succeeded rectify job ids], "voxel"?, "route"?,
//! "config"?}`; the inputs are the captures then the jobs, the first is the frame. Stage
//! `align` downloads every input into the scratch folder and writes merged.e57,
//! transforms.json, diagnostics.json, top_view.png, the 3D viewer's files of the merged
//! cloud (`viewer/merged.lod.*`) and the merged cloud as COPC (`merged.copc.laz`); stage
//! `publish` makes them artifacts.
//! [`align_folders`] is shared with the last step of a `survey`.

use crate::kinds;
use crate::{ClaimedJob, JobFailure, JobKind, StageContext};
use bytes::Bytes;
use flyscan_api::{AlignParams, AlignSettings};
use flyscan_pipeline::align::{self, AlignRequest};
use flyscan_pipeline::{Config, NoSolution, Verdict};
use flyscan_store::{CaptureId, JobId};
use std::path::{Path, PathBuf};

/// The `align` kind.
#[derive(Debug, Clone, Copy)]
pub struct Align;

fn params(job: &ClaimedJob) -> Result<AlignParams, JobFailure> {
    let p: AlignParams = kinds::params(job)?;
    let n = p.captures.len() + p.jobs.len();
    if n < 2 {
        return Err(JobFailure::permanent(
            "invalid_params",
            format!("align needs at least two inputs (captures and jobs), got {n}"),
        ));
    }
    Ok(p)
}

/// The pipeline's settings for a request's.
fn align_config(settings: &AlignSettings) -> Result<Config, JobFailure> {
    let mut config = kinds::config(&settings.config)?;
    config.align.route = settings.route;
    // A rectify result without landmarks.bin (rectified with a given trajectory) names its
    // capture in run.json by another job's scratch folder: never this job's to track again.
    config.align.retrack_missing = false;
    Ok(config)
}

pub(crate) fn out_dir(ctx: &StageContext) -> PathBuf {
    ctx.workdir.join("out")
}

/// Aligns the input folders (rectify outputs, static captures) into `out`, reporting the
/// stage's progress from `start` to 1; returns the summary (per input: name, transform).
pub(crate) async fn align_folders(
    ctx: &StageContext,
    folders: Vec<PathBuf>,
    settings: &AlignSettings,
    out: &Path,
    start: f64,
) -> Result<serde_json::Value, JobFailure> {
    let config = align_config(settings)?;
    let voxel = settings.voxel;
    let written = out.to_path_buf();
    let out = out.to_path_buf();
    ctx.log(format!("aligning {} inputs", folders.len()));
    let summary = ctx
        .run_blocking(
            move |progress,
                  cancelled|
                  -> Result<Result<serde_json::Value, NoSolution>, JobFailure> {
                let verdict = align::run(
                    &AlignRequest {
                        inputs: &folders,
                        guesses: None,
                        config: &config,
                        voxel_m: voxel,
                        output: &out,
                        overwrite: true,
                    },
                    &|phase, f| {
                        let (a, b) = if phase == "load" {
                            (0.0, 0.3)
                        } else {
                            (0.3, 0.95)
                        };
                        progress(start + (1.0 - start) * (a + (b - a) * f.clamp(0.0, 1.0)))
                    },
                )?;
                // No solution: the folder holds the report saying why.
                let mut run = match verdict {
                    Verdict::Solved(run) => run,
                    Verdict::NoSolution(n) => return Ok(Err(n)),
                };
                let merged = std::mem::take(&mut run.merged);
                kinds::write_views(&out, &[("merged", &merged)])?;
                kinds::write_copc(&out, "merged", &merged, cancelled)?;
                drop(merged);
                let scans: Vec<serde_json::Value> = run
                    .inputs
                    .iter()
                    .enumerate()
                    .map(|(k, input)| {
                        let (q, t) = run.alignment.transforms[k].to_wxyz();
                        let pair = run.alignment.pairs[k].as_ref().map(|(_, r)| {
                            serde_json::json!({
                                "route": format!("{:?}", r.route).to_lowercase(),
                                "overlap": r.icp.overlap,
                                "rmse_m": r.icp.rmse_m,
                            })
                        });
                        serde_json::json!({
                            "name": input.cloud.name,
                            "kind": input.kind,
                            "points": input.scan.points.len(),
                            "rotation_wxyz": q,
                            "translation_m": t,
                            "registration": pair,
                        })
                    })
                    .collect();
                Ok(Ok(serde_json::json!({
                    "scans": scans,
                    "timings_s": {"load": run.load_s, "align": run.align_s},
                })))
            },
        )
        .await??;
    kinds::summary_or_no_solution(ctx, &written, summary).await
}

async fn run(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let p = params(&ctx.job)?;
    let inputs = ctx.workdir.join("inputs");
    let n = (p.captures.len() + p.jobs.len()) as f64;
    let mut folders = Vec::new();
    for (i, id) in p.captures.iter().enumerate() {
        let dir = inputs.join(format!("{i:02}-capture-{id}"));
        let span = (0.2 * i as f64 / n, 0.2 * (i + 1) as f64 / n);
        kinds::download_capture(ctx, CaptureId(*id), &dir, span)
            .await?
            .require_clean()?;
        folders.push(dir);
    }
    for (j, id) in p.jobs.iter().enumerate() {
        let i = p.captures.len() + j;
        let dir = inputs.join(format!("{i:02}-job-{id}"));
        let span = (0.2 * i as f64 / n, 0.2 * (i + 1) as f64 / n);
        kinds::download_results(ctx, JobId(*id), &dir, span).await?;
        folders.push(dir);
    }
    let summary = align_folders(ctx, folders, &p.settings(), &out_dir(ctx), 0.2).await?;
    let checkpoint = kinds::stage_outputs(ctx, &out_dir(ctx), None, summary).await?;
    ctx.progress(1.0);
    Ok(checkpoint)
}

#[async_trait::async_trait]
impl JobKind for Align {
    fn name(&self) -> &'static str {
        "align"
    }

    fn stages(&self, job: &ClaimedJob) -> Result<Vec<String>, JobFailure> {
        params(job)?;
        Ok(vec!["align".into(), "publish".into()])
    }

    async fn run_stage(&self, stage: &str, ctx: &StageContext) -> Result<Bytes, JobFailure> {
        match stage {
            "align" => run(ctx).await,
            "publish" => kinds::publish_staged(ctx, "align").await,
            other => Err(JobFailure::permanent(
                "internal",
                format!("align has no stage {other:?}"),
            )),
        }
    }

    async fn finish(&self, ctx: &StageContext) -> Result<serde_json::Value, JobFailure> {
        kinds::staged_summary(ctx, "align").await
    }
}
