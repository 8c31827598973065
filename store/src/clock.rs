//! Time as a dependency: the store asks its clock for "now", so tests can move time forward
//! (expire a lease, end a backoff) without sleeping.

use crate::types::Timestamp;
use chrono::{DateTime, Utc};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// A source of the current instant.
pub trait Clock: Send + Sync + std::fmt::Debug {
    fn now(&self) -> Timestamp;
}

/// The system clock, truncated to milliseconds (the database's resolution).
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemClock;

impl Clock for SystemClock {
    fn now(&self) -> Timestamp {
        truncate_ms(Utc::now())
    }
}

/// A clock that only moves when told to; clones share the same time.
#[derive(Debug, Clone)]
pub struct ManualClock(Arc<Mutex<Timestamp>>);

impl ManualClock {
    /// Starts at `start` (truncated to milliseconds).
    pub fn new(start: Timestamp) -> Self {
        ManualClock(Arc::new(Mutex::new(truncate_ms(start))))
    }

    /// Starts at the current system time.
    pub fn starting_now() -> Self {
        Self::new(Utc::now())
    }

    /// Moves time forward.
    pub fn advance(&self, by: Duration) {
        let mut t = self.0.lock().unwrap_or_else(|p| p.into_inner());
        *t += chrono::Duration::from_std(by).unwrap_or(chrono::Duration::MAX);
    }

    /// Sets the time.
    pub fn set(&self, to: Timestamp) {
        *self.0.lock().unwrap_or_else(|p| p.into_inner()) = truncate_ms(to);
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Timestamp {
        *self.0.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Drops sub-millisecond precision, so a value survives the round trip through the database.
pub fn truncate_ms(t: Timestamp) -> Timestamp {
    from_ms(to_ms(t))
}

/// Milliseconds since the Unix epoch, as stored.
pub fn to_ms(t: Timestamp) -> i64 {
    t.timestamp_millis()
}

/// The instant of a stored millisecond count (out-of-range values clamp to the epoch).
pub fn from_ms(ms: i64) -> Timestamp {
    DateTime::<Utc>::from_timestamp_millis(ms).unwrap_or(DateTime::<Utc>::UNIX_EPOCH)
}

/// A duration as whole milliseconds, saturating.
pub fn duration_ms(d: Duration) -> i64 {
    i64::try_from(d.as_millis()).unwrap_or(i64::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_clock_moves_only_when_told_and_clones_share_it() {
        let c = ManualClock::starting_now();
        let c2 = c.clone();
        let t0 = c.now();
        c2.advance(Duration::from_millis(1500));
        assert_eq!(to_ms(c.now()) - to_ms(t0), 1500);
        assert_eq!(from_ms(to_ms(t0)), t0);
    }
}
