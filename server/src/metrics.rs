//! Prometheus metrics: one process-wide recorder (the `metrics` facade is global, so workers
//! running in the same process report through it too), gauges refreshed from the store when
//! `/metrics` is scraped, counters and histograms recorded where things happen.

use std::sync::OnceLock;

use flyscan_store::{JobState, QueueStats};
use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};

/// Bytes received by uploads (counter).
pub const UPLOAD_BYTES: &str = "flyscan_upload_bytes_total";
/// Uploads completed (counter).
pub const UPLOADS_COMPLETED: &str = "flyscan_uploads_completed_total";
/// Jobs per state and kind (gauge).
pub const JOBS: &str = "flyscan_jobs";
/// Jobs claimable now (gauge).
pub const QUEUE_DEPTH: &str = "flyscan_queue_depth";
/// Age of the oldest claimable job in seconds (gauge).
pub const QUEUE_OLDEST_AGE: &str = "flyscan_queue_oldest_age_seconds";
/// Stage durations in seconds, labelled `kind` and `stage` (histogram; recorded by workers
/// through the same facade).
pub const STAGE_DURATION: &str = "flyscan_stage_duration_seconds";
/// HTTP requests by method, route and status (counter).
pub const HTTP_REQUESTS: &str = "flyscan_http_requests_total";

/// The process's Prometheus handle, installing the recorder on first use. If another
/// recorder was installed first, metrics go there and this handle renders only its own.
pub fn handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let recorder = PrometheusBuilder::new().build_recorder();
            let handle = recorder.handle();
            if metrics::set_global_recorder(recorder).is_err() {
                tracing::warn!("a metrics recorder was already installed; /metrics is partial");
            }
            metrics::describe_counter!(
                UPLOAD_BYTES,
                metrics::Unit::Bytes,
                "Bytes received by uploads"
            );
            metrics::describe_counter!(UPLOADS_COMPLETED, "Uploads completed and verified");
            metrics::describe_gauge!(JOBS, "Jobs per kind and state");
            metrics::describe_gauge!(QUEUE_DEPTH, "Jobs claimable now");
            metrics::describe_gauge!(
                QUEUE_OLDEST_AGE,
                metrics::Unit::Seconds,
                "Age of the oldest claimable job"
            );
            metrics::describe_histogram!(
                STAGE_DURATION,
                metrics::Unit::Seconds,
                "Duration of pipeline stages"
            );
            metrics::describe_counter!(HTTP_REQUESTS, "HTTP requests by method, route and status");
            handle
        })
        .clone()
}

/// Sets the queue gauges from the store's counts (every state of every kind seen, zeros
/// included, so a series does not vanish when its count drops to zero).
pub fn record_queue(stats: &QueueStats) {
    let kinds: std::collections::BTreeSet<&String> = stats.counts.keys().map(|(k, _)| k).collect();
    for kind in kinds {
        for state in JobState::ALL {
            let n = stats
                .counts
                .get(&(kind.clone(), state))
                .copied()
                .unwrap_or(0);
            metrics::gauge!(JOBS, "kind" => kind.clone(), "state" => state.as_str()).set(n as f64);
        }
    }
    metrics::gauge!(QUEUE_DEPTH).set(stats.ready as f64);
    metrics::gauge!(QUEUE_OLDEST_AGE)
        .set(stats.oldest_ready_age.map_or(0.0, |age| age.as_secs_f64()));
}
