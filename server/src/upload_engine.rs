//! The tus upload engine: streams PATCH bodies into the object store's multipart upload in
//! parts of a size fixed by the upload's length (so that the largest upload fits in the
//! object store's part limit), and keeps in the database everything needed to resume after
//! a dropped connection or a server restart: the offset, each part's number and ETag, and the
//! running SHA-256 state.
//!
//! Layout: the file's object is `uploads/<uuid>/data`; bytes received after the last whole
//! part (the "tail", less than one part) are saved as `uploads/<uuid>/tail-<start offset>`
//! when a PATCH ends, and become the head of the next part. The whole-file hasher covers the
//! bytes in finished parts; it is serialised into the upload's `checksum_state` together
//! with the tail's length, so the state always describes exactly the acknowledged offset.
//!
//! One part is written while the next one arrives (receiving and writing overlap, so an
//! upload goes at the speed of the slower of the two), so an upload holds at most about two
//! parts in memory: the one being written and the one filling.
//!
//! With an `Upload-Checksum` header nothing of the PATCH is acknowledged until the body's
//! checksum verifies (tus checksum extension); without one, each finished part is
//! acknowledged at once and a dropped connection keeps what arrived.

use std::time::Duration;

use axum::body::Body;
use bytes::{Bytes, BytesMut};
use flyscan_api::tus::ChecksumAlgorithm;
use flyscan_store::{StoreError, Upload, UploadAppend, UploadComplete, UploadPart, UploadState};
use futures_util::StreamExt;
use sha1::Digest as _;
use sha2::digest::common::hazmat::SerializableState;

use crate::error::ApiError;
use crate::state::AppState;

/// Object key of an upload's data.
pub fn data_key(prefix: &str) -> String {
    format!("{prefix}/data")
}

fn tail_key(prefix: &str, start: u64) -> String {
    format!("{prefix}/tail-{start}")
}

/// The prefix of an upload's objects, from its data key.
pub fn prefix_of(object_key: &str) -> &str {
    flyscan_store::upload_prefix(object_key).unwrap_or(object_key)
}

/// The serialised resume state: format version, tail length, SHA-256 state of the parts.
#[derive(Clone)]
struct ResumeState {
    hasher: sha2::Sha256,
    tail_len: u64,
}

const STATE_VERSION: u8 = 1;

impl ResumeState {
    fn fresh() -> Self {
        ResumeState {
            hasher: sha2::Sha256::new(),
            tail_len: 0,
        }
    }

    fn encode(hasher: &sha2::Sha256, tail_len: u64) -> Vec<u8> {
        let serialized = hasher.serialize();
        let mut out = Vec::with_capacity(9 + serialized.len());
        out.push(STATE_VERSION);
        out.extend_from_slice(&tail_len.to_le_bytes());
        out.extend_from_slice(serialized.as_slice());
        out
    }

    fn decode(upload: &Upload) -> Result<Self, ApiError> {
        let Some(bytes) = &upload.checksum_state else {
            if upload.offset == 0 {
                return Ok(ResumeState::fresh());
            }
            return Err(ApiError::Internal(format!(
                "upload {} has offset {} but no resume state",
                upload.id, upload.offset
            )));
        };
        let corrupt =
            || ApiError::Internal(format!("upload {} has a corrupt resume state", upload.id));
        if bytes.len() < 9 || bytes[0] != STATE_VERSION {
            return Err(corrupt());
        }
        let tail_len = u64::from_le_bytes(bytes[1..9].try_into().map_err(|_| corrupt())?);
        let serialized = bytes[9..].try_into().map_err(|_| corrupt())?;
        let hasher = sha2::Sha256::deserialize(serialized).map_err(|_| corrupt())?;
        Ok(ResumeState { hasher, tail_len })
    }
}

/// The checksum of one PATCH body (tus checksum extension).
enum ChunkHasher {
    Sha1(sha1::Sha1),
    Sha256(sha2::Sha256),
}

impl ChunkHasher {
    fn new(algorithm: ChecksumAlgorithm) -> Self {
        match algorithm {
            ChecksumAlgorithm::Sha1 => ChunkHasher::Sha1(sha1::Sha1::new()),
            ChecksumAlgorithm::Sha256 => ChunkHasher::Sha256(sha2::Sha256::new()),
        }
    }
    fn update(&mut self, bytes: &[u8]) {
        match self {
            ChunkHasher::Sha1(h) => h.update(bytes),
            ChunkHasher::Sha256(h) => h.update(bytes),
        }
    }
    fn finalize(self) -> Vec<u8> {
        match self {
            ChunkHasher::Sha1(h) => h.finalize().to_vec(),
            ChunkHasher::Sha256(h) => h.finalize().to_vec(),
        }
    }
}

/// A part written to the object store but maybe not yet acknowledged in the database.
struct PendingPart {
    part: UploadPart,
    /// Whole-file hasher state after this part.
    state: Vec<u8>,
    /// Offset at the end of this part.
    offset: u64,
}

/// A part being written by a task of its own while the body goes on.
struct InFlight {
    task: tokio::task::JoinHandle<Result<String, StoreError>>,
    number: u32,
    size: u64,
    /// Whole-file hasher state after this part.
    state: Vec<u8>,
    /// Offset at the end of this part.
    offset: u64,
}

impl InFlight {
    /// Starts writing part `number`, which lies at `offset` of the object.
    fn start(
        state: &AppState,
        key: &str,
        multipart_id: &str,
        number: u32,
        offset: u64,
        bytes: Bytes,
        hasher_state: Vec<u8>,
    ) -> InFlight {
        let blobs = state.blobs.clone();
        let (key, id) = (key.to_owned(), multipart_id.to_owned());
        let size = bytes.len() as u64;
        let task = tokio::spawn(async move {
            blobs
                .multipart_put_part(&key, &id, number, offset, bytes)
                .await
        });
        InFlight {
            task,
            number,
            size,
            state: hasher_state,
            offset: offset + size,
        }
    }

    /// Waits for the write; the part to acknowledge.
    async fn finish(mut self) -> Result<PendingPart, ApiError> {
        let joined = (&mut self.task).await;
        self.written(joined)
    }

    /// The part to acknowledge, from its write task's outcome.
    fn written(
        self,
        joined: Result<Result<String, StoreError>, tokio::task::JoinError>,
    ) -> Result<PendingPart, ApiError> {
        let etag = joined
            .map_err(|e| ApiError::Internal(format!("a part's write task failed: {e}")))??;
        Ok(PendingPart {
            part: UploadPart {
                number: self.number,
                etag,
                size: self.size,
            },
            state: self.state,
            offset: self.offset,
        })
    }
}

/// How a PATCH body ended.
enum BodyEnd {
    Complete,
    /// The connection broke or went idle: keep what arrived (without a checksum header).
    Broken(String),
}

/// [`append`] on a task of its own that holds the upload's lock to its end. A client that goes
/// away mid-body can make the server drop the request's future; the bytes that arrived must
/// still be written and recorded, and a HEAD waiting on the lock must learn the offset that
/// includes them, so none of that may run in the request's future.
pub async fn append_detached(
    state: &AppState,
    upload: Upload,
    body: Body,
    checksum: Option<(ChecksumAlgorithm, Vec<u8>)>,
    held: tokio::sync::OwnedMutexGuard<()>,
) -> Result<Upload, ApiError> {
    let state = state.clone();
    tokio::spawn(async move {
        let appended = append(&state, upload, body, checksum).await;
        drop(held);
        appended
    })
    .await
    .map_err(|error| ApiError::Internal(format!("the upload's append task failed: {error}")))?
}

/// Appends a PATCH body at the upload's offset; answers the upload as now stored. The
/// caller has checked the project, the state, the expiry and `Upload-Offset`, and holds the
/// upload's lock; it runs only through [`append_detached`].
async fn append(
    state: &AppState,
    mut upload: Upload,
    body: Body,
    checksum: Option<(ChecksumAlgorithm, Vec<u8>)>,
) -> Result<Upload, ApiError> {
    let resume = ResumeState::decode(&upload)?;
    let parts_bytes: u64 = upload.parts.iter().map(|p| p.size).sum();
    if parts_bytes + resume.tail_len != upload.offset {
        return Err(ApiError::Internal(format!(
            "upload {}: parts ({parts_bytes}) + tail ({}) != offset ({})",
            upload.id, resume.tail_len, upload.offset
        )));
    }
    let multipart_id = upload
        .multipart_id
        .clone()
        .ok_or_else(|| ApiError::Internal(format!("upload {} has no multipart id", upload.id)))?;
    let key = upload.object_key.clone();
    let prefix = prefix_of(&key).to_owned();
    let part_size = crate::config::part_size_for(
        upload.length,
        state.limits.part_size,
        state.blobs.min_part_size(),
        state.limits.max_parts,
    );

    let mut buffer = BytesMut::with_capacity(part_size);
    if resume.tail_len > 0 {
        let tail = state.blobs.get(&tail_key(&prefix, parts_bytes)).await?;
        if tail.len() as u64 != resume.tail_len {
            return Err(ApiError::Internal(format!(
                "upload {}: tail has {} bytes, expected {}",
                upload.id,
                tail.len(),
                resume.tail_len
            )));
        }
        buffer.extend_from_slice(&tail);
    }
    let mut hasher = resume.hasher;
    let mut chunk_hasher = checksum
        .as_ref()
        .map(|(algorithm, _)| ChunkHasher::new(*algorithm));
    let defer = checksum.is_some();
    let start_offset = upload.offset;
    let length = upload.length;
    let mut received: u64 = 0;
    let mut parts_end = parts_bytes;
    let mut next_number = u32::try_from(upload.parts.len() + 1)
        .map_err(|_| ApiError::Internal("too many parts".into()))?;
    let mut pending: Vec<PendingPart> = Vec::new();
    let mut in_flight: Option<InFlight> = None;
    let idle = state.limits.upload_idle_timeout;

    let mut stream = body.into_data_stream();
    let end = loop {
        // While the body's next bytes are awaited, a part in flight whose write ends is
        // acknowledged at once (without a checksum header): a client that stalls or is cut
        // after a whole part has arrived keeps that part.
        let polled = match in_flight.as_mut() {
            Some(flight) if !defer => {
                let next = tokio::select! {
                    joined = &mut flight.task => Err(joined),
                    polled = tokio::time::timeout(idle, stream.next()) => Ok(polled),
                };
                match next {
                    Ok(polled) => polled,
                    Err(joined) => {
                        if let Some(flight) = in_flight.take() {
                            let part = flight.written(joined)?;
                            upload = commit_part(state, upload, part).await?;
                        }
                        continue;
                    }
                }
            }
            _ => tokio::time::timeout(idle, stream.next()).await,
        };
        let next = match polled {
            Err(_) => break BodyEnd::Broken(format!("no bytes for {} s", idle.as_secs())),
            Ok(None) => break BodyEnd::Complete,
            Ok(Some(Err(error))) => break BodyEnd::Broken(error.to_string()),
            Ok(Some(Ok(chunk))) => chunk,
        };
        if start_offset + received + next.len() as u64 > length {
            return Err(ApiError::TooLarge(format!(
                "the body goes past Upload-Length ({length} bytes)"
            )));
        }
        received += next.len() as u64;
        metrics::counter!(crate::metrics::UPLOAD_BYTES).increment(next.len() as u64);
        if let Some(h) = chunk_hasher.as_mut() {
            h.update(&next);
        }
        buffer.extend_from_slice(&next);
        while buffer.len() >= part_size {
            // The final part is written when the upload completes, so a file that is an exact
            // multiple of the part size still has a last part to finish with.
            if parts_end + part_size as u64 == length {
                break;
            }
            let bytes = buffer.split_to(part_size).freeze();
            hasher.update(&bytes);
            let offset = parts_end;
            parts_end += bytes.len() as u64;
            let next = InFlight::start(
                state,
                &key,
                &multipart_id,
                next_number,
                offset,
                bytes,
                ResumeState::encode(&hasher, 0),
            );
            next_number += 1;
            // One part in flight: the one before must be written (and acknowledged) first.
            if let Some(before) = in_flight.replace(next) {
                let part = before.finish().await?;
                upload = acknowledge_or_defer(state, upload, part, defer, &mut pending).await?;
            }
        }
    };
    if let Some(last) = in_flight.take() {
        let part = last.finish().await?;
        upload = acknowledge_or_defer(state, upload, part, defer, &mut pending).await?;
    }

    if let BodyEnd::Broken(reason) = &end {
        tracing::info!(upload = %upload.id, %reason, received, "upload body ended early");
        if defer {
            // An unverifiable chunk: acknowledge none of it.
            return Err(ApiError::bad_request(
                "incomplete_body",
                format!("the body ended early ({reason}); nothing of it was kept"),
            ));
        }
    }
    if let (Some(h), Some((algorithm, expected))) = (chunk_hasher, checksum.as_ref()) {
        let actual = h.finalize();
        if &actual != expected {
            return Err(ApiError::ChecksumMismatch(format!(
                "the body's {} does not match Upload-Checksum; nothing of it was kept",
                algorithm.as_str()
            )));
        }
    }
    if received == 0 {
        return Ok(upload);
    }
    let new_offset = start_offset + received;

    // (A broken body that still brought every byte completes too: without a checksum header
    // there is nothing more to verify per chunk.)
    if new_offset == length {
        // The last part: everything still buffered.
        let last = buffer.freeze();
        let mut final_hasher = hasher.clone();
        final_hasher.update(&last);
        let sha256 = hex::encode(final_hasher.clone().finalize());
        check_expected_sha(&upload, &sha256)?;
        let size = last.len() as u64;
        let etag = state
            .blobs
            .multipart_put_part(&key, &multipart_id, next_number, parts_end, last)
            .await?;
        for part in pending {
            upload = commit_part(state, upload, part).await?;
        }
        let part = PendingPart {
            part: UploadPart {
                number: next_number,
                etag,
                size,
            },
            state: ResumeState::encode(&final_hasher, 0),
            offset: length,
        };
        upload = commit_part(state, upload, part).await?;
        return finalize(state, upload).await;
    }

    for part in pending {
        upload = commit_part(state, upload, part).await?;
    }
    let tail = buffer.freeze();
    if !tail.is_empty() {
        state
            .blobs
            .put(&tail_key(&prefix, parts_end), tail.clone())
            .await?;
    }
    let expected_offset = upload.offset;
    upload = store_append(
        state,
        UploadAppend {
            id: upload.id,
            expected_offset,
            new_offset: parts_end + tail.len() as u64,
            part: None,
            checksum_state: Some(ResumeState::encode(&hasher, tail.len() as u64)),
            expires_at: expiry(state),
        },
    )
    .await?;
    remove_old_tails(state, &prefix, parts_bytes, parts_end).await;
    Ok(upload)
}

/// A written part: acknowledged at once, or (`defer`: the PATCH carries a checksum) kept in
/// `pending` until the body's checksum verifies.
async fn acknowledge_or_defer(
    state: &AppState,
    upload: Upload,
    part: PendingPart,
    defer: bool,
    pending: &mut Vec<PendingPart>,
) -> Result<Upload, ApiError> {
    if defer {
        pending.push(part);
        Ok(upload)
    } else {
        commit_part(state, upload, part).await
    }
}

/// Acknowledges one finished part in the database.
async fn commit_part(
    state: &AppState,
    upload: Upload,
    part: PendingPart,
) -> Result<Upload, ApiError> {
    store_append(
        state,
        UploadAppend {
            id: upload.id,
            expected_offset: upload.offset,
            new_offset: part.offset,
            part: Some(part.part),
            checksum_state: Some(part.state),
            expires_at: expiry(state),
        },
    )
    .await
}

async fn store_append(state: &AppState, params: UploadAppend) -> Result<Upload, ApiError> {
    let expected = params.expected_offset;
    match state.store.upload_append_progress(params).await {
        Ok(upload) => Ok(upload),
        Err(StoreError::Conflict(detail)) => {
            tracing::warn!(%detail, "upload offset moved under us");
            Err(ApiError::conflict(
                "offset_mismatch",
                format!("another request moved the upload's offset from {expected}"),
            ))
        }
        Err(other) => Err(other.into()),
    }
}

/// Deletes the tail a PATCH consumed (best effort: a leftover tail is removed with the
/// upload).
async fn remove_old_tails(state: &AppState, prefix: &str, old_start: u64, new_start: u64) {
    if old_start != new_start
        && let Err(error) = state.blobs.delete(&tail_key(prefix, old_start)).await
    {
        tracing::debug!(%error, "could not delete an old upload tail");
    }
}

fn check_expected_sha(upload: &Upload, actual: &str) -> Result<(), ApiError> {
    match upload.metadata.get(flyscan_api::tus::META_SHA256) {
        Some(expected) if !expected.eq_ignore_ascii_case(actual) => Err(ApiError::Conflict {
            code: "file_checksum_mismatch",
            detail: format!(
                "the file's SHA-256 is {actual}, Upload-Metadata said {expected}; the last chunk was not kept"
            ),
        }),
        _ => Ok(()),
    }
}

/// The expiry an upload gets from activity now.
pub fn expiry(state: &AppState) -> chrono::DateTime<chrono::Utc> {
    let ttl = chrono::Duration::from_std(state.limits.upload_expiry)
        .unwrap_or_else(|_| chrono::Duration::hours(24));
    state.store.now() + ttl
}

/// Completes an upload whose offset reached its length: assembles the parts into the object,
/// checks the whole-file SHA-256 and marks the upload completed. Safe to call again after a
/// crash half-way (the object may already be assembled).
pub async fn finalize(state: &AppState, upload: Upload) -> Result<Upload, ApiError> {
    if upload.state == UploadState::Completed || upload.offset != upload.length {
        return Ok(upload);
    }
    let resume = ResumeState::decode(&upload)?;
    let sha256 = hex::encode(resume.hasher.finalize());
    check_expected_sha(&upload, &sha256)?;
    let key = upload.object_key.clone();
    if upload.length == 0 {
        state.blobs.put(&key, Bytes::new()).await?;
        if let Some(id) = &upload.multipart_id {
            state.blobs.multipart_abort(&key, id).await?;
        }
    } else {
        let id = upload.multipart_id.clone().ok_or_else(|| {
            ApiError::Internal(format!("upload {} has no multipart id", upload.id))
        })?;
        if let Err(error) = state
            .blobs
            .multipart_complete(&key, &id, &upload.parts)
            .await
        {
            // Assembled before a crash? Then the object is there with the full length.
            match state.blobs.head(&key).await? {
                Some(info) if info.size == upload.length => {}
                _ => return Err(error.into()),
            }
        }
    }
    let done = state
        .store
        .upload_complete(UploadComplete {
            id: upload.id,
            sha256,
        })
        .await?;
    metrics::counter!(crate::metrics::UPLOADS_COMPLETED).increment(1);
    Ok(done)
}

/// Deletes a forgotten upload's bytes: the multipart upload, its tails and its object (what
/// fails is recorded and retried by the maintenance).
pub async fn discard(state: &AppState, upload: &Upload) {
    let targets = flyscan_store::purge::upload_targets(upload);
    flyscan_store::purge::purge(state.store.as_ref(), &state.blobs, &targets).await;
}

/// One pass of upload expiry: deletes stale incomplete uploads (records and bytes) and
/// answers how many. Runs in a loop beside the server; tests call it directly.
pub async fn expire_once(state: &AppState, limit: u32) -> Result<usize, ApiError> {
    let stale = state.store.upload_expire_stale(limit).await?;
    for upload in &stale {
        discard(state, upload).await;
    }
    if !stale.is_empty() {
        tracing::info!(count = stale.len(), "expired stale uploads");
    }
    Ok(stale.len())
}

/// Runs [`expire_once`] every `every` until the task is dropped.
pub async fn expire_loop(state: AppState, every: Duration) {
    let mut ticker = tokio::time::interval(every);
    loop {
        ticker.tick().await;
        if let Err(error) = expire_once(&state, 100).await {
            tracing::warn!(%error, "upload expiry pass failed");
        }
    }
}
