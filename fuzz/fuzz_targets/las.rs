//! The LAS/LAZ reader on arbitrary bytes. The body is [`flyscan_fuzz::las`]: under cargo-fuzz
//! (`--cfg fuzzing`) a libFuzzer target, otherwise a replay of the files and folders given as
//! arguments.
//!
//! The laz decoder `debug_assert!`s on corrupt input; the reader catches that panic and
//! returns `Error::Invalid`. libfuzzer-sys's panic hook would abort even on a caught panic, so
//! this target installs a printing, non-aborting hook: a panic that escapes the reader still
//! unwinds into libfuzzer-sys, which aborts and records the input as a crash.
#![cfg_attr(fuzzing, no_main)]

#[cfg(fuzzing)]
static HOOK: std::sync::Once = std::sync::Once::new();

#[cfg(fuzzing)]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    HOOK.call_once(|| std::panic::set_hook(Box::new(|info| eprintln!("caught? {info}"))));
    flyscan_fuzz::las(data);
});

#[cfg(not(fuzzing))]
fn main() {
    flyscan_fuzz::replay_main("las");
}
