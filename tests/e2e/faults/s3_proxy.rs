//! A fault-injecting HTTP proxy in front of the S3 test server (moto): every request is
//! numbered, and one in `every` is spoiled, in turn, in one of four ways — an S3 `500
//! InternalError`, the connection dropped before anything is forwarded, the request forwarded
//! with its body cut in half (the server sees a truncated PUT), and the answer lost after
//! the upstream executed the request (the client cannot know it succeeded). The others are
//! forwarded untouched, one request per connection (`Connection: close` both ways, so that
//! every request of a keep-alive client is counted and may be spoiled). A fault schedule by
//! number rather than by chance: the same run spoils the same requests, and a retry (the
//! next number) goes through.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// How a request is spoiled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// `500 InternalError`, the upstream never sees the request.
    Error500,
    /// The connection is closed once the request has arrived, nothing forwarded.
    DropRequest,
    /// Half the body forwarded, then both connections closed.
    CutBody,
    /// Forwarded whole and executed upstream, but the answer is not passed on.
    LoseAnswer,
    /// Forwarded whole after a pause (1.5 s).
    Slow,
}

const ROTATION: [Fault; 5] = [
    Fault::Error500,
    Fault::DropRequest,
    Fault::CutBody,
    Fault::Slow,
    Fault::LoseAnswer,
];

/// What the proxy did, by kind.
#[derive(Debug, Default)]
pub struct Counts {
    pub requests: AtomicU64,
    pub error500: AtomicU64,
    pub dropped: AtomicU64,
    pub cut: AtomicU64,
    pub lost: AtomicU64,
    pub slow: AtomicU64,
}

impl Counts {
    fn count(&self, fault: Fault) {
        match fault {
            Fault::Error500 => &self.error500,
            Fault::DropRequest => &self.dropped,
            Fault::CutBody => &self.cut,
            Fault::LoseAnswer => &self.lost,
            Fault::Slow => &self.slow,
        }
        .fetch_add(1, Ordering::Relaxed);
    }

    /// One line for messages and the report.
    pub fn summary(&self) -> String {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        format!(
            "{} requests: {} answered 500, {} dropped, {} cut mid-body, {} answers lost, {} slowed",
            g(&self.requests),
            g(&self.error500),
            g(&self.dropped),
            g(&self.cut),
            g(&self.lost),
            g(&self.slow)
        )
    }
}

/// The proxy, serving until dropped.
pub struct FaultProxy {
    pub addr: SocketAddr,
    pub counts: Arc<Counts>,
    task: tokio::task::JoinHandle<()>,
}

impl FaultProxy {
    /// Listens on a loopback port and forwards to `upstream`, spoiling one request in
    /// `every` (which `faults` allows, in rotation).
    pub async fn start(upstream: SocketAddr, every: u64, faults: &[Fault]) -> FaultProxy {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("addr");
        let counts = Arc::new(Counts::default());
        let rotation: Vec<Fault> = ROTATION
            .iter()
            .copied()
            .filter(|f| faults.contains(f))
            .collect();
        let task = {
            let counts = counts.clone();
            tokio::spawn(async move {
                let mut spoiled = 0usize;
                loop {
                    let Ok((client, _)) = listener.accept().await else {
                        continue;
                    };
                    let n = counts.requests.fetch_add(1, Ordering::Relaxed) + 1;
                    let fault = if every > 0 && n % every == every / 2 && !rotation.is_empty() {
                        let f = rotation[spoiled % rotation.len()];
                        spoiled += 1;
                        counts.count(f);
                        Some(f)
                    } else {
                        None
                    };
                    tokio::spawn(async move {
                        let _ = handle(client, upstream, fault).await;
                    });
                }
            })
        };
        FaultProxy { addr, counts, task }
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

impl Drop for FaultProxy {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// One request: read it whole, then spoil or forward it.
async fn handle(
    mut client: TcpStream,
    upstream: SocketAddr,
    fault: Option<Fault>,
) -> std::io::Result<()> {
    let request = read_message(&mut client, true).await?;
    match fault {
        Some(Fault::Error500) => {
            let body = "<?xml version=\"1.0\" encoding=\"UTF-8\"?><Error><Code>InternalError</Code>\
                        <Message>injected by the fault proxy</Message></Error>";
            let answer = format!(
                "HTTP/1.1 500 Internal Server Error\r\nContent-Type: application/xml\r\n\
                 Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            );
            client.write_all(answer.as_bytes()).await?;
            client.shutdown().await
        }
        Some(Fault::DropRequest) => Ok(()),
        Some(Fault::CutBody) => {
            let mut up = TcpStream::connect(upstream).await?;
            let head_len = request.head.len();
            let cut = head_len + (request.raw.len() - head_len) / 2;
            up.write_all(&request.raw[..cut]).await?;
            Ok(())
        }
        Some(Fault::LoseAnswer) => {
            let _ = forward(&request, upstream).await?;
            Ok(())
        }
        Some(Fault::Slow) => {
            tokio::time::sleep(Duration::from_millis(1500)).await;
            let answer = forward(&request, upstream).await?;
            client.write_all(&answer).await?;
            client.shutdown().await
        }
        None => {
            let answer = forward(&request, upstream).await?;
            client.write_all(&answer).await?;
            client.shutdown().await
        }
    }
}

/// Sends a request upstream with `Connection: close` and returns the whole answer, its own
/// connection header replaced by `close` as well.
async fn forward(request: &Message, upstream: SocketAddr) -> std::io::Result<Vec<u8>> {
    let mut up = TcpStream::connect(upstream).await?;
    up.write_all(&close_connection(&request.head)).await?;
    up.write_all(&request.raw[request.head.len()..]).await?;
    let answer = read_message(&mut up, false).await?;
    let mut out = close_connection(&answer.head);
    out.extend_from_slice(&answer.raw[answer.head.len()..]);
    Ok(out)
}

/// An HTTP message as read: its head (through the blank line) and everything (head + body).
struct Message {
    head: Vec<u8>,
    raw: Vec<u8>,
}

/// Reads one HTTP/1.1 message: the head, then a body by Content-Length, chunked framing, or
/// (an answer without either) to the end of the stream.
async fn read_message(stream: &mut TcpStream, is_request: bool) -> std::io::Result<Message> {
    let mut raw = Vec::new();
    let mut buf = vec![0u8; 64 << 10];
    let head_end = loop {
        if let Some(i) = find(&raw, b"\r\n\r\n") {
            break i + 4;
        }
        let n = stream.read(&mut buf).await?;
        if n == 0 {
            return Err(std::io::ErrorKind::UnexpectedEof.into());
        }
        raw.extend_from_slice(&buf[..n]);
    };
    let head = raw[..head_end].to_vec();
    let text = String::from_utf8_lossy(&head).to_ascii_lowercase();
    let header = |name: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(name).map(|v| v.trim().to_owned()))
    };
    let no_body = !is_request
        && (text.starts_with("http/1.1 204")
            || text.starts_with("http/1.1 304")
            || text.starts_with("http/1.1 1"));
    if let Some(len) = header("content-length:").and_then(|v| v.parse::<usize>().ok()) {
        while raw.len() < head_end + len {
            let n = stream.read(&mut buf).await?;
            if n == 0 {
                break;
            }
            raw.extend_from_slice(&buf[..n]);
        }
    } else if header("transfer-encoding:").is_some_and(|v| v.contains("chunked")) {
        while !chunked_complete(&raw[head_end..]) {
            let n = stream.read(&mut buf).await?;
            if n == 0 {
                break;
            }
            raw.extend_from_slice(&buf[..n]);
        }
    } else if !is_request && !no_body {
        // An answer framed by the end of the connection (we asked for close).
        loop {
            let n = stream.read(&mut buf).await?;
            if n == 0 {
                break;
            }
            raw.extend_from_slice(&buf[..n]);
        }
    }
    Ok(Message { head, raw })
}

/// Whether a chunked body is complete (its zero-length chunk and trailer have arrived).
fn chunked_complete(mut body: &[u8]) -> bool {
    loop {
        let Some(line_end) = find(body, b"\r\n") else {
            return false;
        };
        let size_text = String::from_utf8_lossy(&body[..line_end]);
        let size_text = size_text.split(';').next().unwrap_or("").trim().to_owned();
        let Ok(size) = usize::from_str_radix(&size_text, 16) else {
            return true; // malformed: stop reading, let the upstream judge
        };
        body = &body[line_end + 2..];
        if size == 0 {
            return find(body, b"\r\n").is_some();
        }
        if body.len() < size + 2 {
            return false;
        }
        body = &body[size + 2..];
    }
}

/// The head with its `Connection` and `Keep-Alive` headers replaced by `Connection: close`.
fn close_connection(head: &[u8]) -> Vec<u8> {
    let text = String::from_utf8_lossy(head);
    let mut out = String::with_capacity(text.len() + 20);
    for line in text.split("\r\n") {
        let lower = line.to_ascii_lowercase();
        if lower.starts_with("connection:") || lower.starts_with("keep-alive:") {
            continue;
        }
        if line.is_empty() {
            break;
        }
        out.push_str(line);
        out.push_str("\r\n");
    }
    out.push_str("Connection: close\r\n\r\n");
    out.into_bytes()
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunked_bodies_end_at_the_zero_chunk() {
        assert!(!chunked_complete(b"5\r\nhello\r\n"));
        assert!(chunked_complete(b"5\r\nhello\r\n0\r\n\r\n"));
        assert!(!chunked_complete(b"5\r\nhel"));
    }

    #[test]
    fn heads_are_closed() {
        let head = b"GET / HTTP/1.1\r\nHost: x\r\nConnection: keep-alive\r\n\r\n";
        assert_eq!(
            close_connection(head),
            b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n".to_vec()
        );
    }
}
