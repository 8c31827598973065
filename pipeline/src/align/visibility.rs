//! Free-space consistency of a registration: a scanner sees along its rays, so the space in
//! front of the first surface it hit is empty. Under a wrong transform (a symmetric building
//! registered a quarter turn off: its walls, terraces and ground agree almost as well as under
//! the right one, and where the other scan saw more they agree better) some of one scan's
//! points land where the other scan saw through; under the right one almost none do. The
//! share of such points, both ways round, is what tells the two apart when the agreement
//! score cannot.
//!
//! Each scan's view is a [`RangeImage`] from its viewpoint: per direction bin (equirectangular,
//! `resolution_rad` wide) the nearest range any of its points has in that bin or its eight
//! neighbours, so that a bin straddling an edge keeps its foreground. A point conflicts when it
//! lies nearer than that by more than a margin (`margin_m`, or `margin_fraction` of the range:
//! a moving scanner's viewpoint is only where it was on average). Empty bins say nothing.

use super::knn::PointIndex;
use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// Settings of the free-space check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FreeSpaceConfig {
    /// A hypothesis is ranked by its agreement minus this times its conflicts (both ways);
    /// 0 turns the check off.
    pub weight: f64,
    /// A point conflicts when it lies nearer than the other scan's first surface by more than
    /// this…
    pub margin_m: f64,
    /// …or this fraction of that surface's range, whichever is larger.
    pub margin_fraction: f64,
    /// Direction bins are this many angular point spacings wide (spacing over median range)…
    pub resolution_spacings: f64,
    /// …within these bounds, degrees.
    pub min_resolution_deg: f64,
    pub max_resolution_deg: f64,
    /// Points tested per direction at most (an even stride).
    pub max_points: usize,
}

impl Default for FreeSpaceConfig {
    fn default() -> Self {
        FreeSpaceConfig {
            weight: 10.0,
            margin_m: 0.5,
            margin_fraction: 0.02,
            resolution_spacings: 2.0,
            min_resolution_deg: 0.2,
            max_resolution_deg: 2.0,
            max_points: 20_000,
        }
    }
}

/// What a scanner saw from its viewpoint: the nearest range per direction bin.
#[derive(Debug, Clone)]
pub struct RangeImage {
    viewpoint: Vector3<f64>,
    resolution_rad: f64,
    width: usize,
    height: usize,
    /// Nearest range over each bin and its neighbours; infinite where nothing was seen.
    nearest: Vec<f32>,
}

impl RangeImage {
    /// The view of `points` from `viewpoint` with bins `resolution_rad` wide (at least 0.1°:
    /// finer would cost memory, 26 MB a copy at 0.1°).
    pub fn new(points: &[[f64; 3]], viewpoint: &[f64; 3], resolution_rad: f64) -> RangeImage {
        let resolution_rad = resolution_rad.max(0.1f64.to_radians());
        let width = (TAU / resolution_rad).ceil() as usize;
        let height = (PI / resolution_rad).ceil() as usize;
        let mut image = RangeImage {
            viewpoint: Vector3::from(*viewpoint),
            resolution_rad,
            width,
            height,
            nearest: vec![f32::INFINITY; width * height],
        };
        let mut raw = vec![f32::INFINITY; width * height];
        for p in points {
            if let Some((k, r)) = image.bin(&Vector3::from(*p)) {
                raw[k] = raw[k].min(r as f32);
            }
        }
        for row in 0..height {
            for col in 0..width {
                let mut m = f32::INFINITY;
                for dr in [-1i64, 0, 1] {
                    let r = row as i64 + dr;
                    if r < 0 || r >= height as i64 {
                        continue;
                    }
                    for dc in [-1i64, 0, 1] {
                        // Azimuth wraps around.
                        let c = (col as i64 + dc).rem_euclid(width as i64);
                        m = m.min(raw[r as usize * width + c as usize]);
                    }
                }
                image.nearest[row * width + col] = m;
            }
        }
        image
    }

    /// The bin of a point (in the image's frame) and its range; `None` at the viewpoint.
    fn bin(&self, p: &Vector3<f64>) -> Option<(usize, f64)> {
        let d = p - self.viewpoint;
        let r = d.norm();
        if r.is_nan() || r <= 1e-6 || r.is_infinite() {
            return None;
        }
        let azimuth = d.y.atan2(d.x) + PI;
        let elevation = (d.z / r).clamp(-1.0, 1.0).asin() + 0.5 * PI;
        let col = ((azimuth / self.resolution_rad) as usize).min(self.width - 1);
        let row = ((elevation / self.resolution_rad) as usize).min(self.height - 1);
        Some((row * self.width + col, r))
    }

    /// Whether the scanner saw beyond `p` (in the image's frame) by more than the margin.
    pub fn sees_through(&self, p: &Vector3<f64>, margin_m: f64, margin_fraction: f64) -> bool {
        let Some((k, r)) = self.bin(p) else {
            return false;
        };
        let seen = f64::from(self.nearest[k]);
        seen.is_finite() && r < seen - margin_m.max(margin_fraction * seen)
    }
}

/// The bin width for a cloud: `resolution_spacings` angular point spacings (its median point
/// spacing over its median range from the viewpoint), within the configured bounds.
pub fn resolution_for(
    points: &[[f64; 3]],
    viewpoint: &[f64; 3],
    spacing_m: f64,
    config: &FreeSpaceConfig,
) -> f64 {
    let v = Vector3::from(*viewpoint);
    let step = (points.len() / 2000).max(1);
    let mut ranges: Vec<f64> = points
        .iter()
        .step_by(step)
        .map(|p| (Vector3::from(*p) - v).norm())
        .filter(|r| *r > 1e-6)
        .collect();
    let lo = config.min_resolution_deg.to_radians();
    let hi = config.max_resolution_deg.to_radians().max(lo);
    if ranges.is_empty() || spacing_m.is_nan() || spacing_m <= 0.0 {
        return hi;
    }
    let mid = ranges.len() / 2;
    let (_, median, _) = ranges.select_nth_unstable_by(mid, f64::total_cmp);
    (config.resolution_spacings * spacing_m / *median).clamp(lo, hi)
}

/// The range image of a cloud for the free-space check, its bins sized by its own spacing.
pub fn view_of(points: &[[f64; 3]], viewpoint: &[f64; 3], config: &FreeSpaceConfig) -> RangeImage {
    let index = PointIndex::new(points);
    let spacing = super::median_spacing(points, &index);
    RangeImage::new(
        points,
        viewpoint,
        resolution_for(points, viewpoint, spacing, config),
    )
}

/// Share of `points` (at most `max_points` of them, an even stride), moved by `t_view_points`
/// into the image's frame, that the image's scanner saw through.
pub fn conflict_share(
    points: &[[f64; 3]],
    t_view_points: &Isometry3<f64>,
    image: &RangeImage,
    config: &FreeSpaceConfig,
) -> f64 {
    if points.is_empty() {
        return 0.0;
    }
    let step = (points.len() / config.max_points.max(1)).max(1);
    let (mut tested, mut conflicts) = (0usize, 0usize);
    for p in points.iter().step_by(step) {
        tested += 1;
        let q = t_view_points * Point3::from(*p);
        if image.sees_through(&q.coords, config.margin_m, config.margin_fraction) {
            conflicts += 1;
        }
    }
    conflicts as f64 / tested as f64
}

/// Conflicts of a registration both ways round: the source's points the target saw through,
/// plus the target's points the source saw through.
pub fn conflicts_both_ways(
    source: &[[f64; 3]],
    source_view: &RangeImage,
    target: &[[f64; 3]],
    target_view: &RangeImage,
    t_target_source: &Isometry3<f64>,
    config: &FreeSpaceConfig,
) -> f64 {
    conflict_share(source, t_target_source, target_view, config)
        + conflict_share(target, &t_target_source.inverse(), source_view, config)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A room 10 m x 10 m x 3 m around the origin (floor, walls, ceiling) with a pillar at
    /// (3, 0) that breaks its symmetry, sampled every 0.1 m.
    fn room() -> Vec<[f64; 3]> {
        let mut pts = Vec::new();
        let steps = |a: f64, b: f64| {
            let n = ((b - a) / 0.1).round() as i32;
            (0..=n).map(move |k| a + f64::from(k) * 0.1)
        };
        for x in steps(-5.0, 5.0) {
            for y in steps(-5.0, 5.0) {
                pts.push([x, y, -1.5]);
                pts.push([x, y, 1.5]);
            }
            for z in steps(-1.5, 1.5) {
                pts.push([x, -5.0, z]);
                pts.push([x, 5.0, z]);
                pts.push([-5.0, x, z]);
                pts.push([5.0, x, z]);
            }
        }
        for z in steps(-1.5, 1.5) {
            for a in steps(-0.3, 0.3) {
                pts.push([2.7, a, z]);
                pts.push([3.3, a, z]);
                pts.push([3.0 + a, -0.3, z]);
                pts.push([3.0 + a, 0.3, z]);
            }
        }
        pts
    }

    #[test]
    fn the_right_pose_has_no_conflicts_and_a_quarter_turn_has_some() {
        let config = FreeSpaceConfig::default();
        let points = room();
        let view = view_of(&points, &[0.0; 3], &config);
        let right = conflict_share(&points, &Isometry3::identity(), &view, &config);
        assert_eq!(right, 0.0);
        // A quarter turn maps the room onto itself but the pillar into the open room.
        let turned = Isometry3::rotation(Vector3::new(0.0, 0.0, 0.5 * PI));
        let wrong = conflict_share(&points, &turned, &view, &config);
        assert!(wrong > 0.005, "{wrong}");
        let both = conflicts_both_ways(&points, &view, &points, &view, &turned, &config);
        assert!(both >= wrong);
    }

    #[test]
    fn points_behind_a_surface_or_in_empty_directions_do_not_conflict() {
        let config = FreeSpaceConfig::default();
        // One wall at x = 5 seen from the origin.
        let wall: Vec<[f64; 3]> = (0..=40)
            .flat_map(|i| {
                (0..=40).map(move |j| [5.0, -2.0 + 0.1 * f64::from(i), -2.0 + 0.1 * f64::from(j)])
            })
            .collect();
        let view = view_of(&wall, &[0.0; 3], &config);
        assert!(view.sees_through(&Vector3::new(3.0, 0.0, 0.0), 0.5, 0.02));
        assert!(!view.sees_through(&Vector3::new(4.8, 0.0, 0.0), 0.5, 0.02));
        assert!(!view.sees_through(&Vector3::new(8.0, 0.0, 0.0), 0.5, 0.02));
        assert!(!view.sees_through(&Vector3::new(-3.0, 0.0, 0.0), 0.5, 0.02));
        assert!(!view.sees_through(&Vector3::zeros(), 0.5, 0.02));
        assert_eq!(
            conflict_share(&[], &Isometry3::identity(), &view, &config),
            0.0
        );
    }

    #[test]
    fn bins_follow_the_cloud_spacing_within_bounds() {
        let config = FreeSpaceConfig::default();
        let pts = [[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [-10.0, 0.0, 0.0]];
        let r = resolution_for(&pts, &[0.0; 3], 0.05, &config);
        assert!((r - 0.01).abs() < 1e-12, "{r}");
        let fine = resolution_for(&pts, &[0.0; 3], 1e-4, &config);
        assert_eq!(fine, config.min_resolution_deg.to_radians());
        let coarse = resolution_for(&pts, &[0.0; 3], 5.0, &config);
        assert_eq!(coarse, config.max_resolution_deg.to_radians());
        assert_eq!(resolution_for(&[], &[0.0; 3], 0.05, &config), coarse);
    }
}
