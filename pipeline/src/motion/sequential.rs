//! Algorithm 1 of the paper: start from the frame with the most 2D-3D pairs, then repeatedly
//! add the unsolved frame that shares the most constraints with the solved ones, solving its
//! pose alone by robust LM on Eq. 5 — its observations of pairs placed by solved frames, and its
//! own pairs seen by solved frames.
//!
//! A pair's pose is interpolated between the two frames around its time; while one of them is
//! unsolved, the nearer solved one stands in (the refinement then uses exact times).

use super::solver::{LmOptions, solve_pose};
use super::{
    Anchor, FrameDiagnostics, MotionConfig, Obs, PlacedPoint, Problem, Viewer, placed_residual,
};
use crate::error::Result;
use crate::geometry::interpolate_pose;
use crate::progress::{Flow, check};
use nalgebra::{Isometry3, Matrix2x6, Vector2};

/// Poses per frame slot (`None`: not solved), in the start frame's coordinates.
pub(crate) struct SequentialResult {
    pub poses: Vec<Option<Isometry3<f64>>>,
    pub frames: Vec<FrameDiagnostics>,
    pub start: usize,
}

/// How a pair's pose is formed from frame poses: up to two slots with weights summing to 1.
fn resolve(a: &Anchor, solved: &[bool], n: usize) -> Option<[(usize, f64); 2]> {
    let known = |s: u32| solved[s as usize] || s as usize == n;
    let (lo, hi) = (a.lo as usize, a.hi as usize);
    match (known(a.lo), known(a.hi)) {
        (true, true) => Some([(lo, 1.0 - a.s), (hi, a.s)]),
        (true, false) if a.s < 0.5 => Some([(lo, 1.0), (lo, 0.0)]),
        (false, true) if a.s >= 0.5 => Some([(hi, 1.0), (hi, 0.0)]),
        _ => None,
    }
}

/// One residual of frame `n`'s solve, with what of it stays fixed while `n`'s pose moves
/// (computed once per frame rather than at every evaluation of the solve).
struct Term<'a> {
    anchor: &'a Anchor,
    obs: &'a Obs,
    terms: [(usize, f64); 2],
    /// The observation's drift weight ([`Problem::scale`]).
    scale: f64,
    /// The observing frame's pose, when that frame is not `n`.
    viewer: Option<Viewer>,
    /// The pair's point in W, when its pose does not involve `n`.
    placed: Option<PlacedPoint>,
}

impl<'a> Term<'a> {
    fn new(
        problem: &Problem,
        anchor: &'a Anchor,
        obs: &'a Obs,
        terms: [(usize, f64); 2],
        poses: &[Option<Isometry3<f64>>],
        n: usize,
    ) -> Term<'a> {
        let viewer = match poses[obs.slot as usize] {
            Some(p) if obs.slot as usize != n => Some(Viewer::at(&p)),
            _ => None,
        };
        let [(a, _), (b, wb)] = terms;
        let moves = a == n || (wb != 0.0 && b == n);
        let placed = (!moves).then(|| {
            let fixed = pose_of(&terms, poses, n, &Isometry3::identity());
            PlacedPoint::of(&fixed, &anchor.point)
        });
        Term {
            anchor,
            obs,
            terms,
            scale: problem.scale(anchor, obs),
            viewer,
            placed,
        }
    }
}

fn pose_of(
    terms: &[(usize, f64); 2],
    poses: &[Option<Isometry3<f64>>],
    n: usize,
    current: &Isometry3<f64>,
) -> Isometry3<f64> {
    let get = |s: usize| {
        if s == n {
            *current
        } else {
            poses[s].unwrap_or(*current)
        }
    };
    let (a, wa) = terms[0];
    let (b, wb) = terms[1];
    if wb == 0.0 {
        get(a)
    } else {
        interpolate_pose(&get(a), &get(b), wb / (wa + wb))
    }
}

/// Runs Algorithm 1; checks `progress`'s answer after every frame it adds.
pub(crate) fn run(
    problem: &Problem,
    config: &MotionConfig,
    progress: &dyn Fn(f64) -> Flow,
) -> Result<SequentialResult> {
    let n_frames = problem.times.len();
    let mut pairs_per_frame = vec![0u32; n_frames];
    let mut anchors_at: Vec<Vec<u32>> = vec![Vec::new(); n_frames];
    for (i, a) in problem.anchors.iter().enumerate() {
        pairs_per_frame[a.nearest() as usize] += 1;
        anchors_at[a.lo as usize].push(i as u32);
        if a.hi != a.lo {
            anchors_at[a.hi as usize].push(i as u32);
        }
    }
    // Tracks observed per frame slot: (track, index of the observation).
    let mut tracks_at: Vec<Vec<(u32, u32)>> = vec![Vec::new(); n_frames];
    for (k, obs) in problem.tracks.iter().enumerate() {
        for (j, o) in obs.iter().enumerate() {
            tracks_at[o.slot as usize].push((k as u32, j as u32));
        }
    }
    let mut frames: Vec<FrameDiagnostics> = (0..n_frames)
        .map(|i| FrameDiagnostics {
            index: i as u32,
            time_s: problem.times[i],
            pairs: pairs_per_frame[i],
            ..Default::default()
        })
        .collect();
    let start = (0..n_frames)
        .max_by_key(|&i| (pairs_per_frame[i], std::cmp::Reverse(i)))
        .unwrap_or(0);
    let mut poses: Vec<Option<Isometry3<f64>>> = vec![None; n_frames];
    let mut solved = vec![false; n_frames];
    let mut closed = vec![false; n_frames];
    let mut shared = vec![0u32; n_frames];
    let options = LmOptions {
        max_iterations: config.max_iterations,
        huber_rad: config.huber_px * problem.rad_per_px,
        step_tolerance: 1e-10,
    };
    let outlier_rad = config.outlier_px * problem.rad_per_px;
    let max_obs = config.max_observations_per_pair;

    let add = |s: usize,
               pose: Isometry3<f64>,
               poses: &mut Vec<Option<Isometry3<f64>>>,
               solved: &mut Vec<bool>,
               closed: &mut Vec<bool>,
               shared: &mut Vec<u32>| {
        poses[s] = Some(pose);
        solved[s] = true;
        closed[s] = true;
        // Algorithm 1's count: constraints each unsolved frame now shares with solved ones.
        for &ai in &anchors_at[s] {
            let a = &problem.anchors[ai as usize];
            for (_, o) in problem.observations_of(a, max_obs) {
                if !solved[o.slot as usize] {
                    shared[o.slot as usize] += 1;
                }
            }
        }
        for &(k, _) in &tracks_at[s] {
            for &ai in &problem.anchors_of_track[k as usize] {
                let f = problem.anchors[ai as usize].nearest() as usize;
                if !solved[f] {
                    shared[f] += 1;
                }
            }
        }
    };
    add(
        start,
        Isometry3::identity(),
        &mut poses,
        &mut solved,
        &mut closed,
        &mut shared,
    );
    frames[start].order = Some(0);
    let mut order = 1u32;
    while let Some(n) = (0..n_frames)
        .filter(|&i| !closed[i])
        .max_by_key(|&i| (shared[i], std::cmp::Reverse(i)))
    {
        frames[n].shared_features = shared[n];
        if (shared[n] as usize) < config.min_residuals_per_frame {
            // No unsolved frame shares enough: the rest cannot be solved.
            for i in (0..n_frames).filter(|&i| !closed[i]) {
                frames[i].shared_features = shared[i];
                frames[i].failure = Some(format!(
                    "shares {} constraints with solved frames (needs {})",
                    shared[i], config.min_residuals_per_frame
                ));
            }
            break;
        }
        closed[n] = true;
        // Eq. 5's terms for frame n.
        let mut terms: Vec<Term> = Vec::new();
        for &(k, j) in &tracks_at[n] {
            let o = &problem.tracks[k as usize][j as usize];
            for &ai in &problem.anchors_of_track[k as usize] {
                let a = &problem.anchors[ai as usize];
                if let Some(t) = resolve(a, &solved, n) {
                    terms.push(Term::new(problem, a, o, t, &poses, n));
                }
            }
        }
        for &ai in &anchors_at[n] {
            let a = &problem.anchors[ai as usize];
            let Some(t) = resolve(a, &solved, n) else {
                continue;
            };
            if t.iter().all(|&(s, w)| s != n || w == 0.0) {
                continue;
            }
            for (_, o) in problem.observations_of(a, max_obs) {
                if o.slot as usize != n && solved[o.slot as usize] {
                    terms.push(Term::new(problem, a, o, t, &poses, n));
                }
            }
        }
        // Initial guess: the nearest solved frames (interpolated or extrapolated by one step).
        let init = initial_guess(&poses, &problem.times, n);
        let eval = |terms: &[Term],
                    pose: &Isometry3<f64>,
                    jacobians: bool,
                    sink: &mut dyn FnMut(&Vector2<f64>, &Matrix2x6<f64>)| {
            let viewer_n = Viewer::at(pose);
            for t in terms {
                let placed = t.placed.unwrap_or_else(|| {
                    PlacedPoint::of(&pose_of(&t.terms, &poses, n, pose), &t.anchor.point)
                });
                let viewer = t.viewer.as_ref().unwrap_or(&viewer_n);
                let Some((r, js)) = placed_residual(viewer, &placed, t.obs, jacobians) else {
                    continue;
                };
                let w = t.scale;
                let r = w * r;
                let mut j = Matrix2x6::zeros();
                if let Some((jo, ja)) = js {
                    if t.obs.slot as usize == n {
                        j += jo;
                    }
                    for &(s, w) in &t.terms {
                        if s == n {
                            j += w * ja;
                        }
                    }
                }
                sink(&r, &(w * j));
            }
        };
        let rms = |terms: &[Term], pose: &Isometry3<f64>| {
            let (mut sum, mut count) = (0.0, 0usize);
            eval(terms, pose, false, &mut |r, _| {
                sum += r.norm_squared();
                count += 1;
            });
            (
                (sum / count.max(1) as f64).sqrt() / problem.rad_per_px,
                count,
            )
        };
        frames[n].rms_before_px = rms(&terms, &init).0;
        let mut result = None;
        if terms.len() >= config.min_residuals_per_frame {
            result = solve_pose(&init, &options, terms.len(), &|p, j, r, s| {
                eval(&terms[r], p, j, s)
            });
            // Drop the outliers of the first solve and solve again.
            if let Some((pose, _)) = result {
                let keep: Vec<bool> = terms
                    .iter()
                    .map(|t| {
                        let mut ok = false;
                        eval(std::slice::from_ref(t), &pose, false, &mut |r, _| {
                            ok = r.norm() < outlier_rad
                        });
                        ok
                    })
                    .collect();
                let mut it = keep.iter();
                terms.retain(|_| *it.next().unwrap_or(&false));
                if terms.len() >= config.min_residuals_per_frame {
                    result = solve_pose(&pose, &options, terms.len(), &|p, j, r, s| {
                        eval(&terms[r], p, j, s)
                    })
                    .map(|(p, mut r)| {
                        r.iterations += result.map_or(0, |x| x.1.iterations);
                        (p, r)
                    });
                } else {
                    result = None;
                }
            }
        }
        match result {
            Some((pose, report)) if pose.translation.vector.iter().all(|c| c.is_finite()) => {
                let (after, count) = rms(&terms, &pose);
                frames[n].rms_after_px = after;
                frames[n].residuals = count as u32;
                frames[n].iterations = report.iterations as u32;
                frames[n].converged = report.converged;
                frames[n].order = Some(order);
                order += 1;
                add(n, pose, &mut poses, &mut solved, &mut closed, &mut shared);
            }
            _ => {
                frames[n].residuals = terms.len() as u32;
                frames[n].failure = Some(format!(
                    "{} usable residuals after outlier removal (needs {})",
                    terms.len(),
                    config.min_residuals_per_frame
                ));
            }
        }
        check(progress(order as f64 / n_frames as f64))?;
    }
    Ok(SequentialResult {
        poses,
        frames,
        start,
    })
}

/// The pose of the nearest solved frame; between two solved neighbours, their interpolation;
/// next to two solved frames on one side, a constant-velocity step.
fn initial_guess(poses: &[Option<Isometry3<f64>>], times: &[f64], n: usize) -> Isometry3<f64> {
    let before = (0..n).rev().find(|&i| poses[i].is_some());
    let after = (n + 1..poses.len()).find(|&i| poses[i].is_some());
    let get = |i: usize| poses[i].unwrap_or_else(Isometry3::identity);
    match (before, after) {
        (Some(b), Some(a)) if a - b <= 8 => interpolate_pose(
            &get(b),
            &get(a),
            (times[n] - times[b]) / (times[a] - times[b]),
        ),
        (Some(b), a) if a.is_none_or(|a| a - n > n - b) => {
            if b >= 1 && poses[b - 1].is_some() && n - b == 1 {
                let (p0, p1) = (get(b - 1), get(b));
                p1 * (p0.inverse() * p1)
            } else {
                get(b)
            }
        }
        (_, Some(a)) => {
            if a + 1 < poses.len() && poses[a + 1].is_some() && a - n == 1 {
                let (p0, p1) = (get(a + 1), get(a));
                p1 * (p0.inverse() * p1)
            } else {
                get(a)
            }
        }
        (Some(b), None) => get(b),
        (None, None) => Isometry3::identity(),
    }
}
