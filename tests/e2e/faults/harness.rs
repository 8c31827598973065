//! The processes of a fault test: `flyscan serve` and `flyscan worker` started from the real
//! binary with a test's environment, each logging to its own file, stopped by its own PID
//! (SIGKILL for the faults, at the latest when the test's guard drops); and the small client
//! steps every test shares (a token, a capture uploaded file by file, waiting for a job).
//! Shared with the hostile corpus (tests/e2e/hostile), which uses part of it.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use flyscan_api::client::{Client, UploadOptions};
use flyscan_api::{CaptureCreate, CaptureFileRef, CaptureKind, Job, JobState};

/// The `flyscan` binary with a quiet log and none of the caller's service variables.
pub fn exe() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_flyscan"));
    c.env("RUST_LOG", "warn")
        .env_remove("DATABASE_URL")
        .env_remove("FLYSCAN_STORE_URL")
        .env_remove("FLYSCAN_WORKERS")
        .env_remove("FLYSCAN_DATA")
        .stdin(Stdio::null());
    c
}

/// Runs a command to success; its stdout.
pub fn ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("flyscan runs");
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A free loopback port (bound and released: the service binds it next).
pub fn free_addr() -> SocketAddr {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    listener.local_addr().expect("addr")
}

/// Where a service keeps its state and how its processes reach it: environment variables
/// given to every process of the test.
#[derive(Debug, Clone, Default)]
pub struct Setup {
    pub env: BTreeMap<String, String>,
}

impl Setup {
    pub fn with(mut self, var: &str, value: impl Into<String>) -> Self {
        self.env.insert(var.to_owned(), value.into());
        self
    }

    fn apply(&self, cmd: &mut Command) {
        for (k, v) in &self.env {
            cmd.env(k, v);
        }
    }

    /// `flyscan token create` for a new admin of `project` (against the setup's database).
    pub fn admin_token(&self, data: &Path, project: &str) -> String {
        let mut cmd = exe();
        self.apply(&mut cmd);
        cmd.args(["token", "create", "--project", project, "--role", "admin"])
            .arg("--data")
            .arg(data);
        ok(&mut cmd).trim().to_owned()
    }
}

/// One running `flyscan` process of a test, its output in a log file.
pub struct Proc {
    pub name: String,
    child: Option<Child>,
    pub log: PathBuf,
}

impl Proc {
    fn spawn(name: &str, mut cmd: Command, logs: &Path) -> Proc {
        std::fs::create_dir_all(logs).expect("log folder");
        let log = logs.join(format!("{name}.log"));
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .expect("log file");
        cmd.stdout(file.try_clone().expect("log handle"))
            .stderr(file);
        let child = cmd.spawn().unwrap_or_else(|e| panic!("start {name}: {e}"));
        Proc {
            name: name.to_owned(),
            child: Some(child),
            log,
        }
    }

    /// The process's id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map(Child::id).unwrap_or(0)
    }

    /// SIGKILL, and reap it: no shutdown code runs.
    pub fn kill9(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }

    /// Whether the process is still running.
    pub fn alive(&mut self) -> bool {
        match self.child.as_mut() {
            Some(c) => matches!(c.try_wait(), Ok(None)),
            None => false,
        }
    }

    /// The last lines of its log (for failure messages).
    pub fn tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        let from = lines.len().saturating_sub(40);
        format!(
            "--- {} ({}) ---\n{}",
            self.name,
            self.log.display(),
            lines[from..].join("\n")
        )
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// `flyscan serve --workers 0` on `addr` with data in `data`; returns once it listens.
pub fn start_server(setup: &Setup, addr: SocketAddr, data: &Path, logs: &Path, name: &str) -> Proc {
    let mut cmd = exe();
    setup.apply(&mut cmd);
    cmd.args([
        "serve",
        "--workers",
        "0",
        "--listen",
        &addr.to_string(),
        "--data",
    ])
    .arg(data);
    let mut proc = Proc::spawn(name, cmd, logs);
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::net::TcpStream::connect(addr).is_err() {
        assert!(proc.alive(), "the server exited\n{}", proc.tail());
        assert!(
            Instant::now() < deadline,
            "the server did not listen\n{}",
            proc.tail()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    proc
}

/// `flyscan worker` with scratch files under `tmpdir` (its TMPDIR) when given.
pub fn start_worker(
    setup: &Setup,
    data: &Path,
    tmpdir: Option<&Path>,
    logs: &Path,
    name: &str,
) -> Proc {
    let mut cmd = exe();
    setup.apply(&mut cmd);
    cmd.arg("worker").arg("--data").arg(data);
    if let Some(tmp) = tmpdir {
        cmd.env("TMPDIR", tmp);
    }
    Proc::spawn(name, cmd, logs)
}

/// The failure messages' appendix: every process's log tail.
pub fn tails(procs: &[&Proc]) -> String {
    procs
        .iter()
        .map(|p| p.tail())
        .collect::<Vec<_>>()
        .join("\n")
}

/// `flyscan sim` of a tiny crane capture with its extrinsic given (a rectify job's input).
pub fn simulate(dir: &Path, seed: u32) -> PathBuf {
    let out = dir.join(format!("capture{seed}"));
    ok(exe()
        .args([
            "sim", "--scene", "hall", "--motion", "crane", "--scale", "tiny",
        ])
        .args(["--seed", &seed.to_string(), "--give-extrinsic", "-o"])
        .arg(&out));
    out
}

/// The files of a capture folder as capture paths (`frames/000000.jpg`), `truth/` and
/// `preview.png` left out.
pub fn capture_files(root: &Path) -> Vec<(String, PathBuf)> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<(String, PathBuf)>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir)
            .expect("read the capture")
            .map(|e| e.expect("entry").path())
            .collect();
        entries.sort();
        for path in entries {
            let rel = path
                .strip_prefix(root)
                .expect("inside")
                .to_string_lossy()
                .replace('\\', "/");
            // The simulator's extras: the truth and a preview picture.
            if rel == "truth" || rel == "preview.png" {
                continue;
            }
            if path.is_dir() {
                walk(root, &path, out);
            } else {
                out.push((rel, path));
            }
        }
    }
    let mut out = Vec::new();
    walk(root, root, &mut out);
    out
}

/// Uploads a capture folder's files one by one (resumable, verified by the server).
pub async fn upload_files(
    client: &Client,
    root: &Path,
    options: &UploadOptions,
) -> Vec<CaptureFileRef> {
    let mut files = Vec::new();
    for (rel, path) in capture_files(root) {
        let info = client
            .upload_file(&path, options, &|_, _| {})
            .await
            .unwrap_or_else(|e| panic!("upload {rel}: {e}"));
        files.push(CaptureFileRef {
            path: rel,
            upload_id: info.id,
        });
    }
    files
}

/// Creates an aerial capture of uploaded files; it comes with its validate job.
pub async fn create_capture(
    client: &Client,
    name: &str,
    files: Vec<CaptureFileRef>,
) -> flyscan_api::Capture {
    client
        .create_capture(&CaptureCreate {
            name: name.to_owned(),
            kind: CaptureKind::Aerial,
            files,
            archive: None,
        })
        .await
        .expect("create the capture")
}

/// Uploads a capture folder file by file and creates the capture.
pub async fn upload_capture(
    client: &Client,
    root: &Path,
    name: &str,
    options: &UploadOptions,
) -> flyscan_api::Capture {
    let files = upload_files(client, root, options).await;
    create_capture(client, name, files).await
}

/// Polls a job until `done` holds for it (or `within` passes: a panic with the last state).
pub async fn wait_job(
    client: &Client,
    id: uuid::Uuid,
    within: Duration,
    done: impl Fn(&Job) -> bool,
) -> Job {
    let deadline = Instant::now() + within;
    let mut last = None;
    loop {
        match client.job(id).await {
            Ok(job) if done(&job) => return job,
            Ok(job) => last = Some(job),
            Err(_) => {} // the server may be restarting or its database away
        }
        assert!(
            Instant::now() < deadline,
            "job {id} did not reach the expected state within {within:?}; last seen {last:#?}"
        );
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

/// Whether a job has ended.
pub fn ended(job: &Job) -> bool {
    matches!(
        job.state,
        JobState::Succeeded | JobState::Failed | JobState::Cancelled
    )
}

/// Downloads every artifact of a job (each verified against its SHA-256 by the client) and
/// returns name → SHA-256; fails on a repeated name.
pub async fn artifacts(client: &Client, job: uuid::Uuid, dest: &Path) -> BTreeMap<String, String> {
    let list = client.artifacts(job).await.expect("list the artifacts");
    let mut out = BTreeMap::new();
    for a in &list {
        client
            .download_artifact(job, a, &dest.join(&a.name), &|_, _| {})
            .await
            .unwrap_or_else(|e| panic!("download {}: {e}", a.name));
        assert!(
            out.insert(a.name.clone(), a.sha256.clone()).is_none(),
            "artifact {} listed twice",
            a.name
        );
    }
    out
}

/// Hex SHA-256 of a local file.
pub async fn sha256(path: &Path) -> String {
    flyscan_api::client::sha256_file(path)
        .await
        .expect("hash a file")
}
