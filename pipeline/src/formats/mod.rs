//! Scan file formats: detection by content and extension, and dispatch to one reader and one
//! writer per format. Every reader returns the scans of a file as [`Scan`]s, validated
//! (finite coordinates and times, consistent counts), and names the file in its errors.
//! [`copc`] writes a cloud as COPC (cloud-optimised LAZ) for other viewers; it is read back as
//! the LAZ file it is.

pub mod copc;
pub mod e57;
pub mod las;
pub mod pcd;
pub mod ply;
pub mod ptx;

use crate::error::{Error, Result};
use crate::scan::Scan;
use std::io::Write as _;
use std::path::Path;

/// The scan formats flyscan reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScanFormat {
    E57,
    Las,
    Laz,
    Ply,
    Ptx,
    Pcd,
}

impl ScanFormat {
    /// The format a file name's extension says, case-insensitively.
    pub fn from_extension(path: &Path) -> Option<ScanFormat> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        Some(match ext.as_str() {
            "e57" => ScanFormat::E57,
            "las" => ScanFormat::Las,
            "laz" => ScanFormat::Laz,
            "ply" => ScanFormat::Ply,
            "ptx" => ScanFormat::Ptx,
            "pcd" => ScanFormat::Pcd,
            _ => return None,
        })
    }

    /// The format a file's name says, or an error naming the file.
    pub fn of_path(path: &Path) -> Result<ScanFormat> {
        Self::from_extension(path).ok_or_else(|| {
            Error::unsupported(
                path,
                "not a scan file flyscan reads (e57, las, laz, ply, ptx, pcd)",
            )
        })
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder, renamed into place,
/// so that a crash never leaves a half-written file under the final name.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomically_with(path, |w| w.write_all(bytes))
}

/// Like [`write_atomically`], for writers that stream into a `std::fs::File`.
pub fn write_atomically_with(
    path: &Path,
    fill: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> std::io::Result<()>,
) -> Result<()> {
    let tmp = temporary_sibling(path);
    let result = (|| {
        let file = std::fs::File::create(&tmp)?;
        let mut w = std::io::BufWriter::new(file);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}

/// A temporary name beside `path` for atomic writes (`.name.tmp-PID`).
pub fn temporary_sibling(path: &Path) -> std::path::PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Reads every scan in a file, choosing the reader by extension.
pub fn read_scans(path: &Path) -> Result<Vec<Scan>> {
    let format = ScanFormat::of_path(path)?;
    match format {
        ScanFormat::E57 => e57::read(path),
        ScanFormat::Las | ScanFormat::Laz => las::read(path),
        ScanFormat::Ply => ply::read(path),
        ScanFormat::Ptx => ptx::read(path),
        ScanFormat::Pcd => pcd::read(path),
    }
}

/// Writes one scan in `format`, atomically. LAS/LAZ and PLY store points, intensity, time and
/// colour (PLY also row and column); PTX and PCD are read-only here.
pub fn write_scan(path: &Path, scan: &Scan, format: ScanFormat) -> Result<()> {
    match format {
        ScanFormat::E57 => e57::write(path, std::slice::from_ref(scan)),
        ScanFormat::Las => las::write(path, scan, false),
        ScanFormat::Laz => las::write(path, scan, true),
        ScanFormat::Ply => ply::write(path, scan),
        ScanFormat::Ptx | ScanFormat::Pcd => Err(Error::unsupported(
            path,
            format!("flyscan does not write {format:?} (write e57, las, laz or ply)"),
        )),
    }
}

/// Reads a file that must hold exactly one scan (a capture's scan).
pub fn read_single_scan(path: &Path) -> Result<Scan> {
    let mut scans = read_scans(path)?;
    match scans.len() {
        1 => Ok(scans.remove(0)),
        n => Err(Error::invalid(
            path,
            format!("expected one scan, the file holds {n}"),
        )),
    }
}
