//! A capture folder (DESIGN §3): rig.json, the scan, frames.csv and the panoramas. Opening one
//! validates the parts against each other, so later stages can rely on them.

use crate::error::{Error, Result};
use crate::formats;
use crate::frames::{FrameInfo, read_frames_csv};
use crate::rig::{CameraModel, Rig};
use crate::scan::Scan;
use std::path::{Path, PathBuf};

/// File names inside a capture folder.
pub const RIG_FILE: &str = "rig.json";
/// The frame list.
pub const FRAMES_FILE: &str = "frames.csv";
/// Scan file names tried in order when opening a capture.
pub const SCAN_FILES: [&str; 6] = [
    "scan.e57", "scan.las", "scan.laz", "scan.ply", "scan.ptx", "scan.pcd",
];

/// A validated capture in memory (frames stay on disk: they are decoded when a stage needs them).
#[derive(Debug, Clone)]
pub struct Capture {
    pub dir: PathBuf,
    pub rig: Rig,
    pub scan_path: PathBuf,
    pub scan: Scan,
    /// Frames with times on the scanner's clock (the rig's camera offset applied).
    pub frames: Vec<FrameInfo>,
}

impl Capture {
    /// Opens and validates a capture folder. Frames are optional (a capture with a given
    /// trajectory needs none); when frames.csv exists, every listed image must exist, have the
    /// camera's size, and overlap the scan in time.
    pub fn open(dir: &Path) -> Result<Capture> {
        let rig = Rig::read(&dir.join(RIG_FILE))?;
        let scan_path = SCAN_FILES
            .iter()
            .map(|f| dir.join(f))
            .find(|p| p.exists())
            .ok_or_else(|| {
                Error::invalid(
                    dir,
                    format!("no scan file (one of {})", SCAN_FILES.join(", ")),
                )
            })?;
        let mut scan = formats::read_single_scan(&scan_path)?;
        assign_grid_times(&mut scan, &rig, &scan_path)?;
        let frames_path = dir.join(FRAMES_FILE);
        let frames = if frames_path.exists() {
            let mut frames = read_frames_csv(&frames_path, rig.exposure_s)?;
            for f in &mut frames {
                f.t_start_s += rig.camera_time_offset_s;
            }
            check_frames(dir, &rig, &frames)?;
            frames
        } else {
            Vec::new()
        };
        if let (Some((s0, s1)), Some(first), Some(last)) =
            (scan.time_range(), frames.first(), frames.last())
            && (last.t_start_s + last.exposure_s < s0 || first.t_start_s > s1)
        {
            return Err(Error::invalid(
                dir,
                format!(
                    "frames ({:.3}..{:.3} s) and scan ({s0:.3}..{s1:.3} s) do not overlap in time",
                    first.t_start_s,
                    last.t_start_s + last.exposure_s
                ),
            ));
        }
        Ok(Capture {
            dir: dir.to_path_buf(),
            rig,
            scan_path,
            scan,
            frames,
        })
    }

    /// Absolute path of a frame's image.
    pub fn frame_path(&self, frame: &FrameInfo) -> PathBuf {
        self.dir.join(&frame.file)
    }
}

/// Gives per-point times to a structured scan without them, from its grid and the rig's scan
/// period (`t = t0 + (column + row / rows) * period`); sorts scans whose times are unsorted.
fn assign_grid_times(scan: &mut Scan, rig: &Rig, path: &Path) -> Result<()> {
    if scan.time_s.is_none() {
        let (Some(rows), Some(cols)) = (&scan.row, &scan.column) else {
            return Err(Error::invalid(
                path,
                "the scan has neither per-point time nor row/column indices",
            ));
        };
        let Some(t0) = rig.scanner.start_time_s else {
            return Err(Error::invalid(
                path,
                "the scan has no per-point time; rig.json must give scanner.start_time_s to derive it",
            ));
        };
        let n = f64::from(rig.scanner.points_per_profile);
        let period = rig.scanner.profile_period_s;
        scan.time_s = Some(
            rows.iter()
                .zip(cols)
                .map(|(&r, &c)| t0 + (f64::from(c) + f64::from(r) / n) * period)
                .collect(),
        );
    }
    if scan.first_time_reversal().is_some() {
        tracing::warn!(file = %path.display(), "scan times are not sorted; sorting by time");
        scan.sort_by_time();
    }
    Ok(())
}

fn check_frames(dir: &Path, rig: &Rig, frames: &[FrameInfo]) -> Result<()> {
    let (w, h) = rig.camera.size();
    for f in frames {
        let path = dir.join(&f.file);
        if !path.exists() {
            return Err(Error::invalid(
                &path,
                format!("frame {} is listed in frames.csv but missing", f.index),
            ));
        }
        let (fw, fh) = image::image_dimensions(&path).map_err(|e| {
            Error::invalid(&path, format!("frame {} does not decode: {e}", f.index))
        })?;
        if (fw, fh) != (w, h) {
            return Err(Error::invalid(
                &path,
                format!(
                    "frame {} is {fw}x{fh}, rig.json says the camera is {w}x{h}",
                    f.index
                ),
            ));
        }
        if matches!(rig.camera, CameraModel::Equirectangular { .. }) && fw != 2 * fh {
            return Err(Error::invalid(
                &path,
                format!("panorama is {fw}x{fh}, not 2:1"),
            ));
        }
    }
    Ok(())
}
