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
//! - The pose ([`Scan::pose`]) is the E57 scan pose (scan frame to file frame); points stay in
//!   the scan frame.
//!
//! Sizes the file states (XML length, record counts, blob lengths) are checked against the real
//! byte length before anything is allocated, so garbage input fails with [`Error::Invalid`]
//! rather than exhausting memory.

use crate::error::{Error, Result};
use crate::formats::temporary_sibling;
use crate::scan::Scan;
use ::e57::{
    E57Reader, E57Writer, PointCloud, Projection, Quaternion, Record, RecordDataType, RecordName,
    RecordValue, Transform, Translation,
};
use nalgebra::{Isometry3, Quaternion as NQuaternion, Translation3, UnitQuaternion};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::Path;

/// The page size of every E57 file the `e57` crate reads (the standard's default, 1 KiB).
const PAGE_SIZE: u64 = 1024;

/// Reads every scan of an E57 file (see the module documentation for the conventions).
pub fn read(path: &Path) -> Result<Vec<Scan>> {
    read_with_progress(path, None)
}

/// Like [`read`], calling `progress` with the fraction of records read so far (0 to 1), for
/// the CLI's progress bars on multi-million-point scans.
pub fn read_with_progress(path: &Path, progress: Option<&dyn Fn(f64)>) -> Result<Vec<Scan>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    read_from_reader_with_progress(
        std::io::BufReader::with_capacity(1 << 16, file),
        path,
        progress,
    )
}

/// Reads every scan from any seekable byte source; `name` is used in messages only. Never
/// panics, hangs or allocates more than a constant factor of the input's size on bad input.
pub fn read_from_reader<R: Read + Seek>(reader: R, name: &Path) -> Result<Vec<Scan>> {
    read_from_reader_with_progress(reader, name, None)
}

fn read_from_reader_with_progress<R: Read + Seek>(
    mut reader: R,
    name: &Path,
    progress: Option<&dyn Fn(f64)>,
) -> Result<Vec<Scan>> {
    let file_len = check_header(&mut reader, name)?;
    let mut e57 = E57Reader::new(reader).map_err(|e| e57_error(name, "cannot open E57", e))?;
    let clouds = e57.pointclouds();
    let total_records: u64 = clouds.iter().map(|pc| pc.records).sum();
    let mut done_records = 0_u64;
    let mut scans = Vec::with_capacity(clouds.len());
    for (index, pc) in clouds.iter().enumerate() {
        let layout = Layout::new(pc, index, file_len, name)?;
        let mut scan = Scan {
            name: scan_name(pc, index, clouds.len(), name),
            pose: pose_from_e57(pc.transform.as_ref(), name, index)?,
            ..Default::default()
        };
        if pc.records > 0 {
            let raw = e57
                .pointcloud_raw(pc)
                .map_err(|e| e57_error(name, &format!("scan {index}: cannot read points"), e))?;
            let step = (total_records / 100).max(1);
            let on_record = |i: u64| {
                if let Some(p) = progress
                    && i.is_multiple_of(step)
                {
                    p((done_records + i) as f64 / total_records.max(1) as f64);
                }
            };
            layout.read_points(raw, pc.records, &mut scan, name, &on_record)?;
        }
        done_records += pc.records;
        layout.finish(pc, &mut scan, name)?;
        scans.push(scan);
    }
    if let Some(p) = progress {
        p(1.0);
    }
    Ok(scans)
}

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

fn scan_name(pc: &PointCloud, index: usize, count: usize, file: &Path) -> String {
    if let Some(n) = pc.name.as_deref().filter(|n| !n.trim().is_empty()) {
        return n.to_owned();
    }
    let stem = file
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scan".to_owned());
    if count == 1 {
        stem
    } else {
        format!("{stem}_{index}")
    }
}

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

/// Where each field of interest sits in a record, with its data type.
#[derive(Clone)]
struct Field {
    index: usize,
    data_type: RecordDataType,
}

impl Field {
    fn f64(&self, values: &[RecordValue]) -> Result<f64, String> {
        let v = values
            .get(self.index)
            .ok_or_else(|| format!("record has no value {}", self.index))?;
        v.to_f64(&self.data_type).map_err(|e| e.to_string())
    }

    fn i64(&self, values: &[RecordValue]) -> Result<i64, String> {
        let v = values
            .get(self.index)
            .ok_or_else(|| format!("record has no value {}", self.index))?;
        v.to_i64(&self.data_type).map_err(|e| e.to_string())
    }

    /// The field's own range from its type (scaled for scaled integers), if it has one.
    fn type_range(&self) -> Option<(f64, f64)> {
        match self.data_type {
            RecordDataType::Single { min, max } => Some((f64::from(min?), f64::from(max?))),
            RecordDataType::Double { min, max } => Some((min?, max?)),
            RecordDataType::ScaledInteger {
                min,
                max,
                scale,
                offset,
            } => Some((min as f64 * scale + offset, max as f64 * scale + offset)),
            RecordDataType::Integer { min, max } => Some((min as f64, max as f64)),
        }
    }

    /// A limit value from `intensityLimits`/`colorLimits`, in the field's units. A scaled
    /// integer limit is scaled with the field's own scale (the limits carry none of their own
    /// in the `e57` crate's model).
    fn limit_value(&self, v: &RecordValue) -> f64 {
        match (v, &self.data_type) {
            (RecordValue::Single(s), _) => f64::from(*s),
            (RecordValue::Double(d), _) => *d,
            (RecordValue::Integer(i), _) => *i as f64,
            (
                RecordValue::ScaledInteger(i),
                RecordDataType::ScaledInteger { scale, offset, .. },
            ) => *i as f64 * scale + offset,
            (RecordValue::ScaledInteger(i), _) => *i as f64,
        }
    }
}

/// The number of bits a field takes per record (0 for an integer whose minimum is its maximum).
fn bit_size(dt: &RecordDataType) -> u32 {
    match *dt {
        RecordDataType::Single { .. } => 32,
        RecordDataType::Double { .. } => 64,
        RecordDataType::ScaledInteger { min, max, .. } | RecordDataType::Integer { min, max } => {
            let range = i128::from(max) - i128::from(min);
            if range > 0 { range.ilog2() + 1 } else { 0 }
        }
    }
}

/// A normalisation range `lo..hi` to [0, 1]; `None` means "use the data's own range".
#[derive(Clone, Copy, Debug, PartialEq)]
struct Range01 {
    lo: f64,
    hi: f64,
}

impl Range01 {
    /// Maps `v` into [0, 1], clamping; a degenerate range maps everything to 0. Returns the
    /// value and whether it had to be clamped.
    fn normalise(&self, v: f64) -> (f32, bool) {
        let span = self.hi - self.lo;
        if span <= 0.0 {
            return (0.0, v != self.lo);
        }
        let x = (v - self.lo) / span;
        let clamped = x.clamp(0.0, 1.0);
        // Tolerate rounding at the limits (limits printed in decimal, scaled integers).
        (clamped as f32, (x - clamped).abs() > 1e-6)
    }
}

/// The range to normalise a field with: the file's limits, else the field type's own range,
/// else `None` (the data's observed range, see [`Layout::finish`]). A limit pair that is not a
/// usable range (reversed, a single value, not finite, or the whole float range some writers
/// put there) falls through to the next source rather than failing the read.
fn normalisation_range(
    field: &Field,
    limits: Option<(&RecordValue, &RecordValue)>,
) -> Option<Range01> {
    let usable = |r: Option<(f64, f64)>| {
        r.filter(|(lo, hi)| lo.is_finite() && hi.is_finite() && hi > lo && hi - lo < 1e30)
            .map(|(lo, hi)| Range01 { lo, hi })
    };
    usable(limits.map(|(lo, hi)| (field.limit_value(lo), field.limit_value(hi))))
        .or_else(|| usable(field.type_range()))
}

/// Where a scan's fields sit in its records, and how to normalise them.
struct Layout {
    scan_index: usize,
    cartesian: Option<[Field; 3]>,
    cartesian_invalid: Option<Field>,
    spherical: Option<[Field; 3]>,
    spherical_invalid: Option<Field>,
    intensity: Option<(Field, Option<Range01>)>,
    intensity_invalid: Option<Field>,
    color: Option<[(Field, Option<Range01>); 3]>,
    color_invalid: Option<Field>,
    time: Option<Field>,
    time_invalid: Option<Field>,
    row: Option<Field>,
    column: Option<Field>,
}

impl Layout {
    fn new(pc: &PointCloud, scan_index: usize, file_len: u64, name: &Path) -> Result<Layout> {
        let find = |n: RecordName| {
            pc.prototype
                .iter()
                .position(|r: &Record| r.name == n)
                .map(|index| Field {
                    index,
                    data_type: pc.prototype[index].data_type.clone(),
                })
        };
        let invalid =
            |message: String| Error::invalid(name, format!("scan {scan_index}: {message}"));
        for r in &pc.prototype {
            match r.data_type {
                RecordDataType::ScaledInteger {
                    min,
                    max,
                    scale,
                    offset,
                } if min > max || !scale.is_finite() || scale == 0.0 || !offset.is_finite() => {
                    return Err(invalid(format!(
                        "field {:?} has a bad scaled-integer type (min {min}, max {max}, \
                         scale {scale}, offset {offset})",
                        r.name
                    )));
                }
                RecordDataType::Integer { min, max } if min > max => {
                    return Err(invalid(format!(
                        "field {:?} has minimum {min} above maximum {max}",
                        r.name
                    )));
                }
                _ => {}
            }
        }
        // The crate decodes records packet by packet; a prototype whose every field takes zero
        // bits would make it generate records without reading anything (and never stop), and a
        // record count beyond what the bytes can hold is a lie: refuse both up front.
        let bits: u64 = pc
            .prototype
            .iter()
            .map(|r| u64::from(bit_size(&r.data_type)))
            .sum();
        if pc.records > 0 && bits == 0 {
            return Err(invalid(format!(
                "{} records whose every field is constant (zero bits): not a point cloud",
                pc.records
            )));
        }
        if u128::from(pc.records) * u128::from(bits) > u128::from(file_len) * 8 {
            return Err(invalid(format!(
                "claims {} records of {bits} bits, more than the file's {file_len} bytes can hold",
                pc.records
            )));
        }
        let triple = |a: RecordName, b: RecordName, c: RecordName| match (find(a), find(b), find(c))
        {
            (Some(a), Some(b), Some(c)) => Some([a, b, c]),
            _ => None,
        };
        let cartesian = triple(
            RecordName::CartesianX,
            RecordName::CartesianY,
            RecordName::CartesianZ,
        );
        let spherical = triple(
            RecordName::SphericalRange,
            RecordName::SphericalAzimuth,
            RecordName::SphericalElevation,
        );
        if cartesian.is_none() && spherical.is_none() {
            return Err(Error::unsupported(
                name,
                format!("scan {scan_index} has neither Cartesian nor spherical coordinates"),
            ));
        }
        let intensity = match find(RecordName::Intensity) {
            Some(f) => {
                let limits = pc
                    .intensity_limits
                    .as_ref()
                    .and_then(|l| Some((l.intensity_min.as_ref()?, l.intensity_max.as_ref()?)));
                let range = normalisation_range(&f, limits);
                Some((f, range))
            }
            None => None,
        };
        let color = match triple(
            RecordName::ColorRed,
            RecordName::ColorGreen,
            RecordName::ColorBlue,
        ) {
            Some([r, g, b]) => {
                let l = pc.color_limits.as_ref();
                let lr = l.and_then(|l| pair(l.red_min.as_ref(), l.red_max.as_ref()));
                let lg = l.and_then(|l| pair(l.green_min.as_ref(), l.green_max.as_ref()));
                let lb = l.and_then(|l| pair(l.blue_min.as_ref(), l.blue_max.as_ref()));
                let rr = normalisation_range(&r, lr);
                let rg = normalisation_range(&g, lg);
                let rb = normalisation_range(&b, lb);
                Some([(r, rr), (g, rg), (b, rb)])
            }
            None => None,
        };
        let (row, column) = (find(RecordName::RowIndex), find(RecordName::ColumnIndex));
        Ok(Layout {
            scan_index,
            cartesian,
            cartesian_invalid: find(RecordName::CartesianInvalidState),
            spherical,
            spherical_invalid: find(RecordName::SphericalInvalidState),
            intensity,
            intensity_invalid: find(RecordName::IsIntensityInvalid),
            color,
            color_invalid: find(RecordName::IsColorInvalid),
            time: find(RecordName::TimeStamp),
            time_invalid: find(RecordName::IsTimeStampInvalid),
            row,
            column,
        })
    }

    /// Decodes every record into `scan` (raw intensity/colour where no range is known yet;
    /// [`Layout::finish`] normalises those).
    fn read_points<I>(
        &self,
        records: I,
        count: u64,
        scan: &mut Scan,
        name: &Path,
        on_record: &dyn Fn(u64),
    ) -> Result<()>
    where
        I: Iterator<Item = ::e57::Result<Vec<RecordValue>>>,
    {
        let si = self.scan_index;
        let cap = usize::try_from(count).unwrap_or(usize::MAX);
        scan.points = Vec::with_capacity(cap);
        let mut intensity = self.intensity.as_ref().map(|_| Vec::with_capacity(cap));
        let mut color = self.color.as_ref().map(|_| Vec::with_capacity(cap));
        let mut time = self.time.as_ref().map(|_| Vec::with_capacity(cap));
        let mut row = self.row.as_ref().map(|_| Vec::with_capacity(cap));
        let mut column = self.column.as_ref().map(|_| Vec::with_capacity(cap));
        let mut stats = ReadStats::default();
        let at = |i: u64, m: String| Error::invalid(name, format!("scan {si}, point {i}: {m}"));
        let mut i = 0_u64;
        for values in records {
            on_record(i);
            let values =
                values.map_err(|e| e57_error(name, &format!("scan {si}, point {i}"), e))?;
            let values = values.as_slice();
            let state = |f: &Option<Field>| -> Result<i64> {
                f.as_ref()
                    .map_or(Ok(0), |f| f.i64(values).map_err(|m| at(i, m)))
            };
            let mut point = None;
            if let Some([x, y, z]) = &self.cartesian
                && state(&self.cartesian_invalid)? == 0
            {
                let c = |f: &Field| f.f64(values).map_err(|m| at(i, m));
                point = Some([c(x)?, c(y)?, c(z)?]);
            }
            if point.is_none()
                && let Some([r, az, el]) = &self.spherical
                && state(&self.spherical_invalid)? == 0
            {
                let c = |f: &Field| f.f64(values).map_err(|m| at(i, m));
                let (r, az, el) = (c(r)?, c(az)?, c(el)?);
                point = Some([
                    r * el.cos() * az.cos(),
                    r * el.cos() * az.sin(),
                    r * el.sin(),
                ]);
            }
            let Some(point) = point else {
                stats.invalid_points += 1;
                i += 1;
                continue;
            };
            if point.iter().any(|c| !c.is_finite()) {
                return Err(at(i, format!("non-finite coordinate {point:?}")));
            }
            let t = match &self.time {
                Some(f) => {
                    if state(&self.time_invalid)? != 0 {
                        stats.invalid_times += 1;
                        i += 1;
                        continue;
                    }
                    let t = f.f64(values).map_err(|m| at(i, m))?;
                    if !t.is_finite() {
                        return Err(at(i, format!("non-finite timeStamp {t}")));
                    }
                    Some(t)
                }
                None => None,
            };
            scan.points.push(point);
            if let (Some(out), Some(t)) = (&mut time, t) {
                out.push(t);
            }
            if let (Some(out), Some((f, range))) = (&mut intensity, &self.intensity) {
                let v = if state(&self.intensity_invalid)? != 0 {
                    range.map_or(0.0, |r| r.lo)
                } else {
                    f.f64(values).map_err(|m| at(i, m))?
                };
                if !v.is_finite() {
                    return Err(at(i, format!("non-finite intensity {v}")));
                }
                out.push(match range {
                    Some(r) => {
                        let (n, clamped) = r.normalise(v);
                        stats.clamped_intensity += u64::from(clamped);
                        n
                    }
                    None => v as f32,
                });
            }
            if let (Some(out), Some(fields)) = (&mut color, &self.color) {
                let invalid = state(&self.color_invalid)? != 0;
                let mut rgb = [0.0_f32; 3];
                for (k, (f, range)) in fields.iter().enumerate() {
                    let v = if invalid {
                        range.map_or(0.0, |r| r.lo)
                    } else {
                        f.f64(values).map_err(|m| at(i, m))?
                    };
                    if !v.is_finite() {
                        return Err(at(i, format!("non-finite colour {v}")));
                    }
                    rgb[k] = match range {
                        Some(r) => {
                            let (n, clamped) = r.normalise(v);
                            stats.clamped_color += u64::from(clamped);
                            n
                        }
                        None => v as f32,
                    };
                }
                out.push(rgb);
            }
            for (out, field, what) in [
                (&mut row, &self.row, "rowIndex"),
                (&mut column, &self.column, "columnIndex"),
            ] {
                if let (Some(out), Some(f)) = (out, field) {
                    let v = f.i64(values).map_err(|m| at(i, m))?;
                    let v = u32::try_from(v)
                        .map_err(|_| at(i, format!("{what} {v} is not a valid index")))?;
                    out.push(v);
                }
            }
            i += 1;
        }
        if i != count {
            return Err(Error::invalid(
                name,
                format!("scan {si}: the file declares {count} records, {i} were decoded"),
            ));
        }
        stats.report(name, si);
        scan.intensity = intensity;
        scan.time_s = time;
        scan.row = row;
        scan.column = column;
        // Colours were kept in [0, 1] (or raw, without a known range) as f32 until here.
        self.store_color(scan, color);
        Ok(())
    }

    fn store_color(&self, scan: &mut Scan, color: Option<Vec<[f32; 3]>>) {
        let Some(color) = color else { return };
        let Some(fields) = &self.color else { return };
        // Channels without a known range are normalised by the data's own range.
        let mut ranges = [Range01 { lo: 0.0, hi: 1.0 }; 3];
        for (k, (_, range)) in fields.iter().enumerate() {
            ranges[k] = match range {
                Some(_) => Range01 { lo: 0.0, hi: 1.0 },
                None => observed_range(color.iter().map(|c| f64::from(c[k]))),
            };
        }
        scan.color = Some(
            color
                .iter()
                .map(|c| {
                    let mut out = [0_u8; 3];
                    for k in 0..3 {
                        let (n, _) = ranges[k].normalise(f64::from(c[k]));
                        out[k] = (n * 255.0).round() as u8;
                    }
                    out
                })
                .collect(),
        );
    }

    /// Normalises what had no range (intensity by its observed range), makes relative times
    /// absolute, warns about time reversals and checks the result.
    fn finish(&self, pc: &PointCloud, scan: &mut Scan, name: &Path) -> Result<()> {
        let si = self.scan_index;
        if let (Some((_, None)), Some(v)) = (&self.intensity, &mut scan.intensity) {
            let r = observed_range(v.iter().map(|x| f64::from(*x)));
            for x in v.iter_mut() {
                *x = r.normalise(f64::from(*x)).0;
            }
        }
        let start = pc.acquisition_start.as_ref().map(|d| d.gps_time);
        let end = pc.acquisition_end.as_ref().map(|d| d.gps_time);
        if let (Some(a), Some(b)) = (start, end)
            && a.is_finite()
            && b.is_finite()
            && b >= a
        {
            scan.acquisition_s = Some((a, b));
        }
        if let Some(t) = &mut scan.time_s
            && let Some(start) = start.filter(|s| s.is_finite() && *s > 0.0)
            && !t.is_empty()
            && t.iter().all(|v| *v < start / 2.0)
        {
            tracing::debug!(
                scan = si,
                start,
                "E57 timeStamps are relative to acquisitionStart"
            );
            for v in t.iter_mut() {
                *v += start;
            }
        }
        if let Some(i) = scan.first_time_reversal() {
            tracing::warn!(
                file = %name.display(),
                scan = si,
                point = i,
                "E57 scan times go backwards (first at point {i}); consumers sort by time"
            );
        }
        scan.check_consistent()
            .map_err(|m| Error::invalid(name, format!("scan {si}: {m}")))
    }
}

fn pair<'a>(
    lo: Option<&'a RecordValue>,
    hi: Option<&'a RecordValue>,
) -> Option<(&'a RecordValue, &'a RecordValue)> {
    Some((lo?, hi?))
}

fn observed_range(values: impl Iterator<Item = f64>) -> Range01 {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if lo <= hi {
        Range01 { lo, hi }
    } else {
        Range01 { lo: 0.0, hi: 0.0 }
    }
}

/// Counts of the oddities met while decoding, reported once per scan rather than per point.
#[derive(Default)]
struct ReadStats {
    invalid_points: u64,
    invalid_times: u64,
    clamped_intensity: u64,
    clamped_color: u64,
}

impl ReadStats {
    fn report(&self, name: &Path, scan: usize) {
        if self.invalid_points > 0 {
            tracing::debug!(file = %name.display(), scan, count = self.invalid_points, "skipped E57 points flagged invalid");
        }
        if self.invalid_times > 0 {
            tracing::warn!(file = %name.display(), scan, count = self.invalid_times, "skipped E57 points whose timeStamp is flagged invalid");
        }
        if self.clamped_intensity > 0 {
            tracing::warn!(file = %name.display(), scan, count = self.clamped_intensity, "E57 intensities outside the file's limits were clamped");
        }
        if self.clamped_color > 0 {
            tracing::warn!(file = %name.display(), scan, count = self.clamped_color, "E57 colour values outside the file's limits were clamped");
        }
    }
}

/// The projection model of an E57 image, with its parameters in the standard's units.
#[derive(Debug, Clone, PartialEq)]
pub enum E57ImageKind {
    /// A picture for people (`visualReferenceRepresentation`): no camera model.
    VisualReference,
    /// `pinholeRepresentation`: focal length and pixel size in metres, principal point in
    /// pixels.
    Pinhole {
        focal_length_m: f64,
        pixel_width_m: f64,
        pixel_height_m: f64,
        principal_point_px: [f64; 2],
    },
    /// `sphericalRepresentation` (equirectangular): pixel size in radians.
    Spherical {
        pixel_width_rad: f64,
        pixel_height_rad: f64,
    },
    /// `cylindricalRepresentation`: radius and pixel height in metres, pixel width in radians,
    /// principal point row in pixels.
    Cylindrical {
        radius_m: f64,
        principal_y_px: f64,
        pixel_width_rad: f64,
        pixel_height_m: f64,
    },
}

/// One image of an E57 file, as its descriptor says (the pixels are read separately with
/// [`read_image_bytes`]).
#[derive(Debug, Clone, PartialEq)]
pub struct E57ImageInfo {
    /// Position among the file's images (what [`read_image_bytes`] takes).
    pub index: usize,
    /// The image's name, or `image_N` when it has none.
    pub name: String,
    /// The projection model; a projected image that also has a visual reference reports the
    /// projection.
    pub kind: E57ImageKind,
    /// Whether a visual reference picture is stored besides a projected one.
    pub has_visual_reference: bool,
    pub width: u32,
    pub height: u32,
    /// "jpeg" or "png".
    pub format: &'static str,
    /// Size of the encoded image in bytes.
    pub byte_len: u64,
    /// The image's pose (image frame to file frame), when the file gives one.
    pub pose: Option<Isometry3<f64>>,
    /// GUID of the scan taken with this image, when the file says.
    pub scan_guid: Option<String>,
}

/// Lists the images of an E57 file with their models, so that callers can pick a calibrated
/// panorama and tests can check the files' facts.
pub fn list_images(path: &Path) -> Result<Vec<E57ImageInfo>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    list_images_from_reader(std::io::BufReader::new(file), path)
}

/// Like [`list_images`] on any seekable byte source; `name` is used in messages only.
pub fn list_images_from_reader<R: Read + Seek>(
    mut reader: R,
    name: &Path,
) -> Result<Vec<E57ImageInfo>> {
    check_header(&mut reader, name)?;
    let e57 = E57Reader::new(reader).map_err(|e| e57_error(name, "cannot open E57", e))?;
    e57.images()
        .iter()
        .enumerate()
        .filter_map(|(i, img)| image_info(img, i, name).transpose())
        .collect()
}

/// The encoded bytes (JPEG or PNG) of the image at `index` (see [`E57ImageInfo::index`]): the
/// projected image where there is one, else the visual reference.
pub fn read_image_bytes(path: &Path, index: usize) -> Result<Vec<u8>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    read_image_bytes_from_reader(std::io::BufReader::new(file), path, index)
}

/// Like [`read_image_bytes`] on any seekable byte source; `name` is used in messages only.
pub fn read_image_bytes_from_reader<R: Read + Seek>(
    mut reader: R,
    name: &Path,
    index: usize,
) -> Result<Vec<u8>> {
    let len = check_header(&mut reader, name)?;
    let mut e57 = E57Reader::new(reader).map_err(|e| e57_error(name, "cannot open E57", e))?;
    let images = e57.images();
    let img = images.get(index).ok_or_else(|| {
        Error::invalid(
            name,
            format!("no image {index}: the file has {}", images.len()),
        )
    })?;
    let blob = image_blob(img)
        .ok_or_else(|| Error::invalid(name, format!("image {index} has no picture")))?
        .data
        .clone();
    if blob.length > len || blob.offset >= len {
        return Err(Error::invalid(
            name,
            format!(
                "image {index}: blob of {} bytes at offset {} lies beyond the file's {len} bytes",
                blob.length, blob.offset
            ),
        ));
    }
    let mut out = Vec::with_capacity(usize::try_from(blob.length).unwrap_or(0));
    e57.blob(&blob, &mut out)
        .map_err(|e| e57_error(name, &format!("image {index}"), e))?;
    Ok(out)
}

fn image_blob(img: &::e57::Image) -> Option<&::e57::ImageBlob> {
    match &img.projection {
        Some(Projection::Pinhole(p)) => Some(&p.blob),
        Some(Projection::Spherical(s)) => Some(&s.blob),
        Some(Projection::Cylindrical(c)) => Some(&c.blob),
        None => img.visual_reference.as_ref().map(|v| &v.blob),
    }
}

fn image_info(img: &::e57::Image, index: usize, path: &Path) -> Result<Option<E57ImageInfo>> {
    let (kind, width, height) = match &img.projection {
        Some(Projection::Pinhole(p)) => (
            E57ImageKind::Pinhole {
                focal_length_m: p.properties.focal_length,
                pixel_width_m: p.properties.pixel_width,
                pixel_height_m: p.properties.pixel_height,
                principal_point_px: [p.properties.principal_x, p.properties.principal_y],
            },
            p.properties.width,
            p.properties.height,
        ),
        Some(Projection::Spherical(s)) => (
            E57ImageKind::Spherical {
                pixel_width_rad: s.properties.pixel_width,
                pixel_height_rad: s.properties.pixel_height,
            },
            s.properties.width,
            s.properties.height,
        ),
        Some(Projection::Cylindrical(c)) => (
            E57ImageKind::Cylindrical {
                radius_m: c.properties.radius,
                principal_y_px: c.properties.principal_y,
                pixel_width_rad: c.properties.pixel_width,
                pixel_height_m: c.properties.pixel_height,
            },
            c.properties.width,
            c.properties.height,
        ),
        None => match &img.visual_reference {
            Some(v) => (
                E57ImageKind::VisualReference,
                v.properties.width,
                v.properties.height,
            ),
            None => {
                tracing::warn!(file = %path.display(), image = index, "E57 image without any picture ignored");
                return Ok(None);
            }
        },
    };
    let Some(blob) = image_blob(img) else {
        return Ok(None);
    };
    Ok(Some(E57ImageInfo {
        index,
        name: img
            .name
            .clone()
            .filter(|n| !n.trim().is_empty())
            .unwrap_or_else(|| format!("image_{index}")),
        kind,
        has_visual_reference: img.projection.is_some() && img.visual_reference.is_some(),
        width,
        height,
        format: match blob.format {
            ::e57::ImageFormat::Jpeg => "jpeg",
            ::e57::ImageFormat::Png => "png",
        },
        byte_len: blob.data.length,
        pose: img
            .transform
            .as_ref()
            .map(|t| pose_from_e57(Some(t), path, index))
            .transpose()?,
        scan_guid: img.pointcloud_guid.clone(),
    }))
}

/// Writes `scans` to `path` atomically (a temporary sibling renamed into place). See
/// [`write_to`] for what is stored.
pub fn write(path: &Path, scans: &[Scan]) -> Result<()> {
    let tmp = temporary_sibling(path);
    let result = (|| -> Result<()> {
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&tmp)
            .map_err(|e| Error::io(path, e))?;
        write_to(&mut file, scans, path)?;
        file.sync_all().map_err(|e| Error::io(path, e))?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes `scans` as one E57 file into `writer` (which the `e57` crate also reads back pages
/// from, hence `Read`); `name` is used in messages only. Per scan: x/y/z as Double, intensity
/// as Single with limits 0..1, timeStamp as Double absolute seconds (no acquisitionStart),
/// rowIndex/columnIndex as Integer with the data's min..max, colour as 8-bit Integer, the pose
/// and the name. Points are streamed record by record: no second copy of a scan is built.
/// GUIDs are derived from the content, so the same scans give the same bytes.
pub fn write_to<W: Read + Write + Seek>(writer: W, scans: &[Scan], name: &Path) -> Result<()> {
    for (i, s) in scans.iter().enumerate() {
        s.check_consistent()
            .map_err(|m| Error::invalid(name, format!("scan {i} ('{}'): {m}", s.name)))?;
    }
    let digest = content_digest(scans);
    let werr = |context: &str, e: ::e57::Error| e57_error(name, context, e);
    let mut e57 =
        E57Writer::new(writer, &guid(digest, u64::MAX)).map_err(|e| werr("cannot start E57", e))?;
    for (si, scan) in scans.iter().enumerate() {
        let prototype = write_prototype(scan);
        let mut pc = e57
            .add_pointcloud(&guid(digest, si as u64), prototype)
            .map_err(|e| werr(&format!("scan {si}"), e))?;
        if !scan.name.is_empty() {
            pc.set_name(Some(scan.name.clone()));
        }
        pc.set_transform(Some(pose_to_e57(&scan.pose)));
        if let Some((start, end)) = scan.acquisition_s {
            let at = |gps_time| ::e57::DateTime {
                gps_time,
                atomic_reference: false,
            };
            pc.set_acquisition_start(Some(at(start)));
            pc.set_acquisition_end(Some(at(end)));
        }
        let fields = 3
            + usize::from(scan.intensity.is_some())
            + usize::from(scan.time_s.is_some())
            + usize::from(scan.row.is_some())
            + usize::from(scan.column.is_some())
            + 3 * usize::from(scan.color.is_some());
        for i in 0..scan.len() {
            // The crate takes ownership of each record and buffers one packet of them.
            let mut values = Vec::with_capacity(fields);
            let p = scan.points[i];
            values.extend(p.iter().map(|c| RecordValue::Double(*c)));
            if let Some(v) = &scan.intensity {
                values.push(RecordValue::Single(v[i]));
            }
            if let Some(v) = &scan.time_s {
                values.push(RecordValue::Double(v[i]));
            }
            if let Some(v) = &scan.row {
                values.push(RecordValue::Integer(i64::from(v[i])));
            }
            if let Some(v) = &scan.column {
                values.push(RecordValue::Integer(i64::from(v[i])));
            }
            if let Some(v) = &scan.color {
                values.extend(v[i].iter().map(|c| RecordValue::Integer(i64::from(*c))));
            }
            pc.add_point(values)
                .map_err(|e| werr(&format!("scan {si}, point {i}"), e))?;
        }
        pc.finalize().map_err(|e| werr(&format!("scan {si}"), e))?;
    }
    e57.finalize().map_err(|e| werr("cannot finish E57", e))
}

fn write_prototype(scan: &Scan) -> Vec<Record> {
    let double = RecordDataType::Double {
        min: None,
        max: None,
    };
    let mut p = vec![
        Record {
            name: RecordName::CartesianX,
            data_type: double.clone(),
        },
        Record {
            name: RecordName::CartesianY,
            data_type: double.clone(),
        },
        Record {
            name: RecordName::CartesianZ,
            data_type: double,
        },
    ];
    if scan.intensity.is_some() {
        p.push(Record {
            name: RecordName::Intensity,
            data_type: RecordDataType::Single {
                min: Some(0.0),
                max: Some(1.0),
            },
        });
    }
    if let Some(t) = &scan.time_s {
        let (lo, hi) = scan.time_range().unwrap_or((0.0, 0.0));
        p.push(Record {
            name: RecordName::TimeStamp,
            data_type: RecordDataType::Double {
                min: (!t.is_empty()).then_some(lo),
                max: (!t.is_empty()).then_some(hi),
            },
        });
    }
    for (values, name) in [
        (&scan.row, RecordName::RowIndex),
        (&scan.column, RecordName::ColumnIndex),
    ] {
        if let Some(v) = values {
            let lo = v.iter().copied().min().unwrap_or(0);
            let hi = v.iter().copied().max().unwrap_or(0);
            // A one-value range would be stored in zero bits; other readers handle that less
            // reliably than one spare bit.
            let hi = hi.max(lo + 1);
            p.push(Record {
                name,
                data_type: RecordDataType::Integer {
                    min: i64::from(lo),
                    max: i64::from(hi),
                },
            });
        }
    }
    if scan.color.is_some() {
        for name in [
            RecordName::ColorRed,
            RecordName::ColorGreen,
            RecordName::ColorBlue,
        ] {
            p.push(Record {
                name,
                data_type: RecordDataType::Integer { min: 0, max: 255 },
            });
        }
    }
    p
}

fn pose_to_e57(pose: &Isometry3<f64>) -> Transform {
    let q = pose.rotation.quaternion();
    // E57 asks for a non-negative scalar part; q and -q are the same rotation.
    let s = if q.w < 0.0 { -1.0 } else { 1.0 };
    let t = pose.translation.vector;
    Transform {
        rotation: Quaternion {
            w: s * q.w,
            x: s * q.i,
            y: s * q.j,
            z: s * q.k,
        },
        translation: Translation {
            x: t.x,
            y: t.y,
            z: t.z,
        },
    }
}

/// A 64-bit digest of everything written, to derive deterministic GUIDs (FNV-1a over 64-bit
/// words: no cryptographic need, and no extra dependency for it).
fn content_digest(scans: &[Scan]) -> u64 {
    let mut h = Fnv64::default();
    h.word(scans.len() as u64);
    for s in scans {
        h.bytes(s.name.as_bytes());
        h.word(s.len() as u64);
        for p in &s.points {
            p.iter().for_each(|c| h.word(c.to_bits()));
        }
        if let Some(t) = &s.time_s {
            t.iter().for_each(|v| h.word(v.to_bits()));
        }
        let (q, t) = crate::geometry::isometry_to_wxyz(&s.pose);
        q.iter().chain(t.iter()).for_each(|v| h.word(v.to_bits()));
    }
    h.0
}

#[derive(Clone, Copy)]
struct Fnv64(u64);

impl Default for Fnv64 {
    fn default() -> Self {
        Fnv64(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv64 {
    fn word(&mut self, w: u64) {
        self.0 = (self.0 ^ w)
            .wrapping_mul(0x0000_0100_0000_01b3)
            .rotate_left(29);
    }

    fn bytes(&mut self, b: &[u8]) {
        self.word(b.len() as u64);
        b.iter().for_each(|x| self.word(u64::from(*x)));
    }
}

/// A GUID string `{xxxxxxxx-xxxx-4xxx-8xxx-xxxxxxxxxxxx}` derived from `digest` and `salt`.
fn guid(digest: u64, salt: u64) -> String {
    let mut a = Fnv64(digest);
    a.word(salt);
    a.word(0x5bd1_e995);
    let mut b = a;
    b.word(salt ^ 0x9e37_79b9_7f4a_7c15);
    let (hi, lo) = (a.0, b.0);
    format!(
        "{{{:08x}-{:04x}-4{:03x}-8{:03x}-{:012x}}}",
        hi >> 32,
        (hi >> 16) & 0xffff,
        hi & 0xfff,
        lo >> 52,
        lo & 0xffff_ffff_ffff
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    fn sample_scan(n: usize) -> Scan {
        let t0 = 1_700_000_000.123_456;
        Scan {
            name: "raw scan".into(),
            points: (0..n)
                .map(|i| {
                    let f = i as f64;
                    [f * 0.01 - 3.0, (f * 0.37).sin() * 20.0, 1e-3 * f]
                })
                .collect(),
            intensity: Some((0..n).map(|i| (i % 101) as f32 / 100.0).collect()),
            time_s: Some((0..n).map(|i| t0 + i as f64 * 1.3e-5).collect()),
            row: Some((0..n).map(|i| (i % 1000) as u32).collect()),
            column: Some((0..n).map(|i| (i / 1000) as u32 + 7).collect()),
            color: Some((0..n).map(|i| [i as u8, (i * 3) as u8, 255]).collect()),
            pose: Isometry3::from_parts(
                Translation3::new(1.5, -2.0, 30.25),
                UnitQuaternion::from_euler_angles(0.1, -0.2, 2.9),
            ),
            acquisition_s: None,
        }
    }

    fn round_trip(scans: &[Scan]) -> Vec<Scan> {
        let mut buf = Cursor::new(Vec::new());
        write_to(&mut buf, scans, Path::new("mem.e57")).expect("write");
        read_from_reader(Cursor::new(buf.into_inner()), Path::new("mem.e57")).expect("read")
    }

    #[test]
    fn round_trip_keeps_every_field() {
        let scan = sample_scan(2500);
        let back = round_trip(std::slice::from_ref(&scan));
        assert_eq!(back.len(), 1);
        let b = &back[0];
        assert_eq!(b.name, scan.name);
        assert_eq!(b.points, scan.points);
        assert_eq!(b.time_s, scan.time_s, "times are stored as exact doubles");
        assert_eq!(b.intensity, scan.intensity);
        assert_eq!(b.row, scan.row);
        assert_eq!(b.column, scan.column);
        assert_eq!(b.color, scan.color);
        assert!((b.pose.translation.vector - scan.pose.translation.vector).norm() < 1e-12);
        assert!(b.pose.rotation.angle_to(&scan.pose.rotation) < 1e-12);
    }

    #[test]
    fn several_scans_and_minimal_fields_round_trip() {
        let mut a = sample_scan(10);
        a.name = "a".into();
        let b = Scan {
            name: "b".into(),
            points: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
            row: Some(vec![5, 5]),
            ..Default::default()
        };
        let empty = Scan {
            name: "empty".into(),
            ..Default::default()
        };
        let back = round_trip(&[a.clone(), b.clone(), empty.clone()]);
        assert_eq!(back, vec![a, b, empty]);
    }

    #[test]
    fn same_scans_give_the_same_bytes() {
        let scan = sample_scan(100);
        let bytes = |s: &Scan| {
            let mut buf = Cursor::new(Vec::new());
            write_to(&mut buf, std::slice::from_ref(s), Path::new("x")).expect("write");
            buf.into_inner()
        };
        assert_eq!(bytes(&scan), bytes(&scan));
        let mut other = scan.clone();
        other.points[3][0] += 1.0;
        assert_ne!(
            guid(content_digest(&[scan]), 0),
            guid(content_digest(&[other]), 0)
        );
    }

    #[test]
    fn write_refuses_inconsistent_scans() {
        let mut scan = sample_scan(3);
        scan.points[1][2] = f64::NAN;
        let err = write_to(Cursor::new(Vec::new()), &[scan], Path::new("bad.e57"))
            .expect_err("a NaN coordinate must be refused");
        assert!(err.to_string().contains("point 1"), "{err}");
    }

    #[test]
    fn atomic_write_leaves_no_temporary() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("scan.e57");
        write(&path, &[sample_scan(50)]).expect("write");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .expect("list")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("scan.e57")]);
        assert_eq!(read(&path).expect("read")[0].len(), 50);
    }

    #[test]
    fn garbage_never_panics() {
        let mut buf = Cursor::new(Vec::new());
        write_to(&mut buf, &[sample_scan(300)], Path::new("x")).expect("write");
        let good = buf.into_inner();
        let name = Path::new("fuzz.e57");
        // Truncations, and single-byte corruptions everywhere (CRCs are recomputed for some so
        // that corrupt content, not just the checksum, reaches the decoder).
        for cut in [0, 1, 47, 48, 1023, 1024, 2048, good.len() - 1024] {
            assert!(read_from_reader(Cursor::new(&good[..cut]), name).is_err());
        }
        let mut state = 0x1234_5678_u64;
        for _ in 0..300 {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let at = (state >> 33) as usize % good.len();
            let mut bad = good.clone();
            bad[at] ^= 1 << ((state >> 20) % 8);
            fix_page_crc(&mut bad, at / 1024);
            let _ = read_from_reader(Cursor::new(&bad[..]), name);
            let _ = list_images_from_reader(Cursor::new(&bad[..]), name);
            let _ = read_image_bytes_from_reader(Cursor::new(&bad[..]), name, 0);
        }
        let noise: Vec<u8> = (0..4096_u32)
            .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
            .collect();
        assert!(read_from_reader(Cursor::new(&noise[..]), name).is_err());
    }

    /// Rewrites the CRC-32C of one 1 KiB page (big-endian, as E57 stores it).
    fn fix_page_crc(bytes: &mut [u8], page: usize) {
        let start = page * 1024;
        if start + 1024 > bytes.len() {
            return;
        }
        let mut crc = !0_u32;
        for &b in &bytes[start..start + 1020] {
            crc ^= u32::from(b);
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0x82f6_3b78
                } else {
                    crc >> 1
                };
            }
        }
        bytes[start + 1020..start + 1024].copy_from_slice(&(!crc).to_be_bytes());
    }

    #[test]
    fn fixed_crc_is_what_the_reader_checks() {
        let mut buf = Cursor::new(Vec::new());
        write_to(&mut buf, &[sample_scan(20)], Path::new("x")).expect("write");
        let mut bytes = buf.into_inner();
        let before = bytes.clone();
        fix_page_crc(&mut bytes, 0);
        assert_eq!(
            bytes, before,
            "recomputing an intact page's CRC changes nothing"
        );
    }

    #[test]
    fn normalisation_clamps_and_handles_degenerate_ranges() {
        let r = Range01 { lo: 2.0, hi: 4.0 };
        assert_eq!(r.normalise(3.0), (0.5, false));
        assert_eq!(r.normalise(5.0), (1.0, true));
        assert_eq!(Range01 { lo: 0.0, hi: 0.0 }.normalise(0.0), (0.0, false));
    }

    #[test]
    fn relative_times_get_the_acquisition_start() {
        let mut scan = sample_scan(5);
        scan.time_s = Some(vec![0.0, 0.5, 1.0, 1.5, 2.0]);
        let mut buf = Cursor::new(Vec::new());
        {
            let prototype = write_prototype(&scan);
            let mut w = E57Writer::new(&mut buf, "{file}").expect("writer");
            let mut pc = w.add_pointcloud("{scan}", prototype).expect("pc");
            pc.set_acquisition_start(Some(::e57::DateTime {
                gps_time: 1.4e9,
                atomic_reference: false,
            }));
            for i in 0..scan.len() {
                let mut v: Vec<RecordValue> = scan.points[i]
                    .iter()
                    .map(|c| RecordValue::Double(*c))
                    .collect();
                v.push(RecordValue::Single(0.5));
                v.push(RecordValue::Double(scan.time_s.as_ref().expect("t")[i]));
                v.push(RecordValue::Integer(i64::from(
                    scan.row.as_ref().expect("r")[i],
                )));
                v.push(RecordValue::Integer(i64::from(
                    scan.column.as_ref().expect("c")[i],
                )));
                v.extend([0, 0, 0].map(RecordValue::Integer));
                pc.add_point(v).expect("point");
            }
            pc.finalize().expect("finalize");
            w.finalize().expect("finalize file");
        }
        let back =
            read_from_reader(Cursor::new(buf.into_inner()), Path::new("rel.e57")).expect("read");
        let t = back[0].time_s.as_ref().expect("times");
        assert_eq!(t[0], 1.4e9);
        assert_eq!(t[4], 1.4e9 + 2.0);
    }

    #[test]
    fn acquisition_span_round_trips() {
        let scan = Scan {
            name: "grid".into(),
            points: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
            row: Some(vec![0, 1]),
            column: Some(vec![0, 0]),
            acquisition_s: Some((1.4e9, 1.4e9 + 60.0)),
            ..Default::default()
        };
        let back = round_trip(std::slice::from_ref(&scan));
        assert_eq!(back[0].acquisition_s, Some((1.4e9, 1.4e9 + 60.0)));
        assert_eq!(back[0].time_s, None);
    }

    #[test]
    fn guids_look_like_guids() {
        let g = guid(42, 7);
        assert_eq!(g.len(), 38);
        assert!(g.starts_with('{') && g.ends_with('}'));
        assert_eq!(g.matches('-').count(), 4);
    }

    /// An E57 file written by the crate directly, for cases our own writer refuses to make.
    fn craft(prototype: Vec<Record>, records: Vec<Vec<RecordValue>>) -> Vec<u8> {
        let mut buf = Cursor::new(Vec::new());
        {
            let mut w = E57Writer::new(&mut buf, "{file}").expect("writer");
            let mut pc = w.add_pointcloud("{scan}", prototype).expect("pc");
            for r in records {
                pc.add_point(r).expect("point");
            }
            pc.finalize().expect("finalize");
            w.finalize().expect("finalize file");
        }
        buf.into_inner()
    }

    fn xyz_double() -> Vec<Record> {
        write_prototype(&Scan::default())
    }

    fn double_record(name: RecordName) -> Record {
        Record {
            name,
            data_type: RecordDataType::Double {
                min: None,
                max: None,
            },
        }
    }

    #[test]
    fn non_finite_values_name_the_point() {
        let d = RecordValue::Double;
        let bytes = craft(
            xyz_double(),
            vec![
                vec![d(0.0), d(0.0), d(0.0)],
                vec![d(1.0), d(f64::INFINITY), d(0.0)],
            ],
        );
        let err = read_from_reader(Cursor::new(bytes), Path::new("nan.e57"))
            .expect_err("an infinite coordinate must be refused");
        let text = err.to_string();
        assert!(matches!(err, Error::Invalid { .. }), "{text}");
        assert!(
            text.contains("nan.e57") && text.contains("point 1"),
            "{text}"
        );

        let mut proto = xyz_double();
        proto.push(double_record(RecordName::TimeStamp));
        let bytes = craft(
            proto,
            vec![
                vec![d(0.0), d(0.0), d(0.0), d(1.0)],
                vec![d(0.0), d(0.0), d(0.0), d(2.0)],
                vec![d(0.0), d(0.0), d(0.0), d(f64::NAN)],
            ],
        );
        let err = read_from_reader(Cursor::new(bytes), Path::new("t.e57"))
            .expect_err("a NaN time must be refused");
        assert!(err.to_string().contains("point 2"), "{err}");
    }

    #[test]
    fn invalid_points_are_skipped_and_times_may_go_backwards() {
        let d = RecordValue::Double;
        let mut proto = xyz_double();
        proto.push(double_record(RecordName::TimeStamp));
        proto.push(Record {
            name: RecordName::CartesianInvalidState,
            data_type: RecordDataType::Integer { min: 0, max: 2 },
        });
        let state = RecordValue::Integer;
        let bytes = craft(
            proto,
            vec![
                vec![d(1.0), d(0.0), d(0.0), d(10.0), state(0)],
                vec![d(f64::NAN), d(0.0), d(0.0), d(11.0), state(2)],
                vec![d(0.0), d(0.0), d(1.0), d(12.0), state(1)],
                vec![d(2.0), d(0.0), d(0.0), d(9.0), state(0)],
            ],
        );
        let scans = read_from_reader(Cursor::new(bytes), Path::new("s.e57")).expect("read");
        let s = &scans[0];
        assert_eq!(s.points, vec![[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]);
        assert_eq!(s.time_s, Some(vec![10.0, 9.0]));
        assert_eq!(s.first_time_reversal(), Some(1));
    }

    /// Replaces `from` (same length as `to`) in the raw bytes of a file and fixes the CRCs.
    fn patch(bytes: &mut [u8], from: &[u8], to: &[u8]) -> usize {
        let mut count = 0;
        while let Some(at) = bytes.windows(from.len()).position(|w| w == from) {
            bytes[at..at + to.len()].copy_from_slice(to);
            fix_page_crc(bytes, at / 1024);
            fix_page_crc(bytes, (at + to.len()) / 1024);
            count += 1;
        }
        count
    }

    #[test]
    fn constant_only_prototypes_are_refused_not_looped_on() {
        // The crate cannot write such a file (it divides by the record size), so write 1-bit
        // integers and turn them into constants in the XML.
        let bit = |name| Record {
            name,
            data_type: RecordDataType::Integer { min: 0, max: 1 },
        };
        let proto = vec![
            bit(RecordName::CartesianX),
            bit(RecordName::CartesianY),
            bit(RecordName::CartesianZ),
        ];
        let mut bytes = craft(proto, vec![vec![RecordValue::Integer(0); 3]; 5]);
        let patched = patch(&mut bytes, b"maximum=\"1\"", b"maximum=\"0\"");
        assert_eq!(patched, 3);
        let err = read_from_reader(Cursor::new(bytes), Path::new("c.e57"))
            .expect_err("zero-bit records cannot be bounded");
        assert!(err.to_string().contains("zero bits"), "{err}");
    }

    #[test]
    fn record_counts_beyond_the_file_are_refused() {
        let mut buf = Cursor::new(Vec::new());
        write_to(&mut buf, &[sample_scan(1000)], Path::new("x")).expect("write");
        let mut bytes = buf.into_inner();
        let patched = patch(&mut bytes, b"recordCount=\"1000\"", b"recordCount=\"9999\"");
        assert_eq!(patched, 1);
        let err = read_from_reader(Cursor::new(bytes), Path::new("lie.e57"))
            .expect_err("9999 records cannot fit");
        assert!(err.to_string().contains("more than the file"), "{err}");
    }

    #[test]
    fn progress_rises_to_one() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("p.e57");
        write(&path, &[sample_scan(5000), sample_scan(3000)]).expect("write");
        let seen = std::cell::RefCell::new(Vec::new());
        let record = |f: f64| seen.borrow_mut().push(f);
        let scans = read_with_progress(&path, Some(&record)).expect("read");
        assert_eq!(scans.len(), 2);
        let seen = seen.into_inner();
        assert!(seen.len() > 10, "{} reports", seen.len());
        assert!(seen.windows(2).all(|w| w[1] >= w[0]));
        assert_eq!(seen.last(), Some(&1.0));
    }
}
