//! rig.json parsing and validation on arbitrary text.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(rig) = serde_json::from_str::<flyscan_pipeline::rig::Rig>(text) {
        let _ = rig.validate();
    }
});
