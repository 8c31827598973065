//! The rectification of one capture as the paper reads (§3, DESIGN §4 steps 2–6): calibrate
//! the rig when asked (Eq. 2), track the panoramas (KLT), anchor the features to scan points
//! (Eq. 3), estimate the motion (Algorithm 1 with Eq. 4/5, then the continuous-time
//! refinement), move every point by the pose at its own time, colour it from the frame of its
//! time, and fit the baselines on the same inputs when asked. [`run`] is that sequence; the
//! CLI's `rectify` and the worker's `rectify` kind are adapters over it and [`crate::outputs`].
//! With a given trajectory (GNSS/INS, or another sensor) the estimation steps are skipped and
//! frames are optional. A capture that breaks a rule is an error before any step runs; a step
//! whose data admits no answer (no feature tracked, too few frames solved, no calibration)
//! ends the run with its [`Verdict::NoSolution`]. The progress sink may ask the run to stop
//! ([`crate::progress`]): it is checked at every frame tracked, added or coloured, every
//! refinement iteration and between steps, and the run then ends with [`Error::Cancelled`].

mod checks;
pub mod points;

pub use checks::{SCANNER_ONLY_SOURCE, check_estimable, check_rectifiable, rig_extrinsic};
pub use points::{RectifyConfig, RectifyDiagnostics, colorize, move_points};

use crate::associate::{Associations, associate};
use crate::baselines::{BaselineConfig, BaselineKind, FITTED_BASELINES, run_baseline};
use crate::calibrate::{CalibrateConfig, CalibrationDiagnostics, calibrate};
use crate::capture::Capture;
use crate::config::Config;
use crate::error::{Error, Result};
use crate::frames::{read_panorama_luma, read_panorama_rgb};
use crate::motion::{MotionEstimate, estimate_motion};
use crate::pose::{Camera, Pose, Scanner};
use crate::progress::{Flow, check};
use crate::rig::Extrinsic;
use crate::scan::Scan;
use crate::track::{TrackSet, track_panoramas};
use crate::trajectory::Trajectory;
use crate::verdict::{NoSolution, NoSolutionReason, Verdict, solved};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// The stages, in order, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    Calibrate,
    Track,
    Associate,
    Motion,
    Rectify,
    Colour,
    Baselines,
}

impl Stage {
    /// Name shown on progress bars and in diagnostics.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Calibrate => "calibrate",
            Stage::Track => "track",
            Stage::Associate => "associate",
            Stage::Motion => "motion",
            Stage::Rectify => "rectify",
            Stage::Colour => "colour",
            Stage::Baselines => "baselines",
        }
    }
}

/// The progress callback: a stage and its fraction done (0–1); its answer says whether the
/// run goes on ([`crate::progress::GO_ON`]) or stops at the next check point.
pub type Progress<'a> = &'a (dyn Fn(Stage, f64) -> Flow + Sync);

/// Seconds spent per stage (zero for a stage that did not run).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimings {
    #[serde(default)]
    pub calibrate_s: f64,
    pub track_s: f64,
    pub associate_s: f64,
    pub motion_s: f64,
    pub rectify_s: f64,
    pub colour_s: f64,
    #[serde(default)]
    pub baselines_s: f64,
}

/// Where the extrinsic (`p_C = R p_L + T`) comes from.
#[derive(Debug, Clone)]
pub enum ExtrinsicSource<'a> {
    /// rig.json's (the identity for a scanner alone rectified by a given trajectory).
    Rig,
    /// One found before, e.g. by `flyscan calibrate`; `source` is recorded with the result.
    Given {
        extrinsic: Extrinsic,
        source: String,
    },
    /// Calibrated from this static capture first (Eq. 2, the config's `calibrate` section),
    /// refining its rig.json's extrinsic when it has one.
    Calibrate(&'a Capture),
}

/// What to rectify and how.
#[derive(Debug, Clone)]
pub struct RectifyRequest<'a> {
    pub capture: &'a Capture,
    pub extrinsic: ExtrinsicSource<'a>,
    /// `t_world_camera` from another sensor: tracking and motion estimation are skipped.
    pub trajectory: Option<&'a Trajectory>,
    /// Also fit the baselines on the same tracks and associations (for `flyscan eval`).
    pub baselines: bool,
}

/// The tracks, their 2D-3D pairs and the motion they gave, when it was estimated.
#[derive(Debug, Clone)]
pub struct Estimation {
    pub tracks: TrackSet,
    pub associations: Associations,
    pub motion: MotionEstimate,
}

/// The result of [`run`]: the rectified cloud in W and everything that explains it.
#[derive(Debug)]
pub struct Rectification {
    /// Points in W, coloured when frames were available, per-point time kept.
    pub rectified: Scan,
    /// `t_world_camera` at every frame's exposure midpoint (or the given trajectory).
    pub trajectory: Trajectory,
    /// The extrinsic the rectification used, and where it came from.
    pub extrinsic_camera_scanner: Pose<Camera, Scanner>,
    pub calibration_source: String,
    /// Present when this run calibrated the rig.
    pub calibration: Option<CalibrationDiagnostics>,
    /// Present when the motion was estimated rather than given.
    pub estimation: Option<Estimation>,
    pub rectify: RectifyDiagnostics,
    /// Each fitted baseline's trajectory (`t_world_camera`), or why it found none.
    pub baselines: Vec<(BaselineKind, BaselineOutcome)>,
    pub timings: StageTimings,
    /// Things a person should know that did not stop the run.
    pub warnings: Vec<String>,
}

/// One fitted baseline's outcome: its trajectory, no solution, or an error of its own (a
/// setting that does not fit the data); each baseline stands or falls alone.
pub type BaselineOutcome = Result<Verdict<Trajectory>>;

/// Rate at which the refined continuous-time trajectory is sampled for rectification; linear
/// interpolation between samples then errs by micrometres for the motions of a hanging rig.
pub const DENSE_TRAJECTORY_HZ: f64 = 400.0;

/// Rectifies a capture: the paper's pipeline, every step one call. The whole configuration and
/// the capture are checked before the first step runs; a step that finds no solution ends the
/// run with its verdict.
pub fn run(
    request: &RectifyRequest<'_>,
    config: &Config,
    progress: Progress<'_>,
) -> Result<Verdict<Rectification>> {
    config.validate()?;
    let capture = request.capture;
    check_rectifiable(capture)?;
    if let ExtrinsicSource::Rig = request.extrinsic {
        // A missing extrinsic is named before what the frames lack.
        rig_extrinsic(capture, request.trajectory.is_some())?;
    }
    if request.trajectory.is_none() {
        check_estimable(capture)?;
    }
    let mut timings = StageTimings::default();
    let (extrinsic, calibration_source, calibration) = solved!(timed(
        &mut timings.calibrate_s,
        || resolve_extrinsic(request, &config.calibrate, progress)
    )?);
    let extrinsic = extrinsic.camera_from_scanner();

    let (trajectory, dense, estimation) = match request.trajectory {
        Some(given) => given_trajectory(given)?,
        None => {
            let tracks = solved!(timed(&mut timings.track_s, || track(
                capture, config, progress
            ))?);
            let associations = timed(&mut timings.associate_s, || {
                associate_tracks(capture, &tracks, &extrinsic, config, progress)
            })?;
            let motion = solved!(timed(&mut timings.motion_s, || {
                estimate_motion(
                    &capture.frames,
                    &tracks,
                    &associations,
                    &config.motion,
                    &|f| progress(Stage::Motion, f),
                )
            })?);
            let dense = sample_densely(&motion, &capture.scan, &capture.frames)?;
            let estimation = Estimation {
                tracks,
                associations,
                motion,
            };
            (estimation.motion.refined.clone(), dense, Some(estimation))
        }
    };

    let (mut rectified, mut diagnostics) = timed(&mut timings.rectify_s, || {
        check(progress(Stage::Rectify, 0.0))?;
        let moved = move_points(&capture.scan, &dense, &extrinsic, &config.rectify)?;
        check(progress(Stage::Rectify, 1.0))?;
        Ok(moved)
    })?;
    if !capture.frames.is_empty() {
        diagnostics.coloured = timed(&mut timings.colour_s, || {
            colour(capture, &mut rectified, &dense, progress)
        })?;
    }
    let baselines = match (&estimation, request.baselines) {
        (Some(e), true) => timed(&mut timings.baselines_s, || {
            check(progress(Stage::Baselines, 0.0))?;
            Ok(fit_baselines(
                capture,
                &e.tracks,
                &e.associations,
                &config.baselines,
                progress,
            ))
        })?,
        _ => Vec::new(),
    };
    let warnings = warnings_of(capture, estimation.as_ref(), &diagnostics);
    Ok(Verdict::Solved(Rectification {
        rectified,
        trajectory,
        extrinsic_camera_scanner: extrinsic,
        calibration_source,
        calibration,
        estimation,
        rectify: diagnostics,
        baselines,
        timings,
        warnings,
    }))
}

/// Runs `step`, adding its wall time to `slot`.
fn timed<T>(slot: &mut f64, step: impl FnOnce() -> Result<T>) -> Result<T> {
    let started = Instant::now();
    let out = step();
    *slot += started.elapsed().as_secs_f64();
    out
}

/// The extrinsic of the request, its source for calibration.json, and the calibration's
/// diagnostics when this run calibrated (Eq. 2).
fn resolve_extrinsic(
    request: &RectifyRequest<'_>,
    config: &CalibrateConfig,
    progress: Progress<'_>,
) -> Result<Verdict<(Extrinsic, String, Option<CalibrationDiagnostics>)>> {
    match &request.extrinsic {
        ExtrinsicSource::Rig => {
            let (e, source) = rig_extrinsic(request.capture, request.trajectory.is_some())?;
            Ok(Verdict::Solved((
                Extrinsic::from_pose(&e),
                source.to_string(),
                None,
            )))
        }
        ExtrinsicSource::Given { extrinsic, source } => {
            Ok(Verdict::Solved((*extrinsic, source.clone(), None)))
        }
        ExtrinsicSource::Calibrate(static_capture) => {
            let init = static_capture
                .rig
                .extrinsic
                .map(|e| e.camera_from_scanner());
            let cal = solved!(calibrate(static_capture, init.as_ref(), config, &|f| {
                let _ = progress(Stage::Calibrate, f);
            })?);
            check(progress(Stage::Calibrate, 1.0))?;
            let source = format!("calibrated from {}", static_capture.dir.display());
            let extrinsic = Extrinsic::from_pose(&cal.extrinsic_camera_scanner);
            Ok(Verdict::Solved((extrinsic, source, Some(cal.diagnostics))))
        }
    }
}

/// A given trajectory as the rectification's (and its dense one): nothing was estimated.
fn given_trajectory(given: &Trajectory) -> Result<(Trajectory, Trajectory, Option<Estimation>)> {
    if given.is_empty() {
        return Err(Error::input("trajectory", "the given trajectory is empty"));
    }
    Ok((given.clone(), given.clone(), None))
}

/// §3.3.1, 2D feature tracking: KLT tracks over the panoramas; no solution when no feature
/// could be followed. A stop asked by `progress` ends tracking at the next frame it loads.
pub fn track(
    capture: &Capture,
    config: &Config,
    progress: Progress<'_>,
) -> Result<Verdict<TrackSet>> {
    let frames = &capture.frames;
    let stop = StopLatch::default();
    let load = |k: usize| -> Result<_> {
        stop.check()?;
        read_panorama_luma(&capture.frame_path(&frames[k]))
    };
    let tracks = track_panoramas(frames.len(), &load, &config.track, &|f| {
        stop.hear(progress(Stage::Track, f))
    })?;
    if tracks.tracks.is_empty() {
        return Ok(Verdict::NoSolution(NoSolution::new(
            crate::verdict::Stage::Track,
            NoSolutionReason::TooFewTracks,
            format!(
                "no feature could be tracked through the {} frames",
                frames.len()
            ),
        )));
    }
    Ok(Verdict::Solved(tracks))
}

/// Eq. 3 and the outlier removal: each feature anchored to the scan point measured nearest
/// it during its frame's exposure, unstable and dark points dropped.
pub fn associate_tracks(
    capture: &Capture,
    tracks: &TrackSet,
    extrinsic_camera_scanner: &Pose<Camera, Scanner>,
    config: &Config,
    progress: Progress<'_>,
) -> Result<Associations> {
    check(progress(Stage::Associate, 0.0))?;
    let associations = associate(
        &capture.scan,
        &capture.frames,
        tracks,
        extrinsic_camera_scanner,
        &config.associate,
    )?;
    check(progress(Stage::Associate, 1.0))?;
    Ok(associations)
}

/// Steps 3 and 4 together, for what needs the method's inputs without its motion (the
/// baselines of an evaluation whose rectification did not save them).
pub fn track_and_associate(
    capture: &Capture,
    extrinsic_camera_scanner: &Pose<Camera, Scanner>,
    config: &Config,
    progress: Progress<'_>,
) -> Result<Verdict<(TrackSet, Associations)>> {
    check_estimable(capture)?;
    let tracks = solved!(track(capture, config, progress)?);
    let associations =
        associate_tracks(capture, &tracks, extrinsic_camera_scanner, config, progress)?;
    Ok(Verdict::Solved((tracks, associations)))
}

/// Every point coloured from the frame of its time. A stop asked by `progress` ends the
/// colouring at the next frame it loads.
fn colour(
    capture: &Capture,
    rectified: &mut Scan,
    t_world_camera: &Trajectory,
    progress: Progress<'_>,
) -> Result<usize> {
    let frames = &capture.frames;
    let stop = StopLatch::default();
    let load = |k: usize| -> Result<_> {
        stop.check()?;
        read_panorama_rgb(&capture.frame_path(&frames[k]))
    };
    colorize(rectified, frames, t_world_camera, &load, &|f| {
        stop.hear(progress(Stage::Colour, f))
    })
}

/// Remembers a stop asked through a progress report, for a step whose frame loader is its
/// check point (tracking, colouring: each loads one frame at a time, on any thread).
#[derive(Default)]
struct StopLatch(std::sync::atomic::AtomicBool);

impl StopLatch {
    /// Records the sink's answer.
    fn hear(&self, flow: Flow) {
        if flow.is_break() {
            self.0.store(true, std::sync::atomic::Ordering::Relaxed);
        }
    }

    /// `Err(Error::Cancelled)` once a stop was heard.
    fn check(&self) -> Result<()> {
        if self.0.load(std::sync::atomic::Ordering::Relaxed) {
            return Err(Error::Cancelled);
        }
        Ok(())
    }
}

/// Every fitted baseline on the method's tracks and pairs; each may fail on its own.
pub fn fit_baselines(
    capture: &Capture,
    tracks: &TrackSet,
    associations: &Associations,
    config: &BaselineConfig,
    progress: Progress<'_>,
) -> Vec<(BaselineKind, BaselineOutcome)> {
    let n = FITTED_BASELINES.len();
    FITTED_BASELINES
        .iter()
        .enumerate()
        .map(|(i, &kind)| {
            let _ = progress(Stage::Baselines, i as f64 / n as f64);
            let fitted = run_baseline(kind, &capture.frames, tracks, associations, config)
                .map(|v| v.map(|b| b.trajectory));
            let _ = progress(Stage::Baselines, (i + 1) as f64 / n as f64);
            (kind, fitted)
        })
        .collect()
}

/// What a person should know that did not stop the run.
fn warnings_of(
    capture: &Capture,
    estimation: Option<&Estimation>,
    diagnostics: &RectifyDiagnostics,
) -> Vec<String> {
    let mut warnings = Vec::new();
    if let Some(e) = estimation
        && !e.motion.diagnostics.failed_frames.is_empty()
    {
        warnings.push(format!(
            "{} of {} frames could not be solved by the sequential step; the global \
             refinement bridges them",
            e.motion.diagnostics.failed_frames.len(),
            capture.frames.len()
        ));
    }
    if diagnostics.dropped_outside_trajectory > 0 {
        warnings.push(format!(
            "{} points lie outside the trajectory's time span and were left out",
            diagnostics.dropped_outside_trajectory
        ));
    }
    warnings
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
        .ok_or_else(|| Error::internal("motion estimation returned no pose"))?;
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
    let poses = times
        .iter()
        .map(|&t| Pose::from_isometry_unchecked(motion.spline.pose(t)))
        .collect();
    Trajectory::new(times, poses).map_err(Error::internal)
}
