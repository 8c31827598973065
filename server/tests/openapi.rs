//! The OpenAPI document generated from the code: it parses, documents every route the
//! server has (and every documented route exists), and passes openapi-spec-validator when
//! that is installed (required unless the run opts out: FLYSCAN_TEST_SKIP=openapi-validator).

#![allow(clippy::unwrap_used)]
mod common;

use common::{Db, spawn};

/// Every operation the server serves.
const ROUTES: &[(&str, &str)] = &[
    ("get", "/healthz"),
    ("get", "/readyz"),
    ("get", "/metrics"),
    ("get", "/openapi.json"),
    ("get", "/v1/projects"),
    ("post", "/v1/projects"),
    ("get", "/v1/projects/{id}"),
    ("get", "/v1/me"),
    ("post", "/v1/signin-codes"),
    ("post", "/v1/signin-codes/{code}"),
    ("get", "/v1/tokens"),
    ("post", "/v1/tokens"),
    ("delete", "/v1/tokens/{id}"),
    ("options", "/v1/uploads"),
    ("post", "/v1/uploads"),
    ("options", "/v1/uploads/{id}"),
    ("head", "/v1/uploads/{id}"),
    ("patch", "/v1/uploads/{id}"),
    ("delete", "/v1/uploads/{id}"),
    ("get", "/v1/uploads/{id}"),
    ("get", "/v1/captures"),
    ("post", "/v1/captures"),
    ("get", "/v1/captures/{id}"),
    ("delete", "/v1/captures/{id}"),
    ("get", "/v1/jobs"),
    ("post", "/v1/jobs"),
    ("get", "/v1/jobs/{id}"),
    ("delete", "/v1/jobs/{id}"),
    ("get", "/v1/jobs/{id}/log"),
    ("get", "/v1/jobs/{id}/events"),
    ("post", "/v1/jobs/{id}/cancel"),
    ("post", "/v1/jobs/{id}/retry"),
    ("get", "/v1/jobs/{id}/artifacts"),
    ("get", "/v1/jobs/{id}/artifacts/{name}"),
    ("get", "/v1/events"),
];

const METHODS: [&str; 8] = [
    "get", "put", "post", "delete", "options", "head", "patch", "trace",
];

async fn document(app: &common::TestApp) -> serde_json::Value {
    let response = reqwest::get(app.url("/openapi.json")).await.unwrap();
    assert_eq!(response.status(), 200);
    response.json().await.unwrap()
}

#[tokio::test]
async fn every_route_is_documented_and_every_documented_route_exists() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let doc = document(&app).await;
    assert!(doc["openapi"].as_str().unwrap().starts_with("3.1"));
    let paths = doc["paths"].as_object().expect("paths");
    let mut documented = Vec::new();
    for (path, item) in paths {
        for method in METHODS {
            if let Some(operation) = item.get(method) {
                assert!(
                    operation.get("responses").is_some(),
                    "{method} {path} has no responses"
                );
                assert!(
                    operation.get("tags").is_some(),
                    "{method} {path} has no tag"
                );
                documented.push((method.to_owned(), path.clone()));
            }
        }
    }
    for (method, path) in ROUTES {
        assert!(
            documented.iter().any(|(m, p)| m == method && p == path),
            "{method} {path} is served but not documented"
        );
    }
    assert_eq!(documented.len(), ROUTES.len(), "documented: {documented:?}");
    // Schemas the bodies refer to are there.
    let schemas = doc["components"]["schemas"].as_object().unwrap();
    for name in [
        "Problem",
        "Job",
        "Capture",
        "UploadInfo",
        "Artifact",
        "JobLog",
    ] {
        assert!(schemas.contains_key(name), "schema {name} missing");
    }
    assert!(doc["components"]["securitySchemes"]["bearer"].is_object());

    // Each documented operation is routed (not the router's 404 or a 405).
    let http = reqwest::Client::new();
    for (method, path) in &documented {
        let concrete = path
            .replace("{id}", "00000000-0000-0000-0000-000000000000")
            .replace("{name}", "none");
        let response = http
            .request(method.to_uppercase().parse().unwrap(), app.url(&concrete))
            .bearer_auth(&app.admin_token)
            .header("tus-resumable", "1.0.0")
            .send()
            .await
            .unwrap();
        let status = response.status().as_u16();
        assert_ne!(status, 405, "{method} {path}");
        if status == 404 && method != "head" {
            let problem: flyscan_api::Problem = response.json().await.unwrap();
            assert_ne!(
                problem.detail.as_deref(),
                Some("no such route"),
                "{method} {path}"
            );
        }
    }
}

#[tokio::test]
async fn document_passes_openapi_spec_validator() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let doc = document(&app).await;
    let file = app.dir.path().join("openapi.json");
    std::fs::write(&file, serde_json::to_vec_pretty(&doc).unwrap()).unwrap();
    let script = "import json, sys\n\
from openapi_spec_validator import validate\n\
validate(json.load(open(sys.argv[1])))\n\
print('valid')";
    let output = std::process::Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(&file)
        .output();
    match output {
        Ok(out) if out.status.success() => {
            assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "valid");
        }
        Ok(out) => {
            let stderr = String::from_utf8_lossy(&out.stderr);
            if stderr.contains("No module named") {
                return flyscan_testenv::unavailable(
                    "openapi-validator",
                    "openapi-spec-validator is not installed",
                    "openapi",
                );
            }
            panic!("openapi-spec-validator rejects the document:\n{stderr}");
        }
        Err(error) => flyscan_testenv::unavailable(
            "openapi-validator",
            &format!("python3 not found: {error}"),
            "openapi",
        ),
    }
}
