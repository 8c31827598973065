//! The files an alignment leaves in its output folder: `merged.e57` (every scan in the first
//! one's frame, optionally voxel-thinned), `transforms.json`, `diagnostics.json`,
//! `top_view.png` and, for a multiway alignment, `multiway.md`. Written into a temporary sibling and renamed into place, like a
//! rectification's outputs, so a failed run leaves nothing half-written.

use super::inputs::LoadedScan;
use super::{Alignment, voxel};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::formats::{ScanFormat, temporary_sibling, write_scan};
use crate::outputs::write_json;
use crate::pose::{Input, Pose, Reference};
use crate::scan::Scan;
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// File names in an alignment output folder.
pub const MERGED_FILE: &str = "merged.e57";
/// Each scan's transform into the first one's frame.
pub const TRANSFORMS_FILE: &str = "transforms.json";
/// Matches, inliers, overlap, residuals, routes and timings.
pub const DIAGNOSTICS_FILE: &str = "diagnostics.json";
/// The scans from above, coloured by source.
pub const TOP_VIEW_FILE: &str = "top_view.png";
/// A multiway alignment's report: every pair (kept or cut, and why), every scan's pose and
/// uncertainty.
pub const MULTIWAY_REPORT_FILE: &str = "multiway.md";

/// One entry of transforms.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScanTransform {
    pub name: String,
    /// `t_first_scan` as a `[w, x, y, z]` quaternion (w ≥ 0)…
    pub rotation_wxyz: [f64; 4],
    /// …and a translation in metres.
    pub translation_m: [f64; 3],
}

/// transforms.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformsFile {
    pub scans: Vec<ScanTransform>,
}

impl TransformsFile {
    /// The file's entries for scans and their transforms.
    pub fn new(names: &[String], transforms: &[Pose<Reference, Input>]) -> Self {
        TransformsFile {
            scans: names
                .iter()
                .zip(transforms)
                .map(|(name, t)| {
                    let (rotation_wxyz, translation_m) = t.to_wxyz();
                    ScanTransform {
                        name: name.clone(),
                        rotation_wxyz,
                        translation_m,
                    }
                })
                .collect(),
        }
    }

    /// Reads transforms.json (also the format of `--guess`).
    pub fn read(path: &Path) -> Result<TransformsFile> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let file: TransformsFile = serde_json::from_str(&text)
            .map_err(|e| Error::invalid(path, format!("not a transforms file: {e}")))?;
        for s in &file.scans {
            let q = s.rotation_wxyz;
            let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !(norm.is_finite() && norm > 1e-6) || s.translation_m.iter().any(|v| !v.is_finite())
            {
                return Err(Error::invalid(
                    path,
                    format!("scan {:?}: not a rigid transform", s.name),
                ));
            }
        }
        Ok(file)
    }

    /// The transforms (`t_first_scan`), in order.
    pub fn poses(&self) -> Vec<Pose<Reference, Input>> {
        self.scans
            .iter()
            .map(|s| Pose::from_wxyz(s.rotation_wxyz, s.translation_m))
            .collect()
    }
}

/// Concatenates scans (already in one frame); an attribute is kept only when every scan
/// has it.
pub fn concat_scans(scans: &[Scan], name: &str) -> Scan {
    fn all<T: Copy>(scans: &[Scan], f: impl Fn(&Scan) -> Option<&Vec<T>>) -> Option<Vec<T>> {
        let mut out = Vec::new();
        for s in scans {
            out.extend_from_slice(f(s)?);
        }
        Some(out)
    }
    Scan {
        name: name.to_string(),
        points: scans
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .collect(),
        intensity: all(scans, |s| s.intensity.as_ref()),
        time_s: all(scans, |s| s.time_s.as_ref()),
        row: None,
        column: None,
        color: all(scans, |s| s.color.as_ref()),
        pose: Isometry3::identity(),
        acquisition_s: None,
    }
}

fn keep(scan: &Scan, idx: &[usize]) -> Scan {
    fn pick<T: Copy>(v: &Option<Vec<T>>, idx: &[usize]) -> Option<Vec<T>> {
        v.as_ref().map(|v| idx.iter().map(|&i| v[i]).collect())
    }
    Scan {
        name: scan.name.clone(),
        points: idx.iter().map(|&i| scan.points[i]).collect(),
        intensity: pick(&scan.intensity, idx),
        time_s: pick(&scan.time_s, idx),
        row: pick(&scan.row, idx),
        column: pick(&scan.column, idx),
        color: pick(&scan.color, idx),
        pose: scan.pose,
        acquisition_s: scan.acquisition_s,
    }
}

/// The merged cloud: every scan moved into the first one's frame, thinned to `voxel_m` when
/// positive.
pub fn merged_scan(inputs: &[LoadedScan], alignment: &Alignment, voxel_m: Option<f64>) -> Scan {
    let moved: Vec<Scan> = inputs
        .iter()
        .zip(&alignment.transforms)
        .map(|(input, t)| {
            let mut s = input.scan.clone();
            s.points = s.points.iter().map(|p| t.transform_array(p)).collect();
            s
        })
        .collect();
    let merged = concat_scans(&moved, "merged");
    match voxel_m {
        Some(v) if v > 0.0 => keep(&merged, &voxel::voxel_thin_indices(&merged.points, v)),
        _ => merged,
    }
}

/// Writes the output folder (created; must not exist or be empty unless `overwrite`).
/// `diagnostics` is written as diagnostics.json, with the whole configuration under `config`.
/// Returns the paths written and the merged cloud, so that a caller writing it in other forms
/// (COPC, the viewer's levels) does not merge the scans again.
pub fn write_alignment(
    out_dir: &Path,
    inputs: &[LoadedScan],
    alignment: &Alignment,
    config: &Config,
    voxel_m: Option<f64>,
    diagnostics: &serde_json::Value,
    overwrite: bool,
) -> Result<(Vec<PathBuf>, Scan)> {
    if out_dir.exists() {
        let empty = std::fs::read_dir(out_dir)
            .map_err(|e| Error::io(out_dir, e))?
            .next()
            .is_none();
        if !empty && !overwrite {
            return Err(Error::invalid(
                out_dir,
                "the output folder exists and is not empty (use --overwrite)",
            ));
        }
    }
    let staging = temporary_sibling(out_dir);
    let result = (|| -> Result<(Vec<String>, Scan)> {
        if staging.exists() {
            std::fs::remove_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
        }
        std::fs::create_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
        let merged = merged_scan(inputs, alignment, voxel_m);
        write_scan(&staging.join(MERGED_FILE), &merged, ScanFormat::E57)?;
        let names: Vec<String> = inputs.iter().map(|i| i.cloud.name.clone()).collect();
        write_json(
            &staging.join(TRANSFORMS_FILE),
            &TransformsFile::new(&names, &alignment.transforms),
        )?;
        let mut diag = diagnostics.clone();
        if let Some(obj) = diag.as_object_mut() {
            obj.insert(
                "config".into(),
                serde_json::to_value(config).unwrap_or_default(),
            );
        }
        write_json(&staging.join(DIAGNOSTICS_FILE), &diag)?;
        let moved: Vec<Vec<[f64; 3]>> = inputs
            .iter()
            .zip(&alignment.transforms)
            .map(|(input, t)| {
                let step = (input.scan.points.len() / 200_000).max(1);
                input
                    .scan
                    .points
                    .iter()
                    .step_by(step)
                    .map(|p| t.transform_array(p))
                    .collect()
            })
            .collect();
        let refs: Vec<&[[f64; 3]]> = moved.iter().map(Vec::as_slice).collect();
        let png = super::picture::top_view_png(&refs, 1024)?;
        crate::formats::write_atomically(&staging.join(TOP_VIEW_FILE), &png)?;
        let mut written = vec![
            MERGED_FILE.into(),
            TRANSFORMS_FILE.into(),
            DIAGNOSTICS_FILE.into(),
            TOP_VIEW_FILE.into(),
        ];
        if let Some(m) = &alignment.multiway {
            crate::formats::write_atomically(
                &staging.join(MULTIWAY_REPORT_FILE),
                super::report::multiway_report(m).as_bytes(),
            )?;
            written.push(MULTIWAY_REPORT_FILE.into());
        }
        Ok((written, merged))
    })();
    let (names, merged) = match result {
        Ok(n) => n,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            return Err(e);
        }
    };
    if out_dir.exists() {
        std::fs::remove_dir_all(out_dir).map_err(|e| Error::io(out_dir, e))?;
    }
    std::fs::rename(&staging, out_dir).map_err(|e| Error::io(out_dir, e))?;
    Ok((names.into_iter().map(|n| out_dir.join(n)).collect(), merged))
}

/// diagnostics.json: per scan its kind, landmark source, route, matches, inliers, overlap,
/// residuals and timings.
pub fn diagnostics_json(inputs: &[LoadedScan], alignment: &Alignment) -> serde_json::Value {
    let scans: Vec<serde_json::Value> = inputs
        .iter()
        .enumerate()
        .map(|(k, input)| {
            let pair = alignment.pairs.get(k).and_then(|p| p.as_ref());
            serde_json::json!({
                "name": input.cloud.name,
                "kind": input.kind,
                "points": input.scan.points.len(),
                "landmarks": input.cloud.landmarks.as_ref().map(Vec::len),
                "landmark_source": input.landmark_source,
                "registered_onto": pair.map(|(j, _)| inputs[*j].cloud.name.clone()),
                "prepare_s": alignment.prepare_s.get(k),
                "prepare_cpu_s": alignment.prepare_cpu_s.get(k),
                "registration": pair.map(|(_, r)| r),
            })
        })
        .collect();
    match &alignment.multiway {
        Some(m) => serde_json::json!({ "scans": scans, "multiway": m }),
        None => serde_json::json!({ "scans": scans }),
    }
}
