//! Peak resident memory of a running process, from Linux's /proc: `VmHWM` in
//! `/proc/PID/status` is the high-water mark of its resident set, and writing `5` to
//! `/proc/PID/clear_refs` resets it to the current size, so that each input's peak is
//! measured on its own while the process goes on serving.

/// Resets the peak of `pid` to its current resident size.
pub fn reset(pid: u32) {
    std::fs::write(format!("/proc/{pid}/clear_refs"), "5")
        .unwrap_or_else(|e| panic!("reset the peak RSS of {pid}: {e}"));
}

/// The peak resident size of `pid` since its start or the last [`reset`], in bytes.
pub fn peak(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap_or_else(|e| panic!("read /proc/{pid}/status: {e}"));
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map(|kib| kib * 1024)
        .unwrap_or_else(|| panic!("no VmHWM in /proc/{pid}/status"))
}
