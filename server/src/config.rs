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
    /// Largest total unpacked size of a capture archive, in bytes.
    #[arg(long, env = "FLYSCAN_MAX_ARCHIVE_BYTES", default_value_t = 64 << 30)]
    pub max_archive_bytes: u64,
    /// Most entries in a capture archive (or files in a capture).
    #[arg(long, env = "FLYSCAN_MAX_CAPTURE_FILES", default_value_t = 100_000)]
    pub max_capture_files: usize,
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
            max_upload_bytes: 64 << 30,
            max_body_bytes: 1 << 20,
            request_timeout_s: 30,
            upload_idle_timeout_s: 60,
            upload_expiry_hours: 24,
            min_free_bytes: 1 << 30,
            max_archive_bytes: 64 << 30,
            max_capture_files: 100_000,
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
            max_archive_bytes: self.max_archive_bytes,
            max_capture_files: self.max_capture_files.max(1),
            part_size: PART_SIZE,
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

/// The limits of [`ServerConfig`], as the handlers use them.
#[derive(Debug, Clone)]
pub struct Limits {
    pub max_upload_bytes: u64,
    pub max_body_bytes: usize,
    pub request_timeout: Duration,
    pub upload_idle_timeout: Duration,
    pub upload_expiry: Duration,
    pub min_free_bytes: u64,
    pub max_archive_bytes: u64,
    pub max_capture_files: usize,
    /// Bytes per multipart part (the last part may be smaller).
    pub part_size: usize,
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
}
