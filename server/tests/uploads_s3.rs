//! Uploads larger than the fixed-size parts allowed (5 MiB × 10,000 parts = 48.8 GiB): the
//! part size grows with `Upload-Length` so that `Tus-Max-Size` is reachable. Against moto
//! (which enforces S3's 5 MiB minimum for every part but the last), a part limit of 3 makes a
//! 20 MiB upload take parts of at least 7 MiB, the size the same function gives a 64 GiB
//! upload under S3's 10,000, and the upload assembles with the right SHA-256 and no tail left.

#![allow(clippy::unwrap_used)]
mod common;

use common::{Db, sha256_hex, spawn_with, test_limits};
use flyscan_store::testkit::{BlobBackend, test_blob};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_upload_takes_larger_parts_and_assembles_on_s3() {
    let Some(blob) = test_blob(
        BlobBackend::S3,
        "a_large_upload_takes_larger_parts_and_assembles_on_s3",
    ) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let mut limits = test_limits(dir.path());
    limits.part_size = 0;
    limits.max_parts = 3;
    let blobs = blob.blob.clone();
    let app = spawn_with(
        Db::Sqlite,
        dir,
        limits,
        None,
        Some(blobs.clone()),
        std::future::pending(),
    )
    .await
    .unwrap();
    let length = (20 << 20) + 12_345;
    let part = flyscan_server::config::part_size_for(length as u64, 0, blobs.min_part_size(), 3);
    assert_eq!(part, 7 << 20, "the computed part is above S3's minimum");
    let content = common::bytes(length, 7);
    let path = app.dir.path().join("big.bin");
    std::fs::write(&path, &content).unwrap();
    // Chunks that do not line up with parts: 3 MiB and 6 MiB wait in tails (below S3's
    // minimum), and the PATCH that brings 9 MiB sends them as one part rather than a 7 MiB
    // part and a 2 MiB tail.
    let options = flyscan_api::client::UploadOptions {
        chunk_size: 3 << 20,
        ..Default::default()
    };
    let info = app
        .admin()
        .upload_file(&path, &options, &|_, _| {})
        .await
        .unwrap();
    assert!(info.complete, "{info:?}");
    assert_eq!(info.sha256.as_deref(), Some(sha256_hex(&content).as_str()));
    let upload = app
        .state
        .store
        .upload_get(flyscan_store::UploadId(info.id), None)
        .await
        .unwrap();
    let sizes: Vec<u64> = upload.parts.iter().map(|p| p.size).collect();
    assert_eq!(sizes, [9 << 20, 9 << 20, (2 << 20) + 12_345]);
    let prefix = flyscan_store::upload_prefix(&upload.object_key).unwrap();
    let left: Vec<String> = blobs
        .list(prefix)
        .await
        .unwrap()
        .into_iter()
        .map(|o| o.key)
        .collect();
    assert_eq!(
        left,
        std::slice::from_ref(&upload.object_key),
        "only the data is left"
    );
    let stored = blobs.get(&upload.object_key).await.unwrap();
    assert_eq!(stored.len(), length);
    assert_eq!(sha256_hex(&stored), sha256_hex(&content));
}
