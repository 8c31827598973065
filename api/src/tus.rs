//! The tus 1.0 resumable-upload protocol's vocabulary (headers, metadata encoding, checksum
//! header), shared by the server and the client so both spell it the same way.
//! Written by hand: the protocol is a handful of headers, and no maintained Rust crate covers
//! the server side.

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD;

/// The protocol version we speak.
pub const VERSION: &str = "1.0.0";
/// Extensions the server implements.
pub const EXTENSIONS: &str = "creation,creation-with-upload,checksum,termination,expiration";
/// Checksum algorithms the server accepts in `Upload-Checksum`.
pub const CHECKSUM_ALGORITHMS: &str = "sha1,sha256";
/// The content type of a PATCH body.
pub const OFFSET_OCTET_STREAM: &str = "application/offset+octet-stream";

pub const TUS_RESUMABLE: &str = "tus-resumable";
pub const TUS_VERSION: &str = "tus-version";
pub const TUS_EXTENSION: &str = "tus-extension";
pub const TUS_MAX_SIZE: &str = "tus-max-size";
pub const TUS_CHECKSUM_ALGORITHM: &str = "tus-checksum-algorithm";
pub const UPLOAD_OFFSET: &str = "upload-offset";
pub const UPLOAD_LENGTH: &str = "upload-length";
pub const UPLOAD_METADATA: &str = "upload-metadata";
pub const UPLOAD_CHECKSUM: &str = "upload-checksum";
pub const UPLOAD_EXPIRES: &str = "upload-expires";
pub const UPLOAD_DEFER_LENGTH: &str = "upload-defer-length";

/// The metadata key carrying the whole file's hex SHA-256, verified when the upload completes.
pub const META_SHA256: &str = "sha256";
/// The metadata key carrying the file name.
pub const META_FILENAME: &str = "filename";

/// Parses `Upload-Length` or `Upload-Offset`: a non-negative integer in decimal digits (no
/// sign, no spaces inside; surrounding whitespace is ignored), at most `u64::MAX`.
pub fn parse_byte_count(header: &str) -> Option<u64> {
    let digits = header.trim();
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// Encodes `Upload-Metadata`: comma-separated `key base64(value)` pairs.
pub fn encode_metadata<'a>(pairs: impl IntoIterator<Item = (&'a str, &'a str)>) -> String {
    pairs
        .into_iter()
        .map(|(key, value)| {
            if value.is_empty() {
                key.to_owned()
            } else {
                format!("{key} {}", STANDARD.encode(value.as_bytes()))
            }
        })
        .collect::<Vec<_>>()
        .join(",")
}

/// Decodes `Upload-Metadata` into (key, value) pairs; values must be base64 of UTF-8 and keys
/// unique and free of spaces and commas.
pub fn decode_metadata(header: &str) -> Result<Vec<(String, String)>, String> {
    let mut pairs: Vec<(String, String)> = Vec::new();
    for item in header
        .split(',')
        .map(str::trim)
        .filter(|item| !item.is_empty())
    {
        let mut parts = item.split(' ').filter(|part| !part.is_empty());
        let key = parts.next().unwrap_or_default();
        let value = match parts.next() {
            None => String::new(),
            Some(encoded) => {
                let bytes = STANDARD
                    .decode(encoded)
                    .map_err(|_| format!("metadata value of {key:?} is not base64"))?;
                String::from_utf8(bytes)
                    .map_err(|_| format!("metadata value of {key:?} is not UTF-8"))?
            }
        };
        if parts.next().is_some() {
            return Err(format!("metadata item {key:?} has more than one value"));
        }
        if pairs.iter().any(|(existing, _)| existing == key) {
            return Err(format!("metadata key {key:?} appears twice"));
        }
        pairs.push((key.to_owned(), value));
    }
    Ok(pairs)
}

/// A checksum algorithm of the checksum extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChecksumAlgorithm {
    Sha1,
    Sha256,
}

impl ChecksumAlgorithm {
    /// The name used in `Upload-Checksum`.
    pub fn as_str(self) -> &'static str {
        match self {
            ChecksumAlgorithm::Sha1 => "sha1",
            ChecksumAlgorithm::Sha256 => "sha256",
        }
    }
}

/// Parses `Upload-Checksum: <algorithm> <base64 digest>`.
/// `Err(None)` means an algorithm we do not support (tus says 400), `Err(Some)` a malformed
/// header.
pub fn parse_checksum(header: &str) -> Result<(ChecksumAlgorithm, Vec<u8>), Option<String>> {
    let (name, encoded) = header
        .trim()
        .split_once(' ')
        .ok_or_else(|| Some("Upload-Checksum must be `<algorithm> <base64>`".to_owned()))?;
    let algorithm = match name.to_ascii_lowercase().as_str() {
        "sha1" => ChecksumAlgorithm::Sha1,
        "sha256" => ChecksumAlgorithm::Sha256,
        _ => return Err(None),
    };
    let digest = STANDARD
        .decode(encoded.trim())
        .map_err(|_| Some("Upload-Checksum digest is not base64".to_owned()))?;
    let expected_len = match algorithm {
        ChecksumAlgorithm::Sha1 => 20,
        ChecksumAlgorithm::Sha256 => 32,
    };
    if digest.len() != expected_len {
        return Err(Some(format!(
            "Upload-Checksum {} digest has {} bytes, expected {expected_len}",
            algorithm.as_str(),
            digest.len()
        )));
    }
    Ok((algorithm, digest))
}

/// Formats `Upload-Checksum` for a digest.
pub fn format_checksum(algorithm: ChecksumAlgorithm, digest: &[u8]) -> String {
    format!("{} {}", algorithm.as_str(), STANDARD.encode(digest))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn byte_counts_are_plain_decimal_digits() {
        assert_eq!(parse_byte_count("0"), Some(0));
        assert_eq!(parse_byte_count(" 68719476736 "), Some(68_719_476_736));
        assert_eq!(parse_byte_count("18446744073709551615"), Some(u64::MAX));
        for bad in [
            "",
            " ",
            "+5",
            "-1",
            "1 2",
            "0x10",
            "1e3",
            "18446744073709551616",
            "٣",
        ] {
            assert_eq!(parse_byte_count(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn metadata_round_trips() {
        let header = encode_metadata([("filename", "scan.e57"), ("is_confidential", "")]);
        assert_eq!(header, "filename c2Nhbi5lNTc=,is_confidential");
        let pairs = decode_metadata(&header).unwrap();
        assert_eq!(pairs[0], ("filename".to_owned(), "scan.e57".to_owned()));
        assert_eq!(pairs[1], ("is_confidential".to_owned(), String::new()));
    }

    #[test]
    fn metadata_rejects_bad_input() {
        assert!(decode_metadata("filename !!!").is_err());
        assert!(decode_metadata("a YQ==,a YQ==").is_err());
        assert!(decode_metadata("a YQ== YQ==").is_err());
        assert_eq!(decode_metadata("").unwrap(), vec![]);
    }

    #[test]
    fn checksum_header_parses() {
        // sha1("") = da39a3ee5e6b4b0d3255bfef95601890afd80709
        let (algorithm, digest) = parse_checksum("sha1 2jmj7l5rSw0yVb/vlWAYkK/YBwk=").unwrap();
        assert_eq!(algorithm, ChecksumAlgorithm::Sha1);
        assert_eq!(digest[0], 0xda);
        assert_eq!(
            format_checksum(algorithm, &digest),
            "sha1 2jmj7l5rSw0yVb/vlWAYkK/YBwk="
        );
        assert_eq!(parse_checksum("md5 AAAA"), Err(None));
        assert!(matches!(parse_checksum("sha1 AAAA"), Err(Some(_))));
        assert!(matches!(parse_checksum("sha1"), Err(Some(_))));
    }
}
