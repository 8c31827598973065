//! The tus upload engine: streams PATCH bodies into the object store's multipart upload in
//! parts of a size fixed by the upload's length (so that the largest upload fits in the
//! object store's part limit), and keeps in the database everything needed to resume after
//! a dropped connection or a server restart: the offset, each part's number and ETag, and the
//! running SHA-256 state.
//!
//! Layout: the file's object is `uploads/<uuid>/data`. On the local folder every byte is
//! written in place into the multipart upload's staging file as its part arrives, and the
//! upload's one part record grows with each write: a PATCH's last bytes, however few, are
//! written where they lie, never saved aside and read back. On S3, whose parts have a minimum
//! size, a PATCH's last part takes the body's last bytes when they make at least a part
//! (Content-Length says where the body ends); fewer bytes after the last whole part (the
//! "tail") are saved as `uploads/<uuid>/tail-<start offset>` and become the head of the next
//! part. The whole-file hasher covers the bytes in written parts; it is serialised into the
//! upload's `checksum_state` together with the tail's length, so the state always describes
//! exactly the acknowledged offset.
//!
//! One part is written while the next one arrives (receiving and writing overlap, so an
//! upload goes at the speed of the slower of the two), so an upload holds at most about three
//! parts in memory: the one being written and the one filling, which may take up to a part
//! more at the end of a PATCH.
//!
//! With an `Upload-Checksum` header nothing of the PATCH is acknowledged until the body's
//! checksum verifies (tus checksum extension); without one, each finished part is
//! acknowledged at once and a dropped connection keeps what arrived.

use std::time::Duration;

use axum::body::Body;
use bytes::{Bytes, BytesMut};
use flyscan_api::tus::ChecksumAlgorithm;
use flyscan_store::{
    BlobStore, StoreError, Upload, UploadAppend, UploadComplete, UploadPart, UploadState,
};
use futures_util::StreamExt;
use sha1::Digest as _;
use sha2::digest::common::hazmat::SerializableState;

use crate::error::ApiError;
use crate::state::AppState;

/// The bytes of one write into a local staging file: small enough that the disk starts on a
/// PATCH's bytes while the rest arrive, large enough that its hop to a blocking thread costs
/// nothing next to it.
const IN_PLACE_WRITE: usize = 1 << 20;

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

/// Where a PATCH's bytes go: the multipart upload of the object, and how parts are recorded.
#[derive(Clone)]
struct Layout {
    key: String,
    multipart_id: String,
    /// On a store that stages in place (the local folder), the one part that grows with every
    /// write: its number and where it starts. (Elsewhere each part gets the next number.)
    growing: Option<(u32, u64)>,
}

impl Layout {
    /// Writes part `number`, which lies at `offset` of the object; answers the part's record.
    /// In place, `durable` says whether to sync the file before answering (an offset to
    /// acknowledge) or only to start its writeback; a part put on S3 is always durable.
    async fn write(
        &self,
        state: &AppState,
        number: u32,
        offset: u64,
        bytes: Bytes,
        durable: bool,
    ) -> Result<UploadPart, StoreError> {
        let end = offset + bytes.len() as u64;
        if let Some((number, start)) = self.growing {
            state
                .blobs
                .multipart_write_at(&self.multipart_id, offset, bytes, durable)
                .await?;
            return Ok(BlobStore::in_place_part(number, start, end));
        }
        let size = bytes.len() as u64;
        let etag = state
            .blobs
            .multipart_put_part(&self.key, &self.multipart_id, number, offset, bytes)
            .await?;
        Ok(UploadPart { number, etag, size })
    }
}

/// A part being written by a task of its own while the body goes on.
struct InFlight {
    task: tokio::task::JoinHandle<Result<UploadPart, StoreError>>,
    /// Whether the bytes up to this part's end will be on the disk once it is written (else
    /// its record must not be acknowledged: a later durable write covers it).
    durable: bool,
    /// Whole-file hasher state after this part.
    state: Vec<u8>,
    /// Offset at the end of this part.
    offset: u64,
}

impl InFlight {
    /// Starts writing part `number`, which lies at `offset` of the object.
    fn start(
        state: &AppState,
        layout: &Layout,
        (number, offset, durable): (u32, u64, bool),
        bytes: Bytes,
        hasher_state: Vec<u8>,
    ) -> InFlight {
        let (state, layout) = (state.clone(), layout.clone());
        let end = offset + bytes.len() as u64;
        let task =
            tokio::spawn(async move { layout.write(&state, number, offset, bytes, durable).await });
        InFlight {
            task,
            durable,
            state: hasher_state,
            offset: end,
        }
    }

    /// Waits for the write; the part to acknowledge, if its bytes are durable.
    async fn finish(mut self) -> Result<Option<PendingPart>, ApiError> {
        let joined = (&mut self.task).await;
        self.written(joined)
    }

    /// The part to acknowledge (if its bytes are durable), from its write task's outcome.
    fn written(
        self,
        joined: Result<Result<UploadPart, StoreError>, tokio::task::JoinError>,
    ) -> Result<Option<PendingPart>, ApiError> {
        let part = joined
            .map_err(|e| ApiError::Internal(format!("a part's write task failed: {e}")))??;
        Ok(self.durable.then_some(PendingPart {
            part,
            state: self.state,
            offset: self.offset,
        }))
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
/// includes them, so none of that may run in the request's future. `body_length` is the
/// request's Content-Length, when it has one.
pub async fn append_detached(
    state: &AppState,
    upload: Upload,
    body: Body,
    body_length: Option<u64>,
    checksum: Option<(ChecksumAlgorithm, Vec<u8>)>,
    held: tokio::sync::OwnedMutexGuard<()>,
) -> Result<Upload, ApiError> {
    let state = state.clone();
    tokio::spawn(async move {
        let appended = append(&state, upload, body, body_length, checksum).await;
        drop(held);
        appended
    })
    .await
    .map_err(|error| ApiError::Internal(format!("the upload's append task failed: {error}")))?
}

/// Appends a PATCH body at the upload's offset; answers the upload as now stored. The
/// caller has checked the project, the state, the expiry and `Upload-Offset`, and holds the
/// upload's lock; it runs only through [`append_detached`].
///
/// Durability: an offset is recorded (and so answered) only after the bytes below it are in
/// a written part, which on the local folder means written and `fdatasync`ed (a HEAD after a
/// crash of the machine must not name bytes the disk lost); a part is synced as a whole while
/// the next one arrives, so the sync a PATCH waits for is its last part's only.
async fn append(
    state: &AppState,
    mut upload: Upload,
    body: Body,
    body_length: Option<u64>,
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
    let layout = Layout {
        key: key.clone(),
        multipart_id,
        growing: state
            .blobs
            .stages_in_place()
            .then(|| match upload.parts.last() {
                Some(last) => (last.number, parts_bytes - last.size),
                None => (1, 0),
            }),
    };

    // The bytes a write takes: a part; in place, less, so that the disk starts on a PATCH's
    // bytes soon after they arrive.
    let unit = if layout.growing.is_some() {
        IN_PLACE_WRITE.min(part_size)
    } else {
        part_size
    };
    let mut buffer = BytesMut::with_capacity(unit);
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
    // The end of the last durable write (in place).
    let mut checkpoint = parts_bytes;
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
                        if let Some(flight) = in_flight.take()
                            && let Some(part) = flight.written(joined)?
                        {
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
        while buffer.len() >= unit {
            // What this PATCH will still bring after a cut here: the buffer's bytes past the
            // part and the body's rest (as far as Content-Length and Upload-Length tell).
            let upload_rest = length - start_offset - received;
            let body_rest =
                body_length.map_or(upload_rest, |n| n.saturating_sub(received).min(upload_rest));
            let after_cut = (buffer.len() - unit) as u64 + body_rest;
            // Less than a part would be left: the upload's final part is written when it
            // completes (so a file that is an exact multiple of the part size still has a
            // last part to finish with), and where parts have a minimum size the PATCH's last
            // part takes its last bytes rather than leaving them to a tail.
            if after_cut < unit as u64 && (body_rest == upload_rest || layout.growing.is_none()) {
                break;
            }
            let bytes = buffer.split_to(unit).freeze();
            hasher.update(&bytes);
            let offset = parts_end;
            parts_end += bytes.len() as u64;
            // In place, a write is synced where an offset will be acknowledged: every part's
            // worth of bytes without a checksum header (what a cut keeps), else at the end.
            let durable =
                layout.growing.is_none() || (!defer && parts_end - checkpoint >= part_size as u64);
            if durable {
                checkpoint = parts_end;
                // A sync covers the writes before it only once they are done.
                if layout.growing.is_some()
                    && let Some(before) = in_flight.take()
                {
                    let part = before.finish().await?;
                    upload = acknowledge_or_defer(state, upload, part, defer, &mut pending).await?;
                }
            }
            let next = InFlight::start(
                state,
                &layout,
                (next_number, offset, durable),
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

    // The bytes still buffered: the upload's final part, a last part of this PATCH (in place,
    // or at least a part's size), or else a tail for the next PATCH to start its part with.
    // (A broken body that still brought every byte completes too: without a checksum header
    // there is nothing more to verify per chunk.)
    let rest = buffer.freeze();
    let completes = new_offset == length;
    if completes {
        let mut final_hasher = hasher.clone();
        final_hasher.update(&rest);
        check_expected_sha(&upload, &hex::encode(final_hasher.finalize()))?;
    }
    // In place the PATCH's end is always a durable write, even of no bytes: it syncs the
    // writes before it.
    let tail = if completes || layout.growing.is_some() || rest.len() >= part_size {
        hasher.update(&rest);
        let part = layout
            .write(state, next_number, parts_end, rest, true)
            .await?;
        parts_end = new_offset;
        keep_pending(
            &mut pending,
            PendingPart {
                part,
                state: ResumeState::encode(&hasher, 0),
                offset: new_offset,
            },
        );
        Bytes::new()
    } else {
        rest
    };
    for part in pending {
        upload = commit_part(state, upload, part).await?;
    }
    if completes {
        remove_old_tails(state, &prefix, parts_bytes, parts_end).await;
        return finalize(state, upload).await;
    }
    if !tail.is_empty() {
        state
            .blobs
            .put(&tail_key(&prefix, parts_end), tail.clone())
            .await?;
        let expected_offset = upload.offset;
        upload = store_append(
            state,
            UploadAppend {
                id: upload.id,
                expected_offset,
                new_offset,
                part: None,
                checksum_state: Some(ResumeState::encode(&hasher, tail.len() as u64)),
                expires_at: expiry(state),
            },
        )
        .await?;
    }
    remove_old_tails(state, &prefix, parts_bytes, parts_end).await;
    Ok(upload)
}

/// A written part whose bytes are durable: acknowledged at once, or (`defer`: the PATCH carries a checksum) kept in
/// `pending` until the body's checksum verifies.
async fn acknowledge_or_defer(
    state: &AppState,
    upload: Upload,
    part: Option<PendingPart>,
    defer: bool,
    pending: &mut Vec<PendingPart>,
) -> Result<Upload, ApiError> {
    let Some(part) = part else {
        return Ok(upload);
    };
    if defer {
        keep_pending(pending, part);
        Ok(upload)
    } else {
        commit_part(state, upload, part).await
    }
}

/// Adds a written part to those a PATCH acknowledges at its end; a part that grows (written
/// in place) supersedes its record before.
fn keep_pending(pending: &mut Vec<PendingPart>, part: PendingPart) {
    match pending.last_mut() {
        Some(last) if last.part.number == part.part.number => *last = part,
        _ => pending.push(part),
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
