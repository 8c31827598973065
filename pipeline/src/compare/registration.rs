//! Registration of a cloud onto the reference it is compared with, and whether to trust it.
//! A ground scan sees the walls and an aerial one also the roofs and the far ground, so the
//! overlap is partial by nature: the registration is tried both ways (cloud onto reference,
//! and reference onto cloud, inverted) and judged by what it leaves, not by how much of one
//! cloud it explains: the inliers' residual, the share of each cloud they cover, and whether
//! their surfaces pin all six degrees of freedom (one wall alone leaves a slide along it).

use crate::align::icp::{IcpTarget, transform_points};
use crate::align::knn::PointIndex;
use crate::align::{
    AlignCloud, AlignConfig, PairRegistration, PreparedTarget, Route, prepare_target, register_pair,
};
use nalgebra::{Isometry3, Matrix3, Matrix6, SymmetricEigen, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// When a registration onto the reference is trusted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrustConfig {
    /// A point is an inlier when its point-to-plane residual is below this and its nearest
    /// reference point lies within this or `pairing_spacings` reference point spacings,
    /// whichever is larger (a sparse reference's nearest point on the same surface lies that
    /// far); a reference point is covered likewise by the cloud's spacing.
    pub inlier_m: f64,
    pub pairing_spacings: f64,
    /// The inliers must cover at least this share of the smaller side (cloud or reference).
    pub min_overlap: f64,
    /// …and number at least this many thinned points.
    pub min_inliers: usize,
    /// Largest RMS point-to-plane residual of the inliers.
    pub max_rmse_m: f64,
    /// The inliers' normals must span every direction: the smallest eigenvalue of their
    /// translational information (the mean of n nᵀ, 1/3 each for an even spread) at least
    /// this; likewise for rotation, with lever arms scaled by the inliers' RMS radius.
    pub min_constraint: f64,
    /// The registration accepts routes whose agreement score is at least this (the trust
    /// checks above then decide).
    pub min_score: f64,
}

impl Default for TrustConfig {
    fn default() -> Self {
        TrustConfig {
            inlier_m: 0.05,
            pairing_spacings: 2.0,
            min_overlap: 0.05,
            min_inliers: 300,
            max_rmse_m: 0.03,
            min_constraint: 0.01,
            min_score: 0.05,
        }
    }
}

/// Why a registration is not trusted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefusalReason {
    /// No route registered the clouds at all.
    NotRegistered,
    /// Too little of either cloud agrees under the transform.
    TooLittleOverlap,
    /// The agreeing points still lie too far from the reference's surfaces.
    ResidualTooLarge,
    /// The agreeing surfaces leave a direction free (e.g. one wall, a flat floor).
    Degenerate,
}

/// The verdict on a registration, with the reason when it is refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "verdict", rename_all = "snake_case")]
pub enum RegistrationVerdict {
    Trusted,
    Refused {
        reason: RefusalReason,
        detail: String,
    },
}

impl RegistrationVerdict {
    /// Whether the comparison may go on.
    pub fn is_trusted(&self) -> bool {
        matches!(self, RegistrationVerdict::Trusted)
    }
}

/// The registration of a cloud onto the reference and the figures it was judged by.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReferenceRegistration {
    /// Maps the compared cloud's frame into the reference's.
    pub t_reference_cloud: Isometry3<f64>,
    pub route: Option<Route>,
    /// Which way round it registered: `cloud_onto_reference` or `reference_onto_cloud`.
    pub direction: String,
    /// The route's own agreement score.
    pub score: f64,
    /// Thinned points of each side that are inliers.
    pub inliers: usize,
    /// Share of the thinned cloud, and of the thinned reference, covered by inliers.
    pub overlap_cloud: f64,
    pub overlap_reference: f64,
    /// RMS point-to-plane residual of the inliers.
    pub rmse_m: f64,
    /// Smallest eigenvalues of the inliers' translational and rotational information.
    pub translation_constraint: f64,
    pub rotation_constraint: f64,
    #[serde(flatten)]
    pub verdict: RegistrationVerdict,
    pub notes: Vec<String>,
}

/// Registers `cloud` onto `reference` (prepared as `reference_target` by
/// [`prepare_target`]) with no guess, both ways round, keeping the trusted one with the larger
/// mutual overlap, and judges it.
pub fn register_to_reference(
    cloud: &AlignCloud,
    reference: &AlignCloud,
    reference_target: &mut PreparedTarget,
    align: &AlignConfig,
    trust: &TrustConfig,
) -> ReferenceRegistration {
    let config = AlignConfig {
        min_score: trust.min_score,
        ..align.clone()
    };
    let mut candidates: Vec<(PairRegistration, Isometry3<f64>, &str)> = Vec::new();
    if let Some(r) = register_pair(cloud, reference_target, &reference.points, None, &config) {
        let t = r.t_target_source;
        candidates.push((r, t, "cloud_onto_reference"));
    }
    let mut cloud_target = prepare_target(cloud, &config);
    if let Some(r) = register_pair(reference, &mut cloud_target, &cloud.points, None, &config) {
        let t = r.t_target_source.inverse();
        candidates.push((r, t, "reference_onto_cloud"));
    }
    let mut best: Option<ReferenceRegistration> = None;
    for (r, t, direction) in candidates {
        let judged = judge(
            &Judged {
                cloud: &cloud_target.thinned,
                cloud_spacing_m: cloud_target.spacing_m,
                reference: &reference_target.icp,
                reference_points: &reference_target.thinned,
                reference_spacing_m: reference_target.spacing_m,
            },
            &t,
            trust,
        );
        let candidate = ReferenceRegistration {
            t_reference_cloud: t,
            route: Some(r.route),
            direction: direction.to_string(),
            score: r.score,
            notes: r.notes,
            ..judged
        };
        let better = |b: &ReferenceRegistration| {
            (candidate.verdict.is_trusted(), mutual(&candidate))
                > (b.verdict.is_trusted(), mutual(b))
        };
        if best.as_ref().is_none_or(better) {
            best = Some(candidate);
        }
    }
    best.unwrap_or_else(|| ReferenceRegistration {
        t_reference_cloud: Isometry3::identity(),
        route: None,
        direction: String::new(),
        score: 0.0,
        inliers: 0,
        overlap_cloud: 0.0,
        overlap_reference: 0.0,
        rmse_m: f64::NAN,
        translation_constraint: 0.0,
        rotation_constraint: 0.0,
        verdict: RegistrationVerdict::Refused {
            reason: RefusalReason::NotRegistered,
            detail: "no route registered the cloud to the reference, either way round: the \
                     two show no common surface (check that they are scans of the same site)"
                .into(),
        },
        notes: Vec::new(),
    })
}

fn mutual(r: &ReferenceRegistration) -> f64 {
    r.overlap_cloud.min(r.overlap_reference)
}

/// The two clouds a registration is judged on (thinned, as ICP saw them).
pub struct Judged<'a> {
    pub cloud: &'a [[f64; 3]],
    pub cloud_spacing_m: f64,
    /// The reference's points with their normals.
    pub reference: &'a IcpTarget,
    pub reference_points: &'a [[f64; 3]],
    pub reference_spacing_m: f64,
}

/// Inliers, overlap, residual and constraint of `t_reference_cloud`, and the verdict.
pub fn judge(
    clouds: &Judged<'_>,
    t_reference_cloud: &Isometry3<f64>,
    trust: &TrustConfig,
) -> ReferenceRegistration {
    let reference = clouds.reference;
    let moved = transform_points(clouds.cloud, t_reference_cloud);
    let pairing = |spacing: f64| {
        let m = trust.inlier_m.max(trust.pairing_spacings * spacing);
        m * m
    };
    let limit2 = pairing(clouds.reference_spacing_m);
    let mut sq = 0.0;
    let mut inlier_points = Vec::new();
    let mut inlier_normals = Vec::new();
    for p in &moved {
        let Some((j, d2)) = reference.nearest(p) else {
            continue;
        };
        if d2 > limit2 {
            continue;
        }
        let n = Vector3::from(reference.normals[j]);
        let r = (Vector3::from(*p) - Vector3::from(reference.points[j])).dot(&n);
        if r.abs() > trust.inlier_m {
            continue;
        }
        sq += r * r;
        inlier_points.push(Vector3::from(*p));
        inlier_normals.push(n);
    }
    let inliers = inlier_points.len();
    let overlap_cloud = inliers as f64 / moved.len().max(1) as f64;
    let moved_index = PointIndex::new(&moved);
    let cover2 = pairing(clouds.cloud_spacing_m);
    let covered = clouds
        .reference_points
        .iter()
        .filter(|q| moved_index.nearest(q).is_some_and(|(_, d2)| d2 <= cover2))
        .count();
    let overlap_reference = covered as f64 / clouds.reference_points.len().max(1) as f64;
    let rmse_m = if inliers > 0 {
        (sq / inliers as f64).sqrt()
    } else {
        f64::NAN
    };
    let (translation_constraint, rotation_constraint) =
        constraints(&inlier_points, &inlier_normals);
    let smaller_side = overlap_cloud.max(overlap_reference);
    let refuse = |reason, detail: String| RegistrationVerdict::Refused { reason, detail };
    let verdict = if inliers < trust.min_inliers || smaller_side < trust.min_overlap {
        refuse(
            RefusalReason::TooLittleOverlap,
            format!(
                "{inliers} points agree: {:.1} % of the cloud and {:.1} % of the reference \
                 (the comparison needs {} points and {:.0} % of one side)",
                overlap_cloud * 100.0,
                overlap_reference * 100.0,
                trust.min_inliers,
                trust.min_overlap * 100.0
            ),
        )
    } else if rmse_m.is_nan() || rmse_m > trust.max_rmse_m {
        refuse(
            RefusalReason::ResidualTooLarge,
            format!(
                "the agreeing points lie {:.1} mm (RMS) from the reference's surfaces, more \
                 than {:.1} mm",
                rmse_m * 1e3,
                trust.max_rmse_m * 1e3
            ),
        )
    } else if translation_constraint < trust.min_constraint
        || rotation_constraint < trust.min_constraint
    {
        refuse(
            RefusalReason::Degenerate,
            format!(
                "the overlapping surfaces leave a direction free (translation constraint \
                 {translation_constraint:.4}, rotation {rotation_constraint:.4}, need \
                 {:.4}): e.g. a single wall or floor",
                trust.min_constraint
            ),
        )
    } else {
        RegistrationVerdict::Trusted
    };
    ReferenceRegistration {
        t_reference_cloud: *t_reference_cloud,
        route: None,
        direction: String::new(),
        score: 0.0,
        inliers,
        overlap_cloud,
        overlap_reference,
        rmse_m,
        translation_constraint,
        rotation_constraint,
        verdict,
        notes: Vec::new(),
    }
}

/// Smallest eigenvalues of the mean translational information `n nᵀ` and of the mean
/// rotational information `(q × n)(q × n)ᵀ`, with `q` about the inliers' centroid scaled by
/// their RMS radius: each 1/3 for surfaces facing every way, 0 for a direction left free.
fn constraints(points: &[Vector3<f64>], normals: &[Vector3<f64>]) -> (f64, f64) {
    if points.len() < 6 {
        return (0.0, 0.0);
    }
    let n = points.len() as f64;
    let centroid = points.iter().sum::<Vector3<f64>>() / n;
    let radius = (points
        .iter()
        .map(|p| (p - centroid).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt()
        .max(1e-9);
    let mut info = Matrix6::zeros();
    for (p, nrm) in points.iter().zip(normals) {
        let arm = (p - centroid) / radius;
        let row = Vector6::new(
            arm.cross(nrm).x,
            arm.cross(nrm).y,
            arm.cross(nrm).z,
            nrm.x,
            nrm.y,
            nrm.z,
        );
        info += row * row.transpose();
    }
    info /= n;
    let rot: Matrix3<f64> = info.fixed_view::<3, 3>(0, 0).into_owned();
    let trans: Matrix3<f64> = info.fixed_view::<3, 3>(3, 3).into_owned();
    let min_eig = |m: Matrix3<f64>| SymmetricEigen::new(m).eigenvalues.min();
    (min_eig(trans), min_eig(rot))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_plane_leaves_directions_free_and_a_corner_does_not() {
        let mut pts = Vec::new();
        let mut nrm = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                pts.push(Vector3::new(f64::from(i) * 0.1, f64::from(j) * 0.1, 0.0));
                nrm.push(Vector3::z());
            }
        }
        let (t, r) = constraints(&pts, &nrm);
        assert!(t < 1e-9 && r < 1e-9, "{t} {r}");
        for i in 0..20 {
            for j in 0..20 {
                pts.push(Vector3::new(
                    0.0,
                    f64::from(i) * 0.1,
                    f64::from(j) * 0.1 + 0.1,
                ));
                nrm.push(Vector3::x());
                pts.push(Vector3::new(
                    f64::from(i) * 0.1,
                    0.0,
                    f64::from(j) * 0.1 + 0.1,
                ));
                nrm.push(Vector3::y());
            }
        }
        let (t, r) = constraints(&pts, &nrm);
        assert!(t > 0.3 && r > 0.05, "{t} {r}");
    }
}
