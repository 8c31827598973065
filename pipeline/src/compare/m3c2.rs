//! M3C2 (Lague, Brodu and Leroux 2013): at core points of the compared cloud, a normal from
//! the reference at a coarse scale, a cylinder along it, and the distance between the mean
//! positions of the two clouds' points inside, with a 95 % level of detection. Robust to the
//! clouds' different sampling and roughness, and defined for surfaces seen from both sides
//! (each side's cylinder holds only what lies within its depth).

use super::surface::principal_axes;
use crate::align::knn::PointIndex;
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Settings of M3C2.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct M3c2Config {
    /// Core points: at most this many, evenly spread over the compared cloud.
    pub core_points: usize,
    /// Radius of the reference neighbourhood the normal is fitted to (Lague's D / 2).
    pub normal_radius_m: f64,
    /// Radius of the projection cylinder (Lague's d / 2).
    pub cylinder_radius_m: f64,
    /// Half-length of the cylinder along the normal.
    pub max_depth_m: f64,
    /// Each cloud needs at least this many points in the cylinder.
    pub min_points: usize,
    /// At most this many nearest points of each cloud are looked at per cylinder.
    pub max_points_per_cylinder: usize,
}

impl Default for M3c2Config {
    fn default() -> Self {
        M3c2Config {
            core_points: 20_000,
            normal_radius_m: 0.5,
            cylinder_radius_m: 0.1,
            max_depth_m: 1.0,
            min_points: 5,
            max_points_per_cylinder: 400,
        }
    }
}

/// One cloud, indexed, with the scanner position that orients normals.
pub struct IndexedCloud<'a> {
    pub points: &'a [[f64; 3]],
    pub index: &'a PointIndex,
    pub viewpoint: [f64; 3],
}

/// The distance at one core point: positive when the compared cloud lies in front of the
/// reference (toward the reference scanner); `lod95_m` its 95 % level of detection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct M3c2Distance {
    pub distance_m: f64,
    pub lod95_m: f64,
}

/// M3C2 at every core point (`None` where a cylinder holds too few points of either cloud or
/// the reference gives no normal). `registration_m` enters the level of detection as the
/// registration's own error.
pub fn m3c2(
    core: &[[f64; 3]],
    compared: &IndexedCloud<'_>,
    reference: &IndexedCloud<'_>,
    registration_m: f64,
    config: &M3c2Config,
) -> Vec<Option<M3c2Distance>> {
    core.par_iter()
        .map_init(Vec::new, |scratch, c| {
            let normal = reference_normal(c, reference, config, scratch)?;
            let (m1, v1, n1) = cylinder_stats(c, &normal, reference, config, scratch)?;
            let (m2, v2, n2) = cylinder_stats(c, &normal, compared, config, scratch)?;
            let lod95_m = 1.96 * (v1 / n1 + v2 / n2).sqrt() + registration_m;
            Some(M3c2Distance {
                distance_m: m2 - m1,
                lod95_m,
            })
        })
        .collect()
}

fn reference_normal(
    c: &[f64; 3],
    reference: &IndexedCloud<'_>,
    config: &M3c2Config,
    scratch: &mut Vec<(usize, f64)>,
) -> Option<Vector3<f64>> {
    reference.index.nearest_k_within(
        c,
        config.max_points_per_cylinder,
        config.normal_radius_m,
        scratch,
    );
    if scratch.len() < config.min_points.max(6) {
        return None;
    }
    principal_axes(
        reference.points,
        scratch,
        &Vector3::from(reference.viewpoint),
    )
    .map(|axes| axes.normal)
}

/// Mean and variance of the positions along `normal` of one cloud's points inside the
/// cylinder through `c`, and their count (as f64).
fn cylinder_stats(
    c: &[f64; 3],
    normal: &Vector3<f64>,
    cloud: &IndexedCloud<'_>,
    config: &M3c2Config,
    scratch: &mut Vec<(usize, f64)>,
) -> Option<(f64, f64, f64)> {
    let r = config.cylinder_radius_m;
    let reach = (r * r + config.max_depth_m * config.max_depth_m).sqrt();
    let origin = Vector3::from(*c);
    // The nearest points within the cylinder's reach: where a surface crosses the axis far
    // from `c`, its nearest points are those around the crossing, inside the cylinder.
    cloud
        .index
        .nearest_k_within(c, config.max_points_per_cylinder, reach, scratch);
    let mut sum = 0.0;
    let mut sum2 = 0.0;
    let mut count = 0usize;
    for &(i, _) in scratch.iter() {
        let d = Vector3::from(cloud.points[i]) - origin;
        let along = d.dot(normal);
        if along.abs() > config.max_depth_m || (d - normal * along).norm() > r {
            continue;
        }
        sum += along;
        sum2 += along * along;
        count += 1;
    }
    if count < config.min_points.max(2) {
        return None;
    }
    let n = count as f64;
    let mean = sum / n;
    let var = ((sum2 - n * mean * mean) / (n - 1.0)).max(0.0);
    Some((mean, var, n))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane_at(z: f64, step: f64, jitter: u64) -> Vec<[f64; 3]> {
        let mut pts = Vec::new();
        let mut state = jitter;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        for i in -20..=20 {
            for j in -20..=20 {
                pts.push([
                    f64::from(i) * step + step * next(),
                    f64::from(j) * step + step * next(),
                    z + 0.002 * next(),
                ]);
            }
        }
        pts
    }

    #[test]
    fn the_offset_between_two_differently_sampled_planes() {
        let reference = plane_at(0.0, 0.045, 1);
        let compared = plane_at(0.015, 0.035, 2);
        let (ri, ci) = (PointIndex::new(&reference), PointIndex::new(&compared));
        let r = IndexedCloud {
            points: &reference,
            index: &ri,
            viewpoint: [0.0, 0.0, 3.0],
        };
        let c = IndexedCloud {
            points: &compared,
            index: &ci,
            viewpoint: [0.0, 0.0, 3.0],
        };
        let core: Vec<[f64; 3]> = compared.iter().step_by(37).copied().collect();
        let config = M3c2Config::default();
        let d = m3c2(&core, &c, &r, 0.0, &config);
        let found: Vec<M3c2Distance> = d.into_iter().flatten().collect();
        assert!(found.len() > core.len() / 2);
        for f in &found {
            assert!((f.distance_m - 0.015).abs() < 0.002, "{f:?}");
            assert!(f.lod95_m < 0.005 && f.distance_m > f.lod95_m);
        }
        // Below the reference, seen from above: negative.
        let below = plane_at(-0.02, 0.03, 3);
        let bi = PointIndex::new(&below);
        let b = IndexedCloud {
            points: &below,
            index: &bi,
            viewpoint: [0.0, 0.0, 3.0],
        };
        let d = m3c2(&core, &b, &r, 0.0, &config);
        assert!(
            d.iter()
                .flatten()
                .all(|f| (f.distance_m + 0.02).abs() < 0.002)
        );
        // Nothing of the compared cloud within the cylinder's depth: no distance.
        let far = plane_at(2.0, 0.03, 4);
        let fi = PointIndex::new(&far);
        let f = IndexedCloud {
            points: &far,
            index: &fi,
            viewpoint: [0.0, 0.0, 3.0],
        };
        assert!(
            m3c2(&core, &f, &r, 0.0, &config)
                .iter()
                .all(Option::is_none)
        );
    }
}
