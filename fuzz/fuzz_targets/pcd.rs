//! PCD reader (ascii, binary, binary_compressed) on arbitrary bytes.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = flyscan_pipeline::formats::pcd::read_from_reader(
        std::io::Cursor::new(data),
        Path::new("fuzz.pcd"),
    );
});
