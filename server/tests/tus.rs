//! tus 1.0 over HTTP: discovery, chunked upload, resume after a dropped connection and after
//! a server restart, checksum mismatch (460), termination, expiration, version checks.

#![allow(clippy::unwrap_used)]
mod common;

use base64::Engine as _;
use common::{Db, bytes, sha256_hex, spawn, spawn_in, test_limits};
use flyscan_api::client::UploadOptions;
use flyscan_api::tus;
use sha1::Digest as _;

fn http() -> reqwest::Client {
    reqwest::Client::new()
}

async fn create(app: &common::TestApp, length: usize, sha: Option<&str>) -> String {
    let mut meta = vec![("filename", "x.bin")];
    if let Some(sha) = sha {
        meta.push(("sha256", sha));
    }
    let response = http()
        .post(app.url("/v1/uploads"))
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .header("Upload-Length", length.to_string())
        .header("Upload-Metadata", tus::encode_metadata(meta))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 201);
    assert_eq!(response.headers()["tus-resumable"], "1.0.0");
    // An empty file is complete at once and never expires.
    assert_eq!(
        response.headers().contains_key("upload-expires"),
        length > 0
    );
    let location = response.headers()["location"].to_str().unwrap().to_owned();
    app.url(&location)
}

async fn patch(
    app: &common::TestApp,
    url: &str,
    offset: usize,
    body: Vec<u8>,
    checksum: Option<String>,
) -> reqwest::Response {
    let mut request = http()
        .patch(url)
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .header("Content-Type", "application/offset+octet-stream")
        .header("Upload-Offset", offset.to_string());
    if let Some(checksum) = checksum {
        request = request.header("Upload-Checksum", checksum);
    }
    request.body(body).send().await.unwrap()
}

async fn head_offset(app: &common::TestApp, url: &str) -> u64 {
    let response = http()
        .head(url)
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["cache-control"], "no-store");
    response.headers()["upload-offset"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap()
}

async fn stored_object(app: &common::TestApp, url: &str) -> Vec<u8> {
    let id: uuid::Uuid = url.rsplit('/').next().unwrap().parse().unwrap();
    let upload = app
        .state
        .store
        .upload_get(flyscan_store::UploadId(id), None)
        .await
        .unwrap();
    app.state
        .blobs
        .get(&upload.object_key)
        .await
        .unwrap()
        .to_vec()
}

#[tokio::test]
async fn options_advertises_the_protocol() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let response = http()
        .request(reqwest::Method::OPTIONS, app.url("/v1/uploads"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 204);
    let headers = response.headers();
    assert_eq!(headers["tus-version"], "1.0.0");
    let extensions = headers["tus-extension"].to_str().unwrap();
    for ext in ["creation", "checksum", "termination", "expiration"] {
        assert!(
            extensions.split(',').any(|e| e == ext),
            "{ext} missing from {extensions}"
        );
    }
    assert!(
        headers["tus-checksum-algorithm"]
            .to_str()
            .unwrap()
            .contains("sha1")
    );
    assert!(
        headers["tus-max-size"]
            .to_str()
            .unwrap()
            .parse::<u64>()
            .unwrap()
            > 0
    );
    // An upload's URL answers OPTIONS too (tus lets clients ask either).
    let url = create(&app, 10, None).await;
    let response = http()
        .request(reqwest::Method::OPTIONS, &url)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 204);
    assert_eq!(response.headers()["tus-version"], "1.0.0");
}

#[tokio::test]
async fn browsers_on_other_origins_get_cors_answers() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let url = create(&app, 100, None).await;
    let origin = "https://uploader.example";
    // A preflight is answered before authentication, naming what may be sent.
    let preflight = http()
        .request(reqwest::Method::OPTIONS, &url)
        .header("Origin", origin)
        .header("Access-Control-Request-Method", "PATCH")
        .header(
            "Access-Control-Request-Headers",
            "authorization, tus-resumable, upload-offset, content-type, upload-checksum",
        )
        .send()
        .await
        .unwrap();
    assert!(preflight.status().is_success(), "{}", preflight.status());
    let headers = preflight.headers();
    assert_eq!(headers["access-control-allow-origin"], "*");
    let methods = headers["access-control-allow-methods"].to_str().unwrap();
    assert!(
        methods.contains("PATCH") && methods.contains("DELETE"),
        "{methods}"
    );
    let allowed = headers["access-control-allow-headers"].to_str().unwrap();
    for name in [
        "authorization",
        "tus-resumable",
        "upload-offset",
        "upload-checksum",
        "upload-metadata",
    ] {
        assert!(allowed.contains(name), "{name} not in {allowed}");
    }
    // Actual answers (errors too) let the page read the tus headers.
    let response = patch(&app, &url, 0, vec![1; 40], None).await;
    assert_eq!(response.status(), 204);
    let head = http()
        .head(&url)
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .header("Origin", origin)
        .send()
        .await
        .unwrap();
    let exposed = head.headers()["access-control-expose-headers"]
        .to_str()
        .unwrap();
    for name in [
        "upload-offset",
        "upload-length",
        "location",
        "tus-resumable",
        "upload-expires",
    ] {
        assert!(exposed.contains(name), "{name} not in {exposed}");
    }
    let refused = http()
        .post(app.url("/v1/uploads"))
        .header("Origin", origin)
        .header("Tus-Resumable", "1.0.0")
        .header("Upload-Length", "5")
        .send()
        .await
        .unwrap();
    assert_eq!(refused.status(), 401);
    assert_eq!(refused.headers()["access-control-allow-origin"], "*");
}

#[tokio::test]
async fn x_http_method_override_turns_a_post_into_a_patch() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let url = create(&app, 6, None).await;
    let response = http()
        .post(&url)
        .bearer_auth(&app.admin_token)
        .header("X-HTTP-Method-Override", "PATCH")
        .header("Tus-Resumable", "1.0.0")
        .header("Content-Type", "application/offset+octet-stream")
        .header("Upload-Offset", "0")
        .body(b"abcdef".to_vec())
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 204);
    assert_eq!(response.headers()["upload-offset"], "6");
    assert_eq!(stored_object(&app, &url).await, b"abcdef");
}

async fn chunked_upload(db: Db) {
    let Some(app) = spawn(db).await else { return };
    // Chunks that do not line up with the 256 KiB parts (each PATCH ends inside one).
    let data = bytes(1_000_003, 1);
    let url = create(&app, data.len(), Some(&sha256_hex(&data))).await;
    let mut offset = 0;
    for chunk in data.chunks(70_001) {
        let digest = sha1::Sha1::digest(chunk);
        let checksum = format!(
            "sha1 {}",
            base64::engine::general_purpose::STANDARD.encode(digest)
        );
        let response = patch(&app, &url, offset, chunk.to_vec(), Some(checksum)).await;
        assert_eq!(response.status(), 204, "{:?}", response.text().await);
        offset += chunk.len();
        assert_eq!(
            response.headers()["upload-offset"].to_str().unwrap(),
            offset.to_string()
        );
        assert_eq!(head_offset(&app, &url).await, offset as u64);
    }
    assert_eq!(stored_object(&app, &url).await, data);
    let info: flyscan_api::UploadInfo = http()
        .get(&url)
        .bearer_auth(&app.admin_token)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(info.complete);
    assert_eq!(info.sha256.as_deref(), Some(sha256_hex(&data).as_str()));
    // A completed upload takes no more bytes.
    let response = patch(&app, &url, data.len(), vec![1], None).await;
    assert_eq!(response.status(), 409);
}

#[tokio::test]
async fn chunked_upload_sqlite() {
    chunked_upload(Db::Sqlite).await;
}

#[tokio::test]
async fn chunked_upload_postgres() {
    chunked_upload(Db::Postgres).await;
}

/// The upload's record.
async fn upload_of(app: &common::TestApp, url: &str) -> flyscan_store::Upload {
    let id: uuid::Uuid = url.rsplit('/').next().unwrap().parse().unwrap();
    app.state
        .store
        .upload_get(flyscan_store::UploadId(id), None)
        .await
        .unwrap()
}

/// The objects the engine keeps beside an upload's data (tails), by key.
async fn kept_aside(app: &common::TestApp, upload: &flyscan_store::Upload) -> Vec<String> {
    let prefix = flyscan_store::upload_prefix(&upload.object_key).unwrap();
    let data = &upload.object_key;
    app.state
        .blobs
        .list(prefix)
        .await
        .unwrap()
        .into_iter()
        .map(|o| o.key)
        .filter(|key| key != data)
        .collect()
}

/// On the local folder a PATCH's last bytes, however few, are written in place: chunks that
/// end inside a part, each with its checksum (as `flyscan submit` sends them), leave nothing
/// aside, the upload's one part record covers exactly its offset, and the file completes.
#[tokio::test]
async fn patches_ending_inside_a_part_are_written_in_place() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let data = bytes(1_500_007, 11);
    let url = create(&app, data.len(), Some(&sha256_hex(&data))).await;
    let mut offset = 0;
    // 300 001 bytes: a whole 256 KiB part and a bit, then the bit grows into the next part.
    for chunk in data.chunks(300_001) {
        let checksum = format!(
            "sha256 {}",
            base64::engine::general_purpose::STANDARD.encode(sha2::Sha256::digest(chunk))
        );
        let response = patch(&app, &url, offset, chunk.to_vec(), Some(checksum)).await;
        assert_eq!(response.status(), 204, "{:?}", response.text().await);
        offset += chunk.len();
        let upload = upload_of(&app, &url).await;
        assert_eq!(upload.offset, offset as u64);
        if offset < data.len() {
            assert_eq!(kept_aside(&app, &upload).await, Vec::<String>::new());
            let covered: Vec<(u32, u64)> =
                upload.parts.iter().map(|p| (p.number, p.size)).collect();
            assert_eq!(covered, [(1, offset as u64)], "at {offset}");
        }
    }
    assert_eq!(stored_object(&app, &url).await, data);
}

/// A PATCH cut mid-body (the client's socket closes after `sent` bytes, no checksum): on the
/// local folder every byte that arrived is kept, not only whole parts, and the upload resumed
/// from there completes byte for byte.
#[tokio::test]
async fn a_patch_cut_mid_body_keeps_every_byte_that_arrived() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let app = spawn(Db::Sqlite).await.unwrap();
    let data = bytes(1_000_000, 12);
    let url = create(&app, data.len(), Some(&sha256_hex(&data))).await;
    let sent = 700_001;
    let (host, path) = url
        .strip_prefix("http://")
        .unwrap()
        .split_once('/')
        .unwrap();
    let mut socket = tokio::net::TcpStream::connect(host).await.unwrap();
    let head = format!(
        "PATCH /{path} HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {}\r\n\
         Tus-Resumable: 1.0.0\r\nContent-Type: application/offset+octet-stream\r\n\
         Upload-Offset: 0\r\nContent-Length: {}\r\n\r\n",
        app.admin_token,
        data.len()
    );
    socket.write_all(head.as_bytes()).await.unwrap();
    socket.write_all(&data[..sent]).await.unwrap();
    socket.shutdown().await.unwrap();
    // Whatever the server answers a cut body, it has kept the bytes when it answers.
    let mut answer = Vec::new();
    let _ = socket.read_to_end(&mut answer).await;
    assert_eq!(head_offset(&app, &url).await, sent as u64);
    let upload = upload_of(&app, &url).await;
    assert_eq!(kept_aside(&app, &upload).await, Vec::<String>::new());
    let response = patch(&app, &url, sent, data[sent..].to_vec(), None).await;
    assert_eq!(response.status(), 204);
    assert_eq!(stored_object(&app, &url).await, data);
}

#[tokio::test]
async fn typed_client_uploads_a_file_in_chunks() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let data = bytes(700_000, 2);
    let path = app.dir.path().join("scan.e57");
    std::fs::write(&path, &data).unwrap();
    let options = UploadOptions {
        chunk_size: 100_000,
        ..UploadOptions::default()
    };
    let seen = std::sync::Mutex::new(Vec::new());
    let info = app
        .admin()
        .upload_file(&path, &options, &|sent, _| seen.lock().unwrap().push(sent))
        .await
        .unwrap();
    assert!(info.complete);
    assert_eq!(info.filename.as_deref(), Some("scan.e57"));
    assert_eq!(seen.lock().unwrap().last(), Some(&700_000));
}

#[tokio::test]
async fn dropped_connection_keeps_what_arrived_and_resumes() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let data = bytes(900_000, 3);
    let url = create(&app, data.len(), Some(&sha256_hex(&data))).await;
    // Send 600 000 bytes, then break the body stream (a dropped connection).
    let pieces: Vec<Result<bytes::Bytes, std::io::Error>> = data[..600_000]
        .chunks(50_000)
        .map(|c| Ok(bytes::Bytes::copy_from_slice(c)))
        .chain(std::iter::once(Err(std::io::Error::other("cable pulled"))))
        .collect();
    let stream = futures_util::stream::iter(pieces);
    let result = http()
        .patch(&url)
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .header("Content-Type", "application/offset+octet-stream")
        .header("Upload-Offset", "0")
        .body(reqwest::Body::wrap_stream(stream))
        .send()
        .await;
    assert!(result.is_err(), "the body error should fail the request");
    // The server keeps what it received; it may take a moment to notice the break (seconds on
    // a loaded machine: the PATCH may still be authenticating), so wait until the offset has
    // stopped moving.
    let mut offset = 0;
    let mut stable = 0;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while std::time::Instant::now() < deadline {
        let now = head_offset(&app, &url).await;
        stable = if now == offset && now > 0 {
            stable + 1
        } else {
            0
        };
        offset = now;
        if stable >= 5 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    assert!(offset > 0 && offset <= 600_000, "offset {offset}");
    let response = patch(
        &app,
        &url,
        offset as usize,
        data[offset as usize..].to_vec(),
        None,
    )
    .await;
    assert_eq!(response.status(), 204);
    assert_eq!(stored_object(&app, &url).await, data);
}

/// A PATCH whose client goes away after `sent` bytes of `body` (the body stream breaks).
async fn dropped_patch(app: &common::TestApp, url: &str, offset: usize, sent: &[u8]) {
    let pieces: Vec<Result<bytes::Bytes, std::io::Error>> = sent
        .chunks(50_000)
        .map(|c| Ok(bytes::Bytes::copy_from_slice(c)))
        .chain(std::iter::once(Err(std::io::Error::other("cable pulled"))))
        .collect();
    let result = http()
        .patch(url)
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .header("Content-Type", "application/offset+octet-stream")
        .header("Upload-Offset", offset.to_string())
        .body(reqwest::Body::wrap_stream(futures_util::stream::iter(
            pieces,
        )))
        .send()
        .await;
    assert!(result.is_err(), "the body error should fail the request");
}

/// Resuming at once after a dropped PATCH, as a client does (HEAD, then PATCH from the
/// offset it answered), while the server may still be keeping the dropped PATCH's bytes: the
/// HEAD waits for that PATCH, so the resumed PATCH is never a 409. Four cuts in a row.
async fn resume_right_after_a_drop(db: Db) {
    let Some(app) = spawn(db).await else {
        return;
    };
    let data = bytes(1_200_000, 5);
    let url = create(&app, data.len(), Some(&sha256_hex(&data))).await;
    let mut offset = 0usize;
    for cut in 1..=4 {
        let end = (offset + 200_000).min(data.len());
        dropped_patch(&app, &url, offset, &data[offset..end]).await;
        let now = head_offset(&app, &url).await as usize;
        assert!(now >= offset && now <= end, "cut {cut}: offset {now}");
        let next = (now + 50_000).min(data.len());
        let response = patch(&app, &url, now, data[now..next].to_vec(), None).await;
        assert_eq!(
            response.status(),
            204,
            "cut {cut}: the resumed PATCH at {now}"
        );
        offset = next;
    }
    let response = patch(&app, &url, offset, data[offset..].to_vec(), None).await;
    assert_eq!(response.status(), 204);
    assert_eq!(stored_object(&app, &url).await, data);
}

#[tokio::test]
async fn resume_right_after_a_drop_sqlite() {
    resume_right_after_a_drop(Db::Sqlite).await;
}

#[tokio::test]
async fn resume_right_after_a_drop_postgres() {
    resume_right_after_a_drop(Db::Postgres).await;
}

#[tokio::test]
async fn checksum_mismatch_is_460_and_keeps_nothing() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let data = bytes(600_000, 4);
    let url = create(&app, data.len(), None).await;
    let wrong = format!(
        "sha256 {}",
        base64::engine::general_purpose::STANDARD.encode(sha2::Sha256::digest(b"other bytes"))
    );
    let response = patch(&app, &url, 0, data.clone(), Some(wrong)).await;
    assert_eq!(response.status(), 460);
    assert_eq!(
        response.headers()["content-type"],
        "application/problem+json"
    );
    let problem: flyscan_api::Problem = response.json().await.unwrap();
    assert_eq!(problem.code, "checksum_mismatch");
    assert_eq!(head_offset(&app, &url).await, 0);
    // Unknown algorithm: 400.
    let response = patch(&app, &url, 0, data.clone(), Some("md5 AAAA".into())).await;
    assert_eq!(response.status(), 400);
    // The right checksum then goes through.
    let right = format!(
        "sha256 {}",
        base64::engine::general_purpose::STANDARD.encode(sha2::Sha256::digest(&data))
    );
    let response = patch(&app, &url, 0, data.clone(), Some(right)).await;
    assert_eq!(response.status(), 204);
    assert_eq!(stored_object(&app, &url).await, data);
}

#[tokio::test]
async fn whole_file_sha256_is_verified() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let data = bytes(300_000, 5);
    let url = create(&app, data.len(), Some(&sha256_hex(b"not this file"))).await;
    let response = patch(&app, &url, 0, data, None).await;
    assert_eq!(response.status(), 409);
    let problem: flyscan_api::Problem = response.json().await.unwrap();
    assert_eq!(problem.code, "file_checksum_mismatch");
}

#[tokio::test]
async fn offset_mismatch_and_protocol_errors() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let url = create(&app, 1000, None).await;
    let response = patch(&app, &url, 10, vec![0; 10], None).await;
    assert_eq!(response.status(), 409);
    let problem: flyscan_api::Problem = response.json().await.unwrap();
    assert_eq!(problem.code, "offset_mismatch");
    // Wrong content type.
    let response = http()
        .patch(&url)
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .header("Content-Type", "application/json")
        .header("Upload-Offset", "0")
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 415);
    // No Tus-Resumable: 412 with Tus-Version.
    let response = http()
        .head(&url)
        .bearer_auth(&app.admin_token)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 412);
    assert_eq!(response.headers()["tus-version"], "1.0.0");
    // A body longer than Upload-Length.
    let response = patch(&app, &url, 0, vec![0; 1001], None).await;
    assert_eq!(response.status(), 413);
    // Too large a declared length.
    let response = http()
        .post(app.url("/v1/uploads"))
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .header("Upload-Length", (u64::MAX).to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 413);
}

#[tokio::test]
async fn termination_deletes_the_upload() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let url = create(&app, 500_000, None).await;
    assert_eq!(
        patch(&app, &url, 0, bytes(300_000, 6), None).await.status(),
        204
    );
    let response = http()
        .delete(&url)
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 204);
    let response = http()
        .head(&url)
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 404);
    let objects = app.state.blobs.list("").await.unwrap();
    assert!(objects.is_empty(), "left behind: {objects:?}");
}

#[tokio::test]
async fn stale_uploads_expire() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let url = create(&app, 500_000, None).await;
    assert_eq!(
        patch(&app, &url, 0, bytes(1000, 7), None).await.status(),
        204
    );
    app.clock
        .advance(app.state.limits.upload_expiry + std::time::Duration::from_secs(1));
    let response = patch(&app, &url, 1000, vec![0; 10], None).await;
    assert_eq!(response.status(), 410);
    let removed = flyscan_server::upload_engine::expire_once(&app.state, 10)
        .await
        .unwrap();
    assert_eq!(removed, 1);
    let response = http()
        .head(&url)
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 404);
    assert!(app.state.blobs.list("").await.unwrap().is_empty());
}

#[tokio::test]
async fn an_upload_survives_a_server_restart() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let data = bytes(800_000, 8);
    let url = create(&app, data.len(), Some(&sha256_hex(&data))).await;
    assert_eq!(
        patch(&app, &url, 0, data[..333_333].to_vec(), None)
            .await
            .status(),
        204
    );
    app.stop();
    let (db_url, token, project) = (app.db_url.clone(), app.admin_token.clone(), app.project_id);
    let dir = app.dir;
    let limits = test_limits(dir.path());
    let path = url.split_once("/v1/").unwrap().1.to_owned();
    let again = spawn_in(Db::Sqlite, dir, limits, Some((db_url, token, project)))
        .await
        .unwrap();
    let url = again.url(&format!("/v1/{path}"));
    assert_eq!(head_offset(&again, &url).await, 333_333);
    assert_eq!(
        patch(&again, &url, 333_333, data[333_333..].to_vec(), None)
            .await
            .status(),
        204
    );
    assert_eq!(stored_object(&again, &url).await, data);
}

#[tokio::test]
async fn creation_with_upload_and_empty_files() {
    let app = spawn(Db::Sqlite).await.unwrap();
    let data = bytes(10_000, 9);
    let response = http()
        .post(app.url("/v1/uploads"))
        .bearer_auth(&app.admin_token)
        .header("Tus-Resumable", "1.0.0")
        .header("Upload-Length", data.len().to_string())
        .header("Content-Type", "application/offset+octet-stream")
        .body(data.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 201);
    assert_eq!(response.headers()["upload-offset"], "10000");
    let url = app.url(response.headers()["location"].to_str().unwrap());
    assert_eq!(stored_object(&app, &url).await, data);
    let url = create(&app, 0, Some(&sha256_hex(b""))).await;
    assert_eq!(head_offset(&app, &url).await, 0);
    assert!(stored_object(&app, &url).await.is_empty());
}
