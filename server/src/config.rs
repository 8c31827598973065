//! The server's configuration: one clap struct whose every field also reads an environment
//! variable, so the same binary is configured by flags on a laptop and by environment in a
//! container. Resolved once into [`Limits`] at start.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// Flags and environment of `flyscan serve` (the CLI flattens this struct).
#[derive(Debug, Clone, clap::Args)]
pub struct ServerConfig {
    /// Address to listen on.
    #[arg(long, env = "FLYSCAN_LISTEN", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    /// Data folder of the embedded default (SQLite file, local object store, spool).
    #[arg(long, env = "FLYSCAN_DATA", default_value = "./flyscan-data")]
    pub data: PathBuf,
    /// Database URL (`sqlite://…` or `postgres://…`); default a SQLite file in the data folder.
    #[arg(long, env = "DATABASE_URL")]
    pub database_url: Option<String>,
    /// Object store: a local path or `s3://bucket/prefix`; default `<data>/objects`.
    #[arg(long, env = "FLYSCAN_STORE_URL")]
    pub store_url: Option<String>,
    /// Apply the database's pending migrations at start. Without it a configured database
    /// whose schema is behind is refused (run `flyscan migrate` once, before the servers and
    /// workers); the embedded default SQLite file is always migrated.
    #[arg(long, env = "FLYSCAN_MIGRATE")]
    pub migrate: bool,
    /// Largest file one upload may declare, in bytes.
    #[arg(long, env = "FLYSCAN_MAX_UPLOAD_BYTES", default_value_t = 64 << 30)]
    pub max_upload_bytes: u64,
    /// Largest JSON request body, in bytes.
    #[arg(long, env = "FLYSCAN_MAX_BODY_BYTES", default_value_t = 1 << 20)]
    pub max_body_bytes: usize,
    /// Time limit of ordinary requests, in seconds (uploads, downloads and event streams
    /// are limited by idle time instead).
    #[arg(long, env = "FLYSCAN_REQUEST_TIMEOUT_S", default_value_t = 30)]
    pub request_timeout_s: u64,
    /// An upload PATCH that receives nothing for this many seconds is cut off.
    #[arg(long, env = "FLYSCAN_UPLOAD_IDLE_TIMEOUT_S", default_value_t = 60)]
    pub upload_idle_timeout_s: u64,
    /// Hours an incomplete upload is kept after its last activity.
    #[arg(long, env = "FLYSCAN_UPLOAD_EXPIRY_HOURS", default_value_t = 24)]
    pub upload_expiry_hours: u64,
    /// Free bytes that must remain on the data folder's disk after accepting an upload.
    #[arg(long, env = "FLYSCAN_MIN_FREE_BYTES", default_value_t = 1 << 30)]
    pub min_free_bytes: u64,
    /// Most bytes one project's uploads may hold (active ones by their declared length);
    /// 0 for no quota.
    #[arg(long, env = "FLYSCAN_PROJECT_QUOTA_BYTES", default_value_t = 0)]
    pub project_quota_bytes: u64,
    /// Largest total unpacked size of a capture archive, in bytes.
    #[arg(long, env = "FLYSCAN_MAX_ARCHIVE_BYTES", default_value_t = 64 << 30)]
    pub max_archive_bytes: u64,
    /// Most entries in a capture archive (or files in a capture).
    #[arg(long, env = "FLYSCAN_MAX_CAPTURE_FILES", default_value_t = 100_000)]
    pub max_capture_files: usize,
    /// Most connections open at once; one more is answered 503 and closed.
    #[arg(long, env = "FLYSCAN_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,
    /// Seconds a client has to send a request's headers (and a kept-alive connection may
    /// sit idle between requests).
    #[arg(long, env = "FLYSCAN_HEADER_READ_TIMEOUT_S", default_value_t = 10)]
    pub header_read_timeout_s: u64,
    /// Seconds requests in flight get to finish after SIGTERM before they are cut off.
    #[arg(long, env = "FLYSCAN_SHUTDOWN_GRACE_S", default_value_t = 10)]
    pub shutdown_grace_s: u64,
    /// Most event streams (`/events`) one token may hold open.
    #[arg(long, env = "FLYSCAN_MAX_EVENT_STREAMS_PER_TOKEN", default_value_t = 8)]
    pub max_event_streams_per_token: usize,
    /// Requests one token may make per minute (a burst of a tenth of it at once, at least
    /// ten); over it, 429 with `Retry-After`. 0 for no limit.
    #[arg(
        long,
        env = "FLYSCAN_REQUESTS_PER_MINUTE_PER_TOKEN",
        default_value_t = 60_000
    )]
    pub requests_per_minute_per_token: u32,
    /// Jobs one project may have queued or running at once (survey children included;
    /// creating one more is a 429). 0 for no limit.
    #[arg(
        long,
        env = "FLYSCAN_MAX_ACTIVE_JOBS_PER_PROJECT",
        default_value_t = 1000
    )]
    pub max_active_jobs_per_project: u32,
    /// Seconds between an open event stream's checks that its token is still valid: a token
    /// revoked through another server ends its streams here within this long (one revoked
    /// through this server, or expiring, ends them at once).
    #[arg(long, env = "FLYSCAN_TOKEN_RECHECK_S", default_value_t = 5)]
    pub token_recheck_s: u64,
    /// The operator's secret (environment only, never a flag on a command line): creating
    /// projects and reading `/metrics` need it as the bearer token. Unset: nobody creates
    /// projects over HTTP (use `flyscan token create`), and `/metrics` leaves out the queue.
    #[arg(
        long,
        env = "FLYSCAN_OPERATOR_TOKEN",
        hide = true,
        hide_env_values = true
    )]
    pub operator_token: Option<String>,
    /// Origins browsers may call the API from (CORS, for web uploaders such as Uppy or
    /// tus-js-client): `*` for any (the API takes bearer tokens, never cookies), a
    /// comma-separated list, or empty for none.
    #[arg(long, env = "FLYSCAN_CORS_ORIGINS", default_value = "*")]
    pub cors_origins: String,
}

impl ServerConfig {
    /// A configuration for tests and embedding: defaults, listening on an ephemeral port of
    /// the loopback interface, data in `data`.
    pub fn for_data(data: impl Into<PathBuf>) -> Self {
        ServerConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            data: data.into(),
            database_url: None,
            store_url: None,
            migrate: false,
            max_upload_bytes: 64 << 30,
            max_body_bytes: 1 << 20,
            request_timeout_s: 30,
            upload_idle_timeout_s: 60,
            upload_expiry_hours: 24,
            min_free_bytes: 1 << 30,
            project_quota_bytes: 0,
            max_archive_bytes: 64 << 30,
            max_capture_files: 100_000,
            max_connections: 1024,
            header_read_timeout_s: 10,
            shutdown_grace_s: 10,
            max_event_streams_per_token: 8,
            token_recheck_s: 5,
            requests_per_minute_per_token: 60_000,
            max_active_jobs_per_project: 1000,
            operator_token: None,
            cors_origins: "*".into(),
        }
    }

    /// The limits the handlers enforce, resolved once.
    pub fn limits(&self) -> Limits {
        Limits {
            max_upload_bytes: self.max_upload_bytes,
            max_body_bytes: self.max_body_bytes,
            request_timeout: Duration::from_secs(self.request_timeout_s.max(1)),
            upload_idle_timeout: Duration::from_secs(self.upload_idle_timeout_s.max(1)),
            upload_expiry: Duration::from_secs(self.upload_expiry_hours.max(1) * 3600),
            min_free_bytes: self.min_free_bytes,
            project_quota_bytes: Some(self.project_quota_bytes).filter(|&q| q > 0),
            max_archive_bytes: self.max_archive_bytes,
            max_capture_files: self.max_capture_files.max(1),
            part_size: PART_SIZE,
            max_parts: MAX_PARTS,
            connections: crate::serve::ConnectionLimits {
                max_connections: self.max_connections.max(1),
                header_read_timeout: Duration::from_secs(self.header_read_timeout_s.max(1)),
                shutdown_grace: Duration::from_secs(self.shutdown_grace_s),
            },
            max_event_streams_per_token: self.max_event_streams_per_token.max(1),
            token_recheck: Duration::from_secs(self.token_recheck_s.max(1)),
            requests_per_minute_per_token: std::num::NonZeroU32::new(
                self.requests_per_minute_per_token,
            ),
            max_active_jobs_per_project: Some(self.max_active_jobs_per_project).filter(|&n| n > 0),
            operator: self
                .operator_token
                .as_deref()
                .map(str::trim)
                .filter(|t| !t.is_empty())
                .map(OperatorCredential::new),
            cors_origins: self
                .cors_origins
                .split(',')
                .map(str::trim)
                .filter(|o| !o.is_empty())
                .map(str::to_owned)
                .collect(),
        }
    }
}

/// Size of the multipart parts uploads are buffered into: S3's minimum for non-final parts.
pub const PART_SIZE: usize = 5 << 20;

/// Most parts of one multipart upload (S3's limit).
pub const MAX_PARTS: u32 = 10_000;

/// The part size of an upload of `length` bytes: at least `configured` and the object
/// store's `min_part` size, and large enough (in whole MiB) that the upload fits in
/// `max_parts` parts, so that any length up to `Tus-Max-Size` is reachable. A function of
/// the upload's length only: every PATCH of an upload, on any server, cuts the same parts.
pub fn part_size_for(length: u64, configured: usize, min_part: u64, max_parts: u32) -> usize {
    const MIB: u64 = 1 << 20;
    let base = (configured as u64).max(min_part).max(1);
    let max_parts = u64::from(max_parts.max(1));
    let size = if length.div_ceil(base) <= max_parts {
        base
    } else {
        length.div_ceil(max_parts).div_ceil(MIB).saturating_mul(MIB)
    };
    usize::try_from(size).unwrap_or(usize::MAX)
}

/// The operator's secret, kept as its SHA-256 only.
#[derive(Clone, PartialEq, Eq)]
pub struct OperatorCredential([u8; 32]);

impl OperatorCredential {
    pub fn new(secret: &str) -> Self {
        use sha2::Digest as _;
        OperatorCredential(sha2::Sha256::digest(secret.as_bytes()).into())
    }

    /// Whether `secret` is the operator's (compared in constant time).
    pub fn matches(&self, secret: &str) -> bool {
        let other = OperatorCredential::new(secret);
        self.0
            .iter()
            .zip(other.0.iter())
            .fold(0u8, |acc, (a, b)| acc | (a ^ b))
            == 0
    }
}

impl std::fmt::Debug for OperatorCredential {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("OperatorCredential(..)")
    }
}

/// The limits of [`ServerConfig`], as the handlers use them.
#[derive(Debug, Clone)]
pub struct Limits {
    pub max_upload_bytes: u64,
    pub max_body_bytes: usize,
    pub request_timeout: Duration,
    pub upload_idle_timeout: Duration,
    pub upload_expiry: Duration,
    pub min_free_bytes: u64,
    /// Most bytes one project's uploads may hold; None for no quota.
    pub project_quota_bytes: Option<u64>,
    pub max_archive_bytes: u64,
    pub max_capture_files: usize,
    /// Bytes per multipart part at least (the last part may be smaller); larger uploads
    /// take larger parts ([`part_size_for`]).
    pub part_size: usize,
    /// Most parts of one upload ([`MAX_PARTS`]; smaller in tests).
    pub max_parts: u32,
    /// The accept loop's limits (connections, header-read timeout, shutdown grace).
    pub connections: crate::serve::ConnectionLimits,
    /// Most event streams one token may hold open.
    pub max_event_streams_per_token: usize,
    /// How often an open event stream checks its token in the database.
    pub token_recheck: Duration,
    /// Requests per minute per token; None for no limit.
    pub requests_per_minute_per_token: Option<std::num::NonZeroU32>,
    /// Jobs queued or running per project; None for no limit.
    pub max_active_jobs_per_project: Option<u32>,
    /// The operator's credential, if one is configured.
    pub operator: Option<OperatorCredential>,
    /// Origins allowed by CORS (`*` is any; empty turns CORS off).
    pub cors_origins: Vec<String>,
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Wrapper {
        #[command(flatten)]
        config: ServerConfig,
    }

    #[test]
    fn flags_parse_and_defaults_resolve() {
        let parsed = Wrapper::try_parse_from([
            "x",
            "--listen",
            "0.0.0.0:9000",
            "--data",
            "/tmp/d",
            "--upload-expiry-hours",
            "2",
        ])
        .unwrap();
        assert_eq!(parsed.config.listen.port(), 9000);
        let limits = parsed.config.limits();
        assert_eq!(limits.upload_expiry, Duration::from_secs(7200));
        assert_eq!(limits.part_size, 5 << 20);
        assert_eq!(limits.cors_origins, ["*"]);
        let listed = Wrapper::try_parse_from([
            "x",
            "--cors-origins",
            "https://a.example, https://b.example",
        ])
        .unwrap();
        assert_eq!(listed.config.limits().cors_origins.len(), 2);
        assert!(Wrapper::try_parse_from(["x", "--listen", "nonsense"]).is_err());
    }

    #[test]
    fn part_sizes_reach_the_largest_upload_within_the_part_limit() {
        const MIB: u64 = 1 << 20;
        let max = 64u64 << 30;
        let mut lengths: Vec<u64> = vec![0, 1, 5 * MIB, 48 << 30, 50_000_000_000, max - 1, max];
        lengths.extend((1..=64).map(|gib: u64| (gib << 30) + 12_345));
        for length in lengths {
            let size = part_size_for(length, PART_SIZE, 5 * MIB, MAX_PARTS) as u64;
            assert!(size >= 5 * MIB, "{length}: {size}");
            assert_eq!(size % MIB, 0, "{length}: whole MiB");
            assert!(
                length.div_ceil(size) <= u64::from(MAX_PARTS),
                "{length}: {size}"
            );
            // Not wastefully large: one MiB less would not fit (or it is the minimum).
            assert!(size == 5 * MIB || length.div_ceil(size - MIB) > u64::from(MAX_PARTS));
        }
        // Up to 50 GiB-ish the parts stay at the minimum, as before.
        assert_eq!(
            part_size_for(48 << 30, PART_SIZE, 5 * MIB, MAX_PARTS) as u64,
            5 * MIB
        );
        assert_eq!(
            part_size_for(max, PART_SIZE, 5 * MIB, MAX_PARTS) as u64,
            7 * MIB
        );
        // A local store takes any size; a test's small parts stay small.
        assert_eq!(part_size_for(1 << 20, 256 << 10, 1, MAX_PARTS), 256 << 10);
        assert_eq!(part_size_for(20 * MIB, 0, 5 * MIB, 3) as u64, 7 * MIB);
    }
}
