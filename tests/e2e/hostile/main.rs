//! Hostile inputs through the path a real upload takes, with memory measured: the real
//! `flyscan serve --workers 0` and `flyscan worker` as processes; each case of a generated
//! corpus (every format the service reads, spoiled; capture archives built to hurt) is
//! uploaded, made a capture and validated by the worker (archives first unpacked by the
//! server). Each must end in a clean refusal — a 4xx with a problem document, an invalid
//! capture with its reason, or a failed job with a code that is not a crash — or, for the
//! cases the readers accept, a rectify job that ends cleanly; both processes stay up, and
//! the peak resident memory of each during the case stays under [`PEAK_RSS_BOUND`]. Meanwhile
//! another client (a project of its own) polls `GET /v1/jobs` and `GET /readyz` all along:
//! every answer must succeed, and its p95 latency stay under [`BYSTANDER_P95_BOUND`]. The
//! table of input, outcome and peak memory, and the bystander's figures, are written to the
//! target folder's `tmp/hostile-corpus.md` (and printed).

#[path = "../faults/harness.rs"]
mod harness;

mod corpus;
mod peak_rss;

use std::time::{Duration, Instant};

use corpus::{Case, Expect, Input};
use flyscan_api::client::{Client, ClientError, UploadOptions};
use flyscan_api::{CaptureCreate, CaptureKind, CaptureState, JobCreate, JobState};
use harness::*;

/// The most resident memory the server or the worker may reach on one case (either is
/// about 30–60 MiB at rest).
const PEAK_RSS_BOUND: u64 = 512 << 20;

/// The most the other client's p95 latency may reach while the cases run (a request takes a
/// few milliseconds at rest; generous, for a loaded machine).
const BYSTANDER_P95_BOUND: Duration = Duration::from_secs(2);

/// How often the other client asks.
const BYSTANDER_EVERY: Duration = Duration::from_millis(100);

/// What the other client saw: each request's latency, by route, and the failures.
#[derive(Debug, Default)]
struct Bystander {
    jobs: Vec<Duration>,
    ready: Vec<Duration>,
    failures: Vec<String>,
}

impl Bystander {
    /// Polls both routes until `stop` turns true.
    async fn watch(client: Client, stop: tokio::sync::watch::Receiver<bool>) -> Bystander {
        let mut seen = Bystander::default();
        let mut tick = tokio::time::interval(BYSTANDER_EVERY);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        while !*stop.borrow() {
            tick.tick().await;
            let started = Instant::now();
            match client.jobs(&flyscan_api::JobListQuery::default()).await {
                Ok(_) => seen.jobs.push(started.elapsed()),
                Err(e) => seen.failures.push(format!("GET /v1/jobs: {e}")),
            }
            let started = Instant::now();
            match client.ready().await {
                Ok(_) => seen.ready.push(started.elapsed()),
                Err(e) => seen.failures.push(format!("GET /readyz: {e}")),
            }
        }
        seen
    }

    /// Nearest-rank percentile `p` (0–100) of `values`, milliseconds.
    fn percentile_ms(values: &[Duration], p: f64) -> f64 {
        let mut sorted = values.to_vec();
        sorted.sort();
        if sorted.is_empty() {
            return f64::NAN;
        }
        let rank = ((p / 100.0 * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
        sorted[rank - 1].as_secs_f64() * 1000.0
    }

    fn table(&self) -> String {
        let row = |route: &str, v: &[Duration]| {
            format!(
                "| {route} | {} | {:.1} | {:.1} | {:.1} |",
                v.len(),
                Self::percentile_ms(v, 50.0),
                Self::percentile_ms(v, 95.0),
                Self::percentile_ms(v, 100.0)
            )
        };
        format!(
            "| other client's route | answers | p50 ms | p95 ms | max ms |\n|---|---|---|---|---|\n{}\n{}\nfailed: {}\n",
            row("GET /v1/jobs", &self.jobs),
            row("GET /readyz", &self.ready),
            self.failures.len()
        )
    }
}

/// Job failure codes that mean a crash rather than a refusal.
const CRASH_CODES: &[&str] = &["panic", "internal", "aborted"];

/// How a case ended.
#[derive(Debug)]
enum Outcome {
    /// An upload or the capture's creation answered a 4xx.
    Rejected {
        status: u16,
        code: String,
        detail: String,
    },
    /// The capture was marked invalid (by the unpacker or the validate job).
    Invalid(String),
    /// The validate job failed.
    JobFailed { code: String, message: String },
    /// The capture validated.
    Valid,
}

impl Outcome {
    fn refused(&self) -> bool {
        !matches!(self, Outcome::Valid)
    }

    fn describe(&self) -> String {
        let cut = |s: &str| {
            let one_line = s.replace('\n', " ").replace('|', "/");
            if one_line.chars().count() > 110 {
                format!("{}…", one_line.chars().take(110).collect::<String>())
            } else {
                one_line
            }
        };
        match self {
            Outcome::Rejected {
                status,
                code,
                detail,
            } => format!("{status} `{code}`: {}", cut(detail)),
            Outcome::Invalid(why) => format!("invalid: {}", cut(why)),
            Outcome::JobFailed { code, message } => {
                format!("job failed `{code}`: {}", cut(message))
            }
            Outcome::Valid => "valid".into(),
        }
    }
}

/// The host path a message names, if any: the worker's scratch folder (`flyscan-job-…`), the
/// temporary folder, or this test's own folder (where the server keeps its data). Messages
/// that reach the API name files relative to the capture.
fn host_path_in(text: &str, test_dir: &std::path::Path) -> Option<String> {
    let tmp = std::env::temp_dir();
    let tmp = tmp.to_string_lossy();
    let test_dir = test_dir.to_string_lossy();
    [
        "flyscan-job-",
        tmp.trim_end_matches('/'),
        test_dir.trim_end_matches('/'),
    ]
    .into_iter()
    .find(|needle| !needle.is_empty() && text.contains(needle))
    .map(str::to_owned)
}

/// A 4xx answer as an outcome; anything else is a test failure.
fn rejected(what: &str, error: ClientError) -> Outcome {
    match error {
        ClientError::Problem(p) if (400..500).contains(&p.status) => Outcome::Rejected {
            status: p.status,
            code: p.code.clone(),
            detail: p.detail.clone().unwrap_or_default(),
        },
        other => panic!("{what}: not a clean refusal: {other}"),
    }
}

fn options() -> UploadOptions {
    UploadOptions {
        retry_delay: Duration::from_millis(200),
        max_retries: 2,
        ..UploadOptions::default()
    }
}

/// The capture's problems in one line.
fn problems(capture: &flyscan_api::Capture) -> String {
    let mut all = capture.problems.clone();
    for f in &capture.files {
        all.extend(f.problems.iter().map(|p| format!("{}: {p}", f.path)));
    }
    all.join("; ")
}

/// Waits for the capture's validate job and reads the verdict.
async fn validated(client: &Client, capture: flyscan_api::Capture) -> Outcome {
    let Some(job) = capture.validate_job else {
        return match capture.state {
            CaptureState::Invalid => Outcome::Invalid(problems(&capture)),
            other => panic!("a capture {other:?} without a validate job: {capture:#?}"),
        };
    };
    let job = wait_job(client, job, Duration::from_secs(120), ended).await;
    if job.state == JobState::Failed {
        let error = job.last_error.expect("a failed job has its error");
        return Outcome::JobFailed {
            code: error.code,
            message: error.message,
        };
    }
    assert_eq!(job.state, JobState::Succeeded, "{job:#?}");
    let capture = client.capture(capture.id).await.expect("the capture");
    match capture.state {
        CaptureState::Valid => Outcome::Valid,
        CaptureState::Invalid => Outcome::Invalid(problems(&capture)),
        other => panic!("validated, yet {other:?}: {capture:#?}"),
    }
}

async fn run_case(client: &Client, case: &Case) -> (Outcome, Option<flyscan_api::Capture>) {
    let capture = match &case.input {
        Input::Folder(dir) => {
            let mut files = Vec::new();
            for (rel, path) in capture_files(dir) {
                match client.upload_file(&path, &options(), &|_, _| {}).await {
                    Ok(info) => files.push(flyscan_api::CaptureFileRef {
                        path: rel,
                        upload_id: info.id,
                    }),
                    Err(e) => return (rejected(&format!("upload {rel}"), e), None),
                }
            }
            let body = CaptureCreate {
                name: case
                    .name
                    .chars()
                    .filter(char::is_ascii_alphanumeric)
                    .collect(),
                kind: CaptureKind::Aerial,
                files,
                archive: None,
            };
            match client.create_capture(&body).await {
                Ok(c) => c,
                Err(e) => return (rejected("create the capture", e), None),
            }
        }
        Input::Archive(path) => {
            let upload = match client.upload_file(path, &options(), &|_, _| {}).await {
                Ok(info) => info,
                Err(e) => return (rejected("upload the archive", e), None),
            };
            let body = CaptureCreate {
                name: case
                    .name
                    .chars()
                    .filter(char::is_ascii_alphanumeric)
                    .collect(),
                kind: CaptureKind::Aerial,
                files: Vec::new(),
                archive: Some(upload.id),
            };
            let created = match client.create_capture(&body).await {
                Ok(c) => c,
                Err(e) => return (rejected("create the capture", e), None),
            };
            tokio::time::timeout(
                Duration::from_secs(120),
                client.capture_unpacked(created.id),
            )
            .await
            .expect("unpacked within 2 minutes")
            .expect("the capture")
        }
    };
    let outcome = validated(client, capture.clone()).await;
    (outcome, Some(capture))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_inputs_are_refused_cleanly_with_bounded_memory() {
    let dir = tempfile::tempdir().expect("tempdir");
    let logs = dir.path().join("logs");
    let base = simulate(dir.path(), 8);
    let cases_dir = dir.path().join("cases");
    std::fs::create_dir_all(&cases_dir).expect("dir");
    let mut cases = corpus::folder_cases(&base, &cases_dir);
    cases.extend(corpus::archive_cases(&base, &cases_dir));

    let setup = Setup::default();
    let data = dir.path().join("service");
    let token = setup.admin_token(&data, "hostile");
    let addr = free_addr();
    let mut server = start_server(&setup, addr, &data, &logs, "server");
    let mut worker = start_worker(&setup, &data, None, &logs, "worker");
    let client = Client::new(&format!("http://{addr}"), &token).expect("client");
    let other = Client::new(
        &format!("http://{addr}"),
        &setup.admin_token(&data, "bystander"),
    )
    .expect("the other client");
    let (stop_bystander, stop) = tokio::sync::watch::channel(false);
    let bystander = tokio::spawn(Bystander::watch(other, stop));

    let mut rows = Vec::new();
    let mut failures = Vec::new();
    for case in &cases {
        peak_rss::reset(server.pid());
        peak_rss::reset(worker.pid());
        let started = Instant::now();
        let (outcome, capture) = run_case(&client, case).await;
        let mut rectified = String::new();
        if case.expect == Expect::Accepted
            && !outcome.refused()
            && !case.name.contains("control")
            && let Some(capture) = &capture
        {
            // The readers accept it: a rectification must still end cleanly.
            let job = client
                .create_job(
                    &JobCreate {
                        kind: "rectify".into(),
                        captures: vec![capture.id],
                        params: serde_json::json!({}),
                    },
                    None,
                )
                .await
                .expect("create a rectify job");
            let job = wait_job(&client, job.id, Duration::from_secs(240), ended).await;
            rectified = match &job.last_error {
                Some(e) if job.state == JobState::Failed => {
                    if let Some(leak) = host_path_in(&e.message, dir.path()) {
                        failures.push(format!(
                            "{}: the rectify error names the host path {leak}: {}",
                            case.name, e.message
                        ));
                    }
                    if CRASH_CODES.contains(&e.code.as_str()) {
                        failures.push(format!("{}: rectify crashed: {e:?}", case.name));
                    }
                    format!(
                        "; rectify failed `{}`: {}",
                        e.code,
                        e.message.chars().take(90).collect::<String>()
                    )
                }
                _ => format!("; rectify {}", job.state.as_str()),
            };
        }
        let seconds = started.elapsed().as_secs_f64();
        let (server_peak, worker_peak) =
            (peak_rss::peak(server.pid()), peak_rss::peak(worker.pid()));
        if !server.alive() || !worker.alive() {
            panic!(
                "{}: a process died\n{}",
                case.name,
                tails(&[&server, &worker])
            );
        }
        if let Outcome::JobFailed { code, .. } = &outcome
            && CRASH_CODES.contains(&code.as_str())
        {
            failures.push(format!(
                "{}: the validate job crashed: {outcome:?}",
                case.name
            ));
        }
        let said = match &outcome {
            Outcome::Rejected { detail, .. } => detail.as_str(),
            Outcome::Invalid(why) => why.as_str(),
            Outcome::JobFailed { message, .. } => message.as_str(),
            Outcome::Valid => "",
        };
        if let Some(leak) = host_path_in(said, dir.path()) {
            failures.push(format!(
                "{}: the answer names the host path {leak}: {said}",
                case.name
            ));
        }
        match case.expect {
            Expect::Refused if !outcome.refused() => {
                failures.push(format!("{}: accepted, should be refused", case.name))
            }
            Expect::Accepted if outcome.refused() => {
                failures.push(format!("{}: refused: {}", case.name, outcome.describe()))
            }
            _ => {}
        }
        for (who, peak) in [("server", server_peak), ("worker", worker_peak)] {
            if peak > PEAK_RSS_BOUND {
                failures.push(format!(
                    "{}: the {who} peaked at {} MiB (bound {} MiB)",
                    case.name,
                    peak >> 20,
                    PEAK_RSS_BOUND >> 20
                ));
            }
        }
        rows.push(format!(
            "| {} | {}{} | {:.0} | {:.0} | {:.1} |",
            case.name,
            outcome.describe(),
            rectified,
            server_peak as f64 / (1 << 20) as f64,
            worker_peak as f64 / (1 << 20) as f64,
            seconds
        ));
    }
    stop_bystander.send(true).expect("the other client listens");
    let bystander = bystander.await.expect("the other client");
    let p95 = |v: &[Duration]| Bystander::percentile_ms(v, 95.0);
    for (route, latencies) in [
        ("GET /v1/jobs", &bystander.jobs),
        ("GET /readyz", &bystander.ready),
    ] {
        if latencies.len() < 10 {
            failures.push(format!(
                "the other client got only {} answers from {route}",
                latencies.len()
            ));
        } else if p95(latencies) > BYSTANDER_P95_BOUND.as_secs_f64() * 1000.0 {
            failures.push(format!(
                "the other client's {route} p95 was {:.0} ms (bound {} ms)",
                p95(latencies),
                BYSTANDER_P95_BOUND.as_millis()
            ));
        }
    }
    failures.extend(
        bystander
            .failures
            .iter()
            .take(5)
            .map(|f| format!("the other client: {f}")),
    );
    let table = format!(
        "| input | outcome | server peak RSS MiB | worker peak RSS MiB | s |\n|---|---|---|---|---|\n{}\n\n{}",
        rows.join("\n"),
        bystander.table()
    );
    let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("hostile-corpus.md");
    std::fs::write(&out, &table).expect("write the table");
    eprintln!("{table}(also in {})", out.display());
    assert!(
        failures.is_empty(),
        "{}\n\n{table}\n{}",
        failures.join("\n"),
        tails(&[&server, &worker])
    );
    server.kill9();
    worker.kill9();
}
