//! Rectification proper (DESIGN §4 step 6): every raw point moved by the pose at its own timestamp
//! into the world frame W, `p_W = T_WC(t) (R p_L + T)`, then coloured from the frame of its time.

use crate::error::{Error, Result};
use crate::frames::FrameInfo;
use crate::geometry::equirect_project;
use crate::pose::{Camera, Pose, Scanner};
use crate::scan::Scan;
use crate::trajectory::Trajectory;
use nalgebra::{Isometry3, Point3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// How far outside the trajectory's time span a point may lie and still be rectified with
/// the nearest end pose; points beyond are dropped and counted, never guessed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RectifyConfig {
    /// Seconds beyond the first/last pose a point may be clamped to the end pose.
    pub max_clamp_s: f64,
}

impl Default for RectifyConfig {
    fn default() -> Self {
        RectifyConfig { max_clamp_s: 0.1 }
    }
}

impl RectifyConfig {
    /// Checks the setting.
    pub fn validate(&self) -> Result<()> {
        crate::config::Rules::new("rectify").non_negative("max_clamp_s", self.max_clamp_s)
    }
}

/// What rectification did, for diagnostics.json.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct RectifyDiagnostics {
    pub points_in: usize,
    pub points_out: usize,
    /// Points dropped because their time lies too far outside the trajectory.
    pub dropped_outside_trajectory: usize,
    /// Points that were clamped to an end pose (within `max_clamp_s`).
    pub clamped_to_end_pose: usize,
    /// Points that received a colour from a frame.
    pub coloured: usize,
}

/// Moves every point of a raw scan (in L, with per-point time) into W. Attributes travel with
/// their points; the pose field of the result is the identity (points are in W).
pub fn move_points(
    raw: &Scan,
    t_world_camera: &Trajectory,
    extrinsic_camera_scanner: &Pose<Camera, Scanner>,
    config: &RectifyConfig,
) -> Result<(Scan, RectifyDiagnostics)> {
    let times = raw.time_s.as_ref().ok_or_else(|| {
        Error::input(
            "scan",
            "the scan has no per-point time: it cannot be rectified",
        )
    })?;
    let (lo, hi) = t_world_camera
        .time_range()
        .ok_or_else(|| Error::input("trajectory", "the trajectory is empty"))?;
    let moved: Vec<Option<([f64; 3], bool)>> = raw
        .points
        .par_iter()
        .zip(times.par_iter())
        .map(|(p, &t)| {
            let clamped = t < lo || t > hi;
            if t < lo - config.max_clamp_s || t > hi + config.max_clamp_s {
                return None;
            }
            let pose = t_world_camera.pose_at_clamped(t)?;
            let q = pose * (extrinsic_camera_scanner * Point3::new(p[0], p[1], p[2]));
            Some(([q.x, q.y, q.z], clamped))
        })
        .collect();
    let keep: Vec<bool> = moved.iter().map(Option::is_some).collect();
    let mut diagnostics = RectifyDiagnostics {
        points_in: raw.len(),
        dropped_outside_trajectory: keep.iter().filter(|k| !**k).count(),
        clamped_to_end_pose: moved.iter().flatten().filter(|(_, c)| *c).count(),
        ..Default::default()
    };
    if diagnostics.dropped_outside_trajectory == raw.len() && !raw.is_empty() {
        return Err(Error::input(
            "trajectory",
            format!(
                "the scan's times ({:.3}..{:.3} s) do not overlap the trajectory \
                 ({lo:.3}..{hi:.3} s)",
                raw.time_range().map_or(f64::NAN, |r| r.0),
                raw.time_range().map_or(f64::NAN, |r| r.1)
            ),
        ));
    }
    fn filter<T: Copy>(values: &Option<Vec<T>>, keep: &[bool]) -> Option<Vec<T>> {
        values.as_ref().map(|v| select(v, keep))
    }
    let out = Scan {
        name: raw.name.clone(),
        points: moved.into_iter().flatten().map(|(p, _)| p).collect(),
        intensity: filter(&raw.intensity, &keep),
        time_s: filter(&raw.time_s, &keep),
        row: filter(&raw.row, &keep),
        column: filter(&raw.column, &keep),
        color: filter(&raw.color, &keep),
        pose: Isometry3::identity(),
        acquisition_s: raw.acquisition_s,
    };
    diagnostics.points_out = out.len();
    Ok((out, diagnostics))
}

fn select<T: Copy>(values: &[T], keep: &[bool]) -> Vec<T> {
    values
        .iter()
        .zip(keep)
        .filter(|(_, k)| **k)
        .map(|(v, _)| *v)
        .collect()
}

/// Colours a rectified scan (points in W, sorted by time) from the panoramas: each point takes
/// the colour where it projects in the frame whose exposure midpoint is nearest its time, seen
/// from that frame's pose. Frames are decoded one at a time per worker thread. Occlusion between
/// the scanner's and the camera's viewpoints (tens of centimetres apart) is not modelled.
pub fn colorize(
    scan_w: &mut Scan,
    frames: &[FrameInfo],
    t_world_camera: &Trajectory,
    load_rgb: &(dyn Fn(usize) -> Result<image::RgbImage> + Sync),
    progress: &(dyn Fn(f64) + Sync),
) -> Result<usize> {
    let Some(times) = scan_w.time_s.as_ref() else {
        return Err(Error::input(
            "scan",
            "the scan has no per-point time: it cannot be coloured",
        ));
    };
    if frames.is_empty() {
        return Ok(0);
    }
    let mids: Vec<f64> = frames.iter().map(FrameInfo::t_mid_s).collect();
    // Points are grouped by their nearest frame; the scan is sorted by time, so each group is a
    // contiguous range found by the midpoints between consecutive frame times.
    let mut bounds = Vec::with_capacity(frames.len() + 1);
    bounds.push(0usize);
    for k in 1..frames.len() {
        let split = 0.5 * (mids[k - 1] + mids[k]);
        bounds.push(times.partition_point(|&t| t < split));
    }
    bounds.push(times.len());
    let done = std::sync::atomic::AtomicUsize::new(0);
    let colours: Vec<Result<Vec<Option<[u8; 3]>>>> = (0..frames.len())
        .into_par_iter()
        .map(|k| {
            let range = bounds[k]..bounds[k + 1];
            if range.is_empty() {
                return Ok(Vec::new());
            }
            let Some(pose) = t_world_camera.pose_at_clamped(mids[k]) else {
                return Ok(vec![None; range.len()]);
            };
            let img = load_rgb(k)?;
            let (w, h) = (f64::from(img.width()), f64::from(img.height()));
            let inv = pose.inverse();
            let out = scan_w.points[range]
                .iter()
                .map(|p| {
                    let c = inv * Point3::new(p[0], p[1], p[2]);
                    let (u, v) = equirect_project(&c.coords, w, h);
                    if !(u.is_finite() && v.is_finite()) {
                        return None;
                    }
                    let i = (u as u32).min(img.width() - 1);
                    let j = (v as u32).min(img.height() - 1);
                    Some(img.get_pixel(i, j).0)
                })
                .collect();
            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(n as f64 / frames.len() as f64);
            Ok(out)
        })
        .collect();
    let mut all = Vec::with_capacity(scan_w.len());
    for c in colours {
        all.extend(c?);
    }
    let coloured = all.iter().filter(|c| c.is_some()).count();
    scan_w.color = Some(all.into_iter().map(|c| c.unwrap_or([0, 0, 0])).collect());
    Ok(coloured)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::apply_increment;

    #[test]
    fn moves_each_point_by_its_own_pose() {
        let t0 = 1000.0;
        let poses = vec![
            Pose::identity(),
            Pose::from_isometry_unchecked(apply_increment(
                &Isometry3::identity(),
                &[0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            )),
        ];
        let traj = Trajectory::new(vec![t0, t0 + 1.0], poses).expect("valid");
        let extrinsic = Pose::from_isometry_unchecked(apply_increment(
            &Isometry3::identity(),
            &[0.0, 0.0, 0.0, 0.0, 0.0, 0.5],
        ));
        let raw = Scan {
            points: vec![[1.0, 0.0, 0.0]; 3],
            time_s: Some(vec![t0, t0 + 0.5, t0 + 5.0]),
            intensity: Some(vec![0.1, 0.2, 0.3]),
            ..Default::default()
        };
        let (out, d) = move_points(&raw, &traj, &extrinsic, &RectifyConfig::default()).expect("ok");
        assert_eq!(d.dropped_outside_trajectory, 1);
        assert_eq!(out.points, vec![[1.0, 0.0, 0.5], [1.5, 0.0, 0.5]]);
        assert_eq!(out.intensity, Some(vec![0.1, 0.2]));
    }

    #[test]
    fn refuses_a_scan_outside_the_trajectory() {
        let traj = Trajectory::new(vec![0.0, 1.0], vec![Pose::identity(); 2]).expect("valid");
        let raw = Scan {
            points: vec![[1.0, 0.0, 0.0]],
            time_s: Some(vec![50.0]),
            ..Default::default()
        };
        let e = move_points(&raw, &traj, &Pose::identity(), &RectifyConfig::default());
        assert!(e.unwrap_err().to_string().contains("do not overlap"));
    }
}
