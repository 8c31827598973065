//! Scan alignment (DESIGN §4 step 7, the paper's §3.4): brings rectified aerial scans and
//! static ground scans into the first scan's frame with no initial guess.
//!
//! Owns: descriptor matching of landmarks between captures ([`matching`]), RANSAC over 3D–3D
//! pairs with Umeyama's fit ([`ransac`]), the geometric fallback for scans whose images do not
//! match (FPFH + RANSAC, [`fpfh`]), point-to-plane ICP with a robust kernel ([`icp`]), normals,
//! voxel thinning, nearest neighbours, loading inputs
//! ([`inputs`]), writing the merged result ([`output`]) and the whole `flyscan align` as one
//! call ([`run`], shared by the command and the service's jobs). With three scans or more,
//! [`multiway`] registers every overlapping pair and solves all poses jointly over the pair
//! graph ([`pairs`], [`pose_graph`], [`joint`]).
//!
//! [`register_pair`] is the method, in the paper's order:
//! 1. match the two captures' landmarks (feature tracks with 3D points) by descriptor;
//! 2. estimate the rigid transform from the matched 3D points (RANSAC + Umeyama);
//! 3. refine with point-to-plane ICP on the clouds.
//!
//! When step 1–2 find nothing trustworthy (no landmarks, images that do not match), FPFH
//! features on the thinned clouds replace the landmarks; with a guess, ICP alone runs. The
//! result says which route it took and how well the scans then overlap.
//!
//! The settings are in `config.rs`, the result and its diagnostics in `diagnostics.rs`, the
//! landmark and geometric routes in `routes.rs`; the public ones are re-exported here.

mod config;
mod diagnostics;
pub mod fpfh;
pub mod icp;
pub mod inputs;
pub mod joint;
pub mod knn;
pub mod matching;
pub mod multiway;
pub mod normals;
pub mod output;
pub mod pairs;
pub mod picture;
pub mod pose_graph;
pub mod ransac;
pub mod report;
mod routes;
pub mod run;
pub mod visibility;
pub mod voxel;

pub use config::{AlignConfig, AlignRoute, GeometricConfig};
pub use diagnostics::{
    Alignment, GeometricRouteDiagnostics, LandmarkRouteDiagnostics, MultiwayDiagnostics,
    MultiwayPair, MultiwayScan, PairRegistration, Route,
};
pub use multiway::{MultiwayConfig, align_multiway};
pub use run::{AlignRequest, AlignRun, run};

use crate::landmarks::Landmark;
use crate::pose::{Input, Pose, Reference};
use icp::{IcpConfig, IcpResult, IcpTarget, icp_point_to_plane, tight_share};
use knn::PointIndex;
use nalgebra::Isometry3;
use normals::NormalParams;
use routes::{
    GeometricCloud, geometric_route, judge_landmarks, landmark_failure_note, landmark_route,
};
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
    /// What the target's scanner saw (the free-space check); `None` when the check is off.
    pub view: Option<visibility::RangeImage>,
    geometric: Option<GeometricCloud>,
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
    let fs = &config.free_space;
    let view = (fs.weight > 0.0).then(|| {
        visibility::RangeImage::new(
            &thinned,
            &cloud.viewpoint,
            visibility::resolution_for(&thinned, &cloud.viewpoint, spacing_m, fs),
        )
    });
    PreparedTarget {
        thinned,
        icp,
        spacing_m,
        extent_m,
        landmarks: cloud.landmarks.clone(),
        viewpoint: cloud.viewpoint,
        view,
        geometric: None,
    }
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

/// The source's side of the free-space check in one registration: its points and what its
/// scanner saw.
struct SourceView<'a> {
    thinned: &'a [[f64; 3]],
    view: visibility::RangeImage,
}

/// Free-space conflicts of `t_target_source` both ways (`None` when the check is off).
fn conflicts_of(
    source: Option<&SourceView>,
    target: &PreparedTarget,
    t_target_source: &Isometry3<f64>,
    config: &AlignConfig,
) -> Option<f64> {
    let (s, tv) = (source?, target.view.as_ref()?);
    Some(visibility::conflicts_both_ways(
        s.thinned,
        &s.view,
        &target.thinned,
        tv,
        t_target_source,
        &config.free_space,
    ))
}

/// Refines every hypothesis with ICP and keeps the one under which the most source points
/// agree tightly with the target (`score`), less the free-space check's penalty for points
/// where the other scan saw through (see [`visibility`]). Returns the ICP result, its score
/// and conflicts, and the wall and CPU seconds.
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn refine_best(
    hypotheses: &[Isometry3<f64>],
    thinned: &[[f64; 3]],
    target: &PreparedTarget,
    icp_config: &IcpConfig,
    tight_m: f64,
    source_view: Option<&SourceView>,
    config: &AlignConfig,
) -> Option<(IcpResult, f64, Option<f64>, f64, Option<f64>)> {
    let mut best: Option<(IcpResult, f64, Option<f64>, f64)> = None;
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
        let conflicts = conflicts_of(source_view, target, &r.t_target_source, config);
        let key = score - config.free_space.weight * conflicts.unwrap_or(0.0);
        tracing::debug!(
            score, conflicts, overlap = r.overlap, rmse_m = r.rmse_m,
            translation = ?r.t_target_source.translation.vector.as_slice(), "hypothesis refined"
        );
        if best.as_ref().is_none_or(|b| key > b.3) {
            best = Some((r, score, conflicts, key));
        }
    }
    best.map(|(r, score, conflicts, _)| (r, score, conflicts, clock.wall_s(), clock.cpu_s()))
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
    let source_view =
        (config.free_space.weight > 0.0 && target.view.is_some()).then(|| SourceView {
            thinned: &thinned,
            view: visibility::view_of(&thinned, &source.viewpoint, &config.free_space),
        });
    let registration = |route, hypotheses: &[Isometry3<f64>], target: &PreparedTarget| {
        let (icp, score, free_space_conflicts, icp_s, icp_cpu_s) = refine_best(
            hypotheses,
            &thinned,
            target,
            &icp_config,
            tight,
            source_view.as_ref(),
            config,
        )?;
        Some(PairRegistration {
            t_target_source: icp.t_target_source,
            route,
            landmarks: None,
            geometric: None,
            icp,
            score,
            free_space_conflicts,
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
    if config.route != AlignRoute::Geometric && can_icp {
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
    if config.route == AlignRoute::Geometric || (config.route == AlignRoute::Auto && !good(&best)) {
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
                    free_space_conflicts: None,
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
            let w = config.free_space.weight;
            if best
                .as_ref()
                .is_none_or(|b| c.agreement(w) > b.agreement(w))
            {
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

/// Aligns every scan into the first one's frame. Each scan is registered to the first; one
/// that does not overlap it is tried against the scans already placed. `guesses[k]`, when
/// given, is an initial `t_first_scan` for scan k (ICP alone). Scans that no route places
/// are no solution (`scans_do_not_overlap`), naming them.
pub fn align_scans(
    clouds: &[AlignCloud],
    guesses: Option<&[Pose<Reference, Input>]>,
    config: &AlignConfig,
    progress: &dyn Fn(f64),
) -> crate::Result<crate::Verdict<Alignment>> {
    if clouds.is_empty() {
        return Err(crate::Error::input("scans", "align: no scans given"));
    }
    let guesses: Option<Vec<Isometry3<f64>>> =
        guesses.map(|g| g.iter().map(|p| *p.isometry()).collect());
    let guesses = guesses.as_deref();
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
        crate::verdict::no_solution!(
            diagnostics = &serde_json::json!({
                "pairs": pairs,
                "prepare_s": prepare_s,
                "prepare_cpu_s": prepare_cpu_s,
            });
            Align,
            ScansDoNotOverlap,
            "no route registered {} (too little overlap, or nothing to match: give --guess or \
             check that the scans show the same site)",
            failed.join(", ")
        );
    }
    Ok(crate::Verdict::Solved(Alignment {
        transforms: transforms
            .into_iter()
            .map(Pose::from_isometry_unchecked)
            .collect(),
        pairs,
        prepare_s,
        prepare_cpu_s,
        multiway: None,
    }))
}
