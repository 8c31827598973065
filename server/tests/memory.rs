//! A large upload (256 MiB generated on the fly and streamed in one PATCH, as tus-js-client
//! does with an unlimited chunk size) while the process's resident memory is sampled from
//! /proc/self/status: the server must stream, never hold the file. The 1 GB / 2 GB versions
//! are benchmarks (bench/service/).

#![allow(clippy::unwrap_used)]
mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use common::{Db, spawn_in};
use flyscan_server::ServerConfig;
use sha2::Digest;

const TOTAL: u64 = 256 << 20;
const PIECE: usize = 256 << 10;

/// Resident set size of this process in bytes (Linux).
fn rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_upload_streams_in_bounded_memory() {
    if rss_bytes().is_none() {
        eprintln!("no /proc/self/status: skipped");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut limits = ServerConfig::for_data(dir.path()).limits();
    limits.min_free_bytes = 0;
    let app = spawn_in(Db::Sqlite, dir, limits, None).await.unwrap();
    let http = reqwest::Client::new();
    let response = http
        .post(app.url("/v1/uploads"))
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .header("Upload-Length", TOTAL.to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 201);
    let url = app.url(response.headers()["location"].to_str().unwrap());

    // Sample RSS while the upload runs.
    let baseline = rss_bytes().unwrap();
    let peak = Arc::new(AtomicU64::new(baseline));
    let running = Arc::new(AtomicBool::new(true));
    let sampler = {
        let (peak, running) = (peak.clone(), running.clone());
        std::thread::spawn(move || {
            while running.load(Ordering::Relaxed) {
                if let Some(rss) = rss_bytes() {
                    peak.fetch_max(rss, Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        })
    };

    // The body: pseudo-random pieces made as they are sent, hashed on the way.
    let hasher = Arc::new(std::sync::Mutex::new(sha2::Sha256::new()));
    let stream = {
        let hasher = hasher.clone();
        futures_util::stream::unfold((0u64, 0x2545_F491_4F6C_DD1Du64), move |(sent, mut x)| {
            let hasher = hasher.clone();
            async move {
                if sent >= TOTAL {
                    return None;
                }
                let n = PIECE.min((TOTAL - sent) as usize);
                let mut piece = Vec::with_capacity(n);
                while piece.len() < n {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    piece.extend_from_slice(&x.to_le_bytes());
                }
                piece.truncate(n);
                hasher.lock().unwrap().update(&piece);
                Some((
                    Ok::<_, std::io::Error>(bytes::Bytes::from(piece)),
                    (sent + n as u64, x),
                ))
            }
        })
    };
    let started = Instant::now();
    let response = http
        .patch(&url)
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .header("Content-Type", "application/offset+octet-stream")
        .header("Upload-Offset", "0")
        .body(reqwest::Body::wrap_stream(stream))
        .send()
        .await
        .unwrap();
    let elapsed = started.elapsed();
    running.store(false, Ordering::Relaxed);
    sampler.join().unwrap();
    assert_eq!(response.status(), 204, "{:?}", response.text().await);
    assert_eq!(response.headers()["upload-offset"], TOTAL.to_string());

    let info: flyscan_api::UploadInfo = http
        .get(&url)
        .bearer_auth(&app.admin_token)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let expected = hex::encode(hasher.lock().unwrap().clone().finalize());
    assert!(info.complete);
    assert_eq!(info.sha256.as_deref(), Some(expected.as_str()));
    let growth = peak.load(Ordering::Relaxed).saturating_sub(baseline);
    eprintln!(
        "uploaded {} MiB in {:.1} s ({:.0} MiB/s); RSS grew by {:.1} MiB (baseline {:.1} MiB)",
        TOTAL >> 20,
        elapsed.as_secs_f64(),
        (TOTAL >> 20) as f64 / elapsed.as_secs_f64(),
        growth as f64 / (1 << 20) as f64,
        baseline as f64 / (1 << 20) as f64
    );
    // Client and server share this process: a 5 MiB part buffer, the object store's write
    // buffers and the client's pieces fit well inside 96 MiB; a buffered file would not.
    assert!(
        growth < 96 << 20,
        "RSS grew by {growth} bytes during a {TOTAL}-byte upload"
    );
}
