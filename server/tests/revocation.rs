//! Revoking a token ends its open event streams (`/v1/events` and a job's): at once when it is
//! revoked through this server, within the recheck interval when revoked elsewhere (another
//! server, straight in the database), and an expiring token's streams end when it expires.
//! Other tokens' streams stay open. On SQLite and PostgreSQL.

#![allow(clippy::unwrap_used)]
mod common;

use std::time::{Duration, Instant};

use common::{Db, TestApp, spawn_in, test_limits};
use flyscan_store::{Role, TokenCreate};
use futures_util::StreamExt;

async fn app(db: Db, recheck: Duration) -> Option<TestApp> {
    let dir = tempfile::tempdir().unwrap();
    let mut limits = test_limits(dir.path());
    limits.token_recheck = recheck;
    spawn_in(db, dir, limits, None).await
}

/// A token of the project: its id and secret.
async fn token(app: &TestApp, expires_in: Option<chrono::Duration>) -> (uuid::Uuid, String) {
    let t = app
        .state
        .store
        .token_create(TokenCreate {
            project_id: app.project_id,
            role: Role::Viewer,
            label: "streams".into(),
            expires_at: expires_in.map(|d| app.state.store.now() + d),
        })
        .await
        .unwrap();
    (t.token.id.0, t.secret)
}

async fn running_job(app: &TestApp) -> uuid::Uuid {
    app.admin()
        .create_job(
            &flyscan_api::JobCreate {
                kind: app.private_kind.clone(),
                captures: vec![],
                params: serde_json::json!({}),
            },
            None,
        )
        .await
        .unwrap()
        .id
}

/// An open event stream at `path`, read in the background; the handle answers when it ended.
async fn open(app: &TestApp, secret: &str, path: &str) -> tokio::task::JoinHandle<Instant> {
    let response = reqwest::Client::new()
        .get(app.url(path))
        .bearer_auth(secret)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200, "{path}");
    let mut body = response.bytes_stream();
    tokio::spawn(async move {
        while let Some(Ok(_)) = body.next().await {}
        Instant::now()
    })
}

/// Both kinds of stream of one token.
async fn open_both(
    app: &TestApp,
    secret: &str,
    job: uuid::Uuid,
) -> Vec<tokio::task::JoinHandle<Instant>> {
    vec![
        open(app, secret, "/v1/events").await,
        open(app, secret, &format!("/v1/jobs/{job}/events")).await,
    ]
}

/// Waits for every stream to end, at most `within` after `since`; answers how long it took.
async fn all_end(
    streams: Vec<tokio::task::JoinHandle<Instant>>,
    since: Instant,
    within: Duration,
) -> Duration {
    let mut longest = Duration::ZERO;
    for s in streams {
        let ended = tokio::time::timeout(within, s)
            .await
            .expect("the stream ended")
            .unwrap();
        longest = longest.max(ended - since);
    }
    longest
}

async fn revoking_through_the_api_ends_the_tokens_streams_at_once(db: Db) {
    // A long recheck: only the revocation notice can end the streams in time.
    let Some(app) = app(db, Duration::from_secs(60)).await else {
        return;
    };
    let job = running_job(&app).await;
    let (id, secret) = token(&app, None).await;
    let (_, other) = token(&app, None).await;
    let revoked = open_both(&app, &secret, job).await;
    let kept = open_both(&app, &other, job).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let started = Instant::now();
    let answer = reqwest::Client::new()
        .delete(app.url(&format!("/v1/tokens/{id}")))
        .bearer_auth(&app.admin_token)
        .send()
        .await
        .unwrap();
    assert_eq!(answer.status(), 204);
    let took = all_end(revoked, started, Duration::from_secs(3)).await;
    eprintln!("streams ended {took:?} after the revocation");
    assert!(took < Duration::from_secs(2), "{took:?}");
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(
        kept.iter().all(|s| !s.is_finished()),
        "another token's stream ended"
    );
    // And the revoked token opens no new one.
    let again = reqwest::Client::new()
        .get(app.url("/v1/events"))
        .bearer_auth(&secret)
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), 401);
}

async fn revoked_elsewhere_or_expired_tokens_lose_their_streams_at_the_next_check(db: Db) {
    let Some(app) = app(db, Duration::from_secs(1)).await else {
        return;
    };
    let job = running_job(&app).await;
    // Revoked by another server: straight in the database, no notice reaches this one.
    let (id, secret) = token(&app, None).await;
    let streams = open_both(&app, &secret, job).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let started = Instant::now();
    app.state
        .store
        .token_revoke(flyscan_store::TokenId(id), Some(app.project_id))
        .await
        .unwrap();
    let took = all_end(streams, started, Duration::from_secs(5)).await;
    eprintln!("streams ended {took:?} after a revocation elsewhere");
    assert!(took < Duration::from_secs(3), "{took:?}");

    // An expiring token: its streams live until it expires, then end.
    let (_, secret) = token(&app, Some(chrono::Duration::seconds(60))).await;
    let (_, other) = token(&app, None).await;
    let streams = open_both(&app, &secret, job).await;
    let kept = open_both(&app, &other, job).await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert!(
        streams.iter().all(|s| !s.is_finished()),
        "ended before expiry"
    );
    let started = Instant::now();
    app.clock.advance(Duration::from_secs(61));
    let took = all_end(streams, started, Duration::from_secs(5)).await;
    eprintln!("streams ended {took:?} after the expiry");
    assert!(took < Duration::from_secs(3), "{took:?}");
    assert!(
        kept.iter().all(|s| !s.is_finished()),
        "another token's stream ended"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn revoking_through_the_api_ends_the_tokens_streams_at_once_sqlite() {
    revoking_through_the_api_ends_the_tokens_streams_at_once(Db::Sqlite).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn revoking_through_the_api_ends_the_tokens_streams_at_once_postgres() {
    revoking_through_the_api_ends_the_tokens_streams_at_once(Db::Postgres).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn revoked_elsewhere_or_expired_tokens_lose_their_streams_at_the_next_check_sqlite() {
    revoked_elsewhere_or_expired_tokens_lose_their_streams_at_the_next_check(Db::Sqlite).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn revoked_elsewhere_or_expired_tokens_lose_their_streams_at_the_next_check_postgres() {
    revoked_elsewhere_or_expired_tokens_lose_their_streams_at_the_next_check(Db::Postgres).await;
}
