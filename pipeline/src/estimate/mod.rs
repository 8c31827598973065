//! The estimator core every solver of the pipeline stands on, so that damping, robust weights,
//! stopping rules and random sampling are written once: one Levenberg–Marquardt driver over a
//! least-squares problem that owns its cost, linearisation, linear solve and update
//! ([`lm`]); the robust losses the solvers weigh residuals with ([`loss`]); one seeded
//! generator ([`rng`]); and a RANSAC over any minimal solver ([`ransac`]).
//!
//! Users: the calibration (Eq. 2), the per-frame pose solve (Algorithm 1), the global
//! refinement (Eq. 5), the baselines' fits and the visual odometry, the alignment's RANSAC.
//! Everything here is deterministic: no thread count or clock enters a result.

pub mod lm;
pub mod loss;
pub mod ransac;
pub mod rng;

pub use lm::{
    Damping, LeastSquares, Lm, LmSettings, Minimum, Normal, NormalEquations, Shrink, Step,
    StepTaken, Stop, minimise,
};
pub use loss::{Loss, cauchy, huber};
pub use ransac::{Consensus, Estimator, RansacSettings, Refit, Stream, ransac};
pub use rng::SplitMix64;
