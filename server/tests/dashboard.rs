//! What the dashboard needs from the server, over HTTP: its embedded files with their media
//! types, cache policy and Content-Security-Policy; `GET /v1/me`; the project-wide event
//! stream `GET /v1/events` (a viewer reads it, another project's jobs never appear in it);
//! and the job list's capture and date filters.

#![allow(clippy::unwrap_used)]
mod common;

use std::time::Duration;

use common::{Db, TestApp, spawn};
use flyscan_api::client::Client;
use flyscan_api::{JobCreate, JobListQuery, JobState};
use flyscan_store::{Attempt, JobClaim, JobProgress, Role};
use futures_util::{Stream, StreamExt};
use uuid::Uuid;

async fn get(app: &TestApp, path: &str, etag: Option<&str>) -> reqwest::Response {
    let mut request = reqwest::Client::new().get(app.url(path));
    if let Some(tag) = etag {
        request = request.header("if-none-match", tag);
    }
    request.send().await.unwrap()
}

#[tokio::test]
async fn the_dashboard_is_served_with_its_types_cache_policy_and_csp() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let page = get(&app, "/", None).await;
    assert_eq!(page.status(), 200);
    let headers = page.headers().clone();
    assert_eq!(headers["content-type"], "text/html; charset=utf-8");
    assert_eq!(headers["cache-control"], "no-cache");
    assert_eq!(headers["x-content-type-options"], "nosniff");
    let csp = headers["content-security-policy"].to_str().unwrap();
    for directive in [
        "default-src 'none'",
        "script-src 'self'",
        "connect-src 'self'",
        "frame-ancestors 'none'",
    ] {
        assert!(csp.contains(directive), "{directive} missing from {csp}");
    }
    assert!(!csp.contains("unsafe-inline") && !csp.contains("unsafe-eval"));
    let html = page.text().await.unwrap();
    assert!(html.contains("/web/js/app.js"), "{html}");
    // No inline script: every <script> names its file (the policy would block it anyway).
    assert_eq!(
        html.matches("<script").count(),
        html.matches("<script src=").count() + html.matches("<script type=\"module\" src=").count()
    );

    let etag = headers["etag"].to_str().unwrap().to_owned();
    let again = get(&app, "/", Some(&etag)).await;
    assert_eq!(again.status(), 304);

    let script = get(&app, "/web/js/app.js", None).await;
    assert_eq!(script.status(), 200);
    assert_eq!(
        script.headers()["content-type"],
        "text/javascript; charset=utf-8"
    );
    let css = get(&app, "/web/style.css", None).await;
    assert_eq!(css.headers()["content-type"], "text/css; charset=utf-8");
    let vendored = get(&app, "/web/vendor/tus-js-client-4.3.1/tus.min.js", None).await;
    assert_eq!(vendored.status(), 200);
    assert_eq!(
        vendored.headers()["cache-control"],
        "public, max-age=31536000, immutable"
    );

    let missing = get(&app, "/web/nope.js", None).await;
    assert_eq!(missing.status(), 404);
    assert_eq!(missing.headers()["content-type"], flyscan_api::PROBLEM_JSON);
    let escape = get(&app, "/web/..%2FCargo.toml", None).await;
    assert_eq!(escape.status(), 404);
    // The API is unchanged beside it: still a problem document without a token.
    assert_eq!(get(&app, "/v1/jobs", None).await.status(), 401);
}

#[tokio::test]
async fn me_names_the_project_and_role_of_the_token() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let viewer = app.client_with(Role::Viewer).await;
    let me = viewer.me().await.unwrap();
    assert_eq!(me.project.id, app.project_id.0);
    assert_eq!(me.role, flyscan_api::Role::Viewer);
    assert_eq!(
        app.admin().me().await.unwrap().role,
        flyscan_api::Role::Admin
    );
}

fn private_job(app: &TestApp) -> JobCreate {
    JobCreate {
        kind: app.private_kind.clone(),
        captures: Vec::new(),
        params: serde_json::json!({}),
    }
}

async fn next_job(
    events: &mut (
             impl Stream<Item = Result<flyscan_api::Job, flyscan_api::client::ClientError>> + Unpin
         ),
) -> flyscan_api::Job {
    tokio::time::timeout(Duration::from_secs(10), events.next())
        .await
        .expect("an event within 10 s")
        .expect("the stream goes on")
        .expect("a job event")
}

#[tokio::test]
async fn the_project_stream_follows_every_job_of_the_project_and_no_other() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let admin = app.admin();
    let viewer = app.client_with(Role::Viewer).await;
    let (_, other) = app.other_project().await;
    let mut events = Box::pin(viewer.events().await.unwrap());

    let job = admin.create_job(&private_job(&app), None).await.unwrap();
    let created = next_job(&mut events).await;
    assert_eq!(
        created.id, job.id,
        "the first event is this project's new job"
    );
    assert_eq!(created.state, JobState::Queued);

    // A worker moves it on: running, then a stage's progress, each as an event.
    let claimed = app
        .state
        .store
        .job_claim(JobClaim {
            worker_id: "test".into(),
            kinds: vec![app.private_kind.clone()],
            lease: Duration::from_secs(30),
        })
        .await
        .unwrap()
        .unwrap();
    assert_eq!(claimed.id.0, job.id);
    let attempt = Attempt::of(&claimed);
    // Another project's job: it must never show up in this stream.
    let foreign = other.create_job(&private_job(&app), None).await.unwrap();
    let mut seen = Vec::new();
    let running = next_job(&mut events).await;
    seen.push(running.id);
    assert_eq!(running.state, JobState::Running);
    app.state
        .store
        .job_progress(JobProgress {
            attempt,
            stage: "track".into(),
            stage_fraction: 0.5,
            overall_fraction: 0.4,
        })
        .await
        .unwrap();
    let progressed = next_job(&mut events).await;
    seen.push(progressed.id);
    assert_eq!(progressed.stage.as_deref(), Some("track"));
    assert!((progressed.progress - 0.4).abs() < 1e-9);
    app.state
        .store
        .job_complete(attempt, serde_json::json!({}))
        .await
        .unwrap();
    let done = next_job(&mut events).await;
    seen.push(done.id);
    assert_eq!(done.state, JobState::Succeeded);
    assert!(seen.iter().all(|id| *id == job.id && *id != foreign.id));
    // Nothing else is pending: the foreign job never arrives.
    let quiet = tokio::time::timeout(Duration::from_millis(2500), events.next()).await;
    assert!(quiet.is_err(), "unexpected event {quiet:?}");

    // Without a token, no stream.
    let anonymous = reqwest::get(app.url("/v1/events")).await.unwrap();
    assert_eq!(anonymous.status(), 401);
}

#[tokio::test]
async fn the_project_stream_sees_changes_it_was_not_notified_of() {
    // Another process's change (here: a second store on the same SQLite file, whose notices
    // this server never hears) still reaches the stream, through its periodic re-read.
    let app = spawn(Db::Sqlite).await.unwrap();
    let viewer = app.client_with(Role::Viewer).await;
    let mut events = Box::pin(viewer.events().await.unwrap());
    let elsewhere =
        flyscan_store::connect(&app.db_url, std::sync::Arc::new(flyscan_store::SystemClock))
            .await
            .unwrap();
    let created = elsewhere
        .job_create(flyscan_store::JobCreate::new(
            app.project_id,
            app.private_kind.clone(),
            serde_json::json!({}),
        ))
        .await
        .unwrap();
    let seen = next_job(&mut events).await;
    assert_eq!(seen.id, created.job.id.0);
}

#[tokio::test]
async fn jobs_filter_by_capture_and_creation_time() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let admin: Client = app.admin();
    let capture = Uuid::now_v7();
    let store = &app.state.store;
    let mut with_capture = Vec::new();
    for i in 0..5 {
        let params = if i % 2 == 0 {
            serde_json::json!({ "captures": [capture.to_string()] })
        } else {
            serde_json::json!({ "captures": [] })
        };
        let job = store
            .job_create(flyscan_store::JobCreate::new(
                app.project_id,
                app.private_kind.clone(),
                params,
            ))
            .await
            .unwrap()
            .job;
        if i % 2 == 0 {
            with_capture.push(job.id.0);
        }
        app.clock.advance(Duration::from_secs(60));
    }
    let query = |limit| JobListQuery {
        capture: Some(capture),
        limit: Some(limit),
        ..Default::default()
    };
    let all = admin.jobs(&query(50)).await.unwrap();
    let mut ids: Vec<Uuid> = all.jobs.iter().map(|j| j.id).collect();
    ids.reverse();
    assert_eq!(ids, with_capture);
    assert!(all.next_cursor.is_none());
    // Paged two at a time: the same jobs, no repeats.
    let first = admin.jobs(&query(2)).await.unwrap();
    assert_eq!(first.jobs.len(), 2);
    let rest = admin
        .jobs(&JobListQuery {
            cursor: first.next_cursor.clone(),
            ..query(2)
        })
        .await
        .unwrap();
    assert_eq!(rest.jobs.len(), 1);
    assert!(!first.jobs.iter().any(|j| j.id == rest.jobs[0].id));

    // A time window: the jobs created in it only.
    let every = admin
        .jobs(&JobListQuery {
            kind: Some(app.private_kind.clone()),
            ..Default::default()
        })
        .await
        .unwrap();
    let mut times: Vec<_> = every.jobs.iter().map(|j| j.created_at).collect();
    times.sort();
    let window = admin
        .jobs(&JobListQuery {
            created_after: Some(times[1]),
            created_before: Some(times[3]),
            ..Default::default()
        })
        .await
        .unwrap();
    let mut got: Vec<_> = window.jobs.iter().map(|j| j.created_at).collect();
    got.sort();
    assert_eq!(got, times[1..3].to_vec());
}

#[tokio::test]
async fn a_sign_in_code_is_traded_once_for_the_token_that_asked_for_it() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let viewer = app.client_with(Role::Viewer).await;
    let code = viewer.sign_in_code().await.unwrap();
    assert!(code.expires_at > chrono::Utc::now());
    let http = reqwest::Client::new();
    let redeem = || {
        http.post(app.url(&format!("/v1/signin-codes/{}", code.code)))
            .send()
    };
    let answer = redeem().await.unwrap();
    assert_eq!(answer.status(), 200);
    let token: flyscan_api::SignInToken = answer.json().await.unwrap();
    let me = Client::new(&app.base, &token.token)
        .unwrap()
        .me()
        .await
        .unwrap();
    assert_eq!(me.role, flyscan_api::Role::Viewer);
    let again = redeem().await.unwrap();
    assert_eq!(again.status(), 404, "a code works once");
    // Without a token, no code.
    let anonymous = http.post(app.url("/v1/signin-codes")).send().await.unwrap();
    assert_eq!(anonymous.status(), 401);
}

/// Two servers on one database (a scaled-out deployment): a code asked of one is traded at
/// the other; of many requests trading it at once on both, exactly one gets the token; and
/// a code's expiry is the store's clock of the server that trades it.
async fn a_code_asked_of_one_server_is_traded_once_at_any(db: Db) {
    let Some(first) = spawn(db).await else {
        return;
    };
    let second = common::spawn_in(
        db,
        tempfile::tempdir().unwrap(),
        common::test_limits(first.dir.path()),
        Some((
            first.db_url.clone(),
            first.admin_token.clone(),
            first.project_id,
        )),
    )
    .await
    .unwrap();
    let viewer = first.client_with(Role::Viewer).await;
    let http = reqwest::Client::new();
    let trade = |app: &TestApp, code: &str| {
        http.post(app.url(&format!("/v1/signin-codes/{code}")))
            .send()
    };

    let code = viewer.sign_in_code().await.unwrap().code;
    let answer = trade(&second, &code).await.unwrap();
    assert_eq!(answer.status(), 200, "traded at the other server");
    let token: flyscan_api::SignInToken = answer.json().await.unwrap();
    let me = Client::new(&second.base, &token.token)
        .unwrap()
        .me()
        .await
        .unwrap();
    assert_eq!(me.role, Role::Viewer);
    assert_eq!(trade(&first, &code).await.unwrap().status(), 404);

    // A race: eight requests on each server at once.
    let code = viewer.sign_in_code().await.unwrap().code;
    let attempts = (0..16).map(|i| trade(if i % 2 == 0 { &first } else { &second }, &code));
    let statuses: Vec<u16> = futures_util::future::join_all(attempts)
        .await
        .into_iter()
        .map(|r| r.unwrap().status().as_u16())
        .collect();
    assert_eq!(
        statuses.iter().filter(|&&s| s == 200).count(),
        1,
        "exactly one trade wins: {statuses:?}"
    );
    assert!(
        statuses.iter().all(|&s| s == 200 || s == 404),
        "{statuses:?}"
    );

    // Expiry by the clock of the store that trades it: eleven minutes on at the second server.
    let code = viewer.sign_in_code().await.unwrap().code;
    second.clock.advance(Duration::from_secs(11 * 60));
    assert_eq!(trade(&second, &code).await.unwrap().status(), 404);
    assert_eq!(
        trade(&first, &code).await.unwrap().status(),
        404,
        "an expired code is used up too"
    );
}

#[tokio::test]
async fn a_code_asked_of_one_server_is_traded_once_at_any_sqlite() {
    a_code_asked_of_one_server_is_traded_once_at_any(Db::Sqlite).await;
}

#[tokio::test]
async fn a_code_asked_of_one_server_is_traded_once_at_any_postgres() {
    a_code_asked_of_one_server_is_traded_once_at_any(Db::Postgres).await;
}
