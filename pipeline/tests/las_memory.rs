//! Streaming LAS/LAZ: a large scan written and read back holds at most two copies in memory.
//! Its own test binary, with this one test: the peak resident size (VmHWM) it measures is the
//! process's, and other tests running beside it in one process would inflate it.

use flyscan_pipeline::formats::las;
use flyscan_pipeline::scan::Scan;

/// A `Vm*` line of /proc/self/status, in bytes (Linux).
fn vm_bytes(key: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(key))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Resets the peak-RSS mark (VmHWM) to the current RSS and returns the current RSS.
fn reset_peak_rss() -> Option<u64> {
    std::fs::write("/proc/self/clear_refs", "5").ok()?;
    vm_bytes("VmRSS:")
}

/// Streaming: writing a 3 M-point scan and reading it back holds at most the scan in memory
/// plus the scan read back (two copies), never a third (a raw point buffer or a point list).
#[test]
fn three_million_points_stay_within_two_copies() {
    for compressed in [false, true] {
        let n = 3_000_000;
        let scan = Scan {
            name: "big".into(),
            points: (0..n)
                .map(|i| [i as f64 * 1e-3, (i % 1000) as f64, 1.0])
                .collect(),
            intensity: Some((0..n).map(|i| (i % 100) as f32 / 100.0).collect()),
            time_s: Some((0..n).map(|i| 1.7e9 + i as f64 * 1e-6).collect()),
            color: Some((0..n).map(|i| [i as u8, 0, 255]).collect()),
            ..Default::default()
        };
        let one_copy = (n * (24 + 4 + 8 + 3)) as u64;
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir
            .path()
            .join(if compressed { "big.laz" } else { "big.las" });
        let before = reset_peak_rss().expect("VmRSS");
        las::write(&path, &scan, compressed).expect("write");
        let back = las::read(&path).expect("read").remove(0);
        let peak = vm_bytes("VmHWM:").expect("VmHWM");
        assert_eq!(back.len(), n);
        let grown = peak.saturating_sub(before);
        eprintln!(
            "compressed={compressed}: file {} MB, one copy {} MB, peak grew by {} MB",
            std::fs::metadata(&path).expect("meta").len() / 1_000_000,
            one_copy / 1_000_000,
            grown / 1_000_000
        );
        // The scan being written is already counted in `before`; reading adds one copy plus
        // chunk buffers and the 16-bit staging of intensity and colour.
        assert!(
            grown < one_copy * 3 / 2,
            "grew {grown} for one copy of {one_copy}"
        );
    }
}
