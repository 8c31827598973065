//! Accuracy without ground truth (DESIGN §4 step 8, the paper's Fig. 8): a rectified cloud,
//! and each baseline's, measured against a ground scan of the same site.
//!
//! Owns the registration onto the reference and its verdict ([`registration`]), the
//! point-to-local-surface distance ([`surface`]), M3C2 ([`m3c2`]) and the picture of a cloud
//! coloured by its distance ([`picture`]). A closest-point distance measures the reference's
//! sampling as much as the cloud: far from the ground scanner its points lie centimetres to
//! decimetres apart, and much of what an aerial scan sees the ground scan never saw. So each
//! point is measured to the reference's local surface, and only where the reference is dense
//! and both clouds see the same side; the share compared is reported beside the figures.

pub mod m3c2;
pub mod picture;
pub mod registration;
pub mod surface;

use crate::align::icp::transform_points;
use crate::align::knn::PointIndex;
use crate::align::normals::{NormalParams, estimate_normals};
use crate::align::{AlignCloud, AlignConfig, median_spacing, prepare_target, register_pair};
use crate::evaluate::ErrorStats;
use m3c2::{IndexedCloud, M3c2Config};
use nalgebra::{Isometry3, Point3};
use rayon::prelude::*;
use registration::{ReferenceRegistration, TrustConfig, register_to_reference};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use surface::{Exclusion, ReferenceSurface, SurfaceConfig, distance_to_surface};

/// Settings of a comparison with a reference, stored with its result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CompareConfig {
    /// Points of each compared cloud measured: at most this many, evenly spread (the same
    /// raw points for every cloud).
    pub max_points: usize,
    /// The compared cloud's own normals (for the facing test): neighbours within this radius,
    /// or `normal_spacings` of the cloud's point spacings where it is sparser…
    pub normal_radius_m: f64,
    pub normal_spacings: f64,
    /// …at most this many.
    pub normal_neighbours: usize,
    pub surface: SurfaceConfig,
    pub m3c2: M3c2Config,
    pub trust: TrustConfig,
}

impl Default for CompareConfig {
    fn default() -> Self {
        CompareConfig {
            max_points: 200_000,
            normal_radius_m: 0.25,
            normal_spacings: 4.0,
            normal_neighbours: 24,
            surface: SurfaceConfig::default(),
            m3c2: M3c2Config::default(),
            trust: TrustConfig::default(),
        }
    }
}

impl CompareConfig {
    /// Checks every setting; the error names it.
    pub fn validate(&self) -> crate::Result<()> {
        let r = crate::config::Rules::new("compare");
        r.at_least("max_points", self.max_points, 1)?;
        r.positive("normal_radius_m", self.normal_radius_m)?;
        r.positive("normal_spacings", self.normal_spacings)?;
        r.at_least("normal_neighbours", self.normal_neighbours, 3)?;
        let s = &self.surface;
        r.positive("surface.radius_m", s.radius_m)?;
        r.at_least("surface.min_neighbours", s.min_neighbours, 3)?;
        r.at_least("surface.max_neighbours", s.max_neighbours, s.min_neighbours)?;
        r.positive("surface.max_distance_m", s.max_distance_m)?;
        r.within(
            "surface.max_normal_angle_deg",
            s.max_normal_angle_deg,
            0.0,
            180.0,
        )?;
        let m = &self.m3c2;
        r.at_least("m3c2.core_points", m.core_points, 1)?;
        r.positive("m3c2.normal_radius_m", m.normal_radius_m)?;
        r.positive("m3c2.cylinder_radius_m", m.cylinder_radius_m)?;
        r.positive("m3c2.max_depth_m", m.max_depth_m)?;
        r.at_least("m3c2.min_points", m.min_points, 1)?;
        r.at_least(
            "m3c2.max_points_per_cylinder",
            m.max_points_per_cylinder,
            m.min_points,
        )?;
        let t = &self.trust;
        r.positive("trust.inlier_m", t.inlier_m)?;
        r.positive("trust.pairing_spacings", t.pairing_spacings)?;
        r.within("trust.min_overlap", t.min_overlap, 0.0, 1.0)?;
        r.at_least("trust.min_inliers", t.min_inliers, 3)?;
        r.positive("trust.max_rmse_m", t.max_rmse_m)?;
        r.non_negative("trust.min_constraint", t.min_constraint)?;
        r.within("trust.min_score", t.min_score, 0.0, 1.0)
    }
}

/// How many points were left out, per reason (see [`Exclusion`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ExclusionCounts {
    pub no_counterpart: usize,
    pub sparse_reference: usize,
    pub degenerate_reference: usize,
    pub off_patch: usize,
    pub no_normal: usize,
    pub not_facing: usize,
}

impl ExclusionCounts {
    fn add(&mut self, e: Exclusion) {
        let slot = match e {
            Exclusion::NoCounterpart => &mut self.no_counterpart,
            Exclusion::SparseReference => &mut self.sparse_reference,
            Exclusion::DegenerateReference => &mut self.degenerate_reference,
            Exclusion::OffPatch => &mut self.off_patch,
            Exclusion::NoNormal => &mut self.no_normal,
            Exclusion::NotFacing => &mut self.not_facing,
        };
        *slot += 1;
    }
}

/// M3C2 over a cloud's core points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct M3c2Summary {
    pub core_points: usize,
    /// Core points with a distance (both clouds in the cylinder).
    pub measured: usize,
    pub share_measured: f64,
    /// Of the absolute distances.
    pub distance_m: ErrorStats,
    pub signed_median_m: f64,
    /// Share of the measured whose distance exceeds its level of detection.
    pub share_significant: f64,
}

/// The figures of one cloud on the method's points: the same raw points (the method's
/// compared points, and its measured M3C2 core points) for every cloud, so that a cloud whose
/// points land off the reference's surfaces is not measured on a kinder subset. A point this
/// cloud has no distance for (beyond the comparison's reach) counts as larger than any
/// measured one; a median is `None` when over half are.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedSummary {
    pub points: usize,
    pub point_median_m: Option<f64>,
    /// Share of those points without a distance.
    pub point_share_beyond: f64,
    pub m3c2_cores: usize,
    pub m3c2_median_m: Option<f64>,
    pub m3c2_share_beyond: f64,
    /// The median 3D point error the M3C2 distances imply if errors point every way alike
    /// (a surface comparison sees only the component along the normal): σ = median |d| /
    /// 0.6745 per axis, and the 3D median 1.5382 σ. M3C2 averages the clouds' own noise out of
    /// each distance, so this estimates the rectification's error.
    pub error_3d_median_m: Option<f64>,
}

/// The 3D median of an isotropic Gaussian error whose one-axis component has this median
/// absolute value (Maxwell's median over the half-normal's median).
pub const ISOTROPIC_3D_PER_AXIS_MEDIAN: f64 = 1.538_172 / 0.674_490;

/// One cloud against the reference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeriesComparison {
    /// Points measured (the evenly spread sample) and of those, compared.
    pub points: usize,
    pub compared: usize,
    pub share_compared: f64,
    pub excluded: ExclusionCounts,
    /// Of the absolute point-to-surface distances of the compared points.
    pub distance_m: ErrorStats,
    /// Signed (positive: in front of the reference's surface, toward its scanner), so that a
    /// systematic offset shows.
    pub signed_median_m: f64,
    pub signed_mean_m: f64,
    /// The plain closest-point distance over every measured point (the paper's C2C), for
    /// comparison: it grows with the reference's spacing and with what it never saw.
    pub nearest_point_m: ErrorStats,
    pub m3c2: M3c2Summary,
    /// On the method's points (None when this cloud's points are not the method's raw
    /// points in the same order).
    pub paired: Option<PairedSummary>,
}

/// The per-point results of one cloud, in the reference's frame, for pictures and
/// histograms.
#[derive(Debug, Clone, Default)]
pub struct SeriesDistances {
    pub points: Vec<[f64; 3]>,
    pub outcomes: Vec<Result<f64, Exclusion>>,
}

impl SeriesDistances {
    /// The compared points' absolute distances.
    pub fn absolute(&self) -> Vec<f64> {
        self.outcomes
            .iter()
            .filter_map(|o| o.as_ref().ok().map(|d| d.abs()))
            .collect()
    }
}

/// A comparison with one reference: the registration, its verdict, and each cloud's figures
/// (none when the registration was refused).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReferenceComparison {
    pub reference: String,
    pub registration: ReferenceRegistration,
    pub series: BTreeMap<String, SeriesComparison>,
    pub config: CompareConfig,
}

/// One cloud to compare: its name, its points in its own frame and its scanner's position
/// there.
pub struct CompareInput {
    pub name: String,
    pub points: Vec<[f64; 3]>,
    pub viewpoint: [f64; 3],
}

/// Compares `series` with the reference. The first is the method: `registration_cloud` (the
/// same scan, with its landmarks) is registered onto `reference` with no guess; every other
/// cloud (in the method's frame) is refined by ICP from that transform, so that each gets its
/// own best rigid fit, as the paper's "after alignment". Returns the comparison and, per
/// cloud in input order, its per-point results.
pub fn compare_to_reference(
    registration_cloud: &AlignCloud,
    series: &[CompareInput],
    reference: &AlignCloud,
    align: &AlignConfig,
    config: &CompareConfig,
) -> (ReferenceComparison, Vec<(String, SeriesDistances)>) {
    let mut target = prepare_target(reference, align);
    let registration = register_to_reference(
        registration_cloud,
        reference,
        &mut target,
        align,
        &config.trust,
    );
    let mut comparison = ReferenceComparison {
        reference: reference.name.clone(),
        registration,
        series: BTreeMap::new(),
        config: config.clone(),
    };
    let Some(method) = series.first() else {
        return (comparison, Vec::new());
    };
    if !comparison.registration.verdict.is_trusted() {
        return (comparison, Vec::new());
    }
    let t_method = comparison.registration.t_reference_cloud;
    let index = PointIndex::new(&reference.points);
    let surface = ReferenceSurface {
        points: &reference.points,
        index: &index,
        viewpoint: reference.viewpoint,
    };
    let rmse_m = comparison.registration.rmse_m;
    let sample = sample_indices(method.points.len(), config.max_points);
    let cores = sample_indices(sample.len(), config.m3c2.core_points);
    let mut measured = Vec::new();
    for (k, s) in series.iter().enumerate() {
        let t = if k == 0 {
            t_method
        } else {
            let cloud = AlignCloud {
                name: s.name.clone(),
                points: s.points.clone(),
                landmarks: None,
                viewpoint: s.viewpoint,
            };
            register_pair(
                &cloud,
                &mut target,
                &reference.points,
                Some(&t_method),
                align,
            )
            .map_or(t_method, |r| r.t_target_source)
        };
        // A cloud of other points than the method's gets a sample (and cores) of its own.
        let own;
        let (sample, cores) = if s.points.len() == method.points.len() {
            (&sample, &cores)
        } else {
            let own_sample = sample_indices(s.points.len(), config.max_points);
            let own_cores = sample_indices(own_sample.len(), config.m3c2.core_points);
            own = (own_sample, own_cores);
            (&own.0, &own.1)
        };
        measured.push(measure_cloud(
            &s.points,
            sample,
            cores,
            &t,
            &s.viewpoint,
            &surface,
            rmse_m,
            config,
        ));
    }
    let mut distances = Vec::new();
    for (s, m) in series.iter().zip(measured.iter()) {
        let aligned = s.points.len() == method.points.len();
        let paired = aligned.then(|| paired_summary(&measured[0], m));
        let mut summary = m.summary.clone();
        summary.paired = paired;
        comparison.series.insert(s.name.clone(), summary);
        distances.push((s.name.clone(), m.distances.clone()));
    }
    (comparison, distances)
}

/// Indices of an evenly spread sample of at most `max` of `n` (all of them for 0): the points
/// of a cloud that [`compare_to_reference`] measures, in its [`SeriesDistances`]' order.
pub(crate) fn sample_indices(n: usize, max: usize) -> Vec<usize> {
    let step = if max == 0 { 1 } else { n.div_ceil(max).max(1) };
    (0..n).step_by(step).collect()
}

/// What [`measure_cloud`] found: the summary (without the paired figures), the per-point
/// outcomes over the sample, and M3C2 per core (indices into the sample).
struct Measured {
    summary: SeriesComparison,
    distances: SeriesDistances,
    m3c2: Vec<Option<m3c2::M3c2Distance>>,
}

/// One cloud's sample (`sample`, indices into `points`), moved by `t_reference_cloud`,
/// against the reference's surface; M3C2 at the sample's points `cores`.
#[allow(clippy::too_many_arguments)]
fn measure_cloud(
    points: &[[f64; 3]],
    sample: &[usize],
    cores: &[usize],
    t_reference_cloud: &Isometry3<f64>,
    viewpoint: &[f64; 3],
    reference: &ReferenceSurface<'_>,
    registration_rmse_m: f64,
    config: &CompareConfig,
) -> Measured {
    let picked: Vec<[f64; 3]> = sample.iter().map(|&i| points[i]).collect();
    let moved = transform_points(&picked, t_reference_cloud);
    let viewpoint: [f64; 3] = (t_reference_cloud * Point3::from(*viewpoint)).coords.into();
    let own_index = PointIndex::new(&moved);
    let spacing_m = median_spacing(&moved, &own_index);
    let normals = estimate_normals(
        &moved,
        &own_index,
        &NormalParams {
            radius_m: config
                .normal_radius_m
                .max(config.normal_spacings * spacing_m),
            max_neighbours: config.normal_neighbours,
            min_neighbours: 6,
        },
        &viewpoint,
    );
    let results: Vec<surface::PointDistance> = moved
        .par_iter()
        .zip(normals.par_iter())
        .map_init(Vec::new, |scratch, (p, n)| {
            distance_to_surface(p, n.as_ref(), reference, &config.surface, scratch)
        })
        .collect();
    let mut excluded = ExclusionCounts::default();
    let mut signed = Vec::new();
    for r in &results {
        match r.outcome {
            Ok(d) => signed.push(d),
            Err(e) => excluded.add(e),
        }
    }
    let nearest: Vec<f64> = results.iter().filter_map(|r| r.nearest_m).collect();
    let core_points: Vec<[f64; 3]> = cores
        .iter()
        .filter_map(|&i| moved.get(i).copied())
        .collect();
    let widest = spacing_m * (config.m3c2.min_points as f64 / std::f64::consts::PI).sqrt() * 1.2;
    let m3c2_config = M3c2Config {
        cylinder_radius_m: config.m3c2.cylinder_radius_m.max(widest),
        ..config.m3c2.clone()
    };
    let registration_m = if registration_rmse_m.is_finite() {
        registration_rmse_m
    } else {
        0.0
    };
    let m3c2_found = m3c2::m3c2(
        &core_points,
        &IndexedCloud {
            points: &moved,
            index: &own_index,
            viewpoint,
        },
        &IndexedCloud {
            points: reference.points,
            index: reference.index,
            viewpoint: reference.viewpoint,
        },
        registration_m,
        &m3c2_config,
    );
    let found: Vec<&m3c2::M3c2Distance> = m3c2_found.iter().flatten().collect();
    let significant = found
        .iter()
        .filter(|d| d.distance_m.abs() > d.lod95_m)
        .count();
    let m3c2 = M3c2Summary {
        core_points: core_points.len(),
        measured: found.len(),
        share_measured: found.len() as f64 / core_points.len().max(1) as f64,
        distance_m: ErrorStats::of(found.iter().map(|d| d.distance_m.abs()).collect()),
        signed_median_m: ErrorStats::of(found.iter().map(|d| d.distance_m).collect()).median,
        share_significant: significant as f64 / found.len().max(1) as f64,
    };
    let signed_mean_m = if signed.is_empty() {
        f64::NAN
    } else {
        signed.iter().sum::<f64>() / signed.len() as f64
    };
    let summary = SeriesComparison {
        points: moved.len(),
        compared: signed.len(),
        share_compared: signed.len() as f64 / moved.len().max(1) as f64,
        excluded,
        distance_m: ErrorStats::of(signed.iter().map(|d| d.abs()).collect()),
        signed_median_m: ErrorStats::of(signed.clone()).median,
        signed_mean_m,
        nearest_point_m: ErrorStats::of(nearest),
        m3c2,
        paired: None,
    };
    Measured {
        summary,
        distances: SeriesDistances {
            points: moved,
            outcomes: results.into_iter().map(|r| r.outcome).collect(),
        },
        m3c2: m3c2_found,
    }
}

/// The median of `values` where `beyond` more values are larger than all of them; None when
/// those are half or more.
fn censored_median(mut values: Vec<f64>, beyond: usize) -> Option<f64> {
    let n = values.len() + beyond;
    if n == 0 || 2 * beyond >= n {
        return None;
    }
    values.sort_by(f64::total_cmp);
    values.get((n - 1) / 2).copied()
}

/// `m`'s figures on the method's compared points and measured cores.
fn paired_summary(method: &Measured, m: &Measured) -> PairedSummary {
    let method_points = &method.distances.outcomes;
    let method_cores = &method.m3c2;
    let mut values = Vec::new();
    let mut beyond = 0;
    for (own, theirs) in method_points.iter().zip(&m.distances.outcomes) {
        if own.is_err() {
            continue;
        }
        match theirs {
            Ok(d) => values.push(d.abs()),
            Err(_) => beyond += 1,
        }
    }
    let points = values.len() + beyond;
    let point_median_m = censored_median(values, beyond);
    let mut core_values = Vec::new();
    let mut core_beyond = 0;
    for (own, theirs) in method_cores.iter().zip(&m.m3c2) {
        if own.is_none() {
            continue;
        }
        match theirs {
            Some(d) => core_values.push(d.distance_m.abs()),
            None => core_beyond += 1,
        }
    }
    let m3c2_cores = core_values.len() + core_beyond;
    let m3c2_median_m = censored_median(core_values, core_beyond);
    PairedSummary {
        points,
        point_median_m,
        point_share_beyond: beyond as f64 / points.max(1) as f64,
        m3c2_cores,
        m3c2_median_m,
        m3c2_share_beyond: core_beyond as f64 / m3c2_cores.max(1) as f64,
        error_3d_median_m: m3c2_median_m.map(|d| d * ISOTROPIC_3D_PER_AXIS_MEDIAN),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three faces of a box room (floor and two walls), sampled on a grid, seen from inside.
    fn room(step: f64) -> Vec<[f64; 3]> {
        let mut pts = Vec::new();
        let n = (4.0 / step) as i32;
        for i in 0..n {
            for j in 0..n {
                let (a, b) = (f64::from(i) * step, f64::from(j) * step);
                pts.push([a, b, 0.0]);
                pts.push([0.0, a, b * 0.75 + 0.01]);
                pts.push([a, 0.0, b * 0.75 + 0.01]);
            }
        }
        pts
    }

    #[test]
    fn a_shifted_copy_is_measured_by_its_shift_and_a_far_one_is_refused() {
        let reference = room(0.04);
        let cloud: Vec<[f64; 3]> = room(0.07)
            .into_iter()
            .map(|p| [p[0] + 0.3, p[1] - 0.2, p[2] + 0.1])
            .collect();
        let viewpoint = [2.0, 2.0, 1.5];
        let r = AlignCloud {
            name: "ground".into(),
            points: reference.clone(),
            landmarks: None,
            viewpoint,
        };
        let m = AlignCloud {
            name: "method".into(),
            points: cloud.clone(),
            landmarks: None,
            viewpoint: [2.3, 1.8, 1.6],
        };
        // A second cloud 1 cm off the first along the floor's normal, in the method's frame.
        let lifted: Vec<[f64; 3]> = cloud.iter().map(|p| [p[0], p[1], p[2] + 0.01]).collect();
        let series = [
            CompareInput {
                name: "method".into(),
                points: cloud.clone(),
                viewpoint: [2.3, 1.8, 1.6],
            },
            CompareInput {
                name: "lifted".into(),
                points: lifted,
                viewpoint: [2.3, 1.8, 1.6],
            },
        ];
        let (c, d) = compare_to_reference(
            &m,
            &series,
            &r,
            &AlignConfig::default(),
            &CompareConfig::default(),
        );
        assert!(c.registration.verdict.is_trusted(), "{:?}", c.registration);
        let t = c.registration.t_reference_cloud.translation.vector;
        assert!(
            (t - nalgebra::Vector3::new(-0.3, 0.2, -0.1)).norm() < 0.01,
            "{t}"
        );
        let method = &c.series["method"];
        assert!(method.share_compared > 0.5, "{method:?}");
        assert!(method.distance_m.median < 0.002, "{method:?}");
        // The plain closest-point distance sees the reference's 4 cm grid instead.
        assert!(method.nearest_point_m.median > 0.005, "{method:?}");
        assert_eq!(d.len(), 2);
        assert_eq!(d[0].1.absolute().len(), method.compared);
        let paired = method
            .paired
            .as_ref()
            .expect("the method is paired with itself");
        assert_eq!(paired.points, method.compared);
        assert_eq!(paired.point_share_beyond, 0.0);
        let lifted = &c.series["lifted"];
        assert!(lifted.compared > 0);
        assert!(lifted.paired.is_some());
        // ICP from the method's transform takes the lift out again (its own best fit).
        assert!(lifted.distance_m.median < 0.003, "{lifted:?}");

        // A reference elsewhere: no common surface, a refusal with its reason.
        let far = AlignCloud {
            name: "elsewhere".into(),
            points: (0..2000)
                .map(|i| {
                    [
                        100.0 + f64::from(i % 40) * 0.05,
                        50.0 + f64::from(i / 40) * 0.05,
                        0.0,
                    ]
                })
                .collect(),
            landmarks: None,
            viewpoint: [101.0, 51.0, 1.5],
        };
        let (c, d) = compare_to_reference(
            &m,
            &series[..1],
            &far,
            &AlignConfig::default(),
            &CompareConfig::default(),
        );
        assert!(!c.registration.verdict.is_trusted(), "{:?}", c.registration);
        assert!(c.series.is_empty() && d.is_empty());
    }
}

#[cfg(test)]
mod censored_tests {
    use super::censored_median;

    #[test]
    fn points_beyond_reach_count_as_larger_than_any() {
        assert_eq!(censored_median(vec![3.0, 1.0, 2.0], 0), Some(2.0));
        // Two beyond: the median of 1, 2, 3, ∞, ∞ is 3.
        assert_eq!(censored_median(vec![3.0, 1.0, 2.0], 2), Some(3.0));
        assert_eq!(censored_median(vec![1.0, 2.0], 2), None);
        assert_eq!(censored_median(Vec::new(), 0), None);
    }
}
