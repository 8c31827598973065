//! Wake-ups: a store announces queued jobs and job changes, so an idle worker claims a new job
//! at once (not at its next poll) and an SSE stream sends an event when it happens.
//! PostgreSQL carries them across processes with LISTEN/NOTIFY; SQLite, a single-machine
//! database, with an in-process channel (other processes fall back to polling).

use crate::types::JobId;
use tokio::sync::broadcast;

/// Channel name used for PostgreSQL LISTEN/NOTIFY.
pub const PG_CHANNEL: &str = "flyscan_jobs";

/// A change worth waking up for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Notice {
    /// A job of `kind` became claimable (created, retried or requeued).
    JobQueued { kind: String },
    /// A job changed (new state, progress, log, cancel request).
    JobChanged { job_id: JobId },
}

impl Notice {
    /// The NOTIFY payload: `q:<kind>` or `c:<job id>`.
    pub fn to_payload(&self) -> String {
        match self {
            Notice::JobQueued { kind } => format!("q:{kind}"),
            Notice::JobChanged { job_id } => format!("c:{job_id}"),
        }
    }

    /// Parses a NOTIFY payload; None for anything else.
    pub fn from_payload(p: &str) -> Option<Notice> {
        if let Some(kind) = p.strip_prefix("q:") {
            Some(Notice::JobQueued {
                kind: kind.to_string(),
            })
        } else {
            p.strip_prefix("c:")
                .and_then(|id| id.parse().ok())
                .map(|job_id| Notice::JobChanged { job_id })
        }
    }
}

/// Fan-out of notices to every subscriber in this process. Lagging subscribers lose old
/// notices (they are wake-ups, not data: the database is the truth).
#[derive(Debug, Clone)]
pub struct Notifier {
    tx: broadcast::Sender<Notice>,
}

impl Default for Notifier {
    fn default() -> Self {
        Notifier {
            tx: broadcast::channel(1024).0,
        }
    }
}

impl Notifier {
    /// Sends to current subscribers (none listening is fine).
    pub fn send(&self, notice: Notice) {
        let _ = self.tx.send(notice);
    }

    /// A new receiver of notices sent from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<Notice> {
        self.tx.subscribe()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payloads_round_trip() {
        let id = JobId::new();
        for n in [
            Notice::JobQueued {
                kind: "rectify".into(),
            },
            Notice::JobChanged { job_id: id },
        ] {
            assert_eq!(Notice::from_payload(&n.to_payload()), Some(n));
        }
        assert_eq!(Notice::from_payload("c:not-a-uuid"), None);
        assert_eq!(Notice::from_payload("x"), None);
    }
}
