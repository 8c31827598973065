//! Reading the scans of an E57 file: the layout of each scan's records (which fields, which
//! encodings, the limits that normalise intensity and colour), the streaming decode of its
//! points, and the checks of what was read (conventions in the module documentation).

use super::{check_header, e57_error, pose_from_e57};
use crate::error::{Error, Result};
use crate::scan::Scan;
use ::e57::{E57Reader, PointCloud, Record, RecordDataType, RecordName, RecordValue};
use std::io::{Read, Seek};
use std::path::Path;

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
pub(super) struct Range01 {
    pub(super) lo: f64,
    pub(super) hi: f64,
}

impl Range01 {
    /// Maps `v` into [0, 1], clamping; a degenerate range maps everything to 0. Returns the
    /// value and whether it had to be clamped.
    pub(super) fn normalise(&self, v: f64) -> (f32, bool) {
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
