//! The server's archive checks (list, unpack) on arbitrary bytes, as a zip and as a tar. The body is
//! [`flyscan_fuzz::archive`]: under cargo-fuzz (`--cfg fuzzing`) a libFuzzer target, otherwise a
//! replay of the files and folders given as arguments.
#![cfg_attr(fuzzing, no_main)]

#[cfg(fuzzing)]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    flyscan_fuzz::archive(data);
});

#[cfg(not(fuzzing))]
fn main() {
    flyscan_fuzz::replay_main("archive");
}
