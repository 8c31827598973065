//! The survey preset: five captures of the temple that the multiway tests (the pipeline's and
//! the worker's `survey` job) and bench/multiway/run.sh align — three balloon captures and two
//! static ground scans, up to 29 m apart, headings spread over 360°, the last overlapping the
//! first little — so that every test of the survey simulates the same one.

use crate::{MotionKind, Scale, ScanGrid, SceneKind, SimConfig};
use std::path::{Path, PathBuf};

/// One capture of the survey.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurveyCapture {
    /// Its folder's name (and the name reports give its scan).
    pub name: &'static str,
    pub motion: MotionKind,
    /// Mean camera position in S, metres.
    pub origin_s: [f64; 3],
    pub heading_deg: f64,
    pub seed: u64,
}

/// The survey, first capture first (bench/multiway/run.sh holds the same table).
pub const TEMPLE_SURVEY: [SurveyCapture; 5] = {
    const fn capture(
        name: &'static str,
        motion: MotionKind,
        origin_s: [f64; 3],
        heading_deg: f64,
        seed: u64,
    ) -> SurveyCapture {
        SurveyCapture {
            name,
            motion,
            origin_s,
            heading_deg,
            seed,
        }
    }
    [
        capture("a0", MotionKind::Balloon, [-36.0, -16.0, 17.0], 0.0, 31),
        capture("g1", MotionKind::Static, [-30.0, -6.0, 1.6], 72.0, 32),
        capture("a2", MotionKind::Balloon, [-24.0, -14.0, 17.0], 144.0, 33),
        capture("g3", MotionKind::Static, [-18.0, -24.0, 1.6], 216.0, 34),
        capture("a4", MotionKind::Balloon, [-8.0, -10.0, 17.0], 288.0, 35),
    ]
};

/// The scan grid of every capture over tiny's 5 s: 0.42° × 0.60° (tiny's is 1.25° × 1.5°,
/// small's 0.31° × 0.45°). Tiny's own clouds (about 0.5 m point spacing at 20 m) bound a pair
/// to about 1.5 cm and 0.05°; small's grid halves the error at twice the CPU; half this
/// density registers g3 onto a0 half a turn off (bench/RESULTS.md, "Session 14: the survey
/// through the API").
pub const SURVEY_SCAN_GRID: ScanGrid = ScanGrid {
    points_per_profile: 768,
    profiles: 300,
};

impl SurveyCapture {
    /// Its simulation: `tiny` at [`SURVEY_SCAN_GRID`], the extrinsic given, two frames (an
    /// alignment reads none; W needs the first).
    pub fn config(&self) -> SimConfig {
        SimConfig {
            origin_s: Some(self.origin_s),
            heading_deg: self.heading_deg,
            give_extrinsic: true,
            max_frames: Some(2),
            scan_grid: Some(SURVEY_SCAN_GRID),
            ..SimConfig::new(SceneKind::Temple, self.motion, Scale::Tiny, self.seed)
        }
    }
}

/// Simulates every capture of [`TEMPLE_SURVEY`] into `root/<name>`, side by side; answers the
/// folders in the survey's order.
pub fn simulate_survey(root: &Path) -> crate::Result<Vec<PathBuf>> {
    let dirs: Vec<PathBuf> = TEMPLE_SURVEY.iter().map(|c| root.join(c.name)).collect();
    std::thread::scope(|scope| {
        let runs: Vec<_> = TEMPLE_SURVEY
            .iter()
            .zip(&dirs)
            .map(|(capture, dir)| {
                scope.spawn(move || crate::simulate(&capture.config(), dir, &|_| {}))
            })
            .collect();
        runs.into_iter()
            .map(|run| {
                run.join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
            })
            .collect::<crate::Result<Vec<_>>>()
    })?;
    Ok(dirs)
}
