//! The BlobStore conformance suite: the same test functions against a local folder and
//! against S3 (a moto server started by scripts/services.sh).
#![allow(clippy::unwrap_used)]

use bytes::Bytes;
use flyscan_store::testkit::{BlobBackend, TestBlob, test_blob};
use flyscan_store::{StoreError, UploadPart};
use futures_util::StreamExt;
use sha2::Digest;

macro_rules! conformance {
    ($($name:ident),* $(,)?) => {
        mod local {
            $(
                #[tokio::test]
                async fn $name() {
                    if let Some(b) = super::test_blob(super::BlobBackend::Local, stringify!($name)) {
                        super::$name(b).await;
                    }
                }
            )*
        }
        mod s3 {
            $(
                #[tokio::test]
                async fn $name() {
                    if let Some(b) = super::test_blob(super::BlobBackend::S3, stringify!($name)) {
                        super::$name(b).await;
                    }
                }
            )*
        }
    };
}

conformance!(
    put_get_head_delete_list,
    ranged_reads,
    streams_in_and_out_through_files,
    multipart_parts_assemble_in_order_and_abort_cleans_up,
    a_part_written_again_replaces_the_first,
    missing_objects_and_bad_keys,
);

/// Deterministic bytes that differ at every offset (so a misplaced range shows).
fn pattern(n: usize, seed: u8) -> Vec<u8> {
    (0..n)
        .map(|i| (i as u32).wrapping_mul(2_654_435_761).to_le_bytes()[1] ^ seed)
        .collect()
}

async fn put_get_head_delete_list(t: TestBlob) {
    let b = &t.blob;
    b.put("a/one.json", Bytes::from_static(b"{\"x\":1}"))
        .await
        .unwrap();
    b.put("a/two.bin", Bytes::from(pattern(1000, 1)))
        .await
        .unwrap();
    b.put("b/three", Bytes::from_static(b"3")).await.unwrap();
    assert_eq!(b.get("a/one.json").await.unwrap().as_ref(), b"{\"x\":1}");
    let head = b.head("a/two.bin").await.unwrap().unwrap();
    assert_eq!(head.size, 1000);
    assert_eq!(b.head("a/none").await.unwrap(), None);
    let keys: Vec<String> = b
        .list("a")
        .await
        .unwrap()
        .into_iter()
        .map(|o| o.key)
        .collect();
    assert_eq!(keys, vec!["a/one.json", "a/two.bin"]);
    assert_eq!(b.list("").await.unwrap().len(), 3);
    // Overwrite replaces.
    b.put("a/one.json", Bytes::from_static(b"2")).await.unwrap();
    assert_eq!(b.get("a/one.json").await.unwrap().as_ref(), b"2");
    b.delete("a/one.json").await.unwrap();
    b.delete("a/one.json").await.unwrap();
    assert_eq!(b.head("a/one.json").await.unwrap(), None);
    assert_eq!(b.delete_prefix("a").await.unwrap(), 1);
    assert_eq!(b.list("").await.unwrap().len(), 1);
}

async fn ranged_reads(t: TestBlob) {
    let b = &t.blob;
    let data = pattern(10_000, 7);
    b.put("r", Bytes::from(data.clone())).await.unwrap();
    assert_eq!(b.get_range("r", 0..10).await.unwrap().as_ref(), &data[..10]);
    assert_eq!(
        b.get_range("r", 5000..7001).await.unwrap().as_ref(),
        &data[5000..7001]
    );
    assert_eq!(
        b.get_range("r", 9990..10_000).await.unwrap().as_ref(),
        &data[9990..]
    );
    assert!(b.get_range("r", 20_000..20_010).await.is_err());
}

async fn streams_in_and_out_through_files(t: TestBlob) {
    let b = &t.blob;
    let dir = tempfile::tempdir().unwrap();
    // 11 MiB + 3 bytes: more than one 8 MiB chunk, so S3 sees a real multipart upload.
    let data = pattern(11 * 1024 * 1024 + 3, 3);
    let src = dir.path().join("in.bin");
    std::fs::write(&src, &data).unwrap();
    assert_eq!(
        b.put_file("big/in.bin", &src).await.unwrap(),
        data.len() as u64
    );
    let dst = dir.path().join("out/out.bin");
    assert_eq!(
        b.get_to_file("big/in.bin", &dst).await.unwrap(),
        data.len() as u64
    );
    assert_eq!(
        sha2::Sha256::digest(std::fs::read(&dst).unwrap()),
        sha2::Sha256::digest(&data)
    );
    let (info, mut stream) = b.get_stream("big/in.bin").await.unwrap();
    assert_eq!(info.size, data.len() as u64);
    let mut n = 0;
    while let Some(chunk) = stream.next().await {
        n += chunk.unwrap().len();
    }
    assert_eq!(n, data.len());

    // A stream that fails part-way leaves no object behind.
    let failing = futures_util::stream::iter(vec![
        Ok(Bytes::from(pattern(1024, 1))),
        Err(std::io::Error::other("client went away")),
    ]);
    assert!(b.put_stream("broken", failing).await.is_err());
    assert_eq!(b.head("broken").await.unwrap(), None);
}

async fn multipart_parts_assemble_in_order_and_abort_cleans_up(t: TestBlob) {
    let b = &t.blob;
    let part = b.min_part_size().max(1024) as usize;
    let p1 = pattern(part, 1);
    let p2 = pattern(part, 2);
    let p3 = pattern(1234, 3);
    let id = b.multipart_create("mp/file").await.unwrap();
    // Parts may arrive in any order (a resumed upload); the ETags are what we keep.
    let e2 = b
        .multipart_put_part("mp/file", &id, 2, part as u64, Bytes::from(p2.clone()))
        .await
        .unwrap();
    let e1 = b
        .multipart_put_part("mp/file", &id, 1, 0, Bytes::from(p1.clone()))
        .await
        .unwrap();
    let e3 = b
        .multipart_put_part("mp/file", &id, 3, 2 * part as u64, Bytes::from(p3.clone()))
        .await
        .unwrap();
    let parts = vec![
        UploadPart {
            number: 1,
            etag: e1,
            size: part as u64,
        },
        UploadPart {
            number: 2,
            etag: e2,
            size: part as u64,
        },
        UploadPart {
            number: 3,
            etag: e3,
            size: 1234,
        },
    ];
    let mut shuffled = parts.clone();
    shuffled.swap(0, 1);
    assert!(matches!(
        b.multipart_complete("mp/file", &id, &shuffled).await,
        Err(StoreError::Invalid(_))
    ));
    b.multipart_complete("mp/file", &id, &parts).await.unwrap();
    let got = b.get("mp/file").await.unwrap();
    let want: Vec<u8> = [p1, p2, p3].concat();
    assert_eq!(got.len(), want.len());
    assert!(got.as_ref() == want.as_slice());
    // No part files are left visible next to the object.
    let keys: Vec<String> = b
        .list("")
        .await
        .unwrap()
        .into_iter()
        .map(|o| o.key)
        .collect();
    assert_eq!(keys, vec!["mp/file"]);

    let id2 = b.multipart_create("mp/aborted").await.unwrap();
    b.multipart_put_part("mp/aborted", &id2, 1, 0, Bytes::from_static(b"x"))
        .await
        .unwrap();
    b.multipart_abort("mp/aborted", &id2).await.unwrap();
    assert_eq!(b.head("mp/aborted").await.unwrap(), None);
    assert_eq!(b.list("").await.unwrap().len(), 1);
    assert!(matches!(
        b.multipart_put_part("mp/x", &id2, 0, 0, Bytes::new()).await,
        Err(StoreError::Invalid(_))
    ));
}

/// A resumed upload writes a part again (its first write was never acknowledged), maybe
/// shorter as the new last part: the object holds the second write only, with nothing of the
/// first past its end.
async fn a_part_written_again_replaces_the_first(t: TestBlob) {
    let b = &t.blob;
    let part = b.min_part_size().max(1024) as usize;
    let p1 = pattern(part, 1);
    let lost = pattern(part, 9);
    let p2 = pattern(700, 2);
    let id = b.multipart_create("again/file").await.unwrap();
    let e1 = b
        .multipart_put_part("again/file", &id, 1, 0, Bytes::from(p1.clone()))
        .await
        .unwrap();
    b.multipart_put_part("again/file", &id, 2, part as u64, Bytes::from(lost))
        .await
        .unwrap();
    let e2 = b
        .multipart_put_part("again/file", &id, 2, part as u64, Bytes::from(p2.clone()))
        .await
        .unwrap();
    let parts = vec![
        UploadPart {
            number: 1,
            etag: e1.clone(),
            size: part as u64,
        },
        UploadPart {
            number: 2,
            etag: e2,
            size: p2.len() as u64,
        },
    ];
    // A part list that does not match what was written is refused, and the upload stays.
    let wrong = vec![UploadPart {
        number: 1,
        etag: "\"not-an-etag\"".into(),
        size: part as u64,
    }];
    assert!(
        b.multipart_complete("again/file", &id, &wrong)
            .await
            .is_err()
    );
    b.multipart_complete("again/file", &id, &parts)
        .await
        .unwrap();
    let got = b.get("again/file").await.unwrap();
    assert_eq!(got.len(), part + p2.len());
    assert!(got.as_ref() == [p1, p2].concat().as_slice());
    let keys: Vec<String> = b
        .list("")
        .await
        .unwrap()
        .into_iter()
        .map(|o| o.key)
        .collect();
    assert_eq!(keys, vec!["again/file"]);
}

async fn missing_objects_and_bad_keys(t: TestBlob) {
    let b = &t.blob;
    match b.get("nope").await {
        Err(e) => assert!(!e.is_retryable(), "{e}"),
        Ok(_) => panic!("a missing object was read"),
    }
    assert!(matches!(
        b.put("../escape", Bytes::new()).await,
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(b.get("a//b").await, Err(StoreError::Invalid(_))));
}
