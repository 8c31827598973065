//! Outcomes as values: a stage given valid input either solves or says why the data admits no
//! answer (too few tracks, no convergence, panoramas with nothing to match). That is not an
//! [`crate::Error`], which is for bad input, I/O, unsupported cases and bugs: it is a
//! [`Verdict`] the caller reads, reports and maps to its own outcome (a job's failure code, an
//! exit code), with the reason as a named value rather than a sentence to parse.

use serde::{Deserialize, Serialize};

/// The stages that can end without a solution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// The extrinsic from a static capture (Eq. 2).
    Calibrate,
    /// KLT over the panoramas.
    Track,
    /// Algorithm 1 and the refinement (Eq. 4, 5).
    Motion,
    /// One of the fitted baselines.
    Baseline,
    /// Registration of scans with each other.
    Align,
}

impl Stage {
    /// The snake_case name, as serialised.
    pub fn as_str(self) -> &'static str {
        match self {
            Stage::Calibrate => "calibrate",
            Stage::Track => "track",
            Stage::Motion => "motion",
            Stage::Baseline => "baseline",
            Stage::Align => "align",
        }
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why a stage found no solution; stable names (snake_case on the wire) that callers match on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoSolutionReason {
    /// The scan's laser intensity is the same everywhere: the reflectance panorama has no
    /// texture to match.
    ConstantIntensity,
    /// The camera image is black or uniform: nothing to match against.
    UniformPanorama,
    /// The reflectance panorama covers too few pixels: too few laser returns.
    TooFewLaserReturns,
    /// The laser's and the camera's panoramas correlate under no turn.
    PanoramasDoNotOverlap,
    /// Too few cross-modal matches agree on one rotation.
    TooFewMatches,
    /// The dense refinement aligned too few patches: the images disagree under the estimate.
    ImagesDisagree,
    /// The normal equations are singular or the uncertainty beyond its limit.
    IllConditioned,
    /// The solution contradicts the prior (the sensors too far apart).
    ImplausibleSolution,
    /// No feature could be tracked, or consecutive frames share too few.
    TooFewTracks,
    /// Too few 2D-3D pairs or bearing constraints for the unknowns.
    TooFewCorrespondences,
    /// Too few frames could be solved by the sequential step.
    TooFewSolvedFrames,
    /// The fit's cost or estimate stopped being finite.
    DidNotConverge,
    /// No relative pose between frames (essential matrix or translation direction).
    NoRelativePose,
    /// No triangulated feature ties the images' scale to the scan.
    NoScale,
    /// Some scans overlap none of the others: no registration places them.
    ScansDoNotOverlap,
}

impl NoSolutionReason {
    /// The snake_case name, as serialised (a job's `reason`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::ConstantIntensity => "constant_intensity",
            Self::UniformPanorama => "uniform_panorama",
            Self::TooFewLaserReturns => "too_few_laser_returns",
            Self::PanoramasDoNotOverlap => "panoramas_do_not_overlap",
            Self::TooFewMatches => "too_few_matches",
            Self::ImagesDisagree => "images_disagree",
            Self::IllConditioned => "ill_conditioned",
            Self::ImplausibleSolution => "implausible_solution",
            Self::TooFewTracks => "too_few_tracks",
            Self::TooFewCorrespondences => "too_few_correspondences",
            Self::TooFewSolvedFrames => "too_few_solved_frames",
            Self::DidNotConverge => "did_not_converge",
            Self::NoRelativePose => "no_relative_pose",
            Self::NoScale => "no_scale",
            Self::ScansDoNotOverlap => "scans_do_not_overlap",
        }
    }

    /// The reason in plain words, for a person reading a report.
    pub fn explain(self) -> &'static str {
        match self {
            Self::ConstantIntensity => {
                "the scan's laser intensity is the same everywhere, so there is no picture to \
                 match against the camera's"
            }
            Self::UniformPanorama => {
                "the camera image is black or one flat colour, so there is nothing to match the \
                 laser's picture against"
            }
            Self::TooFewLaserReturns => {
                "the scan has too few laser returns to draw a picture of the scene"
            }
            Self::PanoramasDoNotOverlap => {
                "the laser's and the camera's pictures do not show the same scene under any turn"
            }
            Self::TooFewMatches => {
                "too few points could be matched between the laser's and the camera's pictures"
            }
            Self::ImagesDisagree => {
                "the laser's and the camera's pictures do not agree closely enough to refine the \
                 calibration"
            }
            Self::IllConditioned => {
                "the matches leave the answer too uncertain (they do not pin every direction down)"
            }
            Self::ImplausibleSolution => {
                "the only answer found contradicts what is known of the rig (the sensors would \
                 be too far apart)"
            }
            Self::TooFewTracks => {
                "too few image features could be followed from frame to frame (too little \
                 texture, or frames too far apart)"
            }
            Self::TooFewCorrespondences => {
                "too few tracked image features lie on measured scan points"
            }
            Self::TooFewSolvedFrames => "the rig's pose could be found for too few of the frames",
            Self::DidNotConverge => "the estimate did not settle on a finite answer",
            Self::NoRelativePose => "the motion between two frames could not be found",
            Self::NoScale => "no image feature ties the images' scale to the scan",
            Self::ScansDoNotOverlap => {
                "some scans share no part of the scene with the others, so nothing places them"
            }
        }
    }
}

impl std::fmt::Display for NoSolutionReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A stage's statement that its data admits no answer: which stage, the named reason, the
/// numbers behind it (`detail`, for people) and, where the stage had gathered them, its
/// diagnostics up to the stop (`diagnostics`, for reports and programs).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[error("{stage}: no solution ({reason}): {detail}")]
pub struct NoSolution {
    pub stage: Stage,
    pub reason: NoSolutionReason,
    pub detail: String,
    /// The stage's diagnostics as far as it got (its own diagnostics type, as JSON).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diagnostics: Option<serde_json::Value>,
}

impl NoSolution {
    pub fn new(stage: Stage, reason: NoSolutionReason, detail: impl Into<String>) -> Self {
        NoSolution {
            stage,
            reason,
            detail: detail.into(),
            diagnostics: None,
        }
    }

    /// The same verdict carrying the diagnostics gathered before the stop.
    pub fn with_diagnostics(self, diagnostics: &impl Serialize) -> Self {
        NoSolution {
            diagnostics: serde_json::to_value(diagnostics).ok(),
            ..self
        }
    }

    /// One paragraph in plain words for a report.
    pub fn explain(&self) -> String {
        format!(
            "The {} step found no solution: {}. ({})",
            self.stage,
            self.reason.explain(),
            self.detail
        )
    }
}

/// What a stage that ran on valid input gives: its answer, or why there is none.
#[must_use]
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict<T> {
    Solved(T),
    NoSolution(NoSolution),
}

impl<T> Verdict<T> {
    /// Whether the stage solved.
    pub fn is_solved(&self) -> bool {
        matches!(self, Verdict::Solved(_))
    }

    /// The answer, if any.
    pub fn solved(self) -> Option<T> {
        match self {
            Verdict::Solved(t) => Some(t),
            Verdict::NoSolution(_) => None,
        }
    }

    /// Why there is no answer, if there is none.
    pub fn no_solution(&self) -> Option<&NoSolution> {
        match self {
            Verdict::Solved(_) => None,
            Verdict::NoSolution(n) => Some(n),
        }
    }

    /// As a `Result`, for callers to whom no solution ends the run (`?` into their error).
    pub fn into_result(self) -> Result<T, NoSolution> {
        match self {
            Verdict::Solved(t) => Ok(t),
            Verdict::NoSolution(n) => Err(n),
        }
    }

    /// Borrows the answer.
    pub fn as_ref(&self) -> Verdict<&T> {
        match self {
            Verdict::Solved(t) => Verdict::Solved(t),
            Verdict::NoSolution(n) => Verdict::NoSolution(n.clone()),
        }
    }

    /// The answer; panics with the reason when there is none (for tests and examples, where
    /// no solution is a failure).
    #[track_caller]
    pub fn expect_solved(self, what: &str) -> T {
        match self {
            Verdict::Solved(t) => t,
            Verdict::NoSolution(n) => panic!("{what}: {n}"),
        }
    }

    /// Maps the answer, keeping the reason.
    pub fn map<U>(self, f: impl FnOnce(T) -> U) -> Verdict<U> {
        match self {
            Verdict::Solved(t) => Verdict::Solved(f(t)),
            Verdict::NoSolution(n) => Verdict::NoSolution(n),
        }
    }

    /// A no solution carrying `diagnostics` (the caller's, gathered before the stop) when it
    /// carries none of its own; an answer unchanged.
    pub fn or_diagnostics(self, diagnostics: &impl Serialize) -> Self {
        match self {
            Verdict::NoSolution(n) if n.diagnostics.is_none() => {
                Verdict::NoSolution(n.with_diagnostics(diagnostics))
            }
            v => v,
        }
    }
}

impl<T> From<NoSolution> for Verdict<T> {
    fn from(n: NoSolution) -> Self {
        Verdict::NoSolution(n)
    }
}

impl<T> From<Result<T, NoSolution>> for Verdict<T> {
    fn from(r: Result<T, NoSolution>) -> Self {
        match r {
            Ok(t) => Verdict::Solved(t),
            Err(n) => Verdict::NoSolution(n),
        }
    }
}

/// The answer of a `Verdict`, or an early `return Ok(Verdict::NoSolution(..))` from the
/// enclosing function (which returns `Result<Verdict<_>>`): `?` for verdicts. A trailing
/// `diagnostics = expr` attaches what the caller had gathered to a verdict without its own.
macro_rules! solved {
    ($verdict:expr, diagnostics = $diagnostics:expr) => {
        match $verdict.or_diagnostics($diagnostics) {
            $crate::verdict::Verdict::Solved(v) => v,
            $crate::verdict::Verdict::NoSolution(n) => {
                return Ok($crate::verdict::Verdict::NoSolution(n));
            }
        }
    };
    ($verdict:expr) => {
        match $verdict {
            $crate::verdict::Verdict::Solved(v) => v,
            $crate::verdict::Verdict::NoSolution(n) => {
                return Ok($crate::verdict::Verdict::NoSolution(n));
            }
        }
    };
}
pub(crate) use solved;

/// Ends the enclosing function (returning `Result<Verdict<_>>`) with no solution; a leading
/// `diagnostics = expr;` attaches what the stage had gathered.
macro_rules! no_solution {
    (diagnostics = $diagnostics:expr; $stage:ident, $reason:ident, $($detail:tt)+) => {
        return Ok($crate::verdict::Verdict::NoSolution(
            $crate::verdict::NoSolution::new(
                $crate::verdict::Stage::$stage,
                $crate::verdict::NoSolutionReason::$reason,
                ::std::fmt::format(::std::format_args!($($detail)+)),
            )
            .with_diagnostics($diagnostics),
        ))
    };
    ($stage:ident, $reason:ident, $($detail:tt)+) => {
        return Ok($crate::verdict::Verdict::NoSolution($crate::verdict::NoSolution::new(
            $crate::verdict::Stage::$stage,
            $crate::verdict::NoSolutionReason::$reason,
            ::std::fmt::format(::std::format_args!($($detail)+)),
        )))
    };
}
pub(crate) use no_solution;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reasons_serialise_as_their_names() {
        for r in [
            NoSolutionReason::TooFewSolvedFrames,
            NoSolutionReason::UniformPanorama,
            NoSolutionReason::ScansDoNotOverlap,
            NoSolutionReason::ConstantIntensity,
        ] {
            assert_eq!(
                serde_json::to_value(r).unwrap(),
                serde_json::Value::String(r.as_str().into())
            );
        }
        let n = NoSolution::new(
            Stage::Motion,
            NoSolutionReason::TooFewSolvedFrames,
            "2 of 80",
        );
        let v = serde_json::to_value(&n).unwrap();
        assert_eq!(v["stage"], "motion");
        assert_eq!(v["reason"], "too_few_solved_frames");
        assert_eq!(
            n.to_string(),
            "motion: no solution (too_few_solved_frames): 2 of 80"
        );
        assert!(n.explain().contains("too few of the frames"));
    }

    fn halves(x: i32) -> crate::Result<Verdict<i32>> {
        if x % 2 != 0 {
            no_solution!(Motion, DidNotConverge, "{x} is odd");
        }
        Ok(Verdict::Solved(x / 2))
    }

    fn quarters(x: i32) -> crate::Result<Verdict<i32>> {
        let h = solved!(halves(x)?);
        let q = solved!(halves(h)?);
        Ok(Verdict::Solved(q))
    }

    #[test]
    fn solved_passes_answers_on_and_returns_early_without_one() {
        assert_eq!(quarters(8).unwrap(), Verdict::Solved(2));
        let v = quarters(6).unwrap();
        assert_eq!(v.no_solution().unwrap().detail, "3 is odd");
        assert_eq!(
            v.into_result().unwrap_err().reason,
            NoSolutionReason::DidNotConverge
        );
    }
}
