//! Point-to-local-surface distance (CloudCompare's C2C with a local model): each compared
//! point's signed distance to a plane, or a quadric, fitted to the reference's points around
//! the point's nearest reference point. Counted only where that neighbourhood is dense, the
//! point lies over it (not past the reference's edge), and both clouds see the surface from
//! the same side; every other point says why it was left out.

use crate::align::knn::PointIndex;
use nalgebra::{Matrix3, Matrix6, SymmetricEigen, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// The local model fitted to the reference's neighbours.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SurfaceModel {
    /// A least-squares plane (principal component analysis).
    #[default]
    Plane,
    /// A height field `w = a u² + b uv + c v² + d u + e v + f` over that plane, for curved
    /// surfaces (columns, vaults); falls back to the plane where it cannot be fitted.
    Quadric,
}

/// Settings of the point-to-surface distance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SurfaceConfig {
    pub model: SurfaceModel,
    /// Radius of the reference neighbourhood around the nearest reference point.
    pub radius_m: f64,
    /// The reference is dense enough where that radius holds at least this many points.
    pub min_neighbours: usize,
    /// At most this many neighbours enter a fit (the nearest).
    pub max_neighbours: usize,
    /// Points whose nearest reference point lies farther have no counterpart (a surface the
    /// reference never saw).
    pub max_distance_m: f64,
    /// Surfaces face each other when their normals, each oriented toward its own scanner,
    /// differ by at most this angle.
    pub max_normal_angle_deg: f64,
}

impl Default for SurfaceConfig {
    fn default() -> Self {
        SurfaceConfig {
            model: SurfaceModel::Plane,
            radius_m: 0.25,
            min_neighbours: 8,
            max_neighbours: 32,
            max_distance_m: 1.0,
            max_normal_angle_deg: 30.0,
        }
    }
}

/// Why a point was not compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Exclusion {
    /// No reference point within `max_distance_m`.
    NoCounterpart,
    /// Fewer than `min_neighbours` reference points around the nearest one.
    SparseReference,
    /// The neighbours lie on a line (a single scan line), so they define no surface.
    DegenerateReference,
    /// The point lies beyond the neighbourhood's edge, off the reference's coverage.
    OffPatch,
    /// The compared cloud has no normal there (too few of its own neighbours).
    NoNormal,
    /// The two clouds see the surface from different sides, or it is not the same surface.
    NotFacing,
}

impl Exclusion {
    /// Every reason, in report order.
    pub const ALL: [Exclusion; 6] = [
        Exclusion::NoCounterpart,
        Exclusion::SparseReference,
        Exclusion::DegenerateReference,
        Exclusion::OffPatch,
        Exclusion::NoNormal,
        Exclusion::NotFacing,
    ];
}

/// One point's result: its signed distance (positive in front of the reference surface,
/// toward the reference scanner), or why it has none. `nearest_m` is the plain closest-point distance, kept for comparison with the
/// paper's C2C.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointDistance {
    pub outcome: Result<f64, Exclusion>,
    pub nearest_m: Option<f64>,
}

/// The reference cloud, indexed once and compared against many times.
pub struct ReferenceSurface<'a> {
    pub points: &'a [[f64; 3]],
    pub index: &'a PointIndex,
    /// The reference scanner's position (orients its normals).
    pub viewpoint: [f64; 3],
}

/// A fitted local surface: centroid, unit normal toward the reference scanner, and (for the
/// quadric) the in-plane axes and coefficients.
struct LocalSurface {
    centroid: Vector3<f64>,
    normal: Vector3<f64>,
    axes: [Vector3<f64>; 2],
    quadric: Option<Vector6<f64>>,
}

impl LocalSurface {
    /// Signed distance of `p` along the normal (the plane's, or the quadric's at p's foot).
    fn signed_distance(&self, p: &Vector3<f64>) -> f64 {
        let d = p - self.centroid;
        let w = d.dot(&self.normal);
        let Some(q) = self.quadric else {
            return w;
        };
        let (u, v) = (d.dot(&self.axes[0]), d.dot(&self.axes[1]));
        let height = q[0] * u * u + q[1] * u * v + q[2] * v * v + q[3] * u + q[4] * v + q[5];
        let du = 2.0 * q[0] * u + q[1] * v + q[3];
        let dv = q[1] * u + 2.0 * q[2] * v + q[4];
        (w - height) / (1.0 + du * du + dv * dv).sqrt()
    }

    /// Distance of `p` from the centroid within the plane.
    fn lateral(&self, p: &Vector3<f64>) -> f64 {
        let d = p - self.centroid;
        (d - self.normal * d.dot(&self.normal)).norm()
    }
}

/// A neighbourhood's principal axes: its centroid, and its spread's axes from the smallest
/// (the normal of a surface, oriented toward `viewpoint`) to the largest.
pub(crate) struct PrincipalAxes {
    pub centroid: Vector3<f64>,
    pub normal: Vector3<f64>,
    pub largest: Vector3<f64>,
}

/// The principal axes of `neighbours` (indices into `points`); None when they lie on a line
/// or a point (the second spread tiny against the first: one scan line).
pub(crate) fn principal_axes(
    points: &[[f64; 3]],
    neighbours: &[(usize, f64)],
    viewpoint: &Vector3<f64>,
) -> Option<PrincipalAxes> {
    let n = neighbours.len() as f64;
    // Moments about the first neighbour, near the centroid, so that far coordinates do not
    // cancel.
    let origin = Vector3::from(points[neighbours.first()?.0]);
    let mut sum = Vector3::zeros();
    for &(i, _) in neighbours {
        sum += Vector3::from(points[i]) - origin;
    }
    let centroid = origin + sum / n;
    let mut cov = Matrix3::zeros();
    for &(i, _) in neighbours {
        let d = Vector3::from(points[i]) - centroid;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov / n);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let (lo, mid, hi) = (
        eig.eigenvalues[order[0]],
        eig.eigenvalues[order[1]],
        eig.eigenvalues[order[2]],
    );
    if hi.is_nan() || hi <= 0.0 || mid < 1e-4 * hi || !lo.is_finite() {
        return None;
    }
    let mut normal: Vector3<f64> = eig.eigenvectors.column(order[0]).into_owned();
    if normal.dot(&(viewpoint - centroid)) < 0.0 {
        normal = -normal;
    }
    Some(PrincipalAxes {
        centroid,
        normal,
        largest: eig.eigenvectors.column(order[2]).into_owned(),
    })
}

/// Fits the local surface to `neighbours` (indices into `points`); None when they lie on a
/// line or a point.
fn fit_surface(
    points: &[[f64; 3]],
    neighbours: &[(usize, f64)],
    viewpoint: &Vector3<f64>,
    model: SurfaceModel,
) -> Option<LocalSurface> {
    let PrincipalAxes {
        centroid,
        normal,
        largest,
    } = principal_axes(points, neighbours, viewpoint)?;
    let axes = [largest, normal.cross(&largest)];
    let quadric = match model {
        SurfaceModel::Plane => None,
        SurfaceModel::Quadric => fit_quadric(points, neighbours, &centroid, &normal, &axes),
    };
    Some(LocalSurface {
        centroid,
        normal,
        axes,
        quadric,
    })
}

/// Least-squares height field over the plane's axes; None with too few neighbours for six
/// coefficients or an ill-conditioned system.
fn fit_quadric(
    points: &[[f64; 3]],
    neighbours: &[(usize, f64)],
    centroid: &Vector3<f64>,
    normal: &Vector3<f64>,
    axes: &[Vector3<f64>; 2],
) -> Option<Vector6<f64>> {
    if neighbours.len() < 10 {
        return None;
    }
    let mut ata = Matrix6::zeros();
    let mut atb = Vector6::zeros();
    for &(i, _) in neighbours {
        let d = Vector3::from(points[i]) - centroid;
        let (u, v, w) = (d.dot(&axes[0]), d.dot(&axes[1]), d.dot(normal));
        let row = Vector6::new(u * u, u * v, v * v, u, v, 1.0);
        ata += row * row.transpose();
        atb += row * w;
    }
    let q = ata.cholesky()?.solve(&atb);
    q.iter().all(|c| c.is_finite()).then_some(q)
}

/// The distance of one point `p` with its own unit normal (oriented toward its scanner, in
/// the reference's frame; None where it has none) to the reference's local surface.
/// `scratch` is reused between calls.
pub fn distance_to_surface(
    p: &[f64; 3],
    normal: Option<&[f64; 3]>,
    reference: &ReferenceSurface<'_>,
    config: &SurfaceConfig,
    scratch: &mut Vec<(usize, f64)>,
) -> PointDistance {
    let Some((nearest, d2)) = reference.index.nearest(p) else {
        return PointDistance {
            outcome: Err(Exclusion::NoCounterpart),
            nearest_m: None,
        };
    };
    let nearest_m = Some(d2.sqrt());
    let outcome = (|| {
        if d2.sqrt() > config.max_distance_m {
            return Err(Exclusion::NoCounterpart);
        }
        reference.index.nearest_k_within(
            &reference.points[nearest],
            config.max_neighbours.max(config.min_neighbours),
            config.radius_m,
            scratch,
        );
        if scratch.len() < config.min_neighbours.max(3) {
            return Err(Exclusion::SparseReference);
        }
        let viewpoint = Vector3::from(reference.viewpoint);
        let surface = fit_surface(reference.points, scratch, &viewpoint, config.model)
            .ok_or(Exclusion::DegenerateReference)?;
        let q = Vector3::from(*p);
        if surface.lateral(&q) > config.radius_m {
            return Err(Exclusion::OffPatch);
        }
        let n = Vector3::from(*normal.ok_or(Exclusion::NoNormal)?);
        if n.dot(&surface.normal) < config.max_normal_angle_deg.to_radians().cos() {
            return Err(Exclusion::NotFacing);
        }
        Ok(surface.signed_distance(&q))
    })();
    PointDistance { outcome, nearest_m }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A noisy-free grid on the plane z = 0 at `step` metres, seen from above.
    fn floor(step: f64, half: i32) -> Vec<[f64; 3]> {
        let mut pts = Vec::new();
        for i in -half..=half {
            for j in -half..=half {
                pts.push([f64::from(i) * step, f64::from(j) * step, 0.0]);
            }
        }
        pts
    }

    fn up() -> Option<[f64; 3]> {
        Some([0.0, 0.0, 1.0])
    }

    /// A reference over `points` seen from `viewpoint`, with its index.
    fn reference<'a>(
        points: &'a [[f64; 3]],
        index: &'a PointIndex,
        viewpoint: [f64; 3],
    ) -> ReferenceSurface<'a> {
        ReferenceSurface {
            points,
            index,
            viewpoint,
        }
    }

    #[test]
    fn a_point_above_a_floor_is_at_its_height_wherever_the_samples_are() {
        let pts = floor(0.05, 20);
        let index = PointIndex::new(&pts);
        let r = reference(&pts, &index, [0.0, 0.0, 2.0]);
        let c = SurfaceConfig::default();
        let mut s = Vec::new();
        // Between samples the closest-point distance overstates the height; the plane does not.
        let d = distance_to_surface(&[0.025, 0.025, 0.003], up().as_ref(), &r, &c, &mut s);
        assert!((d.outcome.expect("compared") - 0.003).abs() < 1e-9);
        assert!(d.nearest_m.expect("nearest") > 0.035);
        // Below the floor (away from the reference scanner) is negative.
        let d = distance_to_surface(&[0.0, 0.0, -0.01], up().as_ref(), &r, &c, &mut s);
        assert!((d.outcome.expect("compared") + 0.01).abs() < 1e-9);
    }

    #[test]
    fn each_reason_to_leave_a_point_out() {
        let pts = floor(0.05, 10);
        let index = PointIndex::new(&pts);
        let r = reference(&pts, &index, [0.0, 0.0, 2.0]);
        let c = SurfaceConfig::default();
        let mut s = Vec::new();
        let out = |p: [f64; 3], n: Option<[f64; 3]>, s: &mut Vec<(usize, f64)>| {
            distance_to_surface(&p, n.as_ref(), &r, &c, s).outcome
        };
        assert_eq!(
            out([0.0, 0.0, 5.0], up(), &mut s),
            Err(Exclusion::NoCounterpart)
        );
        // Past the floor's edge (0.5 m) by more than the radius.
        assert_eq!(out([0.9, 0.0, 0.0], up(), &mut s), Err(Exclusion::OffPatch));
        assert_eq!(out([0.0, 0.0, 0.0], None, &mut s), Err(Exclusion::NoNormal));
        // A wall's normal, or the floor seen from below.
        assert_eq!(
            out([0.0, 0.0, 0.0], Some([1.0, 0.0, 0.0]), &mut s),
            Err(Exclusion::NotFacing)
        );
        assert_eq!(
            out([0.0, 0.0, 0.0], Some([0.0, 0.0, -1.0]), &mut s),
            Err(Exclusion::NotFacing)
        );
        // A sparse reference, and one scan line.
        let sparse = floor(0.5, 3);
        let si = PointIndex::new(&sparse);
        let rs = reference(&sparse, &si, [0.0, 0.0, 2.0]);
        let d = distance_to_surface(&[0.0, 0.0, 0.01], up().as_ref(), &rs, &c, &mut s);
        assert_eq!(d.outcome, Err(Exclusion::SparseReference));
        let line: Vec<[f64; 3]> = (0..50).map(|i| [f64::from(i) * 0.01, 0.0, 0.0]).collect();
        let li = PointIndex::new(&line);
        let rl = reference(&line, &li, [0.0, 0.0, 2.0]);
        let d = distance_to_surface(&[0.2, 0.0, 0.01], up().as_ref(), &rl, &c, &mut s);
        assert_eq!(d.outcome, Err(Exclusion::DegenerateReference));
    }

    #[test]
    fn the_quadric_follows_a_column_the_plane_cuts() {
        // A cylinder of radius 0.3 m about the z axis, seen from outside along +x.
        let mut pts = Vec::new();
        for k in -40..=40 {
            let a = f64::from(k) * 0.01;
            for h in -10..=10 {
                pts.push([0.3 * a.cos(), 0.3 * a.sin(), f64::from(h) * 0.02]);
            }
        }
        let index = PointIndex::new(&pts);
        let r = reference(&pts, &index, [5.0, 0.0, 0.0]);
        let mut s = Vec::new();
        // On the surface between samples; 200 neighbours span about ±6 cm of arc, whose
        // sagitta (a few mm) the plane cannot follow.
        let a = 0.125f64;
        let p = [0.3 * a.cos(), 0.3 * a.sin(), 0.01];
        let n = Some([a.cos(), a.sin(), 0.0]);
        let plane = SurfaceConfig {
            max_neighbours: 200,
            ..SurfaceConfig::default()
        };
        let quadric = SurfaceConfig {
            model: SurfaceModel::Quadric,
            ..plane.clone()
        };
        let dp = distance_to_surface(&p, n.as_ref(), &r, &plane, &mut s)
            .outcome
            .expect("plane");
        let dq = distance_to_surface(&p, n.as_ref(), &r, &quadric, &mut s)
            .outcome
            .expect("quadric");
        assert!(dq.abs() < 2e-4, "quadric {dq}");
        assert!(dp.abs() > 1e-3, "plane {dp} quadric {dq}");
    }

    proptest! {
        /// On any tilted plane, a point's signed distance is its offset along the normal,
        /// whatever the plane's pose.
        #[test]
        fn signed_distance_on_any_plane(
            ax in -1.0f64..1.0, ay in -1.0f64..1.0, az in -3.2f64..3.2,
            tx in -50.0f64..50.0, ty in -50.0f64..50.0, tz in -5.0f64..5.0,
            u in -0.1f64..0.1, v in -0.1f64..0.1, w in -0.5f64..0.5,
        ) {
            let pose = nalgebra::Isometry3::new(
                Vector3::new(tx, ty, tz),
                Vector3::new(ax, ay, az),
            );
            let pts: Vec<[f64; 3]> = floor(0.04, 12)
                .into_iter()
                .map(|p| (pose * nalgebra::Point3::from(p)).coords.into())
                .collect();
            let index = PointIndex::new(&pts);
            let normal = pose.rotation * Vector3::z();
            let viewpoint = pose * nalgebra::Point3::new(0.0, 0.0, 3.0);
            let r = ReferenceSurface { points: &pts, index: &index, viewpoint: viewpoint.coords.into() };
            let p = pose * nalgebra::Point3::new(u, v, w);
            let mut s = Vec::new();
            let d = distance_to_surface(
                &p.coords.into(), Some(&normal.into()), &r, &SurfaceConfig::default(), &mut s,
            );
            let got = d.outcome.expect("compared");
            prop_assert!((got - w).abs() < 1e-7, "{} vs {}", got, w);
        }
    }
}
