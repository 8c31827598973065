//! Multiway alignment (DESIGN §4 step 7, three scans or more): every overlapping pair
//! registered, all poses solved jointly over the pair graph with robust edges, then refined
//! together.
//!
//! 1. Register every candidate pair ([`pairs::candidate_pairs`]) with the pairwise method
//!    ([`register_pair`]: global route + ICP, no guess), each scan's target prepared once; a
//!    pair gives the graph its transform, inliers, residual and information
//!    ([`pairs::pair_evidence`]).
//! 2. Start from the maximum spanning tree over the pairs' inlier counts, rooted at the first
//!    scan (the gauge); then register (ICP from the tree's prediction) the pairs not yet
//!    registered that the tree says overlap ([`pairs::occupancy_overlap`]): loop closures,
//!    which let the graph check pairs that would otherwise be a scan's only link.
//! 3. Solve the pose graph ([`pose_graph::solve`]): robust edges, the ones that disagree cut.
//!    A cut pair is registered once more from the graph's prediction: if ICP there agrees
//!    with its clouds at least as well as the first registration did, that one had found a
//!    wrong minimum and the new one replaces it; otherwise the cut stands.
//! 4. Refine all poses jointly on the point-to-plane pairs of every kept pair
//!    ([`joint`]), when the kept pairs close a loop (a tree has nothing to reconcile); the
//!    uncertainty of each pose is the inverse of the graph's information
//!    at the end.
//!
//! Inside, every scan's frame is anchored at its thinned cloud's centroid (`A_k = S_0⁻¹ T_k
//! S_k`, `S_k` the translation to centroid k), so rotations turn about the clouds and not about
//! map coordinates hundreds of kilometres away.

use super::diagnostics::{MultiwayDiagnostics, MultiwayPair, MultiwayScan};
use super::joint::{self, EdgePairs, PlanePair};
use super::pairs::{self, PairEvidence};
use super::pose_graph::{self, EdgeVerdict, GraphEdge};
use super::{
    AlignCloud, AlignConfig, Alignment, PairRegistration, PreparedTarget, Stopwatch,
    prepare_target, register_pair, resolved_icp, voxel,
};
use crate::geometry::isometry_to_wxyz;
use crate::pose::{Input, Pose, Reference};
use nalgebra::{Isometry3, Matrix6, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Settings of multiway alignment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MultiwayConfig {
    /// Up to this many scans, every pair is registered without a guess…
    pub all_pairs_max_scans: usize,
    /// …beyond, each scan with this many scans before it in input order.
    pub window: usize,
    /// Then the pairs not registered that the first poses predict to share at least this
    /// share of occupied voxels are registered by ICP from the prediction.
    pub loop_overlap: f64,
    /// Voxel edge of that prediction, metres.
    pub occupancy_voxel_m: f64,
    /// Smallest inlier count of a pair for it to enter the graph.
    pub min_inliers: usize,
    /// Register a cut pair again from the graph's prediction.
    pub reregister_cut: bool,
    pub graph: pose_graph::PoseGraphConfig,
    pub joint: joint::JointConfig,
}

impl Default for MultiwayConfig {
    fn default() -> Self {
        MultiwayConfig {
            all_pairs_max_scans: 12,
            window: 3,
            loop_overlap: 0.2,
            occupancy_voxel_m: 1.0,
            min_inliers: 20,
            reregister_cut: true,
            graph: pose_graph::PoseGraphConfig::default(),
            joint: joint::JointConfig::default(),
        }
    }
}

/// A registered pair with what the graph needs of it.
struct Registered {
    target: usize,
    source: usize,
    registration: PairRegistration,
    evidence: PairEvidence,
    re_registered: bool,
    loop_closure: bool,
}

/// Everything prepared once per scan.
struct Scan {
    target: PreparedTarget,
    thinned: Vec<[f64; 3]>,
    anchor: Vector3<f64>,
}

fn centroid(points: &[[f64; 3]]) -> Vector3<f64> {
    let n = points.len().max(1) as f64;
    points
        .iter()
        .fold(Vector3::zeros(), |a, p| a + Vector3::from(*p))
        / n
}

fn shift(c: &Vector3<f64>) -> Isometry3<f64> {
    Isometry3::translation(c.x, c.y, c.z)
}

impl Registered {
    fn edge(&self, scans: &[Scan], config: &MultiwayConfig) -> GraphEdge {
        let (si, sj) = (
            shift(&scans[self.target].anchor),
            shift(&scans[self.source].anchor),
        );
        GraphEdge {
            target: self.target,
            source: self.source,
            t_target_source: si.inverse() * self.registration.t_target_source * sj,
            point_information: self.evidence.information,
            pairs: self.evidence.inliers,
            sigma_m: self
                .evidence
                .inlier_rms_m
                .max(config.graph.min_sigma_m)
                .max(1e-9),
        }
    }

    /// Inliers as the tree and the comparisons weigh them.
    fn strength(&self) -> f64 {
        self.evidence.inliers as f64
    }
}

fn evidence_of(
    scans: &[Scan],
    target: usize,
    source: usize,
    t_target_source: &Isometry3<f64>,
    config: &AlignConfig,
) -> PairEvidence {
    let icp = resolved_icp(&scans[target].target, config);
    pairs::pair_evidence(
        &scans[source].thinned,
        &scans[target].target.icp,
        t_target_source,
        &scans[target].anchor,
        icp.min_correspondence_m,
        config.score_residual_m,
    )
}

/// Anchored poses along the maximum spanning tree of the pairs (Prim's, from scan 0), and each
/// scan's parent in it; `None` for scans no pair reaches.
fn spanning_tree(
    scans: usize,
    edges: &[GraphEdge],
    strength: &[f64],
) -> (Vec<Option<Isometry3<f64>>>, Vec<Option<usize>>) {
    let mut poses: Vec<Option<Isometry3<f64>>> = vec![None; scans];
    let mut parent_edge = vec![None; scans];
    poses[0] = Some(Isometry3::identity());
    loop {
        let mut best: Option<(usize, f64)> = None;
        for (k, e) in edges.iter().enumerate() {
            let joins = poses[e.target].is_some() != poses[e.source].is_some();
            if joins && best.is_none_or(|(_, s)| strength[k] > s) {
                best = Some((k, strength[k]));
            }
        }
        let Some((k, _)) = best else { break };
        let e = &edges[k];
        if let Some(t) = poses[e.target] {
            poses[e.source] = Some(t * e.t_target_source);
            parent_edge[e.source] = Some(k);
        } else if let Some(s) = poses[e.source] {
            poses[e.target] = Some(s * e.t_target_source.inverse());
            parent_edge[e.target] = Some(k);
        }
    }
    (poses, parent_edge)
}

/// The pairs of a kept edge at the current anchored poses, for the joint refinement.
fn plane_pairs(
    scans: &[Scan],
    target: usize,
    source: usize,
    poses: &[Isometry3<f64>],
    config: &AlignConfig,
) -> EdgePairs {
    let icp = resolved_icp(&scans[target].target, config);
    let pairing_m = icp.min_correspondence_m;
    let t = &scans[target];
    let s = &scans[source];
    let relative = poses[target].inverse() * poses[source];
    let step = (s.thinned.len() / config.multiway.joint.max_points_per_pair.max(1)).max(1);
    let mut out = Vec::new();
    for p in s.thinned.iter().step_by(step) {
        let local = Vector3::from(*p) - s.anchor;
        let q = relative * Point3::from(local);
        let world = q.coords + t.anchor;
        let Some((k, d2)) = t.target.icp.nearest(&[world.x, world.y, world.z]) else {
            continue;
        };
        if d2 > pairing_m * pairing_m {
            continue;
        }
        out.push(PlanePair {
            source: local.into(),
            target: (Vector3::from(t.target.icp.points[k]) - t.anchor).into(),
            normal: t.target.icp.normals[k],
        });
    }
    EdgePairs {
        target,
        source,
        pairs: out,
        loss: icp.loss,
        scale_m: (icp.kernel_fraction * pairing_m).max(1e-9),
    }
}

/// Aligns three or more scans jointly into the first one's frame (see the module comment).
/// `guesses[k]`, when given, is an initial `t_first_scan` for scan k: every pair then runs ICP
/// alone from it. Scans that no pair places are an error naming them.
pub fn align_multiway(
    clouds: &[AlignCloud],
    guesses: Option<&[Pose<Reference, Input>]>,
    config: &AlignConfig,
    progress: &dyn Fn(f64),
) -> crate::Result<crate::Verdict<Alignment>> {
    let n = clouds.len();
    if n == 0 {
        return Err(crate::Error::input("scans", "align: no scans given"));
    }
    let guesses: Option<Vec<Isometry3<f64>>> =
        guesses.map(|g| g.iter().map(|p| *p.isometry()).collect());
    let guesses = guesses.as_deref();
    let mw = &config.multiway;
    let mut prepare_s = vec![0.0; n];
    let mut prepare_cpu_s = vec![None; n];
    let mut scans = Vec::with_capacity(n);
    for (k, cloud) in clouds.iter().enumerate() {
        let clock = Stopwatch::start();
        let target = prepare_target(cloud, config);
        let thinned = voxel::voxel_centroids(&cloud.points, config.icp_voxel_m);
        (prepare_s[k], prepare_cpu_s[k]) = (clock.wall_s(), clock.cpu_s());
        let anchor = centroid(&thinned);
        scans.push(Scan {
            target,
            thinned,
            anchor,
        });
    }
    // 1. Every candidate pair, the later scan onto the earlier one.
    let candidates = pairs::candidate_pairs(n, mw.all_pairs_max_scans, mw.window);
    let mut registered: Vec<Registered> = Vec::new();
    let mut unregistered: Vec<(usize, usize, String)> = Vec::new();
    for (done, &(i, j)) in candidates.iter().enumerate() {
        progress(0.8 * done as f64 / candidates.len().max(1) as f64);
        let guess = guesses.map(|g| g[i].inverse() * g[j]);
        match register_pair(
            &clouds[j],
            &mut scans[i].target,
            &clouds[i].points,
            guess.as_ref(),
            config,
        ) {
            Some(r) => {
                let evidence = evidence_of(&scans, i, j, &r.t_target_source, config);
                tracing::info!(
                    scan = %clouds[j].name, onto = %clouds[i].name, route = ?r.route,
                    score = r.score, conflicts = r.free_space_conflicts, inliers = evidence.inliers,
                    residual_m = evidence.inlier_rms_m, "pair registered"
                );
                if evidence.inliers >= mw.min_inliers {
                    registered.push(Registered {
                        target: i,
                        source: j,
                        registration: r,
                        evidence,
                        re_registered: false,
                        loop_closure: false,
                    });
                } else {
                    unregistered.push((
                        i,
                        j,
                        format!(
                            "registered with only {} inliers (need {}): too little overlap to \
                             weigh it",
                            evidence.inliers, mw.min_inliers
                        ),
                    ));
                }
            }
            None => unregistered.push((
                i,
                j,
                "no route registered the pair (too little overlap, or nothing to match)".into(),
            )),
        }
    }
    // 2. The spanning tree's poses, and loop closures the tree predicts.
    let edges: Vec<GraphEdge> = registered.iter().map(|r| r.edge(&scans, mw)).collect();
    let strength: Vec<f64> = registered.iter().map(Registered::strength).collect();
    let (tree, _) = spanning_tree(n, &edges, &strength);
    let missing: Vec<String> = (0..n)
        .filter(|&k| tree[k].is_none())
        .map(|k| clouds[k].name.clone())
        .collect();
    if !missing.is_empty() {
        crate::verdict::no_solution!(
            diagnostics = &serde_json::json!({
                "candidate_pairs": candidates.len(),
                "registered_pairs": registered.len(),
                "unregistered_pairs": unregistered
                    .iter()
                    .map(|(i, j, why)| serde_json::json!({
                        "scans": [&clouds[*i].name, &clouds[*j].name],
                        "why": why,
                    }))
                    .collect::<Vec<_>>(),
                "unplaced": missing,
            });
            Align,
            ScansDoNotOverlap,
            "no route registered {} (too little overlap, or nothing to match: give --guess or \
             check that the scans show the same site)",
            missing.join(", ")
        );
    }
    let mut anchored: Vec<Isometry3<f64>> = tree.into_iter().flatten().collect();
    {
        let voxel_m = mw.occupancy_voxel_m;
        let occupied: Vec<_> = scans
            .iter()
            .map(|s| pairs::occupancy(&s.thinned, voxel_m))
            .collect();
        for i in 0..n {
            for j in i + 1..n {
                // Pairs registered already, and those without a guess that found nothing when
                // a guess was given (ICP from the guess is what they had).
                if registered.iter().any(|r| (r.target, r.source) == (i, j))
                    || (guesses.is_some() && candidates.contains(&(i, j)))
                {
                    continue;
                }
                let predicted = shift(&scans[i].anchor)
                    * anchored[i].inverse()
                    * anchored[j]
                    * shift(&scans[j].anchor).inverse();
                let overlap =
                    pairs::occupancy_overlap(&occupied[i], &scans[j].thinned, &predicted, voxel_m);
                if overlap < mw.loop_overlap {
                    continue;
                }
                if let Some(r) = register_pair(
                    &clouds[j],
                    &mut scans[i].target,
                    &clouds[i].points,
                    Some(&predicted),
                    config,
                ) {
                    let evidence = evidence_of(&scans, i, j, &r.t_target_source, config);
                    if evidence.inliers >= mw.min_inliers {
                        unregistered.retain(|u| (u.0, u.1) != (i, j));
                        registered.push(Registered {
                            target: i,
                            source: j,
                            registration: r,
                            evidence,
                            re_registered: false,
                            loop_closure: true,
                        });
                    }
                }
            }
        }
    }
    progress(0.85);
    // 3. The graph, and a second look at the pairs it cuts.
    let mut edges: Vec<GraphEdge> = registered.iter().map(|r| r.edge(&scans, mw)).collect();
    let mut solution = pose_graph::solve(n, &edges, &anchored, &mw.graph);
    if mw.reregister_cut {
        let mut replaced = false;
        for (k, r) in registered.iter_mut().enumerate() {
            if solution.verdicts[k] != EdgeVerdict::Cut {
                continue;
            }
            let (i, j) = (r.target, r.source);
            let predicted = shift(&scans[i].anchor)
                * solution.poses[i].inverse()
                * solution.poses[j]
                * shift(&scans[j].anchor).inverse();
            let Some(again) = register_pair(
                &clouds[j],
                &mut scans[i].target,
                &clouds[i].points,
                Some(&predicted),
                config,
            ) else {
                continue;
            };
            tracing::info!(
                scan = %clouds[j].name, onto = %clouds[i].name, first = r.registration.score,
                again = again.score, first_conflicts = r.registration.free_space_conflicts,
                again_conflicts = again.free_space_conflicts, "cut pair registered again from the graph"
            );
            let w = config.free_space.weight;
            if again.agreement(w) >= r.registration.agreement(w) {
                r.evidence = evidence_of(&scans, i, j, &again.t_target_source, config);
                let mut again = again;
                again.notes.push(format!(
                    "registered again from the pose graph's prediction: agreement {:.3} \
                     (the registration without a guess had {:.3} and disagreed with the graph)",
                    again.score, r.registration.score
                ));
                r.registration = again;
                r.re_registered = true;
                replaced = true;
            }
        }
        if replaced {
            edges = registered.iter().map(|r| r.edge(&scans, mw)).collect();
            solution = pose_graph::solve(n, &edges, &solution.poses, &mw.graph);
        }
    }
    anchored = solution.poses.clone();
    progress(0.9);
    // 4. Joint point-to-plane refinement over the kept pairs.
    let kept: Vec<usize> = (0..registered.len())
        .filter(|&k| solution.verdicts[k] != EdgeVerdict::Cut)
        .collect();
    let mut joint_rounds = 0;
    let mut joint_iterations = 0;
    // A tree of kept pairs has nothing to reconcile: each pair alone is at its ICP's optimum.
    if mw.joint.enabled && kept.len() >= n {
        for _ in 0..mw.joint.rounds {
            let edge_pairs: Vec<EdgePairs> = kept
                .iter()
                .map(|&k| {
                    plane_pairs(
                        &scans,
                        registered[k].target,
                        registered[k].source,
                        &anchored,
                        config,
                    )
                })
                .collect();
            let Some((next, iterations)) =
                joint::refine_round(n, &edge_pairs, &anchored, &mw.joint)
            else {
                break;
            };
            joint_rounds += 1;
            joint_iterations += iterations;
            let (r, t) = joint::largest_change(&anchored, &next);
            anchored = next;
            if r < mw.joint.converged_rotation_rad && t < mw.joint.converged_translation_m {
                break;
            }
        }
    }
    // The uncertainty: the graph's information at the end, each kept pair re-measured there.
    let final_evidence: Vec<PairEvidence> = registered
        .iter()
        .map(|r| {
            let relative = shift(&scans[r.target].anchor)
                * anchored[r.target].inverse()
                * anchored[r.source]
                * shift(&scans[r.source].anchor).inverse();
            evidence_of(&scans, r.target, r.source, &relative, config)
        })
        .collect();
    let final_edges: Vec<GraphEdge> = registered
        .iter()
        .zip(&final_evidence)
        .map(|(r, ev)| GraphEdge {
            target: r.target,
            source: r.source,
            t_target_source: anchored[r.target].inverse() * anchored[r.source],
            point_information: ev.information,
            pairs: ev.inliers,
            sigma_m: ev.inlier_rms_m.max(mw.graph.min_sigma_m).max(1e-9),
        })
        .collect();
    let active: Vec<bool> = (0..registered.len())
        .map(|k| solution.verdicts[k] != EdgeVerdict::Cut && final_edges[k].pairs > 0)
        .collect();
    let graph = pose_graph::PoseGraph {
        nodes: n,
        edges: &final_edges,
        active: &active,
        scale_m: mw.graph.scale_m,
    };
    let covariance = graph.information(&anchored).cholesky().map(|c| c.inverse());
    let transforms: Vec<Isometry3<f64>> = (0..n)
        .map(|k| shift(&scans[0].anchor) * anchored[k] * shift(&scans[k].anchor).inverse())
        .collect();
    // The tree over the kept pairs names each scan's registration in `pairs`.
    let kept_edges: Vec<GraphEdge> = kept.iter().map(|&k| edges[k].clone()).collect();
    let kept_strength: Vec<f64> = kept.iter().map(|&k| registered[k].strength()).collect();
    let (_, parent) = spanning_tree(n, &kept_edges, &kept_strength);
    let alignment_pairs: Vec<Option<(usize, PairRegistration)>> = (0..n)
        .map(|k| {
            let r = &registered[kept[parent[k]?]];
            let other = if r.source == k { r.target } else { r.source };
            let mut reg = r.registration.clone();
            if r.source != k {
                reg.t_target_source = reg.t_target_source.inverse();
            }
            Some((other, reg))
        })
        .collect();
    let pair_reports: Vec<MultiwayPair> = registered
        .iter()
        .enumerate()
        .map(|(k, r)| {
            let verdict = solution.verdicts[k];
            let d = solution.displacement_m[k];
            let reason = match verdict {
                EdgeVerdict::Kept => format!(
                    "agrees with the graph: its points move {:.1} mm (RMS) under the joint poses",
                    d * 1e3
                ),
                EdgeVerdict::KeptBridge => format!(
                    "disagrees ({:.1} mm) but is the only link of a scan: nothing can check it",
                    d * 1e3
                ),
                EdgeVerdict::Cut => format!(
                    "disagrees with the rest of the graph: its points would move {:.1} mm \
                     (RMS), robust weight {:.3} below {}",
                    d * 1e3,
                    solution.weights[k],
                    mw.graph.prune_weight
                ),
            };
            MultiwayPair {
                target: r.target,
                source: r.source,
                target_name: clouds[r.target].name.clone(),
                source_name: clouds[r.source].name.clone(),
                registered: true,
                route: Some(r.registration.route),
                overlap: r.registration.icp.overlap,
                residual_m: r.evidence.inlier_rms_m,
                inliers: r.evidence.inliers,
                score: r.registration.score,
                free_space_conflicts: r.registration.free_space_conflicts,
                information: matrix_rows(&r.evidence.information),
                graph_displacement_m: Some(d),
                weight: Some(solution.weights[k]),
                verdict: Some(verdict),
                reason,
                re_registered: r.re_registered,
                loop_closure: r.loop_closure,
                final_residual_m: Some(final_evidence[k].inlier_rms_m),
                final_inliers: Some(final_evidence[k].inliers),
                t_target_source: Some(r.registration.t_target_source),
            }
        })
        .chain(
            unregistered
                .iter()
                .map(|(i, j, why)| (*i, *j, why))
                .map(|(i, j, why)| MultiwayPair {
                    target: i,
                    source: j,
                    target_name: clouds[i].name.clone(),
                    source_name: clouds[j].name.clone(),
                    registered: false,
                    route: None,
                    overlap: 0.0,
                    residual_m: f64::NAN,
                    inliers: 0,
                    score: 0.0,
                    free_space_conflicts: None,
                    information: [[0.0; 6]; 6],
                    graph_displacement_m: None,
                    weight: None,
                    verdict: None,
                    reason: why.clone(),
                    re_registered: false,
                    loop_closure: false,
                    final_residual_m: None,
                    final_inliers: None,
                    t_target_source: None,
                }),
        )
        .collect();
    let scan_reports: Vec<MultiwayScan> = (0..n)
        .map(|k| {
            let (rotation_wxyz, translation_m) = isometry_to_wxyz(&transforms[k]);
            let cov = match (&covariance, k) {
                (_, 0) => Some(Matrix6::zeros()),
                (Some(inv), _) => Some(
                    inv.fixed_view::<6, 6>(6 * (k - 1), 6 * (k - 1))
                        .into_owned(),
                ),
                (None, _) => None,
            };
            let sd = |c: &Matrix6<f64>, d: usize| c[(d, d)].max(0.0).sqrt();
            MultiwayScan {
                name: clouds[k].name.clone(),
                rotation_wxyz,
                translation_m,
                anchor_m: scans[k].anchor.into(),
                sigma_rotation_deg: cov.as_ref().map(|c| {
                    [
                        sd(c, 0).to_degrees(),
                        sd(c, 1).to_degrees(),
                        sd(c, 2).to_degrees(),
                    ]
                }),
                sigma_translation_m: cov.as_ref().map(|c| [sd(c, 3), sd(c, 4), sd(c, 5)]),
                covariance: cov.as_ref().map(matrix_rows),
                pairs_kept: registered
                    .iter()
                    .enumerate()
                    .filter(|(e, r)| {
                        solution.verdicts[*e] != EdgeVerdict::Cut
                            && (r.target == k || r.source == k)
                    })
                    .count(),
            }
        })
        .collect();
    progress(1.0);
    let cut = solution
        .verdicts
        .iter()
        .filter(|v| **v == EdgeVerdict::Cut)
        .count();
    tracing::info!(
        scans = n,
        pairs = registered.len(),
        cut,
        joint_rounds,
        "multiway alignment solved"
    );
    Ok(crate::Verdict::Solved(Alignment {
        transforms: transforms
            .into_iter()
            .map(Pose::from_isometry_unchecked)
            .collect(),
        pairs: alignment_pairs,
        prepare_s,
        prepare_cpu_s,
        multiway: Some(MultiwayDiagnostics {
            candidate_pairs: candidates.len(),
            registered_pairs: registered.len(),
            cut_pairs: cut,
            graph_iterations: solution.iterations,
            graph_converged: solution.converged,
            joint_rounds,
            joint_iterations,
            pairs: pair_reports,
            scans: scan_reports,
        }),
    }))
}

fn matrix_rows(m: &Matrix6<f64>) -> [[f64; 6]; 6] {
    let mut rows = [[0.0; 6]; 6];
    for (r, row) in rows.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    rows
}
