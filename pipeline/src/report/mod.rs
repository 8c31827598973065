//! Report pictures and the report page (DESIGN §3 outputs: report.html with *.png/svg):
//! raw vs rectified views, the trajectory over time, per-frame pairs and residuals, and error
//! histograms of the method and the baselines on the same axes (the paper's Fig. 8).
//!
//! Functions take plain data and know nothing of stages, so the CLI, the worker and the
//! benchmarks draw the same pictures. Every picture is written twice, as PNG and SVG.
//!
//! Text needs a TrueType font, found on the machine at first use ([`font_available`]); on a
//! machine without one the pictures are drawn without text rather than not at all.

pub mod html;
pub mod plots;
pub mod verdict;

pub use html::{ReportSection, write_report_html, write_report_page};
pub use plots::{
    Figure, TrajectorySeries, plot_error_histograms, plot_per_frame, plot_top_and_side_views,
    plot_trajectory,
};
pub use verdict::{no_solution_section, write_no_solution_report};

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The family name fonts are registered under.
pub(crate) const FONT_FAMILY: &str = "sans-serif";

/// Environment variable naming a TTF file to use for text, before the usual places.
pub const FONT_ENV: &str = "FLYSCAN_FONT";

/// Places a sans-serif TTF usually lives (Debian/Ubuntu, Fedora, Arch, macOS).
const FONT_CANDIDATES: [&str; 7] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
];

/// Whether a font is registered for text; looks for one (and registers it) on the first call.
/// The font's bytes are kept for the life of the process, as plotters requires.
pub fn font_available() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        let from_env = std::env::var_os(FONT_ENV).map(PathBuf::from);
        let found = from_env
            .into_iter()
            .chain(FONT_CANDIDATES.iter().map(PathBuf::from))
            .chain(first_ttf_under(Path::new("/usr/share/fonts"), 4))
            .find_map(|p| {
                let bytes = std::fs::read(&p).ok()?;
                let leaked: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font(
                    FONT_FAMILY,
                    plotters::style::FontStyle::Normal,
                    leaked,
                )
                .ok()
                .map(|_| p)
            });
        match &found {
            Some(p) => tracing::debug!(font = %p.display(), "report font"),
            None => tracing::warn!(
                "no TrueType font found (set {FONT_ENV}); report pictures are drawn without text"
            ),
        }
        found.is_some()
    })
}

/// The first `.ttf` file in a directory tree, searched to `depth` levels, in name order.
fn first_ttf_under(dir: &Path, depth: usize) -> Option<PathBuf> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    if let Some(f) = entries
        .iter()
        .find(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("ttf")))
    {
        return Some(f.clone());
    }
    if depth == 0 {
        return None;
    }
    entries
        .iter()
        .filter(|p| p.is_dir())
        .find_map(|d| first_ttf_under(d, depth - 1))
}
