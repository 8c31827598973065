//! E57 (ASTM E2807) scans and images, through the `e57` crate: every scan of a file as a
//! [`Scan`] (any encoding: single/double float, scaled integer of any bit width, integer;
//! Cartesian or spherical), the image descriptors of a file, and a streaming writer for
//! flyscan's own scans (x/y/z Double, intensity Single, absolute timeStamp Double, row/column
//! Integer, 8-bit colour, pose, name).
//!
//! Conventions of this module (also what the writer produces):
//! - Intensity is normalised to [0, 1] with the scan's `intensityLimits`, else the intensity
//!   field's own minimum/maximum, else the range observed in the data; values outside the
//!   limits are clamped (and reported).
//! - Colour is normalised to 8 bits the same way with `colorLimits`.
//! - `timeStamp` is read as absolute seconds. The E57 standard calls it relative to the scan's
//!   `acquisitionStart`; many exporters (and flyscan) store absolute times instead. A scan's
//!   times are taken as relative, and `acquisitionStart` is added, exactly when the scan has an
//!   `acquisitionStart` S > 0 and every timeStamp is below S / 2; otherwise they are absolute.
//!   flyscan writes absolute times and no `acquisitionStart`, so its files read back unchanged
//!   with any reader.
//! - Points whose `cartesianInvalidState` (or, for spherical-only scans,
//!   `sphericalInvalidState`) is not 0 are skipped; so are points with `isTimeStampInvalid`.
//!   A point with invalid intensity gets 0, one with invalid colour gets black.
//! - The pose ([`Scan::pose`](crate::scan::Scan::pose)) is the E57 scan pose (scan frame to file frame); points stay in
//!   the scan frame.
//!
//! Sizes the file states (XML length, record counts, blob lengths) are checked against the real
//! byte length before anything is allocated, so garbage input fails with [`Error::Invalid`]
//! rather than exhausting memory.
//!
//! This file owns what the three parts share (the header's size checks, the mapping of the
//! `e57` crate's errors, the pose); the scans are read in `read.rs`, the image descriptors and
//! blobs in `images.rs`, the writer is `write.rs`; their tests together in `tests.rs`.

use crate::error::{Error, Result};
use ::e57::Transform;
use nalgebra::{Isometry3, Quaternion as NQuaternion, Translation3, UnitQuaternion};
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

mod images;
mod read;
#[cfg(test)]
mod tests;
mod write;

pub use images::{
    E57ImageInfo, E57ImageKind, list_images, list_images_from_reader, read_image_bytes,
    read_image_bytes_from_reader,
};
pub use read::{read, read_from_reader, read_with_progress};
pub use write::{write, write_to};

/// The page size of every E57 file the `e57` crate reads (the standard's default, 1 KiB).
const PAGE_SIZE: u64 = 1024;

/// Checks the binary header and the sizes it states against the stream's real length, before
/// the `e57` crate allocates anything from them. Returns the stream's length in bytes.
fn check_header<R: Read + Seek>(reader: &mut R, name: &Path) -> Result<u64> {
    let len = reader
        .seek(SeekFrom::End(0))
        .map_err(|e| Error::io(name, e))?;
    if len < 48 {
        return Err(Error::invalid(
            name,
            format!("not an E57 file: {len} bytes, shorter than the 48-byte E57 header"),
        ));
    }
    reader
        .seek(SeekFrom::Start(0))
        .map_err(|e| Error::io(name, e))?;
    let mut header = [0_u8; 48];
    reader
        .read_exact(&mut header)
        .map_err(|e| Error::io(name, e))?;
    if &header[0..8] != b"ASTM-E57" {
        return Err(Error::invalid(
            name,
            "not an E57 file: the signature 'ASTM-E57' is missing",
        ));
    }
    let word = |at: usize| {
        let mut b = [0_u8; 8];
        b.copy_from_slice(&header[at..at + 8]);
        u64::from_le_bytes(b)
    };
    let (xml_offset, xml_length, page_size) = (word(24), word(32), word(40));
    if page_size != PAGE_SIZE {
        return Err(Error::unsupported(
            name,
            format!("E57 page size {page_size} (only {PAGE_SIZE} is supported)"),
        ));
    }
    if len % PAGE_SIZE != 0 {
        return Err(Error::invalid(
            name,
            format!(
                "E57 file truncated: {len} bytes is not a whole number of {PAGE_SIZE}-byte pages"
            ),
        ));
    }
    if xml_offset >= len || xml_length > len {
        return Err(Error::invalid(
            name,
            format!(
                "E57 header points to an XML section of {xml_length} bytes at offset \
                 {xml_offset}, beyond the file's {len} bytes"
            ),
        ));
    }
    reader
        .seek(SeekFrom::Start(0))
        .map_err(|e| Error::io(name, e))?;
    Ok(len)
}

/// Maps an `e57` crate error to ours: the file's fault (`Invalid`), a feature the crate lacks
/// (`Unsupported`), or the operating system's (`Io`).
fn e57_error(name: &Path, context: &str, e: ::e57::Error) -> Error {
    let message = format!("{context}: {e}");
    let message = if message.contains("checksum") {
        format!("{message} (CRC check failed: the file is corrupt)")
    } else {
        message
    };
    if let ::e57::Error::NotImplemented { .. } = e {
        return Error::unsupported(name, message);
    }
    let io_kind = std::error::Error::source(&e)
        .and_then(|s| s.downcast_ref::<std::io::Error>())
        .map(std::io::Error::kind);
    match io_kind {
        Some(kind)
            if !matches!(
                kind,
                std::io::ErrorKind::InvalidData
                    | std::io::ErrorKind::InvalidInput
                    | std::io::ErrorKind::UnexpectedEof
            ) =>
        {
            Error::io(name, std::io::Error::new(kind, message))
        }
        _ => Error::invalid(name, message),
    }
}

/// The E57 pose of a scan or image (its frame to the file's), checked to be a rigid transform.
fn pose_from_e57(t: Option<&Transform>, name: &Path, index: usize) -> Result<Isometry3<f64>> {
    let Some(t) = t else {
        return Ok(Isometry3::identity());
    };
    let q = NQuaternion::new(t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z);
    let v = [t.translation.x, t.translation.y, t.translation.z];
    let norm = q.norm();
    if !norm.is_finite() || norm < 1e-9 || v.iter().any(|c| !c.is_finite()) {
        return Err(Error::invalid(
            name,
            format!(
                "scan {index}: pose is not a rigid transform (quaternion {q:?}, translation {v:?})"
            ),
        ));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_quaternion(q),
    ))
}
