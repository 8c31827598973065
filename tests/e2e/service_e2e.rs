//! The service end to end, across processes, as a survey company runs it: `flyscan demo` on
//! the embedded default (SQLite + local folder), and the scale-out shape — `flyscan serve
//! --workers 0`, two `flyscan worker` processes, PostgreSQL and S3 (moto) — each compared
//! with `flyscan rectify` run locally on the same capture: the same metrics; there, the 3D
//! viewer's files of the rectified and raw clouds are served node by node by Range requests.

use flyscan_pipeline::pose::{Camera, Input, Pose, Reference, World};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn exe() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_flyscan"));
    c.env("RUST_LOG", "warn");
    c
}

fn ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("flyscan runs");
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `flyscan eval` of a results folder; returns the method's and raw's median point errors.
fn medians(results: &Path, capture: &Path) -> (f64, f64) {
    ok(exe()
        .arg("eval")
        .arg(results)
        .arg("--truth")
        .arg(capture.join("truth"))
        .arg("--capture")
        .arg(capture));
    let text = std::fs::read_to_string(results.join("metrics.json")).expect("metrics.json");
    let m: serde_json::Value = serde_json::from_str(&text).expect("json");
    let get = |k: &str| m[k]["point_error_m"]["median"].as_f64().expect("a median");
    (get("method"), get("raw"))
}

fn rectify_locally(capture: &Path, out: &Path) -> (f64, f64) {
    ok(exe().arg("rectify").arg(capture).arg("-o").arg(out));
    medians(out, capture)
}

fn assert_same(service: (f64, f64), local: (f64, f64)) {
    assert!(
        service.0 < service.1 / 4.0,
        "service rectification {service:?}"
    );
    assert!(
        (service.0 - local.0).abs() <= 1e-6 + 1e-3 * local.0,
        "service {service:?} vs local {local:?}"
    );
}

#[test]
fn demo_on_the_embedded_default_matches_a_local_run() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("demo");
    let stdout =
        ok(exe()
            .arg("demo")
            .arg("--data")
            .arg(&data)
            .args(["--seed", "2", "--exit-when-done"]));
    assert!(stdout.contains("results:"), "{stdout}");
    // The dashboard's sign-in link carries a one-time code, never the token.
    let token = stdout
        .lines()
        .find_map(|l| l.strip_prefix("token:"))
        .map(str::trim)
        .expect("the token line");
    let link = stdout
        .lines()
        .find(|l| l.starts_with("dashboard: http://"))
        .expect("the dashboard line");
    assert!(link.contains("/#signin="), "{link}");
    assert!(!link.contains(token), "{link}");
    let capture = data.join("capture");
    let service = medians(&data.join("results"), &capture);
    let local = rectify_locally(&capture, &dir.path().join("local"));
    assert_same(service, local);
}

struct Kill(Vec<Child>);

impl Drop for Kill {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A service's variable, or None (skip, recorded) when the run opted out of the service.
fn service_var(service: &str, var: &str) -> Option<String> {
    flyscan_testenv::service_var(service, var, "service_e2e")
}

#[test]
fn scale_out_with_postgres_s3_and_two_workers_matches_a_local_run() {
    let (Some(db_base), Some(endpoint)) = (
        service_var("postgres", "FLYSCAN_TEST_DATABASE_URL"),
        service_var("s3", "FLYSCAN_TEST_S3_ENDPOINT"),
    ) else {
        return;
    };
    let bucket = std::env::var("FLYSCAN_TEST_S3_BUCKET").unwrap_or_else(|_| "flyscan-test".into());
    let tag = format!("e2e{}", std::process::id());
    let psql = Command::new("psql")
        .arg(&db_base)
        .args([
            "-v",
            "ON_ERROR_STOP=1",
            "-qc",
            &format!("CREATE SCHEMA {tag}"),
        ])
        .status()
        .expect("psql runs");
    assert!(psql.success(), "create the test schema");
    let sep = if db_base.contains('?') { '&' } else { '?' };
    let database_url = format!("{db_base}{sep}options[search_path]={tag}");
    let store_url = format!("s3://{bucket}/{tag}");
    let env = |c: &mut Command| {
        c.env("DATABASE_URL", &database_url)
            .env("FLYSCAN_STORE_URL", &store_url)
            .env("AWS_ENDPOINT", &endpoint)
            .env("AWS_ALLOW_HTTP", "true")
            .env("FLYSCAN_OPERATOR_TOKEN", OPERATOR_SECRET)
            .env_remove("FLYSCAN_WORKERS");
    };

    let dir = tempfile::tempdir().expect("tempdir");
    let capture = dir.path().join("capture");
    ok(exe()
        .args([
            "sim",
            "--scene",
            "hall",
            "--motion",
            "crane",
            "--scale",
            "tiny",
            "--seed",
            "4",
            "--give-extrinsic",
            "-o",
        ])
        .arg(&capture));

    let data = dir.path().join("service");
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    let addr = listener.local_addr().expect("addr");
    drop(listener);
    // Migrations run once, by `flyscan migrate`: before it, a server and a worker refuse the
    // empty database and say what to run; the second `migrate` has nothing left to do.
    for refused in [
        vec!["serve", "--workers", "0", "--listen", "127.0.0.1:0"],
        vec!["worker"],
    ] {
        let mut cmd = exe();
        env(&mut cmd);
        let out = cmd
            .args(&refused)
            .arg("--data")
            .arg(dir.path().join("refused"))
            .stdin(Stdio::null())
            .output()
            .expect("flyscan runs");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && stderr.contains("flyscan migrate"),
            "flyscan {} on an unmigrated database: {:?}\n{stderr}",
            refused[0],
            out.status
        );
    }
    let mut migrate = exe();
    env(&mut migrate);
    let out = migrate.arg("migrate").output().expect("flyscan runs");
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && said.contains("applied migrations"),
        "flyscan migrate: {said}"
    );
    let mut again = exe();
    env(&mut again);
    let out = again.arg("migrate").output().expect("flyscan runs");
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && said.contains("already current"),
        "flyscan migrate again: {said}"
    );
    let mut serve = exe();
    env(&mut serve);
    serve
        .args([
            "serve",
            "--workers",
            "0",
            "--listen",
            &addr.to_string(),
            "--data",
        ])
        .arg(&data)
        .stdin(Stdio::null());
    let mut children = Kill(vec![serve.spawn().expect("start serve")]);
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::net::TcpStream::connect(addr).is_err() {
        assert!(Instant::now() < deadline, "serve did not listen");
        std::thread::sleep(Duration::from_millis(100));
    }
    for i in 0..2 {
        let mut worker = exe();
        env(&mut worker);
        worker
            .arg("worker")
            .arg("--data")
            .arg(data.join(format!("worker{i}")))
            .stdin(Stdio::null());
        children.0.push(worker.spawn().expect("start a worker"));
    }
    let mut token = exe();
    env(&mut token);
    token
        .args([
            "token",
            "create",
            "--project",
            "e2e",
            "--role",
            "admin",
            "--data",
        ])
        .arg(&data);
    let token = ok(&mut token).trim().to_string();

    let results = dir.path().join("results");
    ok(exe()
        .args([
            "submit",
            "--server",
            &format!("http://{addr}"),
            "--token",
            &token,
            "--watch",
            "-o",
        ])
        .arg(&results)
        .arg(&capture));
    for f in [
        "rectified.e57",
        "rectified.copc.laz",
        "trajectory.tum",
        "diagnostics.json",
        "calibration.json",
    ] {
        assert!(results.join(f).exists(), "{f} was not downloaded");
    }
    // The stages ran in the worker processes; the server reports their durations.
    let metrics = http_get(addr, "/metrics");
    let finished = |kind: &str| {
        metrics
            .lines()
            .filter(|l| {
                l.starts_with(&format!(
                    "flyscan_stage_duration_seconds_count{{kind=\"{kind}\","
                ))
            })
            .count()
    };
    assert!(
        finished("rectify") > 0,
        "no rectify stage durations in\n{metrics}"
    );
    assert!(
        finished("validate") > 0,
        "no validate stage durations in\n{metrics}"
    );
    viewer_nodes_by_range(addr, &token, &results);
    let service = medians(&results, &capture);
    let local = rectify_locally(&capture, &dir.path().join("local"));
    assert_same(service, local);
}

/// A plain HTTP/1.0 GET with `token` and extra header lines: the status line and headers, and
/// the body's bytes.
fn http_get_bytes(
    addr: std::net::SocketAddr,
    path: &str,
    token: &str,
    extra: &str,
) -> (String, Vec<u8>) {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(addr).expect("connect");
    write!(
        stream,
        "GET {path} HTTP/1.0\r\nHost: {addr}\r\nAuthorization: Bearer {token}\r\n{extra}\r\n"
    )
    .expect("send");
    let mut bytes = Vec::new();
    stream.read_to_end(&mut bytes).expect("read");
    let split = bytes
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("an HTTP answer");
    let head = String::from_utf8_lossy(&bytes[..split]).into_owned();
    (head, bytes[split + 4..].to_vec())
}

/// The rectify job's viewer files (downloaded by `submit` into `results/viewer/`) decode as
/// the octree of the whole cloud, and a Range request for a node returns exactly its bytes of
/// the data file, from the object store behind the server (S3 here).
fn viewer_nodes_by_range(addr: std::net::SocketAddr, token: &str, results: &Path) {
    use flyscan_pipeline::lod::{LodIndex, decode_node};
    let (head, body) = http_get_bytes(addr, "/v1/jobs?kind=rectify", token, "");
    assert!(head.contains(" 200 "), "{head}");
    let list: serde_json::Value = serde_json::from_slice(&body).expect("a job list");
    let job = list["jobs"][0]["id"].as_str().expect("the rectify job");
    let points_out = list["jobs"][0]["result"]["points_out"].as_u64();
    for cloud in ["rectified", "raw"] {
        let index: LodIndex = serde_json::from_slice(
            &std::fs::read(results.join(format!("viewer/{cloud}.lod.json"))).expect("the index"),
        )
        .expect("a viewer index");
        let data = std::fs::read(results.join("viewer").join(&index.data)).expect("the data");
        assert_eq!(
            index.nodes.iter().map(|n| n.points).sum::<u64>(),
            index.points
        );
        if cloud == "rectified" {
            assert_eq!(Some(index.points), points_out, "every rectified point once");
        }
        let mut decoded = 0;
        for (k, node) in index.nodes.iter().enumerate() {
            let span = &data[node.offset as usize..(node.offset + node.length) as usize];
            let record = decode_node(&index, node, span).expect("a node decodes");
            decoded += record.points.len() as u64;
            // The first, a middle and the last node through the API by Range.
            if k == 0 || k == index.nodes.len() / 2 || k + 1 == index.nodes.len() {
                let (head, body) = http_get_bytes(
                    addr,
                    &format!("/v1/jobs/{job}/artifacts/viewer%2F{cloud}.lod.bin"),
                    token,
                    &format!(
                        "Range: bytes={}-{}\r\n",
                        node.offset,
                        node.offset + node.length - 1
                    ),
                );
                assert!(head.contains(" 206 "), "{head}");
                assert!(
                    head.to_ascii_lowercase().contains(&format!(
                        "content-range: bytes {}-{}/{}",
                        node.offset,
                        node.offset + node.length - 1,
                        data.len()
                    )),
                    "{head}"
                );
                assert!(
                    body == span,
                    "node {k} of {cloud}: the range is not its bytes"
                );
            }
        }
        assert_eq!(decoded, index.points);
    }
}

/// The operator credential the scale-out servers are started with: the queue's figures in
/// /metrics are the operator's (they count every project's jobs).
const OPERATOR_SECRET: &str = "e2e-operator-secret";

/// The body of a plain HTTP/1.0 GET as the operator (no client library needed for one scrape).
fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(addr).expect("connect");
    write!(
        stream,
        "GET {path} HTTP/1.0\r\nHost: {addr}\r\nAuthorization: Bearer {OPERATOR_SECRET}\r\n\r\n"
    )
    .expect("send");
    let mut text = String::new();
    stream.read_to_string(&mut text).expect("read");
    let (head, body) = text.split_once("\r\n\r\n").expect("an HTTP answer");
    assert!(
        head.starts_with("HTTP/1.0 200") || head.starts_with("HTTP/1.1 200"),
        "{head}"
    );
    body.to_owned()
}

/// `T_W1_W2` from the truth: W = the camera at a capture's first frame exposure midpoint.
fn truth_between(first: &Path, second: &Path) -> Pose<Reference, Input> {
    let world = |dir: &Path| {
        let c = flyscan_pipeline::capture::Capture::open(dir).expect("capture");
        flyscan_pipeline::evaluate::Truth::read(&dir.join("truth"))
            .expect("truth")
            .t_scene_camera
            .pose_at(c.frames[0].t_mid_s())
            .expect("truth covers the first frame")
    };
    // The first capture's W is the alignment's frame; the second's camera there is its W.
    let t: Pose<World, Camera> = Pose::world_at(&world(first)) * world(second);
    t.relabel_unchecked()
}

#[test]
fn a_survey_of_two_captures_on_the_embedded_default_aligns_them() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Two balloon flights over the temple, 10 m and 90° apart.
    let flights = [
        ("north", "1", None),
        ("east", "2", Some(("-26,-16,17", "90"))),
    ];
    for (name, seed, place) in flights {
        let mut sim = exe();
        sim.args([
            "sim",
            "--scene",
            "temple",
            "--motion",
            "balloon",
            "--scale",
            "tiny",
            "--seed",
            seed,
            "--give-extrinsic",
        ]);
        if let Some((origin, heading)) = place {
            sim.args(["--origin", origin, "--heading", heading]);
        }
        ok(sim.arg("-o").arg(dir.path().join(name)));
    }
    let data = dir.path().join("service");
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    let addr = listener.local_addr().expect("addr");
    drop(listener);
    let token = ok(exe()
        .args([
            "token",
            "create",
            "--project",
            "survey",
            "--role",
            "admin",
            "--data",
        ])
        .arg(&data))
    .trim()
    .to_string();
    let mut serve = exe();
    serve
        .args([
            "serve",
            "--workers",
            "2",
            "--listen",
            &addr.to_string(),
            "--data",
        ])
        .arg(&data)
        .env_remove("DATABASE_URL")
        .env_remove("FLYSCAN_STORE_URL")
        .env_remove("FLYSCAN_WORKERS")
        .stdin(Stdio::null());
    let _service = Kill(vec![serve.spawn().expect("start serve")]);
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::net::TcpStream::connect(addr).is_err() {
        assert!(Instant::now() < deadline, "serve did not listen");
        std::thread::sleep(Duration::from_millis(100));
    }

    let results = dir.path().join("results");
    let stdout = ok(exe()
        .args([
            "submit",
            "--server",
            &format!("http://{addr}"),
            "--token",
            &token,
            "--kind",
            "survey",
            "--watch",
            "-o",
        ])
        .arg(&results)
        .arg(dir.path().join("north"))
        .arg(dir.path().join("east")));
    assert_eq!(stdout.matches("(survey) queued").count(), 1, "{stdout}");
    for f in [
        "merged.e57",
        "transforms.json",
        "diagnostics.json",
        "top_view.png",
        "survey.json",
        "rectified/north/rectified.e57",
        "rectified/east/trajectory.tum",
    ] {
        assert!(results.join(f).exists(), "{f} was not downloaded");
    }
    let transforms =
        flyscan_pipeline::align::output::TransformsFile::read(&results.join("transforms.json"))
            .expect("transforms.json");
    let found = transforms.poses();
    assert_eq!(found.len(), 2);
    let truth = truth_between(&dir.path().join("north"), &dir.path().join("east"));
    let dt = (found[1].translation() - truth.translation()).norm();
    let dr = found[1].rotation().angle_to(truth.rotation()).to_degrees();
    assert!(
        dt < 0.15 && dr < 0.6,
        "east in north's frame is {dt:.3} m / {dr:.3}° off the truth"
    );
}
