//! Leica PTX (structured scans with their registration) and its unstructured sibling PTS,
//! read by hand: no maintained Rust crate reads either.
//!
//! A PTX file holds one or more scans, each:
//! ```text
//! columns
//! rows
//! sx sy sz              scanner position (registered)
//! ax ay az              scanner axes x, y, z (registered), three lines
//! m00 m01 m02 m03       4x4 transform, row-vector convention: p' = [p 1] M,
//! ...                   so the upper 3x3 is Rᵀ and the last row holds the translation
//! x y z i [r g b]       columns * rows points, column-major (all rows of column 0 first)
//! ```
//! Points are in the scanner frame; the transform becomes the scan's pose (the position and
//! axes lines repeat it and are not used). A transform that is not rigid (PDAL's test files
//! scale an axis) cannot be a pose: it is applied to the points, the pose stays identity and a
//! warning says so. Missing returns (`0 0 0 0.5 ...`, any point at exactly the origin) are
//! skipped, the other points keep their row and column. Intensity must lie in [0, 1]; colour,
//! when present, is 8-bit. PTX has no per-point time.

use crate::error::{Error, Result};
use crate::scan::Scan;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::Path;

/// Longest line accepted: real lines are under 100 bytes; this bounds memory on garbage.
const MAX_LINE_BYTES: u64 = 4096;

/// Shortest possible point line (`0 0 0 0\n`): bounds a header's point count by the file size.
const MIN_POINT_LINE_BYTES: u64 = 8;

/// How far a transform's rotation part may be from orthonormal and still be a pose (the files
/// print six decimals).
const RIGID_TOLERANCE: f64 = 1e-4;

/// A text file read line by line with a length limit, counting what it consumed.
struct Lines<R: Read> {
    inner: BufReader<R>,
    line_no: usize,
    remaining: u64,
    buf: String,
}

impl<R: Read> Lines<R> {
    fn new(inner: R, remaining: u64) -> Self {
        Lines {
            inner: BufReader::new(inner),
            line_no: 0,
            remaining,
            buf: String::new(),
        }
    }

    /// The next line, trimmed, or `None` at the end of the file.
    fn next_line(&mut self) -> std::result::Result<Option<&str>, String> {
        self.buf.clear();
        let n = (&mut self.inner)
            .take(MAX_LINE_BYTES + 1)
            .read_line(&mut self.buf)
            .map_err(|e| format!("line {}: {e}", self.line_no + 1))?;
        if n == 0 {
            return Ok(None);
        }
        self.line_no += 1;
        self.remaining = self.remaining.saturating_sub(n as u64);
        if n as u64 > MAX_LINE_BYTES {
            return Err(format!(
                "line {} is longer than {MAX_LINE_BYTES} bytes",
                self.line_no
            ));
        }
        Ok(Some(self.buf.trim()))
    }

    /// The next non-empty line (owned: used for the few count lines), or `None` at the end.
    fn next_nonempty(&mut self) -> std::result::Result<Option<String>, String> {
        loop {
            match self.next_line()? {
                None => return Ok(None),
                Some("") => continue,
                Some(l) => return Ok(Some(l.to_string())),
            }
        }
    }

    /// The next line's numbers; errors at the end of the file or on a bad number.
    fn numbers(&mut self, what: &str, out: &mut Vec<f64>) -> std::result::Result<(), String> {
        let line_no = self.line_no + 1;
        let Some(line) = self.next_line()? else {
            return Err(format!(
                "truncated: file ends before the {what} (line {line_no})"
            ));
        };
        parse_numbers(line, out).map_err(|m| format!("line {line_no} ({what}): {m}"))
    }
}

/// Splits a line into numbers.
fn parse_numbers(line: &str, out: &mut Vec<f64>) -> std::result::Result<(), String> {
    out.clear();
    for token in line.split_ascii_whitespace() {
        let v: f64 = token
            .parse()
            .map_err(|_| format!("{token:?} is not a number"))?;
        if !v.is_finite() {
            return Err(format!("{token} is not finite"));
        }
        out.push(v);
    }
    Ok(())
}

/// Reads every scan of a PTX file.
pub fn read(path: &Path) -> Result<Vec<Scan>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    read_from_reader(file, path)
}

/// Reads PTX data from any seekable reader; `name` names it in errors.
pub fn read_from_reader<R: Read + Seek>(mut reader: R, name: &Path) -> Result<Vec<Scan>> {
    let remaining = stream_remaining(&mut reader, name)?;
    let mut lines = Lines::new(reader, remaining);
    let mut scans = Vec::new();
    loop {
        let scan = read_one_scan(&mut lines, scans.len(), name)
            .map_err(|m| Error::invalid(name, format!("scan {}: {m}", scans.len())))?;
        match scan {
            Some(s) => scans.push(s),
            None => break,
        }
    }
    if scans.is_empty() {
        return Err(Error::invalid(name, "no scan in the file (empty PTX)"));
    }
    let stem = stem(name);
    let many = scans.len() > 1;
    for (i, s) in scans.iter_mut().enumerate() {
        s.name = if many {
            format!("{stem}-{i}")
        } else {
            stem.clone()
        };
        s.check_consistent().map_err(|m| Error::invalid(name, m))?;
    }
    Ok(scans)
}

/// Bytes from the reader's position to its end.
fn stream_remaining<R: Seek>(reader: &mut R, name: &Path) -> Result<u64> {
    let io = |e: std::io::Error| Error::io(name, e);
    let start = reader.stream_position().map_err(io)?;
    let end = reader.seek(SeekFrom::End(0)).map_err(io)?;
    reader.seek(SeekFrom::Start(start)).map_err(io)?;
    Ok(end.saturating_sub(start))
}

fn stem(name: &Path) -> String {
    name.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Reads one scan's header and points, or `None` at a clean end of file.
fn read_one_scan<R: Read>(
    lines: &mut Lines<R>,
    index: usize,
    name: &Path,
) -> std::result::Result<Option<Scan>, String> {
    let Some(first) = lines.next_nonempty()? else {
        return Ok(None);
    };
    let columns: u64 = first.parse().map_err(|_| {
        format!(
            "line {}: expected the column count, found {first:?}",
            lines.line_no
        )
    })?;
    let line_no = lines.line_no + 1;
    let rows: u64 = match lines.next_line()? {
        Some(l) => l
            .parse()
            .map_err(|_| format!("line {line_no}: expected the row count, found {l:?}"))?,
        None => return Err("truncated: file ends after the column count".into()),
    };
    let mut nums = Vec::with_capacity(8);
    let mut header = Vec::with_capacity(28);
    for (what, count) in [
        ("scanner position", 3),
        ("scanner x axis", 3),
        ("scanner y axis", 3),
        ("scanner z axis", 3),
        ("transform row 1", 4),
        ("transform row 2", 4),
        ("transform row 3", 4),
        ("transform row 4", 4),
    ] {
        lines.numbers(what, &mut nums)?;
        if nums.len() != count {
            return Err(format!(
                "line {}: the {what} needs {count} numbers, found {}",
                lines.line_no,
                nums.len()
            ));
        }
        header.extend_from_slice(&nums);
    }
    let m = &header[12..];
    let n = columns
        .checked_mul(rows)
        .filter(|n| n.saturating_mul(MIN_POINT_LINE_BYTES) <= lines.remaining)
        .ok_or_else(|| {
            format!(
                "truncated: {columns} x {rows} points cannot fit in the {} bytes left",
                lines.remaining
            )
        })?;
    let n = usize::try_from(n).map_err(|_| "too many points".to_string())?;
    if rows > u64::from(u32::MAX) || columns > u64::from(u32::MAX) {
        return Err(format!("{columns} x {rows} is too large a grid"));
    }
    let (pose, affine) = transform_of(m)?;
    if affine.is_some() {
        tracing::warn!(
            file = %name.display(),
            scan = index,
            "PTX transform is not rigid: applied to the points, scan pose left at identity"
        );
    }

    let mut points = Vec::with_capacity(n);
    let mut intensity = Vec::with_capacity(n);
    let mut row = Vec::with_capacity(n);
    let mut column = Vec::with_capacity(n);
    let mut color: Option<Vec<[u8; 3]>> = None;
    let mut width = None;
    for k in 0..n {
        let line_no = lines.line_no + 1;
        lines
            .numbers("points", &mut nums)
            .map_err(|m| format!("{m} (point {k} of {n})"))?;
        let w = *width.get_or_insert(nums.len());
        if nums.len() != w || !(w == 4 || w == 7) {
            return Err(format!(
                "line {line_no}: a point needs 4 or 7 numbers like the scan's first, found {}",
                nums.len()
            ));
        }
        if w == 7 && color.is_none() {
            color = Some(Vec::with_capacity(n));
        }
        let p = [nums[0], nums[1], nums[2]];
        if p == [0.0; 3] {
            continue;
        }
        let i = nums[3];
        if !(0.0..=1.0).contains(&i) {
            return Err(format!("line {line_no}: intensity {i} outside [0, 1]"));
        }
        if let Some(c) = color.as_mut() {
            let mut rgb = [0u8; 3];
            for (ch, v) in rgb.iter_mut().zip(&nums[4..7]) {
                if !(0.0..=255.0).contains(v) || v.fract() != 0.0 {
                    return Err(format!("line {line_no}: colour {v} is not 0..255"));
                }
                *ch = *v as u8;
            }
            c.push(rgb);
        }
        let p = match &affine {
            Some((a, t)) => {
                let q = a * Vector3::from(p) + t;
                [q.x, q.y, q.z]
            }
            None => p,
        };
        points.push(p);
        intensity.push(i as f32);
        // Column-major: k runs down the rows of a column, then on to the next column.
        row.push((k as u64 % rows) as u32);
        column.push((k as u64 / rows) as u32);
    }
    Ok(Some(Scan {
        points,
        intensity: Some(intensity),
        row: Some(row),
        column: Some(column),
        color,
        pose,
        ..Default::default()
    }))
}

/// The pose for a row-vector 4x4 transform (16 numbers, row by row), or, when it is not
/// rigid, identity and the affine map (column-vector matrix, translation) to apply.
#[allow(clippy::type_complexity)]
fn transform_of(
    m: &[f64],
) -> std::result::Result<(Isometry3<f64>, Option<(Matrix3<f64>, Vector3<f64>)>), String> {
    let at = |r: usize, c: usize| m[4 * r + c];
    if (0..3).any(|r| at(r, 3).abs() > RIGID_TOLERANCE) || (at(3, 3) - 1.0).abs() > RIGID_TOLERANCE
    {
        return Err(format!(
            "transform's last column is ({}, {}, {}, {}), expected (0, 0, 0, 1) \
             (row-vector convention: the translation is the last row)",
            at(0, 3),
            at(1, 3),
            at(2, 3),
            at(3, 3)
        ));
    }
    // p' = p M: the column-vector rotation is the transpose of the upper 3x3.
    let a = Matrix3::from_fn(|r, c| at(c, r));
    let t = Vector3::new(at(3, 0), at(3, 1), at(3, 2));
    let orthonormal = (a.transpose() * a - Matrix3::identity()).abs().max() <= RIGID_TOLERANCE;
    if orthonormal && a.determinant() > 0.0 {
        // Printed decimals leave the matrix slightly off: take the nearest rotation.
        let guess = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(a));
        let rotation = UnitQuaternion::from_matrix_eps(&a, 1e-15, 100, guess);
        let pose = Isometry3::from_parts(Translation3::from(t), rotation);
        Ok((pose, None))
    } else if a.determinant().abs() > 1e-12 {
        Ok((Isometry3::identity(), Some((a, t))))
    } else {
        Err("transform is singular".into())
    }
}

/// Reads a Leica PTS file (unstructured: a point count line, then `x y z [i [r g b]]` or
/// `x y z r g b` lines, possibly several such blocks) as one scan. PTS intensity runs from
/// −2048 to 2047 and maps linearly to [0, 1].
pub fn read_pts(path: &Path) -> Result<Vec<Scan>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    read_pts_from_reader(file, path)
}

/// Like [`read_pts`], from any seekable reader.
pub fn read_pts_from_reader<R: Read + Seek>(mut reader: R, name: &Path) -> Result<Vec<Scan>> {
    let remaining = stream_remaining(&mut reader, name)?;
    let mut lines = Lines::new(reader, remaining);
    let scan = read_pts_lines(&mut lines).map_err(|m| Error::invalid(name, m))?;
    let scan = Scan {
        name: stem(name),
        ..scan
    };
    scan.check_consistent()
        .map_err(|m| Error::invalid(name, m))?;
    Ok(vec![scan])
}

fn read_pts_lines<R: Read>(lines: &mut Lines<R>) -> std::result::Result<Scan, String> {
    let mut scan = Scan::default();
    let mut width = None;
    let mut nums = Vec::with_capacity(8);
    let mut blocks = 0;
    while let Some(first) = lines.next_nonempty()? {
        let count: u64 = first.parse().map_err(|_| {
            format!(
                "line {}: expected a point count, found {first:?} \
                 (more points than the previous count declares?)",
                lines.line_no
            )
        })?;
        if count.saturating_mul(MIN_POINT_LINE_BYTES - 2) > lines.remaining {
            return Err(format!(
                "truncated: {count} points cannot fit in the {} bytes left",
                lines.remaining
            ));
        }
        blocks += 1;
        scan.points.reserve(count as usize);
        for k in 0..count {
            let line_no = lines.line_no + 1;
            lines
                .numbers("points", &mut nums)
                .map_err(|m| format!("{m} (point {k} of {count})"))?;
            let w = *width.get_or_insert(nums.len());
            if nums.len() != w || ![3, 4, 6, 7].contains(&w) {
                return Err(format!(
                    "line {line_no}: a point needs 3, 4, 6 or 7 numbers like the first, found {}",
                    nums.len()
                ));
            }
            scan.points.push([nums[0], nums[1], nums[2]]);
            if w == 4 || w == 7 {
                let i = nums[3];
                if !(-2048.0..=2047.0).contains(&i) {
                    return Err(format!("line {line_no}: intensity {i} outside -2048..2047"));
                }
                scan.intensity
                    .get_or_insert_with(Vec::new)
                    .push(((i + 2048.0) / 4095.0) as f32);
            }
            if w >= 6 {
                let mut rgb = [0u8; 3];
                for (ch, v) in rgb.iter_mut().zip(&nums[w - 3..w]) {
                    if !(0.0..=255.0).contains(v) || v.fract() != 0.0 {
                        return Err(format!("line {line_no}: colour {v} is not 0..255"));
                    }
                    *ch = *v as u8;
                }
                scan.color.get_or_insert_with(Vec::new).push(rgb);
            }
        }
    }
    if blocks == 0 {
        return Err("no points (empty PTS)".into());
    }
    Ok(scan)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    const HEADER: &str = "2\n3\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n";

    fn read_text(text: &str) -> Result<Vec<Scan>> {
        read_from_reader(Cursor::new(text.as_bytes()), Path::new("t.ptx"))
    }

    #[test]
    fn rows_columns_and_missing_points() {
        // A 90° turn about z and a translation, in row-vector form.
        let text = format!(
            "{HEADER}0 1 0 0\n-1 0 0 0\n0 0 1 0\n10 20 30 1\n\
             1 0 0 0.5\n0 0 0 0.5\n2 0 0 0.25\n3 0 0 1\n0 0 0 0.5\n4 0 0 0\n"
        );
        let s = read_text(&text).expect("read").remove(0);
        assert_eq!(s.len(), 4);
        assert_eq!(s.row, Some(vec![0, 2, 0, 2]));
        assert_eq!(s.column, Some(vec![0, 0, 1, 1]));
        assert_eq!(s.intensity, Some(vec![0.5, 0.25, 1.0, 0.0]));
        let p = s.pose * nalgebra::Point3::new(1.0, 0.0, 0.0);
        assert!(
            (p - nalgebra::Point3::new(10.0, 21.0, 30.0)).norm() < 1e-12,
            "{p} {:?}",
            s.points
        );
    }

    #[test]
    fn non_rigid_transform_is_applied() {
        let text = format!(
            "{HEADER}1 0 0 0\n0 1 0 0\n0 0 2 0\n5 0 0 1\n{}",
            "1 1 1 0.5\n".repeat(6)
        );
        let s = read_text(&text).expect("read").remove(0);
        assert_eq!(s.pose, Isometry3::identity());
        assert_eq!(s.points[0], [6.0, 1.0, 2.0]);
    }

    #[test]
    fn bad_files_fail_cleanly() {
        let id = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";
        let short = format!("{HEADER}{id}1 0 0 0.5\n");
        assert!(
            read_text(&short)
                .expect_err("must fail")
                .to_string()
                .contains("truncated")
        );
        let bright = format!("{HEADER}{id}{}", "1 0 0 1.5\n".repeat(6));
        assert!(
            read_text(&bright)
                .expect_err("must fail")
                .to_string()
                .contains("outside [0, 1]")
        );
        let huge = format!("99999999999\n99999999999\n{}{id}", &HEADER[4..]);
        assert!(
            read_text(&huge)
                .expect_err("must fail")
                .to_string()
                .contains("cannot fit")
        );
        assert!(
            read_text("")
                .expect_err("must fail")
                .to_string()
                .contains("empty")
        );
        assert!(read_text(&"9".repeat(10_000)).is_err());
    }

    #[test]
    fn pts_blocks_and_intensity() {
        let text = "2\n1 2 3 -2048 1 2 3\n4 5 6 2047 4 5 6\n1\n7 8 9 0 7 8 9\n";
        let s = read_pts_from_reader(Cursor::new(text.as_bytes()), Path::new("t.pts"))
            .expect("read")
            .remove(0);
        assert_eq!(s.len(), 3);
        assert_eq!(s.intensity.as_ref().map(|v| v[0]), Some(0.0));
        assert_eq!(s.intensity.as_ref().map(|v| v[1]), Some(1.0));
        assert_eq!(s.color.as_ref().map(|c| c[2]), Some([7, 8, 9]));
    }
}
