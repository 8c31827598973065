//! `calibrate`: the rig's extrinsic from one static capture (DESIGN §4 step 2), as
//! `flyscan calibrate CAPTURE -o rig.json` does. Params [`flyscan_api::CalibrateParams`]:
//! `{"captures": ["<id>"], "config"?: {...}, "refine"?: bool}` (`refine`: start from the
//! extrinsic in the capture's rig.json, `flyscan calibrate --init`). Stage `calibrate`
//! downloads the capture and runs [`flyscan_pipeline::calibrate::run`], which writes `rig.json`
//! with `rig.calibration/` (diagnostics.json, matches.png, overlay.png) beside it and stages
//! them in object storage; stage `publish` makes them artifacts.
//! The rig.json is what a later upload of aerial captures carries.

use crate::kinds;
use crate::{ClaimedJob, JobFailure, JobKind, StageContext};
use bytes::Bytes;
use flyscan_api::CalibrateParams;
use flyscan_pipeline::calibrate::{self, CalibrateRequest};
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::{Config, NoSolution, Verdict};
use flyscan_store::CaptureId;
use std::path::PathBuf;
use std::sync::atomic::Ordering;

/// The `calibrate` kind.
#[derive(Debug, Clone, Copy)]
pub struct Calibrate;

/// The rig file written (and published) by the kind.
pub const RIG_OUTPUT: &str = "rig.json";

fn params(job: &ClaimedJob) -> Result<(CaptureId, Config, bool), JobFailure> {
    let p: CalibrateParams = kinds::params(job)?;
    let capture = kinds::one(&p.captures, "calibrate", "static capture")?;
    let config = kinds::config(&p.config)?;
    Ok((CaptureId(capture), config, p.refine))
}

fn out_dir(ctx: &StageContext) -> PathBuf {
    ctx.workdir.join("out")
}

async fn run(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let (capture_id, config, refine) = params(&ctx.job)?;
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
                let init = match (refine, capture.rig.extrinsic) {
                    (false, _) => None,
                    (true, Some(e)) => Some(e.camera_from_scanner()),
                    (true, None) => {
                        return Err(JobFailure::permanent(
                            "invalid_input",
                            "refine was asked for but the capture's rig.json has no extrinsic",
                        ));
                    }
                };
                if out.exists() {
                    std::fs::remove_dir_all(&out)?;
                }
                std::fs::create_dir_all(&out)?;
                let rig = out.join(RIG_OUTPUT);
                let request = CalibrateRequest {
                    capture: &capture,
                    init: init.as_ref(),
                    output: &rig,
                };
                let verdict = calibrate::run(&request, &config, &|f| {
                    progress(0.1 + 0.85 * f.clamp(0.0, 1.0))
                })?;
                // No solution: the diagnostics folder beside the rig says why.
                let cal = match verdict {
                    Verdict::Solved(run) => run.calibration,
                    Verdict::NoSolution(n) => return Ok(Err(n)),
                };
                if cancelled.load(Ordering::Relaxed) {
                    return Err(kinds::cancelled());
                }
                let (q, t) = cal.extrinsic_camera_scanner.to_wxyz();
                let d = &cal.diagnostics;
                Ok(Ok(serde_json::json!({
                    "rotation_wxyz": q,
                    "translation_m": t,
                    "sigma_rotation_deg": d.sigma_rotation_deg,
                    "sigma_translation_m": d.sigma_translation_m,
                    "matches_after_ransac": d.matches_after_ransac,
                    "residual_rms_deg": d.residual_rms_deg,
                    "warnings": d.warnings,
                })))
            },
        )
        .await??;
    let summary = kinds::summary_or_no_solution(ctx, &written, summary).await?;
    let checkpoint = kinds::stage_outputs(ctx, &out_dir(ctx), None, summary).await?;
    ctx.progress(1.0);
    Ok(checkpoint)
}

#[async_trait::async_trait]
impl JobKind for Calibrate {
    fn name(&self) -> &'static str {
        "calibrate"
    }

    fn stages(&self, job: &ClaimedJob) -> Result<Vec<String>, JobFailure> {
        params(job)?;
        Ok(vec!["calibrate".into(), "publish".into()])
    }

    async fn run_stage(&self, stage: &str, ctx: &StageContext) -> Result<Bytes, JobFailure> {
        match stage {
            "calibrate" => run(ctx).await,
            "publish" => kinds::publish_staged(ctx, "calibrate").await,
            other => Err(JobFailure::permanent(
                "internal",
                format!("calibrate has no stage {other:?}"),
            )),
        }
    }

    async fn finish(&self, ctx: &StageContext) -> Result<serde_json::Value, JobFailure> {
        kinds::staged_summary(ctx, "calibrate").await
    }
}
