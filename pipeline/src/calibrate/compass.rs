//! The compass (pattern) search of the dense cross-modal alignments: one step along each of
//! the extrinsic's six parameters, both ways, kept where the cost falls; the step halves when
//! none does. Derivative-free and deterministic, so costs built from histograms or renderings
//! (whose derivatives are steps) are searched as they are. Written by hand: it is a dozen
//! lines, and no optimisation crate here takes an SE(3) increment.

use crate::geometry::apply_increment;
use nalgebra::{Isometry3, Matrix3, Vector3};

/// The search's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct CompassSearch {
    pub best: Isometry3<f64>,
    /// Cost at `best`; None when no pose could be judged.
    pub cost: Option<f64>,
    pub evaluations: usize,
}

/// Minimises `cost` from `start` with steps of two `pixel_rad` in rotation (and the
/// translation that moves a point at `range_m` as far), halving to a quarter pixel, at most
/// `max_moves` accepted moves. A translation step `v` turns by `steering · v` with it (zero:
/// the plain axes), so that a step can follow a valley where shift and turn trade off. A cost
/// of None means the pose cannot be judged.
pub fn compass_search(
    start: &Isometry3<f64>,
    pixel_rad: f64,
    range_m: f64,
    steering: &Matrix3<f64>,
    max_moves: usize,
    cost: &mut dyn FnMut(&Isometry3<f64>) -> Option<f64>,
) -> CompassSearch {
    let mut best = *start;
    let mut evaluations = 1;
    let Some(mut best_cost) = cost(start) else {
        return CompassSearch {
            best,
            cost: None,
            evaluations,
        };
    };
    let mut step = 2.0 * pixel_rad;
    let mut moves = 0;
    while step >= 0.25 * pixel_rad && moves < max_moves {
        let mut improved = false;
        for axis in 0..6 {
            for sign in [1.0, -1.0] {
                let mut delta = [0.0; 6];
                if axis < 3 {
                    delta[axis] = sign * step;
                } else {
                    let mut shift = Vector3::zeros();
                    shift[axis - 3] = sign * step * range_m;
                    let turn = steering * shift;
                    delta = [turn.x, turn.y, turn.z, shift.x, shift.y, shift.z];
                }
                let candidate = apply_increment(&best, &delta);
                evaluations += 1;
                if let Some(c) = cost(&candidate)
                    && c < best_cost
                {
                    best_cost = c;
                    best = candidate;
                    improved = true;
                    moves += 1;
                }
            }
        }
        if !improved {
            step *= 0.5;
        }
    }
    CompassSearch {
        best,
        cost: Some(best_cost),
        evaluations,
    }
}
