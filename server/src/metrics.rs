//! Prometheus metrics: one process-wide recorder for what this process sees (requests, upload
//! bytes), gauges refreshed from the store when `/metrics` is scraped, and the stage-duration
//! histogram rendered from the database, because stages run in worker processes that serve
//! no HTTP (the worker records each finished stage's duration with its checkpoint).

use std::sync::OnceLock;

use std::fmt::Write as _;

use flyscan_store::{JobState, QueueStats, STAGE_DURATION_BUCKETS, StageDurations};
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
/// Stage durations in seconds, labelled `kind` and `stage` (histogram, from the database).
pub const STAGE_DURATION: &str = "flyscan_stage_duration_seconds";
/// Connections refused at the connection cap (counter).
pub const CONNECTIONS_REFUSED: &str = "flyscan_connections_refused_total";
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

/// The Prometheus text without the queue's series (jobs of every project), for callers who
/// are not the operator.
pub fn without_queue(text: &str) -> String {
    let queue = [JOBS, QUEUE_DEPTH, QUEUE_OLDEST_AGE];
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        let series = line
            .strip_prefix("# HELP ")
            .or_else(|| line.strip_prefix("# TYPE "))
            .unwrap_or(line);
        let name = series.split(['{', ' ']).next().unwrap_or("");
        if !queue.contains(&name) {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

/// A label value escaped for the Prometheus text format.
fn label(value: &str) -> String {
    value
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

/// The stage-duration histogram in the Prometheus text format (cumulative buckets, `+Inf`,
/// sum and count per kind and stage). Empty before any stage has finished.
pub fn render_stage_durations(stages: &[StageDurations]) -> String {
    let mut out = String::new();
    if stages.is_empty() {
        return out;
    }
    let _ = writeln!(
        out,
        "# HELP {STAGE_DURATION} Run time of finished job stages, per job kind and stage"
    );
    let _ = writeln!(out, "# TYPE {STAGE_DURATION} histogram");
    for s in stages {
        let labels = format!("kind=\"{}\",stage=\"{}\"", label(&s.kind), label(&s.stage));
        for (bound, n) in STAGE_DURATION_BUCKETS.iter().zip(&s.buckets) {
            let _ = writeln!(
                out,
                "{STAGE_DURATION}_bucket{{{labels},le=\"{bound}\"}} {n}"
            );
        }
        let _ = writeln!(
            out,
            "{STAGE_DURATION}_bucket{{{labels},le=\"+Inf\"}} {}",
            s.count
        );
        let _ = writeln!(out, "{STAGE_DURATION}_sum{{{labels}}} {}", s.sum_seconds);
        let _ = writeln!(out, "{STAGE_DURATION}_count{{{labels}}} {}", s.count);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_histograms_render_cumulative_buckets_and_escape_labels() {
        let mut buckets = vec![0; STAGE_DURATION_BUCKETS.len()];
        buckets[4..].iter_mut().for_each(|n| *n = 2);
        let text = render_stage_durations(&[StageDurations {
            kind: "rectify".into(),
            stage: "a\"b".into(),
            count: 3,
            sum_seconds: 1.5,
            buckets,
        }]);
        assert!(text.contains("# TYPE flyscan_stage_duration_seconds histogram"));
        let labels = "kind=\"rectify\",stage=\"a\\\"b\"";
        assert!(text.contains(&format!(
            "flyscan_stage_duration_seconds_bucket{{{labels},le=\"0.5\"}} 0\n"
        )));
        assert!(text.contains(&format!(
            "flyscan_stage_duration_seconds_bucket{{{labels},le=\"1\"}} 2\n"
        )));
        assert!(text.contains(&format!(
            "flyscan_stage_duration_seconds_bucket{{{labels},le=\"+Inf\"}} 3\n"
        )));
        assert!(text.contains(&format!(
            "flyscan_stage_duration_seconds_sum{{{labels}}} 1.5\n"
        )));
        assert!(text.contains(&format!(
            "flyscan_stage_duration_seconds_count{{{labels}}} 3\n"
        )));
        assert_eq!(render_stage_durations(&[]), "");
    }
}
