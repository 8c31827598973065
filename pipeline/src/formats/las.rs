//! LAS and LAZ: reading any point format (0–10) into one [`Scan`] and writing LAS 1.4 files,
//! through the `las` crate (LAZ through its `laz` feature).
//!
//! Reading streams the points in chunks straight into the scan's columns, so a file is never
//! held twice. The header's counts are checked against the file's length before anything is
//! allocated, because the crate sizes its buffers from the header.
//!
//! Conventions:
//! - intensity: LAS intensity is a 16-bit value (the spec asks writers to normalise to the
//!   full range), so it maps to [0, 1] as `i / 65535`;
//! - colour: LAS colour is 16-bit; when every channel value is ≤ 255 the file stores 8-bit
//!   colour in 16-bit fields (common) and values are kept, otherwise the top 8 bits are kept;
//! - gps_time: with "adjusted standard GPS time" (global encoding bit 0, mask 1) the stored
//!   value is GPS seconds − 1e9; the reader adds 1e9 back so `time_s` is absolute GPS seconds.
//!   GPS week time (seconds since the start of the GPS week) is kept as it is, with a warning:
//!   it is only meaningful within its week;
//! - time going backwards is not an error here: points keep file order (the capture loader
//!   sorts), the reader logs a warning and [`LasInfo::first_time_reversal`] reports it.
//!
//! The writer writes LAS 1.4 point format 7 (gps_time + RGB) when the scan has colour and
//! format 6 (gps_time) otherwise, with adjusted standard GPS time, intensity as
//! `round(i * 65535)`, colour as `c * 257`, and a 0.1 mm coordinate scale.

use crate::error::{Error, Result};
use crate::scan::Scan;
use las::{Builder, GpsTimeType, Point, Transform, Vector, Version};
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::Path;

/// Offset between adjusted standard GPS time (what the file stores) and GPS seconds.
pub const ADJUSTED_STANDARD_OFFSET_S: f64 = 1e9;

/// Coordinate resolution the writer keeps.
pub const WRITE_SCALE_M: f64 = 1e-4;

/// Points decoded per chunk while streaming.
const CHUNK_POINTS: u64 = 1 << 16;

/// A LAZ point takes at least this fraction of a byte: bounds a header's point count by the
/// compressed size (real files need 1–10 bytes a point; the factor is generous).
const MAX_LAZ_POINTS_PER_BYTE: u64 = 64;

/// Size of a LAS VLR header (the smallest a VLR can be).
const VLR_HEADER_LEN: u64 = 54;

/// Size of a LAS 1.4 EVLR header.
const EVLR_HEADER_LEN: u64 = 60;

/// What a LAS file's header said, beside its points.
#[derive(Debug, Clone, PartialEq)]
pub struct LasInfo {
    /// LAS version (major, minor).
    pub version: (u8, u8),
    /// Point data record format, 0–10.
    pub point_format: u8,
    /// Whether the points are LAZ-compressed.
    pub compressed: bool,
    /// Number of points the header declares (and the reader read).
    pub number_of_points: u64,
    /// How gps_time is encoded, if the format has it.
    pub time_kind: Option<GpsTimeKind>,
    /// Index of the first point whose time is earlier than its predecessor's.
    pub first_time_reversal: Option<usize>,
}

/// The two meanings of a LAS gps_time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GpsTimeKind {
    /// Seconds since the start of the GPS week: kept as is, relative to an unknown week.
    Week,
    /// GPS seconds − 1e9 in the file; converted to absolute GPS seconds on reading.
    AdjustedStandard,
}

/// Reads a LAS or LAZ file as one scan named after the file stem.
pub fn read(path: &Path) -> Result<Vec<Scan>> {
    read_with_info(path).map(|(scan, _)| vec![scan])
}

/// Reads a LAS or LAZ file and what its header says.
pub fn read_with_info(path: &Path) -> Result<(Scan, LasInfo)> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    read_from_reader_with_info(BufReader::new(file), path)
}

/// Reads LAS or LAZ data from any seekable reader; `name` names it in errors. The reader must
/// be `'static + Send + Sync` because the `las` crate boxes it.
pub fn read_from_reader<R>(reader: R, name: &Path) -> Result<Vec<Scan>>
where
    R: Read + Seek + Send + Sync + 'static,
{
    read_from_reader_with_info(reader, name).map(|(scan, _)| vec![scan])
}

/// Like [`read_from_reader`], also returning the header facts.
pub fn read_from_reader_with_info<R>(mut reader: R, name: &Path) -> Result<(Scan, LasInfo)>
where
    R: Read + Seek + Send + Sync + 'static,
{
    let io = |e: std::io::Error| Error::io(name, e);
    let file_len = reader.seek(SeekFrom::End(0)).map_err(io)?;
    reader.seek(SeekFrom::Start(0)).map_err(io)?;
    let raw = las::raw::Header::read_from(&mut reader)
        .map_err(|e| Error::invalid(name, format!("not a readable LAS header: {e}")))?;
    check_header_sizes(&raw, &mut reader, file_len, name)?;
    reader.seek(SeekFrom::Start(0)).map_err(io)?;

    let mut las_reader = guarded(name, "not a readable LAS file", || las::Reader::new(reader))?;
    let header = las_reader.header().clone();
    let format = *header.point_format();
    let n_points = header.number_of_points();
    let n = usize::try_from(n_points)
        .map_err(|_| Error::invalid(name, format!("{n_points} points do not fit in memory")))?;
    let time_kind = format.has_gps_time.then(|| match header.gps_time_type() {
        GpsTimeType::Week => GpsTimeKind::Week,
        GpsTimeType::Standard => GpsTimeKind::AdjustedStandard,
    });
    // Uncompressed counts were checked against the file length; compressed ones only loosely,
    // so their columns grow as points actually decode.
    let capacity = if format.is_compressed {
        n.min(CHUNK_POINTS as usize)
    } else {
        n
    };

    let mut points = Vec::with_capacity(capacity);
    let mut intensity_raw: Vec<u16> = Vec::with_capacity(capacity);
    let mut time = format.has_gps_time.then(|| Vec::with_capacity(capacity));
    let mut rgb16: Option<Vec<[u16; 3]>> = format.has_color.then(|| Vec::with_capacity(capacity));
    let mut chunk = las::PointDataBuilder::new().for_header(&header).build();
    while points.len() < n {
        let what = format!(
            "point data truncated or corrupt after {} of {n} points",
            points.len()
        );
        let got = guarded(name, &what, || {
            las_reader.fill_points(CHUNK_POINTS, &mut chunk)
        })?;
        if got == 0 {
            return Err(Error::invalid(
                name,
                format!(
                    "point data ends after {} of the {n} points the header declares",
                    points.len()
                ),
            ));
        }
        points.extend(
            chunk
                .x()
                .zip(chunk.y())
                .zip(chunk.z())
                .map(|((x, y), z)| [x, y, z]),
        );
        intensity_raw.extend(chunk.intensity());
        if let (Some(t), Some(src)) = (time.as_mut(), chunk.gps_time()) {
            t.extend(src);
        }
        if let (Some(c), Some(src)) = (rgb16.as_mut(), chunk.rgb()) {
            c.extend(src.map(|(r, g, b)| [r, g, b]));
        }
    }
    drop(chunk);

    if let Some(t) = time.as_mut() {
        if let Some(i) = t.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(
                name,
                format!("point {i} has a non-finite gps_time {}", t[i]),
            ));
        }
        match time_kind {
            Some(GpsTimeKind::AdjustedStandard) => {
                t.iter_mut().for_each(|v| *v += ADJUSTED_STANDARD_OFFSET_S);
            }
            Some(GpsTimeKind::Week) if !t.is_empty() => tracing::warn!(
                file = %name.display(),
                "gps_time is GPS week time: seconds within an unknown GPS week, not absolute"
            ),
            _ => {}
        }
    }
    let intensity = intensity_raw
        .iter()
        .map(|&i| f32::from(i) / f32::from(u16::MAX))
        .collect();
    drop(intensity_raw);
    let color = rgb16.map(|c| {
        let eight_bit = c.iter().all(|p| p.iter().all(|&v| v <= 255));
        c.iter()
            .map(|p| p.map(|v| if eight_bit { v as u8 } else { (v >> 8) as u8 }))
            .collect()
    });

    let scan = Scan {
        name: scan_name(name),
        points,
        intensity: Some(intensity),
        time_s: time,
        color,
        ..Default::default()
    };
    scan.check_consistent()
        .map_err(|m| Error::invalid(name, m))?;
    let first_time_reversal = scan.first_time_reversal();
    if let Some(i) = first_time_reversal {
        tracing::warn!(
            file = %name.display(),
            point = i,
            "gps_time goes backwards: points are kept in file order (sort before use)"
        );
    }
    let version = header.version();
    let info = LasInfo {
        version: (version.major, version.minor),
        point_format: format.to_u8().unwrap_or(u8::MAX),
        compressed: format.is_compressed,
        number_of_points: n_points,
        time_kind,
        first_time_reversal,
    };
    Ok((scan, info))
}

/// Runs a call into the `las`/`laz` crates, turning a panic inside them into an error: the LAZ
/// decoder (laz 0.13) has `debug_assert!`s that fire on corrupt input in builds with debug
/// assertions (tests, dev builds, fuzzing) instead of returning an error. The panic hook still
/// prints the message; with `panic = "abort"` this guard cannot help.
fn guarded<T>(
    name: &Path,
    what: &str,
    call: impl FnOnce() -> std::result::Result<T, las::Error>,
) -> Result<T> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(call)) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(Error::invalid(name, format!("{what}: {e}"))),
        Err(_) => Err(Error::invalid(
            name,
            format!("{what}: the LAS/LAZ decoder failed on corrupt data"),
        )),
    }
}

/// The scan name for a file: its stem.
fn scan_name(name: &Path) -> String {
    name.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Rejects headers whose counts and offsets cannot fit in the file, before the `las` crate
/// allocates from them.
fn check_header_sizes<R: Read + Seek>(
    raw: &las::raw::Header,
    reader: &mut R,
    file_len: u64,
    name: &Path,
) -> Result<()> {
    let bad = |m: String| Error::invalid(name, m);
    if raw.header_size < raw.version.header_size() {
        return Err(bad(format!(
            "header size {} is smaller than LAS {} requires ({})",
            raw.header_size,
            raw.version,
            raw.version.header_size()
        )));
    }
    let n_vlrs = u64::from(raw.number_of_variable_length_records);
    if n_vlrs.saturating_mul(VLR_HEADER_LEN) > file_len {
        return Err(bad(format!(
            "header declares {n_vlrs} VLRs, more than a {file_len}-byte file can hold"
        )));
    }
    let legacy = u64::from(raw.number_of_point_records);
    let n_points = match raw.large_file {
        Some(lf) if legacy == 0 => lf.number_of_point_records,
        _ => legacy,
    };
    let offset = u64::from(raw.offset_to_point_data);
    if offset > file_len {
        return Err(bad(format!(
            "point data starts at byte {offset}, past the end of the {file_len}-byte file"
        )));
    }
    let available = file_len - offset;
    let compressed = raw.point_data_record_format & 0xC0 != 0;
    let record_len = u64::from(raw.point_data_record_length);
    if compressed {
        if n_points > available.saturating_mul(MAX_LAZ_POINTS_PER_BYTE) {
            return Err(bad(format!(
                "header declares {n_points} points, more than {available} compressed bytes can hold"
            )));
        }
        check_laz_chunk_table(reader, offset, file_len, name)?;
    } else {
        let needed = n_points.checked_mul(record_len);
        if needed.is_none_or(|b| b > available) {
            return Err(bad(format!(
                "truncated: header declares {n_points} points of {record_len} bytes, \
                 the file has {available} bytes of point data"
            )));
        }
    }
    if let Some(evlr) = raw.evlr
        && evlr.number_of_evlrs > 0
    {
        let start = evlr.start_of_first_evlr;
        if start
            .checked_add(EVLR_HEADER_LEN)
            .is_none_or(|e| e > file_len)
        {
            return Err(bad(format!(
                "first EVLR at byte {start} lies past the end of the {file_len}-byte file"
            )));
        }
        reader
            .seek(SeekFrom::Start(start + 20))
            .map_err(|e| Error::io(name, e))?;
        let mut len = [0u8; 8];
        reader
            .read_exact(&mut len)
            .map_err(|e| Error::io(name, e))?;
        let len = u64::from_le_bytes(len);
        if len > file_len - start - EVLR_HEADER_LEN {
            return Err(bad(format!(
                "EVLR at byte {start} declares {len} bytes, past the end of the file"
            )));
        }
    }
    Ok(())
}

/// Checks a LAZ chunk table's declared chunk count against the file length: the `laz` crate
/// reserves memory for every declared chunk before reading any.
fn check_laz_chunk_table<R: Read + Seek>(
    reader: &mut R,
    offset: u64,
    file_len: u64,
    name: &Path,
) -> Result<()> {
    let io = |e: std::io::Error| Error::io(name, e);
    if offset.saturating_add(8) > file_len {
        return Err(Error::invalid(
            name,
            "LAZ data too short for its chunk table offset",
        ));
    }
    reader.seek(SeekFrom::Start(offset)).map_err(io)?;
    let mut buf = [0u8; 8];
    reader.read_exact(&mut buf).map_err(io)?;
    let table = i64::from_le_bytes(buf);
    // -1 (or anything before the points) means "no table": the crate then rebuilds it.
    let Ok(table) = u64::try_from(table) else {
        return Ok(());
    };
    if table <= offset {
        return Ok(());
    }
    if table.saturating_add(8) > file_len {
        return Err(Error::invalid(
            name,
            format!(
                "LAZ chunk table at byte {table} lies past the end of the {file_len}-byte file"
            ),
        ));
    }
    reader.seek(SeekFrom::Start(table + 4)).map_err(io)?;
    let mut count = [0u8; 4];
    reader.read_exact(&mut count).map_err(io)?;
    let chunks = u64::from(u32::from_le_bytes(count));
    if chunks > (file_len - table).saturating_mul(8) {
        return Err(Error::invalid(
            name,
            format!("LAZ chunk table declares {chunks} chunks, more than the file can hold"),
        ));
    }
    Ok(())
}

/// Writes `scan` as LAS 1.4 (LAZ when `compressed`), atomically. Points are written as they
/// are (LAS has no scan pose: a non-identity pose is not stored, and a warning says so);
/// rows and columns are not stored either.
pub fn write(path: &Path, scan: &Scan, compressed: bool) -> Result<()> {
    scan.check_consistent()
        .map_err(|m| Error::invalid(path, format!("cannot write this scan: {m}")))?;
    if scan.pose != nalgebra::Isometry3::identity() {
        tracing::warn!(file = %path.display(), "LAS has no scan pose: the pose is not written");
    }
    let header = write_header(scan, compressed).map_err(|m| Error::invalid(path, m))?;
    let tmp = super::temporary_sibling(path);
    let result = write_points(&tmp, header, scan).and_then(|()| {
        std::fs::rename(&tmp, path).map_err(|e| format!("cannot rename into place: {e}"))
    });
    if let Err(m) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::invalid(path, format!("writing LAS failed: {m}")));
    }
    Ok(())
}

/// The header for a scan: version, point format, time type and coordinate transforms.
fn write_header(scan: &Scan, compressed: bool) -> std::result::Result<las::Header, String> {
    let mut builder = Builder::from((1, 4));
    builder.version = Version::new(1, 4);
    let format_number = if scan.color.is_some() { 7 } else { 6 };
    let mut format = las::point::Format::new(format_number).map_err(|e| e.to_string())?;
    format.is_compressed = compressed;
    builder.point_format = format;
    builder.gps_time_type = GpsTimeType::Standard;
    builder.generating_software = "flyscan".to_string();
    builder.transforms = Vector {
        x: axis_transform(scan, 0)?,
        y: axis_transform(scan, 1)?,
        z: axis_transform(scan, 2)?,
    };
    builder.into_header().map_err(|e| e.to_string())
}

/// Scale and offset for one axis: 0.1 mm around the middle of the data, coarser (by powers of
/// ten, with a warning) only when the extent does not fit in 32-bit integers at 0.1 mm.
pub(crate) fn axis_transform(scan: &Scan, axis: usize) -> std::result::Result<Transform, String> {
    let (lo, hi) = scan
        .points
        .iter()
        .map(|p| p[axis])
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        return Ok(Transform {
            scale: WRITE_SCALE_M,
            offset: 0.0,
        });
    }
    let offset = ((lo + hi) / 2.0).round();
    let half_extent = (hi - offset).max(offset - lo);
    let mut scale = WRITE_SCALE_M;
    // Keep a margin below i32::MAX for rounding.
    while half_extent / scale > 2.0e9 {
        scale *= 10.0;
    }
    if scale > WRITE_SCALE_M {
        tracing::warn!(
            axis,
            scale,
            "coordinate extent too large for 0.1 mm in LAS: using a coarser scale"
        );
    }
    Ok(Transform { scale, offset })
}

/// One point's attributes as flyscan's LAS-family writers store them (this file's and
/// [`super::copc`]'s), so both encode a scan the same way and [`read`] inverts both.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct StoredAttributes {
    /// `round(i * 65535)`, 0 without intensity.
    pub intensity: u16,
    /// Adjusted standard GPS time (GPS seconds − 1e9), 0 without time.
    pub gps_time: f64,
    /// Each 8-bit channel times 257 (full 16-bit range), when the scan has colour.
    pub rgb: Option<[u16; 3]>,
}

impl StoredAttributes {
    /// The stored attributes of point `i` of `scan` (which must be consistent).
    pub(crate) fn of(scan: &Scan, i: usize) -> StoredAttributes {
        StoredAttributes {
            intensity: scan.intensity.as_ref().map_or(0, |v| {
                (v[i].clamp(0.0, 1.0) * f32::from(u16::MAX)).round() as u16
            }),
            gps_time: scan
                .time_s
                .as_ref()
                .map_or(0.0, |t| t[i] - ADJUSTED_STANDARD_OFFSET_S),
            rgb: scan
                .color
                .as_ref()
                .map(|c| c[i].map(|v| u16::from(v) * 257)),
        }
    }
}

/// Streams the points into a new file at `tmp` and syncs it.
fn write_points(tmp: &Path, header: las::Header, scan: &Scan) -> std::result::Result<(), String> {
    let file = std::fs::File::create(tmp).map_err(|e| e.to_string())?;
    let mut writer = las::Writer::new(BufWriter::new(file), header).map_err(|e| e.to_string())?;
    for i in 0..scan.len() {
        let [x, y, z] = scan.points[i];
        let stored = StoredAttributes::of(scan, i);
        let color = stored
            .rgb
            .map(|[red, green, blue]| las::Color { red, green, blue });
        let point = Point {
            x,
            y,
            z,
            intensity: stored.intensity,
            return_number: 1,
            number_of_returns: 1,
            gps_time: Some(stored.gps_time),
            color,
            ..Default::default()
        };
        writer
            .write_point(point)
            .map_err(|e| format!("point {i}: {e}"))?;
    }
    let mut out = writer.into_inner().map_err(|e| e.to_string())?;
    out.flush().map_err(|e| e.to_string())?;
    let file = out.into_inner().map_err(|e| e.to_string())?;
    file.sync_all().map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_scan() -> Scan {
        Scan {
            name: "s".into(),
            points: vec![[1.23456, -2.5, 300.0001], [1000.0, 2000.0, -5.0]],
            intensity: Some(vec![0.0, 1.0]),
            time_s: Some(vec![1.7e9 + 0.123456, 1.7e9 + 0.123457]),
            color: Some(vec![[1, 2, 3], [255, 128, 0]]),
            ..Default::default()
        }
    }

    #[test]
    fn round_trip_keeps_values() {
        let dir = tempfile::tempdir().expect("tempdir");
        for compressed in [false, true] {
            let path = dir.path().join(if compressed { "a.laz" } else { "a.las" });
            let scan = sample_scan();
            write(&path, &scan, compressed).expect("write");
            let (back, info) = read_with_info(&path).expect("read");
            assert_eq!(info.point_format, 7);
            assert_eq!(info.compressed, compressed);
            assert_eq!(info.time_kind, Some(GpsTimeKind::AdjustedStandard));
            for (a, b) in scan.points.iter().zip(&back.points) {
                for k in 0..3 {
                    assert!((a[k] - b[k]).abs() <= 0.5e-4, "{a:?} vs {b:?}");
                }
            }
            assert_eq!(back.time_s, scan.time_s);
            assert_eq!(back.color, scan.color);
            assert_eq!(back.intensity, scan.intensity);
        }
    }

    #[test]
    fn garbage_is_rejected_cleanly() {
        let bad = |bytes: Vec<u8>| {
            read_from_reader(std::io::Cursor::new(bytes), Path::new("x.las"))
                .expect_err("must fail")
        };
        assert!(bad(vec![]).to_string().contains("x.las"));
        assert!(bad(b"LASF".to_vec()).to_string().contains("LAS header"));
        let mut bytes = Vec::new();
        let path = tempfile::tempdir().expect("tempdir");
        let file = path.path().join("t.las");
        write(&file, &sample_scan(), false).expect("write");
        bytes.extend(std::fs::read(&file).expect("read"));
        bytes.truncate(bytes.len() - 5);
        assert!(bad(bytes).to_string().contains("truncated"));
    }
}
