//! Object storage for uploads, checkpoints and artifacts: one `BlobStore` over object_store,
//! either a local folder (single machine) or S3 (scale-out), with the same operations on both,
//! including multipart uploads whose part ids the caller keeps (S3 has no ListParts).
//!
//! A local multipart upload writes each part in place, at its byte offset, into one staging
//! file (`_multipart/<id>/staging`), and completes by truncating it to the parts' total,
//! fsync and a rename onto the object: every byte is written once and never read back, and a
//! crash before the rename leaves the staging file for a resumed upload to finish.

use crate::error::{Result, StoreError};
use crate::types::UploadPart;
use bytes::Bytes;
use futures_util::stream::{BoxStream, Stream, StreamExt, TryStreamExt};
use object_store::WriteMultipart;
use object_store::aws::{AmazonS3, AmazonS3Builder};
use object_store::local::LocalFileSystem;
use object_store::multipart::{MultipartStore, PartId};
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tokio::io::AsyncWriteExt;

/// Smallest part S3 accepts for every part but the last.
pub const S3_MIN_PART_SIZE: u64 = 5 * 1024 * 1024;
/// Chunk size of streaming uploads (each chunk is one multipart part).
const STREAM_CHUNK: usize = 8 * 1024 * 1024;
/// Parts of a streaming upload in flight at once.
const STREAM_CONCURRENCY: usize = 4;
/// Where the local folder keeps the staging files of unfinished multipart uploads.
const LOCAL_PARTS_PREFIX: &str = "_multipart";

/// Where the objects live.
#[derive(Debug, Clone)]
enum Backend {
    Local {
        root: PathBuf,
        /// The folder's object_store, for its key-to-file mapping (the staging files).
        fs: Arc<LocalFileSystem>,
    },
    S3 {
        s3: Arc<AmazonS3>,
        bucket: String,
    },
}

/// S3 settings given explicitly (tests, or when the environment is not the source).
#[derive(Debug, Clone, Default)]
pub struct S3Config {
    pub bucket: String,
    /// Key prefix inside the bucket ("" for none).
    pub prefix: String,
    /// E.g. `http://127.0.0.1:5000` for a local server; None for AWS.
    pub endpoint: Option<String>,
    pub region: String,
    pub access_key_id: Option<String>,
    pub secret_access_key: Option<String>,
}

/// An object's size and ETag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObjectInfo {
    /// The key relative to the store's prefix.
    pub key: String,
    pub size: u64,
    pub etag: Option<String>,
}

/// The object store of the service.
#[derive(Debug, Clone)]
pub struct BlobStore {
    inner: Arc<dyn ObjectStore>,
    backend: Backend,
    /// Prepended to every key (`prefix/key`); empty for none.
    prefix: String,
}

impl BlobStore {
    /// From `FLYSCAN_STORE_URL`'s syntax: `s3://bucket/prefix` (settings from the AWS_*
    /// variables; an `http://` AWS_ENDPOINT implies AWS_ALLOW_HTTP) or a folder path
    /// (optionally `file://`).
    pub fn from_url(url: &str) -> Result<BlobStore> {
        if let Some(rest) = url.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            if bucket.is_empty() {
                return Err(StoreError::Invalid(format!("no bucket in {url:?}")));
            }
            let mut builder = AmazonS3Builder::from_env().with_bucket_name(bucket);
            let endpoint = std::env::var("AWS_ENDPOINT")
                .or_else(|_| std::env::var("AWS_ENDPOINT_URL"))
                .ok();
            if let Some(e) = endpoint {
                if e.starts_with("http://") {
                    builder = builder.with_allow_http(true);
                }
                builder = builder.with_endpoint(e);
            }
            if std::env::var("AWS_REGION").is_err() && std::env::var("AWS_DEFAULT_REGION").is_err()
            {
                builder = builder.with_region("us-east-1");
            }
            Self::from_s3_builder(builder, bucket, prefix)
        } else if url.contains("://") && !url.starts_with("file://") {
            Err(StoreError::Invalid(format!(
                "unsupported object store URL {url:?} (use a folder path or s3://bucket/prefix)"
            )))
        } else {
            Self::local(Path::new(url.strip_prefix("file://").unwrap_or(url)))
        }
    }

    /// A local folder (created if missing).
    pub fn local(root: &Path) -> Result<BlobStore> {
        std::fs::create_dir_all(root)?;
        let root = root.canonicalize()?;
        let fs = Arc::new(LocalFileSystem::new_with_prefix(&root)?.with_automatic_cleanup(true));
        Ok(BlobStore {
            inner: fs.clone(),
            backend: Backend::Local { root, fs },
            prefix: String::new(),
        })
    }

    /// S3 (or an S3-compatible server) with explicit settings.
    pub fn s3(config: &S3Config) -> Result<BlobStore> {
        let mut builder = AmazonS3Builder::new()
            .with_bucket_name(&config.bucket)
            .with_region(&config.region);
        if let Some(e) = &config.endpoint {
            builder = builder
                .with_endpoint(e)
                .with_allow_http(e.starts_with("http://"));
        }
        if let Some(k) = &config.access_key_id {
            builder = builder.with_access_key_id(k);
        }
        if let Some(s) = &config.secret_access_key {
            builder = builder.with_secret_access_key(s);
        }
        Self::from_s3_builder(builder, &config.bucket, &config.prefix)
    }

    fn from_s3_builder(builder: AmazonS3Builder, bucket: &str, prefix: &str) -> Result<BlobStore> {
        let s3 = Arc::new(builder.build()?);
        Ok(BlobStore {
            inner: s3.clone(),
            backend: Backend::S3 {
                s3,
                bucket: bucket.to_string(),
            },
            prefix: prefix.trim_matches('/').to_string(),
        })
    }

    /// The same store with `sub` appended to the prefix (e.g. one folder per test).
    pub fn scoped(&self, sub: &str) -> BlobStore {
        let sub = sub.trim_matches('/');
        let prefix = match (self.prefix.is_empty(), sub.is_empty()) {
            (_, true) => self.prefix.clone(),
            (true, false) => sub.to_string(),
            (false, false) => format!("{}/{sub}", self.prefix),
        };
        BlobStore {
            prefix,
            ..self.clone()
        }
    }

    /// The same store whose deletes fail while `failing` is true (tests of failed deletes;
    /// on S3 a multipart abort still goes through).
    #[cfg(feature = "testkit")]
    pub fn with_failing_deletes(&self, failing: Arc<std::sync::atomic::AtomicBool>) -> BlobStore {
        BlobStore {
            inner: Arc::new(crate::testkit::FailingDeletes::wrap(
                self.inner.clone(),
                failing,
            )),
            ..self.clone()
        }
    }

    /// `local:<folder>` or `s3://bucket/prefix`, for logs.
    pub fn describe(&self) -> String {
        match &self.backend {
            Backend::Local { root, .. } => format!("local:{}", root.join(&self.prefix).display()),
            Backend::S3 { bucket, .. } => format!("s3://{bucket}/{}", self.prefix),
        }
    }

    /// The local folder, when the store is one (lets callers check free space).
    pub fn local_root(&self) -> Option<PathBuf> {
        match &self.backend {
            Backend::Local { root, .. } => Some(root.join(&self.prefix)),
            Backend::S3 { .. } => None,
        }
    }

    /// Smallest size of a multipart part other than the last.
    pub fn min_part_size(&self) -> u64 {
        match self.backend {
            Backend::Local { .. } => 1,
            Backend::S3 { .. } => S3_MIN_PART_SIZE,
        }
    }

    fn path(&self, key: &str) -> Result<ObjectPath> {
        let key = key.trim_matches('/');
        if key.is_empty()
            || key
                .split('/')
                .any(|s| s.is_empty() || s == "." || s == "..")
        {
            return Err(StoreError::Invalid(format!("bad object key {key:?}")));
        }
        let full = if self.prefix.is_empty() {
            key.to_string()
        } else {
            format!("{}/{key}", self.prefix)
        };
        ObjectPath::parse(&full)
            .map_err(|e| StoreError::Invalid(format!("bad object key {key:?}: {e}")))
    }

    fn key_of(&self, path: &ObjectPath) -> String {
        let p = path.as_ref();
        if self.prefix.is_empty() {
            p.to_string()
        } else {
            p.strip_prefix(&format!("{}/", self.prefix))
                .unwrap_or(p)
                .to_string()
        }
    }

    /// Writes a small object in one request.
    pub async fn put(&self, key: &str, bytes: Bytes) -> Result<()> {
        self.inner
            .put(&self.path(key)?, PutPayload::from(bytes))
            .await?;
        Ok(())
    }

    /// Streams an object in (any size, bounded memory: chunks of 8 MiB, 4 in flight).
    /// Returns the bytes written. On an error of the stream the partial object is discarded.
    pub async fn put_stream<S, E>(&self, key: &str, stream: S) -> Result<u64>
    where
        S: Stream<Item = std::result::Result<Bytes, E>> + Send,
        E: Into<StoreError>,
    {
        let upload = self.inner.put_multipart(&self.path(key)?).await?;
        let mut writer = WriteMultipart::new_with_chunk_size(upload, STREAM_CHUNK);
        let mut stream = std::pin::pin!(stream);
        let mut total = 0u64;
        while let Some(chunk) = stream.next().await {
            let chunk = match chunk {
                Ok(c) => c,
                Err(e) => {
                    let _ = writer.abort().await;
                    return Err(e.into());
                }
            };
            if let Err(e) = writer.wait_for_capacity(STREAM_CONCURRENCY).await {
                let _ = writer.abort().await;
                return Err(e.into());
            }
            total += chunk.len() as u64;
            writer.put(chunk);
        }
        writer.finish().await?;
        Ok(total)
    }

    /// Streams a local file in.
    pub async fn put_file(&self, key: &str, file: &Path) -> Result<u64> {
        let f = tokio::fs::File::open(file).await?;
        let stream = tokio_util_like::file_chunks(f);
        self.put_stream(key, stream).await
    }

    /// Reads a whole object (for small ones: checkpoints, JSON).
    pub async fn get(&self, key: &str) -> Result<Bytes> {
        Ok(self.inner.get(&self.path(key)?).await?.bytes().await?)
    }

    /// An object's size and a stream of its bytes.
    pub async fn get_stream(
        &self,
        key: &str,
    ) -> Result<(ObjectInfo, BoxStream<'static, Result<Bytes>>)> {
        let got = self.inner.get(&self.path(key)?).await?;
        let info = ObjectInfo {
            key: key.to_string(),
            size: got.meta.size,
            etag: got.meta.e_tag.clone(),
        };
        Ok((info, got.into_stream().map_err(StoreError::from).boxed()))
    }

    /// Bytes `range` of an object (HTTP Range requests).
    pub async fn get_range(&self, key: &str, range: Range<u64>) -> Result<Bytes> {
        if range.start > range.end {
            return Err(StoreError::Invalid(format!(
                "range {}..{} is reversed",
                range.start, range.end
            )));
        }
        Ok(self.inner.get_range(&self.path(key)?, range).await?)
    }

    /// Streams an object into a local file (created or truncated); returns its size.
    pub async fn get_to_file(&self, key: &str, file: &Path) -> Result<u64> {
        let (_, mut stream) = self.get_stream(key).await?;
        if let Some(parent) = file.parent() {
            tokio::fs::create_dir_all(parent).await?;
        }
        let mut out = tokio::fs::File::create(file).await?;
        let mut total = 0u64;
        while let Some(chunk) = stream.next().await {
            let chunk = chunk?;
            total += chunk.len() as u64;
            out.write_all(&chunk).await?;
        }
        out.flush().await?;
        Ok(total)
    }

    /// Size and ETag, or None if there is no such object.
    pub async fn head(&self, key: &str) -> Result<Option<ObjectInfo>> {
        match self.inner.head(&self.path(key)?).await {
            Ok(meta) => Ok(Some(ObjectInfo {
                key: key.to_string(),
                size: meta.size,
                etag: meta.e_tag,
            })),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(e.into()),
        }
    }

    /// Deletes an object; deleting a missing one is fine (deletes are retried).
    pub async fn delete(&self, key: &str) -> Result<()> {
        match self.inner.delete(&self.path(key)?).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(e.into()),
        }
    }

    /// Objects under `prefix` (a folder-like key prefix), sorted by key.
    pub async fn list(&self, prefix: &str) -> Result<Vec<ObjectInfo>> {
        let path = if prefix.trim_matches('/').is_empty() {
            if self.prefix.is_empty() {
                None
            } else {
                Some(ObjectPath::from(self.prefix.as_str()))
            }
        } else {
            Some(self.path(prefix)?)
        };
        let mut out: Vec<ObjectInfo> = self
            .inner
            .list(path.as_ref())
            .map_ok(|m| ObjectInfo {
                key: self.key_of(&m.location),
                size: m.size,
                etag: m.e_tag,
            })
            .try_collect()
            .await?;
        out.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(out)
    }

    /// Deletes every object under `prefix`; returns how many.
    pub async fn delete_prefix(&self, prefix: &str) -> Result<usize> {
        let objects = self.list(prefix).await?;
        for o in &objects {
            self.delete(&o.key).await?;
        }
        Ok(objects.len())
    }

    // --- multipart: resumable uploads whose parts survive a restart ---------------------------

    /// Starts a multipart upload of `key`; keep the returned id (and each part's ETag) in the
    /// database to resume.
    pub async fn multipart_create(&self, key: &str) -> Result<String> {
        let path = self.path(key)?;
        match &self.backend {
            Backend::S3 { s3, .. } => Ok(s3.create_multipart(&path).await?),
            Backend::Local { .. } => Ok(uuid::Uuid::new_v4().simple().to_string()),
        }
    }

    /// The key of a local multipart upload's staging file.
    fn local_staging_key(id: &str) -> Result<String> {
        if id.is_empty() || !id.chars().all(|c| c.is_ascii_alphanumeric()) {
            return Err(StoreError::Invalid(format!("bad multipart id {id:?}")));
        }
        Ok(format!("{LOCAL_PARTS_PREFIX}/{id}/staging"))
    }

    /// The file behind `key` in the local folder.
    fn local_file(&self, fs: &LocalFileSystem, key: &str) -> Result<PathBuf> {
        Ok(fs.path_to_filesystem(&self.path(key)?)?)
    }

    /// The ETag of a local part: where it lies. Its bytes are not hashed again here: the
    /// caller's whole-file SHA-256 covers them, and completion checks that the parts tile
    /// the file.
    fn local_etag(offset: u64, size: u64) -> String {
        format!("\"local-{offset}-{size}\"")
    }

    /// Uploads part `number` (1-based, contiguous), which holds the object's bytes from
    /// `offset` on (the sizes of the parts before it added up), and returns its ETag. On S3
    /// every part but the last must be at least [`S3_MIN_PART_SIZE`]; the local folder
    /// writes the bytes in place at `offset`. A part put again replaces the first.
    pub async fn multipart_put_part(
        &self,
        key: &str,
        id: &str,
        number: u32,
        offset: u64,
        bytes: Bytes,
    ) -> Result<String> {
        if number == 0 || number > 10_000 {
            return Err(StoreError::Invalid(format!(
                "part number {number} is outside 1..=10000"
            )));
        }
        let path = self.path(key)?;
        match &self.backend {
            Backend::S3 { s3, .. } => {
                let part = s3
                    .put_part(
                        &path,
                        &id.to_string(),
                        number as usize - 1,
                        PutPayload::from(bytes),
                    )
                    .await?;
                Ok(part.content_id)
            }
            Backend::Local { fs, .. } => {
                let staging = self.local_file(fs, &Self::local_staging_key(id)?)?;
                let size = bytes.len() as u64;
                tokio::task::spawn_blocking(move || {
                    write_at(&staging, offset, &bytes, Flush::Durable)
                })
                .await
                .map_err(|e| StoreError::Io(std::io::Error::other(e)))??;
                Ok(Self::local_etag(offset, size))
            }
        }
    }

    /// Whether multipart uploads land in place in one staging file (the local folder): then a
    /// part of any size can be written where its bytes lie as they arrive, one part record
    /// ([`BlobStore::in_place_part`]) may grow across requests, and no bytes have to wait in
    /// a tail for a part's minimum size.
    pub fn stages_in_place(&self) -> bool {
        matches!(self.backend, Backend::Local { .. })
    }

    /// Writes `bytes` at `offset` of an in-place multipart upload's staging file
    /// ([`BlobStore::stages_in_place`]; other stores refuse). With `durable` the file's bytes
    /// are synced before it returns, as an offset to acknowledge needs; without, their
    /// writeback starts at once, so that the disk works while the next bytes arrive and the
    /// sync that follows has little left to wait for.
    pub async fn multipart_write_at(
        &self,
        id: &str,
        offset: u64,
        bytes: Bytes,
        durable: bool,
    ) -> Result<()> {
        let Backend::Local { fs, .. } = &self.backend else {
            return Err(StoreError::Invalid(
                "this store takes whole parts, not writes in place".into(),
            ));
        };
        let staging = self.local_file(fs, &Self::local_staging_key(id)?)?;
        let flush = if durable {
            Flush::Durable
        } else {
            Flush::Started
        };
        tokio::task::spawn_blocking(move || write_at(&staging, offset, &bytes, flush))
            .await
            .map_err(|e| StoreError::Io(std::io::Error::other(e)))??;
        Ok(())
    }

    /// The record of part `number` of an in-place multipart upload, which holds the bytes
    /// `start..end` of its staging file (completion checks that the parts tile the file).
    pub fn in_place_part(number: u32, start: u64, end: u64) -> UploadPart {
        let size = end.saturating_sub(start);
        UploadPart {
            number,
            etag: Self::local_etag(start, size),
            size,
        }
    }

    /// Assembles the parts (numbers 1..=N, in order) into the object.
    pub async fn multipart_complete(
        &self,
        key: &str,
        id: &str,
        parts: &[UploadPart],
    ) -> Result<()> {
        for (i, p) in parts.iter().enumerate() {
            if p.number as usize != i + 1 {
                return Err(StoreError::Invalid(format!(
                    "parts must be numbered 1..={} in order; found {} at position {}",
                    parts.len(),
                    p.number,
                    i + 1
                )));
            }
        }
        let path = self.path(key)?;
        match &self.backend {
            Backend::S3 { s3, .. } => {
                let ids = parts
                    .iter()
                    .map(|p| PartId {
                        content_id: p.etag.clone(),
                    })
                    .collect();
                s3.complete_multipart(&path, &id.to_string(), ids).await?;
                Ok(())
            }
            Backend::Local { fs, .. } => {
                let mut total = 0u64;
                for p in parts {
                    if p.etag != Self::local_etag(total, p.size) {
                        return Err(StoreError::Invalid(format!(
                            "part {} has ETag {} but lies at {total}..{}",
                            p.number,
                            p.etag,
                            total + p.size
                        )));
                    }
                    total += p.size;
                }
                let staging = self.local_file(fs, &Self::local_staging_key(id)?)?;
                let target = fs.path_to_filesystem(&path)?;
                tokio::task::spawn_blocking(move || publish_staging(&staging, total, &target))
                    .await
                    .map_err(|e| StoreError::Io(std::io::Error::other(e)))?
            }
        }
    }

    /// Abandons a multipart upload and its parts.
    pub async fn multipart_abort(&self, key: &str, id: &str) -> Result<()> {
        let path = self.path(key)?;
        match &self.backend {
            Backend::S3 { s3, .. } => match s3.abort_multipart(&path, &id.to_string()).await {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                Err(e) => Err(e.into()),
            },
            Backend::Local { .. } => {
                Self::local_staging_key(id)?;
                self.delete_prefix(&format!("{LOCAL_PARTS_PREFIX}/{id}"))
                    .await?;
                Ok(())
            }
        }
    }
}

/// The folder of an upload's objects, from its data key: the server's upload engine keeps an
/// upload's data (`<prefix>/data`) and its tails (`<prefix>/tail-<offset>`) under one prefix,
/// so that whoever deletes the upload (termination, expiry in any process) deletes them all.
/// None for a key of another layout.
pub fn upload_prefix(object_key: &str) -> Option<&str> {
    object_key
        .strip_suffix("/data")
        .filter(|prefix| !prefix.is_empty())
}

/// What a write into a staging file waits for.
#[derive(Clone, Copy)]
enum Flush {
    /// The file's bytes on the disk (`fdatasync`), so that an offset the caller acknowledges
    /// survives a crash of the machine.
    Durable,
    /// Nothing: the written range's writeback is started and the call returns.
    Started,
}

/// Writes `bytes` at `offset` of the file (created with its folder if missing), then syncs
/// or starts writing back as `flush` says. (The caller keeps the next bytes arriving
/// meanwhile; the sync overlaps with it.)
fn write_at(file: &Path, offset: u64, bytes: &[u8], flush: Flush) -> std::io::Result<()> {
    use std::os::unix::fs::FileExt;
    let open = || {
        std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(false)
            .open(file)
    };
    let f = match open() {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if let Some(parent) = file.parent() {
                std::fs::create_dir_all(parent)?;
            }
            open()?
        }
        other => other?,
    };
    f.write_all_at(bytes, offset)?;
    match flush {
        Flush::Durable => f.sync_data(),
        Flush::Started => {
            start_writeback(&f, offset, bytes.len() as u64);
            Ok(())
        }
    }
}

/// Starts writing back a range of a file without waiting (Linux: `POSIX_FADV_DONTNEED`
/// writes dirty pages back asynchronously; the kernel would otherwise keep them until the
/// next sync, which then has them all to write). Only a hint: nothing is lost if it fails.
fn start_writeback(file: &std::fs::File, offset: u64, len: u64) {
    #[cfg(target_os = "linux")]
    if let Some(len) = std::num::NonZeroU64::new(len) {
        let _ = rustix::fs::fadvise(file, offset, Some(len), rustix::fs::Advice::DontNeed);
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (file, offset, len);
}

/// Makes a staging file of `len` bytes the object at `target`: truncates what lies past
/// `len` (a part cut off by a crash and written again shorter), syncs the bytes, renames
/// it into place and syncs the folder, so that the object appears whole or not at all.
fn publish_staging(staging: &Path, len: u64, target: &Path) -> Result<()> {
    let f = match std::fs::OpenOptions::new().write(true).open(staging) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(StoreError::NotFound {
                what: format!("the staging file of {}", target.display()),
            });
        }
        Err(e) => return Err(e.into()),
    };
    let have = f.metadata()?.len();
    if have < len {
        return Err(StoreError::Invalid(format!(
            "the staging file holds {have} bytes; the parts add up to {len}"
        )));
    }
    if have > len {
        f.set_len(len)?;
    }
    f.sync_all()?;
    drop(f);
    let folder = target
        .parent()
        .ok_or_else(|| StoreError::Invalid(format!("no folder for {}", target.display())))?;
    std::fs::create_dir_all(folder)?;
    std::fs::rename(staging, target)?;
    std::fs::File::open(folder)?.sync_all()?;
    // The upload's own folder is empty now (best effort: a leftover is harmless).
    if let Some(own) = staging.parent() {
        let _ = std::fs::remove_dir(own);
    }
    Ok(())
}

/// Reading a file as a stream of chunks (tokio-util's ReaderStream does this; a dozen lines
/// here save a dependency).
mod tokio_util_like {
    use bytes::{Bytes, BytesMut};
    use futures_util::stream::{self, Stream};
    use tokio::io::AsyncReadExt;

    const CHUNK: usize = 1024 * 1024;

    pub(super) fn file_chunks(
        file: tokio::fs::File,
    ) -> impl Stream<Item = std::io::Result<Bytes>> + Send {
        stream::try_unfold(file, |mut f| async move {
            let mut buf = BytesMut::with_capacity(CHUNK);
            while buf.len() < CHUNK {
                if f.read_buf(&mut buf).await? == 0 {
                    break;
                }
            }
            if buf.is_empty() {
                Ok(None)
            } else {
                Ok(Some((buf.freeze(), f)))
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_with_empty_or_dot_segments_are_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = BlobStore::local(dir.path()).expect("local store");
        for bad in ["", "a//b", "../x", "a/./b", "a/../b"] {
            assert!(
                matches!(store.path(bad), Err(StoreError::Invalid(_))),
                "{bad:?}"
            );
        }
        assert_eq!(
            store.scoped("t1").path("a/b").expect("path").as_ref(),
            "t1/a/b"
        );
    }

    /// An in-place part that grows across writes (the upload engine's one record on the
    /// local folder) completes, and completion makes the staging file itself the object (the
    /// same inode: nothing is read back or copied).
    #[tokio::test]
    async fn a_growing_in_place_part_completes_by_renaming_the_staging_file() {
        use std::os::unix::fs::MetadataExt;
        let dir = tempfile::tempdir().expect("tempdir");
        let store = BlobStore::local(dir.path()).expect("local store");
        assert!(store.stages_in_place());
        let id = store.multipart_create("up/data").await.expect("create");
        let bytes: Vec<u8> = (0..3000u32).map(|i| (i * 7 % 251) as u8).collect();
        // Writes whose writeback only starts, then a durable one, as a PATCH makes them.
        for (start, end, durable) in [(0, 1000, false), (1000, 1001, false), (1001, 3000, true)] {
            store
                .multipart_write_at(
                    &id,
                    start,
                    Bytes::copy_from_slice(&bytes[start as usize..end as usize]),
                    durable,
                )
                .await
                .expect("write in place");
        }
        let Backend::Local { fs, .. } = &store.backend else {
            unreachable!("a local store")
        };
        let staging = store
            .local_file(fs, &BlobStore::local_staging_key(&id).expect("key"))
            .expect("staging path");
        let inode = std::fs::metadata(&staging).expect("staging file").ino();
        // A record that does not tile the file from 0 is refused.
        let gap = [BlobStore::in_place_part(1, 1, 3000)];
        assert!(
            store
                .multipart_complete("up/data", &id, &gap)
                .await
                .is_err()
        );
        let whole = [BlobStore::in_place_part(1, 0, 3000)];
        store
            .multipart_complete("up/data", &id, &whole)
            .await
            .expect("complete");
        let object = dir.path().join("up/data");
        assert_eq!(std::fs::metadata(&object).expect("object").ino(), inode);
        assert_eq!(std::fs::read(&object).expect("read"), bytes);
        assert!(!staging.exists());
    }

    #[test]
    fn urls_pick_the_backend() {
        let dir = tempfile::tempdir().expect("tempdir");
        let local = BlobStore::from_url(&dir.path().display().to_string()).expect("local");
        assert!(local.local_root().is_some());
        assert!(BlobStore::from_url("gs://bucket/x").is_err());
        assert!(BlobStore::from_url("s3:///x").is_err());
    }
}
