//! Point-to-plane ICP with a robust kernel (Geman–McClure by default; Huber or Cauchy from the
//! estimator core's losses, [`IcpLoss`]), coarse to fine: each stage pairs
//! every source point with its nearest target point within the stage's distance, and takes
//! Gauss–Newton steps on `Σ ρ(nᵀ(T p − x))` until the step is negligible; then the distance
//! halves, down to the finest — or, with `adaptive_distance`, shrinks to a few times the
//! residuals' robust spread as soon as the fit is that tight (KISS-ICP's adaptive threshold in
//! spirit: mixed pixels and moving objects beyond it are never paired). The update is the workspace's one convention
//! (`R ← exp(ω) R, t ← t + v`, see [`crate::geometry::apply_increment`]), so with `a = R p` the
//! residual's Jacobian is `[(a × n)ᵀ, nᵀ]`.
//!
//! The hot kernel (pairing and accumulating the normal equations) has a serial reference and
//! a rayon twin with the same signature; both sum fixed chunks and add the chunk sums in
//! order, so they return bit-identical results and the whole ICP is deterministic. Each
//! source point remembers its pair between iterations: the search starts bounded by that
//! pair's distance, which after the first steps is almost always still the nearest.

use super::knn::PointIndex;
use super::normals::{NormalParams, estimate_normals};
use crate::estimate::loss::{cauchy, huber};
use crate::geometry::apply_increment;
use nalgebra::{Isometry3, Matrix6, Point3, Vector3, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The robust kernel of ICP, its scale `s` being `kernel_fraction` of the stage's distance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IcpLoss {
    /// `ρ(r) = r² s² / (s² + r²) / 2`: a far residual loses all pull.
    #[default]
    GemanMcClure,
    /// [`huber`]: convex, a far residual keeps a constant pull.
    Huber,
    /// [`cauchy`]: a far residual's pull falls off as `1 / r`.
    Cauchy,
}

impl IcpLoss {
    /// IRLS weight and cost `ρ(r) / 2` (Geman–McClure's halved units) of residual `r` at
    /// scale `s`.
    #[inline]
    pub fn weight_cost(self, r: f64, s: f64) -> (f64, f64) {
        match self {
            IcpLoss::GemanMcClure => {
                let s2 = s * s;
                let denom = s2 + r * r;
                ((s2 / denom).powi(2), 0.5 * r * r * s2 / denom)
            }
            IcpLoss::Huber => {
                let (w, c) = huber(r.abs(), s);
                (w, 0.5 * c)
            }
            IcpLoss::Cauchy => {
                let (w, c) = cauchy(r.abs(), s);
                (w, 0.5 * c)
            }
        }
    }
}

/// Settings of ICP.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcpConfig {
    /// Pairing distance of the first (coarsest) stage.
    pub max_correspondence_m: f64,
    /// Pairing distance of the last stage; stages halve the distance down to this.
    pub min_correspondence_m: f64,
    /// Geman–McClure scale as a fraction of the stage's pairing distance.
    pub kernel_fraction: f64,
    /// Gauss–Newton iterations per stage at most.
    pub max_iterations_per_stage: u32,
    /// A stage ends when a step rotates less than this…
    pub converged_rotation_rad: f64,
    /// …and moves less than this.
    pub converged_translation_m: f64,
    /// Use rayon (results are identical either way).
    pub parallel: bool,
    /// The robust kernel.
    pub loss: IcpLoss,
    /// After each stage, the next distance is at most `adaptive_spreads` times the robust
    /// spread (1.4826 × median |r|) of the stage's residuals, never below the finest: stages
    /// the fit no longer needs are skipped, and pairs that far are never made.
    pub adaptive_distance: bool,
    pub adaptive_spreads: f64,
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig {
            max_correspondence_m: 1.0,
            min_correspondence_m: 0.1,
            kernel_fraction: 0.5,
            max_iterations_per_stage: 30,
            converged_rotation_rad: 1e-6,
            converged_translation_m: 1e-5,
            parallel: true,
            loss: IcpLoss::GemanMcClure,
            adaptive_distance: false,
            adaptive_spreads: 6.0,
        }
    }
}

/// The fixed cloud of ICP: points that have a normal, with their index.
pub struct IcpTarget {
    pub points: Vec<[f64; 3]>,
    pub normals: Vec<[f64; 3]>,
    index: PointIndex,
}

impl IcpTarget {
    /// Estimates normals on `points` (in the target's frame, scanner near `viewpoint`) and
    /// keeps the points that have one.
    pub fn new(points: &[[f64; 3]], normal_params: &NormalParams, viewpoint: &[f64; 3]) -> Self {
        let index = PointIndex::new(points);
        let normals = estimate_normals(points, &index, normal_params, viewpoint);
        let (points, normals): (Vec<_>, Vec<_>) = points
            .iter()
            .zip(normals)
            .filter_map(|(p, n)| n.map(|n| (*p, n)))
            .unzip();
        IcpTarget::from_parts(points, normals)
    }

    /// A target from points and their unit normals (same length).
    pub fn from_parts(points: Vec<[f64; 3]>, normals: Vec<[f64; 3]>) -> Self {
        let index = PointIndex::new(&points);
        IcpTarget {
            points,
            normals,
            index,
        }
    }

    /// Number of points with a normal.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether no point has a normal.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The nearest target point (index, squared distance).
    pub fn nearest(&self, q: &[f64; 3]) -> Option<(usize, f64)> {
        self.index.nearest(q)
    }

    /// The nearest target point closer than `sqrt(max_d2)`, the search bounded from the
    /// start by `hint`'s pair when it is one ([`NO_PAIR`] otherwise).
    fn pair(&self, q: &[f64; 3], max_d2: f64, hint: u32) -> Option<(usize, f64)> {
        let hint = self.points.get(hint as usize).map(|t| {
            let (x, y, z) = (q[0] - t[0], q[1] - t[1], q[2] - t[2]);
            (hint as usize, x * x + y * y + z * z)
        });
        self.index.nearest_within(q, max_d2, hint)
    }
}

/// A source point's remembered pair when it has none.
pub const NO_PAIR: u32 = u32::MAX;

/// The normal equations of one linearisation, with what they were built from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalEquations {
    pub hessian: Matrix6<f64>,
    pub gradient: Vector6<f64>,
    /// Σ ρ(r) of the paired points.
    pub cost: f64,
    /// Σ r² (unweighted) of the paired points.
    pub squared_residuals: f64,
    pub pairs: usize,
}

impl NormalEquations {
    fn zero() -> Self {
        NormalEquations {
            hessian: Matrix6::zeros(),
            gradient: Vector6::zeros(),
            cost: 0.0,
            squared_residuals: 0.0,
            pairs: 0,
        }
    }

    /// Copies the accumulated upper triangle of the Hessian to the lower one.
    fn mirror(&mut self) {
        for c in 0..6 {
            for r in c + 1..6 {
                self.hessian[(r, c)] = self.hessian[(c, r)];
            }
        }
    }

    fn add(&mut self, o: &NormalEquations) {
        self.hessian += o.hessian;
        self.gradient += o.gradient;
        self.cost += o.cost;
        self.squared_residuals += o.squared_residuals;
        self.pairs += o.pairs;
    }
}

/// Points summed together before chunk sums are added (fixed: it sets the summation order).
const CHUNK: usize = 512;
/// Stride of the subset each ICP stage converges on first.
const SUBSET_STRIDE: usize = 4;

/// How a linearisation weighs residuals: the kernel and its scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kernel {
    pub loss: IcpLoss,
    pub scale_m: f64,
}

impl Kernel {
    /// Geman–McClure at `scale_m` (ICP's default kernel).
    pub fn geman_mcclure(scale_m: f64) -> Kernel {
        Kernel {
            loss: IcpLoss::GemanMcClure,
            scale_m,
        }
    }
}

fn accumulate_chunk(
    source: &[[f64; 3]],
    pairs: &mut [u32],
    target: &IcpTarget,
    t_target_source: &Isometry3<f64>,
    max_distance_m: f64,
    kernel: Kernel,
) -> NormalEquations {
    let mut eq = NormalEquations::zero();
    let max_d2 = max_distance_m * max_distance_m;
    for (p, pair) in source.iter().zip(pairs.iter_mut()) {
        let a = t_target_source.rotation * Vector3::from(*p);
        let q = a + t_target_source.translation.vector;
        let Some((k, _)) = target.pair(&[q.x, q.y, q.z], max_d2, *pair) else {
            continue;
        };
        *pair = k as u32;
        let n = Vector3::from(target.normals[k]);
        let r = n.dot(&(q - Vector3::from(target.points[k])));
        let (w, cost) = kernel.loss.weight_cost(r, kernel.scale_m);
        let an = a.cross(&n);
        let j = Vector6::new(an.x, an.y, an.z, n.x, n.y, n.z);
        // Only the upper triangle: the caller mirrors it.
        let wj = w * j;
        for c in 0..6 {
            for i in 0..=c {
                eq.hessian[(i, c)] += wj[i] * j[c];
            }
        }
        eq.gradient += r * wj;
        eq.cost += cost;
        eq.squared_residuals += r * r;
        eq.pairs += 1;
    }
    eq
}

/// Pairs and linearises every source point, one chunk after another (the reference).
/// `pairs` (one per source point, [`NO_PAIR`] at first) carries pairs between calls.
pub fn accumulate_serial(
    source: &[[f64; 3]],
    pairs: &mut [u32],
    target: &IcpTarget,
    t_target_source: &Isometry3<f64>,
    max_distance_m: f64,
    kernel: Kernel,
) -> NormalEquations {
    let mut total = NormalEquations::zero();
    for (chunk, p) in source.chunks(CHUNK).zip(pairs.chunks_mut(CHUNK)) {
        total.add(&accumulate_chunk(
            chunk,
            p,
            target,
            t_target_source,
            max_distance_m,
            kernel,
        ));
    }
    total.mirror();
    total
}

/// [`accumulate_serial`]'s rayon twin: chunks in parallel, chunk sums added in order.
pub fn accumulate_parallel(
    source: &[[f64; 3]],
    pairs: &mut [u32],
    target: &IcpTarget,
    t_target_source: &Isometry3<f64>,
    max_distance_m: f64,
    kernel: Kernel,
) -> NormalEquations {
    let parts: Vec<NormalEquations> = source
        .par_chunks(CHUNK)
        .zip(pairs.par_chunks_mut(CHUNK))
        .map(|(c, p)| accumulate_chunk(c, p, target, t_target_source, max_distance_m, kernel))
        .collect();
    let mut total = NormalEquations::zero();
    for p in &parts {
        total.add(p);
    }
    total.mirror();
    total
}

/// What ICP did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IcpResult {
    /// Maps source coordinates into the target's frame.
    pub t_target_source: Isometry3<f64>,
    pub iterations: u32,
    /// Every stage ended by a negligible step rather than the iteration cap.
    pub converged: bool,
    /// Source points paired at the finest distance.
    pub pairs: usize,
    /// `pairs` over the source points: the share of the source the target covers.
    pub overlap: f64,
    /// RMS point-to-plane residual of the final pairs.
    pub rmse_m: f64,
}

/// Registers `source` onto `target` from `init` (`t_target_source`). Never fails: a source
/// that finds no pair keeps `init`, with `pairs` 0.
pub fn icp_point_to_plane(
    source: &[[f64; 3]],
    target: &IcpTarget,
    init: &Isometry3<f64>,
    config: &IcpConfig,
) -> IcpResult {
    let accumulate = if config.parallel {
        accumulate_parallel
    } else {
        accumulate_serial
    };
    // Work on the source centred on its mean: the rotation's Jacobian `a × n` then has the
    // size of the cloud rather than of its coordinates (georeferenced clouds sit hundreds of
    // kilometres from the origin, which would make the normal equations singular).
    let n = source.len().max(1) as f64;
    let centre = source
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + Vector3::from(*p))
        / n;
    let centred: Vec<[f64; 3]> = source
        .iter()
        .map(|p| [p[0] - centre.x, p[1] - centre.y, p[2] - centre.z])
        .collect();
    let source = centred.as_slice();
    let shift = Isometry3::translation(centre.x, centre.y, centre.z);
    let mut pose = init * shift;
    let mut iterations = 0;
    let mut converged = true;
    let finest = config.min_correspondence_m.max(1e-6);
    let mut distance = config.max_correspondence_m.max(finest);
    // Every stage first converges on a quarter of the source (a fixed stride), then on all of
    // it: most steps are taken while the pose is still far, where the subset steers as well.
    let subset: Vec<[f64; 3]> = source.iter().step_by(SUBSET_STRIDE).copied().collect();
    let passes: [&[[f64; 3]]; 2] = if source.len() >= 4 * CHUNK {
        [&subset, source]
    } else {
        [source, &[]]
    };
    let mut pairs = [
        vec![NO_PAIR; passes[0].len()],
        vec![NO_PAIR; passes[1].len()],
    ];
    loop {
        let kernel = Kernel {
            loss: config.loss,
            scale_m: (config.kernel_fraction * distance).max(1e-9),
        };
        let mut stage_converged = false;
        for (points, pairs) in passes.iter().zip(pairs.iter_mut()) {
            if points.is_empty() {
                continue;
            }
            stage_converged = false;
            for _ in 0..config.max_iterations_per_stage {
                let eq = accumulate(points, pairs, target, &pose, distance, kernel);
                if eq.pairs < 6 {
                    break;
                }
                iterations += 1;
                let damping = 1e-9 * eq.hessian.trace().max(1e-12);
                let h = eq.hessian + Matrix6::identity() * damping;
                let Some(chol) = h.cholesky() else { break };
                let delta = -chol.solve(&eq.gradient);
                let rot = Vector3::new(delta[0], delta[1], delta[2]).norm();
                let trans = Vector3::new(delta[3], delta[4], delta[5]).norm();
                if !(rot.is_finite() && trans.is_finite()) {
                    break;
                }
                pose = apply_increment(
                    &pose,
                    &[delta[0], delta[1], delta[2], delta[3], delta[4], delta[5]],
                );
                if rot < config.converged_rotation_rad && trans < config.converged_translation_m {
                    stage_converged = true;
                    break;
                }
            }
        }
        converged &= stage_converged;
        if distance <= finest * (1.0 + 1e-9) {
            break;
        }
        let mut next = distance * 0.5;
        if config.adaptive_distance
            && let Some(spread) = robust_spread(source, target, &pose, distance)
        {
            next = next.min(config.adaptive_spreads * spread);
        }
        distance = next.max(finest);
    }
    let last = if passes[1].is_empty() { 0 } else { 1 };
    let eq = accumulate(
        source,
        &mut pairs[last],
        target,
        &pose,
        finest,
        Kernel {
            loss: config.loss,
            scale_m: config.kernel_fraction * finest,
        },
    );
    IcpResult {
        t_target_source: pose * shift.inverse(),
        iterations,
        converged,
        pairs: eq.pairs,
        overlap: eq.pairs as f64 / source.len().max(1) as f64,
        rmse_m: if eq.pairs > 0 {
            (eq.squared_residuals / eq.pairs as f64).sqrt()
        } else {
            f64::NAN
        },
    }
}

/// 1.4826 × the median absolute point-to-plane residual of the source points paired within
/// `max_distance_m` (a robust standard deviation), over a fixed stride of at most about 4000
/// points; `None` with fewer than 6 pairs.
fn robust_spread(
    source: &[[f64; 3]],
    target: &IcpTarget,
    pose: &Isometry3<f64>,
    max_distance_m: f64,
) -> Option<f64> {
    let step = (source.len() / 4000).max(1);
    let max_d2 = max_distance_m * max_distance_m;
    let mut r: Vec<f64> = source
        .iter()
        .step_by(step)
        .filter_map(|p| {
            let q = pose * Point3::from(*p);
            let (k, _) = target.pair(&[q.x, q.y, q.z], max_d2, NO_PAIR)?;
            Some(
                Vector3::from(target.normals[k])
                    .dot(&(q.coords - Vector3::from(target.points[k])))
                    .abs(),
            )
        })
        .collect();
    if r.len() < 6 {
        return None;
    }
    let mid = r.len() / 2;
    let (_, median, _) = r.select_nth_unstable_by(mid, f64::total_cmp);
    Some(1.4826 * *median)
}

/// Share of `source` whose nearest target point lies within `max_distance_m` and whose
/// point-to-plane residual is below `tight_m`: how well two scans agree under a pose, the
/// score that tells a right registration from a symmetric wrong one.
pub fn tight_share(
    source: &[[f64; 3]],
    target: &IcpTarget,
    t_target_source: &Isometry3<f64>,
    max_distance_m: f64,
    tight_m: f64,
) -> f64 {
    if source.is_empty() {
        return 0.0;
    }
    let max_d2 = max_distance_m * max_distance_m;
    let count: usize = source
        .par_iter()
        .filter(|p| {
            let q = t_target_source * Point3::from(**p);
            target
                .pair(&[q.x, q.y, q.z], max_d2, NO_PAIR)
                .is_some_and(|(k, _)| {
                    Vector3::from(target.normals[k])
                        .dot(&(q.coords - Vector3::from(target.points[k])))
                        .abs()
                        < tight_m
                })
        })
        .count();
    count as f64 / source.len() as f64
}

/// Applies a transform to every point.
pub fn transform_points(points: &[[f64; 3]], t: &Isometry3<f64>) -> Vec<[f64; 3]> {
    points
        .iter()
        .map(|p| {
            let q = t * Point3::from(*p);
            [q.x, q.y, q.z]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A room-like cloud: floor, two walls and a box, sampled on a grid with a little noise.
    fn room(noise_seed: u64) -> Vec<[f64; 3]> {
        let mut s = noise_seed;
        let mut noise = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.004
        };
        let mut pts = Vec::new();
        for i in 0..60 {
            for j in 0..60 {
                let (a, b) = (f64::from(i) * 0.2 - 6.0, f64::from(j) * 0.2 - 6.0);
                pts.push([a, b, noise()]);
                pts.push([a, 6.0 + noise(), b * 0.5 + 3.0]);
                pts.push([-6.0 + noise(), a, b * 0.5 + 3.0]);
            }
        }
        for i in 0..20 {
            for j in 0..20 {
                let (a, b) = (f64::from(i) * 0.1, f64::from(j) * 0.1);
                pts.push([1.0 + a, 1.0 + b, 2.0 + noise()]);
                pts.push([1.0 + a, 1.0 + noise(), b]);
                pts.push([1.0 + noise(), 1.0 + a, b]);
            }
        }
        pts
    }

    fn target_of(points: &[[f64; 3]]) -> IcpTarget {
        IcpTarget::new(
            points,
            &NormalParams {
                radius_m: 0.6,
                max_neighbours: 16,
                min_neighbours: 5,
            },
            &[0.0, 0.0, 1.5],
        )
    }

    #[test]
    fn serial_and_parallel_accumulation_are_identical() {
        let target = target_of(&room(1));
        let source = room(2);
        let pose = apply_increment(
            &Isometry3::identity(),
            &[0.01, -0.02, 0.03, 0.1, 0.05, -0.1],
        );
        let mut pairs = vec![NO_PAIR; source.len()];
        let k = Kernel::geman_mcclure(0.25);
        let a = accumulate_serial(&source, &mut pairs, &target, &pose, 0.5, k);
        let mut again = vec![NO_PAIR; source.len()];
        let b = accumulate_parallel(&source, &mut again, &target, &pose, 0.5, k);
        assert!(a.pairs > 1000);
        assert_eq!(a, b);
        assert_eq!(pairs, again);
        // Remembered pairs only bound the search: the same pose pairs the same way.
        let c = accumulate_parallel(&source, &mut again, &target, &pose, 0.5, k);
        assert_eq!(a, c);
        assert_eq!(a.hessian, a.hessian.transpose());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(12))]
        #[test]
        fn recovers_a_small_offset(wx in -0.05f64..0.05, wy in -0.05f64..0.05, wz in -0.1f64..0.1,
                                   tx in -0.4f64..0.4, ty in -0.4f64..0.4, tz in -0.2f64..0.2) {
            let truth = apply_increment(&Isometry3::identity(), &[wx, wy, wz, tx, ty, tz]);
            let target = target_of(&room(3));
            // The source is the room seen from another frame: p_source = truth⁻¹ p_target.
            let source = transform_points(&room(4), &truth.inverse());
            let serial = IcpConfig { parallel: false, min_correspondence_m: 0.05, ..IcpConfig::default() };
            let r = icp_point_to_plane(&source, &target, &Isometry3::identity(), &serial);
            let p = icp_point_to_plane(&source, &target, &Isometry3::identity(),
                                       &IcpConfig { parallel: true, ..serial.clone() });
            prop_assert_eq!(&r, &p);
            prop_assert!(r.t_target_source.rotation.angle_to(&truth.rotation) < 2e-4,
                         "rotation off by {}", r.t_target_source.rotation.angle_to(&truth.rotation));
            prop_assert!((r.t_target_source.translation.vector - truth.translation.vector).norm() < 2e-3);
            prop_assert!(r.overlap > 0.9 && r.rmse_m < 0.01);
        }
    }

    /// `points` with `share` of them replaced by what real scans carry: a person standing in
    /// the room (a dense column only this scan saw), mixed pixels (points strung between the
    /// box's edge and the wall behind it) and clutter spread through the room.
    fn corrupted(points: &[[f64; 3]], share: f64, seed: u64) -> Vec<[f64; 3]> {
        let mut rng = crate::estimate::rng::SplitMix64::new(seed);
        let mut out = points.to_vec();
        let count = (share * points.len() as f64) as usize;
        for k in 0..count {
            let slot = rng.below(out.len());
            let (u, v, w) = (rng.uniform(), rng.uniform(), rng.uniform());
            out[slot] = match k % 3 {
                // A person: a 0.4 m x 0.4 m x 1.8 m column at (-2, 3).
                0 => [-2.0 + 0.4 * u, 3.0 + 0.4 * v, 1.8 * w],
                // Mixed pixels: between the box's top edge and the wall at y = 6.
                1 => [1.0 + 2.0 * u, 1.0 + 5.0 * v, 2.0 + 0.2 * w],
                // Clutter anywhere in the room.
                _ => [12.0 * u - 6.0, 12.0 * v - 6.0, 4.0 * w],
            };
        }
        out
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(10))]
        /// Random rigid motions of the room are recovered with robust kernels when up to a
        /// third of the source is outliers (Geman–McClure and Cauchy), a tenth with Huber
        /// (convex: every outlier keeps a constant pull); the adaptive distance does not
        /// change that.
        #[test]
        fn robust_kernels_tolerate_outliers(wx in -0.05f64..0.05, wy in -0.05f64..0.05,
                                            wz in -0.15f64..0.15, tx in -0.4f64..0.4,
                                            ty in -0.4f64..0.4, tz in -0.2f64..0.2,
                                            share in 0.0f64..0.3, seed in 0u64..1000) {
            let truth = apply_increment(&Isometry3::identity(), &[wx, wy, wz, tx, ty, tz]);
            let target = target_of(&room(8));
            for (loss, share) in [
                (IcpLoss::GemanMcClure, share),
                (IcpLoss::Cauchy, share),
                (IcpLoss::Huber, share / 3.0),
            ] {
                for adaptive_distance in [false, true] {
                    let source = transform_points(&corrupted(&room(9), share, seed), &truth.inverse());
                    let config = IcpConfig {
                        loss,
                        adaptive_distance,
                        min_correspondence_m: 0.05,
                        ..IcpConfig::default()
                    };
                    let r = icp_point_to_plane(&source, &target, &Isometry3::identity(), &config);
                    let dr = r.t_target_source.rotation.angle_to(&truth.rotation);
                    let dt = (r.t_target_source.translation.vector - truth.translation.vector).norm();
                    prop_assert!(dr < 5e-4 && dt < 5e-3,
                                 "{:?} adaptive {}: {} rad, {} m", loss, adaptive_distance, dr, dt);
                }
            }
        }
    }

    #[test]
    fn the_default_kernel_is_geman_mcclure_as_before() {
        // Two-scan alignment must not change: the default weighs exactly as it always did.
        let (w, c) = IcpLoss::default().weight_cost(0.3, 0.5);
        let (s2, denom): (f64, f64) = (0.25, 0.25 + 0.09);
        assert_eq!(w, (s2 / denom).powi(2));
        assert_eq!(c, 0.5 * 0.09 * s2 / denom);
        assert!(!IcpConfig::default().adaptive_distance);
    }

    #[test]
    fn georeferenced_coordinates_do_not_spoil_the_fit() {
        // The room 400 km from the origin, as projected map coordinates put a site.
        let far = Isometry3::translation(636_000.0, 849_000.0, 430.0);
        let truth = apply_increment(&Isometry3::identity(), &[0.01, -0.02, 0.04, 0.3, -0.2, 0.1]);
        let target = target_of(&transform_points(&room(6), &far));
        // Both scans in map coordinates, the source off by `truth` about the site.
        let source = transform_points(&room(7), &(far * truth.inverse()));
        let r = icp_point_to_plane(
            &source,
            &target,
            &Isometry3::identity(),
            &IcpConfig::default(),
        );
        let found = far.inverse() * r.t_target_source * far;
        assert!(found.rotation.angle_to(&truth.rotation) < 2e-4);
        assert!((found.translation.vector - truth.translation.vector).norm() < 2e-3);
    }

    #[test]
    fn an_empty_source_keeps_the_guess() {
        let target = target_of(&room(5));
        let init = apply_increment(&Isometry3::identity(), &[0.0, 0.0, 0.1, 1.0, 0.0, 0.0]);
        let r = icp_point_to_plane(&[], &target, &init, &IcpConfig::default());
        assert_eq!(r.pairs, 0);
        assert_eq!(r.t_target_source, init);
    }
}
