//! LAS/LAZ reader on arbitrary bytes. The `las` crate boxes its reader (`'static`), hence the
//! owned copy.
//!
//! The laz decoder `debug_assert!`s on corrupt input; the reader catches that panic and
//! returns `Error::Invalid`. libfuzzer-sys's panic hook would abort even on a caught panic, so
//! this target installs a printing, non-aborting hook: a panic that escapes the reader still
//! unwinds into libfuzzer-sys, which aborts and records the input as a crash.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

static HOOK: std::sync::Once = std::sync::Once::new();

fuzz_target!(|data: &[u8]| {
    HOOK.call_once(|| std::panic::set_hook(Box::new(|info| eprintln!("caught? {info}"))));
    let _ = flyscan_pipeline::formats::las::read_from_reader(
        std::io::Cursor::new(data.to_vec()),
        Path::new("fuzz.las"),
    );
});
