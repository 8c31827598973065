//! The job lease flag shared by `flyscan serve` (its in-process workers) and `flyscan worker`.

use std::time::Duration;

/// How long a worker's claim on a job holds without a heartbeat: a killed worker's job is
/// taken up again about this long after it died. Short leases suit tests; long ones suit a
/// database that may pause for a while.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct LeaseArg {
    /// Seconds a job's lease holds without a heartbeat (the heartbeat runs at a fifth of it,
    /// at most every second).
    #[arg(long = "lease-s", env = "FLYSCAN_LEASE_S", default_value_t = 30,
          value_parser = clap::value_parser!(u64).range(2..=3600))]
    lease_s: u64,
}

impl LeaseArg {
    /// The lease as a duration.
    pub fn lease(&self) -> Duration {
        Duration::from_secs(self.lease_s)
    }
}
