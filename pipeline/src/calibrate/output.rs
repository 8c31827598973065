//! The calibration's file I/O: reading and averaging the camera frames, and writing the rig
//! with its diagnostics folder (diagnostics.json and the pictures) beside it.

use super::Calibration;
use super::pictures;
use super::views::Plane;
use crate::error::{Error, Result};
use crate::rig::Extrinsic;
use crate::scan::Scan;
use std::path::Path;

/// The mean of the first frames as a grey image in [0, 1] (Rec. 601 luma of 8-bit values).
pub fn average_frames(paths: &[std::path::PathBuf], size: (u32, u32)) -> Result<Plane> {
    let (w, h) = (size.0 as usize, size.1 as usize);
    let mut acc = Plane::filled(w, h, 0.0);
    for path in paths {
        let img = image::ImageReader::open(path)
            .map_err(|e| Error::io(path, e))?
            .with_guessed_format()
            .map_err(|e| Error::io(path, e))?
            .decode()
            .map_err(|e| Error::invalid(path, format!("image does not decode: {e}")))?
            .into_luma8();
        if (img.width() as usize, img.height() as usize) != (w, h) {
            return Err(Error::invalid(
                path,
                format!(
                    "frame is {}x{}, the camera is {w}x{h}",
                    img.width(),
                    img.height()
                ),
            ));
        }
        for (a, p) in acc.data.iter_mut().zip(img.as_raw()) {
            *a += f32::from(*p) / 255.0;
        }
    }
    let n = paths.len().max(1) as f32;
    acc.data.iter_mut().for_each(|v| *v /= n);
    Ok(acc)
}

/// The folder beside an output rig file that holds its calibration's diagnostics and pictures:
/// `rig.json` → `rig.calibration/`.
pub fn diagnostics_dir(rig_path: &Path) -> std::path::PathBuf {
    let stem = rig_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "rig".into());
    rig_path.with_file_name(format!("{stem}.calibration"))
}

/// Writes the capture's rig with the estimated extrinsic to `rig_path` (atomically), and
/// beside it diagnostics.json (with the whole configuration and the extrinsic's covariance),
/// matches.png and overlay.png. Returns the diagnostics folder.
pub fn write_calibration(
    rig_path: &Path,
    capture_rig: &crate::rig::Rig,
    cal: &Calibration,
    scan: &Scan,
    config: &crate::config::Config,
) -> Result<std::path::PathBuf> {
    let mut rig = capture_rig.clone();
    rig.extrinsic = Some(Extrinsic::from_pose(&cal.extrinsic_camera_scanner));
    let dir = diagnostics_dir(rig_path);
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let cov: Vec<Vec<f64>> = (0..6)
        .map(|i| (0..6).map(|j| cal.covariance[(i, j)]).collect())
        .collect();
    let doc = serde_json::json!({
        "stage": "calibrate",
        "extrinsic": rig.extrinsic,
        "covariance_omega_v": cov,
        "diagnostics": cal.diagnostics,
        "config": config,
    });
    let path = dir.join("diagnostics.json");
    let text =
        serde_json::to_string_pretty(&doc).map_err(|e| Error::invalid(&path, e.to_string()))?;
    crate::formats::write_atomically(&path, text.as_bytes())?;
    pictures::write_pictures(&dir, cal, scan)?;
    rig.write(rig_path)?;
    Ok(dir)
}
