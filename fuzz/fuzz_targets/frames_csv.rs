//! frames.csv parsing on arbitrary text.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let _ = flyscan_pipeline::frames::parse_frames_csv(text, Path::new("fuzz.csv"), 0.01);
});
