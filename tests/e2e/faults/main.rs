//! Faults, survived with nothing lost: the real `flyscan` binary as separate server and
//! worker processes, each started and killed by its own PID, while the infrastructure under
//! them fails.
//!
//! - a worker SIGKILLed in the middle of a rectification: another worker claims the job when
//!   its lease runs out, and the result equals an undisturbed run's;
//! - the server SIGKILLed in the middle of a tus upload (local folder and S3): after the
//!   restart the client resumes at the server's offset and the whole-file SHA-256 verifies;
//! - PostgreSQL (a private cluster of the test's own) stopped as by a crash while a job runs
//!   and uploads arrive: the server answers 503 meanwhile and recovers without a restart;
//!   the job completes;
//! - object storage behind a fault-injecting proxy (500s, dropped connections, cut bodies,
//!   lost answers, slow answers): uploads, jobs and downloads complete with verified
//!   checksums;
//! - a full disk (a size-limited tmpfs): an upload that does not fit is refused with 507, a
//!   write that hits ENOSPC answers 507, a job whose scratch folder is full fails its attempt
//!   with an I/O error and is retried; everything completes once space returns.
//!
//! Services: `postgres` and `s3` as the other end-to-end tests; `initdb`
//! (`FLYSCAN_TEST_PG_BIN`, PostgreSQL's server tools) and `tmpfs` (`FLYSCAN_TEST_TMPFS`, set
//! when the run may mount one), exported by scripts/services.sh.

mod harness;
mod private_pg;
mod s3_proxy;
mod tmpfs;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use flyscan_api::client::{Client, ClientError, UploadOptions};
use flyscan_api::{JobCreate, JobState};
use harness::*;

/// A service's variable, or None (skip, recorded) when the run opted out of the service.
fn service_var(service: &str, var: &str) -> Option<String> {
    flyscan_testenv::service_var(service, var, "faults")
}

/// The HTTP status of a failed call, if the server answered.
fn status_of(error: &ClientError) -> Option<u16> {
    match error {
        ClientError::Problem(p) => Some(p.status),
        ClientError::Status { status, .. } => Some(*status),
        _ => None,
    }
}

/// A schema of its own in the shared test database; the URL that selects it.
fn own_schema(db_base: &str, tag: &str) -> String {
    let status = Command::new("psql")
        .arg(db_base)
        .args(["-v", "ON_ERROR_STOP=1", "-qc"])
        .arg(format!("CREATE SCHEMA {tag}"))
        .status()
        .expect("psql runs");
    assert!(status.success(), "create the schema {tag}");
    let sep = if db_base.contains('?') { '&' } else { '?' };
    format!("{db_base}{sep}options[search_path]={tag}")
}

/// `len` bytes of a seeded xorshift stream, written to `path` (a file no compressor shrinks).
fn random_file(path: &Path, len: usize, seed: u64) {
    let mut x = seed | 1;
    let mut bytes = Vec::with_capacity(len + 8);
    while bytes.len() < len {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        bytes.extend_from_slice(&x.to_le_bytes());
    }
    bytes.truncate(len);
    std::fs::write(path, bytes).expect("write the file");
}

/// The server's offset of an upload (tus HEAD), asked again after a network error: a server
/// that refused a PATCH before reading its body closes that connection, and the client may
/// try to reuse it once.
async fn offset_of(client: &Client, id: uuid::Uuid) -> u64 {
    let mut tries = 0;
    loop {
        match client.upload_offset(id).await {
            Ok(offset) => return offset,
            Err(e) if e.is_network() && tries < 5 => {
                tries += 1;
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("HEAD of upload {id}: {e}"),
        }
    }
}

fn rectify(capture: uuid::Uuid) -> JobCreate {
    JobCreate {
        kind: "rectify".into(),
        captures: vec![capture],
        params: serde_json::json!({}),
    }
}

fn quick_options() -> UploadOptions {
    UploadOptions {
        retry_delay: Duration::from_millis(200),
        ..UploadOptions::default()
    }
}

/// Artifacts whose bytes record when and how long a run took (timings, dates): equal
/// names, not equal bytes, between two runs.
const TIMED_ARTIFACTS: &[&str] = &["diagnostics.json", "run.json", "report.html"];

/// The job lease of the tests that wait for one to run out (`--lease-s`): long enough that
/// a worker on the busy test machine keeps renewing it (every second), short enough that
/// waiting for it costs little.
const SHORT_LEASE_S: &str = "5";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_killed_mid_job_is_replaced_and_the_result_is_unchanged() {
    let Some(db_base) = service_var("postgres", "FLYSCAN_TEST_DATABASE_URL") else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let logs = dir.path().join("logs");
    // A short lease: the killed worker's job is taken up again seconds after, not 30 s.
    let setup = Setup::default()
        .with("FLYSCAN_LEASE_S", SHORT_LEASE_S)
        .with(
            "DATABASE_URL",
            own_schema(&db_base, &format!("faultkill{}", std::process::id())),
        )
        .with(
            "FLYSCAN_STORE_URL",
            dir.path().join("objects").to_string_lossy(),
        );
    let capture = simulate(dir.path(), 4);
    let data = dir.path().join("server");
    let token = setup.admin_token(&data, "faults");
    let addr = free_addr();
    let server = start_server(&setup, addr, &data, &logs, "server");
    let mut first = start_worker(&setup, &dir.path().join("w1"), None, &logs, "worker1");
    let client = Client::new(&format!("http://{addr}"), &token).expect("client");
    let cap = upload_capture(&client, &capture, "killed", &quick_options()).await;
    let job = client
        .create_job(&rectify(cap.id), None)
        .await
        .expect("create the job");

    // Kill the worker once the compute stage is well under way.
    let running = wait_job(&client, job.id, Duration::from_secs(180), |j| {
        j.state == JobState::Running && j.stage.as_deref() == Some("rectify") && j.progress > 0.1
    })
    .await;
    assert_eq!(running.attempts, 1, "{running:#?}");
    first.kill9();
    let killed = std::time::Instant::now();
    let second = start_worker(&setup, &dir.path().join("w2"), None, &logs, "worker2");
    let done = wait_job(&client, job.id, Duration::from_secs(240), ended).await;
    assert_eq!(
        done.state,
        JobState::Succeeded,
        "{done:#?}\n{}",
        tails(&[&server, &second])
    );
    assert_eq!(
        done.attempts, 2,
        "one attempt killed, one finished: {done:#?}"
    );
    eprintln!(
        "worker killed at {:.0}% of the job; succeeded {:.1} s later on attempt {}",
        running.progress * 100.0,
        killed.elapsed().as_secs_f64(),
        done.attempts
    );
    let disturbed = artifacts(&client, job.id, &dir.path().join("disturbed")).await;

    // An undisturbed run of the same job gives the same files.
    let again = client
        .create_job(&rectify(cap.id), None)
        .await
        .expect("create the reference job");
    let reference = wait_job(&client, again.id, Duration::from_secs(240), ended).await;
    assert_eq!(reference.state, JobState::Succeeded, "{reference:#?}");
    assert_eq!(reference.attempts, 1);
    let undisturbed = artifacts(&client, again.id, &dir.path().join("undisturbed")).await;
    assert_eq!(
        disturbed.keys().collect::<Vec<_>>(),
        undisturbed.keys().collect::<Vec<_>>(),
        "the same artifacts"
    );
    let differ: Vec<&String> = disturbed
        .iter()
        .filter(|(name, sha)| undisturbed[*name] != **sha)
        .map(|(name, _)| name)
        .filter(|name| !TIMED_ARTIFACTS.contains(&name.as_str()))
        .collect();
    assert!(
        differ.is_empty(),
        "artifacts differ from an undisturbed run's: {differ:?}"
    );
    for name in ["rectified.e57", "trajectory.tum"] {
        assert!(disturbed.contains_key(name), "{name} published");
    }

    // Nothing is left running or queued.
    for state in [JobState::Running, JobState::Queued] {
        let left = client
            .jobs(&flyscan_api::JobListQuery {
                state: Some(state),
                ..Default::default()
            })
            .await
            .expect("list jobs");
        assert!(
            left.jobs.is_empty(),
            "{state:?} jobs left: {:#?}",
            left.jobs
        );
    }
}

/// Sends the first `sent` bytes of a PATCH of the whole file (no Upload-Checksum, so that
/// each finished part is acknowledged), leaving the request open; returns the socket.
async fn partial_patch(
    addr: std::net::SocketAddr,
    token: &str,
    id: uuid::Uuid,
    file: &[u8],
    sent: usize,
) -> tokio::net::TcpStream {
    use tokio::io::AsyncWriteExt;
    let mut socket = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let head = format!(
        "PATCH /v1/uploads/{id} HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {token}\r\n\
         Tus-Resumable: 1.0.0\r\nContent-Type: application/offset+octet-stream\r\n\
         Upload-Offset: 0\r\nContent-Length: {}\r\n\r\n",
        file.len()
    );
    socket.write_all(head.as_bytes()).await.expect("send");
    socket.write_all(&file[..sent]).await.expect("send");
    socket.flush().await.expect("flush");
    socket
}

/// The server SIGKILLed mid-upload and started again on the same data: the client resumes
/// at the server's offset, and the server verifies the whole file's SHA-256.
async fn server_killed_mid_upload(setup: Setup, dir: &Path) {
    let logs = dir.join("logs");
    let data = dir.join("server");
    let token = setup.admin_token(&data, "faults");
    let addr = free_addr();
    let mut server = start_server(&setup, addr, &data, &logs, "server");
    let client = Client::new(&format!("http://{addr}"), &token).expect("client");

    const MIB: usize = 1 << 20;
    let path = dir.join("big.bin");
    random_file(&path, 13 * MIB + 12_345, 7);
    let file = std::fs::read(&path).expect("read");
    let sha = sha256(&path).await;
    let id = client
        .create_upload(file.len() as u64, Some("big.bin"), Some(&sha))
        .await
        .expect("create the upload");
    let sent = 9 * MIB;
    let socket = partial_patch(addr, &token, id, &file, sent).await;
    // Kill once a part is acknowledged (the offset moved), with the PATCH still open.
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    let before = loop {
        // (A HEAD beside a PATCH in flight may be refused while the upload is locked.)
        if let Ok(offset) = client.upload_offset(id).await
            && offset > 0
        {
            break offset;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no part acknowledged\n{}",
            server.tail()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    server.kill9();
    drop(socket);
    assert!(
        before as usize <= sent,
        "{before} acknowledged of {sent} sent"
    );

    let server = start_server(&setup, addr, &data, &logs, "server-restarted");
    let after = offset_of(&client, id).await;
    assert!(
        after >= before && after as usize <= sent,
        "offset {after} after the restart, {before} acknowledged before, {sent} sent\n{}",
        server.tail()
    );
    let info = client
        .upload_file(
            &path,
            &UploadOptions {
                resume: Some(id),
                ..quick_options()
            },
            &|_, _| {},
        )
        .await
        .unwrap_or_else(|e| panic!("resume the upload: {e}\n{}", server.tail()));
    assert!(info.complete);
    assert_eq!(info.sha256.as_deref(), Some(sha.as_str()));
    assert_eq!(info.offset, file.len() as u64);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_killed_mid_upload_resumes_at_its_offset() {
    let dir = tempfile::tempdir().expect("tempdir");
    server_killed_mid_upload(Setup::default(), dir.path()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_killed_mid_upload_to_s3_resumes_at_its_offset() {
    let Some(endpoint) = service_var("s3", "FLYSCAN_TEST_S3_ENDPOINT") else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let bucket = std::env::var("FLYSCAN_TEST_S3_BUCKET").unwrap_or_else(|_| "flyscan-test".into());
    let setup = s3_setup(
        &endpoint,
        &bucket,
        &format!("faultup{}", std::process::id()),
    );
    server_killed_mid_upload(setup, dir.path()).await;
}

/// Object storage at `endpoint` under a prefix of the test's own.
fn s3_setup(endpoint: &str, bucket: &str, prefix: &str) -> Setup {
    Setup::default()
        .with("FLYSCAN_STORE_URL", format!("s3://{bucket}/{prefix}"))
        .with("AWS_ENDPOINT", endpoint)
        .with("AWS_ALLOW_HTTP", "true")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_restarted_mid_job_the_service_recovers_by_itself() {
    let Some(bin) = service_var("initdb", "FLYSCAN_TEST_PG_BIN") else {
        return;
    };
    let pg = private_pg::PrivatePg::start(Path::new(&bin));
    let dir = tempfile::tempdir().expect("tempdir");
    let logs = dir.path().join("logs");
    // A short lease: an attempt whose writes failed during the outage is taken up again
    // seconds after the database returns, not 30 s.
    let setup = Setup::default()
        .with("FLYSCAN_LEASE_S", SHORT_LEASE_S)
        .with("DATABASE_URL", pg.url())
        .with(
            "FLYSCAN_STORE_URL",
            dir.path().join("objects").to_string_lossy(),
        );
    let capture = simulate(dir.path(), 5);
    let data = dir.path().join("server");
    let token = setup.admin_token(&data, "faults");
    let addr = free_addr();
    let mut server = start_server(&setup, addr, &data, &logs, "server");
    let mut worker = start_worker(&setup, &dir.path().join("w"), None, &logs, "worker");
    let client = Client::new(&format!("http://{addr}"), &token).expect("client");
    let cap = upload_capture(&client, &capture, "before", &quick_options()).await;
    let job = client
        .create_job(&rectify(cap.id), None)
        .await
        .expect("create the job");
    wait_job(&client, job.id, Duration::from_secs(180), |j| {
        j.state == JobState::Running && j.stage.as_deref() == Some("rectify")
    })
    .await;

    pg.stop_now();
    let stopped = std::time::Instant::now();
    // Meanwhile: the server stays up and answers 503 (retryable), readiness included (each
    // answer waits out the pool's 10 s acquire timeout: asked at once).
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (ready, refused, listed) = tokio::join!(
        client.ready(),
        client.create_upload(10, Some("late.bin"), None),
        client.job(job.id)
    );
    assert_eq!(
        ready.as_ref().err().and_then(status_of),
        Some(503),
        "readyz with the database down: {ready:?}"
    );
    match &refused {
        Err(ClientError::Problem(p)) => {
            assert_eq!((p.status, p.retryable), (503, true), "{p:?}")
        }
        other => panic!("an upload with the database down: {other:?}"),
    }
    assert_eq!(
        listed.as_ref().err().and_then(status_of),
        Some(503),
        "{listed:?}"
    );
    assert!(server.alive(), "the server survived\n{}", server.tail());
    assert!(worker.alive(), "the worker survived\n{}", worker.tail());

    pg.start_again();
    let outage = stopped.elapsed();
    // It recovers by itself: ready again, uploads accepted, the job completes.
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while client.ready().await.is_err() {
        assert!(
            std::time::Instant::now() < deadline,
            "not ready after the database came back\n{}",
            server.tail()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    eprintln!(
        "PostgreSQL down {:.1} s; the server ready again {:.1} s after its restart",
        outage.as_secs_f64(),
        (stopped.elapsed() - outage).as_secs_f64()
    );
    let late_dir = dir.path().join("late");
    std::fs::create_dir_all(&late_dir).expect("dir");
    let late = late_dir.join("late.bin");
    random_file(&late, 300_000, 3);
    let info = client
        .upload_file(&late, &quick_options(), &|_, _| {})
        .await
        .expect("an upload after the database came back");
    assert!(info.complete);
    let done = wait_job(&client, job.id, Duration::from_secs(240), ended).await;
    assert_eq!(
        done.state,
        JobState::Succeeded,
        "{done:#?}\n{}",
        tails(&[&server, &worker])
    );
    let files = artifacts(&client, job.id, &dir.path().join("results")).await;
    assert!(files.contains_key("rectified.e57"), "{files:?}");
    let validated = wait_job(
        &client,
        cap.validate_job.expect("a validate job"),
        Duration::from_secs(60),
        ended,
    )
    .await;
    assert_eq!(validated.state, JobState::Succeeded, "{validated:#?}");
    assert!(server.alive() && worker.alive(), "no process restarted");
    eprintln!(
        "the job succeeded on attempt {} of {}",
        done.attempts, done.max_attempts
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn object_store_faults_are_retried_and_nothing_is_half_written() {
    let Some(endpoint) = service_var("s3", "FLYSCAN_TEST_S3_ENDPOINT") else {
        return;
    };
    let upstream: std::net::SocketAddr = endpoint
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .parse()
        .expect("the S3 endpoint is host:port on loopback");
    let proxy = s3_proxy::FaultProxy::start(
        upstream,
        5,
        &[
            s3_proxy::Fault::Error500,
            s3_proxy::Fault::DropRequest,
            s3_proxy::Fault::CutBody,
            s3_proxy::Fault::Slow,
            s3_proxy::Fault::LoseAnswer,
        ],
    )
    .await;
    let dir = tempfile::tempdir().expect("tempdir");
    let logs = dir.path().join("logs");
    let bucket = std::env::var("FLYSCAN_TEST_S3_BUCKET").unwrap_or_else(|_| "flyscan-test".into());
    let data = dir.path().join("server");
    let setup = s3_setup(
        &proxy.url(),
        &bucket,
        &format!("faults3{}", std::process::id()),
    )
    .with(
        "DATABASE_URL",
        format!("sqlite://{}", dir.path().join("queue.db").display()),
    );
    let capture = simulate(dir.path(), 6);
    let token = setup.admin_token(&data, "faults");
    let addr = free_addr();
    let server = start_server(&setup, addr, &data, &logs, "server");
    let worker = start_worker(&setup, &dir.path().join("w"), None, &logs, "worker");
    let client = Client::new(&format!("http://{addr}"), &token).expect("client");

    // A file of three multipart parts, then a whole capture, file by file.
    let big = dir.path().join("parts.bin");
    random_file(&big, (12 << 20) + 777, 11);
    let info = client
        .upload_file(&big, &quick_options(), &|_, _| {})
        .await
        .unwrap_or_else(|e| panic!("upload through faults: {e}\n{}", server.tail()));
    assert_eq!(info.sha256, Some(sha256(&big).await));
    let cap = upload_capture(&client, &capture, "faulty", &quick_options()).await;
    let validate = wait_job(
        &client,
        cap.validate_job.expect("a validate job"),
        Duration::from_secs(120),
        ended,
    )
    .await;
    assert_eq!(
        validate.state,
        JobState::Succeeded,
        "{validate:#?}\n{}\n{}",
        proxy.counts.summary(),
        tails(&[&server, &worker])
    );
    // Every artifact downloads whole with its recorded SHA-256 (the client verifies).
    let files = artifacts(&client, validate.id, &dir.path().join("results")).await;
    assert!(files.contains_key("diagnostics.json"), "{files:?}");
    let counts = &proxy.counts;
    let summary = counts.summary();
    eprintln!("fault proxy: {summary}");
    use std::sync::atomic::Ordering::Relaxed;
    for (what, n) in [
        ("500", &counts.error500),
        ("dropped", &counts.dropped),
        ("cut", &counts.cut),
        ("lost", &counts.lost),
        ("slow", &counts.slow),
    ] {
        assert!(
            n.load(Relaxed) > 0,
            "no {what} fault was injected: {summary}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_answers_507_fails_the_attempt_and_recovers() {
    let Some(_) = service_var("tmpfs", "FLYSCAN_TEST_TMPFS") else {
        return;
    };
    const MIB: u64 = 1 << 20;
    let disk = tmpfs::Tmpfs::mount(48 * MIB);
    let dir = tempfile::tempdir().expect("tempdir");
    let logs = dir.path().join("logs");
    // The database off the small disk; the object store (the data folder's) and the worker's
    // scratch on it.
    let data = disk.path().join("data");
    let scratch = disk.path().join("scratch");
    std::fs::create_dir_all(&scratch).expect("scratch");
    let setup = Setup::default()
        .with(
            "DATABASE_URL",
            format!("sqlite://{}", dir.path().join("queue.db").display()),
        )
        .with("FLYSCAN_MIN_FREE_BYTES", MIB.to_string());
    let capture = simulate(dir.path(), 7);
    let token = setup.admin_token(&data, "faults");
    let addr = free_addr();
    let server = start_server(&setup, addr, &data, &logs, "server");
    let worker = start_worker(&setup, &data, Some(&scratch), &logs, "worker");
    let client = Client::new(&format!("http://{addr}"), &token).expect("client");

    // More than the disk holds: refused at creation, with the limit named.
    let refused = client
        .create_upload(100 * MIB, Some("huge.bin"), None)
        .await;
    match &refused {
        Err(ClientError::Problem(p)) => {
            assert_eq!(
                (p.status, p.code.as_str()),
                (507, "insufficient_storage"),
                "{p:?}"
            );
            assert!(p.limit.is_some(), "the limit is named: {p:?}");
        }
        other => panic!("an upload larger than the disk: {other:?}"),
    }

    // Accepted while it fits; the disk then fills up under it: 507, nothing acknowledged.
    let path = dir.path().join("fits.bin");
    random_file(&path, (6 * MIB) as usize, 5);
    let sha = sha256(&path).await;
    let id = client
        .create_upload(6 * MIB, Some("fits.bin"), Some(&sha))
        .await
        .expect("an upload that fits");
    let filler = disk.fill(64 << 10);
    let bytes = std::fs::read(&path).expect("read");
    let full = client.upload_chunk(id, 0, bytes.into()).await;
    assert_eq!(
        full.as_ref().err().and_then(status_of),
        Some(507),
        "a write into a full disk: {full:?}\n{}",
        server.tail()
    );
    let offset = offset_of(&client, id).await;
    assert_eq!(offset, 0, "nothing of the refused PATCH is acknowledged");
    std::fs::remove_file(&filler).expect("give the space back");
    let info = client
        .upload_file(
            &path,
            &UploadOptions {
                resume: Some(id),
                ..quick_options()
            },
            &|_, _| {},
        )
        .await
        .expect("the upload completes once space returns");
    assert_eq!(info.sha256.as_deref(), Some(sha.as_str()));

    // A job whose scratch folder cannot take its capture fails the attempt (retryable I/O),
    // and succeeds when it is retried with space.
    let files = upload_files(&client, &capture, &quick_options()).await;
    let filler = disk.fill(64 << 10);
    let cap = create_capture(&client, "scratch", files).await;
    let job = cap.validate_job.expect("a validate job");
    let failed = wait_job(&client, job, Duration::from_secs(60), |j| {
        j.last_error.is_some() || ended(j)
    })
    .await;
    let error = failed.last_error.clone().expect("the attempt failed");
    assert!(
        error.retryable && error.message.to_lowercase().contains("space"),
        "a full scratch disk fails the attempt with a retryable I/O error: {failed:#?}"
    );
    assert_ne!(
        failed.state,
        JobState::Failed,
        "retried, not failed: {failed:#?}"
    );
    std::fs::remove_file(&filler).expect("give the space back");
    let done = wait_job(&client, job, Duration::from_secs(120), ended).await;
    assert_eq!(
        done.state,
        JobState::Succeeded,
        "{done:#?}\n{}",
        tails(&[&server, &worker])
    );
    assert!(done.attempts >= 2, "{done:#?}");
    eprintln!(
        "full scratch disk: attempt 1 failed `{}` ({}); succeeded on attempt {}",
        error.code, error.message, done.attempts
    );
}
