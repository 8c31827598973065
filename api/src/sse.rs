//! A minimal Server-Sent Events parser over a byte stream (the `text/event-stream` format of
//! the HTML standard). Written by hand: it is forty lines, and the crates that do it pull an
//! HTTP client of their own.

use bytes::{Buf, BytesMut};
use futures_util::{Stream, StreamExt};

/// One event of an event stream.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Event {
    /// The `event:` field (`message` when absent).
    pub event: String,
    /// The `data:` lines joined with newlines.
    pub data: String,
    /// The `id:` field, if any.
    pub id: Option<String>,
}

/// Largest event accepted: a bound on what a misbehaving server can make us buffer.
const MAX_EVENT_BYTES: usize = 4 << 20;

/// Turns a stream of byte chunks into a stream of events. Comments and retry fields are
/// skipped; an event larger than 4 MiB ends the stream with an error.
pub fn events<S, B, E>(body: S) -> impl Stream<Item = Result<Event, String>>
where
    S: Stream<Item = Result<B, E>> + Unpin,
    B: AsRef<[u8]>,
    E: std::fmt::Display,
{
    futures_util::stream::unfold(
        (body, BytesMut::new(), false),
        |(mut body, mut buffer, done)| async move {
            if done {
                return None;
            }
            loop {
                if let Some(end) = find_event_end(&buffer) {
                    let raw = buffer.split_to(end.0);
                    buffer.advance(end.1);
                    match parse_event(&raw) {
                        Some(event) => return Some((Ok(event), (body, buffer, false))),
                        None => continue,
                    }
                }
                if buffer.len() > MAX_EVENT_BYTES {
                    let error = Err("event larger than 4 MiB".to_owned());
                    return Some((error, (body, buffer, true)));
                }
                match body.next().await {
                    Some(Ok(chunk)) => buffer.extend_from_slice(chunk.as_ref()),
                    Some(Err(error)) => {
                        return Some((Err(error.to_string()), (body, buffer, true)));
                    }
                    None => return None,
                }
            }
        },
    )
}

/// Finds the blank line that ends an event: (length of the event, length of the separator).
fn find_event_end(buffer: &[u8]) -> Option<(usize, usize)> {
    let lf = buffer.windows(2).position(|w| w == b"\n\n").map(|i| (i, 2));
    let crlf = buffer
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .map(|i| (i, 4));
    match (lf, crlf) {
        (Some(a), Some(b)) => Some(if a.0 <= b.0 { a } else { b }),
        (a, b) => a.or(b),
    }
}

/// Parses one event's lines; `None` for a block that carries no data (comments only).
fn parse_event(raw: &[u8]) -> Option<Event> {
    let text = String::from_utf8_lossy(raw);
    let mut event = Event::default();
    let mut data_lines: Vec<&str> = Vec::new();
    for line in text.lines() {
        if line.is_empty() || line.starts_with(':') {
            continue;
        }
        let (field, value) = match line.split_once(':') {
            Some((field, value)) => (field, value.strip_prefix(' ').unwrap_or(value)),
            None => (line, ""),
        };
        match field {
            "event" => event.event = value.to_owned(),
            "data" => data_lines.push(value),
            "id" => event.id = Some(value.to_owned()),
            _ => {}
        }
    }
    if data_lines.is_empty() {
        return None;
    }
    event.data = data_lines.join("\n");
    if event.event.is_empty() {
        event.event = "message".to_owned();
    }
    Some(event)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn parses_events_split_across_chunks() {
        let chunks: Vec<Result<&[u8], String>> = vec![
            Ok(b": keep-alive\n\nevent: job\nda"),
            Ok(b"ta: {\"a\":1}\nid: 7\n\n"),
            Ok(b"data: line1\r\ndata: line2\r\n\r\n"),
        ];
        let stream = futures_util::stream::iter(chunks);
        let got: Vec<_> = events(stream).collect().await;
        assert_eq!(got.len(), 2);
        let first = got[0].as_ref().unwrap();
        assert_eq!(first.event, "job");
        assert_eq!(first.data, "{\"a\":1}");
        assert_eq!(first.id.as_deref(), Some("7"));
        let second = got[1].as_ref().unwrap();
        assert_eq!(second.event, "message");
        assert_eq!(second.data, "line1\nline2");
    }

    #[tokio::test]
    async fn transport_error_ends_the_stream() {
        let chunks: Vec<Result<&[u8], String>> = vec![Ok(b"data: x\n"), Err("reset".into())];
        let got: Vec<_> = events(futures_util::stream::iter(chunks)).collect().await;
        assert_eq!(got, vec![Err("reset".to_owned())]);
    }
}
