//! HTTP `Range` requests of one byte span (RFC 9110 §14), as the server answers artifact
//! downloads: parsed here, apart from the server, so the fuzz targets (fuzz/) reach it.

use std::ops::Range;

/// A range the resource cannot satisfy (416): it starts past the end, or asks for no bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the range is not satisfiable for {size} bytes")]
pub struct RangeNotSatisfiable {
    /// The resource's size.
    pub size: u64,
}

/// Parses a `Range` header for a resource of `size` bytes into a byte span within it.
/// `Ok(None)`: the whole resource (multiple ranges, other units and malformed ranges are
/// ignored, as RFC 9110 allows); a range starting past the end, or a zero-length suffix, is
/// [`RangeNotSatisfiable`].
pub fn parse_byte_range(text: &str, size: u64) -> Result<Option<Range<u64>>, RangeNotSatisfiable> {
    let Some(spec) = text.trim().strip_prefix("bytes=") else {
        return Ok(None);
    };
    if spec.contains(',') {
        return Ok(None);
    }
    let Some((start, end)) = spec.trim().split_once('-') else {
        return Ok(None);
    };
    let number = |s: &str| -> Option<u64> {
        (!s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()))
            .then(|| s.parse().ok())
            .flatten()
    };
    let unsatisfiable = RangeNotSatisfiable { size };
    let span = match (start.trim(), end.trim()) {
        ("", "") => return Ok(None),
        ("", suffix) => {
            let Some(n) = number(suffix) else {
                return Ok(None);
            };
            // No bytes asked for, or none there to give (RFC 9110 §14.1.2).
            if n == 0 || size == 0 {
                return Err(unsatisfiable);
            }
            size.saturating_sub(n)..size
        }
        (start, end) => {
            let Some(first) = number(start) else {
                return Ok(None);
            };
            let last = if end.is_empty() {
                size.saturating_sub(1)
            } else {
                match number(end) {
                    Some(last) if last >= first => last.min(size.saturating_sub(1)),
                    _ => return Ok(None),
                }
            };
            if first >= size {
                return Err(unsatisfiable);
            }
            first..last + 1
        }
    };
    Ok(Some(span))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn ranges_parse_per_rfc_9110() {
        assert_eq!(parse_byte_range("bytes=0-9", 100).unwrap(), Some(0..10));
        assert_eq!(parse_byte_range("bytes=90-", 100).unwrap(), Some(90..100));
        assert_eq!(parse_byte_range("bytes=-10", 100).unwrap(), Some(90..100));
        assert_eq!(parse_byte_range("bytes=-500", 100).unwrap(), Some(0..100));
        assert_eq!(
            parse_byte_range("bytes=95-200", 100).unwrap(),
            Some(95..100)
        );
        assert!(parse_byte_range("bytes=100-", 100).is_err());
        assert!(parse_byte_range("bytes=-0", 100).is_err());
        assert!(parse_byte_range("bytes=0-0", 0).is_err());
        // A suffix of an empty resource (the span would be empty; found by the test below).
        assert!(parse_byte_range("bytes=-5", 0).is_err());
        assert_eq!(parse_byte_range("bytes=5-2", 100).unwrap(), None);
        assert_eq!(parse_byte_range("bytes=0-1,5-6", 100).unwrap(), None);
        assert_eq!(parse_byte_range("items=0-1", 100).unwrap(), None);
        assert_eq!(parse_byte_range("bytes=x-y", 100).unwrap(), None);
        assert_eq!(parse_byte_range("bytes=+1-2", 100).unwrap(), None);
        let max = u64::MAX.to_string();
        assert_eq!(
            parse_byte_range(&format!("bytes=0-{max}"), u64::MAX).unwrap(),
            Some(0..u64::MAX)
        );
    }

    #[test]
    fn a_span_is_never_empty_and_stays_inside_the_resource() {
        for size in [0u64, 1, 2, 100, u64::MAX] {
            for text in [
                "bytes=0-",
                "bytes=-1",
                "bytes=1-1",
                "bytes=0-0",
                "bytes=-99999999999999999999",
                "bytes=18446744073709551614-",
            ] {
                if let Ok(Some(span)) = parse_byte_range(text, size) {
                    assert!(
                        span.start < span.end && span.end <= size,
                        "{text} {size}: {span:?}"
                    );
                }
            }
        }
    }
}
