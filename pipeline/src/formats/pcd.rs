//! PCL's PCD point clouds (`DATA ascii`, `binary` and `binary_compressed`), read by hand: the
//! Rust PCD crates are unmaintained or pull in a derive framework for a 60-line header.
//! `binary_compressed` is LZF (the `lzf` crate), with the decompressed size bounded by the
//! header's point count before anything is allocated.
//!
//! Fields used: `x y z` (required), `intensity` (or `i`), `rgb`/`rgba` (a packed 0x00RRGGBB
//! stored as float or uint), time (`time`, `timestamp`, `t`, `gps_time`; seconds, kept as they
//! are). Other fields are skipped. PCD gives intensity no range: values already in [0, 1] stay,
//! otherwise they are divided by 255 when all are ≤ 255 (8-bit sensors), by 65535 when all are
//! ≤ 65535, and by their maximum beyond that. An organised cloud (`HEIGHT` > 1) stores missing
//! returns as NaN points: those are skipped and the others keep their row and column; in an
//! unorganised cloud a NaN point is an error. `VIEWPOINT tx ty tz qw qx qy qz` becomes the pose.

use crate::error::{Error, Result};
use crate::geometry::isometry_from_wxyz;
use crate::scan::Scan;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::Path;

/// Longest header or ascii data line accepted (bounds memory on garbage).
const MAX_LINE_BYTES: u64 = 1 << 16;

/// LZF expands at most about 88x (a 3-byte back-reference yields 264 bytes): bounds the
/// decompressed size a compressed block may declare.
const MAX_LZF_RATIO: u64 = 100;

/// Time field names accepted.
pub const TIME_NAMES: [&str; 4] = ["time", "timestamp", "t", "gps_time"];

/// How data follows the header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DataKind {
    Ascii,
    Binary,
    BinaryCompressed,
}

/// A field's storage type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FieldType {
    Signed,
    Unsigned,
    Float,
}

/// One declared field.
#[derive(Debug, Clone)]
struct Field {
    name: String,
    size: usize,
    kind: FieldType,
    count: usize,
    /// Byte offset within a binary record.
    offset: usize,
}

impl Field {
    /// The first element of this field in `record` (binary, little endian) as f64.
    fn read(&self, bytes: &[u8]) -> f64 {
        let b = &bytes[..self.size];
        match (self.kind, self.size) {
            (FieldType::Float, 4) => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            (FieldType::Float, 8) => {
                f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])
            }
            (FieldType::Signed, 1) => f64::from(b[0] as i8),
            (FieldType::Signed, 2) => f64::from(i16::from_le_bytes([b[0], b[1]])),
            (FieldType::Signed, 4) => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            (FieldType::Signed, 8) => {
                i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f64
            }
            (FieldType::Unsigned, 1) => f64::from(b[0]),
            (FieldType::Unsigned, 2) => f64::from(u16::from_le_bytes([b[0], b[1]])),
            (FieldType::Unsigned, 4) => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            (FieldType::Unsigned, 8) => {
                u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f64
            }
            // Sizes are checked when the header is parsed.
            _ => f64::NAN,
        }
    }

    /// A packed colour's bits (float or integer storage) from its first element.
    fn read_bits(&self, bytes: &[u8]) -> u32 {
        let b = &bytes[..self.size.min(4)];
        match b.len() {
            4 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            _ => 0,
        }
    }
}

/// The parsed header.
#[derive(Debug)]
struct Header {
    fields: Vec<Field>,
    width: u64,
    height: u64,
    points: u64,
    viewpoint: [f64; 7],
    data: DataKind,
    record_len: usize,
}

/// Which field plays which role.
#[derive(Debug, Default, Clone, Copy)]
struct Roles {
    x: usize,
    y: usize,
    z: usize,
    intensity: Option<usize>,
    rgb: Option<usize>,
    time: Option<usize>,
}

/// Reads a PCD file as one scan named after the file stem.
pub fn read(path: &Path) -> Result<Vec<Scan>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    read_from_reader(file, path)
}

/// Reads PCD data from any seekable reader; `name` names it in errors.
pub fn read_from_reader<R: Read + Seek>(mut reader: R, name: &Path) -> Result<Vec<Scan>> {
    let io = |e: std::io::Error| Error::io(name, e);
    let start = reader.stream_position().map_err(io)?;
    let end = reader.seek(SeekFrom::End(0)).map_err(io)?;
    reader.seek(SeekFrom::Start(start)).map_err(io)?;
    let mut input = BufReader::new(reader);
    let mut consumed = 0u64;
    let header = read_header(&mut input, &mut consumed).map_err(|m| Error::invalid(name, m))?;
    let remaining = end.saturating_sub(start).saturating_sub(consumed);
    let roles = roles(&header).map_err(|m| Error::invalid(name, m))?;
    let mut scan = match header.data {
        DataKind::Ascii => read_ascii(&mut input, &header, &roles, remaining),
        DataKind::Binary => read_binary(&mut input, &header, &roles, remaining),
        DataKind::BinaryCompressed => read_compressed(&mut input, &header, &roles, remaining),
    }
    .map_err(|m| Error::invalid(name, m))?;
    scan.name = name
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let v = header.viewpoint;
    if v.iter().any(|c| !c.is_finite()) || v[3..].iter().map(|c| c * c).sum::<f64>() < 1e-12 {
        return Err(Error::invalid(
            name,
            format!("VIEWPOINT {v:?} is not a pose"),
        ));
    }
    scan.pose = isometry_from_wxyz([v[3], v[4], v[5], v[6]], [v[0], v[1], v[2]]);
    scan.check_consistent()
        .map_err(|m| Error::invalid(name, m))?;
    Ok(vec![scan])
}

/// Reads one line of at most [`MAX_LINE_BYTES`], counting bytes; `None` at the end.
fn read_line<B: BufRead>(
    input: &mut B,
    buf: &mut String,
    consumed: &mut u64,
) -> std::result::Result<Option<()>, String> {
    buf.clear();
    let n = input
        .take(MAX_LINE_BYTES + 1)
        .read_line(buf)
        .map_err(|e| format!("unreadable line: {e}"))?;
    if n == 0 {
        return Ok(None);
    }
    *consumed += n as u64;
    if n as u64 > MAX_LINE_BYTES {
        return Err(format!("a line is longer than {MAX_LINE_BYTES} bytes"));
    }
    Ok(Some(()))
}

/// Parses the header up to and including the DATA line.
fn read_header<B: BufRead>(
    input: &mut B,
    consumed: &mut u64,
) -> std::result::Result<Header, String> {
    let mut names: Option<Vec<String>> = None;
    let mut sizes: Option<Vec<usize>> = None;
    let mut types: Option<Vec<FieldType>> = None;
    let mut counts: Option<Vec<usize>> = None;
    let (mut width, mut height, mut points) = (None, None, None);
    let mut viewpoint = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
    let mut line = String::new();
    let mut line_no = 0;
    let data = loop {
        line_no += 1;
        if read_line(input, &mut line, consumed)?.is_none() {
            return Err("truncated: no DATA line (not a PCD file?)".into());
        }
        let text = line.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let mut tokens = text.split_ascii_whitespace();
        let key = tokens.next().unwrap_or_default().to_ascii_uppercase();
        let rest: Vec<&str> = tokens.collect();
        let bad = |what: &str| format!("line {line_no}: bad {what} {:?}", rest.join(" "));
        let uint = |s: &&str| s.parse::<u64>();
        match key.as_str() {
            "VERSION" => {}
            "FIELDS" => names = Some(rest.iter().map(|s| s.to_string()).collect()),
            "SIZE" => {
                sizes = Some(
                    rest.iter()
                        .map(|s| s.parse::<usize>().ok().filter(|n| [1, 2, 4, 8].contains(n)))
                        .collect::<Option<_>>()
                        .ok_or_else(|| bad("SIZE"))?,
                )
            }
            "TYPE" => {
                types = Some(
                    rest.iter()
                        .map(|s| match *s {
                            "I" | "i" => Some(FieldType::Signed),
                            "U" | "u" => Some(FieldType::Unsigned),
                            "F" | "f" => Some(FieldType::Float),
                            _ => None,
                        })
                        .collect::<Option<_>>()
                        .ok_or_else(|| bad("TYPE"))?,
                )
            }
            "COUNT" => {
                counts = Some(
                    rest.iter()
                        .map(|s| {
                            s.parse::<usize>()
                                .ok()
                                .filter(|n| (1..=1 << 16).contains(n))
                        })
                        .collect::<Option<_>>()
                        .ok_or_else(|| bad("COUNT"))?,
                )
            }
            "WIDTH" => {
                width = Some(
                    rest.first()
                        .and_then(|s| uint(s).ok())
                        .ok_or_else(|| bad("WIDTH"))?,
                )
            }
            "HEIGHT" => {
                height = Some(
                    rest.first()
                        .and_then(|s| uint(s).ok())
                        .ok_or_else(|| bad("HEIGHT"))?,
                )
            }
            "POINTS" => {
                points = Some(
                    rest.first()
                        .and_then(|s| uint(s).ok())
                        .ok_or_else(|| bad("POINTS"))?,
                )
            }
            "VIEWPOINT" => {
                let v: Vec<f64> = rest
                    .iter()
                    .map(|s| s.parse::<f64>())
                    .collect::<std::result::Result<_, _>>()
                    .map_err(|_| bad("VIEWPOINT"))?;
                viewpoint = v.try_into().map_err(|_| bad("VIEWPOINT"))?;
            }
            "DATA" => {
                break match rest.first().map(|s| s.to_ascii_lowercase()).as_deref() {
                    Some("ascii") => DataKind::Ascii,
                    Some("binary") => DataKind::Binary,
                    Some("binary_compressed") => DataKind::BinaryCompressed,
                    _ => return Err(bad("DATA")),
                };
            }
            other => {
                return Err(format!(
                    "line {line_no}: unknown header key {other:?} (not a PCD file?)"
                ));
            }
        }
    };
    let names = names.ok_or("header has no FIELDS")?;
    let sizes = sizes.ok_or("header has no SIZE")?;
    let types = types.ok_or("header has no TYPE")?;
    let counts = counts.unwrap_or_else(|| vec![1; names.len()]);
    if sizes.len() != names.len() || types.len() != names.len() || counts.len() != names.len() {
        return Err(format!(
            "FIELDS ({}), SIZE ({}), TYPE ({}) and COUNT ({}) disagree in length",
            names.len(),
            sizes.len(),
            types.len(),
            counts.len()
        ));
    }
    let mut fields = Vec::with_capacity(names.len());
    let mut offset = 0usize;
    for (((name, size), kind), count) in names.into_iter().zip(sizes).zip(types).zip(counts) {
        if kind == FieldType::Float && size < 4 {
            return Err(format!("field {name} is a {size}-byte float"));
        }
        fields.push(Field {
            name,
            size,
            kind,
            count,
            offset,
        });
        offset += size * count;
    }
    let width = width.ok_or("header has no WIDTH")?;
    let height = height.unwrap_or(1);
    let points = match points {
        Some(p) => p,
        None => width
            .checked_mul(height)
            .ok_or("WIDTH x HEIGHT overflows")?,
    };
    if width.checked_mul(height) != Some(points) {
        return Err(format!(
            "WIDTH {width} x HEIGHT {height} disagrees with POINTS {points}"
        ));
    }
    Ok(Header {
        fields,
        width,
        height,
        points,
        viewpoint,
        data,
        record_len: offset,
    })
}

/// Finds the fields flyscan uses.
fn roles(h: &Header) -> std::result::Result<Roles, String> {
    let find = |names: &[&str]| {
        h.fields
            .iter()
            .position(|f| names.contains(&f.name.as_str()))
    };
    let need = |n: &str| find(&[n]).ok_or_else(|| format!("no {n} field"));
    let roles = Roles {
        x: need("x")?,
        y: need("y")?,
        z: need("z")?,
        intensity: find(&["intensity", "i"]),
        rgb: find(&["rgb", "rgba"]),
        time: find(&TIME_NAMES),
    };
    if let Some(c) = roles.rgb
        && h.fields[c].size != 4
    {
        return Err(format!(
            "packed colour field {} is {} bytes, expected 4",
            h.fields[c].name, h.fields[c].size
        ));
    }
    Ok(roles)
}

/// Columns being filled, with the organised-cloud bookkeeping.
struct Builder {
    scan: Scan,
    intensity: Option<Vec<f64>>,
    organised: bool,
    width: u64,
}

impl Builder {
    fn new(h: &Header, roles: &Roles, capacity: usize) -> Self {
        let organised = h.height > 1;
        Builder {
            scan: Scan {
                points: Vec::with_capacity(capacity),
                time_s: roles.time.map(|_| Vec::with_capacity(capacity)),
                color: roles.rgb.map(|_| Vec::with_capacity(capacity)),
                row: organised.then(|| Vec::with_capacity(capacity)),
                column: organised.then(|| Vec::with_capacity(capacity)),
                ..Default::default()
            },
            intensity: roles.intensity.map(|_| Vec::with_capacity(capacity)),
            organised,
            width: h.width,
        }
    }

    /// Adds point `k` from its values (or skips it as a missing return).
    fn push(&mut self, k: u64, p: [f64; 3], intensity: f64, time: f64, rgb: u32) {
        if self.organised && p.iter().all(|c| c.is_nan()) {
            return;
        }
        self.scan.points.push(p);
        if let Some(v) = self.intensity.as_mut() {
            v.push(intensity);
        }
        if let Some(v) = self.scan.time_s.as_mut() {
            v.push(time);
        }
        if let Some(v) = self.scan.color.as_mut() {
            v.push([(rgb >> 16) as u8, (rgb >> 8) as u8, rgb as u8]);
        }
        if let (Some(r), Some(c)) = (self.scan.row.as_mut(), self.scan.column.as_mut()) {
            // PCD is row-major: WIDTH points per row.
            r.push((k / self.width) as u32);
            c.push((k % self.width) as u32);
        }
    }

    fn finish(mut self) -> std::result::Result<Scan, String> {
        if let Some(v) = self.intensity {
            if let Some(i) = v.iter().position(|x| !x.is_finite() || *x < 0.0) {
                return Err(format!("point {i} has intensity {}", v[i]));
            }
            let hi = v.iter().copied().fold(0.0, f64::max);
            let scale = if hi <= 1.0 {
                1.0
            } else if hi <= 255.0 {
                255.0
            } else if hi <= 65535.0 {
                65535.0
            } else {
                hi
            };
            self.scan.intensity = Some(v.iter().map(|x| (x / scale) as f32).collect());
        }
        Ok(self.scan)
    }
}

/// Checks the declared point count against the bytes the data can hold.
fn check_count(
    h: &Header,
    remaining: u64,
    min_bytes_per_point: u64,
) -> std::result::Result<usize, String> {
    if h.points.saturating_mul(min_bytes_per_point.max(1)) > remaining {
        return Err(format!(
            "truncated: {} points of at least {min_bytes_per_point} bytes, {remaining} bytes of data",
            h.points
        ));
    }
    if h.height > 1 && (h.width > u64::from(u32::MAX) || h.height > u64::from(u32::MAX)) {
        return Err("organised cloud too large for 32-bit rows and columns".into());
    }
    usize::try_from(h.points).map_err(|_| "too many points".into())
}

fn read_ascii<B: BufRead>(
    input: &mut B,
    h: &Header,
    roles: &Roles,
    remaining: u64,
) -> std::result::Result<Scan, String> {
    let values: usize = h.fields.iter().map(|f| f.count).sum();
    let n = check_count(h, remaining, 2 * values as u64)?;
    // Index of each field's first value on a line.
    let mut first = Vec::with_capacity(h.fields.len());
    let mut at = 0;
    for f in &h.fields {
        first.push(at);
        at += f.count;
    }
    let mut b = Builder::new(h, roles, n);
    let mut line = String::new();
    let mut consumed = 0;
    let mut nums = Vec::with_capacity(values);
    let mut k = 0u64;
    while k < h.points {
        if read_line(input, &mut line, &mut consumed)?.is_none() {
            return Err(format!(
                "truncated: data ends after {k} of {} points",
                h.points
            ));
        }
        if line.trim().is_empty() {
            continue;
        }
        nums.clear();
        for t in line.split_ascii_whitespace() {
            nums.push(
                t.parse::<f64>()
                    .map_err(|_| format!("point {k}: {t:?} is not a number"))?,
            );
        }
        if nums.len() != values {
            return Err(format!(
                "point {k}: {} values, the header declares {values}",
                nums.len()
            ));
        }
        let get = |i: usize| nums[first[i]];
        let rgb = roles.rgb.map_or(0, |i| {
            let f = &h.fields[i];
            match f.kind {
                FieldType::Float => (get(i) as f32).to_bits(),
                _ => get(i) as u32,
            }
        });
        b.push(
            k,
            [get(roles.x), get(roles.y), get(roles.z)],
            roles.intensity.map_or(0.0, get),
            roles.time.map_or(0.0, get),
            rgb,
        );
        k += 1;
    }
    b.finish()
}

fn read_binary<B: BufRead>(
    input: &mut B,
    h: &Header,
    roles: &Roles,
    remaining: u64,
) -> std::result::Result<Scan, String> {
    let n = check_count(h, remaining, h.record_len as u64)?;
    let mut b = Builder::new(h, roles, n);
    let mut record = vec![0u8; h.record_len];
    for k in 0..h.points {
        input
            .read_exact(&mut record)
            .map_err(|e| format!("truncated: point {k} of {}: {e}", h.points))?;
        let get = |i: usize| {
            let f = &h.fields[i];
            f.read(&record[f.offset..])
        };
        let rgb = roles.rgb.map_or(0, |i| {
            let f = &h.fields[i];
            f.read_bits(&record[f.offset..])
        });
        b.push(
            k,
            [get(roles.x), get(roles.y), get(roles.z)],
            roles.intensity.map_or(0.0, get),
            roles.time.map_or(0.0, get),
            rgb,
        );
    }
    b.finish()
}

fn read_compressed<B: BufRead>(
    input: &mut B,
    h: &Header,
    roles: &Roles,
    remaining: u64,
) -> std::result::Result<Scan, String> {
    let mut sizes = [0u8; 8];
    input
        .read_exact(&mut sizes)
        .map_err(|e| format!("truncated: no compressed block sizes: {e}"))?;
    let compressed = u64::from(u32::from_le_bytes([sizes[0], sizes[1], sizes[2], sizes[3]]));
    let uncompressed = u64::from(u32::from_le_bytes([sizes[4], sizes[5], sizes[6], sizes[7]]));
    let expected = h.points.checked_mul(h.record_len as u64);
    if expected != Some(uncompressed) {
        return Err(format!(
            "compressed block declares {uncompressed} bytes, {} points of {} bytes need {}",
            h.points,
            h.record_len,
            expected.map_or("more than 2^64".to_string(), |e| e.to_string())
        ));
    }
    if compressed > remaining.saturating_sub(8) {
        return Err(format!(
            "truncated: compressed block of {compressed} bytes, {} bytes follow",
            remaining.saturating_sub(8)
        ));
    }
    if uncompressed > compressed.saturating_mul(MAX_LZF_RATIO) {
        return Err(format!(
            "compressed block of {compressed} bytes cannot expand to {uncompressed}"
        ));
    }
    let n = usize::try_from(h.points).map_err(|_| "too many points")?;
    if h.points == 0 {
        return Builder::new(h, roles, 0).finish();
    }
    let mut packed = vec![0u8; compressed as usize];
    input
        .read_exact(&mut packed)
        .map_err(|e| format!("truncated compressed block: {e}"))?;
    let data = lzf::decompress(&packed, uncompressed as usize)
        .map_err(|e| format!("corrupt compressed block: {e:?}"))?;
    drop(packed);
    if data.len() as u64 != uncompressed {
        return Err(format!(
            "compressed block expands to {} bytes, expected {uncompressed}",
            data.len()
        ));
    }
    // Decompressed data is column-major: each field's values for all points, in order.
    let mut starts = Vec::with_capacity(h.fields.len());
    let mut at = 0usize;
    for f in &h.fields {
        starts.push(at);
        at += f.size * f.count * n;
    }
    let mut b = Builder::new(h, roles, n);
    for k in 0..n {
        let get = |i: usize| {
            let f = &h.fields[i];
            f.read(&data[starts[i] + k * f.size * f.count..])
        };
        let rgb = roles.rgb.map_or(0, |i| {
            let f = &h.fields[i];
            f.read_bits(&data[starts[i] + k * f.size * f.count..])
        });
        b.push(
            k as u64,
            [get(roles.x), get(roles.y), get(roles.z)],
            roles.intensity.map_or(0.0, get),
            roles.time.map_or(0.0, get),
            rgb,
        );
    }
    b.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    fn header(data: &str, points: usize, height: usize) -> String {
        format!(
            "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity rgb time\nSIZE 4 4 4 4 4 8\n\
             TYPE F F F F F F\nCOUNT 1 1 1 1 1 1\nWIDTH {}\nHEIGHT {height}\n\
             VIEWPOINT 1 2 3 1 0 0 0\nPOINTS {points}\nDATA {data}\n",
            points / height
        )
    }

    /// LZF as literal runs only (valid LZF; `lzf::compress` refuses incompressible input).
    fn lzf_literals(data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        for run in data.chunks(32) {
            out.push((run.len() - 1) as u8);
            out.extend(run);
        }
        out
    }

    #[test]
    fn compressed_back_references_decode() {
        let mut soa = Vec::new();
        for f in 0..6 {
            for k in 0..500u32 {
                match f {
                    0..=4 => soa.extend(((k % 7) as f32).to_le_bytes()),
                    _ => soa.extend(1.7e9f64.to_le_bytes()),
                }
            }
        }
        let packed = lzf::compress(&soa).expect("compress");
        assert!(packed.len() < soa.len() / 4);
        let mut comp = header("binary_compressed", 500, 1).into_bytes();
        comp.extend((packed.len() as u32).to_le_bytes());
        comp.extend((soa.len() as u32).to_le_bytes());
        comp.extend(&packed);
        let s = read_bytes(comp).expect("compressed").remove(0);
        assert_eq!(s.len(), 500);
        assert_eq!(s.points[8], [1.0, 1.0, 1.0]);
        assert_eq!(s.time_s.as_ref().map(|t| t[499]), Some(1.7e9));
    }

    fn read_bytes(bytes: Vec<u8>) -> Result<Vec<Scan>> {
        read_from_reader(Cursor::new(bytes), Path::new("t.pcd"))
    }

    fn record(out: &mut Vec<u8>, p: [f32; 3], i: f32, rgb: u32, t: f64) {
        for c in p {
            out.extend(c.to_le_bytes());
        }
        out.extend(i.to_le_bytes());
        out.extend(f32::from_bits(rgb).to_le_bytes());
        out.extend(t.to_le_bytes());
    }

    #[test]
    fn binary_and_compressed_agree_with_ascii() {
        let pts = [
            ([1.0f32, 2.0, 3.0], 10.0f32, 0x00FF_8001u32, 1.7e9 + 0.5),
            ([4.0, 5.0, 6.0], 255.0, 0x0001_0203, 1.7e9 + 0.75),
        ];
        let mut bin = header("binary", 2, 1).into_bytes();
        for (p, i, c, t) in pts {
            record(&mut bin, p, i, c, t);
        }
        let a = read_bytes(bin).expect("binary").remove(0);
        assert_eq!(a.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(a.color, Some(vec![[255, 128, 1], [1, 2, 3]]));
        assert_eq!(a.time_s, Some(vec![1.7e9 + 0.5, 1.7e9 + 0.75]));
        assert_eq!(a.intensity, Some(vec![10.0 / 255.0, 1.0]));
        assert_eq!(
            a.pose.translation.vector,
            nalgebra::Vector3::new(1.0, 2.0, 3.0)
        );

        // Column-major layout for the compressed block.
        let mut soa = Vec::new();
        for f in 0..6 {
            for (p, i, c, t) in pts {
                match f {
                    0..=2 => soa.extend(p[f].to_le_bytes()),
                    3 => soa.extend(i.to_le_bytes()),
                    4 => soa.extend(f32::from_bits(c).to_le_bytes()),
                    _ => soa.extend(t.to_le_bytes()),
                }
            }
        }
        let packed = lzf_literals(&soa);
        let mut comp = header("binary_compressed", 2, 1).into_bytes();
        comp.extend((packed.len() as u32).to_le_bytes());
        comp.extend((soa.len() as u32).to_le_bytes());
        comp.extend(&packed);
        let b = read_bytes(comp).expect("compressed").remove(0);
        assert_eq!(a, b);

        let rgb_as_float = |c: u32| f32::from_bits(c);
        let text = format!(
            "{}1 2 3 10 {:e} 1700000000.5\n4 5 6 255 {:e} 1700000000.75\n",
            header("ascii", 2, 1),
            rgb_as_float(0x00FF_8001),
            rgb_as_float(0x0001_0203)
        );
        let c = read_bytes(text.into_bytes()).expect("ascii").remove(0);
        assert_eq!(a, c);
    }

    #[test]
    fn organised_nan_points_are_skipped() {
        let mut bin = header("binary", 4, 2).into_bytes();
        for k in 0..4 {
            let p = if k == 1 { [f32::NAN; 3] } else { [k as f32; 3] };
            record(&mut bin, p, 0.5, 0, 1.0);
        }
        let s = read_bytes(bin).expect("read").remove(0);
        assert_eq!(s.len(), 3);
        assert_eq!(s.row, Some(vec![0, 1, 1]));
        assert_eq!(s.column, Some(vec![0, 0, 1]));
    }

    #[test]
    fn bad_files_fail_cleanly() {
        let mut bin = header("binary", 1, 1).into_bytes();
        record(&mut bin, [f32::NAN, 0.0, 0.0], 0.0, 0, 0.0);
        assert!(
            read_bytes(bin)
                .expect_err("must fail")
                .to_string()
                .contains("point 0")
        );
        let short = header("binary", 1000, 1).into_bytes();
        assert!(
            read_bytes(short)
                .expect_err("must fail")
                .to_string()
                .contains("truncated")
        );
        let mut lie = header("binary_compressed", 1, 1).into_bytes();
        lie.extend(4u32.to_le_bytes());
        lie.extend(4_000_000u32.to_le_bytes());
        lie.extend([0u8; 4]);
        assert!(read_bytes(lie).is_err());
        assert!(read_bytes(b"hello\n".to_vec()).is_err());
        let mismatch = header("ascii", 2, 1).replace("POINTS 2", "POINTS 3");
        assert!(
            read_bytes(mismatch.into_bytes())
                .expect_err("must fail")
                .to_string()
                .contains("disagrees")
        );
    }
}
