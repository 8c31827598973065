//! Scan alignment (DESIGN §4 step 7, the paper's §3.4): brings rectified aerial scans and
//! static ground scans into the first scan's frame with no initial guess.
//!
//! Owns: descriptor matching of landmarks between captures ([`matching`]), RANSAC over 3D–3D
//! pairs with Umeyama's fit ([`ransac`]), the geometric fallback for scans whose images do not
//! match (FPFH + RANSAC, [`fpfh`]), point-to-plane ICP with a robust kernel ([`icp`]), normals,
//! voxel thinning, nearest neighbours, loading inputs
//! ([`inputs`]), writing the merged result ([`output`]) and the whole `flyscan align` as one
//! call ([`run`], shared by the command and the service's jobs).
//!
//! [`register_pair`] is the method, in the paper's order:
//! 1. match the two captures' landmarks (feature tracks with 3D points) by descriptor;
//! 2. estimate the rigid transform from the matched 3D points (RANSAC + Umeyama);
//! 3. refine with point-to-plane ICP on the clouds.
//!
//! When step 1–2 find nothing trustworthy (no landmarks, images that do not match), FPFH
//! features on the thinned clouds replace the landmarks; with a guess, ICP alone runs. The
//! result says which route it took and how well the scans then overlap.

pub mod fpfh;
pub mod icp;
pub mod inputs;
pub mod knn;
pub mod matching;
pub mod normals;
pub mod output;
pub mod picture;
pub mod ransac;
pub mod run;
pub mod voxel;

pub use run::{AlignRequest, AlignRun, run};

use crate::config::Rules;
use crate::error::Result;
use crate::landmarks::Landmark;
use icp::{IcpConfig, IcpResult, IcpTarget, icp_point_to_plane, tight_share};
use knn::PointIndex;
use matching::{MatchConfig, match_descriptors};
use nalgebra::{Isometry3, Vector3};
use normals::{NormalParams, estimate_normals};
use ransac::{RansacConfig, RansacResult, ransac_rigid_several};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Wall and process CPU time since a start. CPU seconds say what a stage costs when the
/// machine is shared (wall time then mostly measures waiting for a core).
#[derive(Debug, Clone, Copy)]
struct Stopwatch {
    wall: Instant,
    cpu: Option<f64>,
}

impl Stopwatch {
    fn start() -> Stopwatch {
        Stopwatch {
            wall: Instant::now(),
            cpu: process_cpu_s(),
        }
    }

    fn wall_s(&self) -> f64 {
        self.wall.elapsed().as_secs_f64()
    }

    fn cpu_s(&self) -> Option<f64> {
        Some(process_cpu_s()? - self.cpu?)
    }
}

/// CPU seconds of this process, all threads (Linux's /proc/self/stat, in USER_HZ = 100 ticks
/// a second; None elsewhere).
fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = stat.get(stat.rfind(')')? + 1..)?;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// Which global registration to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RouteChoice {
    /// Landmarks first; the geometric fallback when they do not give a good overlap.
    #[default]
    Auto,
    /// Landmarks only (the paper).
    Landmarks,
    /// FPFH + RANSAC only.
    Geometric,
}

/// The route a registration took.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Route {
    Landmarks,
    Geometric,
    /// ICP from a given initial transform.
    Guess,
}

/// Settings of the geometric fallback (the lengths follow Open3D's global-registration
/// recipe: normals at 2, features at 5, inliers at 1.5 voxels).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GeometricConfig {
    /// Voxel of the clouds features are computed on.
    pub voxel_m: f64,
    pub normal_radius_voxels: f64,
    pub feature_radius_voxels: f64,
    pub max_feature_neighbours: usize,
    /// The voxel is at least this many target point spacings (sparse clouds, e.g. airborne
    /// lidar at a metre, need coarser features); lengths in voxels and the RANSAC distances
    /// scale with it.
    pub voxel_spacings: f64,
    /// The voxel is at most this fraction of the smaller cloud's largest side (a scan of a
    /// room needs finer features than one of a building), unless `voxel_spacings` wants more.
    pub max_voxel_fraction: f64,
    pub ransac: RansacConfig,
}

impl Default for GeometricConfig {
    fn default() -> Self {
        GeometricConfig {
            voxel_m: 0.5,
            normal_radius_voxels: 2.0,
            feature_radius_voxels: 5.0,
            max_feature_neighbours: 100,
            voxel_spacings: 1.0,
            max_voxel_fraction: 0.025,
            ransac: RansacConfig {
                inlier_m: 0.75,
                min_edge_m: 1.0,
                min_inliers: 10,
                max_iterations: 100_000,
                confidence: 0.999,
                ..RansacConfig::default()
            },
        }
    }
}

/// Settings of alignment, stored with every result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AlignConfig {
    pub route: RouteChoice,
    /// Voxel the clouds are thinned to for ICP (0 = every point).
    pub icp_voxel_m: f64,
    /// Normals of the ICP target: at most this many neighbours…
    pub normal_neighbours: usize,
    /// …within this radius; and never fewer than `normal_spacings` target point spacings.
    pub normal_radius_m: f64,
    pub normal_spacings: f64,
    /// The finest ICP pairing distance is at least this many target point spacings (a sparse
    /// cloud's nearest neighbour on the same plane lies that far).
    pub icp_spacings: f64,
    /// Landmarks whose pairs disagree by more than this are not used.
    pub max_landmark_spread_m: f64,
    pub matching: MatchConfig,
    pub landmark_ransac: RansacConfig,
    pub geometric: GeometricConfig,
    pub icp: IcpConfig,
    /// A point agrees with the target when its point-to-plane residual is below this.
    pub score_residual_m: f64,
    /// Smallest agreement (share of the thinned source) for a result to count as found.
    pub min_score: f64,
    /// Distinct hypotheses each global route hands to ICP (sequential RANSAC).
    pub hypotheses: usize,
    /// Clouds of at most this many points skip features: every pair is a putative match.
    pub all_pairs_max_points: usize,
    /// Frames tracked in a static capture for its landmarks.
    pub static_tracked_frames: usize,
    /// Track a rectify output's capture again when it has no landmarks.bin (e.g. it was
    /// rectified with a given trajectory).
    pub retrack_missing: bool,
}

impl Default for AlignConfig {
    fn default() -> Self {
        AlignConfig {
            route: RouteChoice::Auto,
            icp_voxel_m: 0.05,
            normal_neighbours: 20,
            normal_radius_m: 1.0,
            normal_spacings: 4.0,
            icp_spacings: 2.0,
            max_landmark_spread_m: 0.5,
            matching: MatchConfig::default(),
            landmark_ransac: RansacConfig::default(),
            geometric: GeometricConfig::default(),
            icp: IcpConfig::default(),
            score_residual_m: 0.05,
            min_score: 0.2,
            hypotheses: 4,
            all_pairs_max_points: 64,
            static_tracked_frames: 4,
            retrack_missing: true,
        }
    }
}

impl AlignConfig {
    /// Checks every setting; the error names it.
    pub fn validate(&self) -> Result<()> {
        let r = Rules::new("align");
        r.non_negative("icp_voxel_m", self.icp_voxel_m)?;
        r.at_least("normal_neighbours", self.normal_neighbours, 3)?;
        r.positive("normal_radius_m", self.normal_radius_m)?;
        r.non_negative("normal_spacings", self.normal_spacings)?;
        r.non_negative("icp_spacings", self.icp_spacings)?;
        r.positive("max_landmark_spread_m", self.max_landmark_spread_m)?;
        r.positive("score_residual_m", self.score_residual_m)?;
        r.within("min_score", self.min_score, 0.0, 1.0)?;
        r.at_least("hypotheses", self.hypotheses, 1)?;
        r.at_least("static_tracked_frames", self.static_tracked_frames, 1)?;
        r.within("matching.ratio", self.matching.ratio, 0.0, 1.0)?;
        if self.matching.max_hamming > 256 {
            return Err(r.fail(format!(
                "matching.max_hamming must be at most 256 bits, got {}",
                self.matching.max_hamming
            )));
        }
        validate_ransac(r, "landmark_ransac", &self.landmark_ransac)?;
        let g = &self.geometric;
        r.positive("geometric.voxel_m", g.voxel_m)?;
        r.positive("geometric.normal_radius_voxels", g.normal_radius_voxels)?;
        r.positive("geometric.feature_radius_voxels", g.feature_radius_voxels)?;
        r.at_least(
            "geometric.max_feature_neighbours",
            g.max_feature_neighbours,
            3,
        )?;
        r.positive("geometric.voxel_spacings", g.voxel_spacings)?;
        r.within(
            "geometric.max_voxel_fraction",
            g.max_voxel_fraction,
            1e-6,
            1.0,
        )?;
        validate_ransac(r, "geometric.ransac", &g.ransac)?;
        let i = &self.icp;
        r.positive("icp.max_correspondence_m", i.max_correspondence_m)?;
        r.positive("icp.min_correspondence_m", i.min_correspondence_m)?;
        if i.min_correspondence_m > i.max_correspondence_m {
            return Err(r.fail("icp.min_correspondence_m exceeds icp.max_correspondence_m"));
        }
        r.positive("icp.kernel_fraction", i.kernel_fraction)?;
        r.at_least(
            "icp.max_iterations_per_stage",
            i.max_iterations_per_stage as usize,
            1,
        )?;
        r.positive("icp.converged_rotation_rad", i.converged_rotation_rad)?;
        r.positive("icp.converged_translation_m", i.converged_translation_m)
    }
}

fn validate_ransac(r: Rules, name: &str, c: &RansacConfig) -> Result<()> {
    r.positive(&format!("{name}.inlier_m"), c.inlier_m)?;
    r.at_least(
        &format!("{name}.max_iterations"),
        c.max_iterations as usize,
        1,
    )?;
    r.within(&format!("{name}.confidence"), c.confidence, 0.0, 1.0)?;
    r.within(&format!("{name}.edge_ratio"), c.edge_ratio, 0.0, 1.0)?;
    r.non_negative(&format!("{name}.min_edge_m"), c.min_edge_m)?;
    r.at_least(&format!("{name}.min_inliers"), c.min_inliers, 3)
}

/// One scan to align: points in its own frame (W of a rectified capture, C of a static one,
/// the file's frame of a plain scan), landmarks when it has images.
#[derive(Debug, Clone, Default)]
pub struct AlignCloud {
    pub name: String,
    pub points: Vec<[f64; 3]>,
    pub landmarks: Option<Vec<Landmark>>,
    /// Where the scanner was, in the same frame (orients normals).
    pub viewpoint: [f64; 3],
}

/// How the landmark route went, and (judged under the final transform, whatever route gave
/// it) why: whether the scans share landmarks at all, and whether their descriptors agree.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LandmarkRouteDiagnostics {
    pub source_landmarks: usize,
    pub target_landmarks: usize,
    pub matches: usize,
    pub inliers: usize,
    pub rmse_m: f64,
    pub iterations: u32,
    /// Descriptor matches whose points lie within the landmark RANSAC's inlier distance of
    /// each other under the final transform.
    pub matches_agreeing: usize,
    /// Landmark pairs that are mutual nearest neighbours within that distance under the
    /// final transform: the same place seen by both scans, whatever their descriptors say.
    pub covisible: usize,
    /// Of those, pairs whose descriptors are also a match.
    pub covisible_matched: usize,
    /// Median Hamming distance (bits of 256) of the covisible pairs' descriptors.
    pub covisible_median_hamming: Option<u32>,
    /// Median over the covisible pairs of farther / nearer viewing distance: descriptors are
    /// sampled at a fixed angular size, so a ratio far from 1 changes what they see.
    pub covisible_median_distance_ratio: Option<f64>,
}

/// How the geometric route went.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GeometricRouteDiagnostics {
    pub source_points: usize,
    pub target_points: usize,
    pub source_features: usize,
    pub target_features: usize,
    pub matches: usize,
    pub inliers: usize,
    pub rmse_m: f64,
    pub iterations: u32,
    /// Every pair of points was a putative match (clouds too small for features).
    pub all_pairs: bool,
}

/// One pairwise registration and everything that explains it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairRegistration {
    /// Maps the source's frame into the target's.
    pub t_target_source: Isometry3<f64>,
    pub route: Route,
    pub landmarks: Option<LandmarkRouteDiagnostics>,
    pub geometric: Option<GeometricRouteDiagnostics>,
    pub icp: IcpResult,
    /// Share of the thinned source within the finest pairing distance whose point-to-plane
    /// residual is below `score_residual_m`: the agreement the route was chosen by.
    pub score: f64,
    /// The ICP pairing distance of the last stage, as resolved for these clouds.
    pub finest_pairing_m: f64,
    /// Seconds thinning the source for ICP (the target's share is in `prepare_s`).
    #[serde(default)]
    pub thin_s: f64,
    pub global_s: f64,
    pub icp_s: f64,
    /// The same three as process CPU seconds (None where the platform does not say).
    #[serde(default)]
    pub thin_cpu_s: Option<f64>,
    #[serde(default)]
    pub global_cpu_s: Option<f64>,
    #[serde(default)]
    pub icp_cpu_s: Option<f64>,
    pub notes: Vec<String>,
}

/// A target prepared once and registered against many times.
pub struct PreparedTarget {
    pub thinned: Vec<[f64; 3]>,
    pub icp: IcpTarget,
    /// Median distance between neighbouring thinned points.
    pub spacing_m: f64,
    /// Largest side of the thinned cloud's bounding box.
    pub extent_m: f64,
    pub landmarks: Option<Vec<Landmark>>,
    pub viewpoint: [f64; 3],
    geometric: Option<GeometricCloud>,
}

struct GeometricCloud {
    voxel_m: f64,
    points: Vec<[f64; 3]>,
    features: Vec<fpfh::Fpfh>,
}

/// The geometric settings for a pair: the voxel shrunk to the clouds' size (`extent_m`, the
/// smaller one's largest side) and grown to the target's spacing, and the RANSAC distances
/// with it.
fn scaled_geometric(g: &GeometricConfig, spacing_m: f64, extent_m: f64) -> GeometricConfig {
    let mut voxel_m = g.voxel_m;
    if g.max_voxel_fraction > 0.0 && extent_m > 0.0 {
        voxel_m = voxel_m.min(g.max_voxel_fraction * extent_m);
    }
    let voxel_m = voxel_m.max(g.voxel_spacings * spacing_m);
    let k = if g.voxel_m > 0.0 {
        voxel_m / g.voxel_m
    } else {
        1.0
    };
    GeometricConfig {
        voxel_m,
        ransac: RansacConfig {
            inlier_m: g.ransac.inlier_m * k,
            min_edge_m: g.ransac.min_edge_m * k,
            ..g.ransac.clone()
        },
        ..g.clone()
    }
}

/// Median nearest-neighbour distance over up to 2000 evenly spread points.
pub fn median_spacing(points: &[[f64; 3]], index: &PointIndex) -> f64 {
    let step = (points.len() / 2000).max(1);
    let mut d: Vec<f64> = points
        .iter()
        .step_by(step)
        .filter_map(|p| index.nearest_k(p, 2).get(1).map(|r| r.1.sqrt()))
        .collect();
    if d.is_empty() {
        return 0.0;
    }
    d.sort_by(f64::total_cmp);
    d[d.len() / 2]
}

/// Thins, measures and gives normals to a cloud for use as a target.
pub fn prepare_target(cloud: &AlignCloud, config: &AlignConfig) -> PreparedTarget {
    let thinned = voxel::voxel_centroids(&cloud.points, config.icp_voxel_m);
    let index = PointIndex::new(&thinned);
    let spacing_m = median_spacing(&thinned, &index);
    let params = NormalParams {
        radius_m: config
            .normal_radius_m
            .max(config.normal_spacings * spacing_m),
        max_neighbours: config.normal_neighbours,
        min_neighbours: 5,
    };
    let icp = IcpTarget::new(&thinned, &params, &cloud.viewpoint);
    let extent_m = extent(&thinned);
    PreparedTarget {
        thinned,
        icp,
        spacing_m,
        extent_m,
        landmarks: cloud.landmarks.clone(),
        viewpoint: cloud.viewpoint,
        geometric: None,
    }
}

fn geometric_cloud(
    points: &[[f64; 3]],
    viewpoint: &[f64; 3],
    g: &GeometricConfig,
) -> GeometricCloud {
    let thinned = voxel::voxel_centroids(points, g.voxel_m);
    let index = PointIndex::new(&thinned);
    let normals = estimate_normals(
        &thinned,
        &index,
        &NormalParams {
            radius_m: g.normal_radius_voxels * g.voxel_m,
            max_neighbours: 30,
            min_neighbours: 5,
        },
        viewpoint,
    );
    let features = fpfh::compute_fpfh(
        &thinned,
        &normals,
        &index,
        g.feature_radius_voxels * g.voxel_m,
        g.max_feature_neighbours,
    );
    let (points, features) = thinned
        .into_iter()
        .zip(features)
        .filter_map(|(p, f)| f.map(|f| (p, f)))
        .unzip();
    GeometricCloud {
        voxel_m: g.voxel_m,
        points,
        features,
    }
}

fn usable_landmarks<'a>(l: &'a [Landmark], config: &AlignConfig) -> Vec<&'a Landmark> {
    l.iter()
        .filter(|l| f64::from(l.spread_m) <= config.max_landmark_spread_m)
        .collect()
}

/// Steps 1–2: descriptor matches between the landmarks, RANSAC + Umeyama on their points.
fn landmark_route(
    source: &[Landmark],
    target: &[Landmark],
    config: &AlignConfig,
) -> (Vec<Isometry3<f64>>, LandmarkRouteDiagnostics) {
    let s = usable_landmarks(source, config);
    let t = usable_landmarks(target, config);
    let sd: Vec<[u8; 32]> = s.iter().map(|l| l.descriptor).collect();
    let td: Vec<[u8; 32]> = t.iter().map(|l| l.descriptor).collect();
    let matches = match_descriptors(&sd, &td, &config.matching);
    let src: Vec<Vector3<f64>> = matches
        .iter()
        .map(|m| Vector3::from(s[m.0].point_world))
        .collect();
    let dst: Vec<Vector3<f64>> = matches
        .iter()
        .map(|m| Vector3::from(t[m.1].point_world))
        .collect();
    let mut diag = LandmarkRouteDiagnostics {
        source_landmarks: s.len(),
        target_landmarks: t.len(),
        matches: matches.len(),
        ..Default::default()
    };
    let found = ransac_rigid_several(&src, &dst, &config.landmark_ransac, config.hypotheses);
    if let Some(r) = found.first() {
        diag.inliers = r.inliers.len();
        diag.rmse_m = r.rmse_m;
        diag.iterations = r.iterations;
    }
    (found.into_iter().map(|r| r.t_dst_src).collect(), diag)
}

/// Fills the landmark diagnostics that need the answer: which landmarks coincide under
/// `t_target_source`, and how their descriptors compare.
fn judge_landmarks(
    diag: &mut LandmarkRouteDiagnostics,
    source: &AlignCloud,
    target: &PreparedTarget,
    t_target_source: &Isometry3<f64>,
    config: &AlignConfig,
) {
    let (Some(sl), Some(tl)) = (&source.landmarks, &target.landmarks) else {
        return;
    };
    let s = usable_landmarks(sl, config);
    let t = usable_landmarks(tl, config);
    let radius = config.landmark_ransac.inlier_m;
    let moved: Vec<[f64; 3]> = s
        .iter()
        .map(|l| {
            let q = t_target_source * nalgebra::Point3::from(l.point_world);
            [q.x, q.y, q.z]
        })
        .collect();
    let target_points: Vec<[f64; 3]> = t.iter().map(|l| l.point_world).collect();
    let sd: Vec<[u8; 32]> = s.iter().map(|l| l.descriptor).collect();
    let td: Vec<[u8; 32]> = t.iter().map(|l| l.descriptor).collect();
    let matches = match_descriptors(&sd, &td, &config.matching);
    let close = |i: usize, j: usize| {
        let d = Vector3::from(moved[i]) - Vector3::from(target_points[j]);
        d.norm() <= radius
    };
    diag.matches_agreeing = matches.iter().filter(|m| close(m.0, m.1)).count();
    let (ti, si) = (PointIndex::new(&target_points), PointIndex::new(&moved));
    let r2 = radius * radius;
    let mut hamming = Vec::new();
    let mut ratios = Vec::new();
    let mut matched = 0;
    for (i, q) in moved.iter().enumerate() {
        let Some((j, _)) = ti.nearest_within(q, r2 * (1.0 + 1e-12), None) else {
            continue;
        };
        if si.nearest(&target_points[j]).map(|r| r.0) != Some(i) {
            continue;
        }
        hamming.push(crate::track::hamming(&sd[i], &td[j]));
        let ds = (Vector3::from(s[i].point_world) - Vector3::from(source.viewpoint)).norm();
        let dt = (Vector3::from(target_points[j]) - Vector3::from(target.viewpoint)).norm();
        if ds > 0.0 && dt > 0.0 {
            ratios.push(ds.max(dt) / ds.min(dt));
        }
        if matches.iter().any(|m| m.0 == i && m.1 == j) {
            matched += 1;
        }
    }
    diag.covisible = hamming.len();
    diag.covisible_matched = matched;
    hamming.sort_unstable();
    diag.covisible_median_hamming = hamming.get(hamming.len() / 2).copied();
    ratios.sort_by(f64::total_cmp);
    diag.covisible_median_distance_ratio = ratios.get(ratios.len() / 2).copied();
}

/// A note saying why the landmark route did not give the answer, from its diagnostics.
fn landmark_failure_note(d: &LandmarkRouteDiagnostics, config: &AlignConfig) -> String {
    let mut note = format!(
        "landmarks: {} of {} descriptor matches agree with the final transform; {} landmark \
         pairs coincide under it ({} of them matched)",
        d.matches_agreeing, d.matches, d.covisible, d.covisible_matched
    );
    if let Some(h) = d.covisible_median_hamming {
        note.push_str(&format!(
            ", their descriptors differ by {h} bits in the median (a match needs at most {})",
            config.matching.max_hamming
        ));
    }
    if let Some(r) = d.covisible_median_distance_ratio {
        note.push_str(&format!(
            ", seen from distances {r:.1}x apart in the median"
        ));
    }
    note
}

/// Largest side of a cloud's bounding box.
fn extent(points: &[[f64; 3]]) -> f64 {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max)
}

/// The geometric fallback: FPFH on thinned clouds, mutual matches, RANSAC + Umeyama. Clouds
/// too small for features (a handful of surveyed points) put every pair up as a putative
/// match instead, and RANSAC finds the motion most of them share.
fn geometric_route(
    source: &AlignCloud,
    target: &mut PreparedTarget,
    target_points: &[[f64; 3]],
    config: &AlignConfig,
) -> (Vec<RansacResult>, GeometricRouteDiagnostics) {
    let size = extent(&source.points).min(target.extent_m);
    let scaled = scaled_geometric(&config.geometric, target.spacing_m, size);
    let g = &scaled;
    let small = source.points.len().max(target_points.len()) <= config.all_pairs_max_points;
    if small {
        let src_all: Vec<Vector3<f64>> = source.points.iter().map(|p| Vector3::from(*p)).collect();
        let dst_all: Vec<Vector3<f64>> = target_points.iter().map(|p| Vector3::from(*p)).collect();
        let mut src = Vec::new();
        let mut dst = Vec::new();
        for s in &src_all {
            for d in &dst_all {
                src.push(*s);
                dst.push(*d);
            }
        }
        let size = extent(source.points.as_slice()).max(extent(target_points));
        let ransac = RansacConfig {
            inlier_m: (1e-3 * size).max(1e-3),
            min_edge_m: 1e-3 * size,
            min_inliers: 3,
            max_iterations: 20_000,
            confidence: 1.0,
            ..g.ransac.clone()
        };
        let found = ransac_rigid_several(&src, &dst, &ransac, config.hypotheses);
        let diag = GeometricRouteDiagnostics {
            source_points: src_all.len(),
            target_points: dst_all.len(),
            matches: src.len(),
            inliers: found.first().map_or(0, |r| r.inliers.len()),
            rmse_m: found.first().map_or(0.0, |r| r.rmse_m),
            iterations: found.first().map_or(0, |r| r.iterations),
            all_pairs: true,
            ..Default::default()
        };
        return (found, diag);
    }
    if target
        .geometric
        .as_ref()
        .is_none_or(|c| c.voxel_m != g.voxel_m)
    {
        target.geometric = Some(geometric_cloud(target_points, &target.viewpoint, g));
    }
    let Some(t) = target.geometric.as_ref() else {
        return (Vec::new(), GeometricRouteDiagnostics::default());
    };
    let s = geometric_cloud(&source.points, &source.viewpoint, g);
    let matches = fpfh::match_features(&s.features, &t.features);
    let src: Vec<Vector3<f64>> = matches
        .iter()
        .map(|m| Vector3::from(s.points[m.0]))
        .collect();
    let dst: Vec<Vector3<f64>> = matches
        .iter()
        .map(|m| Vector3::from(t.points[m.1]))
        .collect();
    let mut diag = GeometricRouteDiagnostics {
        source_points: s.points.len(),
        target_points: t.points.len(),
        source_features: s.features.len(),
        target_features: t.features.len(),
        matches: matches.len(),
        ..Default::default()
    };
    let found = ransac_rigid_several(&src, &dst, &g.ransac, config.hypotheses);
    if let Some(r) = found.first() {
        diag.inliers = r.inliers.len();
        diag.rmse_m = r.rmse_m;
        diag.iterations = r.iterations;
    }
    (found, diag)
}

fn resolved_icp(target: &PreparedTarget, config: &AlignConfig) -> IcpConfig {
    let finest = config
        .icp
        .min_correspondence_m
        .max(config.icp_spacings * target.spacing_m);
    IcpConfig {
        min_correspondence_m: finest,
        max_correspondence_m: config.icp.max_correspondence_m.max(finest),
        ..config.icp.clone()
    }
}

/// Refines every hypothesis with ICP and keeps the one under which the most source points
/// agree tightly with the target (`score`).
#[allow(clippy::too_many_arguments)]
fn refine_best(
    hypotheses: &[Isometry3<f64>],
    thinned: &[[f64; 3]],
    target: &PreparedTarget,
    icp_config: &IcpConfig,
    tight_m: f64,
) -> Option<(IcpResult, f64, f64, Option<f64>)> {
    let mut best: Option<(IcpResult, f64)> = None;
    let clock = Stopwatch::start();
    for h in hypotheses {
        let r = icp_point_to_plane(thinned, &target.icp, h, icp_config);
        let score = tight_share(
            thinned,
            &target.icp,
            &r.t_target_source,
            icp_config.min_correspondence_m,
            tight_m,
        );
        tracing::debug!(
            score, overlap = r.overlap, rmse_m = r.rmse_m,
            translation = ?r.t_target_source.translation.vector.as_slice(), "hypothesis refined"
        );
        if best.as_ref().is_none_or(|b| score > b.1) {
            best = Some((r, score));
        }
    }
    best.map(|(r, score)| (r, score, clock.wall_s(), clock.cpu_s()))
}

/// Registers `source` onto a prepared target (`target_points` are the target's full points,
/// for the geometric route's features). With `guess`, ICP alone runs from it. `None` when no
/// route gives an agreement (`score`) of at least `min_score`.
pub fn register_pair(
    source: &AlignCloud,
    target: &mut PreparedTarget,
    target_points: &[[f64; 3]],
    guess: Option<&Isometry3<f64>>,
    config: &AlignConfig,
) -> Option<PairRegistration> {
    let clock = Stopwatch::start();
    let thinned = voxel::voxel_centroids(&source.points, config.icp_voxel_m);
    let (thin_s, thin_cpu_s) = (clock.wall_s(), clock.cpu_s());
    let icp_config = resolved_icp(target, config);
    let finest = icp_config.min_correspondence_m;
    let tight = config.score_residual_m;
    let can_icp = target.icp.len() >= 6 && thinned.len() >= 6;
    let registration = |route, hypotheses: &[Isometry3<f64>], target: &PreparedTarget| {
        let (icp, score, icp_s, icp_cpu_s) =
            refine_best(hypotheses, &thinned, target, &icp_config, tight)?;
        Some(PairRegistration {
            t_target_source: icp.t_target_source,
            route,
            landmarks: None,
            geometric: None,
            icp,
            score,
            finest_pairing_m: finest,
            thin_s,
            global_s: 0.0,
            icp_s,
            thin_cpu_s,
            global_cpu_s: None,
            icp_cpu_s,
            notes: Vec::new(),
        })
    };
    if let Some(g) = guess {
        if !can_icp {
            return None;
        }
        return registration(Route::Guess, std::slice::from_ref(g), target);
    }
    let mut notes = Vec::new();
    let mut best: Option<PairRegistration> = None;
    let mut landmark_diag = None;
    if config.route != RouteChoice::Geometric && can_icp {
        match (&source.landmarks, &target.landmarks) {
            (Some(s), Some(t)) => {
                let clock = Stopwatch::start();
                let (found, diag) = landmark_route(s, t, config);
                let (global_s, global_cpu_s) = (clock.wall_s(), clock.cpu_s());
                landmark_diag = Some(diag.clone());
                if found.is_empty() {
                    notes.push(format!(
                        "landmarks: {} descriptor matches gave no consistent transform",
                        diag.matches
                    ));
                }
                if let Some(mut r) = registration(Route::Landmarks, &found, target) {
                    r.landmarks = Some(diag);
                    r.global_s = global_s;
                    r.global_cpu_s = global_cpu_s;
                    best = Some(r);
                }
            }
            _ => notes.push("landmarks: a scan has none (no images)".into()),
        }
    }
    let good =
        |r: &Option<PairRegistration>| r.as_ref().is_some_and(|r| r.score >= config.min_score);
    if config.route == RouteChoice::Geometric || (config.route == RouteChoice::Auto && !good(&best))
    {
        let clock = Stopwatch::start();
        let (found, diag) = geometric_route(source, target, target_points, config);
        let (global_s, global_cpu_s) = (clock.wall_s(), clock.cpu_s());
        if found.is_empty() {
            notes.push(format!(
                "geometric: {} feature matches gave no consistent transform",
                diag.matches
            ));
        }
        let hypotheses: Vec<Isometry3<f64>> = found.iter().map(|r| r.t_dst_src).collect();
        let candidate = if can_icp {
            registration(Route::Geometric, &hypotheses, target)
        } else {
            // Too few points for normals: the RANSAC fit on its inliers is the answer.
            found.first().map(|r| {
                let n = source.points.len().max(1) as f64;
                PairRegistration {
                    t_target_source: r.t_dst_src,
                    route: Route::Geometric,
                    landmarks: None,
                    geometric: None,
                    icp: IcpResult {
                        t_target_source: r.t_dst_src,
                        iterations: 0,
                        converged: false,
                        pairs: r.inliers.len(),
                        overlap: r.inliers.len() as f64 / n,
                        rmse_m: r.rmse_m,
                    },
                    score: r.inliers.len() as f64 / n,
                    finest_pairing_m: 0.0,
                    thin_s,
                    global_s: 0.0,
                    icp_s: 0.0,
                    thin_cpu_s,
                    global_cpu_s: None,
                    icp_cpu_s: None,
                    notes: vec!["too few points for normals: no ICP, the RANSAC fit stands".into()],
                }
            })
        };
        if let Some(mut c) = candidate {
            c.global_s = global_s;
            c.global_cpu_s = global_cpu_s;
            c.landmarks = landmark_diag.clone();
            c.geometric = Some(diag);
            if best.as_ref().is_none_or(|b| c.score > b.score) {
                best = Some(c);
            }
        }
    }
    let mut best = best?;
    if best.score < config.min_score {
        return None;
    }
    if let Some(d) = best.landmarks.as_mut() {
        judge_landmarks(d, source, target, &best.t_target_source, config);
        if best.route != Route::Landmarks {
            notes.push(landmark_failure_note(d, config));
        }
    }
    best.notes.extend(notes);
    Some(best)
}

/// The result of aligning several scans.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alignment {
    /// `t_first_scan`: maps scan k's frame into the first scan's frame (identity for k = 0).
    pub transforms: Vec<Isometry3<f64>>,
    /// The registration of scan k (k ≥ 1) and the scan it was registered to.
    pub pairs: Vec<Option<(usize, PairRegistration)>>,
    /// Seconds spent preparing each scan as a target (thinning, normals); 0 if never one.
    pub prepare_s: Vec<f64>,
    /// The same as process CPU seconds.
    #[serde(default)]
    pub prepare_cpu_s: Vec<Option<f64>>,
}

/// Aligns every scan into the first one's frame. Each scan is registered to the first; one
/// that does not overlap it is tried against the scans already placed. `guesses[k]`, when
/// given, is an initial `t_first_scan` for scan k (ICP alone). Scans that no route places are
/// an error naming them.
pub fn align_scans(
    clouds: &[AlignCloud],
    guesses: Option<&[Isometry3<f64>]>,
    config: &AlignConfig,
    progress: &dyn Fn(f64),
) -> crate::Result<Alignment> {
    if clouds.is_empty() {
        return Err(crate::Error::Stage("align: no scans given".into()));
    }
    let mut transforms = vec![Isometry3::identity(); clouds.len()];
    let mut pairs: Vec<Option<(usize, PairRegistration)>> = vec![None; clouds.len()];
    let mut placed = vec![false; clouds.len()];
    placed[0] = true;
    let mut prepared: Vec<Option<PreparedTarget>> = (0..clouds.len()).map(|_| None).collect();
    let mut prepare_s = vec![0.0; clouds.len()];
    let mut prepare_cpu_s = vec![None; clouds.len()];
    let clock = Stopwatch::start();
    prepared[0] = Some(prepare_target(&clouds[0], config));
    (prepare_s[0], prepare_cpu_s[0]) = (clock.wall_s(), clock.cpu_s());
    let mut failed = Vec::new();
    for k in 1..clouds.len() {
        progress((k - 1) as f64 / (clouds.len() - 1) as f64);
        let guess = guesses.and_then(|g| g.get(k)).copied();
        let mut done = false;
        let order: Vec<usize> = (0..k).filter(|&j| placed[j]).collect();
        for j in order {
            if prepared[j].is_none() {
                let clock = Stopwatch::start();
                prepared[j] = Some(prepare_target(&clouds[j], config));
                (prepare_s[j], prepare_cpu_s[j]) = (clock.wall_s(), clock.cpu_s());
            }
            let Some(target) = prepared[j].as_mut() else {
                continue;
            };
            // A guess is into the first frame; into scan j's it is T_j⁻¹ · guess.
            let local_guess = guess.map(|g| transforms[j].inverse() * g);
            if let Some(r) = register_pair(
                &clouds[k],
                target,
                &clouds[j].points,
                local_guess.as_ref(),
                config,
            ) {
                tracing::info!(
                    scan = %clouds[k].name, onto = %clouds[j].name, route = ?r.route,
                    score = r.score, overlap = r.icp.overlap, rmse_m = r.icp.rmse_m, "registered"
                );
                transforms[k] = transforms[j] * r.t_target_source;
                pairs[k] = Some((j, r));
                placed[k] = true;
                done = true;
                break;
            }
        }
        if !done {
            failed.push(clouds[k].name.clone());
        }
    }
    progress(1.0);
    if !failed.is_empty() {
        return Err(crate::Error::Stage(format!(
            "align: no route registered {} (too little overlap, or nothing to match: give \
             --guess or check that the scans show the same site)",
            failed.join(", ")
        )));
    }
    Ok(Alignment {
        transforms,
        pairs,
        prepare_s,
        prepare_cpu_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geometric_voxel_follows_the_scene_size_and_the_spacing() {
        let g = GeometricConfig::default();
        // A building-sized scene keeps the configured voxel and RANSAC distances.
        let big = scaled_geometric(&g, 0.05, 80.0);
        assert_eq!(big.voxel_m, g.voxel_m);
        assert_eq!(big.ransac.inlier_m, g.ransac.inlier_m);
        // A 5 m room gets a voxel a fortieth of its size, and RANSAC distances shrink with it.
        let room = scaled_geometric(&g, 0.005, 5.0);
        assert!((room.voxel_m - 0.125).abs() < 1e-12);
        assert!((room.ransac.inlier_m - g.ransac.inlier_m * 0.25).abs() < 1e-12);
        // Sparse points win over size: features need several points per voxel.
        let sparse = scaled_geometric(&g, 1.0, 5.0);
        assert_eq!(sparse.voxel_m, 1.0);
        assert!((sparse.ransac.min_edge_m - 2.0 * g.ransac.min_edge_m).abs() < 1e-12);
    }
}
