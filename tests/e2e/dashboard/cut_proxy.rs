//! A TCP relay between the browser and the service that cuts one upload in the middle of its
//! body: the first `PATCH /v1/uploads/<id>` whose bytes pass `cut_after` loses both its
//! connections (the service sees a body that stops short, the browser the connection drop
//! with no answer). Everything else is relayed byte for byte, keep-alive and event streams
//! included. It records which upload it cut and the `Upload-Offset` of every PATCH it saw,
//! so a test can tell that the upload resumed rather than started over.
//!
//! The service's side is closed first, and the browser's only once the service has kept what
//! arrived (its `HEAD` of the upload shows an offset past zero): a browser retrying at once
//! could otherwise ask for the offset before the service has even begun the broken PATCH (its
//! request still in authentication), learn 0 and start over, which is correct tus but not
//! the resumption under test.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

const PATCH: &[u8] = b"PATCH /v1/uploads/";

/// What the relay saw.
#[derive(Debug, Default, Clone)]
pub struct Seen {
    /// The path of the PATCH it cut (once).
    pub cut: Option<String>,
    /// Each PATCH's path and `Upload-Offset`, in order.
    pub patches: Vec<(String, u64)>,
}

/// A running relay: browse `http://127.0.0.1:{port}`.
pub struct CutProxy {
    pub port: u16,
    pub seen: Arc<Mutex<Seen>>,
}

impl CutProxy {
    pub fn seen(&self) -> Seen {
        self.seen.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

/// Starts a relay to `127.0.0.1:upstream` that cuts the first PATCH `cut_after` bytes in.
pub async fn start(upstream: u16, cut_after: usize) -> CutProxy {
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let port = listener.local_addr().expect("addr").port();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let shared = seen.clone();
    tokio::spawn(async move {
        while let Ok((client, _)) = listener.accept().await {
            let seen = shared.clone();
            tokio::spawn(async move {
                if let Ok(server) = TcpStream::connect(("127.0.0.1", upstream)).await {
                    relay(client, server, seen, cut_after, upstream).await;
                }
            });
        }
    });
    CutProxy { port, seen }
}

/// How long the relay waits for the service to keep the cut PATCH's bytes.
const KEPT_WITHIN: Duration = Duration::from_secs(30);

/// Relays both ways until either side closes or the upload is cut; both sockets close then
/// (at a cut, the service's first).
async fn relay(
    mut client: TcpStream,
    mut server: TcpStream,
    seen: Arc<Mutex<Seen>>,
    after: usize,
    upstream: u16,
) {
    let (mut from_client, mut to_client) = client.split();
    let (mut from_server, mut to_server) = server.split();
    // The cut PATCH's path and Authorization header, when this connection carried it.
    let up = async {
        let mut buf = vec![0u8; 64 << 10];
        // The last bytes of the previous read, so a request line split across reads is found.
        let mut tail: Vec<u8> = Vec::new();
        // Bytes since the start of the PATCH being counted (the first one only).
        let mut counting: Option<usize> = None;
        let mut authorization: Option<String> = None;
        loop {
            let n = match from_client.read(&mut buf).await {
                Ok(0) | Err(_) => return None,
                Ok(n) => n,
            };
            let chunk = &buf[..n];
            let mut hay = std::mem::take(&mut tail);
            let carried = hay.len();
            hay.extend_from_slice(chunk);
            if let Some(patch) = find_patch(&hay) {
                let mut s = seen.lock().unwrap_or_else(|p| p.into_inner());
                s.patches.push((patch.path, patch.offset));
                if s.cut.is_none() && counting.is_none() {
                    counting = Some(hay.len() - patch.start);
                    authorization = patch.authorization;
                }
                // Seen: not searched again in the next read.
                tail.clear();
            } else {
                tail = hay[hay.len().saturating_sub(4096)..].to_vec();
                if let Some(c) = &mut counting {
                    *c += hay.len() - carried;
                }
            }
            if counting.is_some_and(|c| c >= after) {
                let mut s = seen.lock().unwrap_or_else(|p| p.into_inner());
                if s.cut.is_none() {
                    s.cut = s.patches.last().map(|(p, _)| p.clone());
                    return s.cut.clone().map(|path| (path, authorization.take()));
                }
                counting = None;
            }
            if to_server.write_all(chunk).await.is_err() {
                return None;
            }
        }
    };
    let down = tokio::io::copy(&mut from_server, &mut to_client);
    let cut = tokio::select! {
        cut = up => cut,
        _ = down => None,
    };
    if let Some((path, authorization)) = cut {
        drop(server);
        wait_until_kept(upstream, &path, authorization.as_deref()).await;
    }
    drop(client);
}

/// Asks the service for the upload's offset until it is past zero (or [`KEPT_WITHIN`] has
/// passed: the test's own check then tells what went wrong).
async fn wait_until_kept(upstream: u16, path: &str, authorization: Option<&str>) {
    let deadline = Instant::now() + KEPT_WITHIN;
    while Instant::now() < deadline {
        if upload_offset(upstream, path, authorization)
            .await
            .is_some_and(|offset| offset > 0)
        {
            return;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The `Upload-Offset` of a tus `HEAD` of `path`, straight to the service.
async fn upload_offset(upstream: u16, path: &str, authorization: Option<&str>) -> Option<u64> {
    let mut stream = TcpStream::connect(("127.0.0.1", upstream)).await.ok()?;
    let auth = authorization
        .map(|value| format!("Authorization: {value}\r\n"))
        .unwrap_or_default();
    let request = format!(
        "HEAD {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{auth}Tus-Resumable: 1.0.0\r\nConnection: close\r\n\r\n"
    );
    stream.write_all(request.as_bytes()).await.ok()?;
    let mut answer = Vec::new();
    stream.read_to_end(&mut answer).await.ok()?;
    header(&String::from_utf8_lossy(&answer), "upload-offset")?
        .parse()
        .ok()
}

/// A PATCH seen in the relayed bytes.
struct Patch {
    /// Where its request line starts.
    start: usize,
    path: String,
    offset: u64,
    authorization: Option<String>,
}

/// A PATCH's request line and headers in `bytes` (the whole header block must have arrived).
fn find_patch(bytes: &[u8]) -> Option<Patch> {
    let start = bytes.windows(PATCH.len()).position(|w| w == PATCH)?;
    let rest = &bytes[start..];
    let end = rest.windows(4).position(|w| w == b"\r\n\r\n")?;
    let head = String::from_utf8_lossy(&rest[..end]);
    let path = head.split(' ').nth(1)?.to_owned();
    let offset = header(&head, "upload-offset")?.parse().ok()?;
    let authorization = header(&head, "authorization").map(str::to_owned);
    Some(Patch {
        start,
        path,
        offset,
        authorization,
    })
}

/// The value of header `name` (any case) in an HTTP head.
fn header<'a>(head: &'a str, name: &str) -> Option<&'a str> {
    head.lines().skip(1).find_map(|line| {
        let (key, value) = line.split_once(':')?;
        key.trim().eq_ignore_ascii_case(name).then(|| value.trim())
    })
}
