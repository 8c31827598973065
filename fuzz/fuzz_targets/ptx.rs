//! PTX reader, and the PTS reader beside it, on arbitrary bytes.
#![no_main]
use flyscan_pipeline::formats::ptx;
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = ptx::read_from_reader(std::io::Cursor::new(data), Path::new("fuzz.ptx"));
    let _ = ptx::read_pts_from_reader(std::io::Cursor::new(data), Path::new("fuzz.pts"));
});
