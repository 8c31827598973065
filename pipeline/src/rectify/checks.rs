//! What rectification asks of a capture before any stage runs, and where its extrinsic comes
//! from when no calibration is given: each refusal names the rig.json field or the clock that
//! would help.

use crate::capture::Capture;
use crate::error::{Error, Result, Step};
use crate::pose::{Camera, Pose, Scanner};
use crate::rig::CameraModel;

/// The calibration source recorded for a scanner without camera rectified by a given
/// trajectory: the extrinsic is the identity, so the trajectory is the scanner's pose (C = L).
pub const SCANNER_ONLY_SOURCE: &str =
    "none: no camera, the given trajectory is the scanner's pose (identity extrinsic)";

/// The extrinsic to rectify with when no calibration is given: rig.json's; for a scanner alone
/// (no frames) with a given trajectory, the identity, the trajectory being the scanner's pose.
/// Answers it with its source for `run.json`; the error names what is missing.
pub fn rig_extrinsic(
    capture: &Capture,
    trajectory_given: bool,
) -> Result<(Pose<Camera, Scanner>, &'static str)> {
    match capture.rig.extrinsic {
        Some(e) => Ok((e.camera_from_scanner(), "rig.json")),
        None if trajectory_given && capture.frames.is_empty() => {
            Ok((Pose::identity(), SCANNER_ONLY_SOURCE))
        }
        None if trajectory_given => Err(Error::rig_needs(
            Step::Rectify,
            "extrinsic",
            "to colour the points from the frames; or give a calibration, see `flyscan calibrate`",
        )),
        None => Err(Error::rig_needs(
            Step::Rectify,
            "extrinsic",
            "or a calibration, see `flyscan calibrate`; a scan without frames rectifies with a \
             given trajectory alone",
        )),
    }
}

/// What rectification asks of a capture beyond what opening it checked: per-point time, and
/// where frames are read, a panoramic camera, known exposures and frames taken during the scan
/// (the capture is aerial). The errors name the rig.json field that would help.
pub fn check_rectifiable(capture: &Capture) -> Result<()> {
    capture.point_times(Step::Rectify)?;
    if capture.frames.is_empty() {
        return Ok(());
    }
    match capture.camera(Step::Rectify)? {
        CameraModel::Equirectangular { .. } => {}
        CameraModel::Pinhole { .. } => {
            return Err(Error::unsupported(
                capture.dir.join(crate::capture::RIG_FILE),
                "rectify reads equirectangular panoramas; rig.json's camera is a pinhole model \
                 (pinhole frames serve calibration only)",
            ));
        }
    }
    capture.require_exposure(Step::Rectify)?;
    capture.check_frames_overlap_scan()
}

/// What estimating the motion asks beyond [`check_rectifiable`]: the panoramic video (three
/// frames at least), spanning the scan.
pub fn check_estimable(capture: &Capture) -> Result<()> {
    if capture.frames.len() < 3 {
        return Err(Error::invalid(
            &capture.dir,
            format!(
                "the capture has {} frames: motion estimation needs the panoramic video \
                 (at least 3 frames), or give a trajectory",
                capture.frames.len()
            ),
        ));
    }
    check_video_covers_scan(capture)
}

/// Refuses a capture whose video does not span its scan (frames that stop early or start
/// late, clocks that disagree): the uncovered points would get guessed poses.
fn check_video_covers_scan(capture: &Capture) -> Result<()> {
    let (Some((s0, s1)), Some(first), Some(last)) = (
        capture.scan.time_range(),
        capture.frames.first(),
        capture.frames.last(),
    ) else {
        return Ok(());
    };
    let period = (last.t_start_s - first.t_start_s) / (capture.frames.len() - 1).max(1) as f64;
    let (v0, v1) = (first.t_mid_s() - period, last.t_mid_s() + period);
    if v0 > s0 || v1 < s1 {
        let times = capture.scan.time_s.as_deref().unwrap_or(&[]);
        let outside = times.iter().filter(|&&t| t < v0 || t > v1).count();
        return Err(Error::invalid(
            &capture.dir,
            format!(
                "the frames span {:.3}..{:.3} s but the scan runs {s0:.3}..{s1:.3} s: {outside} \
                 of {} points ({:.0}%) were measured with no frame near them (frames that stop \
                 early, or clocks that disagree: check camera_time_offset_s)",
                first.t_start_s,
                last.t_start_s + last.exposure_s,
                times.len(),
                100.0 * outside as f64 / times.len().max(1) as f64
            ),
        ));
    }
    Ok(())
}
