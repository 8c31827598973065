//! The rectification pipeline of one capture (DESIGN §4 steps 3–6), composed from the stages:
//! track the panoramas (KLT), anchor features to scan points (Eq. 3), estimate the motion
//! (Algorithm 1 with Eq. 4/5, then the global refinement), move every point by the pose at its
//! own time, and colour it from the frame of its time. With a given trajectory (GNSS/INS, or
//! another sensor) the estimation steps are skipped and frames are optional.

use crate::associate::{AssociateConfig, Associations, associate};
use crate::capture::Capture;
use crate::error::{Error, Result, Step};
use crate::frames::{read_panorama_luma, read_panorama_rgb};
use crate::motion::{MotionConfig, MotionEstimate, estimate_motion};
use crate::rectify::{RectifyConfig, RectifyDiagnostics, colorize, rectify};
use crate::rig::CameraModel;
use crate::scan::Scan;
use crate::track::{TrackConfig, TrackSet, track_panoramas};
use crate::trajectory::Trajectory;
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Settings of every stage, nested under one root; stored with every result.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PipelineConfig {
    pub track: TrackConfig,
    pub associate: AssociateConfig,
    pub motion: MotionConfig,
    pub rectify: RectifyConfig,
}

/// The stages, in order, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    Track,
    Associate,
    Motion,
    Rectify,
    Colour,
}

impl Stage {
    /// Name shown on progress bars and in diagnostics.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Track => "track",
            Stage::Associate => "associate",
            Stage::Motion => "motion",
            Stage::Rectify => "rectify",
            Stage::Colour => "colour",
        }
    }
}

/// Seconds spent per stage.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimings {
    pub track_s: f64,
    pub associate_s: f64,
    pub motion_s: f64,
    pub rectify_s: f64,
    pub colour_s: f64,
}

/// The pipeline's result: the rectified cloud in W and everything that explains it.
#[derive(Debug, Clone)]
pub struct RectifyOutput {
    /// Points in W, coloured when frames were available, per-point time kept.
    pub rectified: Scan,
    /// `t_world_camera` at every frame's exposure midpoint (or the given trajectory).
    pub trajectory: Trajectory,
    /// The extrinsic the rectification used.
    pub extrinsic_camera_scanner: Isometry3<f64>,
    /// Present when the motion was estimated rather than given.
    pub tracks: Option<TrackSet>,
    pub associations: Option<Associations>,
    pub motion: Option<MotionEstimate>,
    pub rectify: RectifyDiagnostics,
    pub timings: StageTimings,
    /// Things a person should know that did not stop the run.
    pub warnings: Vec<String>,
}

/// Rate at which the refined continuous-time trajectory is sampled for rectification; linear
/// interpolation between samples then errs by micrometres for the motions of a hanging rig.
pub const DENSE_TRAJECTORY_HZ: f64 = 400.0;

/// Runs the pipeline on an opened capture. `given_trajectory` (`t_world_camera`) skips
/// tracking and motion estimation. `progress` receives the stage and its fraction done.
pub fn rectify_capture(
    capture: &Capture,
    extrinsic_camera_scanner: &Isometry3<f64>,
    given_trajectory: Option<&Trajectory>,
    config: &PipelineConfig,
    progress: &(dyn Fn(Stage, f64) + Sync),
) -> Result<RectifyOutput> {
    let mut timings = StageTimings::default();
    let mut warnings = Vec::new();
    let frames = &capture.frames;
    check_rectifiable(capture)?;
    let (trajectory, dense, tracks, associations, motion) = match given_trajectory {
        Some(t) => {
            if t.is_empty() {
                return Err(Error::Stage("the given trajectory is empty".into()));
            }
            (t.clone(), t.clone(), None, None, None)
        }
        None => {
            let (tracks, associations) = track_and_associate(
                capture,
                extrinsic_camera_scanner,
                config,
                &mut timings,
                progress,
            )?;

            let started = Instant::now();
            let motion = estimate_motion(frames, &tracks, &associations, &config.motion, &|f| {
                progress(Stage::Motion, f)
            })?;
            timings.motion_s = started.elapsed().as_secs_f64();
            if !motion.diagnostics.failed_frames.is_empty() {
                warnings.push(format!(
                    "{} of {} frames could not be solved by the sequential step; the global \
                     refinement bridges them",
                    motion.diagnostics.failed_frames.len(),
                    frames.len()
                ));
            }
            let dense = sample_densely(&motion, &capture.scan, frames)?;
            (
                motion.refined.clone(),
                dense,
                Some(tracks),
                Some(associations),
                Some(motion),
            )
        }
    };

    let started = Instant::now();
    progress(Stage::Rectify, 0.0);
    let (mut rectified, rectify_diag) = rectify(
        &capture.scan,
        &dense,
        extrinsic_camera_scanner,
        &config.rectify,
    )?;
    progress(Stage::Rectify, 1.0);
    timings.rectify_s = started.elapsed().as_secs_f64();
    if rectify_diag.dropped_outside_trajectory > 0 {
        warnings.push(format!(
            "{} points lie outside the trajectory's time span and were left out",
            rectify_diag.dropped_outside_trajectory
        ));
    }

    let mut rectify_diag = rectify_diag;
    if !frames.is_empty() {
        let started = Instant::now();
        let load = |k: usize| read_panorama_rgb(&capture.frame_path(&frames[k]));
        rectify_diag.coloured = colorize(&mut rectified, frames, &dense, &load, &|f| {
            progress(Stage::Colour, f)
        })?;
        timings.colour_s = started.elapsed().as_secs_f64();
    }

    Ok(RectifyOutput {
        rectified,
        trajectory,
        extrinsic_camera_scanner: *extrinsic_camera_scanner,
        tracks,
        associations,
        motion,
        rectify: rectify_diag,
        timings,
        warnings,
    })
}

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
) -> Result<(Isometry3<f64>, &'static str)> {
    match capture.rig.extrinsic {
        Some(e) => Ok((e.camera_from_scanner(), "rig.json")),
        None if trajectory_given && capture.frames.is_empty() => {
            Ok((Isometry3::identity(), SCANNER_ONLY_SOURCE))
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

/// Steps 3 and 4: KLT tracks over the panoramas, then Eq. 3 anchors them to scan points.
/// Shared by the pipeline and by evaluation (the baselines take the same inputs).
pub fn track_and_associate(
    capture: &Capture,
    extrinsic_camera_scanner: &Isometry3<f64>,
    config: &PipelineConfig,
    timings: &mut StageTimings,
    progress: &(dyn Fn(Stage, f64) + Sync),
) -> Result<(TrackSet, Associations)> {
    let frames = &capture.frames;
    if frames.len() < 3 {
        return Err(Error::Stage(format!(
            "the capture has {} frames: motion estimation needs the panoramic video \
             (at least 3 frames), or give a trajectory",
            frames.len()
        )));
    }
    check_video_covers_scan(capture)?;
    let started = Instant::now();
    let load = |k: usize| read_panorama_luma(&capture.frame_path(&frames[k]));
    let tracks = track_panoramas(frames.len(), &load, &config.track, &|f| {
        progress(Stage::Track, f)
    })?;
    timings.track_s = started.elapsed().as_secs_f64();
    if tracks.tracks.is_empty() {
        return Err(Error::Stage(
            "no feature could be tracked through the frames (too little texture?)".into(),
        ));
    }
    let started = Instant::now();
    progress(Stage::Associate, 0.0);
    let associations = associate(
        &capture.scan,
        frames,
        &tracks,
        extrinsic_camera_scanner,
        &config.associate,
    )?;
    progress(Stage::Associate, 1.0);
    timings.associate_s = started.elapsed().as_secs_f64();
    Ok((tracks, associations))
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
        return Err(Error::Stage(format!(
            "the frames span {:.3}..{:.3} s but the scan runs {s0:.3}..{s1:.3} s: {outside} of {} \
             points ({:.0}%) were measured with no frame near them (frames that stop early, or \
             clocks that disagree: check camera_time_offset_s)",
            first.t_start_s,
            last.t_start_s + last.exposure_s,
            times.len(),
            100.0 * outside as f64 / times.len().max(1) as f64
        )));
    }
    Ok(())
}

/// The refined spline sampled at [`DENSE_TRAJECTORY_HZ`] over the scan's and the frames' span.
fn sample_densely(
    motion: &MotionEstimate,
    scan: &Scan,
    frames: &[crate::frames::FrameInfo],
) -> Result<Trajectory> {
    let (f0, f1) = motion
        .refined
        .time_range()
        .ok_or_else(|| Error::Stage("motion estimation returned no pose".into()))?;
    let (s0, s1) = scan.time_range().unwrap_or((f0, f1));
    let first = frames.first().map_or(f0, |f| f.t_start_s);
    let last = frames.last().map_or(f1, |f| f.t_start_s + f.exposure_s);
    // Cover the scan, but never extrapolate the spline more than half a frame beyond the video.
    let half_frame = frames
        .len()
        .checked_sub(1)
        .map_or(0.0, |n| 0.5 * (last - first) / n.max(1) as f64);
    let t0 = s0.max(f0 - half_frame);
    let t1 = s1.min(f1 + half_frame).max(t0);
    let n = (((t1 - t0) * DENSE_TRAJECTORY_HZ).ceil() as usize).max(1);
    let times: Vec<f64> = (0..=n)
        .map(|i| t0 + (t1 - t0) * i as f64 / n as f64)
        .collect();
    let poses = times.iter().map(|&t| motion.spline.pose(t)).collect();
    Trajectory::new(times, poses).map_err(Error::Stage)
}
