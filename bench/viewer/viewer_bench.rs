//! The 3D viewer's time to first picture on a multi-million-point cloud: simulates the scan of
//! a capture (default the hall at standard scale, 2.8 M points; one frame only, since the
//! viewer needs the cloud alone), moves it into W by the rig's extrinsic, builds its
//! level-of-detail files (timed), publishes them as a rectify job's `viewer/rectified.lod.*`
//! artifacts in a fresh data folder (the store's own calls, as a worker does), starts
//! `flyscan serve` on it and opens the viewer in headless Chromium (1280x800) a few times,
//! reading the page's own marks: the first frame with points drawn and the moment every node
//! the camera wants is drawn (both from the page load's start).
//!
//!   cargo run --example viewer_bench -- [SCENE] [SCALE] [RUNS]     (bench/viewer/run.sh)
//!
//! Needs `chromedriver` and `chromium` (Debian's) and the `flyscan` binary (FLYSCAN_BIN,
//! default the target folder's debug build).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder};
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::lod::{LodConfig, raw_view, write_lod_files};
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};
use flyscan_store::{
    ArtifactPut, Attempt, BlobStore, JobClaim, JobCreate, Role, SystemClock, TokenCreate,
};
use serde_json::json;

struct Kill(Vec<Child>);

impl Drop for Kill {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    listener.local_addr().expect("addr").port()
}

fn wait_listening(port: u16) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "port {port} did not listen");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn flyscan_bin() -> PathBuf {
    std::env::var_os("FLYSCAN_BIN").map_or_else(
        || {
            let target = std::env::var_os("CARGO_TARGET_DIR").unwrap_or_else(|| "target".into());
            Path::new(&target).join("debug/flyscan")
        },
        PathBuf::from,
    )
}

/// Publishes every file of `dir` as an artifact of a new succeeded rectify job; returns the
/// job's id and a viewer token.
async fn publish(data: &Path, dir: &Path, files: &[&str]) -> (String, String) {
    std::fs::create_dir_all(data).expect("the data folder");
    let url = flyscan_store::config::default_database_url(data);
    let store = flyscan_store::connect(&url, Arc::new(SystemClock))
        .await
        .expect("the store");
    let blobs = BlobStore::from_url(&flyscan_store::config::default_store_url(data))
        .expect("the object store");
    let project = store.project_create("bench").await.expect("a project");
    let token = store
        .token_create(TokenCreate {
            project_id: project.id,
            role: Role::Viewer,
            label: "viewer bench".into(),
            expires_at: None,
        })
        .await
        .expect("a token");
    let job = store
        .job_create(JobCreate::new(
            project.id,
            "rectify",
            json!({"captures": [uuid::Uuid::nil()]}),
        ))
        .await
        .expect("a job")
        .job;
    let claimed = store
        .job_claim(JobClaim {
            worker_id: "bench".into(),
            kinds: vec!["rectify".into()],
            lease: Duration::from_secs(600),
        })
        .await
        .expect("claim")
        .expect("the job");
    let attempt = Attempt::of(&claimed);
    for name in files {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).expect("read an output");
        use sha2::Digest;
        let sha256 = hex::encode(sha2::Sha256::digest(&bytes));
        let key = format!(
            "jobs/{}/a{}/artifacts/viewer/{name}",
            job.id, attempt.attempt
        );
        blobs.put_file(&key, &path).await.expect("put");
        store
            .artifact_put(ArtifactPut {
                attempt,
                name: format!("viewer/{name}"),
                size: bytes.len() as u64,
                sha256,
                object_key: key,
                content_type: if name.ends_with(".json") {
                    "application/json".into()
                } else {
                    "application/octet-stream".into()
                },
            })
            .await
            .expect("record the artifact");
    }
    store
        .job_complete(attempt, json!({}))
        .await
        .expect("complete the job");
    (job.id.to_string(), token.secret)
}

async fn browser(port: u16, binary: &str) -> Client {
    let mut caps = serde_json::Map::new();
    caps.insert(
        "goog:chromeOptions".into(),
        json!({
            "binary": binary,
            "args": ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                     "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                     "--window-size=1280,800"],
        }),
    );
    ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
        .capabilities(caps)
        .connect(&format!("http://127.0.0.1:{port}"))
        .await
        .expect("a chromedriver session")
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let scene = match args.first().map_or("hall", String::as_str) {
        "temple" => SceneKind::Temple,
        _ => SceneKind::Hall,
    };
    let scale = match args.get(1).map_or("standard", String::as_str) {
        "tiny" => Scale::Tiny,
        "small" => Scale::Small,
        _ => Scale::Standard,
    };
    let runs: usize = args.get(2).and_then(|r| r.parse().ok()).unwrap_or(3);
    let work = tempfile::tempdir().expect("tempdir");

    let started = Instant::now();
    let capture_dir = work.path().join("capture");
    let config = SimConfig {
        give_extrinsic: true,
        max_frames: Some(1),
        ..SimConfig::new(scene, MotionKind::Balloon, scale, 1)
    };
    flyscan_sim::simulate(&config, &capture_dir, &|_| {}).expect("simulate");
    let capture = Capture::open(&capture_dir).expect("open the capture");
    let extrinsic = capture
        .rig
        .extrinsic
        .as_ref()
        .expect("the rig's extrinsic")
        .camera_from_scanner();
    let cloud = raw_view(&capture.scan, &extrinsic);
    eprintln!(
        "simulated {} points in {:.1} s",
        cloud.len(),
        started.elapsed().as_secs_f64()
    );
    let out = work.path().join("viewer");
    let built = Instant::now();
    let index = write_lod_files(&out, "rectified", &cloud, None, &LodConfig::default())
        .expect("the LOD files");
    let build_s = built.elapsed().as_secs_f64();
    let data_bytes = std::fs::metadata(out.join(&index.data))
        .expect("data")
        .len();
    let depth = index.nodes.iter().map(|n| n.level).max().unwrap_or(0);
    drop(cloud);

    let data = work.path().join("service");
    let (job, token) = publish(&data, &out, &["rectified.lod.json", "rectified.lod.bin"]).await;
    let port = free_port();
    let mut children = Kill(vec![
        Command::new(flyscan_bin())
            .args([
                "serve",
                "--workers",
                "0",
                "--listen",
                &format!("127.0.0.1:{port}"),
                "--data",
            ])
            .arg(&data)
            .env("RUST_LOG", "warn")
            .env_remove("DATABASE_URL")
            .env_remove("FLYSCAN_STORE_URL")
            .stdin(Stdio::null())
            .spawn()
            .expect("start flyscan serve"),
    ]);
    wait_listening(port);
    let driver_port = free_port();
    let driver =
        std::env::var("FLYSCAN_TEST_CHROMEDRIVER").unwrap_or_else(|_| "chromedriver".into());
    let chromium =
        std::env::var("FLYSCAN_TEST_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    children.0.push(
        Command::new(driver)
            .arg(format!("--port={driver_port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start chromedriver"),
    );
    wait_listening(driver_port);
    let client = browser(driver_port, &chromium).await;
    let base = format!("http://127.0.0.1:{port}");
    client.goto(&base).await.expect("open");
    client
        .execute(
            "sessionStorage.setItem('flyscan.token', arguments[0]); return true;",
            vec![json!(token)],
        )
        .await
        .expect("sign in");
    let mut rows = Vec::new();
    for run in 0..runs {
        client
            .goto(&format!("{base}/#/view/{job}"))
            .await
            .expect("the viewer");
        // A page load of its own, so the page's clock starts at this load.
        client.refresh().await.expect("reload");
        let deadline = Instant::now() + Duration::from_secs(300);
        let marks = loop {
            let v = client
                .execute(
                    "const s = document.getElementById('viewer-status'); return s ? [s.dataset.state || '', Number(s.dataset.firstFrameMs || 0), Number(s.dataset.completeMs || 0), Number(s.dataset.points || 0)] : null;",
                    Vec::new(),
                )
                .await
                .expect("read the marks");
            if v[0] == json!("complete") {
                break v;
            }
            assert!(v[0] != json!("failed"), "the viewer failed");
            assert!(Instant::now() < deadline, "the viewer did not finish: {v}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        let first = marks[1].as_f64().unwrap_or(f64::NAN) / 1000.0;
        let complete = marks[2].as_f64().unwrap_or(f64::NAN) / 1000.0;
        let drawn = marks[3].as_u64().unwrap_or(0);
        eprintln!(
            "run {run}: first frame {first:.2} s, full detail in view {complete:.2} s, {drawn} points drawn"
        );
        rows.push((first, complete, drawn));
    }
    let png = client.screenshot().await.expect("a screenshot");
    let shot = std::env::temp_dir().join("viewer_bench.png");
    std::fs::write(&shot, png).expect("write the screenshot");
    client.close().await.expect("close");

    println!(
        "cloud: {} points, {} nodes, depth {depth}, {:.1} MiB of node data; LOD build {build_s:.2} s",
        index.points,
        index.nodes.len(),
        data_bytes as f64 / (1 << 20) as f64
    );
    println!("| run | first frame s | full detail in view s | points drawn |");
    println!("|---|---|---|---|");
    for (i, (first, complete, drawn)) in rows.iter().enumerate() {
        println!("| {} | {first:.2} | {complete:.2} | {drawn} |", i + 1);
    }
    println!("screenshot: {}", shot.display());
}
