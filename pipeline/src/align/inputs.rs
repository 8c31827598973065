//! What `align` accepts, loaded into one shape: a rectify output folder (the rectified cloud in
//! its W, landmarks from `landmarks.bin` or re-tracked with its trajectory), a static capture
//! folder (rig.json, or just a scan file named `scan.<ext>`; the scan moved into C by the
//! extrinsic, landmarks from a few tracked frames; without an extrinsic, treated as its scan
//! file), or a plain scan file (every scan in it moved by its own pose into the file's frame;
//! no images, so only the geometric route applies).

use super::AlignCloud;
use crate::capture::{Capture, RIG_FILE, SCAN_FILES};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::formats::{ScanFormat, read_scans, read_single_scan};
use crate::geometry::transform_point;
use crate::landmarks::{
    LANDMARKS_FILE, landmarks_of_static_capture, landmarks_with_trajectory, read_landmarks,
};
use crate::outputs::{
    CALIBRATION_FILE, CalibrationRecord, RUN_FILE, TRAJECTORY_FILE, read_run_record,
    rectified_file_name,
};
use crate::scan::Scan;
use crate::trajectory::Trajectory;
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What an input turned out to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InputKind {
    RectifyOutput,
    StaticCapture,
    ScanFile,
}

/// One loaded input: the cloud to register and the full scan (attributes kept) to merge.
#[derive(Debug, Clone)]
pub struct LoadedScan {
    pub kind: InputKind,
    pub cloud: AlignCloud,
    /// Points in the same frame as `cloud.points`, with colour, intensity and time.
    pub scan: Scan,
    /// Where the landmarks came from (or why there are none).
    pub landmark_source: String,
}

fn name_of(path: &Path) -> String {
    path.file_name()
        .or_else(|| path.file_stem())
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}

/// Loads one input (see the module comment for the kinds); landmarks a folder lacks are found
/// with the configuration's `track`, `associate` and `align` sections.
pub fn load_input(path: &Path, config: &Config) -> Result<LoadedScan> {
    if path.is_dir() {
        if path.join(RUN_FILE).exists() {
            return load_rectify_output(path, config);
        }
        if path.join(RIG_FILE).exists() || SCAN_FILES.iter().any(|f| path.join(f).exists()) {
            return load_static_capture(path, config);
        }
        return Err(Error::invalid(
            path,
            format!(
                "neither a rectify output folder (run.json) nor a capture folder (rig.json or \
                 one of {})",
                SCAN_FILES.join(", ")
            ),
        ));
    }
    if !path.exists() {
        return Err(Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or folder"),
        ));
    }
    load_scan_file(path)
}

fn load_rectify_output(dir: &Path, config: &Config) -> Result<LoadedScan> {
    let run = read_run_record(dir)?;
    let format = ScanFormat::from_extension(Path::new(&format!("x.{}", run.output_format)))
        .unwrap_or(ScanFormat::E57);
    let scan = read_single_scan(&dir.join(rectified_file_name(format)))?;
    let lm_path = dir.join(LANDMARKS_FILE);
    let (landmarks, landmark_source) = if lm_path.exists() {
        (Some(read_landmarks(&lm_path)?), LANDMARKS_FILE.to_string())
    } else if config.align.retrack_missing {
        // The capture run.json names may be gone (a job's scratch folder, a moved capture):
        // the landmarks are then missing, not the cloud.
        match Capture::open(&run.capture) {
            Err(e) => (
                None,
                format!("none: no landmarks.bin, and its capture cannot be tracked again: {e}"),
            ),
            Ok(capture) if capture.frames.len() < 2 => {
                (None, "none: the capture has no frames".to_string())
            }
            Ok(capture) => {
                let cal_path = dir.join(CALIBRATION_FILE);
                let text =
                    std::fs::read_to_string(&cal_path).map_err(|e| Error::io(&cal_path, e))?;
                let cal: CalibrationRecord = serde_json::from_str(&text).map_err(|e| {
                    Error::invalid(&cal_path, format!("not a calibration record: {e}"))
                })?;
                let trajectory = Trajectory::read_tum(&dir.join(TRAJECTORY_FILE))?;
                let lm = landmarks_with_trajectory(
                    &capture,
                    &cal.extrinsic.camera_from_scanner(),
                    &trajectory,
                    &config.track,
                    &config.associate,
                )?;
                (Some(lm), "tracked again with trajectory.tum".to_string())
            }
        }
    } else {
        (None, "none: no landmarks.bin".to_string())
    };
    Ok(LoadedScan {
        kind: InputKind::RectifyOutput,
        cloud: AlignCloud {
            name: name_of(dir),
            points: scan.points.clone(),
            landmarks,
            viewpoint: [0.0; 3],
        },
        scan,
        landmark_source,
    })
}

/// A static capture: with its extrinsic the scan is moved into C and the frames' features give
/// landmarks; without one (`{}`, a scanner alone) the scan stays in L, its own pose applied as
/// for a scan file, and only the geometric route applies to it.
fn load_static_capture(dir: &Path, config: &Config) -> Result<LoadedScan> {
    let capture = Capture::open(dir)?;
    let Some(extrinsic) = capture.rig.extrinsic.map(|e| e.camera_from_scanner()) else {
        let mut scan = capture.scan.clone();
        let pose = scan.pose;
        scan.points = scan
            .points
            .iter()
            .map(|p| transform_point(&pose, p))
            .collect();
        scan.pose = Isometry3::identity();
        let why = if capture.frames.is_empty() {
            "none: the capture has no frames"
        } else {
            "none: rig.json has no extrinsic to tie the frames to the scan"
        };
        let t = pose.translation.vector;
        return Ok(LoadedScan {
            kind: InputKind::StaticCapture,
            cloud: AlignCloud {
                name: name_of(dir),
                points: scan.points.clone(),
                landmarks: None,
                viewpoint: [t.x, t.y, t.z],
            },
            scan,
            landmark_source: why.to_string(),
        });
    };
    let mut scan = capture.scan.clone();
    scan.points = scan
        .points
        .iter()
        .map(|p| extrinsic.transform_array(p))
        .collect();
    scan.pose = Isometry3::identity();
    let panoramic = matches!(
        capture.camera(crate::error::Step::Align),
        Ok(crate::rig::CameraModel::Equirectangular { .. })
    );
    let (landmarks, landmark_source) = if capture.frames.is_empty() {
        (None, "none: the capture has no frames".to_string())
    } else if !panoramic {
        (
            None,
            "none: the frames are not equirectangular panoramas".to_string(),
        )
    } else {
        let lm = landmarks_of_static_capture(
            &capture,
            &extrinsic,
            config.align.static_tracked_frames,
            &config.track,
            &config.associate,
        )?;
        (
            Some(lm),
            format!("{} tracked frames", config.align.static_tracked_frames),
        )
    };
    Ok(LoadedScan {
        kind: InputKind::StaticCapture,
        cloud: AlignCloud {
            name: name_of(dir),
            points: scan.points.clone(),
            landmarks,
            viewpoint: [0.0; 3],
        },
        scan,
        landmark_source,
    })
}

fn load_scan_file(path: &Path) -> Result<LoadedScan> {
    let scans = read_scans(path)?;
    if scans.is_empty() {
        return Err(Error::invalid(path, "the file holds no scan"));
    }
    let viewpoint = scans[0].pose.translation.vector;
    let moved: Vec<Scan> = scans
        .into_iter()
        .map(|mut s| {
            s.points = s
                .points
                .iter()
                .map(|p| transform_point(&s.pose, p))
                .collect();
            s.pose = Isometry3::identity();
            s
        })
        .collect();
    let scan = super::output::concat_scans(&moved, &name_of(path));
    if scan.is_empty() {
        return Err(Error::invalid(path, "the file's scans hold no point"));
    }
    Ok(LoadedScan {
        kind: InputKind::ScanFile,
        cloud: AlignCloud {
            name: name_of(path),
            points: scan.points.clone(),
            landmarks: None,
            viewpoint: [viewpoint.x, viewpoint.y, viewpoint.z],
        },
        scan,
        landmark_source: "none: a plain scan file has no images".to_string(),
    })
}
