//! The tus headers the server reads (Upload-Metadata, Upload-Length/Offset, Upload-Checksum). The body is
//! [`flyscan_fuzz::tus_headers`]: under cargo-fuzz (`--cfg fuzzing`) a libFuzzer target, otherwise a
//! replay of the files and folders given as arguments.
#![cfg_attr(fuzzing, no_main)]

#[cfg(fuzzing)]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    flyscan_fuzz::tus_headers(data);
});

#[cfg(not(fuzzing))]
fn main() {
    flyscan_fuzz::replay_main("tus_headers");
}
