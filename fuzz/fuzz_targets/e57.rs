//! E57 reader on arbitrary bytes: must return Ok or a typed error, never panic, hang or
//! allocate without bound.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = flyscan_pipeline::formats::e57::read_from_reader(
        std::io::Cursor::new(data),
        Path::new("fuzz.e57"),
    );
});
