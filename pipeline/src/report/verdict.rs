//! The report of a run that ended without a solution: the verdict in plain words, with its
//! stage, named reason and numbers, so that a person reads why there is no result rather than
//! finding none.

use super::html::{ReportSection, write_report_html};
use crate::error::Result;
use crate::verdict::NoSolution;
use std::path::{Path, PathBuf};

/// The report section stating a [`NoSolution`]: the explanation as its text, the stage,
/// reason and detail as its table.
pub fn no_solution_section(no_solution: &NoSolution) -> ReportSection {
    ReportSection {
        title: "No solution".into(),
        text: Some(no_solution.explain()),
        images: Vec::new(),
        table: Some(serde_json::json!({
            "stage": no_solution.stage,
            "reason": no_solution.reason,
            "detail": no_solution.detail,
        })),
    }
}

/// The section of what the stage had measured before it stopped, when the verdict carries it.
pub fn measured_before_the_stop_section(no_solution: &NoSolution) -> Option<ReportSection> {
    Some(ReportSection {
        title: "Measured before the stop".into(),
        text: Some(format!(
            "The {} step's diagnostics as far as it got.",
            no_solution.stage
        )),
        images: Vec::new(),
        table: Some(no_solution.diagnostics.clone()?),
    })
}

/// Writes `out_dir/report.html` for a run (titled `title`) that found no solution, with
/// `sections` after the verdict (what the run knew before it stopped). Returns its path.
pub fn write_no_solution_report(
    out_dir: &Path,
    title: &str,
    no_solution: &NoSolution,
    sections: &[ReportSection],
) -> Result<PathBuf> {
    let mut all = vec![no_solution_section(no_solution)];
    all.extend(measured_before_the_stop_section(no_solution));
    all.extend_from_slice(sections);
    write_report_html(out_dir, title, &all)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::verdict::{NoSolutionReason, Stage};

    #[test]
    fn the_page_states_the_verdict_in_plain_words() {
        let dir = tempfile::tempdir().unwrap();
        let n = NoSolution::new(
            Stage::Calibrate,
            NoSolutionReason::UniformPanorama,
            "the camera image is black",
        );
        let path = write_no_solution_report(dir.path(), "flyscan rectification", &n, &[]).unwrap();
        let page = std::fs::read_to_string(path).unwrap();
        assert!(page.contains("<h2>No solution</h2>"), "{page}");
        assert!(
            page.contains("The calibrate step found no solution"),
            "{page}"
        );
        assert!(page.contains("black or one flat colour"), "{page}");
        assert!(page.contains("uniform_panorama"), "{page}");
    }
}
