//! `flyscan align` as one library call, shared by the command and the service's `align` and
//! `survey` jobs: load every input, align them into the first one's frame (multiway for three
//! or more), and write the output folder (merged cloud, transforms, diagnostics with timings,
//! top view, and the multiway report).

use super::inputs::{LoadedScan, load_input};
use super::output::{diagnostics_json, write_alignment};
use super::{Alignment, align_multiway, align_scans};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::outputs::{write_folder, write_no_solution_files};
use crate::pose::{Input, Pose, Reference};
use crate::scan::Scan;
use crate::verdict::{NoSolution, Verdict};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What to align and where the result goes.
#[derive(Debug, Clone)]
pub struct AlignRequest<'a> {
    /// Rectify output folders, static capture folders or scan files; the first is the frame.
    pub inputs: &'a [PathBuf],
    /// An initial transform per input (into the first one's frame): ICP alone refines them.
    pub guesses: Option<&'a [Pose<Reference, Input>]>,
    /// The whole configuration: `align`, and `track` / `associate` for inputs without
    /// stored landmarks.
    pub config: &'a Config,
    /// Thin the merged cloud to one point per voxel of this edge, metres.
    pub voxel_m: Option<f64>,
    pub output: &'a Path,
    /// Replace a non-empty output folder.
    pub overwrite: bool,
}

/// The loaded inputs, their alignment and how long each part took.
#[derive(Debug, Clone)]
pub struct AlignRun {
    pub inputs: Vec<LoadedScan>,
    pub alignment: Alignment,
    pub load_s: f64,
    pub align_s: f64,
    /// The files written.
    pub files: Vec<PathBuf>,
    /// The merged cloud as written, for the caller's other forms of it.
    pub merged: Scan,
}

/// Loads, aligns and writes. `progress(phase, fraction)` reports `load` then `align`.
pub fn run(
    request: &AlignRequest<'_>,
    progress: &(dyn Fn(&str, f64) + Sync),
) -> Result<Verdict<AlignRun>> {
    request.config.validate()?;
    if request.inputs.len() < 2 {
        return Err(Error::input(
            "request",
            format!(
                "align needs at least two inputs, got {}",
                request.inputs.len()
            ),
        ));
    }
    if let Some(v) = request.voxel_m
        && !(v.is_finite() && v > 0.0)
    {
        return Err(Error::input(
            "request",
            format!("the voxel must be a positive length in metres, got {v}"),
        ));
    }
    if let Some(g) = request.guesses
        && g.len() != request.inputs.len()
    {
        return Err(Error::input(
            "request",
            format!(
                "{} initial transforms for {} inputs",
                g.len(),
                request.inputs.len()
            ),
        ));
    }
    let started = Instant::now();
    let mut inputs = Vec::with_capacity(request.inputs.len());
    for (i, path) in request.inputs.iter().enumerate() {
        let loaded = load_input(path, request.config)?;
        tracing::info!(
            scan = %loaded.cloud.name, kind = ?loaded.kind, points = loaded.scan.points.len(),
            landmarks = loaded.cloud.landmarks.as_ref().map_or(0, Vec::len), "loaded"
        );
        inputs.push(loaded);
        progress("load", (i + 1) as f64 / request.inputs.len() as f64);
    }
    let load_s = started.elapsed().as_secs_f64();
    let clouds: Vec<_> = inputs.iter().map(|i| i.cloud.clone()).collect();
    let started = Instant::now();
    // Three scans or more: every pair and the joint solve; two: the pair as it is.
    let align = if clouds.len() >= 3 {
        align_multiway
    } else {
        align_scans
    };
    let alignment = match align(&clouds, request.guesses, &request.config.align, &|f| {
        progress("align", f)
    })? {
        Verdict::Solved(a) => a,
        Verdict::NoSolution(n) => {
            let n = with_inputs(n, &inputs, load_s);
            write_folder(request.output, request.overwrite, |dir| {
                std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
                write_no_solution_files(dir, "flyscan alignment", &n, Some(request.config))
            })?;
            return Ok(Verdict::NoSolution(n));
        }
    };
    let align_s = started.elapsed().as_secs_f64();
    let mut diagnostics = diagnostics_json(&inputs, &alignment);
    if let Some(obj) = diagnostics.as_object_mut() {
        obj.insert(
            "timings_s".into(),
            serde_json::json!({ "load": load_s, "align": align_s }),
        );
    }
    let (files, merged) = write_alignment(
        request.output,
        &inputs,
        &alignment,
        request.config,
        request.voxel_m,
        &diagnostics,
        request.overwrite,
    )?;
    Ok(Verdict::Solved(AlignRun {
        inputs,
        alignment,
        load_s,
        align_s,
        files,
        merged,
    }))
}

/// A no solution's diagnostics with what was loaded: every input's name, kind, points and
/// landmarks, the load time, and the alignment's own diagnostics under `align`.
fn with_inputs(n: NoSolution, inputs: &[LoadedScan], load_s: f64) -> NoSolution {
    let scans: Vec<serde_json::Value> = inputs
        .iter()
        .map(|input| {
            serde_json::json!({
                "name": input.cloud.name,
                "kind": input.kind,
                "points": input.scan.points.len(),
                "landmarks": input.cloud.landmarks.as_ref().map(Vec::len),
                "landmark_source": input.landmark_source,
            })
        })
        .collect();
    let doc = serde_json::json!({
        "scans": scans,
        "timings_s": { "load": load_s },
        "align": n.diagnostics,
    });
    n.with_diagnostics(&doc)
}
