//! The E57 reader on arbitrary bytes: must return Ok or a typed error, never panic, hang or
//! allocate without bound. The body is
//! [`flyscan_fuzz::e57`]: under cargo-fuzz (`--cfg fuzzing`) a libFuzzer target, otherwise
//! a replay of the files and folders given as arguments.
#![cfg_attr(fuzzing, no_main)]

#[cfg(fuzzing)]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    flyscan_fuzz::e57(data);
});

#[cfg(not(fuzzing))]
fn main() {
    flyscan_fuzz::replay_main("e57");
}
