//! Existing tus clients against our server: tuspy (Python, with its sha1 `Upload-Checksum`)
//! and tus-js-client (Node: creation-with-upload, `X-HTTP-Method-Override`, termination).
//! Each resumes an upload whose connection a proxy cuts part-way. The scripts are in
//! tests/tus_clients/; scripts/services.sh installs the clients (tuspy with pip,
//! tus-js-client with npm into the target folder, named by FLYSCAN_TEST_TUS_JS). Without
//! them the tests fail, unless the run opts out (FLYSCAN_TEST_SKIP=tuspy,tus-js).

#![allow(clippy::unwrap_used)]
mod common;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use common::{Db, TestApp, bytes, sha256_hex, spawn};
use flyscan_api::client::ClientError;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// A file size that is no multiple of any chunk or part size.
const FILE_LEN: usize = 1_500_000;
/// Client-to-server bytes the proxy forwards before it cuts the connection it is on.
const CUT_AFTER: u64 = 800_000;

/// `client` (`tuspy`, `tus-js`) is not available: fails, unless the run opted out of it.
fn missing(client: &str, what: &str) {
    flyscan_testenv::unavailable(client, what, "tus_clients");
}

fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/tus_clients")
        .join(name)
}

/// A TCP proxy to `target` that drops the connection on which the client's bytes (over all
/// connections) pass `budget`, once; after that it passes everything through.
async fn cutting_proxy(target: SocketAddr, budget: u64) -> SocketAddr {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let sent = Arc::new(AtomicU64::new(0));
    let cut = Arc::new(AtomicBool::new(false));
    tokio::spawn(async move {
        while let Ok((client, _)) = listener.accept().await {
            let Ok(server) = TcpStream::connect(target).await else {
                continue;
            };
            tokio::spawn(pipe(client, server, sent.clone(), cut.clone(), budget));
        }
    });
    addr
}

async fn pipe(
    client: TcpStream,
    server: TcpStream,
    sent: Arc<AtomicU64>,
    cut: Arc<AtomicBool>,
    budget: u64,
) {
    let (mut client_read, mut client_write) = client.into_split();
    let (mut server_read, mut server_write) = server.into_split();
    // Ok(()) when the client is done; Err(()) when this connection is to be cut.
    let up = async {
        let mut buffer = vec![0u8; 16 << 10];
        loop {
            let n = match client_read.read(&mut buffer).await {
                Ok(0) | Err(_) => return Ok(()),
                Ok(n) => n,
            };
            let mut keep = n;
            let mut cutting = false;
            if !cut.load(Ordering::SeqCst) {
                let total = sent.fetch_add(n as u64, Ordering::SeqCst) + n as u64;
                if total > budget && !cut.swap(true, Ordering::SeqCst) {
                    keep = n - (total - budget) as usize;
                    cutting = true;
                }
            }
            if server_write.write_all(&buffer[..keep]).await.is_err() {
                return Ok(());
            }
            if cutting {
                let _ = server_write.flush().await;
                return Err(());
            }
        }
    };
    let down = tokio::io::copy(&mut server_read, &mut client_write);
    tokio::pin!(up, down);
    let cut_here = tokio::select! {
        ended = &mut up => ended.is_err(),
        _ = &mut down => return,
    };
    if !cut_here {
        let _ = down.await;
    }
    // On a cut, every half is dropped here: both connections close mid-request.
}

fn upload_id(url: &str) -> uuid::Uuid {
    url.trim_end_matches('/')
        .rsplit('/')
        .next()
        .unwrap()
        .parse()
        .unwrap_or_else(|_| panic!("{url} does not end in an upload id"))
}

/// Checks that the upload at `url` is complete with the file's bytes.
async fn assert_complete(app: &TestApp, url: &str, sha: &str, filename: Option<&str>) {
    let info = app.admin().upload(upload_id(url)).await.unwrap();
    assert!(info.complete, "{url}: {info:?}");
    assert_eq!(info.length, FILE_LEN as u64);
    assert_eq!(info.offset, FILE_LEN as u64);
    assert_eq!(info.sha256.as_deref(), Some(sha), "{url}");
    assert_eq!(info.filename.as_deref(), filename);
}

/// Runs a client script against the app (directly and through a cutting proxy) and
/// answers what it printed.
async fn run_client(
    app: &TestApp,
    program: &str,
    script_name: &str,
    env: &[(&str, &str)],
) -> serde_json::Value {
    let proxy = cutting_proxy(
        app.base.trim_start_matches("http://").parse().unwrap(),
        CUT_AFTER,
    )
    .await;
    let data = bytes(FILE_LEN, 77);
    let file = app.dir.path().join("client-upload.bin");
    std::fs::write(&file, &data).unwrap();
    let mut command = std::process::Command::new(program);
    command
        .arg(script(script_name))
        .arg(app.url("/v1/uploads"))
        .arg(format!("http://{proxy}/v1/uploads"))
        .arg(&app.admin_token)
        .arg(&file)
        .arg(sha256_hex(&data))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    for (key, value) in env {
        command.env(key, value);
    }
    let mut child = command.spawn().unwrap();
    let started = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > std::time::Duration::from_secs(120) {
            let _ = child.kill();
            panic!("{program} {script_name} did not finish within two minutes");
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    let output = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success(),
        "{program} {script_name} failed:\n{stderr}"
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    serde_json::from_str(stdout.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("{script_name} printed no JSON ({e}):\n{stdout}\n{stderr}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tuspy_uploads_with_checksums_and_resumes_after_a_cut() {
    let python = std::process::Command::new("python3")
        .args(["-c", "import tusclient"])
        .output();
    if !python.is_ok_and(|o| o.status.success()) {
        return missing("tuspy", "python3 with tuspy (tusclient) is not installed");
    }
    let app = spawn(Db::Sqlite).await.unwrap();
    let out = run_client(&app, "python3", "tuspy_client.py", &[]).await;
    let sha = sha256_hex(&bytes(FILE_LEN, 77));
    assert_complete(&app, out["full"].as_str().unwrap(), &sha, Some("scan.e57")).await;
    assert_complete(&app, out["bare"].as_str().unwrap(), &sha, None).await;
    let resumed = &out["resumed"];
    assert_complete(
        &app,
        resumed["url"].as_str().unwrap(),
        &sha,
        Some("scan.e57"),
    )
    .await;
    // With Upload-Checksum, a chunk cut short is not kept: the resume starts at a chunk
    // boundary, after the chunks that arrived whole.
    let from = resumed["from"].as_u64().unwrap();
    assert!(from > 0 && from < CUT_AFTER, "resumed from {from}");
    assert_eq!(from % (256 << 10), 0, "resumed from {from}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tus_js_client_uploads_overrides_terminates_and_resumes_after_a_cut() {
    let Some(modules) = std::env::var_os("FLYSCAN_TEST_TUS_JS")
        .map(|dir| PathBuf::from(dir).join("node_modules"))
        .filter(|m| m.join("tus-js-client").is_dir())
    else {
        return missing(
            "tus-js",
            "FLYSCAN_TEST_TUS_JS does not name a folder with tus-js-client",
        );
    };
    let app = spawn(Db::Sqlite).await.unwrap();
    let node_path = modules.to_string_lossy().into_owned();
    let out = run_client(
        &app,
        "node",
        "tusjs_client.js",
        &[("NODE_PATH", &node_path)],
    )
    .await;
    let sha = sha256_hex(&bytes(FILE_LEN, 77));
    assert_complete(&app, out["full"].as_str().unwrap(), &sha, Some("scan.e57")).await;
    assert_complete(
        &app,
        out["override"].as_str().unwrap(),
        &sha,
        Some("scan.e57"),
    )
    .await;
    let resumed = &out["resumed"];
    assert_complete(
        &app,
        resumed["url"].as_str().unwrap(),
        &sha,
        Some("scan.e57"),
    )
    .await;
    let from = resumed["from"].as_u64().unwrap();
    assert!(from > 0 && from <= CUT_AFTER, "resumed from {from}");
    // Without a checksum, the bytes of the cut chunk that arrived are kept.
    assert_ne!(
        from % (300 << 10),
        0,
        "resumed from {from}: the cut chunk's bytes were dropped"
    );
    let terminated = upload_id(out["terminated"].as_str().unwrap());
    match app.admin().upload(terminated).await {
        Err(ClientError::Problem(problem)) => assert_eq!(problem.status, 404),
        other => panic!("a terminated upload is gone, got {other:?}"),
    }
}
