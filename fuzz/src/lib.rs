//! The body of every fuzz target as a plain function over bytes, so that the same code runs
//! under libFuzzer (`cargo fuzz run <target>`, the files in fuzz_targets/) and in the replay
//! of the seed corpus that the test command runs on a stable toolchain (`tests/replay.rs`, or
//! `cargo run --bin <target> -- <files or folders>`). Each must return on any input: a panic
//! that escapes is a bug.

use std::io::Cursor;
use std::path::Path;

use flyscan_pipeline::formats::{e57 as e57_format, las as las_format, pcd as pcd_format};
use flyscan_pipeline::formats::{ply as ply_format, ptx as ptx_format};
use flyscan_pipeline::pose::{Camera, World};
use flyscan_pipeline::trajectory::Trajectory;

/// A target's name (as cargo-fuzz lists it) and its body.
pub type Target = (&'static str, fn(&[u8]));

/// Every target, by the name of its binary in fuzz_targets/.
pub const TARGETS: &[Target] = &[
    ("e57", e57),
    ("las", las),
    ("ply", ply),
    ("ptx", ptx),
    ("pcd", pcd),
    ("rig_json", rig_json),
    ("frames_csv", frames_csv),
    ("tum", tum),
    ("archive", archive),
    ("tus_headers", tus_headers),
    ("range", range),
];

/// The E57 reader on arbitrary bytes.
pub fn e57(data: &[u8]) {
    let _ = e57_format::read_from_reader(Cursor::new(data), Path::new("fuzz.e57"));
}

/// The LAS/LAZ reader on arbitrary bytes. The `las` crate boxes its reader (`'static`),
/// hence the owned copy. The laz decoder `debug_assert!`s on corrupt input; the reader
/// catches that panic and returns `Error::Invalid`.
pub fn las(data: &[u8]) {
    let _ = las_format::read_from_reader(Cursor::new(data.to_vec()), Path::new("fuzz.las"));
}

/// The PLY reader (ascii and binary) on arbitrary bytes.
pub fn ply(data: &[u8]) {
    let _ = ply_format::read_from_reader(Cursor::new(data), Path::new("fuzz.ply"));
}

/// The PTX reader, and the PTS reader beside it, on arbitrary bytes.
pub fn ptx(data: &[u8]) {
    let _ = ptx_format::read_from_reader(Cursor::new(data), Path::new("fuzz.ptx"));
    let _ = ptx_format::read_pts_from_reader(Cursor::new(data), Path::new("fuzz.pts"));
}

/// The PCD reader (ascii, binary, binary_compressed) on arbitrary bytes.
pub fn pcd(data: &[u8]) {
    let _ = pcd_format::read_from_reader(Cursor::new(data), Path::new("fuzz.pcd"));
}

/// rig.json parsing, and validation of whatever parses.
pub fn rig_json(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(rig) = serde_json::from_str::<flyscan_pipeline::rig::Rig>(text) {
        let _ = rig.validate();
    }
}

/// frames.csv parsing on arbitrary text.
pub fn frames_csv(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let _ = flyscan_pipeline::frames::parse_frames_csv(text, Path::new("fuzz.csv"), 0.01);
}

/// TUM trajectory parsing on arbitrary text, and interpolation on whatever parses.
pub fn tum(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(trajectory) = Trajectory::<World, Camera>::parse_tum(text, Path::new("fuzz.tum"))
        && let Some((t0, t1)) = trajectory.time_range()
    {
        let _ = trajectory.pose_at(0.5 * (t0 + t1));
        let _ = trajectory.pose_at_clamped(t1 + 1.0);
    }
}

/// Limits of the archive target: small, so a bomb is refused quickly.
const ARCHIVE_LIMITS: flyscan_capture_check::ArchiveLimits = flyscan_capture_check::ArchiveLimits {
    max_total_bytes: 8 << 20,
    max_entries: 256,
};

/// The server's archive checks (flyscan-capture-check) on arbitrary bytes, read as a zip and
/// as a tar whatever their magic: list (`declared`), and unpack what is accepted. What is
/// unpacked must be regular files inside the output folder, within the limits and no larger
/// than declared; anything else panics (a bug).
pub fn archive(data: &[u8]) {
    use flyscan_capture_check::{ArchiveKind, declared, sniff_archive, unpack};
    let Ok(dir) = tempfile::tempdir() else {
        return;
    };
    let file = dir.path().join("archive");
    let out = dir.path().join("out");
    if std::fs::write(&file, data).is_err() || std::fs::create_dir(&out).is_err() {
        return;
    }
    let _ = sniff_archive(&file);
    for kind in [ArchiveKind::Zip, ArchiveKind::Tar] {
        let Ok(plan) = declared(&file, kind, ARCHIVE_LIMITS) else {
            continue;
        };
        assert!(plan.entries <= ARCHIVE_LIMITS.max_entries);
        assert!(plan.unpacked_bytes <= ARCHIVE_LIMITS.max_total_bytes);
        let Ok(files) = unpack(&file, kind, &out, ARCHIVE_LIMITS) else {
            continue;
        };
        let total: u64 = files.iter().map(|f| f.size).sum();
        assert!(
            total <= plan.unpacked_bytes,
            "{total} > declared {}",
            plan.unpacked_bytes
        );
        for f in &files {
            assert!(f.file.starts_with(&out), "{} escapes", f.file.display());
            assert!(flyscan_layout::check_path(&f.path).is_ok(), "{:?}", f.path);
            let meta = std::fs::symlink_metadata(&f.file).expect("an unpacked file exists");
            assert!(meta.is_file(), "{} is not a regular file", f.file.display());
        }
        let _ = std::fs::remove_dir_all(&out);
        let _ = std::fs::create_dir(&out);
    }
}

/// The tus headers the server reads from any client: `Upload-Metadata` (decoded, and what
/// decodes must encode and decode back to itself), `Upload-Length` / `Upload-Offset`, and
/// `Upload-Checksum`; each line of the input is one header value.
pub fn tus_headers(data: &[u8]) {
    use flyscan_api::tus;
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    for line in std::iter::once(text).chain(text.lines()) {
        if let Ok(pairs) = tus::decode_metadata(line) {
            let again = tus::encode_metadata(pairs.iter().map(|(k, v)| (k.as_str(), v.as_str())));
            assert_eq!(
                tus::decode_metadata(&again).as_ref(),
                Ok(&pairs),
                "{line:?}"
            );
        }
        if tus::parse_byte_count(line).is_some() {
            assert!(line.trim().bytes().all(|b| b.is_ascii_digit()), "{line:?}");
        }
        let _ = tus::parse_checksum(line);
    }
}

/// `Range` headers of downloads: the first 8 bytes are the resource's size (little-endian;
/// shorter inputs use their length), the rest the header. A span must be non-empty and
/// inside the resource.
pub fn range(data: &[u8]) {
    let (size, header) = match data.split_first_chunk::<8>() {
        Some((head, rest)) => (u64::from_le_bytes(*head), rest),
        None => (data.len() as u64, data),
    };
    let Ok(text) = std::str::from_utf8(header) else {
        return;
    };
    for size in [size, size % 1024, 0] {
        if let Ok(Some(span)) = flyscan_api::range::parse_byte_range(text, size) {
            assert!(
                span.start < span.end && span.end <= size,
                "{text:?} of {size}: {span:?}"
            );
        }
    }
}

/// One input that made a target panic.
#[derive(Debug)]
pub struct Crash {
    pub target: &'static str,
    pub input: std::path::PathBuf,
    pub message: String,
}

/// Runs every file below `paths` (files or folders, walked recursively, in sorted order)
/// through each of `targets`, and returns the inputs that panicked. Panics a reader catches
/// itself (the laz decoder's) are silent; a panic's message is kept for the report.
///
/// # Errors
/// When a path cannot be read.
pub fn replay(targets: &[Target], paths: &[std::path::PathBuf]) -> std::io::Result<Replay> {
    let mut files = Vec::new();
    for path in paths {
        collect(path, &mut files)?;
    }
    files.sort();
    let previous = std::panic::take_hook();
    std::panic::set_hook(Box::new(|info| {
        LAST_PANIC.with(|p| *p.borrow_mut() = info.to_string());
    }));
    let mut crashes = Vec::new();
    let mut runs = 0;
    let mut read = Ok(());
    for file in &files {
        let data = match std::fs::read(file) {
            Ok(d) => d,
            Err(e) => {
                read = Err(e);
                break;
            }
        };
        for &(name, body) in targets {
            runs += 1;
            if std::panic::catch_unwind(|| body(&data)).is_err() {
                crashes.push(Crash {
                    target: name,
                    input: file.clone(),
                    message: LAST_PANIC.with(|p| p.borrow().clone()),
                });
            }
        }
    }
    std::panic::set_hook(previous);
    read.map(|()| Replay {
        files: files.len(),
        runs,
        crashes,
    })
}

/// What a replay did.
#[derive(Debug)]
pub struct Replay {
    /// Input files found.
    pub files: usize,
    /// Target runs (files times targets).
    pub runs: usize,
    /// Inputs that panicked.
    pub crashes: Vec<Crash>,
}

thread_local! {
    static LAST_PANIC: std::cell::RefCell<String> = const { std::cell::RefCell::new(String::new()) };
}

fn collect(path: &Path, out: &mut Vec<std::path::PathBuf>) -> std::io::Result<()> {
    if path.is_dir() {
        for entry in std::fs::read_dir(path)? {
            collect(&entry?.path(), out)?;
        }
    } else {
        out.push(path.to_path_buf());
    }
    Ok(())
}

/// The `main` of a target's binary on a stable toolchain (without `--cfg fuzzing`): replays
/// the files and folders given as arguments through the target named `name`, like
/// libFuzzer's own replay, and exits 1 on a panic.
pub fn replay_main(name: &str) {
    let paths: Vec<std::path::PathBuf> = std::env::args_os().skip(1).map(Into::into).collect();
    let targets: Vec<Target> = TARGETS.iter().copied().filter(|t| t.0 == name).collect();
    assert_eq!(targets.len(), 1, "no fuzz target named {name}");
    match replay(&targets, &paths) {
        Ok(r) if r.crashes.is_empty() => println!("{name}: {} inputs, no panic", r.files),
        Ok(r) => {
            for c in &r.crashes {
                eprintln!(
                    "{}: {} panicked: {}",
                    c.target,
                    c.input.display(),
                    c.message
                );
            }
            std::process::exit(1);
        }
        Err(e) => {
            eprintln!("{name}: {e}");
            std::process::exit(2);
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_panic_is_reported_with_its_target_input_and_message() {
        let dir = std::env::temp_dir().join(format!("flyscan-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        std::fs::write(dir.join("a"), b"fine").unwrap();
        std::fs::write(dir.join("sub/b"), b"boom").unwrap();
        fn picky(data: &[u8]) {
            assert!(data != b"boom", "picky saw boom");
        }
        let replay = super::replay(&[("picky", picky)], std::slice::from_ref(&dir)).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!((replay.files, replay.runs), (2, 2));
        assert_eq!(replay.crashes.len(), 1);
        let crash = &replay.crashes[0];
        assert_eq!(crash.target, "picky");
        assert!(crash.input.ends_with("sub/b"), "{:?}", crash.input);
        assert!(
            crash.message.contains("picky saw boom"),
            "{}",
            crash.message
        );
    }
}
