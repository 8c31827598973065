//! The hostile corpus, generated (never committed): each case is one valid tiny capture with
//! one file spoiled, or a capture archive built to hurt the unpacker. The generators write
//! the formats by hand, so that a header can lie about what follows it.

use std::io::Write;
use std::path::{Path, PathBuf};

/// What the service must do with a case.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Expect {
    /// Refused: a 4xx at creation, an invalid capture, or a failed job with its reason.
    Refused,
    /// Accepted by validation (the reader copes, e.g. sorts times that go backwards); a
    /// rectify job on it must then end cleanly (any end but a crash).
    Accepted,
}

/// How a case reaches the service.
pub enum Input {
    /// A capture folder, uploaded file by file.
    Folder(PathBuf),
    /// One archive upload of a capture (`.zip` or `.tar`).
    Archive(PathBuf),
}

/// One hostile input.
pub struct Case {
    pub name: &'static str,
    pub input: Input,
    pub expect: Expect,
}

/// A copy of the base capture (its first [`FRAMES`] frames) in `dir/<name>`, then `spoil`
/// run on it.
fn variant(
    base: &Path,
    dir: &Path,
    name: &'static str,
    expect: Expect,
    spoil: impl FnOnce(&Path),
) -> Case {
    variant_with_frames(base, dir, name, expect, FRAMES, spoil)
}

/// [`variant`] keeping `frames` frames.
fn variant_with_frames(
    base: &Path,
    dir: &Path,
    name: &'static str,
    expect: Expect,
    frames: usize,
    spoil: impl FnOnce(&Path),
) -> Case {
    let folder: String = name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    let out = dir.join(folder);
    copy_capture(base, &out, frames);
    spoil(&out);
    Case {
        name,
        input: Input::Folder(out),
        expect,
    }
}

/// Frames kept from the simulated capture (enough to validate, few to upload).
pub const FRAMES: usize = 4;

/// The simulated capture cut down to rig.json, scan.e57, frames.csv and its first `frames`
/// frames.
pub fn copy_capture(base: &Path, out: &Path, frames: usize) {
    std::fs::create_dir_all(out.join("frames")).expect("mkdir");
    for f in ["rig.json", "scan.e57"] {
        std::fs::copy(base.join(f), out.join(f)).expect("copy");
    }
    let csv = std::fs::read_to_string(base.join("frames.csv")).expect("frames.csv");
    let mut lines = csv.lines();
    let mut kept = vec![lines.next().expect("a header").to_owned()];
    for line in lines.take(frames) {
        let file = line.split(',').nth(1).expect("a file column");
        std::fs::copy(base.join(file), out.join(file)).expect("copy a frame");
        kept.push(line.to_owned());
    }
    std::fs::write(out.join("frames.csv"), kept.join("\n") + "\n").expect("write");
}

/// The span of the capture's frame times, a second wider each side (a replaced scan's times
/// cover it, so that a refusal is for the spoiled values, not a scan taken at another time).
fn frame_span(dir: &Path) -> (f64, f64) {
    let csv = std::fs::read_to_string(dir.join("frames.csv")).expect("frames.csv");
    let times: Vec<f64> = csv
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').nth(2)?.trim().parse().ok())
        .collect();
    let first = times.iter().copied().fold(f64::INFINITY, f64::min);
    let last = times.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (first - 1.0, last + 1.0)
}

fn replace_scan(dir: &Path, name: &str, bytes: &[u8]) {
    std::fs::remove_file(dir.join("scan.e57")).expect("remove the scan");
    std::fs::write(dir.join(name), bytes).expect("write the scan");
}

/// The first frame's file name in frames.csv.
fn first_frame(dir: &Path) -> (String, String) {
    let csv = std::fs::read_to_string(dir.join("frames.csv")).expect("csv");
    let first = csv
        .lines()
        .nth(1)
        .and_then(|row| row.split(',').nth(1))
        .expect("a frame row")
        .to_owned();
    (csv, first)
}

/// A LAS 1.2 header (point format 1) that declares `points` points; no points follow.
pub fn las_header(points: u32) -> Vec<u8> {
    let mut h = Vec::with_capacity(227);
    h.extend_from_slice(b"LASF");
    h.extend_from_slice(&[0; 4]); // file source id, global encoding
    h.extend_from_slice(&[0; 16]); // GUID
    h.extend_from_slice(&[1, 2]); // version 1.2
    h.extend_from_slice(&[0; 64]); // system identifier, generating software
    h.extend_from_slice(&[1, 0, 0xE6, 0x07]); // day 1 of 2022
    h.extend_from_slice(&227u16.to_le_bytes()); // header size
    h.extend_from_slice(&227u32.to_le_bytes()); // offset to points
    h.extend_from_slice(&0u32.to_le_bytes()); // VLRs
    h.push(1); // point format 1 (with GPS time)
    h.extend_from_slice(&28u16.to_le_bytes());
    h.extend_from_slice(&points.to_le_bytes());
    for _ in 0..5 {
        h.extend_from_slice(&0u32.to_le_bytes());
    }
    for v in [0.001f64, 0.001, 0.001, 0.0, 0.0, 0.0] {
        h.extend_from_slice(&v.to_le_bytes());
    }
    for v in [10.0f64, -10.0, 10.0, -10.0, 10.0, -10.0] {
        h.extend_from_slice(&v.to_le_bytes());
    }
    assert_eq!(h.len(), 227);
    h
}

/// CRC-32 (IEEE) of PNG chunks.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let mut body = kind.to_vec();
    body.extend_from_slice(data);
    out.extend_from_slice(&body);
    out.extend_from_slice(&crc32(&body).to_be_bytes());
}

/// A well-formed PNG header claiming `width` x `height` RGB, with a few bytes of image data.
pub fn png_claiming(width: u32, height: u32) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    png_chunk(&mut out, b"IHDR", &ihdr);
    // zlib, one stored block of 16 zero bytes (adler32 of zeros: 16 << 16 | 1).
    let mut idat = vec![0x78, 0x01, 0x01, 16, 0, !16u8, 0xFF];
    idat.extend_from_slice(&[0; 16]);
    idat.extend_from_slice(&((16u32 << 16) | 1).to_be_bytes());
    png_chunk(&mut out, b"IDAT", &idat);
    png_chunk(&mut out, b"IEND", &[]);
    out
}

/// A JPEG with its frame header (SOF0/1/2) rewritten to claim `width` x `height`.
pub fn jpeg_claiming(jpeg: &[u8], width: u16, height: u16) -> Vec<u8> {
    let mut out = jpeg.to_vec();
    let mut i = 2;
    while i + 9 < out.len() {
        if out[i] != 0xFF {
            i += 1;
            continue;
        }
        let marker = out[i + 1];
        let len = usize::from(u16::from_be_bytes([out[i + 2], out[i + 3]]));
        if matches!(marker, 0xC0..=0xC2) {
            out[i + 5..i + 7].copy_from_slice(&height.to_be_bytes());
            out[i + 7..i + 9].copy_from_slice(&width.to_be_bytes());
            return out;
        }
        i += 2 + len;
    }
    panic!("no frame header in the JPEG");
}

/// Every frame of a capture folder rewritten by `f`.
fn each_frame(dir: &Path, f: impl Fn(&[u8]) -> Vec<u8>) {
    for entry in std::fs::read_dir(dir.join("frames")).expect("frames") {
        let path = entry.expect("entry").path();
        let bytes = std::fs::read(&path).expect("read a frame");
        std::fs::write(&path, f(&bytes)).expect("write a frame");
    }
}

/// An ASCII PLY of `n` points with per-point `time`, from `row(i)` = "x y z t".
fn ascii_ply(n: usize, row: impl Fn(usize) -> String) -> Vec<u8> {
    let mut text = format!(
        "ply\nformat ascii 1.0\nelement vertex {n}\nproperty double x\nproperty double y\n\
         property double z\nproperty double time\nend_header\n"
    );
    for i in 0..n {
        text.push_str(&row(i));
        text.push('\n');
    }
    text.into_bytes()
}

/// The file-by-file cases: every format the service reads, spoiled.
pub fn folder_cases(base: &Path, dir: &Path) -> Vec<Case> {
    use Expect::*;
    let e57 = std::fs::read(base.join("scan.e57")).expect("scan.e57");
    let mut cases = vec![variant(
        base,
        dir,
        "control: the tiny capture as simulated",
        Accepted,
        |_| {},
    )];
    let e57_cases: [(&'static str, Vec<u8>); 4] = [
        ("e57: zero bytes", Vec::new()),
        ("e57: cut in half", e57[..e57.len() / 2].to_vec()),
        ("e57: wrong magic", {
            let mut b = e57.clone();
            b[..8].copy_from_slice(b"NOTASCAN");
            b
        }),
        ("e57: a page's CRC broken", {
            let mut b = e57.clone();
            let at = b.len() / 3;
            b[at] ^= 0x5A;
            b
        }),
    ];
    for (name, bytes) in e57_cases {
        cases.push(variant(base, dir, name, Refused, |d| {
            std::fs::write(d.join("scan.e57"), &bytes).expect("write")
        }));
    }
    cases.push(variant(
        base,
        dir,
        "las: header declares 4e9 points, none follow",
        Refused,
        |d| replace_scan(d, "scan.las", &las_header(u32::MAX)),
    ));
    cases.push(variant(
        base,
        dir,
        "laz: a LAS header and garbage named .laz",
        Refused,
        |d| {
            let mut b = las_header(1000);
            b.extend_from_slice(&[0x11; 100]);
            replace_scan(d, "scan.laz", &b)
        },
    ));
    cases.push(variant(
        base,
        dir,
        "ply: binary, declares 4e9 vertices",
        Refused,
        |d| {
            let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\n\
                property double x\nproperty double y\nproperty double z\nproperty double time\n\
                end_header\n"
                .to_vec();
            b.extend_from_slice(&[0; 64]);
            replace_scan(d, "scan.ply", &b)
        },
    ));
    cases.push(variant(
        base,
        dir,
        "ply: NaN and Inf coordinates (binary)",
        Refused,
        |d| {
            let (t0, t1) = frame_span(d);
            let n = 300;
            let mut b = format!(
                "ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty double x\n\
                 property double y\nproperty double z\nproperty double time\nend_header\n"
            )
            .into_bytes();
            for i in 0..n {
                let x = match i % 3 {
                    0 => f64::NAN,
                    1 => f64::INFINITY,
                    _ => i as f64 * 0.01,
                };
                for v in [x, 1.0, 2.0, t0 + (t1 - t0) * i as f64 / n as f64] {
                    b.extend_from_slice(&v.to_le_bytes());
                }
            }
            replace_scan(d, "scan.ply", &b)
        },
    ));
    cases.push(variant(
        base,
        dir,
        "ply: time goes backwards",
        Accepted,
        |d| {
            let (t0, t1) = frame_span(d);
            let b = ascii_ply(2000, |i| {
                let a = i as f64 * 0.01;
                format!(
                    "{} {} {} {}",
                    5.0 * a.cos(),
                    5.0 * a.sin(),
                    (i % 50) as f64 * 0.1 - 2.5,
                    t1 - (t1 - t0) * i as f64 / 2000.0
                )
            });
            replace_scan(d, "scan.ply", &b)
        },
    ));
    cases.push(variant(
        base,
        dir,
        "pcd: declares 4e9 points, binary",
        Refused,
        |d| {
            let mut b = b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n\
                COUNT 1 1 1\nWIDTH 4000000000\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n\
                POINTS 4000000000\nDATA binary\n"
                .to_vec();
            b.extend_from_slice(&[0; 48]);
            replace_scan(d, "scan.pcd", &b)
        },
    ));
    cases.push(variant(
        base,
        dir,
        "ptx: declares 100000 x 100000 points",
        Refused,
        |d| {
            let b = "100000\n100000\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n\
                     0 0 0 1\n1 2 3 0.5\n1 2 3 0.5\n";
            replace_scan(d, "scan.ptx", b.as_bytes())
        },
    ));
    // All the frames, so that they span the scan and a rectification gets to decode them.
    cases.push(variant_with_frames(
        base,
        dir,
        "jpeg frames claim 65000x32500 (rig without camera)",
        Accepted,
        usize::MAX,
        |d| {
            // Without a camera in rig.json the panorama's size is read from the frames:
            // every header agrees on a 2:1 size of 2.1 G pixels, which only decoding refuses.
            let rig: serde_json::Value =
                serde_json::from_slice(&std::fs::read(d.join("rig.json")).expect("rig"))
                    .expect("json");
            let mut rig = rig.as_object().expect("an object").clone();
            rig.remove("camera");
            std::fs::write(d.join("rig.json"), serde_json::to_vec(&rig).expect("json"))
                .expect("write");
            each_frame(d, |b| jpeg_claiming(b, 65000, 32500))
        },
    ));
    cases.push(variant(
        base,
        dir,
        "png frame claims 60000x60000",
        Refused,
        |d| {
            let (csv, first) = first_frame(d);
            std::fs::remove_file(d.join(&first)).expect("remove");
            let png = first.replace(".jpg", ".png");
            std::fs::write(d.join(&png), png_claiming(60000, 60000)).expect("write");
            std::fs::write(d.join("frames.csv"), csv.replacen(&first, &png, 1)).expect("write")
        },
    ));
    cases.push(variant(
        base,
        dir,
        "jpeg frame of zero bytes",
        Refused,
        |d| {
            let (_, first) = first_frame(d);
            std::fs::write(d.join(first), b"").expect("write")
        },
    ));
    cases.push(variant(
        base,
        dir,
        "rig.json with wrong types",
        Refused,
        |d| {
            std::fs::write(
                d.join("rig.json"),
                br#"{"extrinsic": {"rotation_wxyz": "identity", "translation_m": [0, "up", 0]}}"#,
            )
            .expect("write")
        },
    ));
    cases.push(variant(
        base,
        dir,
        "frames.csv names missing files",
        Refused,
        |d| {
            // A row after the last, in time, for a file that was never uploaded.
            let (mut csv, _) = first_frame(d);
            let last: f64 = csv
                .lines()
                .last()
                .and_then(|row| row.split(',').nth(2)?.trim().parse().ok())
                .expect("a time");
            csv.push_str(&format!("99,frames/999999.jpg,{},0.01\n", last + 0.0625));
            std::fs::write(d.join("frames.csv"), csv).expect("write")
        },
    ));
    cases
}

/// A zip of `entries` (name, bytes), deflated.
fn zip_of(path: &Path, entries: impl IntoIterator<Item = (String, Vec<u8>)>) {
    let file = std::fs::File::create(path).expect("create");
    let mut zip = zip::ZipWriter::new(file);
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .large_file(true);
    for (name, bytes) in entries {
        zip.start_file(name, options).expect("entry");
        zip.write_all(&bytes).expect("write");
    }
    zip.finish().expect("finish");
}

/// One regular file of a tar archive: its header and its data padded to 512 bytes.
fn tar_entry(out: &mut Vec<u8>, name: &str, data: &[u8]) {
    let mut h = tar::Header::new_gnu();
    h.set_path(name).expect("path");
    h.set_size(data.len() as u64);
    h.set_mode(0o644);
    h.set_cksum();
    out.extend_from_slice(h.as_bytes());
    out.extend_from_slice(data);
    out.resize(out.len().div_ceil(512) * 512, 0);
}

/// The capture's files as archive entries.
fn capture_entries(capture: &Path) -> Vec<(String, Vec<u8>)> {
    crate::harness::capture_files(capture)
        .into_iter()
        .map(|(rel, path)| (rel, std::fs::read(path).expect("read")))
        .collect()
}

/// A tar of the capture's files, then `tail` (a spoiled entry), with no end-of-archive
/// blocks unless `tail` has them.
fn tar_with(path: &Path, files: &[(String, Vec<u8>)], tail: &[u8]) {
    let mut bytes = Vec::new();
    for (name, data) in files {
        tar_entry(&mut bytes, name, data);
    }
    bytes.extend_from_slice(tail);
    std::fs::write(path, bytes).expect("write");
}

/// The archive cases: bombs, escaping names, links, lying headers.
pub fn archive_cases(base: &Path, dir: &Path) -> Vec<Case> {
    use Expect::*;
    let small = dir.join("archive-base");
    copy_capture(base, &small, FRAMES);
    let files = capture_entries(&small);
    let with = |extra: Vec<(String, Vec<u8>)>| {
        let mut all = files.clone();
        all.extend(extra);
        all
    };
    let mut cases = Vec::new();
    let mut add = |name: &'static str, file: &str, expect: Expect, make: &dyn Fn(&Path)| {
        let path = dir.join(file);
        make(&path);
        cases.push(Case {
            name,
            input: Input::Archive(path),
            expect,
        });
    };
    add(
        "zip: the capture (control)",
        "control.zip",
        Accepted,
        &|p| zip_of(p, files.clone()),
    );
    add(
        "zip bomb: one 1 GiB entry of zeros",
        "bomb-one.zip",
        Refused,
        &|p| {
            zip_of(
                p,
                with(vec![("frames/zeros.bin".into(), vec![0u8; 1 << 30])]),
            )
        },
    );
    add(
        "zip bomb: 20000 entries of 64 KiB zeros",
        "bomb-many.zip",
        Refused,
        &|p| {
            zip_of(
                p,
                with(
                    (0..20_000)
                        .map(|i| (format!("frames/pad{i:05}.bin"), vec![0u8; 64 << 10]))
                        .collect(),
                ),
            )
        },
    );
    add(
        "zip: an entry named ../../escape",
        "dotdot.zip",
        Refused,
        &|p| zip_of(p, with(vec![("../../escape.txt".into(), b"out".to_vec())])),
    );
    add(
        "zip: an absolute entry name",
        "absolute.zip",
        Refused,
        &|p| {
            zip_of(
                p,
                with(vec![("/etc/flyscan-escape".into(), b"out".to_vec())]),
            )
        },
    );
    add("zip: a path 300 folders deep", "deep.zip", Refused, &|p| {
        zip_of(
            p,
            with(vec![(
                format!("{}x.txt", "d/".repeat(300)),
                b"deep".to_vec(),
            )]),
        )
    });
    add(
        "zip: end record declares 65535 entries",
        "count.zip",
        Refused,
        &|p| {
            zip_of(p, files.clone());
            let mut bytes = std::fs::read(p).expect("read");
            let eocd = bytes
                .windows(4)
                .rposition(|w| w == b"PK\x05\x06")
                .expect("an end record");
            bytes[eocd + 8..eocd + 12].copy_from_slice(&[0xFF, 0xFF, 0xFF, 0xFF]);
            std::fs::write(p, bytes).expect("write")
        },
    );
    add(
        "tar: a symlink to /etc/passwd",
        "symlink.tar",
        Refused,
        &|p| {
            let mut h = tar::Header::new_gnu();
            h.set_path("frames/link.jpg").expect("path");
            h.set_link_name("/etc/passwd").expect("target");
            h.set_entry_type(tar::EntryType::Symlink);
            h.set_size(0);
            h.set_mode(0o777);
            h.set_cksum();
            let mut tail = h.as_bytes().to_vec();
            tail.extend_from_slice(&[0u8; 1024]);
            tar_with(p, &files, &tail)
        },
    );
    add(
        "tar: a header declaring a 1 TiB entry, cut off",
        "huge.tar",
        Refused,
        &|p| {
            let mut h = tar::Header::new_gnu();
            h.set_path("frames/huge.bin").expect("path");
            h.set_size(1 << 40);
            h.set_mode(0o644);
            h.set_cksum();
            let mut tail = h.as_bytes().to_vec();
            tail.extend_from_slice(&[0u8; 4096]);
            tar_with(p, &files, &tail)
        },
    );
    cases
}
