//! The pose graph of a multiway alignment: every scan's pose solved jointly from the pairwise
//! registrations, with robust edges, as a [`LeastSquares`] problem for the estimator core's LM.
//!
//! Nodes are poses `T_k` (scan k's frame into scan 0's; scan 0 is the gauge and never moves).
//! An edge (target i, source j) is one registration `Z_ij = t_i_j` with the information of its
//! point-to-plane pairs. Its residual is the error transform `E = T_i⁻¹ T_j Z_ij⁻¹` (identity
//! when the graph agrees with the pair) as `e = [rotation vector, translation]` of E, a left
//! perturbation of `Z_ij` in i's frame; `eᵀ Λ e` with `Λ = Σ JᵀJ` over the pair's points
//! (`J = [(q × n)ᵀ, nᵀ]`) is then the sum of squared normal displacements the disagreement moves
//! them by, and `r = √(eᵀ Λ e / pairs)` their RMS in metres: the quantity the robust loss and
//! the cut are judged on, in the pair's own geometric terms.
//!
//! Each edge costs `pairs · ρ(r)` with ρ Cauchy at `scale_m`, so a pair that agrees costs what
//! its information says and one that registered wrongly loses its pull; the residual σ is left
//! out of the solve (a wrong registration on a symmetric structure can fit tightly, and must not
//! outvote a right one for it) and enters only the uncertainty, as the line processes of Choi et al.'s robust reconstruction (Open3D's multiway
//! registration) do in closed form. A robust loss cannot pull a pose out of a wrong start (a
//! spanning tree through the wrong pair), so each solve anneals: it starts with the scale
//! `annealing_factor^k` times wider, nearly least squares, where every pair pulls and the
//! majority wins, and narrows it step by step to `scale_m` (graduated non-convexity). After
//! the robust solve, an edge whose weight is below
//! `prune_weight` is cut unless cutting it leaves a scan unconnected (a bridge: nothing can
//! check it), and the graph is solved again without it.
//!
//! Poses are best given in frames anchored at each cloud's centroid (see the multiway module),
//! so that rotation increments do not lever translations by a site's map coordinates.
//! Jacobians are central differences of the error transform in the workspace's one increment
//! convention ([`apply_increment`]); the problem is small (6 per scan).

use crate::estimate::lm::{Damping, LeastSquares, LmSettings, Normal, Stop, minimise};
use crate::estimate::loss::cauchy;
use crate::geometry::apply_increment;
use nalgebra::{DMatrix, DVector, Isometry3, Matrix6, SMatrix, Vector6};
use serde::{Deserialize, Serialize};

/// One pairwise registration as a graph edge.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphEdge {
    pub target: usize,
    pub source: usize,
    /// The registration, `t_target_source`.
    pub t_target_source: Isometry3<f64>,
    /// `Σ JᵀJ` over the pair's points, in the target's frame (unit: points, m² for rotation).
    pub point_information: Matrix6<f64>,
    /// Points the information sums.
    pub pairs: usize,
    /// RMS point-to-plane residual of those points (floored), metres.
    pub sigma_m: f64,
}

/// Settings of the pose graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseGraphConfig {
    /// Cauchy scale of an edge's RMS displacement `r`: a pair that disagrees with the graph by
    /// this much has half its weight.
    pub scale_m: f64,
    /// An edge whose robust weight ends below this is cut (Open3D's edge prune threshold is
    /// 0.25: with Cauchy, `r` above √3 scales).
    pub prune_weight: f64,
    /// Smallest residual σ an edge's information is divided by, metres.
    pub min_sigma_m: f64,
    /// LM iterations per solve.
    pub max_iterations: usize,
    /// The first solve's scale is `scale_m` times this to the power `annealing_steps`; each
    /// following one divides it by this.
    pub annealing_factor: f64,
    pub annealing_steps: u32,
}

impl Default for PoseGraphConfig {
    fn default() -> Self {
        PoseGraphConfig {
            scale_m: 0.05,
            prune_weight: 0.25,
            min_sigma_m: 0.002,
            max_iterations: 100,
            annealing_factor: 4.0,
            annealing_steps: 4,
        }
    }
}

/// The error vector `e` of an edge under `poses`.
pub fn edge_error(edge: &GraphEdge, poses: &[Isometry3<f64>]) -> Vector6<f64> {
    error_against(edge, &(poses[edge.target].inverse() * poses[edge.source]))
}

/// The error vector of an edge against a predicted `t_target_source`.
fn error_against(edge: &GraphEdge, predicted: &Isometry3<f64>) -> Vector6<f64> {
    let e = predicted * edge.t_target_source.inverse();
    let w = e.rotation.scaled_axis();
    let t = e.translation.vector;
    Vector6::new(w.x, w.y, w.z, t.x, t.y, t.z)
}

/// RMS normal displacement (metres) of the edge's points under the graph's disagreement.
pub fn edge_displacement_m(edge: &GraphEdge, poses: &[Isometry3<f64>]) -> f64 {
    displacement_for(edge, &edge_error(edge, poses))
}

/// RMS normal displacement (metres) of the edge's points under the error vector `e`.
fn displacement_for(edge: &GraphEdge, e: &Vector6<f64>) -> f64 {
    ((e.transpose() * edge.point_information * e)[0].max(0.0) / edge.pairs.max(1) as f64).sqrt()
}

/// The pose-graph problem over the edges marked active; node 0 is fixed.
pub struct PoseGraph<'a> {
    pub nodes: usize,
    pub edges: &'a [GraphEdge],
    pub active: &'a [bool],
    pub scale_m: f64,
}

impl PoseGraph<'_> {
    fn edge_weight_factor(edge: &GraphEdge) -> f64 {
        edge.pairs as f64
    }

    /// Jacobian (6 x 12) of an edge's error with respect to the increments of its target's
    /// and source's poses.
    fn edge_jacobian(edge: &GraphEdge, poses: &[Isometry3<f64>]) -> SMatrix<f64, 6, 12> {
        let h = 1e-6;
        let mut j = SMatrix::<f64, 6, 12>::zeros();
        let mut moved = poses.to_vec();
        for (block, node) in [edge.target, edge.source].into_iter().enumerate() {
            for d in 0..6 {
                let mut delta = [0.0; 6];
                delta[d] = h;
                moved[node] = apply_increment(&poses[node], &delta);
                let plus = edge_error(edge, &moved);
                delta[d] = -h;
                moved[node] = apply_increment(&poses[node], &delta);
                let minus = edge_error(edge, &moved);
                moved[node] = poses[node];
                j.set_column(block * 6 + d, &((plus - minus) / (2.0 * h)));
            }
        }
        j
    }

    /// The information of the graph at `poses` (robust weights included, each edge's point
    /// information over its residual variance σ², no damping): the Gauss–Newton Hessian over
    /// nodes 1…n−1, whose inverse is the poses' covariance.
    pub fn information(&self, poses: &[Isometry3<f64>]) -> DMatrix<f64> {
        let scaled: Vec<GraphEdge> = self
            .edges
            .iter()
            .map(|e| GraphEdge {
                point_information: e.point_information / (e.sigma_m * e.sigma_m),
                ..e.clone()
            })
            .collect();
        PoseGraph {
            edges: &scaled,
            ..*self
        }
        .linearise(&poses.to_vec())
        .h
    }

    /// Each edge's robust weight at `poses`.
    pub fn weights(&self, poses: &[Isometry3<f64>]) -> Vec<f64> {
        self.edges
            .iter()
            .map(|e| cauchy(edge_displacement_m(e, poses), self.scale_m).0)
            .collect()
    }
}

impl LeastSquares for PoseGraph<'_> {
    type Params = Vec<Isometry3<f64>>;
    type Normal = Normal<DMatrix<f64>, DVector<f64>>;

    fn cost(&self, poses: &Vec<Isometry3<f64>>) -> f64 {
        self.edges
            .iter()
            .zip(self.active)
            .filter(|(_, a)| **a)
            .map(|(e, _)| {
                0.5 * Self::edge_weight_factor(e)
                    * cauchy(edge_displacement_m(e, poses), self.scale_m).1
            })
            .sum()
    }

    fn linearise(&self, poses: &Vec<Isometry3<f64>>) -> Self::Normal {
        let n = 6 * self.nodes.saturating_sub(1);
        let mut h = DMatrix::zeros(n, n);
        let mut g = DVector::zeros(n);
        for (edge, _) in self.edges.iter().zip(self.active).filter(|(_, a)| **a) {
            let e = edge_error(edge, poses);
            let r = edge_displacement_m(edge, poses);
            let w = cauchy(r, self.scale_m).0;
            let j = Self::edge_jacobian(edge, poses);
            let jt_l = j.transpose() * edge.point_information;
            let hh = w * jt_l * j;
            let gg = w * jt_l * e;
            add_edge_block(&mut h, &mut g, [edge.target, edge.source], &hh, &gg);
        }
        Normal { h, g }
    }

    fn retract(&self, poses: &Vec<Isometry3<f64>>, step: &DVector<f64>) -> Vec<Isometry3<f64>> {
        retract_all_but_first(poses, step)
    }
}

/// Adds one edge's 12x12 block (`hh`, `gg`, over `[target, source]`) to the normal equations
/// of every pose but the first (the gauge, which has no unknowns).
pub(crate) fn add_edge_block(
    h: &mut DMatrix<f64>,
    g: &mut DVector<f64>,
    nodes: [usize; 2],
    hh: &SMatrix<f64, 12, 12>,
    gg: &SMatrix<f64, 12, 1>,
) {
    for (a, &na) in nodes.iter().enumerate() {
        if na == 0 {
            continue;
        }
        let ra = 6 * (na - 1);
        for k in 0..6 {
            g[ra + k] += gg[6 * a + k];
        }
        for (b, &nb) in nodes.iter().enumerate() {
            if nb == 0 {
                continue;
            }
            let rb = 6 * (nb - 1);
            for r in 0..6 {
                for c in 0..6 {
                    h[(ra + r, rb + c)] += hh[(6 * a + r, 6 * b + c)];
                }
            }
        }
    }
}

/// Applies a step over every pose but the first (six unknowns per pose, the gauge fixed).
pub(crate) fn retract_all_but_first(
    poses: &[Isometry3<f64>],
    step: &DVector<f64>,
) -> Vec<Isometry3<f64>> {
    poses
        .iter()
        .enumerate()
        .map(|(k, p)| {
            if k == 0 {
                return *p;
            }
            let s = 6 * (k - 1);
            apply_increment(
                p,
                &[
                    step[s],
                    step[s + 1],
                    step[s + 2],
                    step[s + 3],
                    step[s + 4],
                    step[s + 5],
                ],
            )
        })
        .collect()
}

/// Why an edge was kept or cut.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EdgeVerdict {
    /// The graph agrees with it.
    Kept,
    /// It disagrees, but it is the only link of a scan (nothing can check it).
    KeptBridge,
    /// It disagrees with the rest of the graph by more than the prune weight allows.
    Cut,
}

/// What solving the graph gave.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphSolution {
    pub poses: Vec<Isometry3<f64>>,
    pub verdicts: Vec<EdgeVerdict>,
    /// Each edge's RMS normal displacement under the final poses, metres.
    pub displacement_m: Vec<f64>,
    /// Each edge's robust weight under the final poses (before cutting).
    pub weights: Vec<f64>,
    /// Per node, the 6 x 6 covariance of its increment `[ω, v]` (zero for node 0), from the
    /// inverse of the graph's information over the kept edges.
    pub covariance: Vec<Matrix6<f64>>,
    pub iterations: usize,
    pub converged: bool,
}

/// Whether the active edges connect every node to node 0.
pub fn connected(nodes: usize, edges: &[GraphEdge], active: &[bool]) -> bool {
    let mut seen = vec![false; nodes];
    if nodes == 0 {
        return true;
    }
    seen[0] = true;
    let mut stack = vec![0];
    while let Some(k) = stack.pop() {
        for (e, _) in edges.iter().zip(active).filter(|(_, a)| **a) {
            for (a, b) in [(e.target, e.source), (e.source, e.target)] {
                if a == k && !seen[b] {
                    seen[b] = true;
                    stack.push(b);
                }
            }
        }
    }
    seen.into_iter().all(|s| s)
}

fn lm_settings(config: &PoseGraphConfig) -> LmSettings {
    LmSettings {
        damping: Damping {
            initial: 1e-6,
            diagonal_floor: 1e-9,
            ..Damping::default()
        },
        stop: Stop {
            step_max: Some(1e-10),
            cost_relative: Some(1e-14),
            ..Stop::default()
        },
        max_iterations: config.max_iterations,
    }
}

/// Solves the graph robustly, cuts the edges that disagree (bridges excepted) and solves
/// again without them, twice, keeping the solution of lower robust cost over every edge:
/// from `init`, annealed (a wrong pair in `init`'s tree is outvoted while every pair still
/// pulls), and from the spanning tree of the edges whose triangles close
/// ([`triangle_consistency`]) at the final scale at once. Each alone can fail: annealing
/// starts near least squares, where one stiff wrong pair can drag a right start into the
/// wrong basin; and a start is only as good as its tree.
pub fn solve(
    nodes: usize,
    edges: &[GraphEdge],
    init: &[Isometry3<f64>],
    config: &PoseGraphConfig,
) -> GraphSolution {
    let mut best = solve_from(nodes, edges, init, config, config.annealing_steps);
    let Some(start) = consistent_start(nodes, edges, config) else {
        return best;
    };
    let other = solve_from(nodes, edges, &start, config, 0);
    let all = vec![true; edges.len()];
    let cost = |s: &GraphSolution| {
        PoseGraph {
            nodes,
            edges,
            active: &all,
            scale_m: config.scale_m,
        }
        .cost(&s.poses)
    };
    let iterations = best.iterations + other.iterations;
    if cost(&other) < cost(&best) {
        best = other;
    }
    best.iterations = iterations;
    best
}

/// Per edge, of the triangles it closes with two other edges (a third scan linked to both of
/// its scans), how many close: the route through the third scan moves the edge's points by
/// less than the distance at which the robust loss would cut it. Returns (closing, all).
pub fn triangle_consistency(
    nodes: usize,
    edges: &[GraphEdge],
    config: &PoseGraphConfig,
) -> Vec<(usize, usize)> {
    // The transform from a's frame to b's neighbour, t_a_b, by any edge between them.
    let mut link: Vec<Vec<Option<Isometry3<f64>>>> = vec![vec![None; nodes]; nodes];
    for e in edges {
        if e.target < nodes && e.source < nodes && link[e.target][e.source].is_none() {
            link[e.target][e.source] = Some(e.t_target_source);
            link[e.source][e.target] = Some(e.t_target_source.inverse());
        }
    }
    // Cauchy weight below the prune weight: r above scale · √(1/w − 1).
    let cut_m = config.scale_m * (1.0 / config.prune_weight.clamp(1e-6, 1.0) - 1.0).sqrt();
    edges
        .iter()
        .map(|e| {
            let (i, j) = (e.target, e.source);
            let mut closing = 0;
            let mut all = 0;
            for k in (0..nodes).filter(|&k| k != i && k != j) {
                let (Some(t_ik), Some(t_kj)) = (link[i][k], link[k][j]) else {
                    continue;
                };
                all += 1;
                if displacement_for(e, &error_against(e, &(t_ik * t_kj))) < cut_m {
                    closing += 1;
                }
            }
            (closing, all)
        })
        .collect()
}

/// Poses along the maximum spanning tree (Prim's, from node 0) that prefers the edges whose
/// triangles close, then the better-supported ones; None when the edges do not reach every
/// node.
fn consistent_start(
    nodes: usize,
    edges: &[GraphEdge],
    config: &PoseGraphConfig,
) -> Option<Vec<Isometry3<f64>>> {
    let consistency = triangle_consistency(nodes, edges, config);
    let mut poses: Vec<Option<Isometry3<f64>>> = vec![None; nodes];
    *poses.first_mut()? = Some(Isometry3::identity());
    loop {
        let mut best: Option<(usize, (usize, usize))> = None;
        for (k, e) in edges.iter().enumerate() {
            let joins = poses[e.target].is_some() != poses[e.source].is_some();
            let key = (consistency[k].0, e.pairs);
            if joins && best.is_none_or(|(_, b)| key > b) {
                best = Some((k, key));
            }
        }
        let Some((k, _)) = best else { break };
        let e = &edges[k];
        if let Some(t) = poses[e.target] {
            poses[e.source] = Some(t * e.t_target_source);
        } else if let Some(s) = poses[e.source] {
            poses[e.target] = Some(s * e.t_target_source.inverse());
        }
    }
    poses.into_iter().collect()
}

/// One robust solve from `init`, annealed over `annealing_steps` (0: at the final scale), with
/// the cuts.
fn solve_from(
    nodes: usize,
    edges: &[GraphEdge],
    init: &[Isometry3<f64>],
    config: &PoseGraphConfig,
    annealing_steps: u32,
) -> GraphSolution {
    let mut active = vec![true; edges.len()];
    let mut verdicts = vec![EdgeVerdict::Kept; edges.len()];
    let mut poses = init.to_vec();
    let mut iterations = 0;
    let mut converged = true;
    let settings = lm_settings(config);
    let mut weights = vec![1.0; edges.len()];
    // Each round cuts at most the worst edge, so that one wrong pair cannot get right ones
    // cut while it still pulls the poses.
    for _round in 0..=edges.len() {
        for step in (0..=annealing_steps).rev() {
            let problem = PoseGraph {
                nodes,
                edges,
                active: &active,
                scale_m: config.scale_m * config.annealing_factor.powi(step as i32),
            };
            if let Some(m) = minimise(&problem, poses.clone(), &settings) {
                poses = m.params;
                iterations += m.iterations;
                converged = m.converged;
            }
        }
        let problem = PoseGraph {
            nodes,
            edges,
            active: &active,
            scale_m: config.scale_m,
        };
        weights = problem.weights(&poses);
        let mut order: Vec<usize> = (0..edges.len())
            .filter(|&k| active[k] && weights[k] < config.prune_weight)
            .collect();
        order.sort_by(|a, b| weights[*a].total_cmp(&weights[*b]));
        for (v, a) in verdicts.iter_mut().zip(&active) {
            if *a {
                *v = EdgeVerdict::Kept;
            }
        }
        let mut cut = false;
        for k in order {
            active[k] = false;
            if connected(nodes, edges, &active) {
                verdicts[k] = EdgeVerdict::Cut;
                cut = true;
                break;
            }
            active[k] = true;
            verdicts[k] = EdgeVerdict::KeptBridge;
        }
        if !cut {
            break;
        }
    }
    let problem = PoseGraph {
        nodes,
        edges,
        active: &active,
        scale_m: config.scale_m,
    };
    let displacement_m = edges
        .iter()
        .map(|e| edge_displacement_m(e, &poses))
        .collect();
    let info = problem.information(&poses);
    let mut covariance = vec![Matrix6::zeros(); nodes];
    if let Some(inv) = info.clone().cholesky().map(|c| c.inverse()) {
        for (k, cov) in covariance.iter_mut().enumerate().skip(1) {
            *cov = inv
                .fixed_view::<6, 6>(6 * (k - 1), 6 * (k - 1))
                .into_owned();
        }
    }
    GraphSolution {
        poses,
        verdicts,
        displacement_m,
        weights,
        covariance,
        iterations,
        converged,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::rng::SplitMix64;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn random_pose(rng: &mut SplitMix64, rot: f64, trans: f64) -> Isometry3<f64> {
        let mut u = || 2.0 * rng.uniform() - 1.0;
        Isometry3::from_parts(
            Translation3::new(trans * u(), trans * u(), trans * u()),
            UnitQuaternion::from_scaled_axis(Vector3::new(rot * u(), rot * u(), rot * u())),
        )
    }

    /// Information of a pair seeing points spread over a 10 m box around `centre` (in the
    /// target's frame) with normals along the axes.
    fn information(pairs: usize, centre: Vector3<f64>) -> Matrix6<f64> {
        let mut l = Matrix6::zeros();
        let mut rng = SplitMix64::new(9);
        for k in 0..pairs {
            let q = centre
                + Vector3::new(
                    10.0 * rng.uniform() - 5.0,
                    10.0 * rng.uniform() - 5.0,
                    4.0 * rng.uniform() - 2.0,
                );
            let n = match k % 3 {
                0 => Vector3::x(),
                1 => Vector3::y(),
                _ => Vector3::z(),
            };
            let a = q.cross(&n);
            let j = Vector6::new(a.x, a.y, a.z, n.x, n.y, n.z);
            l += j * j.transpose();
        }
        l
    }

    /// The registration of scan j onto scan i with `noise`; its points lie where the two
    /// scans overlap, halfway between them, as a real pair's do (points near one scan only
    /// would lever the other's rotation into the pair's translation).
    fn edge(truth: &[Isometry3<f64>], i: usize, j: usize, noise: Isometry3<f64>) -> GraphEdge {
        let t_i_j = truth[i].inverse() * truth[j];
        GraphEdge {
            target: i,
            source: j,
            t_target_source: noise * t_i_j,
            point_information: information(300, 0.5 * t_i_j.translation.vector),
            pairs: 300,
            sigma_m: 0.005,
        }
    }

    fn all_pairs(truth: &[Isometry3<f64>], rng: &mut SplitMix64) -> Vec<GraphEdge> {
        let mut edges = Vec::new();
        for i in 0..truth.len() {
            for j in i + 1..truth.len() {
                edges.push(edge(truth, i, j, random_pose(rng, 1e-4, 2e-3)));
            }
        }
        edges
    }
    /// Five scans, every pair measured with millimetre noise and one pair replaced by a
    /// wrong registration (2°, 40 cm off): from the chain 0-1-2-3-4 of measured pairs
    /// (through the wrong one when it is in the chain), the graph recovers every pose and
    /// cuts exactly the wrong edge. Over a fixed set of 600 graphs (60 draws, each pair
    /// wrong in turn), not random ones: on a rare graph the Cauchy cost itself prefers
    /// spreading a wrong pair's error over a weakly held scan's pairs, which no start
    /// helps; a fixed set keeps the test a statement about the solver, not a dice roll.
    #[test]
    fn a_wrong_pair_is_cut_and_the_poses_recovered() {
        for seed in 0..60u64 {
            for wrong in 0..10usize {
                let mut rng = SplitMix64::new(seed);
                let mut truth = vec![Isometry3::identity()];
                for _ in 1..5 {
                    truth.push(random_pose(&mut rng, 3.0, 20.0));
                }
                let mut edges = all_pairs(&truth, &mut rng);
                edges[wrong].t_target_source = Isometry3::from_parts(
                    Translation3::new(0.3, -0.25, 0.1),
                    UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.035, 0.0)),
                ) * edges[wrong].t_target_source;
                // Edges are (0,1) (0,2) (0,3) (0,4) (1,2) (1,3) (1,4) (2,3) (2,4) (3,4).
                let mut init = vec![Isometry3::identity()];
                for e in [0, 4, 7, 9] {
                    let last = init[init.len() - 1];
                    init.push(last * edges[e].t_target_source);
                }
                let s = solve(5, &edges, &init, &PoseGraphConfig::default());
                for (k, v) in s.verdicts.iter().enumerate() {
                    let expect = if k == wrong {
                        EdgeVerdict::Cut
                    } else {
                        EdgeVerdict::Kept
                    };
                    assert_eq!(
                        *v, expect,
                        "seed {seed} wrong {wrong} edge {k}: {:?}",
                        s.displacement_m
                    );
                }
                for (p, t) in s.poses.iter().zip(&truth) {
                    let d = p.inverse() * t;
                    // The pairs' own noise (0.1 mrad a component, 2 mm) is what remains; the
                    // rotation's part of it levers by the scan's distance from scan 0.
                    let bound = 4e-3 + 4e-4 * t.translation.vector.norm();
                    assert!(
                        d.translation.vector.norm() < bound,
                        "{} (bound {bound})",
                        d.translation.vector.norm()
                    );
                    assert!(d.rotation.angle() < 6e-4, "{}", d.rotation.angle());
                }
                assert_eq!(s.poses[0], Isometry3::identity());
                // The uncertainty is that of millimetre pairs, their rotation's (0.3 mrad)
                // levered over the scans' tens of metres: under 2 cm, and not zero.
                for c in &s.covariance[1..] {
                    assert!(c[(3, 3)] > 0.0 && c[(3, 3)].sqrt() < 0.02, "{}", c);
                }
            }
        }
    }

    #[test]
    fn a_bridge_is_kept_and_said_so() {
        let mut rng = SplitMix64::new(3);
        let truth: Vec<_> = (0..3)
            .map(|k| {
                if k == 0 {
                    Isometry3::identity()
                } else {
                    random_pose(&mut rng, 1.0, 10.0)
                }
            })
            .collect();
        // A chain 0-1-2: no loop checks either edge, so a wrong one cannot be found.
        let mut edges = vec![
            edge(&truth, 0, 1, Isometry3::identity()),
            edge(&truth, 1, 2, Isometry3::identity()),
        ];
        edges[1].t_target_source = Isometry3::translation(0.5, 0.0, 0.0) * edges[1].t_target_source;
        let s = solve(3, &edges, &truth, &PoseGraphConfig::default());
        assert_eq!(s.verdicts, vec![EdgeVerdict::Kept, EdgeVerdict::Kept]);
        // The chain is followed exactly: scan 2 lands where the (wrong) edge puts it.
        assert!(
            s.displacement_m.iter().all(|d| *d < 1e-6),
            "{:?}",
            s.displacement_m
        );
    }

    #[test]
    fn the_jacobian_matches_a_first_order_change() {
        let mut rng = SplitMix64::new(5);
        let poses: Vec<_> = (0..2).map(|_| random_pose(&mut rng, 1.0, 5.0)).collect();
        let e = edge(&poses, 0, 1, random_pose(&mut rng, 0.01, 0.05));
        let j = PoseGraph::edge_jacobian(&e, &poses);
        let delta = [1e-4, -2e-4, 3e-4, 1e-3, 2e-3, -1e-3];
        let moved = vec![poses[0], apply_increment(&poses[1], &delta)];
        let predicted =
            edge_error(&e, &poses) + j.fixed_columns::<6>(6) * Vector6::from_column_slice(&delta);
        assert!((edge_error(&e, &moved) - predicted).norm() < 1e-6);
    }

    #[test]
    fn only_the_wrong_pair_closes_no_triangle() {
        let mut rng = SplitMix64::new(11);
        let mut truth = vec![Isometry3::identity()];
        for _ in 1..5 {
            truth.push(random_pose(&mut rng, 1.0, 15.0));
        }
        let mut edges = all_pairs(&truth, &mut rng);
        edges[6].t_target_source = Isometry3::translation(0.4, 0.0, 0.0) * edges[6].t_target_source;
        let c = triangle_consistency(5, &edges, &PoseGraphConfig::default());
        // Five scans: each pair closes three triangles, one of them through the wrong pair.
        for (k, (closing, all)) in c.iter().enumerate() {
            assert_eq!(*all, 3);
            let (a, b) = (edges[k].target, edges[k].source);
            let shares = k != 6 && [a, b].iter().any(|n| [1, 4].contains(n));
            let expect = if k == 6 {
                0
            } else if shares {
                2
            } else {
                3
            };
            assert_eq!(*closing, expect, "edge {k} ({a}, {b})");
        }
    }
}
