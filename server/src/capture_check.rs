//! Structure checks of a capture (DESIGN §3) that need no pipeline: file paths are safe and
//! unique, the required files are there, sizes are plausible; and archive safety: listing a
//! .zip/.tar without trusting it (no path traversal, no links, bounded count, size and
//! compression ratio) and unpacking it file by file. Content validation (parsing the scan,
//! decoding frames) is the worker's `validate` job.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use flyscan_api::{CaptureKind, ItemProblem};
use sha2::Digest;

use flyscan_layout::{FRAMES_FILE, RIG_FILE};
pub use flyscan_layout::{SCAN_FILES, check_path};

/// Largest `rig.json` accepted.
const MAX_RIG_BYTES: u64 = 1 << 20;
/// Largest `frames.csv` accepted.
const MAX_FRAMES_CSV_BYTES: u64 = 64 << 20;
/// Largest unpacked/packed ratio of one zip entry above 1 MiB (zip bombs).
const MAX_COMPRESSION_RATIO: u64 = 200;

/// Checks that a capture's files form a capture folder: one scan file, and for an aerial
/// capture `rig.json` and `frames.csv` with frames under `frames/`. A static capture's
/// rig.json is optional (absent means `{}`, DESIGN §3: a bare scan is a static capture).
/// Answers the problems, per file where there is one.
pub fn check_structure(kind: CaptureKind, files: &BTreeMap<String, u64>) -> Vec<ItemProblem> {
    let mut problems = Vec::new();
    let mut problem = |path: &str, message: &str| {
        problems.push(ItemProblem {
            path: path.to_owned(),
            message: message.to_owned(),
        })
    };
    match files.get(RIG_FILE) {
        None if kind == CaptureKind::Aerial => problem(
            RIG_FILE,
            "missing: an aerial capture needs its rig file (at least the extrinsic)",
        ),
        None => {}
        Some(0) => problem(RIG_FILE, "empty"),
        Some(&size) if size > MAX_RIG_BYTES => problem(RIG_FILE, "larger than 1 MiB"),
        Some(_) => {}
    }
    let scans: Vec<&&str> = SCAN_FILES
        .iter()
        .filter(|name| files.contains_key(**name))
        .collect();
    match scans.len() {
        0 => problem(
            "scan.e57",
            &format!("missing: a capture needs one of {}", SCAN_FILES.join(", ")),
        ),
        1 => {
            if files.get(*scans[0]) == Some(&0) {
                problem(scans[0], "empty");
            }
        }
        _ => problem(scans[1], "more than one scan file"),
    }
    let frames: Vec<(&String, &u64)> = files
        .iter()
        .filter(|(p, _)| flyscan_layout::is_frame(p))
        .collect();
    let has_csv = files.contains_key(FRAMES_FILE);
    if kind == CaptureKind::Aerial && !has_csv {
        problem(
            FRAMES_FILE,
            "missing: an aerial capture needs its frame list",
        );
    }
    if let Some(&size) = files.get(FRAMES_FILE) {
        if size == 0 {
            problem(FRAMES_FILE, "empty");
        } else if size > MAX_FRAMES_CSV_BYTES {
            problem(FRAMES_FILE, "larger than 64 MiB");
        }
    }
    if (kind == CaptureKind::Aerial || has_csv) && frames.is_empty() {
        problem(
            "frames/",
            "no frames: frames.csv needs the panoramas under frames/",
        );
    }
    for (path, size) in frames {
        if *size == 0 {
            problem(path, "empty frame");
        }
    }
    problems
}

/// What kind of archive a file is, by its first bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArchiveKind {
    Zip,
    Tar,
}

/// Detects a zip (`PK\x03\x04`) or a POSIX tar (`ustar` at 257).
pub fn sniff_archive(path: &Path) -> std::io::Result<Option<ArchiveKind>> {
    let mut head = [0u8; 262];
    let mut file = std::fs::File::open(path)?;
    let mut read = 0;
    while read < head.len() {
        let n = file.read(&mut head[read..])?;
        if n == 0 {
            break;
        }
        read += n;
    }
    if read >= 4 && &head[..4] == b"PK\x03\x04" {
        return Ok(Some(ArchiveKind::Zip));
    }
    if read >= 262 && &head[257..262] == b"ustar" {
        return Ok(Some(ArchiveKind::Tar));
    }
    Ok(None)
}

/// Limits on an untrusted archive.
#[derive(Debug, Clone, Copy)]
pub struct ArchiveLimits {
    pub max_total_bytes: u64,
    pub max_entries: usize,
}

/// One unpacked file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Unpacked {
    /// Normalised path inside the capture.
    pub path: String,
    /// Where it was written.
    pub file: PathBuf,
    pub size: u64,
    pub sha256: String,
}

/// Why an archive was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ArchiveRefusal {
    pub problems: Vec<ItemProblem>,
}

fn refuse(path: impl Into<String>, message: impl Into<String>) -> ArchiveRefusal {
    ArchiveRefusal {
        problems: vec![ItemProblem {
            path: path.into(),
            message: message.into(),
        }],
    }
}

/// Unpacks an archive into `out` (an empty folder) after checking every entry, answering the
/// files with their sizes and SHA-256. One top-level folder shared by every entry (as `tar
/// -c capture/` makes) is stripped. Blocking: call from `spawn_blocking`.
pub fn unpack(
    archive: &Path,
    kind: ArchiveKind,
    out: &Path,
    limits: ArchiveLimits,
) -> Result<Vec<Unpacked>, ArchiveRefusal> {
    let mut files = match kind {
        ArchiveKind::Zip => unpack_zip(archive, out, limits)?,
        ArchiveKind::Tar => unpack_tar(archive, out, limits)?,
    };
    // Strip one shared top-level folder.
    let prefix = files
        .first()
        .and_then(|f| f.path.split_once('/').map(|(top, _)| format!("{top}/")));
    if let Some(prefix) = prefix
        && files.iter().all(|f| f.path.starts_with(&prefix))
        && !files.iter().any(|f| f.path == RIG_FILE)
    {
        for file in &mut files {
            file.path = file.path[prefix.len()..].to_owned();
        }
    }
    let mut seen = std::collections::BTreeSet::new();
    for file in &files {
        if !seen.insert(file.path.clone()) {
            return Err(refuse(&file.path, "appears twice in the archive"));
        }
    }
    Ok(files)
}

/// Copies at most `declared` bytes (one more is an error: a lying header) into `dest` while
/// hashing them.
fn copy_checked(
    reader: &mut dyn Read,
    dest: &Path,
    declared: u64,
    name: &str,
) -> Result<(u64, String), ArchiveRefusal> {
    if let Some(parent) = dest.parent() {
        std::fs::create_dir_all(parent).map_err(|e| refuse(name, format!("cannot unpack: {e}")))?;
    }
    let mut file =
        std::fs::File::create(dest).map_err(|e| refuse(name, format!("cannot unpack: {e}")))?;
    let mut hasher = sha2::Sha256::new();
    let mut limited = reader.take(declared + 1);
    let mut buffer = vec![0u8; 1 << 20];
    let mut total = 0u64;
    loop {
        let n = limited
            .read(&mut buffer)
            .map_err(|e| refuse(name, format!("corrupt entry: {e}")))?;
        if n == 0 {
            break;
        }
        total += n as u64;
        if total > declared {
            return Err(refuse(name, "holds more bytes than its header says"));
        }
        hasher.update(&buffer[..n]);
        file.write_all(&buffer[..n])
            .map_err(|e| refuse(name, format!("cannot unpack: {e}")))?;
    }
    Ok((total, hex::encode(hasher.finalize())))
}

fn unpack_zip(
    archive: &Path,
    out: &Path,
    limits: ArchiveLimits,
) -> Result<Vec<Unpacked>, ArchiveRefusal> {
    let file = std::fs::File::open(archive)
        .map_err(|e| refuse("", format!("cannot read the archive: {e}")))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| refuse("", format!("not a readable zip: {e}")))?;
    if zip.len() > limits.max_entries {
        return Err(refuse(
            "",
            format!("more than {} entries", limits.max_entries),
        ));
    }
    // Check every entry before writing anything.
    let mut total = 0u64;
    let mut plan = Vec::new();
    for index in 0..zip.len() {
        let entry = zip
            .by_index_raw(index)
            .map_err(|e| refuse("", format!("corrupt zip entry {index}: {e}")))?;
        let raw_name = entry
            .name()
            .map_err(|e| refuse("", format!("zip entry {index} has a bad name: {e}")))?
            .into_owned();
        if entry.is_dir() {
            continue;
        }
        if entry.is_symlink() {
            return Err(refuse(
                raw_name,
                "links are not allowed in a capture archive",
            ));
        }
        let path = check_path(&raw_name).map_err(|m| refuse(&raw_name, m.to_string()))?;
        let size = entry.size();
        let packed = entry.compressed_size().max(1);
        if size > 1 << 20 && size / packed > MAX_COMPRESSION_RATIO {
            return Err(refuse(
                raw_name,
                "compressed suspiciously well (a zip bomb?)",
            ));
        }
        total = total.saturating_add(size);
        if total > limits.max_total_bytes {
            return Err(refuse(
                "",
                format!("unpacks to more than {} bytes", limits.max_total_bytes),
            ));
        }
        plan.push((index, path, size));
    }
    let mut files = Vec::new();
    for (index, path, size) in plan {
        let mut entry = zip
            .by_index(index)
            .map_err(|e| refuse(&path, format!("cannot read the entry: {e}")))?;
        let dest = out.join(&path);
        let (written, sha256) = copy_checked(&mut entry, &dest, size, &path)?;
        files.push(Unpacked {
            path,
            file: dest,
            size: written,
            sha256,
        });
    }
    Ok(files)
}

fn unpack_tar(
    archive: &Path,
    out: &Path,
    limits: ArchiveLimits,
) -> Result<Vec<Unpacked>, ArchiveRefusal> {
    let file = std::fs::File::open(archive)
        .map_err(|e| refuse("", format!("cannot read the archive: {e}")))?;
    let mut tar = tar::Archive::new(std::io::BufReader::new(file));
    let entries = tar
        .entries()
        .map_err(|e| refuse("", format!("not a readable tar: {e}")))?;
    let mut total = 0u64;
    let mut count = 0usize;
    let mut files = Vec::new();
    for entry in entries {
        let mut entry = entry.map_err(|e| refuse("", format!("corrupt tar entry: {e}")))?;
        let raw_name = String::from_utf8_lossy(&entry.path_bytes()).into_owned();
        let kind = entry.header().entry_type();
        if kind.is_dir() || kind.is_pax_global_extensions() || kind.is_pax_local_extensions() {
            continue;
        }
        if !kind.is_file() {
            return Err(refuse(
                raw_name,
                "only regular files are allowed in a capture archive",
            ));
        }
        count += 1;
        if count > limits.max_entries {
            return Err(refuse(
                "",
                format!("more than {} entries", limits.max_entries),
            ));
        }
        let path = check_path(&raw_name).map_err(|m| refuse(&raw_name, m.to_string()))?;
        let size = entry.size();
        total = total.saturating_add(size);
        if total > limits.max_total_bytes {
            return Err(refuse(
                "",
                format!("unpacks to more than {} bytes", limits.max_total_bytes),
            ));
        }
        let dest = out.join(&path);
        let (written, sha256) = copy_checked(&mut entry, &dest, size, &path)?;
        if written != size {
            return Err(refuse(&path, "is shorter than its header says"));
        }
        files.push(Unpacked {
            path,
            file: dest,
            size: written,
            sha256,
        });
    }
    Ok(files)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn sizes(items: &[(&str, u64)]) -> BTreeMap<String, u64> {
        items.iter().map(|(p, s)| (p.to_string(), *s)).collect()
    }

    #[test]
    fn aerial_capture_needs_rig_scan_and_frames() {
        let ok = sizes(&[
            ("rig.json", 10),
            ("scan.e57", 100),
            ("frames.csv", 20),
            ("frames/000000.jpg", 5),
        ]);
        assert!(check_structure(CaptureKind::Aerial, &ok).is_empty());
        let missing = sizes(&[("scan.e57", 100)]);
        let problems = check_structure(CaptureKind::Aerial, &missing);
        let paths: Vec<&str> = problems.iter().map(|p| p.path.as_str()).collect();
        assert_eq!(paths, ["rig.json", "frames.csv", "frames/"]);
        let two_scans = sizes(&[("rig.json", 10), ("scan.e57", 1), ("scan.ply", 1)]);
        assert_eq!(check_structure(CaptureKind::Static, &two_scans).len(), 1);
        let static_ok = sizes(&[("rig.json", 10), ("scan.las", 1)]);
        assert!(check_structure(CaptureKind::Static, &static_ok).is_empty());
    }

    #[test]
    fn a_bare_scan_of_any_format_is_a_static_capture() {
        for name in SCAN_FILES {
            let bare = sizes(&[(name, 100)]);
            assert!(
                check_structure(CaptureKind::Static, &bare).is_empty(),
                "{name}"
            );
            // An aerial capture still needs its rig file and frames.
            let paths: Vec<String> = check_structure(CaptureKind::Aerial, &bare)
                .into_iter()
                .map(|p| p.path)
                .collect();
            assert_eq!(paths, ["rig.json", "frames.csv", "frames/"], "{name}");
        }
        // A static capture's frames may come without a time rule: only their presence counts.
        let with_frames = sizes(&[("scan.ptx", 1), ("frames.csv", 10), ("frames/a.jpg", 3)]);
        assert!(check_structure(CaptureKind::Static, &with_frames).is_empty());
        let problems = check_structure(CaptureKind::Static, &sizes(&[("rig.json", 2)]));
        assert!(problems[0].message.contains("scan.pcd"), "{problems:?}");
    }

    fn tar_with(entries: &[(&str, &[u8])]) -> tempfile::NamedTempFile {
        let file = tempfile::NamedTempFile::new().unwrap();
        let mut builder = tar::Builder::new(file.reopen().unwrap());
        for (name, data) in entries {
            let mut header = tar::Header::new_gnu();
            header.set_size(data.len() as u64);
            header.set_mode(0o644);
            header.set_entry_type(tar::EntryType::Regular);
            // Bypass the builder's own path checks to write hostile names.
            let bytes = name.as_bytes();
            header.as_old_mut().name[..bytes.len()].copy_from_slice(bytes);
            header.set_cksum();
            builder.append(&header, *data).unwrap();
        }
        builder.finish().unwrap();
        file
    }

    const LIMITS: ArchiveLimits = ArchiveLimits {
        max_total_bytes: 1 << 20,
        max_entries: 10,
    };

    #[test]
    fn tar_unpacks_and_strips_one_top_folder() {
        let archive = tar_with(&[("cap/rig.json", b"{}"), ("cap/frames/0.jpg", b"jpg")]);
        assert_eq!(
            sniff_archive(archive.path()).unwrap(),
            Some(ArchiveKind::Tar)
        );
        let out = tempfile::tempdir().unwrap();
        let files = unpack(archive.path(), ArchiveKind::Tar, out.path(), LIMITS).unwrap();
        let paths: Vec<&str> = files.iter().map(|f| f.path.as_str()).collect();
        assert_eq!(paths, ["rig.json", "frames/0.jpg"]);
        assert_eq!(files[0].sha256, hex::encode(sha2::Sha256::digest(b"{}")));
    }

    #[test]
    fn tar_traversal_and_size_limits_are_refused() {
        let out = tempfile::tempdir().unwrap();
        let evil = tar_with(&[("../../etc/evil", b"x")]);
        assert!(unpack(evil.path(), ArchiveKind::Tar, out.path(), LIMITS).is_err());
        assert!(!out.path().join("../../etc/evil").exists());
        let big = vec![0u8; 2 << 20];
        let large = tar_with(&[("rig.json", &big)]);
        let refusal = unpack(large.path(), ArchiveKind::Tar, out.path(), LIMITS).unwrap_err();
        assert!(refusal.problems[0].message.contains("more than"));
    }

    #[test]
    fn zip_bombs_and_garbage_are_refused() {
        let out = tempfile::tempdir().unwrap();
        let garbage = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(garbage.path(), b"PK\x03\x04 not really").unwrap();
        assert_eq!(
            sniff_archive(garbage.path()).unwrap(),
            Some(ArchiveKind::Zip)
        );
        assert!(unpack(garbage.path(), ArchiveKind::Zip, out.path(), LIMITS).is_err());
        let file = tempfile::NamedTempFile::new().unwrap();
        {
            let mut writer = zip::ZipWriter::new(file.reopen().unwrap());
            let options = zip::write::SimpleFileOptions::default()
                .compression_method(zip::CompressionMethod::Deflated);
            writer.start_file("rig.json", options).unwrap();
            writer.write_all(&vec![0u8; 8 << 20]).unwrap();
            writer.finish().unwrap();
        }
        let limits = ArchiveLimits {
            max_total_bytes: 1 << 30,
            max_entries: 10,
        };
        let refusal = unpack(file.path(), ArchiveKind::Zip, out.path(), limits).unwrap_err();
        assert!(
            refusal.problems[0].message.contains("zip bomb"),
            "{refusal:?}"
        );
    }
}
