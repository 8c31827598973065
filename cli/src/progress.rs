//! Progress bars for the pipeline's stages: one bar per stage, shown as the stage starts.

use flyscan_pipeline::rectify::Stage;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use std::collections::HashMap;
use std::sync::Mutex;

/// A set of stage bars fed by the pipeline's `(stage, fraction)` callback.
pub struct StageBars {
    multi: MultiProgress,
    bars: Mutex<HashMap<&'static str, ProgressBar>>,
}

impl StageBars {
    /// An empty set; bars appear as their stages report.
    pub fn new() -> StageBars {
        StageBars {
            multi: MultiProgress::new(),
            bars: Mutex::new(HashMap::new()),
        }
    }

    /// Sets the named bar to `fraction` (0–1), creating it on first use.
    pub fn update(&self, name: &'static str, fraction: f64) {
        let Ok(mut bars) = self.bars.lock() else {
            return;
        };
        let bar = bars.entry(name).or_insert_with(|| {
            let bar = self.multi.add(ProgressBar::new(1000));
            bar.set_style(
                ProgressStyle::with_template(
                    "{msg:>10} [{elapsed_precise}] {wide_bar} {percent:>3}%",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            bar.set_message(name);
            bar
        });
        bar.set_position((fraction.clamp(0.0, 1.0) * 1000.0).round() as u64);
        if fraction >= 1.0 {
            bar.finish();
        }
    }

    /// The pipeline callback.
    pub fn stage(&self, stage: Stage, fraction: f64) {
        self.update(stage.name(), fraction);
    }

    /// Removes every bar (before printing a summary).
    pub fn clear(&self) {
        let _ = self.multi.clear();
    }
}
