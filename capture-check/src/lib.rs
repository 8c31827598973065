//! flyscan-capture-check: structure checks of a capture (DESIGN §3) that need no pipeline:
//! file paths are safe and unique, the required files are there, sizes are plausible; and
//! archive safety: listing a .zip/.tar without trusting it (no path traversal, no links,
//! bounded count, size and compression ratio) and unpacking it file by file. Content
//! validation (parsing the scan, decoding frames) is the worker's `validate` job. A crate of
//! its own (the server's `capture_check`) so that the fuzz targets (fuzz/) reach the archive
//! readers without the service's dependencies.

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
/// Largest unpacked/packed ratio of one zip entry above 1 MiB, and of a whole archive that
/// unpacks to more than 1 MiB (zip bombs, of one big entry or of many small ones).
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
    /// Largest total unpacked size, in bytes.
    pub max_total_bytes: u64,
    /// Most files (directories are not counted).
    pub max_entries: usize,
}

/// What an archive declares it unpacks to, checked against the limits before anything is
/// written: the free-space check uses `unpacked_bytes`, and unpacking then holds the archive
/// to it (declarations lie: every entry is cut off one byte past its declared size).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Declared {
    /// Regular files in the archive.
    pub entries: usize,
    /// Sum of the files' declared sizes.
    pub unpacked_bytes: u64,
    /// Size of the archive file itself.
    pub archive_bytes: u64,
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

/// Adds up declared entries against the limits: the count, the total, and the compression
/// ratio of the whole archive (many small entries of zeros are as much a bomb as one big one).
struct Tally {
    limits: ArchiveLimits,
    archive_bytes: u64,
    entries: usize,
    unpacked_bytes: u64,
}

impl Tally {
    fn new(limits: ArchiveLimits, archive_bytes: u64) -> Self {
        Tally {
            limits,
            archive_bytes,
            entries: 0,
            unpacked_bytes: 0,
        }
    }

    /// Counts one file of `size` declared bytes.
    fn add(&mut self, size: u64) -> Result<(), ArchiveRefusal> {
        self.entries += 1;
        if self.entries > self.limits.max_entries {
            return Err(refuse(
                "",
                format!("more than {} entries", self.limits.max_entries),
            ));
        }
        self.unpacked_bytes = self.unpacked_bytes.saturating_add(size);
        if self.unpacked_bytes > self.limits.max_total_bytes {
            return Err(refuse(
                "",
                format!("unpacks to more than {} bytes", self.limits.max_total_bytes),
            ));
        }
        Ok(())
    }

    /// The whole archive's ratio, once every entry is counted.
    fn finish(self) -> Result<Declared, ArchiveRefusal> {
        if self.unpacked_bytes > RATIO_FREE_BYTES
            && self.unpacked_bytes / self.archive_bytes.max(1) > MAX_COMPRESSION_RATIO
        {
            return Err(refuse(
                "",
                format!(
                    "unpacks to {} bytes from {}: compressed suspiciously well (a zip bomb?)",
                    self.unpacked_bytes, self.archive_bytes
                ),
            ));
        }
        Ok(Declared {
            entries: self.entries,
            unpacked_bytes: self.unpacked_bytes,
            archive_bytes: self.archive_bytes,
        })
    }
}

/// Unpacked bytes below which an archive's ratio is not checked (a few small text files
/// compress well and harm nobody).
const RATIO_FREE_BYTES: u64 = 1 << 20;

/// Checks every entry of an archive without writing anything (names, links, count, declared
/// total, compression ratio) and answers what it declares. Blocking.
pub fn declared(
    archive: &Path,
    kind: ArchiveKind,
    limits: ArchiveLimits,
) -> Result<Declared, ArchiveRefusal> {
    match kind {
        ArchiveKind::Zip => Ok(plan_zip(archive, limits)?.0),
        ArchiveKind::Tar => plan_tar(archive, limits),
    }
}

/// Unpacks an archive into `out` (an empty folder) after checking every entry (see
/// [`declared`]), answering the files with their sizes and SHA-256. While writing, no entry
/// may exceed its declared size, so the total stays within the declared total. One top-level
/// folder shared by every entry (as `tar -c capture/` makes) is stripped. Blocking: call from
/// `spawn_blocking`.
pub fn unpack(
    archive: &Path,
    kind: ArchiveKind,
    out: &Path,
    limits: ArchiveLimits,
) -> Result<Vec<Unpacked>, ArchiveRefusal> {
    let mut files = match kind {
        ArchiveKind::Zip => unpack_zip(archive, out, limits)?,
        ArchiveKind::Tar => {
            let declared = plan_tar(archive, limits)?;
            unpack_tar(archive, out, declared)?
        }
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
    if dest.exists() {
        return Err(refuse(name, "appears twice in the archive"));
    }
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(dest)
        .map_err(|e| refuse(name, format!("cannot unpack: {e}")))?;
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

fn archive_len(archive: &Path) -> Result<u64, ArchiveRefusal> {
    std::fs::metadata(archive)
        .map(|m| m.len())
        .map_err(|e| refuse("", format!("cannot read the archive: {e}")))
}

fn open_zip(
    archive: &Path,
) -> Result<zip::ZipArchive<std::io::BufReader<std::fs::File>>, ArchiveRefusal> {
    let file = std::fs::File::open(archive)
        .map_err(|e| refuse("", format!("cannot read the archive: {e}")))?;
    zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| refuse("", format!("not a readable zip: {e}")))
}

/// A zip entry to unpack: its index, normalised path and declared size.
type ZipPlanEntry = (usize, String, u64);

/// Checks a zip's central directory: answers what it declares and the files to unpack
/// (index, path, declared size).
fn plan_zip(
    archive: &Path,
    limits: ArchiveLimits,
) -> Result<(Declared, Vec<ZipPlanEntry>), ArchiveRefusal> {
    let mut zip = open_zip(archive)?;
    if zip.len() > limits.max_entries.saturating_mul(2).saturating_add(16) {
        // Directories are not counted, but a directory per file is the most a capture has.
        return Err(refuse(
            "",
            format!("more than {} entries", limits.max_entries),
        ));
    }
    let mut tally = Tally::new(limits, archive_len(archive)?);
    let mut plan = Vec::new();
    for index in 0..zip.len() {
        let entry = zip
            .by_index_raw(index)
            .map_err(|e| refuse("", format!("corrupt zip entry {index}: {e}")))?;
        let raw_name = entry
            .name()
            .map_err(|e| refuse("", format!("zip entry {index} has a bad name: {e}")))?
            .into_owned();
        if entry.is_symlink() {
            return Err(refuse(
                raw_name,
                "links are not allowed in a capture archive",
            ));
        }
        if entry.is_dir() {
            continue;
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
        tally.add(size)?;
        plan.push((index, path, size));
    }
    Ok((tally.finish()?, plan))
}

/// The files unpacked so far, held to what the archive declared: an archive whose entries
/// write more bytes than its headers sum to is refused as it unpacks, not after.
struct Unpacking {
    declared_bytes: u64,
    written_total: u64,
    files: Vec<Unpacked>,
}

impl Unpacking {
    fn new(declared: Declared) -> Self {
        Unpacking {
            declared_bytes: declared.unpacked_bytes,
            written_total: 0,
            files: Vec::new(),
        }
    }

    fn push(
        &mut self,
        path: String,
        file: PathBuf,
        size: u64,
        sha256: String,
    ) -> Result<(), ArchiveRefusal> {
        self.written_total += size;
        if self.written_total > self.declared_bytes {
            return Err(refuse("", "unpacks to more than it declares"));
        }
        self.files.push(Unpacked {
            path,
            file,
            size,
            sha256,
        });
        Ok(())
    }
}

fn unpack_zip(
    archive: &Path,
    out: &Path,
    limits: ArchiveLimits,
) -> Result<Vec<Unpacked>, ArchiveRefusal> {
    let (declared, plan) = plan_zip(archive, limits)?;
    let mut zip = open_zip(archive)?;
    let mut unpacked = Unpacking::new(declared);
    for (index, path, size) in plan {
        let mut entry = zip
            .by_index(index)
            .map_err(|e| refuse(&path, format!("cannot read the entry: {e}")))?;
        let dest = out.join(&path);
        let (written, sha256) = copy_checked(&mut entry, &dest, size, &path)?;
        unpacked.push(path, dest, written, sha256)?;
    }
    Ok(unpacked.files)
}

fn open_tar(
    archive: &Path,
) -> Result<tar::Archive<std::io::BufReader<std::fs::File>>, ArchiveRefusal> {
    let file = std::fs::File::open(archive)
        .map_err(|e| refuse("", format!("cannot read the archive: {e}")))?;
    Ok(tar::Archive::new(std::io::BufReader::new(file)))
}

/// Whether a tar entry is skipped (directories and pax headers); a refusal for anything but
/// a regular file (links, devices, sparse files).
fn tar_entry_kind(
    entry: &tar::Entry<'_, std::io::BufReader<std::fs::File>>,
    raw_name: &str,
) -> Result<bool, ArchiveRefusal> {
    let kind = entry.header().entry_type();
    if kind.is_dir() || kind.is_pax_global_extensions() || kind.is_pax_local_extensions() {
        return Ok(true);
    }
    if !kind.is_file() {
        return Err(refuse(
            raw_name,
            "only regular files are allowed in a capture archive",
        ));
    }
    Ok(false)
}

/// Reads a tar's headers (seeking past the contents) and answers what it declares.
fn plan_tar(archive: &Path, limits: ArchiveLimits) -> Result<Declared, ArchiveRefusal> {
    let mut tally = Tally::new(limits, archive_len(archive)?);
    let mut tar = open_tar(archive)?;
    let entries = tar
        .entries_with_seek()
        .map_err(|e| refuse("", format!("not a readable tar: {e}")))?;
    for entry in entries {
        let entry = entry.map_err(|e| refuse("", format!("corrupt tar entry: {e}")))?;
        let raw_name = String::from_utf8_lossy(&entry.path_bytes()).into_owned();
        if tar_entry_kind(&entry, &raw_name)? {
            continue;
        }
        check_path(&raw_name).map_err(|m| refuse(&raw_name, m.to_string()))?;
        tally.add(entry.size())?;
    }
    tally.finish()
}

fn unpack_tar(
    archive: &Path,
    out: &Path,
    declared: Declared,
) -> Result<Vec<Unpacked>, ArchiveRefusal> {
    let mut tar = open_tar(archive)?;
    let entries = tar
        .entries()
        .map_err(|e| refuse("", format!("not a readable tar: {e}")))?;
    let mut count = 0usize;
    let mut unpacked = Unpacking::new(declared);
    for entry in entries {
        let mut entry = entry.map_err(|e| refuse("", format!("corrupt tar entry: {e}")))?;
        let raw_name = String::from_utf8_lossy(&entry.path_bytes()).into_owned();
        if tar_entry_kind(&entry, &raw_name)? {
            continue;
        }
        count += 1;
        if count > declared.entries {
            return Err(refuse("", "holds more entries than it declares"));
        }
        let path = check_path(&raw_name).map_err(|m| refuse(&raw_name, m.to_string()))?;
        let size = entry.size();
        let dest = out.join(&path);
        let (written, sha256) = copy_checked(&mut entry, &dest, size, &path)?;
        if written != size {
            return Err(refuse(&path, "is shorter than its header says"));
        }
        unpacked.push(path, dest, written, sha256)?;
    }
    Ok(unpacked.files)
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

    fn zip_with(entries: &[(&str, &[u8])]) -> tempfile::NamedTempFile {
        let file = tempfile::NamedTempFile::new().unwrap();
        let mut writer = zip::ZipWriter::new(file.reopen().unwrap());
        let options = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated);
        for (name, data) in entries {
            writer.start_file(*name, options).unwrap();
            writer.write_all(data).unwrap();
        }
        writer.finish().unwrap();
        file
    }

    const ROOMY: ArchiveLimits = ArchiveLimits {
        max_total_bytes: 1 << 30,
        max_entries: 1000,
    };

    fn is_empty_dir(path: &Path) -> bool {
        std::fs::read_dir(path).map_or(true, |mut d| d.next().is_none())
    }

    #[test]
    fn many_small_entries_of_zeros_are_a_bomb_too() {
        // 64 entries of 1 MiB of zeros: no entry is over 1 MiB, the whole is ≈ 1000:1.
        let zeros = vec![0u8; 1 << 20];
        let names: Vec<String> = (0..64).map(|i| format!("frames/{i:03}.jpg")).collect();
        let entries: Vec<(&str, &[u8])> = names
            .iter()
            .map(|n| (n.as_str(), zeros.as_slice()))
            .collect();
        let archive = zip_with(&entries);
        assert!(std::fs::metadata(archive.path()).unwrap().len() < 200 << 10);
        let refusal = declared(archive.path(), ArchiveKind::Zip, ROOMY).unwrap_err();
        assert!(
            refusal.problems[0].message.contains("zip bomb"),
            "{refusal:?}"
        );
        let out = tempfile::tempdir().unwrap();
        assert!(unpack(archive.path(), ArchiveKind::Zip, out.path(), ROOMY).is_err());
        assert!(
            is_empty_dir(out.path()),
            "nothing is written before the check"
        );
        // The same files with incompressible content pass and are declared in full.
        let noise: Vec<Vec<u8>> = (0..64u64)
            .map(|seed| {
                let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
                (0..(16 << 10))
                    .map(|_| {
                        state ^= state << 13;
                        state ^= state >> 7;
                        state ^= state << 17;
                        (state >> 24) as u8
                    })
                    .collect()
            })
            .collect();
        let entries: Vec<(&str, &[u8])> = names
            .iter()
            .zip(&noise)
            .map(|(n, d)| (n.as_str(), d.as_slice()))
            .collect();
        let archive = zip_with(&entries);
        let found = declared(archive.path(), ArchiveKind::Zip, ROOMY).unwrap();
        assert_eq!((found.entries, found.unpacked_bytes), (64, 64 * (16 << 10)));
    }

    #[test]
    fn entry_count_and_total_are_bounded_for_zip_and_tar() {
        let small = ArchiveLimits {
            max_total_bytes: 1000,
            max_entries: 5,
        };
        let names: Vec<String> = (0..6).map(|i| format!("f{i}")).collect();
        let entries: Vec<(&str, &[u8])> = names.iter().map(|n| (n.as_str(), &b"x"[..])).collect();
        let out = tempfile::tempdir().unwrap();
        for (kind, archive) in [
            (ArchiveKind::Zip, zip_with(&entries)),
            (ArchiveKind::Tar, tar_with(&entries)),
        ] {
            let refusal = declared(archive.path(), kind, small).unwrap_err();
            assert!(
                refusal.problems[0].message.contains("more than 5 entries"),
                "{kind:?}"
            );
            assert!(unpack(archive.path(), kind, out.path(), small).is_err());
        }
        let big = vec![7u8; 600];
        let two: [(&str, &[u8]); 2] = [("a", &big), ("b", &big)];
        for (kind, archive) in [
            (ArchiveKind::Zip, zip_with(&two)),
            (ArchiveKind::Tar, tar_with(&two)),
        ] {
            let refusal = declared(archive.path(), kind, small).unwrap_err();
            assert!(
                refusal.problems[0].message.contains("more than 1000 bytes"),
                "{kind:?}: {refusal:?}"
            );
        }
        assert!(is_empty_dir(out.path()));
    }

    #[test]
    fn a_tar_whose_header_lies_about_its_size_is_refused() {
        // A header claiming 1 GiB with 10 bytes of data behind it (a truncated or forged tar).
        let file = tempfile::NamedTempFile::new().unwrap();
        let mut header = tar::Header::new_gnu();
        header.set_path("scan.e57").unwrap();
        header.set_size(1 << 30);
        header.set_mode(0o644);
        header.set_entry_type(tar::EntryType::Regular);
        header.set_cksum();
        let mut bytes = header.as_bytes().to_vec();
        bytes.extend_from_slice(&[1u8; 512]);
        std::fs::write(file.path(), &bytes).unwrap();
        let out = tempfile::tempdir().unwrap();
        let unpacked = unpack(file.path(), ArchiveKind::Tar, out.path(), ROOMY);
        assert!(unpacked.is_err(), "{unpacked:?}");
        // Sparse and device entries are not regular files.
        let file = tempfile::NamedTempFile::new().unwrap();
        let mut builder = tar::Builder::new(file.reopen().unwrap());
        let mut header = tar::Header::new_gnu();
        header.set_path("scan.e57").unwrap();
        header.set_size(0);
        header.set_entry_type(tar::EntryType::GNUSparse);
        header.set_cksum();
        builder.append(&header, &[][..]).unwrap();
        builder.finish().unwrap();
        let out = tempfile::tempdir().unwrap();
        assert!(unpack(file.path(), ArchiveKind::Tar, out.path(), ROOMY).is_err());
        assert!(is_empty_dir(out.path()));
    }

    #[test]
    fn traversal_absolute_and_link_names_are_refused_in_zip_and_tar() {
        for name in [
            "../evil",
            "a/../../evil",
            "/etc/evil",
            "a\\..\\evil",
            "c:/evil",
        ] {
            for (kind, archive) in [
                (ArchiveKind::Zip, zip_with(&[(name, b"x")])),
                (ArchiveKind::Tar, tar_with(&[(name, b"x")])),
            ] {
                let out = tempfile::tempdir().unwrap();
                let refusal = unpack(archive.path(), kind, out.path(), ROOMY).unwrap_err();
                assert_eq!(refusal.problems[0].path, name, "{kind:?}");
                assert!(is_empty_dir(out.path()), "{kind:?} {name}");
            }
        }
        // A zip symlink entry.
        let file = tempfile::NamedTempFile::new().unwrap();
        {
            let mut writer = zip::ZipWriter::new(file.reopen().unwrap());
            writer
                .add_symlink(
                    "scan.e57",
                    "/etc/passwd",
                    zip::write::SimpleFileOptions::default(),
                )
                .unwrap();
            writer.finish().unwrap();
        }
        let refusal = declared(file.path(), ArchiveKind::Zip, ROOMY).unwrap_err();
        assert!(refusal.problems[0].message.contains("links"), "{refusal:?}");
        // Tar symlinks and hard links.
        for kind in [tar::EntryType::Symlink, tar::EntryType::Link] {
            let file = tempfile::NamedTempFile::new().unwrap();
            let mut builder = tar::Builder::new(file.reopen().unwrap());
            let mut header = tar::Header::new_gnu();
            header.set_path("scan.e57").unwrap();
            header.set_link_name("/etc/passwd").unwrap();
            header.set_size(0);
            header.set_entry_type(kind);
            header.set_cksum();
            builder.append(&header, &[][..]).unwrap();
            builder.finish().unwrap();
            let refusal = declared(file.path(), ArchiveKind::Tar, ROOMY).unwrap_err();
            assert!(
                refusal.problems[0].message.contains("regular files"),
                "{kind:?}"
            );
        }
        // The same name twice.
        let archive = tar_with(&[("rig.json", b"{}"), ("./rig.json", b"{}")]);
        let out = tempfile::tempdir().unwrap();
        let refusal = unpack(archive.path(), ArchiveKind::Tar, out.path(), ROOMY).unwrap_err();
        assert!(refusal.problems[0].message.contains("twice"), "{refusal:?}");
    }
}
