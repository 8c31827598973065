//! The baselines every evaluation reports beside the method (DESIGN §4): honest alternatives
//! run on the same capture and the same inputs (frames, feature tracks, 2D-3D pairs), each
//! giving `t_world_camera` at the frames' exposure midpoints with W = C at the first frame
//! ([`crate::pose::World`]).
//!
//! - `raw`: no correction, the rig held still ([`crate::evaluate::constant_pose_trajectory`]);
//! - `constant_velocity`: one twist for the whole scan ([`constant_velocity`]);
//! - `smooth_c2`: a C2-smooth spline with coarse knots, after Banno et al. ([`smooth_c2`]);
//! - `visual_odometry`: frame-to-frame motion from the images alone, the scale from the scan
//!   ([`visual_odometry`]).
//!
//! The first two constraint-based ones minimise exactly the method's Eq. 4/5 residuals
//! ([`fit`]); only their trajectory model is poorer. Every result also reports the RMS of those
//! residuals under its trajectory, so the baselines and the method compare on one number.

pub mod constant_velocity;
pub(crate) mod fit;
pub mod smooth_c2;
pub mod visual_odometry;

use crate::associate::{Associations, track_observations};
use crate::error::{Error, Result};
use crate::evaluate::constant_pose_trajectory;
use crate::frames::FrameInfo;
use crate::motion::Problem;
use crate::pose::Pose;
use crate::track::TrackSet;
use crate::trajectory::Trajectory;
use crate::verdict::{Verdict, no_solution, solved};
use fit::{FitOptions, FitReport, all_residuals, score};
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use std::time::Instant;

pub use smooth_c2::SmoothC2Config;
pub use visual_odometry::{VisualOdometryConfig, VisualOdometryDiagnostics};

/// Which baseline to run; the serde names are the keys of metrics.json.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BaselineKind {
    Raw,
    ConstantVelocity,
    SmoothC2,
    VisualOdometry,
}

impl BaselineKind {
    /// Every baseline, in the order reports list them.
    pub const ALL: [BaselineKind; 4] = [
        BaselineKind::Raw,
        BaselineKind::ConstantVelocity,
        BaselineKind::SmoothC2,
        BaselineKind::VisualOdometry,
    ];

    /// The snake_case name (as in metrics.json).
    pub fn name(self) -> &'static str {
        match self {
            BaselineKind::Raw => "raw",
            BaselineKind::ConstantVelocity => "constant_velocity",
            BaselineKind::SmoothC2 => "smooth_c2",
            BaselineKind::VisualOdometry => "visual_odometry",
        }
    }
}

impl fmt::Display for BaselineKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for BaselineKind {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        BaselineKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                format!(
                    "unknown baseline {s:?} (raw, constant_velocity, smooth_c2 or visual_odometry)"
                )
            })
    }
}

/// The baselines fitted on the method's inputs (every evaluation reports them after `raw`).
pub const FITTED_BASELINES: [BaselineKind; 3] = [
    BaselineKind::ConstantVelocity,
    BaselineKind::SmoothC2,
    BaselineKind::VisualOdometry,
];

/// Settings of the baselines. The robust-fit settings mirror the method's
/// ([`crate::motion::MotionConfig`]) so that the comparison is of models, not of tuning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BaselineConfig {
    /// Huber threshold of the bearing error, pixels.
    pub huber_px: f64,
    /// Huber threshold of the first, coarse LM run (from a start far from the solution).
    pub initial_huber_px: f64,
    /// Residuals beyond this after the coarse runs are dropped, pixels.
    pub outlier_px: f64,
    /// Per pair, at most this many of its track's observations are used.
    pub max_observations_per_pair: usize,
    /// LM iterations per run.
    pub max_iterations: usize,
    /// Residuals below this many pixels count as inliers in the reported fraction.
    pub inlier_px: f64,
    pub smooth_c2: SmoothC2Config,
    pub visual_odometry: VisualOdometryConfig,
}

impl Default for BaselineConfig {
    fn default() -> Self {
        BaselineConfig {
            huber_px: 1.0,
            initial_huber_px: 10.0,
            outlier_px: 5.0,
            max_observations_per_pair: 48,
            max_iterations: 30,
            inlier_px: 2.0,
            smooth_c2: SmoothC2Config::default(),
            visual_odometry: VisualOdometryConfig::default(),
        }
    }
}

impl BaselineConfig {
    /// Checks every setting (the smooth-C2 and odometry sections' included).
    pub fn validate(&self) -> Result<()> {
        let r = crate::config::Rules::new("baselines");
        r.positive("huber_px", self.huber_px)?;
        r.positive("initial_huber_px", self.initial_huber_px)?;
        r.positive("outlier_px", self.outlier_px)?;
        r.positive("inlier_px", self.inlier_px)?;
        r.at_least(
            "max_observations_per_pair",
            self.max_observations_per_pair,
            2,
        )?;
        r.at_least("max_iterations", self.max_iterations, 1)?;
        let c = &self.smooth_c2;
        r.positive("smooth_c2.knot_spacing_s", c.knot_spacing_s)?;
        r.positive(
            "smooth_c2.acceleration_sigma_rad_s2",
            c.acceleration_sigma_rad_s2,
        )?;
        r.positive(
            "smooth_c2.acceleration_sigma_m_s2",
            c.acceleration_sigma_m_s2,
        )?;
        let v = &self.visual_odometry;
        r.positive("visual_odometry.ransac_threshold_px", v.ransac_threshold_px)?;
        r.at_least("visual_odometry.ransac_iterations", v.ransac_iterations, 1)?;
        r.at_least(
            "visual_odometry.min_shared_features",
            v.min_shared_features,
            5,
        )?;
        r.non_negative(
            "visual_odometry.keyframe_parallax_px",
            v.keyframe_parallax_px,
        )?;
        r.at_least("visual_odometry.max_keyframe_gap", v.max_keyframe_gap, 1)?;
        r.non_negative(
            "visual_odometry.min_triangulation_parallax_px",
            v.min_triangulation_parallax_px,
        )
    }

    fn fit_options(&self) -> FitOptions {
        FitOptions {
            huber_px: [self.initial_huber_px.max(self.huber_px), self.huber_px],
            outlier_px: self.outlier_px,
            max_iterations: self.max_iterations,
        }
    }
}

/// What a baseline's own solver did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BaselineDetails {
    Raw,
    ConstantVelocity {
        /// The fitted body twist `[ω (rad/s), v (m/s)]`.
        twist: [f64; 6],
        fit: FitDiagnostics,
    },
    SmoothC2 {
        control_points: usize,
        knot_spacing_s: f64,
        fit: FitDiagnostics,
    },
    VisualOdometry(VisualOdometryDiagnostics),
}

/// Counts of a robust fit.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct FitDiagnostics {
    pub residuals: usize,
    pub inliers: usize,
    pub iterations: usize,
    pub converged: bool,
    /// RMS bearing error of the kept residuals at the start and the end, pixels.
    pub rms_initial_px: f64,
    pub rms_final_px: f64,
}

impl From<FitReport> for FitDiagnostics {
    fn from(r: FitReport) -> Self {
        FitDiagnostics {
            residuals: r.residuals,
            inliers: r.inliers,
            iterations: r.iterations,
            converged: r.converged,
            rms_initial_px: r.rms_initial_px,
            rms_final_px: r.rms_final_px,
        }
    }
}

/// Diagnostics of one baseline run, for diagnostics.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaselineDiagnostics {
    /// The method's Eq. 4/5 residuals under this trajectory: their count, RMS in pixels and
    /// the fraction below `inlier_px` — comparable across the method and every baseline.
    pub pair_residuals: usize,
    pub pair_rms_px: f64,
    pub pair_inlier_fraction: f64,
    pub seconds: f64,
    pub details: BaselineDetails,
}

/// A baseline's trajectory (`t_world_camera` at the frames' exposure midpoints) and diagnostics.
#[derive(Debug, Clone, PartialEq)]
pub struct BaselineResult {
    pub kind: BaselineKind,
    pub trajectory: Trajectory,
    pub diagnostics: BaselineDiagnostics,
}

/// Runs one baseline on the method's inputs. "No solution" (too few constraints, frames that
/// share too few features, no scale) is a [`Verdict::NoSolution`] naming the cause.
pub fn run_baseline(
    kind: BaselineKind,
    frames: &[FrameInfo],
    tracks: &TrackSet,
    associations: &Associations,
    config: &BaselineConfig,
) -> Result<Verdict<BaselineResult>> {
    config.validate()?;
    let started = Instant::now();
    let obs = track_observations(frames, tracks);
    let size = (f64::from(tracks.width), f64::from(tracks.height));
    if !(size.0 > 0.0 && size.1 > 0.0) {
        return Err(Error::input(
            "tracks",
            format!(
                "{kind}: the track set has no panorama size ({}x{})",
                tracks.width, tracks.height
            ),
        ));
    }
    let problem = Problem::new(frames, &obs, size, associations)?;
    let res = all_residuals(&problem, config.max_observations_per_pair);
    let options = config.fit_options();
    let times = problem.times.clone();
    let (poses, details): (Vec<Isometry3<f64>>, BaselineDetails) = match kind {
        BaselineKind::Raw => {
            let traj = Trajectory {
                times_s: times.clone(),
                poses: vec![Pose::identity(); times.len()],
            };
            let held = constant_pose_trajectory(&traj).poses;
            (
                held.iter().map(|p| *p.isometry()).collect(),
                BaselineDetails::Raw,
            )
        }
        BaselineKind::ConstantVelocity => {
            let (xi, poses, report) = solved!(constant_velocity::fit_constant_velocity(
                &problem,
                res.clone(),
                &options
            )?);
            (
                poses,
                BaselineDetails::ConstantVelocity {
                    twist: xi.into(),
                    fit: report.into(),
                },
            )
        }
        BaselineKind::SmoothC2 => {
            let (poses, m, report) = solved!(smooth_c2::fit_smooth_c2(
                &problem,
                res.clone(),
                &options,
                &config.smooth_c2
            )?);
            (
                poses,
                BaselineDetails::SmoothC2 {
                    control_points: m,
                    knot_spacing_s: config.smooth_c2.knot_spacing_s,
                    fit: report.into(),
                },
            )
        }
        BaselineKind::VisualOdometry => {
            let (poses, d) = solved!(visual_odometry::run(
                &problem,
                &obs,
                size,
                &config.visual_odometry
            )?);
            (poses, BaselineDetails::VisualOdometry(d))
        }
    };
    // The fits hold the first frame at the identity: their frame is W.
    let poses = poses
        .into_iter()
        .map(Pose::from_isometry_unchecked)
        .collect();
    let trajectory: Trajectory =
        Trajectory::new(times, poses).map_err(|m| Error::internal(format!("{kind}: {m}")))?;
    if let Some(i) = trajectory.poses.iter().position(|p| !p.is_finite()) {
        no_solution!(
            Baseline,
            DidNotConverge,
            "{kind}: the estimate is not finite at frame slot {i}"
        );
    }
    let (pair_rms_px, pair_inlier_fraction) = score(&problem, &res, config.inlier_px, &|t| {
        trajectory
            .pose_at_clamped(t)
            .map_or_else(Isometry3::identity, |p| *p.isometry())
    });
    let seconds = started.elapsed().as_secs_f64();
    tracing::info!(baseline = %kind, pair_rms_px, seconds, "baseline done");
    Ok(Verdict::Solved(BaselineResult {
        kind,
        trajectory,
        diagnostics: BaselineDiagnostics {
            pair_residuals: res.len(),
            pair_rms_px,
            pair_inlier_fraction,
            seconds,
            details,
        },
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_through_serde_and_strings() {
        for k in BaselineKind::ALL {
            let json = serde_json::to_string(&k).expect("serialise");
            assert_eq!(json, format!("\"{}\"", k.name()));
            assert_eq!(k.name().parse::<BaselineKind>(), Ok(k));
        }
        assert_eq!(
            serde_json::to_string(&BaselineKind::SmoothC2).expect("json"),
            "\"smooth_c2\""
        );
        assert!("smooth".parse::<BaselineKind>().is_err());
    }

    #[test]
    fn config_defaults_fill_missing_fields() {
        let c: BaselineConfig =
            serde_json::from_str(r#"{"huber_px": 2.0, "smooth_c2": {"knot_spacing_s": 2.0}}"#)
                .expect("parse");
        assert_eq!(c.huber_px, 2.0);
        assert_eq!(c.smooth_c2.knot_spacing_s, 2.0);
        assert_eq!(c.outlier_px, BaselineConfig::default().outlier_px);
        let bad = BaselineConfig {
            huber_px: f64::NAN,
            ..BaselineConfig::default()
        };
        assert!(bad.validate().is_err());
    }
}
