//! The Store conformance suite: every test function below runs against SQLite and against
//! PostgreSQL (River's riverdrivertest idea), so the two backends cannot drift apart.
#![allow(clippy::unwrap_used)]

use flyscan_store::testkit::{DbBackend, TestDb, test_db};
use flyscan_store::*;
use serde_json::json;
use std::collections::{BTreeMap, HashSet};
use std::sync::Arc;
use std::time::Duration;

macro_rules! conformance {
    ($($name:ident),* $(,)?) => {
        mod sqlite {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $name() {
                    if let Some(db) = super::test_db(super::DbBackend::Sqlite, stringify!($name)).await {
                        super::$name(db).await;
                    }
                }
            )*
        }
        mod postgres {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $name() {
                    if let Some(db) = super::test_db(super::DbBackend::Postgres, stringify!($name)).await {
                        super::$name(db).await;
                    }
                }
            )*
        }
    };
}

conformance!(
    projects_and_tokens,
    tokens_expire_and_record_their_last_use,
    signin_codes_are_traded_once_by_any_store_on_the_database_and_expire,
    job_create_is_idempotent_per_project,
    job_list_filters_and_pages,
    job_list_filters_by_capture_and_creation_time_in_the_database,
    claim_takes_priority_then_time_and_respects_schedule_and_kinds,
    concurrent_claimers_never_share_a_job,
    a_stale_attempt_is_fenced_after_rescue,
    retryable_failures_back_off_then_fail_after_max_attempts,
    cancel_queued_running_and_finished_jobs,
    progress_is_monotonic_and_checkpoints_survive_a_requeue,
    logs_read_from_an_offset_and_events_follow_versions,
    artifacts_are_fenced_and_replaced_by_name,
    uploads_move_offsets_by_compare_and_set_and_expire,
    captures_collect_files_and_validation_problems,
    a_capture_with_thousands_of_files_is_created_whole_or_not_at_all,
    queue_stats_count_by_kind_and_state,
    stage_durations_feed_a_histogram,
    archive_captures_are_unpacked_under_a_lease,
    lease_loss_on_the_last_attempt_fails_the_job,
    a_subscriber_hears_a_new_job_quickly,
    records_of_another_project_are_not_found,
    a_parent_waits_for_its_children_and_cancels_and_retries_with_them,
    disk_reservations_of_different_projects_never_overcommit,
    captures_and_jobs_are_deleted_with_what_belongs_to_them,
    retention_sweeps_finished_jobs_and_forgets_unused_uploads,
    a_job_uses_what_its_params_reference_not_what_they_mention,
    deletes_are_recorded_with_the_forgetting_and_retried_later,
);

const LEASE: Duration = Duration::from_secs(30);

async fn project(db: &TestDb, name: &str) -> Project {
    db.store.project_create(name).await.unwrap()
}

fn claim(kind: &str) -> JobClaim {
    JobClaim {
        worker_id: "w1".into(),
        kinds: vec![kind.to_string()],
        lease: LEASE,
    }
}

async fn queue(db: &TestDb, p: &Project, kind: &str) -> Job {
    db.store
        .job_create(JobCreate::new(p.id, kind, json!({"n": 1})))
        .await
        .unwrap()
        .job
}

fn fenced<T: std::fmt::Debug>(r: Result<T>) -> bool {
    matches!(r, Err(StoreError::Fenced { .. }))
}

async fn projects_and_tokens(db: TestDb) {
    let p = project(&db, "alpha").await;
    assert!(matches!(
        db.store.project_create("alpha").await,
        Err(StoreError::Conflict(_))
    ));
    assert_eq!(db.store.project_get_by_name("alpha").await.unwrap(), p);
    assert_eq!(db.store.project_get(p.id).await.unwrap().name, "alpha");
    assert!(matches!(
        db.store.project_create("").await,
        Err(StoreError::Invalid(_))
    ));

    let t = db
        .store
        .token_create(TokenCreate {
            project_id: p.id,
            role: Role::Uploader,
            label: "laptop".into(),
            expires_at: None,
        })
        .await
        .unwrap();
    assert!(t.secret.starts_with("fls_") && t.secret.len() == 68);
    let who = db.store.token_authenticate(&t.secret).await.unwrap();
    assert_eq!(who.project_id, p.id);
    assert_eq!(who.project_name, "alpha");
    assert_eq!(who.role, Role::Uploader);
    assert!(matches!(
        db.store.token_authenticate("fls_wrong").await,
        Err(StoreError::NotFound { .. })
    ));
    let listed = db.store.token_list(p.id).await.unwrap();
    // Authenticating recorded the use (to the minute).
    let mut used = t.token.clone();
    used.last_used_at = Some(db.clock.now());
    assert_eq!(listed, vec![used]);

    // Revoking from another project's scope does nothing; from its own, it ends the token.
    let other = project(&db, "beta").await;
    assert!(
        db.store
            .token_revoke(t.token.id, Some(other.id))
            .await
            .is_err()
    );
    db.store.token_revoke(t.token.id, Some(p.id)).await.unwrap();
    assert!(db.store.token_authenticate(&t.secret).await.is_err());
    assert!(
        db.store
            .token_create(TokenCreate {
                project_id: ProjectId::new(),
                role: Role::Admin,
                label: String::new(),
                expires_at: None,
            })
            .await
            .is_err()
    );
}

async fn job_create_is_idempotent_per_project(db: TestDb) {
    let p = project(&db, "p").await;
    let q = project(&db, "q").await;
    let mut create = JobCreate::new(p.id, "rectify", json!({"capture": "c1"}));
    create.idempotency_key = Some("key-1".into());
    let first = db.store.job_create(create.clone()).await.unwrap();
    assert!(first.created);
    assert_eq!(first.job.state, JobState::Queued);
    assert_eq!(first.job.attempt, 0);
    let again = db.store.job_create(create.clone()).await.unwrap();
    assert!(!again.created && again.same_request);
    assert_eq!(again.job.id, first.job.id);

    let mut different = create.clone();
    different.params = json!({"capture": "c2"});
    let mismatch = db.store.job_create(different).await.unwrap();
    assert!(!mismatch.created && !mismatch.same_request);
    assert_eq!(mismatch.job.id, first.job.id);

    let mut elsewhere = create.clone();
    elsewhere.project_id = q.id;
    let other = db.store.job_create(elsewhere).await.unwrap();
    assert!(other.created);
    assert_ne!(other.job.id, first.job.id);

    // Without a key, every create is a new job.
    let a = queue(&db, &p, "rectify").await;
    let b = queue(&db, &p, "rectify").await;
    assert_ne!(a.id, b.id);

    let mut bad = JobCreate::new(p.id, "rectify", json!({}));
    bad.max_attempts = 0;
    assert!(matches!(
        db.store.job_create(bad).await,
        Err(StoreError::Invalid(_))
    ));
}

async fn job_list_filters_and_pages(db: TestDb) {
    let p = project(&db, "p").await;
    let mut ids = Vec::new();
    for i in 0..5 {
        let kind = if i % 2 == 0 { "rectify" } else { "align" };
        ids.push(queue(&db, &p, kind).await.id);
    }
    let running = db.store.job_claim(claim("align")).await.unwrap().unwrap();
    let list = |state, kind: Option<&str>, before, limit| JobList {
        state,
        kind: kind.map(String::from),
        before,
        ..JobList::of_project(p.id, limit)
    };
    let page1 = db.store.job_list(list(None, None, None, 2)).await.unwrap();
    assert_eq!(
        page1.items.iter().map(|j| j.id).collect::<Vec<_>>(),
        vec![ids[4], ids[3]]
    );
    let page2 = db
        .store
        .job_list(list(None, None, page1.next, 2))
        .await
        .unwrap();
    assert_eq!(
        page2.items.iter().map(|j| j.id).collect::<Vec<_>>(),
        vec![ids[2], ids[1]]
    );
    let page3 = db
        .store
        .job_list(list(None, None, page2.next, 2))
        .await
        .unwrap();
    assert_eq!(page3.items.len(), 1);
    assert_eq!(page3.next, None);

    let rectify = db
        .store
        .job_list(list(None, Some("rectify"), None, 10))
        .await
        .unwrap();
    assert_eq!(rectify.items.len(), 3);
    let run = db
        .store
        .job_list(list(Some(JobState::Running), None, None, 10))
        .await
        .unwrap();
    assert_eq!(
        run.items.iter().map(|j| j.id).collect::<Vec<_>>(),
        vec![running.id]
    );

    // Children of a parent (survey fan-out).
    let mut child = JobCreate::new(p.id, "rectify", json!({}));
    child.parent_id = Some(ids[0]);
    let c = db.store.job_create(child).await.unwrap().job;
    let mut by_parent = list(None, None, None, 10);
    by_parent.parent_id = Some(ids[0]);
    let children = db.store.job_list(by_parent).await.unwrap();
    assert_eq!(
        children.items.iter().map(|j| j.id).collect::<Vec<_>>(),
        vec![c.id]
    );
}

/// The capture and time filters are the query's own: a page is full (not a short page of a
/// bounded scan) and its cursor reads on among the matches only, however many jobs of other
/// captures lie between them.
async fn job_list_filters_by_capture_and_creation_time_in_the_database(db: TestDb) {
    let p = project(&db, "p").await;
    let other = project(&db, "other").await;
    let (a, b) = (CaptureId::new(), CaptureId::new());
    let mut of_a = Vec::new();
    let mut times = Vec::new();
    for i in 0..12 {
        // Jobs reading `a` are few among many reading `b`; one reads both.
        let captures = match i {
            3 | 7 | 10 => json!([a.to_string()]),
            5 => json!([b.to_string(), a.to_string()]),
            _ => json!([b.to_string()]),
        };
        let job = db
            .store
            .job_create(JobCreate::new(
                p.id,
                "rectify",
                json!({"captures": captures, "reference": a.to_string()}),
            ))
            .await
            .unwrap()
            .job;
        if matches!(i, 3 | 5 | 7 | 10) {
            of_a.push(job.id);
        }
        times.push(job.created_at);
        db.clock.advance(Duration::from_secs(60));
    }
    // Another project's job reading `a` is never listed.
    db.store
        .job_create(JobCreate::new(
            other.id,
            "rectify",
            json!({"captures": [a.to_string()]}),
        ))
        .await
        .unwrap();
    of_a.reverse();
    let by_capture = |before, limit| JobList {
        capture: Some(a),
        before,
        ..JobList::of_project(p.id, limit)
    };
    let first = db.store.job_list(by_capture(None, 2)).await.unwrap();
    assert_eq!(
        first.items.iter().map(|j| j.id).collect::<Vec<_>>(),
        of_a[..2]
    );
    let second = db.store.job_list(by_capture(first.next, 2)).await.unwrap();
    assert_eq!(
        second.items.iter().map(|j| j.id).collect::<Vec<_>>(),
        of_a[2..]
    );
    assert_eq!(second.next, None, "nothing of capture a is left");
    // A capture named elsewhere in the params (here `reference`) does not match.
    let none = db
        .store
        .job_list(JobList {
            capture: Some(CaptureId::new()),
            ..JobList::of_project(p.id, 50)
        })
        .await
        .unwrap();
    assert!(none.items.is_empty());

    // The window [times[4], times[8]): jobs 4..=7, at-or-after and strictly before.
    let window = db
        .store
        .job_list(JobList {
            created_after: Some(times[4]),
            created_before: Some(times[8]),
            ..JobList::of_project(p.id, 50)
        })
        .await
        .unwrap();
    assert_eq!(
        window
            .items
            .iter()
            .map(|j| j.created_at)
            .collect::<Vec<_>>(),
        times[4..8].iter().rev().copied().collect::<Vec<_>>()
    );
    // Both at once: capture a within the window holds jobs 5 and 7.
    let both = db
        .store
        .job_list(JobList {
            capture: Some(a),
            created_after: Some(times[4]),
            created_before: Some(times[8]),
            ..JobList::of_project(p.id, 50)
        })
        .await
        .unwrap();
    assert_eq!(
        both.items.iter().map(|j| j.id).collect::<Vec<_>>(),
        of_a[1..3]
    );
}

async fn claim_takes_priority_then_time_and_respects_schedule_and_kinds(db: TestDb) {
    let p = project(&db, "p").await;
    let low = queue(&db, &p, "k").await;
    db.clock.advance(Duration::from_millis(5));
    let low2 = queue(&db, &p, "k").await;
    let mut urgent = JobCreate::new(p.id, "k", json!({}));
    urgent.priority = 5;
    let urgent = db.store.job_create(urgent).await.unwrap().job;
    let mut later = JobCreate::new(p.id, "k", json!({}));
    later.priority = 9;
    later.scheduled_at = Some(db.clock.now() + chrono::Duration::seconds(60));
    let later = db.store.job_create(later).await.unwrap().job;
    let other_kind = queue(&db, &p, "other").await;

    let order: Vec<JobId> = {
        let mut v = Vec::new();
        while let Some(j) = db.store.job_claim(claim("k")).await.unwrap() {
            assert_eq!(j.state, JobState::Running);
            assert_eq!(j.attempt, 1);
            assert_eq!(j.worker_id.as_deref(), Some("w1"));
            assert_eq!(
                j.lease_expires_at,
                Some(db.clock.now() + chrono::Duration::from_std(LEASE).unwrap())
            );
            v.push(j.id);
        }
        v
    };
    assert_eq!(order, vec![urgent.id, low.id, low2.id]);

    // The scheduled job becomes claimable when its time comes.
    db.clock.advance(Duration::from_secs(61));
    let j = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    assert_eq!(j.id, later.id);

    // An empty kind list takes any kind.
    let any = JobClaim {
        kinds: vec![],
        ..claim("k")
    };
    let j = db.store.job_claim(any).await.unwrap().unwrap();
    assert_eq!(j.id, other_kind.id);
}

async fn concurrent_claimers_never_share_a_job(db: TestDb) {
    let p = project(&db, "p").await;
    let n = 60;
    let mut all = HashSet::new();
    for _ in 0..n {
        all.insert(queue(&db, &p, "race").await.id);
    }
    let mut tasks = Vec::new();
    for w in 0..6 {
        let store = db.store.clone();
        tasks.push(tokio::spawn(async move {
            let mut mine = Vec::new();
            loop {
                let params = JobClaim {
                    worker_id: format!("w{w}"),
                    kinds: vec!["race".into()],
                    lease: LEASE,
                };
                match store.job_claim(params).await.unwrap() {
                    Some(j) => mine.push((j.id, j.attempt)),
                    None => break,
                }
            }
            mine
        }));
    }
    let mut seen = HashSet::new();
    for t in tasks {
        for (id, attempt) in t.await.unwrap() {
            assert_eq!(attempt, 1);
            assert!(seen.insert(id), "job {id} claimed twice");
        }
    }
    assert_eq!(seen, all);
    let stats = db.store.queue_stats().await.unwrap();
    assert_eq!(stats.in_state(JobState::Running), n as u64);
}

async fn a_stale_attempt_is_fenced_after_rescue(db: TestDb) {
    let p = project(&db, "p").await;
    let job = queue(&db, &p, "k").await;
    let first = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    let a1 = Attempt::of(&first);
    let hb = db.store.job_heartbeat(a1, LEASE).await.unwrap();
    assert!(!hb.cancel_requested);

    // Nothing to rescue while the lease holds.
    db.clock.advance(Duration::from_secs(29));
    let rescue = JobRescue {
        limit: 100,
        backoff: Backoff {
            base: Duration::from_millis(1),
            max: Duration::from_millis(1),
        },
    };
    assert_eq!(
        db.store.job_rescue_expired(rescue).await.unwrap(),
        RescueCounts::default()
    );
    // The heartbeat at t0 renewed the lease to t0+30 s; at t0+31 s it has run out.
    db.clock.advance(Duration::from_secs(2));
    let counts = db.store.job_rescue_expired(rescue).await.unwrap();
    assert_eq!(counts.requeued, 1);
    let requeued = db.store.job_get(job.id, None).await.unwrap();
    assert_eq!(requeued.state, JobState::Queued);
    assert_eq!(
        requeued.last_error.as_ref().map(|e| e.code.as_str()),
        Some("lease_expired")
    );

    // The old attempt can no longer write anything.
    assert!(fenced(db.store.job_heartbeat(a1, LEASE).await));
    db.clock.advance(Duration::from_millis(5));
    let second = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    assert_eq!(second.id, job.id);
    assert_eq!(second.attempt, 2);
    let a2 = Attempt::of(&second);
    assert!(fenced(db.store.job_heartbeat(a1, LEASE).await));
    assert!(fenced(
        db.store
            .job_progress(JobProgress {
                attempt: a1,
                stage: "s".into(),
                stage_fraction: 0.5,
                overall_fraction: 0.5,
            })
            .await
    ));
    assert!(fenced(
        db.store
            .job_checkpoint_stage(JobCheckpoint {
                attempt: a1,
                stage: "s".into(),
                checkpoint_key: "x".into(),
                duration: Duration::from_millis(5),
            })
            .await
    ));
    assert!(fenced(db.store.job_log_append(a1, &["stale".into()]).await));
    assert!(fenced(db.store.job_complete(a1, json!({})).await));
    assert!(fenced(
        db.store
            .job_fail(JobFail {
                attempt: a1,
                error: JobError {
                    code: "x".into(),
                    reason: None,
                    message: "x".into(),
                    retryable: false,
                },
                backoff: Backoff::default(),
            })
            .await
    ));
    assert!(fenced(db.store.job_cancel_confirm(a1).await));

    // The live attempt is untouched and finishes.
    db.store.job_heartbeat(a2, LEASE).await.unwrap();
    let done = db
        .store
        .job_complete(a2, json!({"ok": true}))
        .await
        .unwrap();
    assert_eq!(done.state, JobState::Succeeded);
    assert_eq!(done.result, Some(json!({"ok": true})));
    assert_eq!(done.progress, 1.0);
    assert!(done.finished_at.is_some());
    assert!(fenced(db.store.job_complete(a2, json!({})).await));
}

async fn retryable_failures_back_off_then_fail_after_max_attempts(db: TestDb) {
    let p = project(&db, "p").await;
    let job = queue(&db, &p, "k").await;
    assert_eq!(job.max_attempts, 3);
    let backoff = Backoff {
        base: Duration::from_secs(10),
        max: Duration::from_secs(15),
    };
    let err = |retryable| JobError {
        code: "io".into(),
        reason: None,
        message: "disk hiccup".into(),
        retryable,
    };
    let mut ceilings = Vec::new();
    for attempt in 1..=3 {
        let j = db.store.job_claim(claim("k")).await.unwrap().unwrap();
        assert_eq!(j.attempt, attempt);
        let failed_at = db.clock.now();
        let after = db
            .store
            .job_fail(JobFail {
                attempt: Attempt::of(&j),
                error: err(true),
                backoff,
            })
            .await
            .unwrap();
        if attempt < 3 {
            assert_eq!(after.state, JobState::Queued);
            let wait = (after.scheduled_at - failed_at).to_std().unwrap();
            let ceiling = backoff.ceiling(attempt);
            assert!(
                wait >= ceiling / 2 && wait <= ceiling,
                "attempt {attempt}: waited {wait:?}, ceiling {ceiling:?}"
            );
            ceilings.push(ceiling);
            // Not claimable during the backoff.
            assert!(db.store.job_claim(claim("k")).await.unwrap().is_none());
            db.clock.advance(ceiling);
        } else {
            assert_eq!(after.state, JobState::Failed);
            assert_eq!(after.last_error, Some(err(true)));
            assert!(after.finished_at.is_some());
        }
    }
    assert_eq!(
        ceilings,
        vec![Duration::from_secs(10), Duration::from_secs(15)]
    );

    // A non-retryable error fails at once.
    let job2 = queue(&db, &p, "k").await;
    let j = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    assert_eq!(j.id, job2.id);
    let after = db
        .store
        .job_fail(JobFail {
            attempt: Attempt::of(&j),
            error: err(false),
            backoff,
        })
        .await
        .unwrap();
    assert_eq!(after.state, JobState::Failed);

    // A user's retry gives more attempts; retrying a queued job is a conflict.
    let retried = db
        .store
        .job_retry(JobRetry {
            job_id: job.id,
            project_id: Some(p.id),
            extra_attempts: Some(1),
        })
        .await
        .unwrap();
    assert_eq!(retried.state, JobState::Queued);
    assert_eq!(retried.max_attempts, 4);
    assert!(matches!(
        db.store
            .job_retry(JobRetry {
                job_id: job.id,
                project_id: None,
                extra_attempts: None,
            })
            .await,
        Err(StoreError::Conflict(_))
    ));
    let j = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    assert_eq!((j.id, j.attempt), (job.id, 4));
}

async fn cancel_queued_running_and_finished_jobs(db: TestDb) {
    let p = project(&db, "p").await;
    let cancel = |id| JobCancel {
        job_id: id,
        project_id: Some(p.id),
        reason: "user".into(),
    };
    // Queued: cancelled at once, never claimed.
    let q = queue(&db, &p, "k").await;
    let c = db.store.job_cancel(cancel(q.id)).await.unwrap();
    assert_eq!(c.state, JobState::Cancelled);
    assert!(db.store.job_claim(claim("k")).await.unwrap().is_none());
    assert!(matches!(
        db.store.job_cancel(cancel(q.id)).await,
        Err(StoreError::Conflict(_))
    ));

    // Running: the worker hears it on its heartbeat and confirms.
    let r = queue(&db, &p, "k").await;
    let j = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    assert_eq!(j.id, r.id);
    let c = db.store.job_cancel(cancel(r.id)).await.unwrap();
    assert_eq!(c.state, JobState::Running);
    assert!(c.cancel_requested);
    let hb = db
        .store
        .job_heartbeat(Attempt::of(&j), LEASE)
        .await
        .unwrap();
    assert!(hb.cancel_requested);
    let done = db.store.job_cancel_confirm(Attempt::of(&j)).await.unwrap();
    assert_eq!(done.state, JobState::Cancelled);

    // Running, worker gone: the rescuer cancels it when the lease runs out.
    let g = queue(&db, &p, "k").await;
    let j = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    assert_eq!(j.id, g.id);
    db.store.job_cancel(cancel(g.id)).await.unwrap();
    db.clock.advance(LEASE + Duration::from_secs(1));
    let counts = db
        .store
        .job_rescue_expired(JobRescue {
            limit: 10,
            backoff: Backoff::default(),
        })
        .await
        .unwrap();
    assert_eq!(counts.cancelled, 1);
    assert_eq!(
        db.store.job_get(g.id, None).await.unwrap().state,
        JobState::Cancelled
    );

    // Finished: conflict. Cancelled jobs can be retried.
    let s = queue(&db, &p, "k").await;
    let j = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    db.store
        .job_complete(Attempt::of(&j), json!(null))
        .await
        .unwrap();
    assert!(matches!(
        db.store.job_cancel(cancel(s.id)).await,
        Err(StoreError::Conflict(_))
    ));
    let again = db
        .store
        .job_retry(JobRetry {
            job_id: q.id,
            project_id: Some(p.id),
            extra_attempts: None,
        })
        .await
        .unwrap();
    assert_eq!(again.state, JobState::Queued);
    assert!(!again.cancel_requested);
}

async fn progress_is_monotonic_and_checkpoints_survive_a_requeue(db: TestDb) {
    let p = project(&db, "p").await;
    queue(&db, &p, "k").await;
    let j = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    let a = Attempt::of(&j);
    let progress = |stage: &str, s: f64, o: f64| JobProgress {
        attempt: a,
        stage: stage.into(),
        stage_fraction: s,
        overall_fraction: o,
    };
    db.store
        .job_progress(progress("rectify", 0.5, 0.25))
        .await
        .unwrap();
    db.store
        .job_progress(progress("rectify", 0.3, 0.1))
        .await
        .unwrap();
    let now = db.store.job_get(j.id, None).await.unwrap();
    assert_eq!(now.stage.as_deref(), Some("rectify"));
    assert_eq!(now.progress, 0.25);
    assert_eq!(now.stages.len(), 1);
    assert_eq!(now.stages[0].fraction, 0.5);
    assert!(matches!(
        db.store.job_progress(progress("rectify", 1.5, 0.1)).await,
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(
        db.store
            .job_progress(progress("rectify", f64::NAN, 0.1))
            .await,
        Err(StoreError::Invalid(_))
    ));

    db.store
        .job_checkpoint_stage(JobCheckpoint {
            attempt: a,
            stage: "rectify".into(),
            checkpoint_key: "jobs/x/checkpoints/rectify".into(),
            duration: Duration::from_millis(1500),
        })
        .await
        .unwrap();
    db.store
        .job_progress(progress("report", 0.1, 0.6))
        .await
        .unwrap();
    // The worker dies; a new attempt sees the finished stage and its checkpoint.
    db.clock.advance(LEASE * 2);
    db.store
        .job_rescue_expired(JobRescue {
            limit: 10,
            backoff: Backoff {
                base: Duration::ZERO,
                max: Duration::ZERO,
            },
        })
        .await
        .unwrap();
    let j2 = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    assert_eq!(j2.attempt, 2);
    let names: Vec<_> = j2.stages.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, vec!["rectify", "report"]);
    assert_eq!(
        j2.stages[0].checkpoint_key.as_deref(),
        Some("jobs/x/checkpoints/rectify")
    );
    assert_eq!(j2.stages[0].fraction, 1.0);
    assert!(j2.stages[0].finished_at.is_some());
    assert_eq!(j2.stages[1].checkpoint_key, None);
    assert_eq!(j2.progress, 0.6);
}

async fn logs_read_from_an_offset_and_events_follow_versions(db: TestDb) {
    let p = project(&db, "p").await;
    let created = queue(&db, &p, "k").await;
    let j = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    assert!(j.version > created.version);
    assert_ne!(j.etag(), created.etag());
    let a = Attempt::of(&j);
    let lines: Vec<String> = (0..5).map(|i| format!("line {i}")).collect();
    db.store.job_log_append(a, &lines[..3]).await.unwrap();
    db.store.job_log_append(a, &lines[3..]).await.unwrap();
    db.store.job_log_append(a, &[]).await.unwrap();
    let all = db.store.job_log_read(j.id, 0, 100).await.unwrap();
    assert_eq!(
        all.lines.iter().map(|l| l.line.clone()).collect::<Vec<_>>(),
        lines
    );
    assert_eq!(
        all.lines.iter().map(|l| l.seq).collect::<Vec<_>>(),
        vec![0, 1, 2, 3, 4]
    );
    assert_eq!(all.next_offset, 5);
    let tail = db.store.job_log_read(j.id, 3, 1).await.unwrap();
    assert_eq!(tail.lines.len(), 1);
    assert_eq!(tail.lines[0].line, "line 3");
    assert_eq!(tail.next_offset, 4);
    let none = db.store.job_log_read(j.id, 5, 10).await.unwrap();
    assert!(none.lines.is_empty());
    assert_eq!(none.next_offset, 5);
    let long = "x".repeat(100_000);
    db.store.job_log_append(a, &[long]).await.unwrap();
    let cut = db.store.job_log_read(j.id, 5, 1).await.unwrap();
    assert!(cut.lines[0].line.len() < 10_000);
    assert_eq!(db.store.job_get(j.id, None).await.unwrap().log_lines, 6);

    db.store
        .job_progress(JobProgress {
            attempt: a,
            stage: "s".into(),
            stage_fraction: 1.0,
            overall_fraction: 0.9,
        })
        .await
        .unwrap();
    let before = db.store.job_get(j.id, None).await.unwrap();
    db.store.job_complete(a, json!({})).await.unwrap();
    let after = db.store.job_get(j.id, None).await.unwrap();
    assert!(after.version > before.version);

    let events = db.store.job_events(j.id, 0, 100).await.unwrap();
    let kinds: Vec<_> = events.iter().map(|e| e.kind.as_str()).collect();
    assert_eq!(kinds, vec!["created", "claimed", "progress", "succeeded"]);
    assert!(events.windows(2).all(|w| w[0].seq < w[1].seq));
    let later = db.store.job_events(j.id, events[1].seq, 100).await.unwrap();
    assert_eq!(later.len(), 2);
    assert_eq!(later[0].data["overall_fraction"], json!(0.9));
}

async fn artifacts_are_fenced_and_replaced_by_name(db: TestDb) {
    let p = project(&db, "p").await;
    queue(&db, &p, "k").await;
    let j = db.store.job_claim(claim("k")).await.unwrap().unwrap();
    let put = |name: &str, size| ArtifactPut {
        attempt: Attempt::of(&j),
        name: name.into(),
        size,
        sha256: format!("{size:064x}"),
        object_key: format!("jobs/{}/artifacts/{name}", j.id),
        content_type: "application/json".into(),
    };
    db.store
        .artifact_put(put("diagnostics.json", 10))
        .await
        .unwrap();
    db.store.artifact_put(put("a.png", 5)).await.unwrap();
    let replaced = db
        .store
        .artifact_put(put("diagnostics.json", 12))
        .await
        .unwrap();
    assert_eq!(replaced.size, 12);
    let list = db.store.artifact_list(j.id).await.unwrap();
    assert_eq!(
        list.iter()
            .map(|a| (a.name.as_str(), a.size))
            .collect::<Vec<_>>(),
        vec![("a.png", 5), ("diagnostics.json", 12)]
    );
    assert_eq!(
        db.store
            .artifact_get(j.id, "diagnostics.json")
            .await
            .unwrap()
            .sha256,
        format!("{:064x}", 12)
    );
    assert!(matches!(
        db.store.artifact_get(j.id, "nope").await,
        Err(StoreError::NotFound { .. })
    ));
    db.store
        .job_complete(Attempt::of(&j), json!({}))
        .await
        .unwrap();
    assert!(fenced(db.store.artifact_put(put("late", 1)).await));
}

async fn uploads_move_offsets_by_compare_and_set_and_expire(db: TestDb) {
    let p = project(&db, "p").await;
    let expires = db.clock.now() + chrono::Duration::hours(1);
    let mut meta = BTreeMap::new();
    meta.insert("filename".to_string(), "scan.e57".to_string());
    let u = db
        .store
        .upload_create(UploadCreate {
            project_id: p.id,
            length: 12 * 1024 * 1024,
            metadata: meta.clone(),
            object_key: "uploads/u1".into(),
            multipart_id: Some("mp-1".into()),
            capture_id: None,
            file_path: Some("scan.e57".into()),
            expires_at: expires,
        })
        .await
        .unwrap();
    assert_eq!(u.offset, 0);
    assert_eq!(u.state, UploadState::Active);
    assert_eq!(u.metadata, meta);
    let five = 5 * 1024 * 1024;
    let append = |from, to, part: Option<UploadPart>| UploadAppend {
        id: u.id,
        expected_offset: from,
        new_offset: to,
        part,
        checksum_state: Some(vec![1, 2, 3]),
        expires_at: expires,
    };
    let u1 = db
        .store
        .upload_append_progress(append(
            0,
            five,
            Some(UploadPart {
                number: 1,
                etag: "\"e1\"".into(),
                size: five,
            }),
        ))
        .await
        .unwrap();
    assert_eq!(u1.offset, five);
    assert_eq!(u1.parts.len(), 1);
    assert_eq!(u1.checksum_state, Some(vec![1, 2, 3]));
    // A second connection that still thinks the offset is 0 loses.
    assert!(matches!(
        db.store.upload_append_progress(append(0, 100, None)).await,
        Err(StoreError::Conflict(_))
    ));
    // Past the length: invalid. Not complete yet: conflict.
    assert!(matches!(
        db.store
            .upload_append_progress(append(five, 13 * 1024 * 1024, None))
            .await,
        Err(StoreError::Invalid(_))
    ));
    let complete = UploadComplete {
        id: u.id,
        sha256: "ab".repeat(32),
    };
    assert!(matches!(
        db.store.upload_complete(complete.clone()).await,
        Err(StoreError::Conflict(_))
    ));
    db.store
        .upload_append_progress(append(
            five,
            12 * 1024 * 1024,
            Some(UploadPart {
                number: 2,
                etag: "\"e2\"".into(),
                size: 7 * 1024 * 1024,
            }),
        ))
        .await
        .unwrap();
    let done = db.store.upload_complete(complete.clone()).await.unwrap();
    assert_eq!(done.state, UploadState::Completed);
    assert_eq!(
        done.parts.iter().map(|p| p.number).collect::<Vec<_>>(),
        vec![1, 2]
    );
    assert_eq!(done.sha256.as_deref(), Some(complete.sha256.as_str()));
    assert!(matches!(
        db.store.upload_complete(complete).await,
        Err(StoreError::Conflict(_))
    ));

    // Stale uploads expire; completed ones do not.
    let stale = db
        .store
        .upload_create(UploadCreate {
            project_id: p.id,
            length: 10,
            metadata: BTreeMap::new(),
            object_key: "uploads/u2".into(),
            multipart_id: None,
            capture_id: None,
            file_path: None,
            expires_at: db.clock.now() + chrono::Duration::minutes(5),
        })
        .await
        .unwrap();
    assert!(db.store.upload_expire_stale(10).await.unwrap().is_empty());
    db.clock.advance(Duration::from_secs(2 * 3600));
    let expired = db.store.upload_expire_stale(10).await.unwrap();
    assert_eq!(
        expired.iter().map(|u| u.id).collect::<Vec<_>>(),
        vec![stale.id]
    );
    assert!(db.store.upload_get(stale.id, None).await.is_err());
    assert!(db.store.upload_get(u.id, Some(p.id)).await.is_ok());
    db.store.upload_delete(u.id, Some(p.id)).await.unwrap();
    assert!(matches!(
        db.store.upload_get(u.id, None).await,
        Err(StoreError::NotFound { .. })
    ));
}

async fn captures_collect_files_and_validation_problems(db: TestDb) {
    let p = project(&db, "p").await;
    let c = db
        .store
        .capture_create(CaptureCreate {
            project_id: p.id,
            name: "tower-1".into(),
            kind: "aerial".into(),
            archive: None,
        })
        .await
        .unwrap();
    assert_eq!(c.state, CaptureState::Open);
    let add = |path: &str, size| CaptureFileAdd {
        capture_id: c.id,
        path: path.into(),
        object_key: format!("captures/{}/{path}", c.id),
        size,
        sha256: "00".repeat(32),
    };
    db.store
        .capture_file_add(add("rig.json", 10))
        .await
        .unwrap();
    db.store
        .capture_file_add(add("scan.e57", 99))
        .await
        .unwrap();
    let c2 = db
        .store
        .capture_file_add(add("rig.json", 11))
        .await
        .unwrap();
    assert_eq!(
        c2.files
            .iter()
            .map(|f| (f.path.as_str(), f.size))
            .collect::<Vec<_>>(),
        vec![("rig.json", 11), ("scan.e57", 99)]
    );
    let mut problems = BTreeMap::new();
    problems.insert("scan.e57".to_string(), vec!["NaN point at 3".to_string()]);
    let v = db
        .store
        .capture_validation_set(CaptureValidation {
            capture_id: c.id,
            file_problems: problems,
            problems: vec!["no frames.csv".into()],
        })
        .await
        .unwrap();
    assert_eq!(v.state, CaptureState::Invalid);
    assert_eq!(v.problems, vec!["no frames.csv".to_string()]);
    assert_eq!(v.files[1].problems, vec!["NaN point at 3".to_string()]);
    assert!(v.files[0].problems.is_empty());
    assert!(v.validated_at.is_some());
    assert!(matches!(
        db.store.capture_file_add(add("frames.csv", 1)).await,
        Err(StoreError::Conflict(_))
    ));

    let ok = db
        .store
        .capture_create(CaptureCreate {
            project_id: p.id,
            name: "static-1".into(),
            kind: "static".into(),
            archive: None,
        })
        .await
        .unwrap();
    let ok = db
        .store
        .capture_validation_set(CaptureValidation {
            capture_id: ok.id,
            file_problems: BTreeMap::new(),
            problems: vec![],
        })
        .await
        .unwrap();
    assert_eq!(ok.state, CaptureState::Valid);

    let page = db
        .store
        .capture_list(CaptureList {
            project_id: p.id,
            limit: 1,
            after: None,
        })
        .await
        .unwrap();
    assert_eq!(page.items[0].id, ok.id);
    let page2 = db
        .store
        .capture_list(CaptureList {
            project_id: p.id,
            limit: 1,
            after: page.next,
        })
        .await
        .unwrap();
    assert_eq!(page2.items[0].id, c.id);
    assert_eq!(page2.next, None);
}

async fn queue_stats_count_by_kind_and_state(db: TestDb) {
    let p = project(&db, "p").await;
    for _ in 0..3 {
        queue(&db, &p, "rectify").await;
    }
    queue(&db, &p, "align").await;
    let mut later = JobCreate::new(p.id, "align", json!({}));
    later.scheduled_at = Some(db.clock.now() + chrono::Duration::hours(1));
    db.store.job_create(later).await.unwrap();
    db.store.job_claim(claim("rectify")).await.unwrap().unwrap();
    db.clock.advance(Duration::from_secs(7));
    let s = db.store.queue_stats().await.unwrap();
    assert_eq!(s.counts[&("rectify".to_string(), JobState::Queued)], 2);
    assert_eq!(s.counts[&("rectify".to_string(), JobState::Running)], 1);
    assert_eq!(s.counts[&("align".to_string(), JobState::Queued)], 2);
    assert_eq!(s.in_state(JobState::Queued), 4);
    assert_eq!(s.ready, 3);
    assert_eq!(s.oldest_ready_age, Some(Duration::from_secs(7)));
}

async fn lease_loss_on_the_last_attempt_fails_the_job(db: TestDb) {
    let p = project(&db, "p").await;
    let mut one = JobCreate::new(p.id, "k", json!({}));
    one.max_attempts = 1;
    let job = db.store.job_create(one).await.unwrap().job;
    db.store.job_claim(claim("k")).await.unwrap().unwrap();
    db.clock.advance(LEASE + Duration::from_millis(1));
    let counts = db
        .store
        .job_rescue_expired(JobRescue {
            limit: 10,
            backoff: Backoff::default(),
        })
        .await
        .unwrap();
    assert_eq!(counts.failed, 1);
    let j = db.store.job_get(job.id, None).await.unwrap();
    assert_eq!(j.state, JobState::Failed);
    assert_eq!(
        j.last_error.map(|e| e.code),
        Some("lease_expired".to_string())
    );
    let kinds: Vec<String> = db
        .store
        .job_events(job.id, 0, 10)
        .await
        .unwrap()
        .into_iter()
        .map(|e| e.kind)
        .collect();
    assert_eq!(kinds, vec!["created", "claimed", "failed"]);
}

async fn a_subscriber_hears_a_new_job_quickly(db: TestDb) {
    let p = project(&db, "p").await;
    let mut rx = db.store.subscribe();
    let kind = format!("wake-{}", uuid_like());
    let started = std::time::Instant::now();
    queue(&db, &p, &kind).await;
    loop {
        let n = tokio::time::timeout(Duration::from_secs(2), rx.recv())
            .await
            .expect("no notice within 2 s")
            .unwrap();
        if n == (Notice::JobQueued { kind: kind.clone() }) {
            break;
        }
    }
    assert!(started.elapsed() < Duration::from_millis(500));
}

fn uuid_like() -> String {
    JobId::new().to_string()
}

async fn records_of_another_project_are_not_found(db: TestDb) {
    let p = project(&db, "p").await;
    let q = project(&db, "q").await;
    let j = queue(&db, &p, "k").await;
    assert!(db.store.job_get(j.id, Some(p.id)).await.is_ok());
    assert!(matches!(
        db.store.job_get(j.id, Some(q.id)).await,
        Err(StoreError::NotFound { .. })
    ));
    assert!(matches!(
        db.store
            .job_cancel(JobCancel {
                job_id: j.id,
                project_id: Some(q.id),
                reason: String::new(),
            })
            .await,
        Err(StoreError::NotFound { .. })
    ));
    let c = db
        .store
        .capture_create(CaptureCreate {
            project_id: p.id,
            name: "c".into(),
            kind: "aerial".into(),
            archive: None,
        })
        .await
        .unwrap();
    assert!(db.store.capture_get(c.id, Some(q.id)).await.is_err());
    let listed = db
        .store
        .job_list(JobList::of_project(q.id, 10))
        .await
        .unwrap();
    assert!(listed.items.is_empty());
    let _unused: Arc<dyn Store> = db.store.clone();
}

async fn stage_durations_feed_a_histogram(db: TestDb) {
    let p = project(&db, "p").await;
    for (stage_ms, kind) in [
        (300, "rectify"),
        (1500, "rectify"),
        (40_000, "rectify"),
        (2, "align"),
    ] {
        queue(&db, &p, kind).await;
        let job = db.store.job_claim(claim(kind)).await.unwrap().unwrap();
        let attempt = Attempt::of(&job);
        db.store
            .job_checkpoint_stage(JobCheckpoint {
                attempt,
                stage: "estimate".into(),
                checkpoint_key: format!("jobs/{}/estimate", job.id),
                duration: Duration::from_millis(stage_ms),
            })
            .await
            .unwrap();
        let done = db.store.job_get(job.id, None).await.unwrap();
        assert_eq!(
            done.stages[0].duration,
            Some(Duration::from_millis(stage_ms))
        );
        db.store.job_complete(attempt, json!({})).await.unwrap();
    }
    // A stage only reported, never finished, has no duration yet.
    queue(&db, &p, "rectify").await;
    let job = db.store.job_claim(claim("rectify")).await.unwrap().unwrap();
    db.store
        .job_progress(JobProgress {
            attempt: Attempt::of(&job),
            stage: "track".into(),
            stage_fraction: 0.5,
            overall_fraction: 0.1,
        })
        .await
        .unwrap();

    let s = db.store.queue_stats().await.unwrap();
    assert_eq!(s.stage_durations.len(), 2, "{:?}", s.stage_durations);
    let align = &s.stage_durations[0];
    assert_eq!(
        (align.kind.as_str(), align.stage.as_str()),
        ("align", "estimate")
    );
    assert_eq!(align.count, 1);
    assert!(align.buckets.iter().all(|&n| n == 1));
    let rectify = &s.stage_durations[1];
    assert_eq!((rectify.kind.as_str(), rectify.count), ("rectify", 3));
    assert!((rectify.sum_seconds - 41.8).abs() < 1e-9);
    let at = |bound: f64| {
        let i = STAGE_DURATION_BUCKETS
            .iter()
            .position(|&b| b == bound)
            .unwrap();
        rectify.buckets[i]
    };
    assert_eq!(
        (at(0.25), at(0.5), at(2.5), at(30.0), at(60.0)),
        (0, 1, 2, 2, 3)
    );
}

async fn archive_captures_are_unpacked_under_a_lease(db: TestDb) {
    let p = project(&db, "p").await;
    let archive = UploadId::new();
    let c = db
        .store
        .capture_create(CaptureCreate {
            project_id: p.id,
            name: "site".into(),
            kind: "static".into(),
            archive: Some(archive),
        })
        .await
        .unwrap();
    assert_eq!(c.state, CaptureState::Unpacking);
    assert_eq!(c.archive_upload, Some(archive));
    let lease = Duration::from_secs(60);
    let claimed = db.store.capture_unpack_claim(lease).await.unwrap().unwrap();
    assert_eq!(claimed.id, c.id);
    // Held: nobody else gets it, until the lease runs out.
    assert!(
        db.store
            .capture_unpack_claim(lease)
            .await
            .unwrap()
            .is_none()
    );
    db.clock.advance(Duration::from_secs(61));
    let again = db.store.capture_unpack_claim(lease).await.unwrap().unwrap();
    assert_eq!(again.id, c.id);
    assert!(db.store.capture_unpack_renew(c.id, lease).await.unwrap());
    db.clock.advance(Duration::from_secs(59));
    assert!(
        db.store
            .capture_unpack_claim(lease)
            .await
            .unwrap()
            .is_none()
    );
    // The unpacker adds the files while unpacking, then hands over to validation.
    db.store
        .capture_file_add(CaptureFileAdd {
            capture_id: c.id,
            path: "rig.json".into(),
            object_key: format!("captures/{}/files/rig.json", c.id),
            size: 2,
            sha256: "00".repeat(32),
        })
        .await
        .unwrap();
    let job = queue(&db, &p, "validate").await;
    let ready = db
        .store
        .capture_ready(CaptureReady {
            capture_id: c.id,
            validate_job: Some(job.id),
            problems: Vec::new(),
        })
        .await
        .unwrap();
    assert_eq!(ready.state, CaptureState::Open);
    assert_eq!(ready.archive_upload, None);
    assert_eq!(ready.validate_job, Some(job.id));
    assert_eq!(ready.files.len(), 1);
    db.clock.advance(Duration::from_secs(3600));
    assert!(
        db.store
            .capture_unpack_claim(lease)
            .await
            .unwrap()
            .is_none()
    );
    assert!(!db.store.capture_unpack_renew(c.id, lease).await.unwrap());

    // An archive that does not form a capture: invalid at once, with the reasons.
    let bad = db
        .store
        .capture_create(CaptureCreate {
            project_id: p.id,
            name: "bad".into(),
            kind: "static".into(),
            archive: Some(UploadId::new()),
        })
        .await
        .unwrap();
    let refused = db
        .store
        .capture_ready(CaptureReady {
            capture_id: bad.id,
            validate_job: None,
            problems: vec!["../x: a path may not contain `..`".into()],
        })
        .await
        .unwrap();
    assert_eq!(refused.state, CaptureState::Invalid);
    assert_eq!(refused.problems.len(), 1);
    assert!(refused.validated_at.is_some());
    let missing = db
        .store
        .capture_ready(CaptureReady {
            capture_id: CaptureId::new(),
            validate_job: None,
            problems: Vec::new(),
        })
        .await;
    assert!(matches!(missing, Err(StoreError::NotFound { .. })));
}

async fn child(db: &TestDb, p: &Project, parent: JobId, n: i32) -> Job {
    let mut c = JobCreate::new(p.id, "child", json!({"n": n}));
    c.parent_id = Some(parent);
    db.store.job_create(c).await.unwrap().job
}

async fn a_parent_waits_for_its_children_and_cancels_and_retries_with_them(db: TestDb) {
    let p = project(&db, "p").await;
    let hour = chrono::Duration::hours(1);
    let parent = queue(&db, &p, "parent").await;
    let a = child(&db, &p, parent.id, 1).await;
    let b = child(&db, &p, parent.id, 2).await;
    let page = db
        .store
        .job_list(JobList {
            parent_id: Some(parent.id),
            ..JobList::of_project(p.id, 10)
        })
        .await
        .unwrap();
    let mut ids: Vec<JobId> = page.items.iter().map(|j| j.id).collect();
    ids.sort();
    let mut want = vec![a.id, b.id];
    want.sort();
    assert_eq!(ids, want);

    // The parent parks: queued again, not claimable before `until`, no attempt used up.
    let run1 = db.store.job_claim(claim("parent")).await.unwrap().unwrap();
    let parked = db
        .store
        .job_wait(JobWait {
            attempt: Attempt::of(&run1),
            until: db.store.now() + hour,
            reason: "2 children running".into(),
        })
        .await
        .unwrap();
    assert_eq!(parked.state, JobState::Queued);
    assert_eq!(parked.max_attempts, run1.max_attempts + 1);
    assert!(parked.scheduled_at > db.store.now());
    assert!(db.store.job_claim(claim("parent")).await.unwrap().is_none());
    // The parked attempt is over: its writes are fenced.
    assert!(fenced(
        db.store.job_heartbeat(Attempt::of(&run1), LEASE).await
    ));
    assert!(fenced(
        db.store
            .job_wait(JobWait {
                attempt: Attempt::of(&run1),
                until: db.store.now(),
                reason: "again".into(),
            })
            .await
    ));

    // A child finishing wakes its parked parent at once.
    db.clock.advance(Duration::from_secs(1));
    let ca = db.store.job_claim(claim("child")).await.unwrap().unwrap();
    db.store
        .job_complete(Attempt::of(&ca), json!({}))
        .await
        .unwrap();
    let run2 = db.store.job_claim(claim("parent")).await.unwrap().unwrap();
    assert_eq!(run2.id, parent.id);
    assert_eq!(run2.attempt, run1.attempt + 1);
    let events = db.store.job_events(parent.id, 0, 100).await.unwrap();
    assert!(events.iter().any(|e| e.kind == "waiting"));
    assert!(events.iter().any(|e| e.kind == "woken"));

    // A child finishing while the parent runs (no wake-up possible) is not missed: the next
    // wait leaves the parent claimable at once.
    db.clock.advance(Duration::from_secs(1));
    let cb = db.store.job_claim(claim("child")).await.unwrap().unwrap();
    db.store
        .job_fail(JobFail {
            attempt: Attempt::of(&cb),
            error: JobError {
                code: "bad".into(),
                reason: None,
                message: "broken".into(),
                retryable: false,
            },
            backoff: Backoff::default(),
        })
        .await
        .unwrap();
    let parked = db
        .store
        .job_wait(JobWait {
            attempt: Attempt::of(&run2),
            until: db.store.now() + hour,
            reason: "1 child running".into(),
        })
        .await
        .unwrap();
    assert!(parked.scheduled_at <= db.store.now(), "{parked:?}");
    db.clock.advance(Duration::from_secs(1));
    let run3 = db.store.job_claim(claim("parent")).await.unwrap().unwrap();
    assert_eq!(run3.id, parent.id);
    // Nothing finished since this claim: the parent stays parked.
    db.clock.advance(Duration::from_secs(1));
    let parked = db
        .store
        .job_wait(JobWait {
            attempt: Attempt::of(&run3),
            until: db.store.now() + hour,
            reason: "nothing new".into(),
        })
        .await
        .unwrap();
    assert!(parked.scheduled_at > db.store.now(), "{parked:?}");

    // Cancelling a parent cancels its unfinished children: queued ones at once, running
    // ones by request. A parked parent with a cancel request is cancelled, not requeued.
    let q = queue(&db, &p, "parent").await;
    let running = child(&db, &p, q.id, 3).await;
    let cr = db.store.job_claim(claim("child")).await.unwrap().unwrap();
    assert_eq!(cr.id, running.id);
    let waiting = child(&db, &p, q.id, 4).await;
    let cancelled = db
        .store
        .job_cancel(JobCancel {
            job_id: q.id,
            project_id: Some(p.id),
            reason: "user".into(),
        })
        .await
        .unwrap();
    assert_eq!(cancelled.state, JobState::Cancelled);
    assert_eq!(
        db.store.job_get(waiting.id, None).await.unwrap().state,
        JobState::Cancelled
    );
    let r = db.store.job_get(running.id, None).await.unwrap();
    assert_eq!(r.state, JobState::Running);
    assert!(r.cancel_requested);
    assert!(
        db.store
            .job_heartbeat(Attempt::of(&cr), LEASE)
            .await
            .unwrap()
            .cancel_requested
    );
    db.store.job_cancel_confirm(Attempt::of(&cr)).await.unwrap();

    // Retrying the parent retries its failed and cancelled children.
    let again = db
        .store
        .job_retry(JobRetry {
            job_id: q.id,
            project_id: Some(p.id),
            extra_attempts: None,
        })
        .await
        .unwrap();
    assert_eq!(again.state, JobState::Queued);
    for id in [running.id, waiting.id] {
        let j = db.store.job_get(id, None).await.unwrap();
        assert_eq!(j.state, JobState::Queued, "{j:?}");
        assert!(!j.cancel_requested);
    }

    // A running parent asked to cancel and then parking ends cancelled.
    let run = db.store.job_claim(claim("parent")).await.unwrap().unwrap();
    assert_eq!(run.id, q.id);
    db.store
        .job_cancel(JobCancel {
            job_id: q.id,
            project_id: None,
            reason: "user".into(),
        })
        .await
        .unwrap();
    let end = db
        .store
        .job_wait(JobWait {
            attempt: Attempt::of(&run),
            until: db.store.now() + hour,
            reason: "children".into(),
        })
        .await
        .unwrap();
    assert_eq!(end.state, JobState::Cancelled);
    assert!(end.finished_at.is_some());
}

fn new_files(n: usize) -> Vec<CaptureFileNew> {
    (0..n)
        .map(|i| CaptureFileNew {
            path: format!("frames/{i:06}.jpg"),
            object_key: format!("k/{i}"),
            size: i as u64 + 1,
            sha256: "00".repeat(32),
        })
        .collect()
}

async fn a_capture_with_thousands_of_files_is_created_whole_or_not_at_all(db: TestDb) {
    let p = project(&db, "p").await;
    let capture_id = CaptureId::new();
    let validate = |capture_id: CaptureId| {
        let mut job = JobCreate::new(
            p.id,
            "validate",
            json!({"captures": [capture_id.to_string()]}),
        );
        job.idempotency_key = Some(format!("validate:{capture_id}"));
        job
    };
    let started = std::time::Instant::now();
    let c = db
        .store
        .capture_create_with_files(CaptureCreateWithFiles {
            capture_id,
            project_id: p.id,
            name: "big".into(),
            kind: "aerial".into(),
            files: new_files(3000),
            validate: validate(capture_id),
        })
        .await
        .unwrap();
    let took = started.elapsed();
    assert!(took < Duration::from_secs(5), "3,000 files took {took:?}");
    assert_eq!(c.id, capture_id);
    assert_eq!(c.state, CaptureState::Open);
    assert_eq!(c.files.len(), 3000);
    assert_eq!(c.files[2999].size, 3000);
    let job = db
        .store
        .job_get(c.validate_job.unwrap(), Some(p.id))
        .await
        .unwrap();
    assert_eq!(
        (job.kind.as_str(), job.state),
        ("validate", JobState::Queued)
    );

    // A failure half-way (a path too long, in the last batch) leaves neither the capture nor
    // its files nor its job.
    let broken_id = CaptureId::new();
    let mut files = new_files(2500);
    files[2400].path = "x".repeat(5000);
    let error = db
        .store
        .capture_create_with_files(CaptureCreateWithFiles {
            capture_id: broken_id,
            project_id: p.id,
            name: "broken".into(),
            kind: "aerial".into(),
            files,
            validate: validate(broken_id),
        })
        .await
        .unwrap_err();
    assert!(matches!(error, StoreError::Invalid(_)), "{error:?}");
    assert!(matches!(
        db.store.capture_get(broken_id, None).await,
        Err(StoreError::NotFound { .. })
    ));
    // The same path twice is refused before anything is written.
    let twice_id = CaptureId::new();
    let mut files = new_files(3);
    files[2].path = files[0].path.clone();
    assert!(matches!(
        db.store
            .capture_create_with_files(CaptureCreateWithFiles {
                capture_id: twice_id,
                project_id: p.id,
                name: "twice".into(),
                kind: "aerial".into(),
                files,
                validate: validate(twice_id),
            })
            .await,
        Err(StoreError::Invalid(_))
    ));
    let jobs = db
        .store
        .job_list(JobList::of_project(p.id, 100))
        .await
        .unwrap();
    assert_eq!(jobs.items.len(), 1, "only the whole capture's job exists");

    // A caller that goes away mid-transaction (the future is dropped) leaves nothing either.
    let dropped_id = CaptureId::new();
    let creating = db.store.capture_create_with_files(CaptureCreateWithFiles {
        capture_id: dropped_id,
        project_id: p.id,
        name: "dropped".into(),
        kind: "aerial".into(),
        files: new_files(20_000),
        validate: validate(dropped_id),
    });
    let _ = tokio::time::timeout(Duration::from_millis(20), creating).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    match db.store.capture_get(dropped_id, None).await {
        Err(StoreError::NotFound { .. }) => {}
        // Finished within the timeout: then whole.
        Ok(c) => {
            assert_eq!(c.files.len(), 20_000);
            assert!(c.validate_job.is_some());
        }
        Err(other) => panic!("{other}"),
    }

    // The unpacker's batch adds to an open capture only.
    let open = db
        .store
        .capture_create(CaptureCreate {
            project_id: p.id,
            name: "open".into(),
            kind: "static".into(),
            archive: None,
        })
        .await
        .unwrap();
    db.store
        .capture_files_add(open.id, new_files(450))
        .await
        .unwrap();
    assert_eq!(
        db.store
            .capture_get(open.id, None)
            .await
            .unwrap()
            .files
            .len(),
        450
    );
}

async fn tokens_expire_and_record_their_last_use(db: TestDb) {
    let p = project(&db, "p").await;
    let expiring = db
        .store
        .token_create(TokenCreate {
            project_id: p.id,
            role: Role::Viewer,
            label: "an hour".into(),
            expires_at: Some(db.clock.now() + chrono::Duration::hours(1)),
        })
        .await
        .unwrap();
    assert_eq!(expiring.token.last_used_at, None);
    let first_use = db.clock.now();
    db.store.token_authenticate(&expiring.secret).await.unwrap();
    // Used again within the minute: the recorded time does not move (one write a minute).
    db.clock.advance(Duration::from_secs(30));
    db.store.token_authenticate(&expiring.secret).await.unwrap();
    let listed = db.store.token_list(p.id).await.unwrap();
    assert_eq!(listed[0].last_used_at, Some(first_use));
    db.clock.advance(Duration::from_secs(31));
    db.store.token_authenticate(&expiring.secret).await.unwrap();
    let listed = db.store.token_list(p.id).await.unwrap();
    assert_eq!(listed[0].last_used_at, Some(db.clock.now()));
    assert_eq!(listed[0].expires_at, expiring.token.expires_at);
    // Past its expiry it authenticates nothing.
    db.clock.advance(Duration::from_secs(3600));
    assert!(matches!(
        db.store.token_authenticate(&expiring.secret).await,
        Err(StoreError::NotFound { .. })
    ));
}

/// A sign-in code stands for a live token's secret, is traded once (of many trading it at
/// once through two stores on the same database, exactly one wins), expires by the store's
/// clock, is swept once expired, and a token's oldest codes beyond the cap are dropped. The
/// database holds neither the code nor the secret.
async fn signin_codes_are_traded_once_by_any_store_on_the_database_and_expire(db: TestDb) {
    let p = project(&db, "p").await;
    let token = db
        .store
        .token_create(TokenCreate {
            project_id: p.id,
            role: Role::Viewer,
            label: "signin".into(),
            expires_at: None,
        })
        .await
        .unwrap();
    let other = flyscan_store::connect(&db.url, Arc::new(db.clock.clone()))
        .await
        .unwrap();
    let lifetime = Duration::from_secs(600);
    let issued = db
        .store
        .signin_code_issue(&token.secret, lifetime)
        .await
        .unwrap();
    assert_eq!(
        issued.expires_at,
        db.clock.now() + chrono::Duration::minutes(10)
    );
    assert_eq!(
        other.signin_code_redeem(&issued.code).await.unwrap(),
        token.secret
    );
    let not_found = |r: Result<String>| matches!(r, Err(StoreError::NotFound { .. }));
    assert!(not_found(db.store.signin_code_redeem(&issued.code).await));
    assert!(not_found(db.store.signin_code_redeem("not a code").await));

    // A race over two stores.
    let issued = db
        .store
        .signin_code_issue(&token.secret, lifetime)
        .await
        .unwrap();
    let mut tasks = Vec::new();
    for i in 0..16 {
        let store = if i % 2 == 0 {
            db.store.clone()
        } else {
            other.clone()
        };
        let code = issued.code.clone();
        tasks.push(tokio::spawn(async move {
            store.signin_code_redeem(&code).await
        }));
    }
    let mut won = 0;
    for t in tasks {
        match t.await.unwrap() {
            Ok(secret) => {
                assert_eq!(secret, token.secret);
                won += 1;
            }
            Err(StoreError::NotFound { .. }) => {}
            Err(e) => panic!("{e}"),
        }
    }
    assert_eq!(won, 1, "exactly one trade wins");

    // Expiry and the sweep: one code expired, one live.
    let expiring = db
        .store
        .signin_code_issue(&token.secret, Duration::from_secs(60))
        .await
        .unwrap();
    let live = db
        .store
        .signin_code_issue(&token.secret, lifetime)
        .await
        .unwrap();
    db.clock.advance(Duration::from_secs(61));
    assert_eq!(db.store.signin_code_sweep(100).await.unwrap(), 1);
    assert_eq!(db.store.signin_code_sweep(100).await.unwrap(), 0);
    assert!(not_found(db.store.signin_code_redeem(&expiring.code).await));
    // Expired but not yet swept: not traded, and used up.
    db.clock.advance(Duration::from_secs(600));
    assert!(not_found(db.store.signin_code_redeem(&live.code).await));

    // The cap: the oldest codes of a token go first.
    let mut codes = Vec::new();
    for _ in 0..MAX_SIGNIN_CODES_PER_TOKEN + 3 {
        codes.push(
            db.store
                .signin_code_issue(&token.secret, lifetime)
                .await
                .unwrap()
                .code,
        );
        db.clock.advance(Duration::from_millis(1));
    }
    for (i, code) in codes.iter().enumerate() {
        let traded = db.store.signin_code_redeem(code).await;
        assert_eq!(traded.is_ok(), i >= 3, "code {i}: {traded:?}");
    }

    // Nothing in the database signs anybody in without the code.
    let code = db
        .store
        .signin_code_issue(&token.secret, lifetime)
        .await
        .unwrap()
        .code;
    let dump: Vec<(String, String)> = if db.url.starts_with("sqlite:") {
        let pool = sqlx::SqlitePool::connect(&db.url).await.unwrap();
        sqlx::query_as("SELECT lookup, sealed FROM signin_codes")
            .fetch_all(&pool)
            .await
            .unwrap()
    } else {
        let pool = sqlx::PgPool::connect(&db.url).await.unwrap();
        sqlx::query_as("SELECT lookup, sealed FROM signin_codes")
            .fetch_all(&pool)
            .await
            .unwrap()
    };
    assert_eq!(dump.len(), 1);
    let (lookup, sealed) = &dump[0];
    for stored in [lookup, sealed] {
        assert!(!stored.contains(&code) && !stored.contains(&token.secret));
        assert!(!stored.contains(&hex::encode(&token.secret)));
    }

    // A revoked token gets no code, and its codes trade for nothing.
    db.store.token_revoke(token.token.id, None).await.unwrap();
    assert!(matches!(
        db.store.signin_code_issue(&token.secret, lifetime).await,
        Err(StoreError::NotFound { .. })
    ));
    assert!(not_found(db.store.signin_code_redeem(&code).await));
}

/// Uploads of every project draw on one disk: created at once from two projects, those
/// accepted never reserve more than the free space, and exactly as many are accepted as fit.
async fn disk_reservations_of_different_projects_never_overcommit(db: TestDb) {
    let projects = [project(&db, "disk-a").await, project(&db, "disk-b").await];
    const LENGTH: u64 = 1000;
    const FITS: u64 = 7;
    let budget = UploadBudget {
        project_quota_bytes: None,
        disk_free_bytes: Some(2 * LENGTH * FITS + LENGTH / 2),
        disk_bytes_per_byte: 2,
    };
    let expires_at = db.store.now() + chrono::Duration::hours(1);
    let mut tasks = Vec::new();
    for i in 0..40u64 {
        let store = db.store.clone();
        let project_id = projects[(i % 2) as usize].id;
        tasks.push(tokio::spawn(async move {
            store
                .upload_create_within(
                    UploadCreate {
                        project_id,
                        length: LENGTH,
                        metadata: BTreeMap::new(),
                        object_key: format!("uploads/race-{i}"),
                        multipart_id: None,
                        capture_id: None,
                        file_path: None,
                        expires_at,
                    },
                    budget,
                )
                .await
        }));
    }
    let mut accepted = [0u64; 2];
    for (i, t) in tasks.into_iter().enumerate() {
        match t.await.unwrap() {
            Ok(_) => accepted[i % 2] += 1,
            Err(StoreError::OverLimit {
                kind: LimitKind::DiskSpace,
                ..
            }) => {}
            Err(other) => panic!("{other:?}"),
        }
    }
    let total = accepted[0] + accepted[1];
    assert_eq!(total, FITS, "accepted per project {accepted:?}");
    assert!(2 * LENGTH * total <= budget.disk_free_bytes.unwrap());
}

/// A completed upload of `length` bytes in project `p` (for capture `capture`).
async fn completed_upload(
    db: &TestDb,
    p: &Project,
    key: &str,
    capture: Option<CaptureId>,
) -> Upload {
    let u = db
        .store
        .upload_create(UploadCreate {
            project_id: p.id,
            length: 3,
            metadata: BTreeMap::new(),
            object_key: key.into(),
            multipart_id: None,
            capture_id: capture,
            file_path: None,
            expires_at: db.store.now() + chrono::Duration::hours(24),
        })
        .await
        .unwrap();
    db.store
        .upload_append_progress(UploadAppend {
            id: u.id,
            expected_offset: 0,
            new_offset: 3,
            part: None,
            checksum_state: None,
            expires_at: db.store.now() + chrono::Duration::hours(24),
        })
        .await
        .unwrap();
    db.store
        .upload_complete(UploadComplete {
            id: u.id,
            sha256: "ab".repeat(32),
        })
        .await
        .unwrap()
}

async fn cancel(db: &TestDb, id: JobId) {
    db.store
        .job_cancel(JobCancel {
            job_id: id,
            project_id: None,
            reason: "test".into(),
        })
        .await
        .unwrap();
}

fn conflict<T: std::fmt::Debug>(r: Result<T>) -> bool {
    matches!(r, Err(StoreError::Conflict(_)))
}

async fn captures_and_jobs_are_deleted_with_what_belongs_to_them(db: TestDb) {
    let p = project(&db, "p").await;
    let q = project(&db, "q").await;
    let c = db
        .store
        .capture_create(CaptureCreate {
            project_id: p.id,
            name: "c".into(),
            kind: "aerial".into(),
            archive: None,
        })
        .await
        .unwrap();
    let u = completed_upload(&db, &p, "uploads/c1/data", Some(c.id)).await;
    db.store
        .capture_file_add(CaptureFileAdd {
            capture_id: c.id,
            path: "scan.e57".into(),
            object_key: u.object_key.clone(),
            size: 3,
            sha256: "ab".repeat(32),
        })
        .await
        .unwrap();
    // In use by a job that has not run: refused; another project does not see it.
    let user = db
        .store
        .job_create(JobCreate::new(p.id, "rectify", json!({"captures": [c.id]})))
        .await
        .unwrap()
        .job;
    assert!(conflict(db.store.capture_delete(c.id, Some(p.id)).await));
    assert!(matches!(
        db.store.capture_delete(c.id, Some(q.id)).await,
        Err(StoreError::NotFound { .. })
    ));
    cancel(&db, user.id).await;
    let deleted = db.store.capture_delete(c.id, Some(p.id)).await.unwrap();
    assert_eq!(deleted.object_keys, vec![u.object_key.clone()]);
    assert_eq!(
        deleted.uploads.iter().map(|u| u.id).collect::<Vec<_>>(),
        vec![u.id]
    );
    assert!(matches!(
        db.store.capture_get(c.id, None).await,
        Err(StoreError::NotFound { .. })
    ));
    assert!(matches!(
        db.store.upload_get(u.id, None).await,
        Err(StoreError::NotFound { .. })
    ));
    assert!(matches!(
        db.store.capture_delete(c.id, Some(p.id)).await,
        Err(StoreError::NotFound { .. })
    ));

    // A job: not while queued or running; once finished, with its artifacts.
    let j = queue(&db, &p, "del").await;
    assert!(conflict(db.store.job_delete(j.id, Some(p.id)).await));
    let running = db.store.job_claim(claim("del")).await.unwrap().unwrap();
    assert!(conflict(db.store.job_delete(j.id, Some(p.id)).await));
    db.store
        .artifact_put(ArtifactPut {
            attempt: Attempt::of(&running),
            name: "out.txt".into(),
            size: 3,
            sha256: "ab".repeat(32),
            object_key: format!("jobs/{}/a1/artifacts/out.txt", j.id),
            content_type: "text/plain".into(),
        })
        .await
        .unwrap();
    db.store
        .job_complete(Attempt::of(&running), json!({}))
        .await
        .unwrap();
    // An input of a job not finished yet (an evaluation of it): refused.
    let reader = db
        .store
        .job_create(JobCreate::new(p.id, "evaluate", json!({"job": j.id})))
        .await
        .unwrap()
        .job;
    assert!(conflict(db.store.job_delete(j.id, Some(p.id)).await));
    assert!(matches!(
        db.store.job_delete(j.id, Some(q.id)).await,
        Err(StoreError::NotFound { .. })
    ));
    cancel(&db, reader.id).await;
    assert_eq!(
        db.store.job_delete(j.id, Some(p.id)).await.unwrap(),
        vec![j.id]
    );
    assert!(matches!(
        db.store.job_get(j.id, None).await,
        Err(StoreError::NotFound { .. })
    ));
    assert!(db.store.artifact_list(j.id).await.unwrap().is_empty());

    // A parent goes with its children, and a child not while its parent runs on.
    let parent = queue(&db, &p, "parent").await;
    let kid = child(&db, &p, parent.id, 1).await;
    cancel(&db, kid.id).await;
    assert!(conflict(db.store.job_delete(kid.id, Some(p.id)).await));
    cancel(&db, parent.id).await;
    let mut gone = db.store.job_delete(parent.id, Some(p.id)).await.unwrap();
    gone.sort_by_key(|id| id.0);
    let mut expected = vec![parent.id, kid.id];
    expected.sort_by_key(|id| id.0);
    assert_eq!(gone, expected);
    assert!(matches!(
        db.store.job_get(kid.id, None).await,
        Err(StoreError::NotFound { .. })
    ));
}

async fn retention_sweeps_finished_jobs_and_forgets_unused_uploads(db: TestDb) {
    let p = project(&db, "p").await;
    let hour = chrono::Duration::hours(1);
    // A job that checkpointed a stage and published an artifact.
    let j = queue(&db, &p, "ret").await;
    let running = db.store.job_claim(claim("ret")).await.unwrap().unwrap();
    let a = Attempt::of(&running);
    db.store
        .job_checkpoint_stage(JobCheckpoint {
            attempt: a,
            stage: "s".into(),
            checkpoint_key: format!("jobs/{}/a1/checkpoints/s", j.id),
            duration: Duration::from_millis(5),
        })
        .await
        .unwrap();
    let artifact_key = format!("jobs/{}/a1/artifacts/out.txt", j.id);
    db.store
        .artifact_put(ArtifactPut {
            attempt: a,
            name: "out.txt".into(),
            size: 3,
            sha256: "ab".repeat(32),
            object_key: artifact_key.clone(),
            content_type: "text/plain".into(),
        })
        .await
        .unwrap();
    db.store.job_complete(a, json!({})).await.unwrap();
    // A job still queued is never swept.
    let queued = queue(&db, &p, "other").await;

    // Not yet old enough.
    assert!(
        db.store
            .job_sweep_finished(db.store.now() - hour, 10)
            .await
            .unwrap()
            .is_empty()
    );
    db.clock.advance(Duration::from_secs(2 * 3600));
    let swept = db
        .store
        .job_sweep_finished(db.store.now() - hour, 10)
        .await
        .unwrap();
    assert_eq!(
        swept,
        vec![SweptJob {
            job_id: j.id,
            keep: vec![artifact_key]
        }]
    );
    let after = db.store.job_get(j.id, None).await.unwrap();
    assert!(after.stages.iter().all(|s| s.checkpoint_key.is_none()));
    // Once per job.
    assert!(
        db.store
            .job_sweep_finished(db.store.now() - hour, 10)
            .await
            .unwrap()
            .is_empty()
    );
    assert_eq!(
        db.store
            .job_list_finished_before(db.store.now() - hour, 10)
            .await
            .unwrap(),
        vec![j.id]
    );
    assert!(
        db.store
            .job_list_finished_before(db.store.now() - hour * 3, 10)
            .await
            .unwrap()
            .iter()
            .all(|id| *id != queued.id)
    );

    // A retried job is swept again after it ends again.
    let f = queue(&db, &p, "retry").await;
    let running = db.store.job_claim(claim("retry")).await.unwrap().unwrap();
    let fail = |attempt| JobFail {
        attempt,
        error: JobError {
            code: "x".into(),
            reason: None,
            message: "x".into(),
            retryable: false,
        },
        backoff: Backoff::default(),
    };
    db.store
        .job_fail(fail(Attempt::of(&running)))
        .await
        .unwrap();
    db.clock.advance(Duration::from_secs(2 * 3600));
    let swept = db
        .store
        .job_sweep_finished(db.store.now() - hour, 10)
        .await
        .unwrap();
    assert_eq!(
        swept.iter().map(|s| s.job_id).collect::<Vec<_>>(),
        vec![f.id]
    );
    db.store
        .job_retry(JobRetry {
            job_id: f.id,
            project_id: None,
            extra_attempts: None,
        })
        .await
        .unwrap();
    let again = db.store.job_claim(claim("retry")).await.unwrap().unwrap();
    db.store.job_fail(fail(Attempt::of(&again))).await.unwrap();
    db.clock.advance(Duration::from_secs(2 * 3600));
    let swept = db
        .store
        .job_sweep_finished(db.store.now() - hour, 10)
        .await
        .unwrap();
    assert_eq!(
        swept.iter().map(|s| s.job_id).collect::<Vec<_>>(),
        vec![f.id]
    );

    // Completed uploads: the unused one goes; one a capture's file uses, and an active one,
    // stay.
    let unused = completed_upload(&db, &p, "uploads/unused/data", None).await;
    let used = completed_upload(&db, &p, "uploads/used/data", None).await;
    let c = db
        .store
        .capture_create(CaptureCreate {
            project_id: p.id,
            name: "c".into(),
            kind: "aerial".into(),
            archive: None,
        })
        .await
        .unwrap();
    db.store
        .capture_file_add(CaptureFileAdd {
            capture_id: c.id,
            path: "scan.e57".into(),
            object_key: used.object_key.clone(),
            size: 3,
            sha256: "ab".repeat(32),
        })
        .await
        .unwrap();
    let active = db
        .store
        .upload_create(UploadCreate {
            project_id: p.id,
            length: 10,
            metadata: BTreeMap::new(),
            object_key: "uploads/active/data".into(),
            multipart_id: None,
            capture_id: None,
            file_path: None,
            expires_at: db.store.now() + chrono::Duration::hours(100),
        })
        .await
        .unwrap();
    assert!(
        db.store
            .upload_expire_completed(db.store.now() - hour, 10)
            .await
            .unwrap()
            .is_empty()
    );
    db.clock.advance(Duration::from_secs(2 * 3600));
    let expired = db
        .store
        .upload_expire_completed(db.store.now() - hour, 10)
        .await
        .unwrap();
    assert_eq!(
        expired.iter().map(|u| u.id).collect::<Vec<_>>(),
        vec![unused.id]
    );
    assert!(db.store.upload_get(used.id, None).await.is_ok());
    assert!(db.store.upload_get(active.id, None).await.is_ok());
    assert!(matches!(
        db.store.upload_get(unused.id, None).await,
        Err(StoreError::NotFound { .. })
    ));
}

async fn open_capture(db: &TestDb, p: &Project, name: &str) -> Capture {
    db.store
        .capture_create(CaptureCreate {
            project_id: p.id,
            name: name.into(),
            kind: "aerial".into(),
            archive: None,
        })
        .await
        .unwrap()
}

async fn finished(db: &TestDb, p: &Project, kind: &str) -> Job {
    let j = queue(db, p, kind).await;
    let running = db.store.job_claim(claim(kind)).await.unwrap().unwrap();
    assert_eq!(running.id, j.id);
    db.store
        .job_complete(Attempt::of(&running), json!({}))
        .await
        .unwrap()
}

async fn a_job_uses_what_its_params_reference_not_what_they_mention(db: TestDb) {
    let p = project(&db, "p").await;
    let [used, reference, mentioned] = [
        open_capture(&db, &p, "used").await,
        open_capture(&db, &p, "reference").await,
        open_capture(&db, &p, "mentioned").await,
    ];
    let scored = finished(&db, &p, "scored").await;
    let aligned = finished(&db, &p, "aligned").await;
    let noted = finished(&db, &p, "noted").await;
    // Unfinished jobs: an evaluation naming a job and a reference capture, an alignment of a
    // job and a capture, and a job of its own kind whose params mention ids in free text.
    db.store
        .job_create(JobCreate::new(
            p.id,
            "evaluate",
            json!({"captures": [], "job": scored.id, "reference": reference.id}),
        ))
        .await
        .unwrap();
    db.store
        .job_create(JobCreate::new(
            p.id,
            "align",
            json!({"captures": [used.id], "jobs": [aligned.id]}),
        ))
        .await
        .unwrap();
    db.store
        .job_create(JobCreate::new(
            p.id,
            "noop",
            json!({"note": format!("compare {} with {}", mentioned.id, noted.id),
                   "config": {"captures": [mentioned.id]}}),
        ))
        .await
        .unwrap();
    // What is referenced is in use; what is only mentioned is not.
    for c in [&used, &reference] {
        let r = db.store.capture_delete(c.id, Some(p.id)).await;
        assert!(conflict(r), "capture {} should be in use", c.name);
    }
    for j in [&scored, &aligned] {
        assert!(conflict(db.store.job_delete(j.id, Some(p.id)).await));
    }
    db.store
        .capture_delete(mentioned.id, Some(p.id))
        .await
        .unwrap();
    assert_eq!(
        db.store.job_delete(noted.id, Some(p.id)).await.unwrap(),
        vec![noted.id]
    );
    // An own kind's captures list is a reference too; an idempotent repeat adds nothing.
    let own = open_capture(&db, &p, "own").await;
    let mut create = JobCreate::new(p.id, "noop", json!({"captures": [own.id]}));
    create.idempotency_key = Some("k".into());
    let first = db.store.job_create(create.clone()).await.unwrap().job;
    assert!(!db.store.job_create(create).await.unwrap().created);
    assert!(conflict(db.store.capture_delete(own.id, Some(p.id)).await));
    cancel(&db, first.id).await;
    db.store.capture_delete(own.id, Some(p.id)).await.unwrap();
}

async fn deletes_are_recorded_with_the_forgetting_and_retried_later(db: TestDb) {
    let p = project(&db, "p").await;
    let job = finished(&db, &p, "gone").await;
    assert!(
        db.store
            .object_deletes_pending(10)
            .await
            .unwrap()
            .is_empty()
    );
    db.store.job_delete(job.id, Some(p.id)).await.unwrap();
    let prefix = DeleteTarget::Prefix(format!("jobs/{}/", job.id));
    let pending = db.store.object_deletes_pending(10).await.unwrap();
    assert_eq!(pending.len(), 1);
    assert_eq!(pending[0].target, prefix);
    assert_eq!(
        (pending[0].attempts, pending[0].last_error.clone()),
        (0, None)
    );
    // The deleting process has the grace to delete it itself.
    assert!(db.store.object_deletes_due(10).await.unwrap().is_empty());
    db.clock.advance(DELETE_GRACE);
    let due = db.store.object_deletes_due(10).await.unwrap();
    assert_eq!(
        due.iter().map(|d| &d.target).collect::<Vec<_>>(),
        vec![&prefix]
    );
    // Taken: a concurrent pass does not get it too.
    assert!(db.store.object_deletes_due(10).await.unwrap().is_empty());
    // It fails: recorded, put off by the retry delay, then due again.
    db.store
        .object_delete_failed(&prefix, "refused")
        .await
        .unwrap();
    let pending = db.store.object_deletes_pending(10).await.unwrap();
    assert_eq!(pending[0].attempts, 1);
    assert_eq!(pending[0].last_error.as_deref(), Some("refused"));
    assert!(db.store.object_deletes_due(10).await.unwrap().is_empty());
    db.clock.advance(delete_retry_after(1));
    assert_eq!(db.store.object_deletes_due(10).await.unwrap().len(), 1);
    // A failure of a delete nobody recorded is recorded too.
    let stray = DeleteTarget::Multipart {
        key: "uploads/x/data".into(),
        upload_id: "m1".into(),
    };
    db.store
        .object_delete_failed(&stray, "timeout")
        .await
        .unwrap();
    assert_eq!(db.store.object_deletes_pending(10).await.unwrap().len(), 2);
    db.store
        .object_deletes_done(&[prefix, stray])
        .await
        .unwrap();
    assert!(
        db.store
            .object_deletes_pending(10)
            .await
            .unwrap()
            .is_empty()
    );
}
