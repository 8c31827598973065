//! Evaluation against ground truth (DESIGN §4 step 8): per-point error of a rectification,
//! trajectory error (ATE) and rotation error after an SE(3) alignment to the true trajectory,
//! and cloud-to-cloud distance to a reference scan.

use crate::error::{Error, Result};
use crate::pose::{Camera, Pose, Scanner, Scene, World};
use crate::rig::Rig;
use crate::rigid_fit::umeyama;
use crate::scan::Scan;
use crate::trajectory::Trajectory;
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A simulated capture's truth: the true `T_SC(t)` (camera in the scene frame) and extrinsic.
#[derive(Debug, Clone)]
pub struct Truth {
    pub t_scene_camera: Trajectory<Scene, Camera>,
    pub extrinsic_camera_scanner: Pose<Camera, Scanner>,
}

impl Truth {
    /// Reads `truth/trajectory.tum` and `truth/rig.json` from a truth folder.
    pub fn read(dir: &Path) -> Result<Truth> {
        let t_scene_camera = Trajectory::read_tum(&dir.join("trajectory.tum"))?;
        let rig_path = dir.join("rig.json");
        let rig = Rig::read(&rig_path)?;
        let extrinsic = rig
            .extrinsic
            .ok_or_else(|| Error::invalid(&rig_path, "a truth rig must carry the extrinsic"))?;
        Ok(Truth {
            t_scene_camera,
            extrinsic_camera_scanner: extrinsic.camera_from_scanner(),
        })
    }

    /// Where a raw point truly lies in the scene: `T_SC(t) · (R p_L + T)`.
    pub fn true_point(&self, p_l: &[f64; 3], t: f64) -> Option<Point3<f64>> {
        let pose = self.t_scene_camera.pose_at(t)?;
        Some(pose * (self.extrinsic_camera_scanner * Point3::new(p_l[0], p_l[1], p_l[2])))
    }
}

/// Median, 95th percentile and RMSE of a set of non-negative errors, in metres.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct ErrorStats {
    pub median: f64,
    pub p95: f64,
    pub rmse: f64,
}

impl ErrorStats {
    /// Statistics of `values` (consumed: sorted in place). NaN for an empty set.
    pub fn of(mut values: Vec<f64>) -> ErrorStats {
        if values.is_empty() {
            return ErrorStats {
                median: f64::NAN,
                p95: f64::NAN,
                rmse: f64::NAN,
            };
        }
        values.sort_by(f64::total_cmp);
        let q = |f: f64| values[((values.len() - 1) as f64 * f).round() as usize];
        let rmse = (values.iter().map(|v| v * v).sum::<f64>() / values.len() as f64).sqrt();
        ErrorStats {
            median: q(0.5),
            p95: q(0.95),
            rmse,
        }
    }
}

/// Accuracy of one trajectory (the method's or a baseline's) against the truth.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrajectoryMetrics {
    pub point_error_m: ErrorStats,
    pub ate_m: f64,
    pub rotation_rmse_deg: f64,
    /// Points evaluated (those inside both trajectories' time spans).
    pub points: usize,
}

/// Length of the axis tips used in [`align_to_truth`]: the scale of the scenes, so that a
/// rotation misfit weighs as it does on the points.
pub const ALIGNMENT_AXIS_M: f64 = 10.0;

/// `T_scene_world`: the rigid transform taking the estimated trajectory's frame W onto the
/// scene frame S. A Umeyama fit where each estimated pose contributes its origin and the tips of
/// its axes at [`ALIGNMENT_AXIS_M`], against the true pose at the same time; unlike positions
/// alone, this is well posed when the rig barely moves (a static or crane capture).
pub fn align_to_truth(
    t_world_camera: &Trajectory,
    t_scene_camera: &Trajectory<Scene, Camera>,
) -> Option<Pose<Scene, World>> {
    let mut src = Vec::new();
    let mut dst = Vec::new();
    for (t, est) in t_world_camera.times_s.iter().zip(&t_world_camera.poses) {
        let Some(truth) = t_scene_camera.pose_at(*t) else {
            continue;
        };
        for tip in axis_tips() {
            src.push((est * tip).coords);
            dst.push((truth * tip).coords);
        }
    }
    umeyama(&src, &dst).map(Pose::from_isometry_unchecked)
}

fn axis_tips() -> [Point3<f64>; 4] {
    let l = ALIGNMENT_AXIS_M;
    [
        Point3::origin(),
        Point3::new(l, 0.0, 0.0),
        Point3::new(0.0, l, 0.0),
        Point3::new(0.0, 0.0, l),
    ]
}

/// Scores a trajectory: every raw point moved by the estimated pose at its time (with the
/// extrinsic the estimate used), aligned into S, against its true position; ATE and rotation
/// RMSE over the estimated poses. `max_points` subsamples evenly for speed (0 = all).
pub fn evaluate_trajectory(
    raw: &Scan,
    t_world_camera: &Trajectory,
    extrinsic_camera_scanner: &Pose<Camera, Scanner>,
    truth: &Truth,
    max_points: usize,
) -> Result<TrajectoryMetrics> {
    evaluate_trajectory_with_errors(
        raw,
        t_world_camera,
        extrinsic_camera_scanner,
        truth,
        max_points,
    )
    .map(|(metrics, _)| metrics)
}

/// [`evaluate_trajectory`], also returning every evaluated point's error (metres, in scan
/// order) for histograms.
pub fn evaluate_trajectory_with_errors(
    raw: &Scan,
    t_world_camera: &Trajectory,
    extrinsic_camera_scanner: &Pose<Camera, Scanner>,
    truth: &Truth,
    max_points: usize,
) -> Result<(TrajectoryMetrics, Vec<f64>)> {
    evaluate_trajectory_points(
        raw,
        t_world_camera,
        extrinsic_camera_scanner,
        truth,
        max_points,
    )
    .map(|(metrics, points)| (metrics, points.into_iter().map(|p| p.error_m).collect()))
}

/// One raw point against the truth: which it is, where the estimate puts it (in the truth's
/// scene frame S) and how far that is from where it truly was.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointError {
    /// Its index in the raw scan.
    pub index: usize,
    pub estimated_s: [f64; 3],
    pub error_m: f64,
}

/// [`evaluate_trajectory`], also returning every evaluated point (in scan order), for the
/// viewer's per-point error.
pub fn evaluate_trajectory_points(
    raw: &Scan,
    t_world_camera: &Trajectory,
    extrinsic_camera_scanner: &Pose<Camera, Scanner>,
    truth: &Truth,
    max_points: usize,
) -> Result<(TrajectoryMetrics, Vec<PointError>)> {
    let times = raw
        .time_s
        .as_ref()
        .ok_or_else(|| Error::input("scan", "the scan has no per-point time"))?;
    let t_scene_world = align_to_truth(t_world_camera, &truth.t_scene_camera).ok_or_else(|| {
        Error::input(
            "trajectory",
            "the estimated and true trajectories do not overlap in time",
        )
    })?;
    let step = if max_points == 0 {
        1
    } else {
        raw.len().div_ceil(max_points).max(1)
    };
    let points: Vec<PointError> = (0..raw.len())
        .into_par_iter()
        .step_by(step)
        .filter_map(|i| {
            let p = &raw.points[i];
            let truth_p = truth.true_point(p, times[i])?;
            let pose = t_world_camera.pose_at(times[i])?;
            let est =
                t_scene_world * (pose * (extrinsic_camera_scanner * Point3::new(p[0], p[1], p[2])));
            Some(PointError {
                index: i,
                estimated_s: [est.x, est.y, est.z],
                error_m: (est - truth_p).norm(),
            })
        })
        .collect();
    if points.is_empty() {
        return Err(Error::input(
            "trajectory",
            "no scan point lies inside both trajectories' time spans",
        ));
    }
    let mut sq_pos = 0.0;
    let mut sq_rot = 0.0;
    let mut n = 0usize;
    for (t, est) in t_world_camera.times_s.iter().zip(&t_world_camera.poses) {
        let Some(truth_pose) = truth.t_scene_camera.pose_at(*t) else {
            continue;
        };
        let aligned = t_scene_world * est;
        sq_pos += (aligned.translation() - truth_pose.translation()).norm_squared();
        sq_rot += aligned.rotation().angle_to(truth_pose.rotation()).powi(2);
        n += 1;
    }
    let n_f = n.max(1) as f64;
    let metrics = TrajectoryMetrics {
        points: points.len(),
        point_error_m: ErrorStats::of(points.iter().map(|p| p.error_m).collect()),
        ate_m: (sq_pos / n_f).sqrt(),
        rotation_rmse_deg: (sq_rot / n_f).sqrt().to_degrees(),
    };
    Ok((metrics, points))
}

/// The "raw" baseline as a trajectory: the rig held at its first pose for the whole scan.
pub fn constant_pose_trajectory(t_world_camera: &Trajectory) -> Trajectory {
    Trajectory {
        times_s: t_world_camera.times_s.clone(),
        poses: vec![Pose::identity(); t_world_camera.len()],
    }
}

/// Centroid of a cloud, for reports.
pub fn centroid(points: &[[f64; 3]]) -> Vector3<f64> {
    let s = points
        .iter()
        .fold(Vector3::zeros(), |a, p| a + Vector3::new(p[0], p[1], p[2]));
    s / points.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::apply_increment;
    use nalgebra::Isometry3;

    fn truth_and_scan() -> (Truth, Scan, Trajectory) {
        let times: Vec<f64> = (0..=100).map(|i| 100.0 + f64::from(i) * 0.05).collect();
        let sway = |t: f64| {
            let s = (t - 100.0) * 1.3;
            Pose::from_isometry_unchecked(apply_increment(
                &Isometry3::identity(),
                &[
                    0.02 * s.sin(),
                    0.03 * s.cos(),
                    0.1 * s,
                    0.5 * s.sin(),
                    0.3 * s.cos(),
                    20.0,
                ],
            ))
        };
        let t_scene_camera: Trajectory<Scene, Camera> =
            Trajectory::new(times.clone(), times.iter().map(|&t| sway(t)).collect())
                .expect("valid");
        let extrinsic = Pose::from_isometry_unchecked(apply_increment(
            &Isometry3::identity(),
            &[0.01, -0.02, 0.03, 0.2, 0.0, -0.1],
        ));
        let truth = Truth {
            t_scene_camera: t_scene_camera.clone(),
            extrinsic_camera_scanner: extrinsic,
        };
        let n = 500;
        let scan = Scan {
            points: (0..n)
                .map(|i| {
                    let a = f64::from(i) * 0.1;
                    [10.0 * a.cos(), 10.0 * a.sin(), 3.0]
                })
                .collect(),
            time_s: Some(
                (0..n)
                    .map(|i| 100.0 + 5.0 * f64::from(i) / f64::from(n))
                    .collect(),
            ),
            ..Default::default()
        };
        // The estimate lives in W = C at the first time: T_WC = T_SC(t0)^-1 T_SC(t).
        let first = Pose::<World, Scene>::world_at(&t_scene_camera.poses[0]);
        let est = Trajectory::new(
            times,
            t_scene_camera.poses.iter().map(|p| first * p).collect(),
        )
        .expect("valid");
        (truth, scan, est)
    }

    #[test]
    fn the_true_trajectory_scores_zero() {
        let (truth, scan, est) = truth_and_scan();
        let m = evaluate_trajectory(&scan, &est, &truth.extrinsic_camera_scanner, &truth, 0)
            .expect("ok");
        assert!(m.point_error_m.p95 < 1e-9, "{m:?}");
        assert!(m.ate_m < 1e-9 && m.rotation_rmse_deg < 1e-7);
    }

    #[test]
    fn the_raw_baseline_is_far_off() {
        let (truth, scan, est) = truth_and_scan();
        let raw = constant_pose_trajectory(&est);
        let m = evaluate_trajectory(&scan, &raw, &truth.extrinsic_camera_scanner, &truth, 0)
            .expect("ok");
        assert!(m.point_error_m.median > 0.2, "{m:?}");
    }

    #[test]
    fn stats_of_known_values() {
        let s = ErrorStats::of((1..=100).map(f64::from).collect());
        assert_eq!(s.median, 51.0);
        assert_eq!(s.p95, 95.0);
        assert!((s.rmse - (338350.0f64 / 100.0).sqrt()).abs() < 1e-9);
    }
}
