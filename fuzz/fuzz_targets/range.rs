//! Range headers of downloads against a resource size. The body is
//! [`flyscan_fuzz::range`]: under cargo-fuzz (`--cfg fuzzing`) a libFuzzer target, otherwise a
//! replay of the files and folders given as arguments.
#![cfg_attr(fuzzing, no_main)]

#[cfg(fuzzing)]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    flyscan_fuzz::range(data);
});

#[cfg(not(fuzzing))]
fn main() {
    flyscan_fuzz::replay_main("range");
}
