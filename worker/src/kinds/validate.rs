//! `validate`: checks an uploaded capture with the pipeline's readers (DESIGN §4 ingest).
//! Params `{"captures": ["<id>"]}` (the service's convention for every kind; `{"capture_id":
//! "<id>"}` also works). Stage `validate` downloads the capture's files into the
//! scratch folder, opens it with `Capture::open`, records the outcome on the capture (problems
//! per file) and checkpoints the diagnostics; stage `report` publishes `diagnostics.json`.
//! The server queues one when a capture's upload completes (the server never runs the
//! pipeline itself).

use crate::kinds::{Downloaded, download_capture};
use crate::{ClaimedJob, JobFailure, JobKind, StageContext};
use bytes::Bytes;
use flyscan_api::ValidateParams;
use flyscan_store::{CaptureId, CaptureValidation};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The `validate` kind.
#[derive(Debug, Clone, Copy)]
pub struct Validate;

#[derive(Debug)]
struct Params {
    capture_id: CaptureId,
}

/// What validation found: the contents of `diagnostics.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diagnostics {
    pub capture_id: CaptureId,
    pub valid: bool,
    /// Problems per file path inside the capture.
    pub file_problems: BTreeMap<String, Vec<String>>,
    /// Problems not tied to one uploaded file (a missing file, a disagreement between files).
    pub problems: Vec<String>,
    pub files: usize,
    pub bytes: u64,
    /// Present when the capture opened.
    pub summary: Option<CaptureSummary>,
    pub seconds: f64,
}

/// Counts of a capture that opened.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaptureSummary {
    pub scan_file: String,
    pub points: usize,
    pub has_intensity: bool,
    pub scan_time_s: Option<[f64; 2]>,
    pub frames: usize,
    pub has_extrinsic: bool,
}

fn params(job: &ClaimedJob) -> Result<Params, JobFailure> {
    let bad = |why: String| {
        JobFailure::permanent(
            "invalid_params",
            format!("validate takes {{\"captures\": [one capture id]}}: {why}"),
        )
    };
    let raw: ValidateParams = crate::kinds::params(job)?;
    let mut ids = raw.captures;
    ids.extend(raw.capture_id);
    match ids.as_slice() {
        [one] => Ok(Params {
            capture_id: CaptureId(*one),
        }),
        _ => Err(bad(format!("got {} capture ids", ids.len()))),
    }
}

/// Splits a pipeline error into (file inside the capture, message).
fn locate(err: &flyscan_pipeline::Error, root: &Path) -> (Option<String>, String) {
    use flyscan_pipeline::Error as E;
    let path = match err {
        E::Io { path, .. } | E::Invalid { path, .. } | E::Unsupported { path, .. } => {
            Some(path.as_path())
        }
        E::Input { .. } | E::Internal(_) | E::RigNeeds { .. } | E::Config { .. } | E::Cancelled => {
            None
        }
    };
    let rel = path
        .and_then(|p| p.strip_prefix(root).ok())
        .map(|p| p.to_string_lossy().replace('\\', "/"))
        .filter(|p| !p.is_empty());
    let message = err.to_string();
    let message = message
        .strip_prefix(&format!("{}: ", root.display()))
        .map(str::to_string)
        .unwrap_or_else(|| message.replace(&format!("{}/", root.display()), ""));
    (rel, message)
}

#[async_trait::async_trait]
impl JobKind for Validate {
    fn name(&self) -> &'static str {
        "validate"
    }

    fn stages(&self, job: &ClaimedJob) -> Result<Vec<String>, JobFailure> {
        params(job)?;
        Ok(vec!["validate".into(), "report".into()])
    }

    async fn run_stage(&self, stage: &str, ctx: &StageContext) -> Result<Bytes, JobFailure> {
        match stage {
            "validate" => validate(ctx).await,
            "report" => {
                let diagnostics = ctx.checkpoint("validate").await?;
                let artifact = ctx
                    .publish_bytes("diagnostics.json", "application/json", diagnostics)
                    .await?;
                ctx.progress(1.0);
                Ok(Bytes::from(serde_json::to_vec(&artifact)?))
            }
            other => Err(JobFailure::permanent(
                "internal",
                format!("validate has no stage {other:?}"),
            )),
        }
    }

    async fn finish(&self, ctx: &StageContext) -> Result<serde_json::Value, JobFailure> {
        let d: Diagnostics = serde_json::from_slice(&ctx.checkpoint("validate").await?)?;
        let problems = d.problems.len() + d.file_problems.values().map(Vec::len).sum::<usize>();
        Ok(serde_json::json!({
            "capture_id": d.capture_id,
            "valid": d.valid,
            "problems": problems,
            "summary": d.summary,
        }))
    }
}

async fn validate(ctx: &StageContext) -> Result<Bytes, JobFailure> {
    let started = std::time::Instant::now();
    let p = params(&ctx.job)?;
    let root = ctx.workdir.join(crate::kind::CAPTURE_DIR);
    // Downloading is the first half of the stage.
    let Downloaded {
        capture,
        mut file_problems,
    } = download_capture(ctx, p.capture_id, &root, (0.0, 0.5)).await?;
    let mut problems = Vec::new();
    let summary = if file_problems.is_empty() {
        let dir = root.clone();
        // A static rig does not move: its frames may be taken at any time. An aerial capture is
        // there to be rectified: its scan must be dated and its frames taken during it.
        let aerial = capture.kind == "aerial";
        let opened = ctx
            .run_blocking(move |_progress, _cancel| {
                let c = flyscan_pipeline::capture::Capture::open(&dir)?;
                if aerial {
                    flyscan_pipeline::rectify::check_rectifiable(&c)?;
                }
                Ok::<_, flyscan_pipeline::Error>(c)
            })
            .await?;
        match opened {
            Ok(c) => Some(CaptureSummary {
                scan_file: c
                    .scan_path
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                points: c.scan.len(),
                has_intensity: c.scan.intensity.is_some(),
                scan_time_s: c.scan.time_range().map(|(a, b)| [a, b]),
                frames: c.frames.len(),
                has_extrinsic: c.rig.extrinsic.is_some(),
            }),
            Err(e) => {
                let (file, message) = locate(&e, &root);
                ctx.log(format!("invalid capture: {message}"));
                match file {
                    Some(file) if capture.files.iter().any(|f| f.path == file) => {
                        file_problems.entry(file).or_default().push(message)
                    }
                    _ => problems.push(message),
                }
                None
            }
        }
    } else {
        None
    };
    let valid = summary.is_some() && problems.is_empty() && file_problems.is_empty();
    ctx.store
        .capture_validation_set(CaptureValidation {
            capture_id: capture.id,
            file_problems: file_problems.clone(),
            problems: problems.clone(),
        })
        .await?;
    let diagnostics = Diagnostics {
        capture_id: capture.id,
        valid,
        file_problems,
        problems,
        files: capture.files.len(),
        bytes: capture.files.iter().map(|f| f.size).sum(),
        summary,
        seconds: started.elapsed().as_secs_f64(),
    };
    ctx.progress(1.0);
    Ok(Bytes::from(serde_json::to_vec_pretty(&diagnostics)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_are_located_relative_to_the_capture() {
        let root = Path::new("/tmp/w/capture");
        let e = flyscan_pipeline::Error::invalid(root.join("frames/000003.jpg"), "does not decode");
        let (file, msg) = locate(&e, root);
        assert_eq!(file.as_deref(), Some("frames/000003.jpg"));
        assert_eq!(msg, "frames/000003.jpg: does not decode");
        let e = flyscan_pipeline::Error::invalid(root, "no scan file");
        let (file, msg) = locate(&e, root);
        assert_eq!(file, None);
        assert_eq!(msg, "no scan file");
    }
}
