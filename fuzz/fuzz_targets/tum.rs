//! TUM trajectory parsing on arbitrary text, and interpolation on whatever parses.
#![no_main]
use flyscan_pipeline::trajectory::Trajectory;
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(trajectory) = Trajectory::parse_tum(text, Path::new("fuzz.tum"))
        && let Some((t0, t1)) = trajectory.time_range()
    {
        let _ = trajectory.pose_at(0.5 * (t0 + t1));
        let _ = trajectory.pose_at_clamped(t1 + 1.0);
    }
});
