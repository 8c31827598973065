//! The job kinds this worker runs, each a [`crate::JobKind`] over the pipeline's public API
//! (the same calls as the matching `flyscan` command), chosen by the job's typed params
//! ([`builtin`]), and what they share: taking the kind's variant of
//! [`flyscan_api::JobParams`], downloading a capture's files or a finished job's
//! artifacts into the scratch folder, and publishing an output folder as artifacts.
//!
//! Every pipeline kind has a compute stage (download, run on the blocking pool, write the
//! output folder in the scratch folder, upload its files as staged objects; its checkpoint is
//! a [`Staged`]: a JSON summary and the staged files) and a `publish` stage (every staged file
//! becomes an artifact). The scratch folder lives for one attempt, but the checkpoint holds
//! the outputs, so a `publish` resumed on another worker publishes them without computing
//! anything again.

pub mod align;
pub mod calibrate;
pub mod evaluate;
pub mod rectify;
pub mod survey;
pub mod validate;

use crate::{ClaimedJob, JobFailure, JobKind, Registry, StageContext, StagedFile};
use bytes::Bytes;
use flyscan_api::{
    AlignParams, CalibrateParams, EvaluateParams, JobParams, RectifyParams, SurveyParams,
    ValidateParams,
};
use flyscan_pipeline::Config;
use flyscan_store::{Capture, CaptureId, JobId, JobState};
use serde::de::DeserializeOwned;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// Every kind the `flyscan worker` runs: the service's, and no other.
pub fn default_registry() -> Registry {
    Registry::service()
}

/// The kind that runs a job with these params.
pub fn builtin(params: &JobParams) -> Arc<dyn JobKind> {
    match params {
        JobParams::Validate(_) => Arc::new(validate::Validate),
        JobParams::Rectify(_) => Arc::new(rectify::Rectify),
        JobParams::Calibrate(_) => Arc::new(calibrate::Calibrate),
        JobParams::Align(_) => Arc::new(align::Align),
        JobParams::Evaluate(_) => Arc::new(evaluate::Evaluate),
        JobParams::Survey(_) => Arc::new(survey::Survey::default()),
    }
}

/// A kind's own variant of [`JobParams`].
pub(crate) trait Variant: Clone {
    /// These params, when `params` is this kind's.
    fn of(params: &JobParams) -> Option<&Self>;
}

macro_rules! variant {
    ($($ty:ty => $variant:ident),* $(,)?) => {$(
        impl Variant for $ty {
            fn of(params: &JobParams) -> Option<&Self> {
                match params {
                    JobParams::$variant(p) => Some(p),
                    _ => None,
                }
            }
        }
    )*};
}

variant!(
    RectifyParams => Rectify,
    CalibrateParams => Calibrate,
    AlignParams => Align,
    EvaluateParams => Evaluate,
    SurveyParams => Survey,
    ValidateParams => Validate,
);

/// The job's typed params as its kind's variant `T` (read once, when the job was claimed); a
/// permanent `invalid_params` failure when the job is of another kind.
pub(crate) fn params<T: Variant>(job: &ClaimedJob) -> Result<T, JobFailure> {
    job.typed.as_ref().and_then(T::of).cloned().ok_or_else(|| {
        JobFailure::permanent(
            "invalid_params",
            format!("a {} job does not have these params", job.kind),
        )
    })
}

/// A job's settings object (`config`) as the pipeline's configuration root, checked as a
/// whole (defaults when absent): a bad setting fails the job before any stage runs.
pub(crate) fn config(value: &Option<serde_json::Value>) -> Result<Config, JobFailure> {
    match value {
        None => Ok(Config::default()),
        Some(v) => Config::from_json(v.clone()).map_err(JobFailure::from),
    }
}

/// Exactly one id in a list, or an `invalid_params` failure.
pub(crate) fn one<T: Copy>(ids: &[T], kind: &str, what: &str) -> Result<T, JobFailure> {
    match ids {
        [one] => Ok(*one),
        other => Err(JobFailure::permanent(
            "invalid_params",
            format!("{kind} takes one {what}, got {}", other.len()),
        )),
    }
}

/// The failure a stage returns when it notices a cancel (the runner confirms the cancel).
pub(crate) fn cancelled() -> JobFailure {
    JobFailure::retryable("cancelled", "cancelled")
}

/// A capture downloaded into a folder, with what was wrong with its files.
#[derive(Debug)]
pub(crate) struct Downloaded {
    pub capture: Capture,
    /// Problems per file path (unsafe path, size other than the upload recorded).
    pub file_problems: BTreeMap<String, Vec<String>>,
}

impl Downloaded {
    /// The capture, or a permanent `invalid_input` failure listing the files' problems.
    pub fn require_clean(self) -> Result<Capture, JobFailure> {
        if self.file_problems.is_empty() {
            return Ok(self.capture);
        }
        let list: Vec<String> = self
            .file_problems
            .iter()
            .map(|(f, p)| format!("{f}: {}", p.join("; ")))
            .collect();
        Err(JobFailure::permanent(
            "invalid_input",
            format!("capture {}: {}", self.capture.id, list.join(", ")),
        ))
    }
}

/// Downloads every file of a capture of the job's project into `root`, reporting the stage's
/// progress from `span.0` to `span.1` by bytes. Unsafe paths are skipped and reported.
pub(crate) async fn download_capture(
    ctx: &StageContext,
    id: CaptureId,
    root: &Path,
    span: (f64, f64),
) -> Result<Downloaded, JobFailure> {
    let capture = ctx.store.capture_get(id, Some(ctx.job.project_id)).await?;
    tokio::fs::create_dir_all(root).await?;
    let mut file_problems: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let total: u64 = capture.files.iter().map(|f| f.size).sum::<u64>().max(1);
    let mut done = 0u64;
    for f in &capture.files {
        if ctx.is_cancelled() {
            return Err(cancelled());
        }
        let rel = match flyscan_layout::relative_path(&f.path) {
            Ok(rel) => rel,
            Err(why) => {
                file_problems
                    .entry(f.path.clone())
                    .or_default()
                    .push(why.to_string());
                continue;
            }
        };
        let size = ctx
            .blob
            .get_to_file(&f.object_key, &root.join(&rel))
            .await?;
        if size != f.size {
            file_problems
                .entry(f.path.clone())
                .or_default()
                .push(format!(
                    "stored object has {size} bytes, the upload recorded {}",
                    f.size
                ));
        }
        done += f.size;
        ctx.progress(span.0 + (span.1 - span.0) * done as f64 / total as f64);
    }
    ctx.log(format!(
        "downloaded capture {} ({} files, {} bytes)",
        capture.id,
        capture.files.len(),
        total
    ));
    Ok(Downloaded {
        capture,
        file_problems,
    })
}

/// Downloads the artifacts of a succeeded job of the job's project into `root` (a rectify
/// job's: a rectify output folder `align` and `eval` read), less its COPC files. Progress as
/// above.
pub(crate) async fn download_results(
    ctx: &StageContext,
    job_id: JobId,
    root: &Path,
    span: (f64, f64),
) -> Result<flyscan_store::Job, JobFailure> {
    let job = ctx.store.job_get(job_id, Some(ctx.job.project_id)).await?;
    if job.state != JobState::Succeeded {
        return Err(JobFailure::permanent(
            "invalid_input",
            format!(
                "job {job_id} is {}: only a succeeded job has results",
                job.state
            ),
        ));
    }
    // A COPC file is the cloud again, for other viewers: no step reads it back.
    let artifacts: Vec<_> = ctx
        .store
        .artifact_list(job_id)
        .await?
        .into_iter()
        .filter(|a| {
            !a.name
                .ends_with(flyscan_pipeline::formats::copc::COPC_SUFFIX)
        })
        .collect();
    tokio::fs::create_dir_all(root).await?;
    let total: u64 = artifacts.iter().map(|a| a.size).sum::<u64>().max(1);
    let mut done = 0u64;
    for a in &artifacts {
        if ctx.is_cancelled() {
            return Err(cancelled());
        }
        let rel = flyscan_layout::relative_path(&a.name).map_err(|why| {
            JobFailure::permanent(
                "invalid_input",
                format!("job {job_id}: artifact name {:?}: {why}", a.name),
            )
        })?;
        ctx.blob.get_to_file(&a.object_key, &root.join(rel)).await?;
        done += a.size;
        ctx.progress(span.0 + (span.1 - span.0) * done as f64 / total as f64);
    }
    ctx.log(format!(
        "downloaded the results of job {job_id} ({} files)",
        artifacts.len()
    ));
    Ok(job)
}

/// The media type of an output file, by extension.
pub(crate) fn content_type(name: &str) -> &'static str {
    match name.rsplit('.').next() {
        Some("json") => "application/json",
        Some("html") => "text/html",
        Some("png") => "image/png",
        Some("svg") => "image/svg+xml",
        Some("tum") => "text/plain",
        _ => "application/octet-stream",
    }
}

/// Relative `/`-separated paths of the files under `dir`, sorted.
pub(crate) fn list_files(dir: &Path) -> Result<Vec<String>, JobFailure> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<String>) -> std::io::Result<()> {
        for entry in std::fs::read_dir(dir)? {
            let path = entry?.path();
            if path.is_dir() {
                walk(root, &path, out)?;
            } else if let Ok(rel) = path.strip_prefix(root) {
                out.push(rel.to_string_lossy().replace('\\', "/"));
            }
        }
        Ok(())
    }
    let mut files = Vec::new();
    walk(dir, dir, &mut files)?;
    files.sort();
    Ok(files)
}

/// Publishes the given files of `dir` (relative paths) as artifacts under the same names;
/// the checkpoint is the list of artifacts.
pub(crate) async fn publish_files(
    ctx: &StageContext,
    dir: &Path,
    files: &[String],
) -> Result<Bytes, JobFailure> {
    let total = files.len().max(1);
    let mut published = Vec::new();
    for (i, rel) in files.iter().enumerate() {
        if ctx.is_cancelled() {
            return Err(cancelled());
        }
        let artifact = ctx
            .publish_file(rel, content_type(rel), &dir.join(rel))
            .await?;
        published.push(artifact);
        ctx.progress((i + 1) as f64 / total as f64);
    }
    ctx.log(format!("published {} artifacts", published.len()));
    Ok(Bytes::from(serde_json::to_vec(&published)?))
}

/// The checkpoint of a compute stage: its summary and its output files, already in object
/// storage, so that `publish` needs neither the scratch folder nor the computation.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub(crate) struct Staged<T> {
    pub summary: T,
    pub outputs: Vec<StagedFile>,
}

/// Ends a compute stage: uploads the given files of `dir` (every file under it when `None`)
/// as staged objects and answers the checkpoint holding them with `summary`.
pub(crate) async fn stage_outputs<T: serde::Serialize>(
    ctx: &StageContext,
    dir: &Path,
    files: Option<&[String]>,
    summary: T,
) -> Result<Bytes, JobFailure> {
    let files = match files {
        Some(files) => files.to_vec(),
        None => list_files(dir)?,
    };
    let mut outputs = Vec::with_capacity(files.len());
    for rel in &files {
        if ctx.is_cancelled() {
            return Err(cancelled());
        }
        outputs.push(
            ctx.stage_file(rel, content_type(rel), &dir.join(rel))
                .await?,
        );
    }
    ctx.log(format!("staged {} output files", outputs.len()));
    Ok(Bytes::from(serde_json::to_vec(&Staged {
        summary,
        outputs,
    })?))
}

/// The `publish` stage of a kind whose compute stage `stage` ended with [`stage_outputs`]:
/// every staged file becomes an artifact, on whichever worker runs it. The checkpoint is the
/// list of artifacts.
pub(crate) async fn publish_staged(ctx: &StageContext, stage: &str) -> Result<Bytes, JobFailure> {
    publish_stages(ctx, &[stage], Vec::new()).await
}

/// [`publish_staged`] over the staged files of several stages, after artifacts the stage
/// published itself (`published`).
pub(crate) async fn publish_stages(
    ctx: &StageContext,
    stages: &[&str],
    mut published: Vec<flyscan_store::Artifact>,
) -> Result<Bytes, JobFailure> {
    let mut outputs = Vec::new();
    for stage in stages {
        let staged: Staged<serde::de::IgnoredAny> = checkpoint_json(ctx, stage).await?;
        outputs.extend(staged.outputs);
    }
    let total = outputs.len().max(1);
    for (i, file) in outputs.iter().enumerate() {
        if ctx.is_cancelled() {
            return Err(cancelled());
        }
        published.push(ctx.publish_staged(file).await?);
        ctx.progress((i + 1) as f64 / total as f64);
    }
    ctx.log(format!("published {} artifacts", published.len()));
    Ok(Bytes::from(serde_json::to_vec(&published)?))
}

/// The summary in the checkpoint of a compute stage that ended with [`stage_outputs`].
pub(crate) async fn staged_summary<T: DeserializeOwned>(
    ctx: &StageContext,
    stage: &str,
) -> Result<T, JobFailure> {
    let staged: Staged<T> = checkpoint_json(ctx, stage).await?;
    Ok(staged.summary)
}

/// A compute stage's summary, or its no solution: then the folder `written` (the report saying
/// why) is published at once and the job fails with the verdict's reason.
pub(crate) async fn summary_or_no_solution(
    ctx: &StageContext,
    written: &Path,
    summary: Result<serde_json::Value, flyscan_pipeline::NoSolution>,
) -> Result<serde_json::Value, JobFailure> {
    match summary {
        Ok(summary) => Ok(summary),
        Err(no_solution) => {
            ctx.log(format!("no solution: {no_solution}"));
            publish_dir(ctx, written).await?;
            Err(no_solution.into())
        }
    }
}

/// Publishes every file under `dir`.
pub(crate) async fn publish_dir(ctx: &StageContext, dir: &Path) -> Result<Bytes, JobFailure> {
    let files = list_files(dir)?;
    publish_files(ctx, dir, &files).await
}

/// The folder of an output folder that holds the 3D viewer's level-of-detail files
/// (`viewer/<cloud>.lod.json` and `.lod.bin`, [`flyscan_pipeline::lod`]).
pub(crate) const VIEWER_DIR: &str = "viewer";

/// Writes the viewer's files of each named cloud into `out/viewer/`, so the dashboard opens
/// them by HTTP Range without downloading a whole cloud.
pub(crate) fn write_views(
    out: &Path,
    clouds: &[(&str, &flyscan_pipeline::scan::Scan)],
) -> Result<(), JobFailure> {
    for (stem, scan) in clouds {
        write_view(out, stem, scan, None)?;
    }
    Ok(())
}

/// Writes the viewer's files of one cloud, with each point's error (metres) when given, into
/// `out/viewer/`, and returns their names relative to `out` (none for an empty cloud).
pub(crate) fn write_view(
    out: &Path,
    stem: &str,
    scan: &flyscan_pipeline::scan::Scan,
    error_m: Option<&[f32]>,
) -> Result<Vec<String>, JobFailure> {
    if scan.is_empty() {
        return Ok(Vec::new());
    }
    let config = flyscan_pipeline::lod::LodConfig::default();
    let index = flyscan_pipeline::lod::write_lod_files(
        &out.join(VIEWER_DIR),
        stem,
        scan,
        error_m,
        &config,
    )?;
    Ok(vec![
        format!("{VIEWER_DIR}/{stem}.lod.json"),
        format!("{VIEWER_DIR}/{}", index.data),
    ])
}

/// Writes the COPC file of a cloud named `stem` into `out` (`<stem>.copc.laz`,
/// [`flyscan_pipeline::formats::copc`]), so QGIS, PDAL and Potree open the same result as the
/// dashboard; nothing for an empty cloud. Stops early once the job is cancelled.
pub(crate) fn write_copc(
    out: &Path,
    stem: &str,
    scan: &flyscan_pipeline::scan::Scan,
    cancelled: &std::sync::atomic::AtomicBool,
) -> Result<(), JobFailure> {
    use flyscan_pipeline::formats::copc;
    if scan.is_empty() {
        return Ok(());
    }
    copc::write(&out.join(copc::copc_file_name(stem)), scan, &|| {
        flow_of(cancelled)
    })?;
    Ok(())
}

/// What the pipeline's progress callbacks answer for a job's cancel flag: stop once it is set.
pub(crate) fn flow_of(
    cancelled: &std::sync::atomic::AtomicBool,
) -> flyscan_pipeline::progress::Flow {
    use flyscan_pipeline::progress::{GO_ON, STOP};
    if cancelled.load(std::sync::atomic::Ordering::Relaxed) {
        STOP
    } else {
        GO_ON
    }
}

/// A stage's checkpoint read back as JSON.
pub(crate) async fn checkpoint_json<T: DeserializeOwned>(
    ctx: &StageContext,
    stage: &str,
) -> Result<T, JobFailure> {
    let bytes = ctx.checkpoint(stage).await?;
    serde_json::from_slice(&bytes).map_err(|e| {
        JobFailure::permanent(
            "internal",
            format!("the checkpoint of {stage:?} does not read back: {e}"),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_worker_runs_the_service_kinds_and_no_other() {
        let mut names = JobParams::KINDS.map(String::from).to_vec();
        names.sort();
        assert_eq!(default_registry().names(), names);
        assert!(!default_registry().names().contains(&"noop".to_string()));
    }

    #[test]
    fn each_kind_is_chosen_by_its_params() {
        for kind in JobParams::KINDS {
            let params = serde_json::json!({"job": uuid::Uuid::nil()});
            let params = if kind == "evaluate" {
                params
            } else {
                serde_json::json!({})
            };
            let typed = JobParams::from_stored(kind, &params)
                .and_then(Result::ok)
                .unwrap_or_else(|| panic!("{kind} params"));
            assert_eq!(builtin(&typed).name(), kind);
        }
    }

    #[test]
    fn output_files_have_media_types() {
        assert_eq!(content_type("a/b.json"), "application/json");
        assert_eq!(content_type("merged.e57"), "application/octet-stream");
        assert_eq!(content_type("top_view.png"), "image/png");
    }
}
