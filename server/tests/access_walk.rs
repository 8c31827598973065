//! The access walk: every operation of `/openapi.json` is called with no token (401), with
//! another project's token (404 for this project's resources, and nothing of this project in
//! any answer), with a role one step too small (403), and with the smallest role it needs
//! (neither 401 nor 403). The expected access of each operation is the explicit table below;
//! an operation in the document but not in the table (a new route) fails the walk, and so
//! does a table entry the document no longer has. On SQLite and PostgreSQL.

#![allow(clippy::unwrap_used)]
mod common;

use std::time::Duration;

use common::{Db, OPERATOR_SECRET, TestApp, spawn};
use flyscan_api::tus;
use flyscan_store::{ArtifactPut, Attempt, JobClaim, Role, TokenCreate};
use reqwest::Method;
use serde_json::json;

/// Who may call an operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Access {
    /// Anyone, without a token.
    Public,
    /// The operator credential only (`FLYSCAN_OPERATOR_TOKEN`).
    Operator,
    /// A token of the project with at least this role.
    Project(Role),
}

/// What another project's (admin) token gets from an operation on this project's resources.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Other {
    /// Not applicable (public or operator-only operations).
    Na,
    /// This status (404 for a resource of this project; 422 for a body naming one).
    Status(u16),
    /// A success about its own project (lists, creations).
    OwnProject,
}

/// Every operation of the API with its access: edit this table when a route is added.
const TABLE: &[(&str, &str, Access, Other)] = {
    use Access::*;
    use Other::*;
    const V: Access = Project(Role::Viewer);
    const U: Access = Project(Role::Uploader);
    const A: Access = Project(Role::Admin);
    &[
        ("get", "/healthz", Public, Na),
        ("get", "/readyz", Public, Na),
        ("get", "/metrics", Operator, Na),
        ("get", "/openapi.json", Public, Na),
        ("get", "/v1/me", V, OwnProject),
        ("get", "/v1/events", V, OwnProject),
        ("post", "/v1/signin-codes", V, OwnProject),
        ("post", "/v1/signin-codes/{code}", Public, Na),
        ("get", "/v1/projects", V, OwnProject),
        ("post", "/v1/projects", Operator, Na),
        ("get", "/v1/projects/{id}", V, Status(404)),
        ("get", "/v1/tokens", A, OwnProject),
        ("post", "/v1/tokens", A, OwnProject),
        ("delete", "/v1/tokens/{id}", A, Status(404)),
        ("options", "/v1/uploads", Public, Na),
        ("post", "/v1/uploads", U, OwnProject),
        ("options", "/v1/uploads/{id}", Public, Na),
        ("head", "/v1/uploads/{id}", V, Status(404)),
        ("patch", "/v1/uploads/{id}", U, Status(404)),
        ("delete", "/v1/uploads/{id}", U, Status(404)),
        ("get", "/v1/uploads/{id}", V, Status(404)),
        ("get", "/v1/captures", V, OwnProject),
        ("post", "/v1/captures", U, Status(422)),
        ("get", "/v1/captures/{id}", V, Status(404)),
        ("delete", "/v1/captures/{id}", A, Status(404)),
        ("get", "/v1/jobs", V, OwnProject),
        ("post", "/v1/jobs", U, Status(422)),
        ("get", "/v1/jobs/{id}", V, Status(404)),
        ("delete", "/v1/jobs/{id}", A, Status(404)),
        ("get", "/v1/jobs/{id}/log", V, Status(404)),
        ("get", "/v1/jobs/{id}/events", V, Status(404)),
        ("post", "/v1/jobs/{id}/cancel", U, Status(404)),
        ("post", "/v1/jobs/{id}/retry", U, Status(404)),
        ("get", "/v1/jobs/{id}/artifacts", V, Status(404)),
        ("get", "/v1/jobs/{id}/artifacts/{name}", V, Status(404)),
    ]
};

const METHODS: [&str; 8] = [
    "get", "put", "post", "delete", "options", "head", "patch", "trace",
];

/// This project's resources the walk names.
struct Fixture {
    project: String,
    upload_complete: String,
    upload_active: String,
    upload_disposable: String,
    capture: String,
    capture_disposable: String,
    job: String,
    job_disposable: String,
    artifact: String,
    token_disposable: String,
    viewer: String,
    uploader: String,
    other_admin: String,
}

impl Fixture {
    /// Every id of this project (none may appear in another project's answers).
    fn ids(&self) -> Vec<&str> {
        vec![
            &self.project,
            &self.upload_complete,
            &self.upload_active,
            &self.upload_disposable,
            &self.capture,
            &self.capture_disposable,
            &self.job,
            &self.job_disposable,
            &self.token_disposable,
        ]
    }
}

async fn token(app: &TestApp, role: Role) -> (String, String) {
    let created = app
        .state
        .store
        .token_create(TokenCreate {
            project_id: app.project_id,
            role,
            label: "walk".into(),
            expires_at: None,
        })
        .await
        .unwrap();
    (created.token.id.to_string(), created.secret)
}

async fn fixture(app: &TestApp) -> Fixture {
    let admin = app.admin();
    let (complete, capture) = common::static_capture(&admin, "walk").await;
    let active = admin.create_upload(10, None, None).await.unwrap();
    let disposable = admin.create_upload(10, None, None).await.unwrap();
    // A job with an artifact, made as a worker would.
    let job = admin
        .create_job(
            &flyscan_api::JobCreate {
                kind: app.private_kind.clone(),
                captures: vec![],
                params: json!({}),
            },
            None,
        )
        .await
        .unwrap();
    let claimed = app
        .state
        .store
        .job_claim(JobClaim {
            worker_id: "walk".into(),
            kinds: vec![app.private_kind.clone()],
            lease: Duration::from_secs(600),
        })
        .await
        .unwrap()
        .unwrap();
    assert_eq!(claimed.id.0, job.id);
    app.state
        .blobs
        .put("artifacts/walk/out.txt", bytes::Bytes::from_static(b"out"))
        .await
        .unwrap();
    app.state
        .store
        .artifact_put(ArtifactPut {
            attempt: Attempt::of(&claimed),
            name: "out.txt".into(),
            size: 3,
            sha256: common::sha256_hex(b"out"),
            object_key: "artifacts/walk/out.txt".into(),
            content_type: "text/plain".into(),
        })
        .await
        .unwrap();
    // What the deletes delete: a capture of its own upload, and a finished job.
    let (_, capture_disposable) = common::static_capture(&admin, "walk-disposable").await;
    let job_disposable = admin
        .create_job(
            &flyscan_api::JobCreate {
                kind: app.private_kind.clone(),
                captures: vec![],
                params: json!({}),
            },
            None,
        )
        .await
        .unwrap();
    admin.cancel_job(job_disposable.id).await.unwrap();
    let (token_disposable, _) = token(app, Role::Viewer).await;
    let (_, viewer) = token(app, Role::Viewer).await;
    let (_, uploader) = token(app, Role::Uploader).await;
    let (_, other_admin) = common::bootstrap(app.state.store.as_ref()).await;
    Fixture {
        project: app.project_id.to_string(),
        upload_complete: complete.to_string(),
        upload_active: active.to_string(),
        upload_disposable: disposable.to_string(),
        capture: capture.id.to_string(),
        capture_disposable: capture_disposable.id.to_string(),
        job: job.id.to_string(),
        job_disposable: job_disposable.id.to_string(),
        artifact: "out.txt".into(),
        token_disposable,
        viewer,
        uploader,
        other_admin,
    }
}

/// The concrete path of an operation on this project's resources.
fn concrete(method: &str, path: &str, f: &Fixture) -> String {
    let id = if path.starts_with("/v1/projects/") {
        &f.project
    } else if path.starts_with("/v1/tokens/") {
        &f.token_disposable
    } else if path.starts_with("/v1/uploads/") {
        match method {
            "delete" => &f.upload_disposable,
            "patch" | "head" => &f.upload_active,
            _ => &f.upload_complete,
        }
    } else if path.starts_with("/v1/captures/") {
        match method {
            "delete" => &f.capture_disposable,
            _ => &f.capture,
        }
    } else if method == "delete" {
        &f.job_disposable
    } else {
        &f.job
    };
    path.replace("{id}", id).replace("{name}", &f.artifact)
}

/// The request of an operation, with the body and headers it needs to reach its handler.
fn request(
    app: &TestApp,
    method: &str,
    path: &str,
    f: &Fixture,
    token: Option<&str>,
) -> reqwest::RequestBuilder {
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(20))
        .build()
        .unwrap();
    let url = app.url(&concrete(method, path, f));
    let method_value = Method::from_bytes(method.to_ascii_uppercase().as_bytes()).unwrap();
    let mut request = http
        .request(method_value, url)
        .header(tus::TUS_RESUMABLE, tus::VERSION);
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    match (method, path) {
        ("post", "/v1/uploads") => request = request.header(tus::UPLOAD_LENGTH, "10"),
        ("patch", _) => {
            request = request
                .header("content-type", tus::OFFSET_OCTET_STREAM)
                .header(tus::UPLOAD_OFFSET, "0")
                .body("x")
        }
        _ => {}
    }
    match body(method, path, f) {
        Some(body) => request.json(&body),
        None => request,
    }
}

/// The JSON body an operation takes, valid for this project.
fn body(method: &str, path: &str, f: &Fixture) -> Option<serde_json::Value> {
    match (method, path) {
        ("post", "/v1/projects") => {
            Some(json!({"name": format!("walk-{}", uuid::Uuid::new_v4().simple())}))
        }
        ("post", "/v1/tokens") => Some(json!({"role": "viewer", "name": "walk"})),
        ("post", "/v1/captures") => Some(json!({
            "name": "walk-2", "kind": "static",
            "files": [{"path": "scan.ply", "upload_id": f.upload_complete}],
        })),
        ("post", "/v1/jobs") => Some(json!({"kind": "rectify", "captures": [f.capture]})),
        _ => None,
    }
}

/// Sends and answers the status and (for non-streams) the body.
async fn send(request: reqwest::RequestBuilder, path: &str) -> (u16, String) {
    let response = request.send().await.unwrap();
    let status = response.status().as_u16();
    if path.ends_with("/events") && status == 200 {
        return (status, String::new());
    }
    (status, response.text().await.unwrap_or_default())
}

fn smaller(role: Role) -> Option<Role> {
    match role {
        Role::Viewer => None,
        Role::Uploader => Some(Role::Viewer),
        Role::Admin => Some(Role::Uploader),
    }
}

async fn every_operation_is_guarded(db: Db) {
    let Some(app) = spawn(db).await else { return };
    let doc: serde_json::Value = reqwest::get(app.url("/openapi.json"))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let mut operations = Vec::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for method in METHODS {
            if item.get(method).is_some() {
                operations.push((method.to_owned(), path.clone()));
            }
        }
    }
    for (method, path) in &operations {
        assert!(
            TABLE.iter().any(|(m, p, ..)| m == method && p == path),
            "{method} {path} is in /openapi.json but not in the access table: add it with the \
             access it needs"
        );
    }
    for (method, path, ..) in TABLE {
        assert!(
            operations.iter().any(|(m, p)| m == method && p == path),
            "{method} {path} is in the access table but not served"
        );
    }

    let f = fixture(&app).await;
    let token_of = |role: Role| match role {
        Role::Viewer => f.viewer.clone(),
        Role::Uploader => f.uploader.clone(),
        Role::Admin => app.admin_token.clone(),
    };
    let mut checked = 0;
    for &(method, path, access, other) in TABLE {
        let what = format!("{method} {path}");
        let (none, _) = send(request(&app, method, path, &f, None), path).await;
        let (bogus, _) = send(
            request(&app, method, path, &f, Some("fls_not_a_token")),
            path,
        )
        .await;
        match access {
            Access::Public => {
                assert_ne!(none, 401, "{what} is public");
                assert!(none < 500, "{what}: {none}");
            }
            Access::Operator => {
                assert_eq!(none, 401, "{what} without a token");
                assert_eq!(bogus, 401, "{what} with an unknown token");
                for token in [&app.admin_token, &f.other_admin] {
                    let (status, _) =
                        send(request(&app, method, path, &f, Some(token)), path).await;
                    assert!(
                        status == 401 || status == 403,
                        "{what} with a project's admin token: {status}"
                    );
                }
                let (status, _) =
                    send(request(&app, method, path, &f, Some(OPERATOR_SECRET)), path).await;
                assert!(status < 300, "{what} as the operator: {status}");
            }
            Access::Project(role) => {
                assert_eq!(none, 401, "{what} without a token");
                assert_eq!(bogus, 401, "{what} with an unknown token");
                let (status, body) =
                    send(request(&app, method, path, &f, Some(&f.other_admin)), path).await;
                match other {
                    Other::Status(expected) => {
                        assert_eq!(
                            status, expected,
                            "{what} with another project's token: {body}"
                        )
                    }
                    Other::OwnProject => {
                        assert!(
                            status < 300,
                            "{what} with another project's token: {status} {body}"
                        )
                    }
                    Other::Na => unreachable!("{what}"),
                }
                // What the request named itself may be echoed; nothing else of this project.
                let sent = format!(
                    "{} {}",
                    concrete(method, path, &f),
                    self::body(method, path, &f)
                        .map(|b| b.to_string())
                        .unwrap_or_default()
                );
                for id in f.ids().into_iter().filter(|id| !sent.contains(id)) {
                    assert!(
                        !body.contains(id),
                        "{what}: another project's token was shown {id}: {body}"
                    );
                }
                if let Some(small) = smaller(role) {
                    let (status, body) = send(
                        request(&app, method, path, &f, Some(&token_of(small))),
                        path,
                    )
                    .await;
                    assert_eq!(status, 403, "{what} with the {small:?} role: {body}");
                }
                let (status, body) =
                    send(request(&app, method, path, &f, Some(&token_of(role))), path).await;
                assert!(
                    status != 401 && status != 403,
                    "{what} with the {role:?} role it needs: {status} {body}"
                );
            }
        }
        checked += 1;
    }
    assert_eq!(checked, operations.len());
}

#[tokio::test]
async fn every_operation_is_guarded_sqlite() {
    every_operation_is_guarded(Db::Sqlite).await;
}

#[tokio::test]
async fn every_operation_is_guarded_postgres() {
    every_operation_is_guarded(Db::Postgres).await;
}
