//! The 2-axis laser scanner (DESIGN §2): profile by profile, each point measured from the
//! rig's pose at its own timestamp (that is the distortion), written in the scanner frame L
//! with range noise, intensity = reflectance × incidence cosine + noise, and no return from
//! the sky.

use crate::motion::Motion;
use crate::rng::{Purpose, stream};
use crate::scene::Scene;
use flyscan_pipeline::geometry::scanner_beam;
use flyscan_pipeline::scan::Scan;
use nalgebra::Isometry3;
use rand::Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Nearest and farthest ranges that return a point, metres.
pub const RANGE_LIMITS_M: (f64, f64) = (0.4, 180.0);
/// Range noise: `σ = RANGE_NOISE_M + RANGE_NOISE_PER_M · range`.
pub const RANGE_NOISE_M: f64 = 0.002;
/// Range-proportional part of the range noise (0.1 mm per metre).
pub const RANGE_NOISE_PER_M: f64 = 0.0001;
/// Standard deviation of the additive intensity noise.
pub const INTENSITY_NOISE: f64 = 0.01;

/// The scanner's sampling pattern.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanPattern {
    pub points_per_profile: u32,
    pub profiles: u32,
    pub profile_period_s: f64,
    pub mirror_limit_deg: f64,
    pub head_sweep_deg: f64,
}

impl ScanPattern {
    /// Mirror angle of a row: rows are evenly spaced over [−limit, +limit], centred in their
    /// time slot (`a = −limit + 2 limit (row + ½) / rows`).
    pub fn mirror_rad(&self, row: u32) -> f64 {
        let lim = self.mirror_limit_deg.to_radians();
        -lim + 2.0 * lim * (f64::from(row) + 0.5) / f64::from(self.points_per_profile)
    }

    /// Head azimuth of a column: `b = column · head_sweep / profiles`.
    pub fn azimuth_rad(&self, column: u32) -> f64 {
        f64::from(column) * self.head_sweep_deg.to_radians() / f64::from(self.profiles)
    }

    /// Time of a point: `t = t0 + (column + row / rows) · profile_period`.
    pub fn time_s(&self, t0_s: f64, row: u32, column: u32) -> f64 {
        t0_s + (f64::from(column) + f64::from(row) / f64::from(self.points_per_profile))
            * self.profile_period_s
    }

    /// Angle between neighbouring samples (the larger of the two axes), radians.
    pub fn sample_angle_rad(&self) -> f64 {
        let a = 2.0 * self.mirror_limit_deg.to_radians() / f64::from(self.points_per_profile);
        let b = self.head_sweep_deg.to_radians() / f64::from(self.profiles);
        a.max(b)
    }
}

struct Column {
    points: Vec<[f64; 3]>,
    intensity: Vec<f32>,
    time_s: Vec<f64>,
    row: Vec<u32>,
}

/// Simulates the whole scan. `extrinsic_camera_scanner` is the true (R, T); progress goes
/// from 0 to 1 as profiles finish.
pub fn scan(
    scene: &Scene,
    motion: &Motion,
    extrinsic_camera_scanner: &Isometry3<f64>,
    pattern: &ScanPattern,
    t0_s: f64,
    seed: u64,
    progress: &(dyn Fn(f64) + Sync),
) -> Scan {
    let done = AtomicUsize::new(0);
    let total = pattern.profiles as usize;
    let angle = pattern.sample_angle_rad();
    let columns: Vec<Column> = (0..pattern.profiles)
        .into_par_iter()
        .map(|c| {
            let col = profile(
                scene,
                motion,
                extrinsic_camera_scanner,
                pattern,
                t0_s,
                seed,
                c,
                angle,
            );
            let n = done.fetch_add(1, Ordering::Relaxed) + 1;
            if n.is_multiple_of(8) || n == total {
                progress(n as f64 / total as f64);
            }
            col
        })
        .collect();
    let n: usize = columns.iter().map(|c| c.points.len()).sum();
    let mut out = Scan {
        name: "scan".into(),
        points: Vec::with_capacity(n),
        intensity: Some(Vec::with_capacity(n)),
        time_s: Some(Vec::with_capacity(n)),
        row: Some(Vec::with_capacity(n)),
        column: Some(Vec::with_capacity(n)),
        color: None,
        pose: Isometry3::identity(),
        acquisition_s: None,
    };
    for (c, col) in columns.into_iter().enumerate() {
        out.points.extend(col.points);
        if let Some(v) = out.intensity.as_mut() {
            v.extend(col.intensity);
        }
        if let Some(v) = out.time_s.as_mut() {
            v.extend(col.time_s);
        }
        if let Some(v) = out.column.as_mut() {
            v.extend(std::iter::repeat_n(c as u32, col.row.len()));
        }
        if let Some(v) = out.row.as_mut() {
            v.extend(col.row);
        }
    }
    out
}

#[allow(clippy::too_many_arguments)]
fn profile(
    scene: &Scene,
    motion: &Motion,
    extrinsic: &Isometry3<f64>,
    pattern: &ScanPattern,
    t0_s: f64,
    seed: u64,
    c: u32,
    angle: f64,
) -> Column {
    let rows = pattern.points_per_profile;
    let mut rng = stream(seed, Purpose::Profile, u64::from(c));
    let mut col = Column {
        points: Vec::with_capacity(rows as usize),
        intensity: Vec::with_capacity(rows as usize),
        time_s: Vec::with_capacity(rows as usize),
        row: Vec::with_capacity(rows as usize),
    };
    let b = pattern.azimuth_rad(c);
    for r in 0..rows {
        // Draw the noise first so every row consumes the stream alike, hit or not.
        let n_range: f64 = rng.sample(StandardNormal);
        let n_int: f64 = rng.sample(StandardNormal);
        let t = pattern.time_s(t0_s, r, c);
        let d_l = scanner_beam(pattern.mirror_rad(r), b);
        let t_scene_scanner = motion.t_scene_camera(t) * extrinsic;
        let origin = t_scene_scanner.translation.vector;
        let dir = t_scene_scanner.rotation * d_l;
        let Some(hit) = scene.cast(&origin, &dir, RANGE_LIMITS_M.1) else {
            continue;
        };
        if hit.t < RANGE_LIMITS_M.0 {
            continue;
        }
        let cos = hit.normal.dot(&dir).abs();
        let fw = (hit.t * angle / cos.max(0.2)).min(5.0);
        let app = scene.appearance(&hit, fw);
        let range = hit.t + n_range * (RANGE_NOISE_M + RANGE_NOISE_PER_M * hit.t);
        let p = d_l * range;
        let intensity =
            (f64::from(app.reflectance) * cos + INTENSITY_NOISE * n_int).clamp(0.0, 1.0);
        col.points.push([p.x, p.y, p.z]);
        col.intensity.push(intensity as f32);
        col.time_s.push(t);
        col.row.push(r);
    }
    col
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pattern_follows_the_design() {
        let p = ScanPattern {
            points_per_profile: 256,
            profiles: 120,
            profile_period_s: 5.0 / 120.0,
            mirror_limit_deg: 160.0,
            head_sweep_deg: 180.0,
        };
        assert!((p.mirror_rad(0) + p.mirror_rad(255)).abs() < 1e-12);
        assert!(p.mirror_rad(0) > -160f64.to_radians());
        assert!((p.azimuth_rad(60) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((p.time_s(100.0, 128, 2) - (100.0 + 2.5 * 5.0 / 120.0)).abs() < 1e-12);
    }
}
