//! The final joint refinement of a multiway alignment: point-to-plane residuals of every kept
//! pair, all poses at once (scan 0 fixed), from the pose graph's solution. Each round pairs
//! the sources' points with their targets' nearest points at the current poses, then the
//! estimator core's LM minimises `Σ ρ(nᵀ(T_i⁻¹ T_j p − x))` with those pairs fixed
//! ([`JointPlanes`], a [`LeastSquares`] problem); rounds end when the poses stop moving.
//!
//! Poses and points are in frames anchored at each cloud's centroid (see the multiway module).
//! The Jacobian of a residual with respect to the relative pose `P = T_i⁻¹ T_j` is ICP's
//! (`[((R_P p) × n)ᵀ, nᵀ]` in the increment convention of [`apply_increment`]); the chain to
//! the two poses' increments is a central difference of `P`, one 6 x 12 per pair.

use super::icp::IcpLoss;
use super::pose_graph::{add_edge_block, retract_all_but_first};
use crate::estimate::lm::{Damping, LeastSquares, LmSettings, Normal, Stop, minimise};
use crate::geometry::apply_increment;
use nalgebra::{DMatrix, DVector, Isometry3, Matrix6, SMatrix, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// Settings of the joint refinement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JointConfig {
    /// Run it at all.
    pub enabled: bool,
    /// Pairing rounds at most.
    pub rounds: usize,
    /// LM iterations per round.
    pub iterations_per_round: usize,
    /// Source points per pair at most (an even stride over the thinned source).
    pub max_points_per_pair: usize,
    /// Rounds end when no pose moves by more than this (metres at the cloud's extent, and
    /// radians).
    pub converged_translation_m: f64,
    pub converged_rotation_rad: f64,
}

impl Default for JointConfig {
    fn default() -> Self {
        JointConfig {
            enabled: true,
            rounds: 6,
            iterations_per_round: 10,
            max_points_per_pair: 6000,
            converged_translation_m: 1e-5,
            converged_rotation_rad: 1e-6,
        }
    }
}

/// One fixed point-to-plane pair: a source point (source's anchored frame), its target point
/// and normal (target's anchored frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanePair {
    pub source: [f64; 3],
    pub target: [f64; 3],
    pub normal: [f64; 3],
}

/// The pairs of one scan pair, with its robust kernel: ICP's, at the scale of ICP's last
/// stage, so that a pair alone keeps the optimum its ICP found.
#[derive(Debug, Clone, PartialEq)]
pub struct EdgePairs {
    pub target: usize,
    pub source: usize,
    pub pairs: Vec<PlanePair>,
    pub loss: IcpLoss,
    pub scale_m: f64,
}

/// The joint problem over fixed pairs; node 0 fixed.
pub struct JointPlanes<'a> {
    pub nodes: usize,
    pub edges: &'a [EdgePairs],
}

fn relative(poses: &[Isometry3<f64>], e: &EdgePairs) -> Isometry3<f64> {
    poses[e.target].inverse() * poses[e.source]
}

/// The increment of `P` (as [`apply_increment`] takes it) that reaches `moved`.
fn increment_between(p: &Isometry3<f64>, moved: &Isometry3<f64>) -> Vector6<f64> {
    let w = (moved.rotation * p.rotation.inverse()).scaled_axis();
    let t = moved.translation.vector - p.translation.vector;
    Vector6::new(w.x, w.y, w.z, t.x, t.y, t.z)
}

/// `∂δ_P / ∂(δ_target, δ_source)`, 6 x 12.
fn chain(poses: &[Isometry3<f64>], e: &EdgePairs) -> SMatrix<f64, 6, 12> {
    let h = 1e-6;
    let p = relative(poses, e);
    let mut a = SMatrix::<f64, 6, 12>::zeros();
    let mut moved = poses.to_vec();
    for (block, node) in [e.target, e.source].into_iter().enumerate() {
        for d in 0..6 {
            let mut delta = [0.0; 6];
            delta[d] = h;
            moved[node] = apply_increment(&poses[node], &delta);
            let plus = increment_between(&p, &relative(&moved, e));
            delta[d] = -h;
            moved[node] = apply_increment(&poses[node], &delta);
            let minus = increment_between(&p, &relative(&moved, e));
            moved[node] = poses[node];
            a.set_column(block * 6 + d, &((plus - minus) / (2.0 * h)));
        }
    }
    a
}

fn residual(p: &Isometry3<f64>, pair: &PlanePair) -> (f64, Vector3<f64>) {
    let a = p.rotation * Vector3::from(pair.source);
    let n = Vector3::from(pair.normal);
    (
        n.dot(&(a + p.translation.vector - Vector3::from(pair.target))),
        a,
    )
}

impl LeastSquares for JointPlanes<'_> {
    type Params = Vec<Isometry3<f64>>;
    type Normal = Normal<DMatrix<f64>, DVector<f64>>;

    fn cost(&self, poses: &Vec<Isometry3<f64>>) -> f64 {
        self.edges
            .iter()
            .map(|e| {
                let p = relative(poses, e);
                e.pairs
                    .iter()
                    .map(|pair| e.loss.weight_cost(residual(&p, pair).0, e.scale_m).1)
                    .sum::<f64>()
            })
            .sum()
    }

    fn linearise(&self, poses: &Vec<Isometry3<f64>>) -> Self::Normal {
        let n = 6 * self.nodes.saturating_sub(1);
        let mut h = DMatrix::zeros(n, n);
        let mut g = DVector::zeros(n);
        for e in self.edges {
            let p = relative(poses, e);
            let mut he = Matrix6::zeros();
            let mut ge = Vector6::zeros();
            for pair in &e.pairs {
                let (r, a) = residual(&p, pair);
                let normal = Vector3::from(pair.normal);
                let an = a.cross(&normal);
                let j = Vector6::new(an.x, an.y, an.z, normal.x, normal.y, normal.z);
                let w = e.loss.weight_cost(r, e.scale_m).0;
                he += w * j * j.transpose();
                ge += w * r * j;
            }
            let a = chain(poses, e);
            let hh = a.transpose() * he * a;
            let gg = a.transpose() * ge;
            add_edge_block(&mut h, &mut g, [e.target, e.source], &hh, &gg);
        }
        Normal { h, g }
    }

    fn retract(&self, poses: &Vec<Isometry3<f64>>, step: &DVector<f64>) -> Vec<Isometry3<f64>> {
        retract_all_but_first(poses, step)
    }
}

/// LM settings of one round.
pub fn round_settings(config: &JointConfig) -> LmSettings {
    LmSettings {
        damping: Damping {
            initial: 1e-6,
            ..Damping::default()
        },
        stop: Stop {
            step_max: Some(1e-9),
            cost_relative: Some(1e-12),
            ..Stop::default()
        },
        max_iterations: config.iterations_per_round,
    }
}

/// Minimises the joint problem over fixed pairs from `poses`; `None` when the cost there is
/// not finite.
pub fn refine_round(
    nodes: usize,
    edges: &[EdgePairs],
    poses: &[Isometry3<f64>],
    config: &JointConfig,
) -> Option<(Vec<Isometry3<f64>>, usize)> {
    let problem = JointPlanes { nodes, edges };
    let m = minimise(&problem, poses.to_vec(), &round_settings(config))?;
    Some((m.params, m.iterations))
}

/// The largest rotation (radians) and translation (metres) between two sets of poses.
pub fn largest_change(a: &[Isometry3<f64>], b: &[Isometry3<f64>]) -> (f64, f64) {
    a.iter().zip(b).fold((0.0, 0.0), |(r, t), (x, y)| {
        let d = x.inverse() * y;
        (
            r.max(d.rotation.angle()),
            t.max(d.translation.vector.norm()),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::rng::SplitMix64;
    use nalgebra::{Point3, Translation3, UnitQuaternion};

    /// Points on three orthogonal planes through the origin, with their normals.
    fn corner(rng: &mut SplitMix64) -> Vec<([f64; 3], [f64; 3])> {
        (0..600)
            .map(|k| {
                let (a, b) = (8.0 * rng.uniform() - 4.0, 8.0 * rng.uniform() - 4.0);
                match k % 3 {
                    0 => ([a, b, 0.0], [0.0, 0.0, 1.0]),
                    1 => ([a, 0.0, b], [0.0, 1.0, 0.0]),
                    _ => ([0.0, a, b], [1.0, 0.0, 0.0]),
                }
            })
            .collect()
    }

    #[test]
    fn three_scans_of_a_corner_are_brought_together() {
        let mut rng = SplitMix64::new(2);
        let truth = [
            Isometry3::identity(),
            Isometry3::from_parts(
                Translation3::new(1.0, -2.0, 0.5),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.1, -0.2, 1.0)),
            ),
            Isometry3::from_parts(
                Translation3::new(-3.0, 1.0, 0.2),
                UnitQuaternion::from_scaled_axis(Vector3::new(-0.1, 0.05, -2.0)),
            ),
        ];
        let scene = corner(&mut rng);
        // Exact pairs: each source point is the scene point seen from its scan.
        let edge = |i: usize, j: usize| EdgePairs {
            target: i,
            source: j,
            pairs: scene
                .iter()
                .map(|(x, n)| {
                    let x = Point3::from(*x);
                    PlanePair {
                        source: (truth[j].inverse() * x).coords.into(),
                        target: (truth[i].inverse() * x).coords.into(),
                        normal: (truth[i].rotation.inverse() * Vector3::from(*n)).into(),
                    }
                })
                .collect(),
            loss: IcpLoss::GemanMcClure,
            scale_m: 0.05,
        };
        let edges = [edge(0, 1), edge(0, 2), edge(1, 2)];
        let start: Vec<_> = truth
            .iter()
            .enumerate()
            .map(|(k, t)| {
                if k == 0 {
                    *t
                } else {
                    apply_increment(t, &[0.01, -0.01, 0.02, 0.05, -0.03, 0.04])
                }
            })
            .collect();
        let (poses, _) = refine_round(3, &edges, &start, &JointConfig::default()).expect("finite");
        let (r, t) = largest_change(&poses, &truth);
        assert!(r < 1e-8 && t < 1e-8, "{r} rad, {t} m");
        assert_eq!(poses[0], Isometry3::identity());
    }
}
