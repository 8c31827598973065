//! The dashboard in a real browser (headless Chromium through chromedriver, driven with
//! fantoccini): `flyscan serve` with its in-process worker, a field team's uploader signs in,
//! uploads a tiny simulated capture through the page (an archive, with tus), starts its
//! rectification and watches it reach `succeeded` live, the stage changing on screen without
//! a reload; the results (files, pictures) appear; a viewer sees the jobs but no upload or
//! cancel control; another project's token sees none of them. The 3D viewer opens the job's
//! rectified cloud from its level-of-detail files (a node fetched by HTTP Range is exactly its
//! bytes of the file), draws points on a WebGL canvas, toggles to the raw cloud and another
//! colour, and a click on a drawn point shows its coordinates. Screenshots of every page are
//! written under the target folder (`CARGO_TARGET_TMPDIR/dashboard/`).
//!
//! The browser reaches the service through a relay that cuts the connection of the first
//! upload in the middle of its body ([`cut_proxy`]): the page's tus upload resumes and
//! completes, at its full length and with the SHA-256 the page sent verified by the server.
//! A second job evaluates the rectification against a static ground capture of the same hall
//! (uploaded by the API): its page shows the reference card (the registration's verdict, every
//! series' figures, the histogram drawn), and the 3D viewer opens its evaluated cloud with
//! the per-point error colouring available and changing the picture.
//!
//! Needs chromedriver and Chromium (`scripts/services.sh` installs Debian's `chromium` and
//! `chromium-driver` and sets `FLYSCAN_TEST_CHROMEDRIVER`); opted out with
//! `FLYSCAN_TEST_SKIP=browser`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::actions::{InputSource, MOUSE_BUTTON_LEFT, MouseActions, PointerAction};
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::json;

#[path = "dashboard/cut_proxy.rs"]
mod cut_proxy;

const TEST: &str = "dashboard_browser";

fn exe() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_flyscan"));
    c.env("RUST_LOG", "warn");
    c
}

fn ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("the command runs");
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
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

fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    listener.local_addr().expect("addr").port()
}

fn wait_listening(port: u16, what: &str) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "{what} did not listen");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn token(data: &Path, project: &str, role: &str) -> String {
    ok(exe()
        .args([
            "token",
            "create",
            "--project",
            project,
            "--role",
            role,
            "--data",
        ])
        .arg(data))
    .trim()
    .to_owned()
}

/// Writes a screenshot of the page as `name.png` under the target folder.
async fn screenshot(client: &Client, dir: &Path, name: &str) {
    let png = client.screenshot().await.expect("a screenshot");
    std::fs::write(dir.join(format!("{name}.png")), png).expect("write the screenshot");
}

/// Evaluates `script` (a function body that returns a value) in the page.
async fn eval(client: &Client, script: &str) -> serde_json::Value {
    client
        .execute(script, Vec::new())
        .await
        .expect("script runs")
}

/// Waits until `script` returns true, or fails with `what` after `timeout`.
async fn wait_for(client: &Client, script: &str, timeout: Duration, what: &str) {
    let deadline = Instant::now() + timeout;
    loop {
        if eval(client, script).await == json!(true) {
            return;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(150)).await;
    }
}

async fn sign_in(client: &Client, base: &str, secret: &str) {
    client.goto(base).await.expect("open the dashboard");
    // A new sign-in: forget the last one (the token lives in session storage only).
    eval(client, "sessionStorage.clear(); return true;").await;
    client.goto(&format!("{base}/#/jobs")).await.expect("open");
    client.refresh().await.expect("reload");
    let field = client
        .wait()
        .at_most(Duration::from_secs(10))
        .for_element(Locator::Css("#token"))
        .await
        .expect("the sign-in form");
    field.send_keys(secret).await.expect("type the token");
    client
        .find(Locator::Css("#sign-in-form button[type=submit]"))
        .await
        .expect("the sign-in button")
        .click()
        .await
        .expect("sign in");
    wait_for(
        client,
        "return !document.getElementById('who').hidden && document.getElementById('live').dataset.status === 'live';",
        Duration::from_secs(15),
        "the signed-in header with a live event stream",
    )
    .await;
    let stored = eval(client, "return sessionStorage.getItem('flyscan.token');").await;
    assert_eq!(
        stored,
        json!(secret),
        "the token is kept in session storage"
    );
    let url = client.current_url().await.expect("url");
    assert!(
        !url.as_str().contains(secret),
        "the token is never in the URL"
    );
    let cookies = eval(client, "return document.cookie;").await;
    assert_eq!(cookies, json!(""), "no cookie is set");
}

/// The share of the viewer's canvas that is not background, and the mean colour of the rest.
const CANVAS_PIXELS: &str = r#"
const c = document.getElementById('viewer-canvas');
const t = document.createElement('canvas');
t.width = c.width; t.height = c.height;
const g = t.getContext('2d');
g.drawImage(c, 0, 0);
const d = g.getImageData(0, 0, t.width, t.height).data;
let lit = 0, r = 0, gr = 0, b = 0;
for (let i = 0; i < d.length; i += 4) {
  if (Math.abs(d[i] - 16) + Math.abs(d[i + 1] - 22) + Math.abs(d[i + 2] - 29) > 24) {
    lit += 1; r += d[i]; gr += d[i + 1]; b += d[i + 2];
  }
}
return [lit / (d.length / 4), [r / Math.max(lit, 1), gr / Math.max(lit, 1), b / Math.max(lit, 1)]];
"#;

/// Fetches the cloud's index, the whole data file and one node by a Range request, as the
/// viewer does: [status, content-range, node bytes equal to the file's span, point counts add
/// up, node spans tile the file].
const RANGE_CHECK: &str = r#"
const done = arguments[arguments.length - 1];
const job = arguments[0];
(async () => {
  const h = { Authorization: 'Bearer ' + sessionStorage.getItem('flyscan.token') };
  const base = `/v1/jobs/${job}/artifacts/viewer%2Frectified.lod`;
  const index = await (await fetch(base + '.json', { headers: h })).json();
  const whole = new Uint8Array(await (await fetch(base + '.bin', { headers: h })).arrayBuffer());
  const n = index.nodes[index.nodes.length - 1];
  const r = await fetch(base + '.bin', { headers: { ...h, Range: `bytes=${n.offset}-${n.offset + n.length - 1}` } });
  const part = new Uint8Array(await r.arrayBuffer());
  const same = part.length === n.length && part.every((v, i) => v === whole[n.offset + i]);
  const points = index.nodes.reduce((s, x) => s + x.points, 0) === index.points;
  const tiles = index.nodes.reduce((s, x) => s + x.length, 0) === whole.length;
  return [r.status, r.headers.get('content-range'), same, points, tiles, index.nodes.length];
})().then(done, (e) => done(String(e)));
"#;

/// The viewer on the job's results: opens, draws, toggles, picks (about ten seconds).
async fn view_in_3d(client: &Client, job_id: &str, shots: &Path) {
    let started = Instant::now();
    let range = client
        .execute_async(RANGE_CHECK, vec![json!(job_id)])
        .await
        .expect("the range check runs");
    let expected_range = json!([206, range[1].clone(), true, true, true, range[5].clone()]);
    assert_eq!(range, expected_range, "a node's Range request: {range}");
    assert!(
        range[1].as_str().is_some_and(|r| r.starts_with("bytes ")),
        "{range}"
    );
    wait_for(
        client,
        "return !!document.getElementById('view-3d');",
        Duration::from_secs(10),
        "the View in 3D link",
    )
    .await;
    eval(
        client,
        "document.getElementById('view-3d').click(); return true;",
    )
    .await;
    let complete = "const s = document.getElementById('viewer-status'); return !!s && s.dataset.state === 'complete' && Number(s.dataset.points) > 0;";
    wait_for(
        client,
        complete,
        Duration::from_secs(30),
        "the rectified cloud drawn",
    )
    .await;
    // Let the last frame land on the canvas.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let rectified = eval(client, CANVAS_PIXELS).await;
    let share = rectified[0].as_f64().unwrap_or(0.0);
    assert!(share > 0.03, "only {share} of the canvas shows points");
    assert_eq!(
        eval(
            client,
            "return document.getElementById('viewer-mode-error').disabled;"
        )
        .await,
        json!(true),
        "a cloud without per-point error greys that colour out"
    );
    screenshot(client, shots, "10-viewer-rectified").await;

    // The raw cloud, coloured by time.
    eval(
        client,
        "document.getElementById('viewer-cloud-raw').click(); return true;",
    )
    .await;
    wait_for(
        client,
        &format!("return document.getElementById('viewer-cloud-raw').checked && document.getElementById('viewer-status').textContent.includes(' of ') && (() => {{ {complete} }})();"),
        Duration::from_secs(30),
        "the raw cloud drawn",
    )
    .await;
    let before = eval(client, CANVAS_PIXELS).await;
    eval(
        client,
        "document.getElementById('viewer-mode-time').click(); return true;",
    )
    .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let after = eval(client, CANVAS_PIXELS).await;
    assert!(after[0].as_f64().unwrap_or(0.0) > 0.03, "raw: {after}");
    let colour_moved: f64 = (0..3)
        .map(|k| (before[1][k].as_f64().unwrap_or(0.0) - after[1][k].as_f64().unwrap_or(0.0)).abs())
        .sum();
    assert!(
        colour_moved > 10.0,
        "colouring by time changed nothing: {before} {after}"
    );
    screenshot(client, shots, "11-viewer-raw-time").await;

    // A click on a drawn point (the lit pixel nearest the canvas's centre) shows it.
    let spot = eval(
        client,
        r#"
const c = document.getElementById('viewer-canvas');
c.scrollIntoView({ block: 'center' });
const g = c.getContext('webgl2') || c.getContext('webgl');
const w = g.drawingBufferWidth, h = g.drawingBufferHeight;
const d = new Uint8Array(w * h * 4);
g.readPixels(0, 0, w, h, g.RGBA, g.UNSIGNED_BYTE, d);
let best = null;
for (let y = 0; y < h; y += 1) for (let x = 0; x < w; x += 1) {
  const i = 4 * (y * w + x);
  if (Math.abs(d[i] - 16) + Math.abs(d[i + 1] - 22) + Math.abs(d[i + 2] - 29) <= 24) continue;
  const dist = Math.hypot(x - w / 2, y - h / 2);
  if (!best || dist < best[2]) best = [x, h - 1 - y, dist];
}
const r = c.getBoundingClientRect();
return best && [r.left + best[0] * r.width / w, r.top + best[1] * r.height / h];
"#,
    )
    .await;
    let (x, y) = (
        spot[0].as_f64().expect("a lit pixel"),
        spot[1].as_f64().expect("a lit pixel"),
    );
    let click = MouseActions::new("mouse".into())
        .then(PointerAction::MoveTo {
            duration: None,
            x: x.round(),
            y: y.round(),
        })
        .then(PointerAction::Down {
            button: MOUSE_BUTTON_LEFT,
        })
        .then(PointerAction::Up {
            button: MOUSE_BUTTON_LEFT,
        });
    client
        .perform_actions(click)
        .await
        .expect("click the point");
    wait_for(
        client,
        "return !!document.getElementById('viewer-pick').dataset.picked;",
        Duration::from_secs(5),
        "the picked point's coordinates",
    )
    .await;
    let picked = eval(
        client,
        "return [JSON.parse(document.getElementById('viewer-pick').dataset.picked), document.getElementById('viewer-pick').textContent];",
    )
    .await;
    let xyz: Vec<f64> = serde_json::from_value(picked[0].clone()).expect("three coordinates");
    assert!(
        xyz.len() == 3 && xyz.iter().all(|v| v.is_finite()),
        "{picked}"
    );
    let text = picked[1].as_str().unwrap_or_default();
    assert!(text.contains(&format!("x {:.3} m", xyz[0])), "{text}");
    screenshot(client, shots, "12-viewer-picked").await;
    eprintln!("viewer checks: {:.1} s", started.elapsed().as_secs_f64());
}

/// Bytes into the first upload's PATCH at which the relay cuts its connection.
const CUT_AFTER: usize = 256 << 10;

/// The page's upload through the relay: cut once mid-body, then resumed on the same upload
/// (a later PATCH of it) and completed at its full length, the SHA-256 the page sent verified
/// by the server.
async fn upload_resumed_after_the_cut(
    api: &flyscan_api::client::Client,
    seen: &cut_proxy::Seen,
    archive: &Path,
    length: u64,
) {
    let cut = seen.cut.clone().expect("the relay cut an upload");
    let id: uuid::Uuid = cut
        .trim_start_matches("/v1/uploads/")
        .parse()
        .expect("an upload id");
    let of_it: Vec<u64> = seen
        .patches
        .iter()
        .filter(|(path, _)| *path == cut)
        .map(|(_, offset)| *offset)
        .collect();
    assert!(
        of_it.iter().any(|&o| o > 0 && o < length),
        "the cut upload resumed from what the server had kept: PATCH offsets {of_it:?}"
    );
    let info = api.upload(id).await.expect("the upload");
    assert_eq!(info.length, length);
    assert_eq!(info.offset, info.length, "the upload reached its length");
    assert!(info.complete, "the server verified and completed it");
    let expected = flyscan_api::client::sha256_file(archive)
        .await
        .expect("hash the archive");
    assert_eq!(
        info.sha256.as_deref(),
        Some(expected.as_str()),
        "the page sent the checksum the server verified"
    );
    eprintln!("upload cut after {CUT_AFTER} bytes; PATCH offsets of it {of_it:?}");
}

/// An `evaluate` job of the rectification against a static ground capture of the same hall
/// (uploaded by the API): its page shows the reference card with a trusted verdict, every
/// series' figures and the histogram drawn; its evaluated cloud opens in the viewer with the
/// per-point error colouring enabled, and choosing it changes the picture.
async fn evaluate_against_the_ground(
    client: &Client,
    api: &flyscan_api::client::Client,
    base: &str,
    rectify_job: &str,
    ground_archive: &Path,
    shots: &Path,
) {
    let started = Instant::now();
    let upload = api
        .upload_file(
            ground_archive,
            &flyscan_api::client::UploadOptions::default(),
            &|_, _| {},
        )
        .await
        .expect("upload the ground capture");
    let ground = api
        .create_capture(&flyscan_api::CaptureCreate {
            name: "hall-ground".into(),
            kind: flyscan_api::CaptureKind::Static,
            files: Vec::new(),
            archive: Some(upload.id),
        })
        .await
        .expect("the ground capture");
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let c = api.capture(ground.id).await.expect("the ground capture");
        match c.state {
            flyscan_api::CaptureState::Valid => break,
            flyscan_api::CaptureState::Invalid => panic!("the ground capture is invalid: {c:?}"),
            _ => {}
        }
        assert!(
            Instant::now() < deadline,
            "the ground capture was not validated"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let job = api
        .create_job(
            &flyscan_api::JobCreate {
                kind: "evaluate".into(),
                captures: Vec::new(),
                params: json!({"job": rectify_job, "reference": ground.id}),
            },
            None,
        )
        .await
        .expect("the evaluate job");
    client
        .goto(&format!("{base}/#/jobs/{}", job.id))
        .await
        .expect("the evaluation's page");
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let j = api.job(job.id).await.expect("the evaluate job");
        match j.state {
            flyscan_api::JobState::Succeeded => break,
            flyscan_api::JobState::Failed | flyscan_api::JobState::Cancelled => {
                panic!("the evaluation ended {}: {:?}", j.state, j.last_error)
            }
            _ => {}
        }
        assert!(
            Instant::now() < deadline,
            "the evaluation did not end in time"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let evaluated_s = started.elapsed().as_secs_f64();
    wait_for(
        client,
        "return !!document.querySelector('section.reference [data-verdict]');",
        Duration::from_secs(20),
        "the reference card",
    )
    .await;
    let verdict = eval(
        client,
        "return document.querySelector('section.reference [data-verdict]').dataset.verdict;",
    )
    .await;
    assert_eq!(verdict, json!("trusted"), "the registration's verdict");
    let series = eval(
        client,
        r#"return [...document.querySelectorAll('#reference-series tbody tr')].map(r => [r.dataset.series, [...r.querySelectorAll('td')].map(td => td.textContent)]);"#,
    )
    .await;
    let rows: Vec<(String, Vec<String>)> = serde_json::from_value(series.clone()).expect("rows");
    assert!(
        rows.iter().any(|(name, _)| name == "method"),
        "the method's row: {series}"
    );
    assert!(rows.len() >= 2, "the method and the baselines: {series}");
    for (name, cells) in &rows {
        // The surface median (mm) is a number for every series, and so is its share.
        let surface_median = &cells[cells.len() - 5];
        assert!(
            surface_median.parse::<f64>().is_ok_and(|v| v >= 0.0),
            "{name}'s surface median: {cells:?}"
        );
        assert!(
            cells.last().is_some_and(|c| c.contains(" of ")),
            "{name}: {cells:?}"
        );
    }
    let facts = eval(
        client,
        "return document.getElementById('reference-registration').textContent;",
    )
    .await;
    assert!(
        facts
            .as_str()
            .is_some_and(|f| f.contains("Overlap") && f.contains("mm")),
        "{facts}"
    );
    wait_for(
        client,
        "const i = document.querySelector('section.reference img[data-role=reference-histogram]'); i?.scrollIntoView(); return !!i && i.complete && i.naturalWidth > 0;",
        Duration::from_secs(20),
        "the reference histogram drawn",
    )
    .await;
    screenshot(client, shots, "13-evaluation-reference").await;

    // The evaluated cloud in the viewer, coloured by each point's signed distance.
    wait_for(
        client,
        "return !!document.getElementById('view-3d');",
        Duration::from_secs(10),
        "the evaluation's View in 3D link",
    )
    .await;
    eval(
        client,
        "document.getElementById('view-3d').click(); return true;",
    )
    .await;
    let complete = "const s = document.getElementById('viewer-status'); return !!s && s.dataset.state === 'complete' && Number(s.dataset.points) > 0;";
    wait_for(
        client,
        complete,
        Duration::from_secs(30),
        "the evaluated cloud drawn",
    )
    .await;
    assert_eq!(
        eval(
            client,
            "return [document.getElementById('viewer-cloud-evaluated')?.checked, document.getElementById('viewer-mode-error').disabled];"
        )
        .await,
        json!([true, false]),
        "the evaluated cloud offers its per-point error"
    );
    // From intensity (the method's cloud's own) to the error.
    eval(
        client,
        "document.getElementById('viewer-mode-intensity').click(); return true;",
    )
    .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let before = eval(client, CANVAS_PIXELS).await;
    eval(
        client,
        "document.getElementById('viewer-mode-error').click(); return true;",
    )
    .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let after = eval(client, CANVAS_PIXELS).await;
    assert!(
        after[0].as_f64().unwrap_or(0.0) > 0.01,
        "error colours: {after}"
    );
    let colour_moved: f64 = (0..3)
        .map(|k| (before[1][k].as_f64().unwrap_or(0.0) - after[1][k].as_f64().unwrap_or(0.0)).abs())
        .sum();
    assert!(
        colour_moved > 10.0,
        "colouring by error changed nothing: {before} {after}"
    );
    let legend = eval(
        client,
        "return document.getElementById('viewer-legend')?.textContent || '';",
    )
    .await;
    screenshot(client, shots, "14-viewer-evaluated-error").await;
    eprintln!(
        "evaluation against the ground: {evaluated_s:.1} s to succeed, {:.1} s in all; legend {legend}",
        started.elapsed().as_secs_f64()
    );
}

fn chromium() -> Option<(String, String)> {
    let driver = flyscan_testenv::service_var("browser", "FLYSCAN_TEST_CHROMEDRIVER", TEST)?;
    let browser =
        std::env::var("FLYSCAN_TEST_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    Some((driver, browser))
}

async fn browser(port: u16, binary: &str, width: u32, height: u32) -> Client {
    let mut caps = serde_json::Map::new();
    caps.insert(
        "goog:chromeOptions".into(),
        json!({
            "binary": binary,
            "args": [
                "--headless=new",
                "--no-sandbox",
                "--disable-dev-shm-usage",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                format!("--window-size={width},{height}"),
            ],
        }),
    );
    let connector = hyper_util::client::legacy::connect::HttpConnector::new();
    ClientBuilder::new(connector)
        .capabilities(caps)
        .connect(&format!("http://127.0.0.1:{port}"))
        .await
        .expect("a chromedriver session")
}

fn screenshots_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard");
    std::fs::create_dir_all(&dir).expect("screenshot folder");
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn field_upload_to_live_results_with_roles_and_projects_apart() {
    let Some((driver, chromium)) = chromium() else {
        return;
    };
    let started = Instant::now();
    let shots = screenshots_dir();
    let dir = tempfile::tempdir().expect("tempdir");

    // A tiny simulated capture, as the archive a field laptop would hold, and a static
    // ground capture of the same hall (four frames: a reference scan), simulated at once.
    let capture = dir.path().join("hall-crane");
    let ground = dir.path().join("hall-ground");
    let sim = |motion: &str, out: &Path, extra: &[&str]| {
        exe()
            .args(["sim", "--scene", "hall", "--motion", motion])
            .args(["--scale", "tiny", "--seed", "4", "--give-extrinsic"])
            .args(extra)
            .arg("-o")
            .arg(out)
            .stdout(Stdio::null())
            .spawn()
            .expect("start sim")
    };
    let sims = [
        sim("crane", &capture, &[]),
        sim("static", &ground, &["--max-frames", "4"]),
    ];
    for mut child in sims {
        assert!(child.wait().expect("sim runs").success(), "simulate");
    }
    let tar = |name: &str| {
        let archive = dir.path().join(format!("{name}.tar"));
        let status = Command::new("tar")
            .arg("-cf")
            .arg(&archive)
            .arg("-C")
            .arg(dir.path())
            .args(["--exclude=truth", "--exclude=preview.png", name])
            .status()
            .expect("tar runs");
        assert!(status.success(), "tar {name}");
        archive
    };
    let archive = tar("hall-crane");
    let ground_archive = tar("hall-ground");
    let archive_len = std::fs::metadata(&archive).expect("archive").len();
    assert!(
        archive_len > 4 * CUT_AFTER as u64,
        "the archive ({archive_len} bytes) is cut in the middle"
    );

    // The service with one in-process worker, and chromedriver.
    let data = dir.path().join("service");
    let port = free_port();
    let mut children = Kill(vec![
        exe()
            .args([
                "serve",
                "--workers",
                "1",
                "--listen",
                &format!("127.0.0.1:{port}"),
                "--data",
            ])
            .arg(&data)
            .env_remove("DATABASE_URL")
            .env_remove("FLYSCAN_STORE_URL")
            .stdin(Stdio::null())
            .spawn()
            .expect("start serve"),
    ]);
    wait_listening(port, "flyscan serve");
    let driver_port = free_port();
    children.0.push(
        Command::new(&driver)
            .arg(format!("--port={driver_port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start chromedriver"),
    );
    wait_listening(driver_port, "chromedriver");
    // The browser goes through the relay that cuts the first upload; API calls go straight.
    let proxy = cut_proxy::start(port, CUT_AFTER).await;
    let base = format!("http://127.0.0.1:{}", proxy.port);
    let direct = format!("http://127.0.0.1:{port}");
    let uploader = token(&data, "field", "uploader");
    let viewer = token(&data, "field", "viewer");
    let stranger = token(&data, "elsewhere", "admin");

    let client = browser(driver_port, &chromium, 1280, 800).await;

    // --- the uploader: sign in, upload, start, watch live -----------------------------------
    sign_in(&client, &base, &uploader).await;
    screenshot(&client, &shots, "01-jobs-empty").await;
    client
        .goto(&format!("{base}/#/upload"))
        .await
        .expect("upload page");
    let picker = client
        .wait()
        .at_most(Duration::from_secs(10))
        .for_element(Locator::Css("#pick-archive"))
        .await
        .expect("the archive picker");
    picker
        .send_keys(archive.to_str().expect("a UTF-8 path"))
        .await
        .expect("choose the archive");
    wait_for(
        &client,
        "const b = document.querySelector('#upload-files tr progress'); return !!b && b.value === 1;",
        Duration::from_secs(60),
        "the file's upload to finish",
    )
    .await;
    screenshot(&client, &shots, "02-upload-done").await;
    let api = flyscan_api::client::Client::new(&direct, &uploader).expect("an API client");
    upload_resumed_after_the_cut(&api, &proxy.seen(), &archive, archive_len).await;
    wait_for(
        &client,
        "const box = document.querySelector('#start-job input[type=checkbox]'); return !!box && box.checked;",
        Duration::from_secs(120),
        "the capture to be validated and offered for a job",
    )
    .await;
    let problems = eval(
        &client,
        "return document.getElementById('capture-problems').textContent;",
    )
    .await;
    assert_eq!(problems, json!(""), "the capture is valid");
    screenshot(&client, &shots, "03-capture-valid").await;
    client
        .find(Locator::Css("#start-job-button"))
        .await
        .expect("the start button")
        .click()
        .await
        .expect("start the rectification");
    wait_for(
        &client,
        "return /^#\\/jobs\\/[0-9a-f-]{36}$/.test(location.hash) && !!document.getElementById('job-state');",
        Duration::from_secs(20),
        "the new job's page",
    )
    .await;
    let hash = eval(&client, "return location.hash;").await;
    let job_id = hash
        .as_str()
        .expect("a hash")
        .trim_start_matches("#/jobs/")
        .to_owned();
    // A mark that a reload would wipe: the page must update in place.
    eval(&client, "window.__notReloaded = true; return true;").await;
    let mut stages = BTreeSet::new();
    let mut states = BTreeSet::new();
    let mut shot_running = false;
    let deadline = Instant::now() + Duration::from_secs(240);
    loop {
        let seen = eval(
            &client,
            "return [document.getElementById('job-state')?.dataset.state || '', document.getElementById('job-stage')?.textContent || ''];",
        )
        .await;
        let state = seen[0].as_str().unwrap_or_default().to_owned();
        let stage = seen[1].as_str().unwrap_or_default().to_owned();
        if stage != "—" && !stage.is_empty() {
            stages.insert(stage);
        }
        if state == "running" && !shot_running {
            screenshot(&client, &shots, "04-job-running").await;
            shot_running = true;
        }
        states.insert(state.clone());
        if state == "succeeded" {
            break;
        }
        assert!(
            state != "failed" && state != "cancelled",
            "the job ended {state}: {}",
            eval(
                &client,
                "return document.getElementById('job-error')?.textContent;"
            )
            .await
        );
        assert!(
            Instant::now() < deadline,
            "the job did not succeed in time (states {states:?}, stages {stages:?})"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(
        eval(&client, "return window.__notReloaded === true;").await,
        json!(true),
        "the page was reloaded"
    );
    assert!(
        stages.len() >= 2,
        "the stage changed on screen: saw {stages:?}"
    );
    assert!(states.contains("running"), "saw {states:?}");
    // The results: every file with size and checksum, and the report's pictures.
    wait_for(
        &client,
        "return document.querySelectorAll('#job-artifacts tbody tr').length > 0;",
        Duration::from_secs(20),
        "the files of the job",
    )
    .await;
    let files = eval(
        &client,
        "return [...document.querySelectorAll('#job-artifacts tbody tr')].map(r => r.dataset.artifact);",
    )
    .await;
    let files: Vec<String> = serde_json::from_value(files).expect("names");
    for expected in ["trajectory.tum", "diagnostics.json", "rectified.copc.laz"] {
        assert!(
            files.iter().any(|f| f == expected),
            "{expected} not in {files:?}"
        );
    }
    let checksums = eval(
        &client,
        "return [...document.querySelectorAll('#job-artifacts code.sha')].every(c => /^[0-9a-f]{64}$/.test(c.textContent));",
    )
    .await;
    assert_eq!(checksums, json!(true), "every file shows its SHA-256");
    let stage_rows = eval(
        &client,
        "return document.querySelectorAll('#job-stages tr').length;",
    )
    .await;
    assert!(
        stage_rows.as_u64().unwrap_or(0) >= 2,
        "the stage timeline has rows"
    );
    if files
        .iter()
        .any(|f| f.ends_with(".png") || f.ends_with(".svg"))
    {
        wait_for(
            &client,
            "const i = [...document.querySelectorAll('#job-pictures img')]; return i.length > 0 && i.every(x => x.complete && x.naturalWidth > 0);",
            Duration::from_secs(20),
            "the report's pictures to be drawn",
        )
        .await;
    }
    screenshot(&client, &shots, "05-job-succeeded").await;
    view_in_3d(&client, &job_id, &shots).await;
    evaluate_against_the_ground(&client, &api, &base, &job_id, &ground_archive, &shots).await;
    client
        .goto(&format!("{base}/#/jobs"))
        .await
        .expect("jobs page");
    wait_for(
        &client,
        &format!("return !!document.querySelector('#jobs-body tr[data-job=\"{job_id}\"][data-state=\"succeeded\"]');"),
        Duration::from_secs(10),
        "the job in the list",
    )
    .await;
    screenshot(&client, &shots, "06-jobs-list").await;

    // A second job, left queued or running, for the role checks.
    let first = api
        .job(job_id.parse().expect("a uuid"))
        .await
        .expect("the job");
    let second = api
        .create_job(
            &flyscan_api::JobCreate {
                kind: "rectify".into(),
                captures: first.captures.clone(),
                params: json!({}),
            },
            None,
        )
        .await
        .expect("a second job");

    // --- the viewer: sees the jobs, no upload, no cancel -------------------------------------
    sign_in(&client, &base, &viewer).await;
    assert_eq!(
        eval(
            &client,
            "return document.getElementById('nav-upload').hidden;"
        )
        .await,
        json!(true),
        "a viewer has no upload link"
    );
    client
        .goto(&format!("{base}/#/jobs/{}", second.id))
        .await
        .expect("job page");
    wait_for(
        &client,
        "return !!document.getElementById('job-state');",
        Duration::from_secs(10),
        "the job page",
    )
    .await;
    let state = eval(
        &client,
        "return document.getElementById('job-state').dataset.state;",
    )
    .await;
    assert!(
        state == json!("queued") || state == json!("running"),
        "{state}"
    );
    assert_eq!(
        eval(&client, "return !!document.getElementById('job-cancel');").await,
        json!(false),
        "a viewer has no cancel control"
    );
    screenshot(&client, &shots, "07-viewer-job").await;
    client
        .goto(&format!("{base}/#/upload"))
        .await
        .expect("upload page");
    assert_eq!(
        eval(&client, "return !!document.getElementById('pick-archive');").await,
        json!(false),
        "a viewer has no upload control"
    );

    // --- the uploader can cancel that job from its page ------------------------------------
    sign_in(&client, &base, &uploader).await;
    client
        .goto(&format!("{base}/#/jobs/{}", second.id))
        .await
        .expect("job page");
    wait_for(
        &client,
        "return !!document.getElementById('job-cancel');",
        Duration::from_secs(10),
        "the uploader's cancel control",
    )
    .await;
    // Clicked in the page: the job's events may redraw the page between a look-up and a click.
    eval(
        &client,
        "document.getElementById('job-cancel').click(); return true;",
    )
    .await;
    wait_for(
        &client,
        "const s = document.getElementById('job-state'); return !!s && (s.dataset.state === 'cancelled' || s.textContent.includes('cancel requested'));",
        Duration::from_secs(30),
        "the cancel to show",
    )
    .await;

    // --- another project: none of these jobs ------------------------------------------------
    sign_in(&client, &base, &stranger).await;
    client
        .goto(&format!("{base}/#/jobs"))
        .await
        .expect("jobs page");
    wait_for(
        &client,
        "return document.getElementById('jobs-status')?.textContent === 'No jobs match.';",
        Duration::from_secs(10),
        "the other project's empty list",
    )
    .await;
    screenshot(&client, &shots, "08-other-project").await;
    client
        .goto(&format!("{base}/#/jobs/{job_id}"))
        .await
        .expect("job page");
    wait_for(
        &client,
        "return document.querySelector('#job-head h1')?.textContent === 'Job not found';",
        Duration::from_secs(10),
        "another project's job to be refused",
    )
    .await;

    // --- a tablet: the same list at 1024x768 ------------------------------------------------
    client.set_window_size(1024, 768).await.expect("resize");
    sign_in(&client, &base, &uploader).await;
    wait_for(
        &client,
        "return document.querySelectorAll('#jobs-body tr').length >= 2;",
        Duration::from_secs(10),
        "the jobs at 1024x768",
    )
    .await;
    let overflow = eval(
        &client,
        "return document.documentElement.scrollWidth <= window.innerWidth;",
    )
    .await;
    assert_eq!(overflow, json!(true), "no sideways scrolling at 1024x768");
    screenshot(&client, &shots, "09-jobs-1024").await;

    client.close().await.expect("close the browser");
    eprintln!(
        "dashboard browser test: {:.0} s, screenshots in {}",
        started.elapsed().as_secs_f64(),
        shots.display()
    );
}
