//! A TCP relay between the browser and the service that cuts one upload in the middle of its
//! body: the first `PATCH /v1/uploads/<id>` whose bytes pass `cut_after` loses both its
//! connections (the browser sees the connection drop with no answer, the service a body
//! that stops short). Everything else is relayed byte for byte, keep-alive and event streams
//! included. It records which upload it cut and the `Upload-Offset` of every PATCH it saw,
//! so a test can tell that the upload resumed rather than started over.

use std::sync::{Arc, Mutex};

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
                    relay(client, server, seen, cut_after).await;
                }
            });
        }
    });
    CutProxy { port, seen }
}

/// Relays both ways until either side closes or the upload is cut; both sockets close then.
async fn relay(mut client: TcpStream, mut server: TcpStream, seen: Arc<Mutex<Seen>>, after: usize) {
    let (mut from_client, mut to_client) = client.split();
    let (mut from_server, mut to_server) = server.split();
    let up = async {
        let mut buf = vec![0u8; 64 << 10];
        // The last bytes of the previous read, so a request line split across reads is found.
        let mut tail: Vec<u8> = Vec::new();
        // Bytes since the start of the PATCH being counted (the first one only).
        let mut counting: Option<usize> = None;
        loop {
            let n = match from_client.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => n,
            };
            let chunk = &buf[..n];
            let mut hay = std::mem::take(&mut tail);
            let carried = hay.len();
            hay.extend_from_slice(chunk);
            if let Some((start, path, offset)) = find_patch(&hay) {
                let mut s = seen.lock().unwrap_or_else(|p| p.into_inner());
                s.patches.push((path, offset));
                if s.cut.is_none() && counting.is_none() {
                    counting = Some(hay.len() - start);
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
                    return;
                }
                counting = None;
            }
            if to_server.write_all(chunk).await.is_err() {
                return;
            }
        }
    };
    let down = tokio::io::copy(&mut from_server, &mut to_client);
    tokio::select! {
        () = up => {}
        _ = down => {}
    }
}

/// A PATCH's request line and `Upload-Offset` header in `bytes`: where it starts, its path
/// and the offset (the whole header block must have arrived).
fn find_patch(bytes: &[u8]) -> Option<(usize, String, u64)> {
    let start = bytes.windows(PATCH.len()).position(|w| w == PATCH)?;
    let rest = &bytes[start..];
    let end = rest.windows(4).position(|w| w == b"\r\n\r\n")?;
    let head = String::from_utf8_lossy(&rest[..end]);
    let path = head.split(' ').nth(1)?.to_owned();
    let offset = head.lines().find_map(|line| {
        let (name, value) = line.split_once(':')?;
        name.trim()
            .eq_ignore_ascii_case("upload-offset")
            .then(|| value.trim().parse().ok())?
    })?;
    Some((start, path, offset))
}
