//! Timed pose sequences: the TUM text format (`timestamp tx ty tz qx qy qz qw`) and
//! interpolation between poses (linear in translation, slerp in rotation).

use crate::error::{Error, Result};
use crate::pose::{Camera, Frame, Pose, World};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use std::fmt::Write as _;
use std::path::Path;

/// Poses `T_To,From(t)` sorted by strictly increasing time: an estimated trajectory holds
/// `t_world_camera` (the default), the simulator's truth `Trajectory<Scene, Camera>`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectory<To: Frame = World, From: Frame = Camera> {
    pub times_s: Vec<f64>,
    pub poses: Vec<Pose<To, From>>,
}

impl<To: Frame, From: Frame> Trajectory<To, From> {
    /// Builds a trajectory, checking that times are finite and strictly increasing.
    pub fn new(times_s: Vec<f64>, poses: Vec<Pose<To, From>>) -> std::result::Result<Self, String> {
        if times_s.len() != poses.len() {
            return Err(format!("{} times for {} poses", times_s.len(), poses.len()));
        }
        if let Some(i) = times_s.iter().position(|t| !t.is_finite()) {
            return Err(format!("pose {i} has a non-finite time"));
        }
        if let Some(i) = times_s.windows(2).position(|w| w[1] <= w[0]) {
            return Err(format!(
                "time does not increase at pose {}: {} after {}",
                i + 1,
                times_s[i + 1],
                times_s[i]
            ));
        }
        Ok(Trajectory { times_s, poses })
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// Whether there are no poses.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// First and last time, if any.
    pub fn time_range(&self) -> Option<(f64, f64)> {
        Some((*self.times_s.first()?, *self.times_s.last()?))
    }

    /// The pose at time `t`, interpolated between its neighbours; `None` outside the covered
    /// span (extrapolation is the caller's decision, not a silent default).
    pub fn pose_at(&self, t: f64) -> Option<Pose<To, From>> {
        let (lo, hi) = self.time_range()?;
        if !(lo..=hi).contains(&t) {
            return None;
        }
        let k = self.times_s.partition_point(|&x| x <= t);
        if k >= self.len() {
            return self.poses.last().copied();
        }
        let k = k.max(1);
        let (t0, t1) = (self.times_s[k - 1], self.times_s[k]);
        Some(self.poses[k - 1].interpolate(&self.poses[k], (t - t0) / (t1 - t0)))
    }

    /// The pose at `t`, clamped to the first or last pose outside the covered span.
    pub fn pose_at_clamped(&self, t: f64) -> Option<Pose<To, From>> {
        let (lo, hi) = self.time_range()?;
        self.pose_at(t.clamp(lo, hi))
    }

    /// The same poses said to map other frames (see [`Pose::relabel_unchecked`]).
    pub fn relabel_unchecked<To2: Frame, From2: Frame>(self) -> Trajectory<To2, From2> {
        Trajectory {
            times_s: self.times_s,
            poses: self
                .poses
                .into_iter()
                .map(Pose::relabel_unchecked)
                .collect(),
        }
    }

    /// Parses TUM text; `name` is used in error messages. The file does not say its frames:
    /// the type the caller asks for does.
    pub fn parse_tum(text: &str, name: &Path) -> Result<Self> {
        let mut times = Vec::new();
        let mut poses = Vec::new();
        for (lineno, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let vals: std::result::Result<Vec<f64>, _> =
                line.split_whitespace().map(str::parse::<f64>).collect();
            let vals =
                vals.map_err(|e| Error::invalid(name, format!("line {}: {e}", lineno + 1)))?;
            if vals.len() != 8 {
                return Err(Error::invalid(
                    name,
                    format!(
                        "line {}: expected 8 values (t tx ty tz qx qy qz qw), got {}",
                        lineno + 1,
                        vals.len()
                    ),
                ));
            }
            if vals.iter().any(|v| !v.is_finite()) {
                return Err(Error::invalid(
                    name,
                    format!("line {}: non-finite value", lineno + 1),
                ));
            }
            let q = Quaternion::new(vals[7], vals[4], vals[5], vals[6]);
            if q.norm() < 1e-6 {
                return Err(Error::invalid(
                    name,
                    format!("line {}: zero quaternion", lineno + 1),
                ));
            }
            times.push(vals[0]);
            poses.push(Pose::from_parts(
                Vector3::new(vals[1], vals[2], vals[3]),
                UnitQuaternion::from_quaternion(q),
            ));
        }
        Trajectory::new(times, poses).map_err(|m| Error::invalid(name, m))
    }

    /// Reads a TUM file.
    pub fn read_tum(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse_tum(&text, path)
    }

    /// TUM text with enough digits for absolute GPS/Unix times to the microsecond.
    pub fn to_tum(&self) -> String {
        let mut out = String::with_capacity(self.len() * 96);
        out.push_str("# timestamp tx ty tz qx qy qz qw\n");
        for (t, p) in self.times_s.iter().zip(&self.poses) {
            let v = p.translation();
            let mut q = *p.rotation().quaternion();
            if q.w < 0.0 {
                q = -q;
            }
            let _ = writeln!(
                out,
                "{t:.9} {:.9} {:.9} {:.9} {:.12} {:.12} {:.12} {:.12}",
                v.x, v.y, v.z, q.i, q.j, q.k, q.w
            );
        }
        out
    }

    /// Writes a TUM file atomically.
    pub fn write_tum(&self, path: &Path) -> Result<()> {
        crate::formats::write_atomically(path, self.to_tum().as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::apply_increment;
    use nalgebra::Isometry3;

    #[test]
    fn tum_round_trip_and_interpolation() {
        let p0 = Isometry3::identity();
        let p1 = apply_increment(&p0, &[0.0, 0.0, 0.2, 1.0, 0.0, 0.0]);
        let t0 = 1_765_584_000.25;
        let poses = vec![
            Pose::from_isometry_unchecked(p0),
            Pose::from_isometry_unchecked(p1),
        ];
        let traj: Trajectory = Trajectory::new(vec![t0, t0 + 1.0], poses).expect("valid");
        let back: Trajectory =
            Trajectory::parse_tum(&traj.to_tum(), Path::new("x.tum")).expect("parse");
        assert!((back.times_s[0] - t0).abs() < 1e-6);
        let mid = back.pose_at(t0 + 0.5).expect("inside");
        assert!((mid.translation().x - 0.5).abs() < 1e-9);
        assert!((mid.rotation().angle() - 0.1).abs() < 1e-9);
        assert!(back.pose_at(t0 + 2.0).is_none());
    }

    #[test]
    fn rejects_bad_tum() {
        let e: Result<Trajectory> =
            Trajectory::parse_tum("1 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n", Path::new("b.tum"));
        assert!(e.unwrap_err().to_string().contains("does not increase"));
        let e: Result<Trajectory> = Trajectory::parse_tum("1 0 0 0 0 0 1\n", Path::new("b.tum"));
        assert!(e.unwrap_err().to_string().contains("expected 8 values"));
    }
}
