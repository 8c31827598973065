//! Motion estimation (DESIGN §4 step 5, the paper's §3.3.2): the rig's pose `t_world_camera`
//! at every frame from the 2D feature tracks and their 2D-3D pairs.
//!
//! Two steps, both minimising the bidirectional spherical reprojection error of Eq. 4/5 — a
//! pair's scan point, placed in the world by the pose at its own time, seen as a bearing by
//! every frame that tracked its feature:
//! 1. [`sequential`]: Algorithm 1, frame by frame, each pose by robust LM against the frames
//!    already solved;
//! 2. [`refine`]: all frames together, as a continuous-time trajectory (a cubic B-spline of
//!    rotation vector and position), so each pair uses its exact scan time; there each pair's
//!    feature is a point of its own, tied to its scan point by a prior, since the scan point's
//!    offset from the feature is one error shared by all the track's observations.
//!
//! The world frame W is the camera frame at the first frame's exposure midpoint
//! ([`crate::pose::world_frame_time`]).

pub(crate) mod banded;
pub mod refine;
pub mod sequential;
pub(crate) mod solver;
pub mod spline;

use crate::associate::{Associations, Obs2d, track_observations};
use crate::error::{Error, Result};
use crate::frames::FrameInfo;
use crate::geometry::equirect_unproject;
use crate::pose::{Camera, Pose, World};
use crate::progress::Flow;
use crate::track::TrackSet;
use crate::trajectory::Trajectory;
use crate::verdict::{Verdict, no_solution};
use nalgebra::{Isometry3, Matrix2x3, Matrix2x6, Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Settings of motion estimation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionConfig {
    /// Huber threshold of the bearing error, in pixels (row spacing, π / height radians).
    /// About the tracking noise: a feature whose patch is not one 3D point (a silhouette over
    /// a far background) slides with parallax by tenths of a pixel to pixels, and all such
    /// features slide alike as the rig moves, so a threshold of a pixel lets that coherent
    /// error pull the poses (on simulated balloon captures: rotation error 40% higher).
    pub huber_px: f64,
    /// After a first solve, residuals beyond this many pixels are dropped and the pose solved
    /// again (the sequential step's outlier rejection).
    pub outlier_px: f64,
    /// A frame with fewer usable residuals than this is not solved.
    pub min_residuals_per_frame: usize,
    /// LM iterations per frame.
    pub max_iterations: usize,
    /// Per pair, at most this many of its track's observations enter one frame's solve in the
    /// sequential step (spread evenly over the track); the refinement has its own
    /// ([`refine::RefineConfig::max_observations_per_pair`]).
    pub max_observations_per_pair: usize,
    /// Tracking noise of one observation in pixels, and how fast a track's error grows with
    /// time away from its pair (KLT drifts like a random walk: variance grows linearly): in the
    /// sequential step, where the scan point stands for the feature, a residual `Δt` seconds
    /// from its pair is weighted by `1 / (1 + drift · Δt / noise²)`. The refinement gives each
    /// pair a point of its own, which takes up the track's error, and weighs all alike.
    pub track_noise_px: f64,
    pub track_drift_px2_per_s: f64,
    /// The estimate is refused when more than this fraction of frames cannot be solved.
    pub max_failed_fraction: f64,
    /// A pair meets only the observations of its track within this many seconds of its own
    /// time: it bounds the band of the refinement's normal equations (and so its cost), and
    /// longer spans add little once neighbouring spans overlap.
    pub max_observation_span_s: f64,
    pub refine: refine::RefineConfig,
}

impl Default for MotionConfig {
    fn default() -> Self {
        MotionConfig {
            huber_px: 0.3,
            outlier_px: 5.0,
            min_residuals_per_frame: 12,
            max_iterations: 15,
            max_observations_per_pair: 48,
            max_failed_fraction: 0.25,
            max_observation_span_s: 1e6,
            track_noise_px: 0.3,
            track_drift_px2_per_s: 0.1,
            refine: refine::RefineConfig::default(),
        }
    }
}

/// Per-frame diagnostics of the sequential step.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameDiagnostics {
    pub index: u32,
    pub time_s: f64,
    /// 2D-3D pairs whose scan time lies nearest this frame.
    pub pairs: u32,
    /// Constraints shared with frames solved before it (Algorithm 1's selection count).
    pub shared_features: u32,
    /// Residuals used in its solve.
    pub residuals: u32,
    /// RMS bearing error in pixels at the initial guess and after the solve.
    pub rms_before_px: f64,
    pub rms_after_px: f64,
    pub iterations: u32,
    /// Whether its LM solve converged within the iteration limit.
    pub converged: bool,
    /// Position in Algorithm 1's order (0 = the start frame), if solved.
    pub order: Option<u32>,
    /// Why the frame was not solved.
    pub failure: Option<String>,
    /// RMS bearing error in pixels of the global problem's residuals observed in this frame,
    /// with the refined trajectory.
    pub refined_rms_px: f64,
}

/// What motion estimation did, for diagnostics.json.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MotionDiagnostics {
    pub frames: Vec<FrameDiagnostics>,
    /// Index of Algorithm 1's start frame.
    pub start_frame: u32,
    /// Indices of frames the sequential step could not solve.
    pub failed_frames: Vec<u32>,
    pub pairs: usize,
    pub refine: refine::RefineDiagnostics,
    /// RMS (pixels) of the global problem's residuals with the sequential trajectory and with
    /// the refined one; the refined one is the output.
    pub sequential_global_rms_px: f64,
    pub refined_global_rms_px: f64,
    pub seconds_sequential: f64,
    pub seconds_refine: f64,
}

/// The output of motion estimation: `t_world_camera` at frame exposure midpoints.
#[derive(Debug, Clone, PartialEq)]
pub struct MotionEstimate {
    /// Algorithm 1's poses, at the frames it solved.
    pub sequential: Trajectory,
    /// The globally refined trajectory at every frame: the stage's result.
    pub refined: Trajectory,
    /// The refined continuous-time trajectory itself, for sampling at any time.
    pub spline: spline::PoseSpline,
    pub diagnostics: MotionDiagnostics,
}

/// One observation of a track: a unit bearing in C at frame `slot`, with a basis of its
/// tangent plane for the 2-vector error.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Obs {
    pub slot: u32,
    pub b: Vector3<f64>,
    pub e1: Vector3<f64>,
    pub e2: Vector3<f64>,
}

impl Obs {
    pub(crate) fn new(slot: u32, b: Vector3<f64>) -> Obs {
        let b = b.normalize();
        let a = if b.x.abs() < 0.6 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let e1 = b.cross(&a).normalize();
        let e2 = b.cross(&e1);
        Obs { slot, b, e1, e2 }
    }
}

/// A 2D-3D pair as the solver sees it: the scan point in C at its own time, and the two frame
/// slots around that time with the interpolation weight of the later one.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Anchor {
    pub track: u32,
    pub time_s: f64,
    pub point: Vector3<f64>,
    pub lo: u32,
    pub hi: u32,
    pub s: f64,
}

impl Anchor {
    /// The frame slot nearest in time.
    pub(crate) fn nearest(&self) -> u32 {
        if self.s < 0.5 { self.lo } else { self.hi }
    }
}

/// Something evaluated at every time a residual uses: each frame slot's exposure time and each
/// pair's scan time, in the problem's orders. A pair has up to a hundred observations, so a
/// pose (and what its Jacobians need) is computed once per time, not twice per residual.
pub(crate) struct AtResidualTimes<T> {
    /// Per frame slot.
    pub frames: Vec<T>,
    /// Per pair ([`Problem::anchors`]).
    pub anchors: Vec<T>,
}

/// Everything the two steps share.
pub(crate) struct Problem {
    /// Frame exposure midpoints, per slot.
    pub times: Vec<f64>,
    pub tracks: Vec<Vec<Obs>>,
    pub anchors: Vec<Anchor>,
    pub anchors_of_track: Vec<Vec<u32>>,
    pub rad_per_px: f64,
    /// `drift / noise²` of [`MotionConfig`], per second.
    pub drift_rel_per_s: f64,
    /// Observations farther than this in time from their pair do not enter a solve
    /// ([`MotionConfig::max_observation_span_s`]).
    pub max_span_s: f64,
}

impl Problem {
    /// `f` at every frame slot's time and every pair's time, in parallel.
    pub(crate) fn at_residual_times<T: Send>(
        &self,
        f: impl Fn(f64) -> T + Sync,
    ) -> AtResidualTimes<T> {
        use rayon::prelude::*;
        AtResidualTimes {
            frames: self.times.par_iter().map(|&t| f(t)).collect(),
            anchors: self.anchors.par_iter().map(|a| f(a.time_s)).collect(),
        }
    }

    pub(crate) fn new(
        frames: &[FrameInfo],
        obs: &[Vec<Obs2d>],
        (width, height): (f64, f64),
        associations: &Associations,
    ) -> Result<Problem> {
        let times: Vec<f64> = frames.iter().map(FrameInfo::t_mid_s).collect();
        if times.len() < 2 {
            return Err(Error::input(
                "frames",
                format!("motion: {} frame(s); at least 2 are needed", times.len()),
            ));
        }
        if times.windows(2).any(|w| w[1] <= w[0]) {
            return Err(Error::input(
                "frames",
                "motion: frame times do not increase",
            ));
        }
        let tracks: Vec<Vec<Obs>> = obs
            .iter()
            .map(|o| {
                o.iter()
                    .map(|o| Obs::new(o.slot as u32, equirect_unproject(o.u, o.v, width, height)))
                    .collect()
            })
            .collect();
        let mut anchors = Vec::with_capacity(associations.pairs.len());
        let mut anchors_of_track = vec![Vec::new(); tracks.len()];
        let n = times.len();
        for p in &associations.pairs {
            let k = p.track as usize;
            let x = Vector3::from(p.point_camera);
            if k >= tracks.len() || !p.time_s.is_finite() || !x.iter().all(|c| c.is_finite()) {
                return Err(Error::input(
                    "associations",
                    format!(
                        "motion: a 2D-3D pair refers to track {} of {} or is not finite",
                        p.track,
                        tracks.len()
                    ),
                ));
            }
            let hi = times.partition_point(|&t| t <= p.time_s).clamp(1, n - 1);
            let lo = hi - 1;
            let s = ((p.time_s - times[lo]) / (times[hi] - times[lo])).clamp(0.0, 1.0);
            anchors_of_track[k].push(anchors.len() as u32);
            anchors.push(Anchor {
                track: p.track,
                time_s: p.time_s,
                point: x,
                lo: lo as u32,
                hi: hi as u32,
                s,
            });
        }
        Ok(Problem {
            times,
            tracks,
            anchors,
            anchors_of_track,
            rad_per_px: std::f64::consts::PI / height,
            drift_rel_per_s: 0.0,
            max_span_s: f64::INFINITY,
        })
    }

    /// Factor on the residual of pair `a` seen in observation `o` (see
    /// [`MotionConfig::track_drift_px2_per_s`]).
    pub(crate) fn scale(&self, a: &Anchor, o: &Obs) -> f64 {
        let dt = (self.times[o.slot as usize] - a.time_s).abs();
        1.0 / (1.0 + self.drift_rel_per_s * dt).sqrt()
    }

    /// Observations of a pair's track that enter a solve, with their index in the track: at
    /// most `max` of those within `max_span_s` of the pair, spread evenly, and always those of
    /// the frames around the pair's own time.
    pub(crate) fn observations_of(
        &self,
        a: &Anchor,
        max: usize,
    ) -> impl Iterator<Item = (usize, &Obs)> {
        let obs = &self.tracks[a.track as usize];
        let near = |o: &Obs| (self.times[o.slot as usize] - a.time_s).abs() <= self.max_span_s;
        let first = obs.iter().position(near).unwrap_or(obs.len());
        let last = obs.iter().rposition(near).map_or(first, |l| l + 1);
        let stride = (last - first).div_ceil(max.max(1)).max(1);
        obs[first..last]
            .iter()
            .enumerate()
            .filter(move |(i, o)| i % stride == 0 || o.slot == a.lo || o.slot == a.hi)
            .map(move |(i, o)| (first + i, o))
    }
}

/// The skew-symmetric matrix of `v`.
pub(crate) fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Bearing error of direction `q` (camera frame, any length) against observation `o`, and its
/// derivative by `q`. `None` when `q` points away from the observation's hemisphere.
pub(crate) fn bearing_error(o: &Obs, q: &Vector3<f64>) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
    let (r, qh, n) = bearing_residual(o, q)?;
    let proj = (Matrix3::identity() - qh * qh.transpose()) / n;
    let e = Matrix2x3::from_rows(&[o.e1.transpose(), o.e2.transpose()]);
    Some((r, e * proj))
}

/// [`bearing_error`]'s value alone, with the unit direction and length it came from.
fn bearing_residual(o: &Obs, q: &Vector3<f64>) -> Option<(Vector2<f64>, Vector3<f64>, f64)> {
    let n = q.norm();
    if n.is_nan() || n <= 1e-9 {
        return None;
    }
    let qh = q / n;
    if qh.dot(&o.b) <= 0.0 {
        return None;
    }
    Some((Vector2::new(o.e1.dot(&qh), o.e2.dot(&qh)), qh, n))
}

/// Eq. 4/5's residual: the pair's point `x` (C at its time, pose `t_anchor`) seen from pose
/// `t_obs` against observation `o`, with derivatives by both poses' increments.
pub(crate) fn pair_residual(
    t_obs: &Isometry3<f64>,
    t_anchor: &Isometry3<f64>,
    x: &Vector3<f64>,
    o: &Obs,
) -> Option<(Vector2<f64>, Matrix2x6<f64>, Matrix2x6<f64>)> {
    let (r, jacobians) =
        placed_residual(&Viewer::at(t_obs), &PlacedPoint::of(t_anchor, x), o, true)?;
    let (j_obs, j_anchor) = jacobians?;
    Some((r, j_obs, j_anchor))
}

/// What [`pair_residual`] needs of the observing pose, for a solve that holds it fixed.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Viewer {
    /// The pose's rotation, transposed (world to camera).
    ri_t: Matrix3<f64>,
    position: Vector3<f64>,
}

impl Viewer {
    pub(crate) fn at(t_obs: &Isometry3<f64>) -> Viewer {
        Viewer {
            ri_t: t_obs.rotation.to_rotation_matrix().matrix().transpose(),
            position: t_obs.translation.vector,
        }
    }
}

/// A pair's point placed in W by its anchor pose, for a solve that holds that pose fixed.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PlacedPoint {
    /// The point rotated by the anchor pose (the lever arm of its rotation increment).
    rotated: Vector3<f64>,
    world: Vector3<f64>,
}

impl PlacedPoint {
    pub(crate) fn of(t_anchor: &Isometry3<f64>, x: &Vector3<f64>) -> PlacedPoint {
        let rotated = t_anchor.rotation * x;
        PlacedPoint {
            rotated,
            world: rotated + t_anchor.translation.vector,
        }
    }
}

/// A residual's derivatives by the observing pose's and the anchor pose's increments.
pub(crate) type PairJacobians = (Matrix2x6<f64>, Matrix2x6<f64>);

/// [`pair_residual`] from its poses' parts; the Jacobians only when asked, since a cost needs
/// none.
pub(crate) fn placed_residual(
    viewer: &Viewer,
    point: &PlacedPoint,
    o: &Obs,
    jacobians: bool,
) -> Option<(Vector2<f64>, Option<PairJacobians>)> {
    let rel = point.world - viewer.position;
    let q = viewer.ri_t * rel;
    if !jacobians {
        return Some((bearing_residual(o, &q)?.0, None));
    }
    let (r, dq) = bearing_error(o, &q)?;
    let a = dq * viewer.ri_t;
    let mut j_obs = Matrix2x6::zeros();
    j_obs
        .fixed_view_mut::<2, 3>(0, 0)
        .copy_from(&(a * skew(&rel)));
    j_obs.fixed_view_mut::<2, 3>(0, 3).copy_from(&(-a));
    let mut j_anchor = Matrix2x6::zeros();
    j_anchor
        .fixed_view_mut::<2, 3>(0, 0)
        .copy_from(&(-a * skew(&point.rotated)));
    j_anchor.fixed_view_mut::<2, 3>(0, 3).copy_from(&a);
    Some((r, Some((j_obs, j_anchor))))
}

/// Bearing error of a world point `p` seen from `pose` against unit bearing `b`, with its
/// derivative by the pose's increment (for tests of single-pose problems).
#[cfg(test)]
pub(crate) fn bearing_residual_jacobians(
    pose: &Isometry3<f64>,
    p: &Vector3<f64>,
    b: &Vector3<f64>,
) -> (Vector2<f64>, Matrix2x6<f64>) {
    let o = Obs::new(0, *b);
    match pair_residual(pose, &Isometry3::identity(), p, &o) {
        Some((r, j, _)) => (r, j),
        None => (Vector2::new(1.0, 0.0), Matrix2x6::zeros()),
    }
}

/// Estimates the rig's motion (Algorithm 1, then the global refinement). `progress` receives
/// the completed fraction in [0, 1] after every frame added and every refinement iteration;
/// when it answers [`crate::progress::STOP`] the estimation ends with [`Error::Cancelled`].
pub fn estimate_motion(
    frames: &[FrameInfo],
    tracks: &TrackSet,
    associations: &Associations,
    config: &MotionConfig,
    progress: &dyn Fn(f64) -> Flow,
) -> Result<Verdict<MotionEstimate>> {
    let obs = track_observations(frames, tracks);
    estimate_motion_observations(
        frames,
        &obs,
        (f64::from(tracks.width), f64::from(tracks.height)),
        associations,
        config,
        progress,
    )
}

/// [`estimate_motion`] on observations already mapped to frame slots.
pub(crate) fn estimate_motion_observations(
    frames: &[FrameInfo],
    obs: &[Vec<Obs2d>],
    size: (f64, f64),
    associations: &Associations,
    config: &MotionConfig,
    progress: &dyn Fn(f64) -> Flow,
) -> Result<Verdict<MotionEstimate>> {
    config.validate()?;
    let mut problem = Problem::new(frames, obs, size, associations)?;
    problem.drift_rel_per_s = config.track_drift_px2_per_s / config.track_noise_px.powi(2);
    problem.max_span_s = config.max_observation_span_s;
    if problem.anchors.is_empty() {
        no_solution!(
            Motion,
            TooFewCorrespondences,
            "no 2D-3D pairs (too few tracked features near scan points, or frames and scan do \
             not overlap in time)"
        );
    }
    let started = std::time::Instant::now();
    let seq = sequential::run(&problem, config, &|f| progress(0.5 * f))?;
    let seconds_sequential = started.elapsed().as_secs_f64();
    let n = frames.len();
    let failed: Vec<u32> = seq
        .poses
        .iter()
        .enumerate()
        .filter(|(_, p)| p.is_none())
        .map(|(i, _)| frames[i].index)
        .collect();
    let solved = n - failed.len();
    if solved < 2 || (failed.len() as f64) > config.max_failed_fraction * n as f64 {
        let first_failed = failed.first().copied().unwrap_or(0);
        no_solution!(
            diagnostics = &serde_json::json!({ "frames": seq.frames });
            Motion,
            TooFewSolvedFrames,
            "only {solved} of {n} frames could be solved (first unsolved frame {first_failed}); \
             too few tracked features with 2D-3D pairs, or frames that stop before the scan ends"
        );
    }
    let started = std::time::Instant::now();
    let refined = refine::run(&problem, &seq.poses, config, &|f| progress(0.5 + 0.5 * f))?;
    let seconds_refine = started.elapsed().as_secs_f64();

    // W = C at the first frame's exposure midpoint: re-base both results on the refined pose
    // there.
    let w_time = crate::pose::world_frame_time(frames).unwrap_or(problem.times[0]);
    let base = refined.spline.pose(w_time).inverse();
    let refined_poses: Vec<Pose<World, Camera>> = problem
        .times
        .iter()
        .map(|&t| Pose::from_isometry_unchecked(base * refined.spline.pose(t)))
        .collect();
    let refined_traj = Trajectory::new(problem.times.clone(), refined_poses)
        .map_err(|m| Error::internal(format!("motion: {m}")))?;
    let seq_base = match seq.poses[0] {
        Some(p) => p.inverse(),
        None => base,
    };
    let (st, sp): (Vec<f64>, Vec<Pose<World, Camera>>) = seq
        .poses
        .iter()
        .enumerate()
        .filter_map(|(i, p)| {
            p.map(|p| {
                (
                    problem.times[i],
                    Pose::from_isometry_unchecked(seq_base * p),
                )
            })
        })
        .unzip();
    let sequential_traj =
        Trajectory::new(st, sp).map_err(|m| Error::internal(format!("motion: {m}")))?;

    let mut frames_diag = seq.frames;
    for (d, rms) in frames_diag.iter_mut().zip(&refined.per_frame_rms_px) {
        d.refined_rms_px = *rms;
    }
    let _ = progress(1.0);
    Ok(Verdict::Solved(MotionEstimate {
        sequential: sequential_traj,
        refined: refined_traj,
        spline: refined.spline.rebased(&base),
        diagnostics: MotionDiagnostics {
            frames: frames_diag,
            start_frame: frames[seq.start].index,
            failed_frames: failed,
            pairs: problem.anchors.len(),
            sequential_global_rms_px: refined.diagnostics.rms_initial_px,
            refined_global_rms_px: refined.diagnostics.rms_final_px,
            refine: refined.diagnostics,
            seconds_sequential,
            seconds_refine,
        },
    }))
}

impl MotionConfig {
    /// Checks every setting (the refinement's included); the error names it.
    pub fn validate(&self) -> Result<()> {
        let r = crate::config::Rules::new("motion");
        r.positive("huber_px", self.huber_px)?;
        r.positive("outlier_px", self.outlier_px)?;
        r.at_least(
            "max_observations_per_pair",
            self.max_observations_per_pair,
            2,
        )?;
        r.positive("track_noise_px", self.track_noise_px)?;
        r.non_negative("track_drift_px2_per_s", self.track_drift_px2_per_s)?;
        r.within("max_failed_fraction", self.max_failed_fraction, 0.0, 1.0)?;
        r.positive("max_observation_span_s", self.max_observation_span_s)?;
        let f = &self.refine;
        r.at_least(
            "refine.max_observations_per_pair",
            f.max_observations_per_pair,
            2,
        )?;
        r.positive("refine.knot_spacing_s", f.knot_spacing_s)?;
        r.non_negative("refine.smoothing", f.smoothing)?;
        r.non_negative("refine.jerk_smoothing", f.jerk_smoothing)?;
        r.non_negative("refine.jerk_smoothing_rotation", f.jerk_smoothing_rotation)?;
        r.positive("refine.point_lateral_px", f.point_lateral_px)?;
        r.positive("refine.point_range_m", f.point_range_m)?;
        r.positive("refine.cauchy_px", f.cauchy_px)?;
        r.positive("refine.outlier_px", f.outlier_px)?;
        if !(0.0..1.0).contains(&f.cost_tolerance) {
            return Err(r.fail(format!(
                "refine.cost_tolerance must be in [0, 1), got {}",
                f.cost_tolerance
            )));
        }
        Ok(())
    }
}

/// Residuals of the global problem (every pair against every observation of its track, as
/// the refinement samples them) for a given `t_world_camera` trajectory, interpolated at each
/// pair's time: (RMS in pixels of those within `inlier_px`, fraction within). Scores any
/// trajectory — a baseline's, or the truth's — on the same constraints as the estimate.
pub fn trajectory_residuals(
    frames: &[FrameInfo],
    tracks: &TrackSet,
    associations: &Associations,
    trajectory: &Trajectory,
    config: &MotionConfig,
    inlier_px: f64,
) -> Result<(f64, f64)> {
    let obs = track_observations(frames, tracks);
    let problem = Problem::new(
        frames,
        &obs,
        (f64::from(tracks.width), f64::from(tracks.height)),
        associations,
    )?;
    let (mut sum, mut inliers, mut total) = (0.0, 0usize, 0usize);
    for a in &problem.anchors {
        let Some(ta) = trajectory.pose_at_clamped(a.time_s) else {
            continue;
        };
        for (_, o) in problem.observations_of(a, config.max_observations_per_pair) {
            let Some(to) = trajectory.pose_at_clamped(problem.times[o.slot as usize]) else {
                continue;
            };
            total += 1;
            if let Some((r, _, _)) = pair_residual(to.isometry(), ta.isometry(), &a.point, o) {
                let px = r.norm() / problem.rad_per_px;
                if px < inlier_px {
                    sum += px * px;
                    inliers += 1;
                }
            }
        }
    }
    Ok((
        (sum / inliers.max(1) as f64).sqrt(),
        inliers as f64 / total.max(1) as f64,
    ))
}
