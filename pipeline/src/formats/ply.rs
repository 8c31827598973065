//! PLY point clouds (ascii and binary, through `ply-rs-bw`): reading the vertex element into a
//! [`Scan`] and writing binary little-endian PLY with per-point time.
//!
//! Reading streams vertices one at a time into the scan's columns (no per-vertex map), after
//! checking the declared counts against the bytes the file has. Property names accepted:
//! - coordinates `x y z` (required, any scalar type);
//! - time: `time`, `timestamp`, `gps_time`, `t` (seconds, kept as they are);
//! - intensity: `intensity`, `scalar_intensity`, `reflectance`; `uchar` maps by /255, `ushort`
//!   by /65535, other types are kept when all values lie in [0, 1] and otherwise mapped
//!   linearly from their observed [min, max] to [0, 1] (PLY says nothing of the range);
//! - colour: `red green blue` (or `diffuse_*`): 8-bit integer types as they are (values must
//!   lie in 0..=255), `ushort` by its top 8 bits, floats in [0, 1] scaled by 255;
//! - `row` and `column` (or `col`): non-negative integers.
//!
//! Other properties and other elements (faces) are ignored. The writer writes `x y z` as
//! double, `intensity` float, `time` double, `red green blue` uchar, `row column` uint, each
//! only when the scan has it.

use crate::error::{Error, Result};
use crate::scan::Scan;
use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{
    ElementDef, Encoding, Header, Property, PropertyAccess, PropertyAccessResult, PropertyDef,
    PropertyType, ScalarType,
};
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::Path;

/// Time property names, in order of preference.
pub const TIME_NAMES: [&str; 4] = ["time", "timestamp", "gps_time", "t"];

/// Intensity property names.
pub const INTENSITY_NAMES: [&str; 3] = ["intensity", "scalar_intensity", "reflectance"];

/// Element names taken as the point list.
const VERTEX_NAMES: [&str; 4] = ["vertex", "vertices", "point", "points"];

/// What a vertex property means to flyscan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    X,
    Y,
    Z,
    Time,
    Intensity,
    Red,
    Green,
    Blue,
    Row,
    Column,
}

impl Role {
    fn of(name: &str) -> Option<Role> {
        Some(match name {
            "x" => Role::X,
            "y" => Role::Y,
            "z" => Role::Z,
            n if TIME_NAMES.contains(&n) => Role::Time,
            n if INTENSITY_NAMES.contains(&n) => Role::Intensity,
            "red" | "diffuse_red" => Role::Red,
            "green" | "diffuse_green" => Role::Green,
            "blue" | "diffuse_blue" => Role::Blue,
            "row" => Role::Row,
            "column" | "col" => Role::Column,
            _ => return None,
        })
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// One vertex as the parser fills it: every role's value as f64 (exact for all PLY scalars
/// except 64-bit integers, which PLY does not have).
#[derive(Debug, Clone, Copy, Default)]
struct VertexIn {
    values: [f64; 10],
}

impl PropertyAccess for VertexIn {
    fn new() -> Self {
        VertexIn::default()
    }

    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        let Some(role) = Role::of(name) else {
            return PropertyAccessResult::Ignored;
        };
        let v = match property {
            Property::Char(v) => f64::from(v),
            Property::UChar(v) => f64::from(v),
            Property::Short(v) => f64::from(v),
            Property::UShort(v) => f64::from(v),
            Property::Int(v) => f64::from(v),
            Property::UInt(v) => f64::from(v),
            Property::Float(v) => f64::from(v),
            Property::Double(v) => v,
            _ => return PropertyAccessResult::UnsupportedType,
        };
        self.values[role.index()] = v;
        PropertyAccessResult::Set
    }
}

/// An element the reader skips (faces and the like before the vertices).
struct Skip;

impl PropertyAccess for Skip {
    fn new() -> Self {
        Skip
    }
}

/// Reads a PLY file as one scan named after the file stem.
pub fn read(path: &Path) -> Result<Vec<Scan>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    read_from_reader(file, path)
}

/// Reads PLY data from any seekable reader; `name` names it in errors.
pub fn read_from_reader<R: Read + Seek>(mut reader: R, name: &Path) -> Result<Vec<Scan>> {
    let io = |e: std::io::Error| Error::io(name, e);
    let start = reader.stream_position().map_err(io)?;
    let file_len = reader.seek(SeekFrom::End(0)).map_err(io)?;
    reader.seek(SeekFrom::Start(start)).map_err(io)?;
    let mut buffered = ply_rs_bw::parser::Reader::new(BufReader::new(reader));
    let parser = Parser::<VertexIn>::new();
    let header = parser
        .read_header(&mut buffered)
        .map_err(|e| Error::invalid(name, format!("not a readable PLY header: {e}")))?;
    let body_start = buffered.get_mut().stream_position().map_err(io)?;
    let mut remaining = file_len.saturating_sub(body_start);

    let Some(vertex_key) = header
        .elements
        .keys()
        .find(|k| VERTEX_NAMES.contains(&k.as_str()))
        .cloned()
    else {
        return Err(Error::invalid(name, "no vertex element: not a point cloud"));
    };
    let skip_parser = Parser::<Skip>::new();
    for (key, def) in &header.elements {
        let min_len = min_element_len(def, header.encoding);
        let needed = (def.count as u64).saturating_mul(min_len);
        if needed > remaining {
            return Err(Error::invalid(
                name,
                format!(
                    "truncated: element {key} declares {} entries (at least {needed} bytes), \
                     {remaining} bytes remain",
                    def.count
                ),
            ));
        }
        remaining -= needed;
        if *key == vertex_key {
            break;
        }
        // An element with no properties takes no bytes in binary: nothing to skip.
        if min_len == 0 {
            continue;
        }
        for i in 0..def.count {
            read_one(&skip_parser, &mut buffered, def, header.encoding).map_err(|e| {
                Error::invalid(name, format!("element {key} entry {i} unreadable: {e}"))
            })?;
        }
    }
    let def = &header.elements[&vertex_key];
    let roles = vertex_roles(def).map_err(|m| Error::invalid(name, m))?;
    let scan = read_vertices(&parser, &mut buffered, def, &header, &roles)
        .map_err(|m| Error::invalid(name, m))?;
    let mut scan = scan;
    scan.name = name
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    scan.check_consistent()
        .map_err(|m| Error::invalid(name, m))?;
    Ok(vec![scan])
}

/// The fewest bytes one entry of `def` can take: binary sizes (a list at least its length
/// field), or for ascii one character per value and separator, and at least a newline.
fn min_element_len(def: &ElementDef, encoding: Encoding) -> u64 {
    match encoding {
        Encoding::Ascii => (2 * def.properties.len() as u64).max(1),
        _ => def
            .properties
            .values()
            .map(|p| match &p.data_type {
                PropertyType::Scalar(t) => scalar_len(t),
                PropertyType::List(index, _) => scalar_len(index),
            })
            .sum(),
    }
}

fn scalar_len(t: &ScalarType) -> u64 {
    match t {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    }
}

/// Reads one entry of `def` in the file's encoding.
fn read_one<E: PropertyAccess, T: BufRead>(
    parser: &Parser<E>,
    reader: &mut ply_rs_bw::parser::Reader<T>,
    def: &ElementDef,
    encoding: Encoding,
) -> std::io::Result<E> {
    match encoding {
        Encoding::Ascii => {
            let mut line = String::new();
            if reader.get_mut().read_line(&mut line)? == 0 {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::UnexpectedEof,
                    "file ends early",
                ));
            }
            Ok(parser.read_ascii_element(&line, def)?)
        }
        Encoding::BinaryLittleEndian => {
            Ok(parser.read_little_endian_element(reader.get_mut(), def)?)
        }
        Encoding::BinaryBigEndian => Ok(parser.read_big_endian_element(reader.get_mut(), def)?),
    }
}

/// The declared scalar type of each role the vertex element has; errors on missing
/// coordinates, list-typed roles and two properties with one role.
fn vertex_roles(def: &ElementDef) -> std::result::Result<[Option<ScalarType>; 10], String> {
    let mut roles: [Option<ScalarType>; 10] = Default::default();
    let mut names: [&str; 10] = [""; 10];
    for (key, prop) in &def.properties {
        let Some(role) = Role::of(key) else { continue };
        let PropertyType::Scalar(t) = &prop.data_type else {
            return Err(format!(
                "vertex property {key} is a list, expected a scalar"
            ));
        };
        if roles[role.index()].is_some() {
            return Err(format!(
                "vertex properties {} and {key} both give the {role:?}",
                names[role.index()]
            ));
        }
        roles[role.index()] = Some(t.clone());
        names[role.index()] = key;
    }
    for (role, axis) in [(Role::X, "x"), (Role::Y, "y"), (Role::Z, "z")] {
        if roles[role.index()].is_none() {
            return Err(format!("vertex element has no {axis} property"));
        }
    }
    let colours = [Role::Red, Role::Green, Role::Blue]
        .iter()
        .filter(|r| roles[r.index()].is_some())
        .count();
    if colours != 0 && colours != 3 {
        return Err("vertex colour needs all of red, green and blue".into());
    }
    if roles[Role::Row.index()].is_some() != roles[Role::Column.index()].is_some() {
        return Err("vertex has row without column or column without row".into());
    }
    Ok(roles)
}

/// Streams the vertex element into scan columns.
fn read_vertices<T: BufRead>(
    parser: &Parser<VertexIn>,
    reader: &mut ply_rs_bw::parser::Reader<T>,
    def: &ElementDef,
    header: &Header,
    roles: &[Option<ScalarType>; 10],
) -> std::result::Result<Scan, String> {
    let n = def.count;
    let has = |r: Role| roles[r.index()].is_some();
    let mut points = Vec::with_capacity(n);
    let mut time = has(Role::Time).then(|| Vec::with_capacity(n));
    let mut intensity = has(Role::Intensity).then(|| Vec::<f64>::with_capacity(n));
    let mut color = has(Role::Red).then(|| Vec::with_capacity(n));
    let mut row_col = has(Role::Row).then(|| Vec::with_capacity(n));
    let colour_type = roles[Role::Red.index()].clone();
    for i in 0..n {
        let v = read_one(parser, reader, def, header.encoding)
            .map_err(|e| format!("vertex {i} of {n} unreadable: {e}"))?;
        let get = |r: Role| v.values[r.index()];
        points.push([get(Role::X), get(Role::Y), get(Role::Z)]);
        if let Some(t) = time.as_mut() {
            t.push(get(Role::Time));
        }
        if let Some(s) = intensity.as_mut() {
            s.push(get(Role::Intensity));
        }
        if let (Some(c), Some(t)) = (color.as_mut(), colour_type.as_ref()) {
            let mut rgb = [0u8; 3];
            for (k, r) in [Role::Red, Role::Green, Role::Blue].into_iter().enumerate() {
                rgb[k] = colour_u8(get(r), t)
                    .ok_or_else(|| format!("vertex {i} has colour {} out of range", get(r)))?;
            }
            c.push(rgb);
        }
        if let Some(rc) = row_col.as_mut() {
            let (row, col) = (get(Role::Row), get(Role::Column));
            let index = |v: f64| {
                (v >= 0.0 && v <= f64::from(u32::MAX) && v.fract() == 0.0).then_some(v as u32)
            };
            match (index(row), index(col)) {
                (Some(r), Some(c)) => rc.push((r, c)),
                _ => return Err(format!("vertex {i} has row/column {row}/{col}")),
            }
        }
    }
    let intensity =
        intensity.map(|v| normalise_intensity(v, roles[Role::Intensity.index()].as_ref()));
    let (row, column) = match row_col {
        Some(rc) => {
            let (r, c): (Vec<u32>, Vec<u32>) = rc.into_iter().unzip();
            (Some(r), Some(c))
        }
        None => (None, None),
    };
    Ok(Scan {
        points,
        intensity: intensity.transpose()?,
        time_s: time,
        color,
        row,
        column,
        ..Default::default()
    })
}

/// One colour channel as 8 bits, by its declared type (see the module comment).
fn colour_u8(v: f64, t: &ScalarType) -> Option<u8> {
    match t {
        ScalarType::UShort => Some((v as u16 >> 8) as u8),
        ScalarType::Float | ScalarType::Double => {
            (0.0..=1.0).contains(&v).then(|| (v * 255.0).round() as u8)
        }
        _ => (0.0..=255.0).contains(&v).then_some(v as u8),
    }
}

/// Intensity mapped to [0, 1] by its declared type (see the module comment).
fn normalise_intensity(
    v: Vec<f64>,
    t: Option<&ScalarType>,
) -> std::result::Result<Vec<f32>, String> {
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(format!("vertex {i} has a non-finite intensity {}", v[i]));
    }
    let (lo, hi) = v
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
            (lo.min(x), hi.max(x))
        });
    let map: Box<dyn Fn(f64) -> f64> = match t {
        Some(ScalarType::UChar) => Box::new(|x| x / 255.0),
        Some(ScalarType::UShort) => Box::new(|x| x / 65535.0),
        _ if lo >= 0.0 && hi <= 1.0 => Box::new(|x| x),
        _ if hi > lo => Box::new(move |x| (x - lo) / (hi - lo)),
        // All equal and outside [0, 1]: no range to map from.
        _ => Box::new(|_| 1.0),
    };
    Ok(v.into_iter()
        .map(|x| map(x).clamp(0.0, 1.0) as f32)
        .collect())
}

/// One vertex as the writer reads it.
#[derive(Debug, Clone, Copy, Default)]
struct VertexOut {
    xyz: [f64; 3],
    intensity: f32,
    time: f64,
    rgb: [u8; 3],
    row: u32,
    column: u32,
}

impl PropertyAccess for VertexOut {
    fn new() -> Self {
        VertexOut::default()
    }

    fn get_double(&self, name: &str) -> Option<f64> {
        match name {
            "x" => Some(self.xyz[0]),
            "y" => Some(self.xyz[1]),
            "z" => Some(self.xyz[2]),
            "time" => Some(self.time),
            _ => None,
        }
    }

    fn get_float(&self, name: &str) -> Option<f32> {
        (name == "intensity").then_some(self.intensity)
    }

    fn get_uchar(&self, name: &str) -> Option<u8> {
        match name {
            "red" => Some(self.rgb[0]),
            "green" => Some(self.rgb[1]),
            "blue" => Some(self.rgb[2]),
            _ => None,
        }
    }

    fn get_uint(&self, name: &str) -> Option<u32> {
        match name {
            "row" => Some(self.row),
            "column" => Some(self.column),
            _ => None,
        }
    }
}

/// Writes `scan` as binary little-endian PLY, atomically. Points are written as they are:
/// PLY has no scan pose, so a non-identity pose is not stored (a warning says so).
pub fn write(path: &Path, scan: &Scan) -> Result<()> {
    scan.check_consistent()
        .map_err(|m| Error::invalid(path, format!("cannot write this scan: {m}")))?;
    if scan.pose != nalgebra::Isometry3::identity() {
        tracing::warn!(file = %path.display(), "PLY has no scan pose: the pose is not written");
    }
    let mut vertex = ElementDef::new("vertex".to_string());
    vertex.count = scan.len();
    let mut add = |n: &str, t: ScalarType| {
        vertex.properties.insert(
            n.to_string(),
            PropertyDef::new(n.to_string(), PropertyType::Scalar(t)),
        );
    };
    for axis in ["x", "y", "z"] {
        add(axis, ScalarType::Double);
    }
    if scan.intensity.is_some() {
        add("intensity", ScalarType::Float);
    }
    if scan.time_s.is_some() {
        add("time", ScalarType::Double);
    }
    if scan.color.is_some() {
        for c in ["red", "green", "blue"] {
            add(c, ScalarType::UChar);
        }
    }
    if scan.row.is_some() && scan.column.is_some() {
        add("row", ScalarType::UInt);
        add("column", ScalarType::UInt);
    }
    let mut header = Header::new();
    header.encoding = Encoding::BinaryLittleEndian;
    header.comments.push(format!(
        "flyscan scan {}",
        scan.name.replace(['\n', '\r'], " ")
    ));
    header.elements.insert("vertex".to_string(), vertex);
    let writer = ply_rs_bw::writer::Writer::<VertexOut>::new();
    super::write_atomically_with(path, |out| {
        writer.write_header(out, &header)?;
        let def = &header.elements["vertex"];
        for i in 0..scan.len() {
            let v = VertexOut {
                xyz: scan.points[i],
                intensity: scan.intensity.as_ref().map_or(0.0, |v| v[i]),
                time: scan.time_s.as_ref().map_or(0.0, |t| t[i]),
                rgb: scan.color.as_ref().map_or([0; 3], |c| c[i]),
                row: scan.row.as_ref().map_or(0, |r| r[i]),
                column: scan.column.as_ref().map_or(0, |c| c[i]),
            };
            writer.write_little_endian_element(out, &v, def)?;
        }
        out.flush()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    fn read_bytes(bytes: &[u8]) -> Result<Vec<Scan>> {
        read_from_reader(Cursor::new(bytes), Path::new("t.ply"))
    }

    #[test]
    fn ascii_with_time_and_colour() {
        let text = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
                    property float z\nproperty double timestamp\nproperty uchar intensity\n\
                    property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n\
                    1 2 3 1700000000.5 255 1 2 3\n4 5 6 1700000000.25 0 4 5 6\n";
        let scans = read_bytes(text.as_bytes()).expect("read");
        let s = &scans[0];
        assert_eq!(s.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(s.time_s, Some(vec![1_700_000_000.5, 1_700_000_000.25]));
        assert_eq!(s.intensity, Some(vec![1.0, 0.0]));
        assert_eq!(s.color, Some(vec![[1, 2, 3], [4, 5, 6]]));
        assert_eq!(s.first_time_reversal(), Some(1));
    }

    #[test]
    fn rejects_what_it_cannot_use() {
        let head = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n";
        let no_z = format!("{head}end_header\n1 2\n");
        assert!(
            read_bytes(no_z.as_bytes())
                .expect_err("must fail")
                .to_string()
                .contains("no z")
        );
        let mut nan =
            b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty double x\n\
                        property double y\nproperty double z\nend_header\n"
                .to_vec();
        for v in [1.0, 2.0, 3.0, 4.0, f64::NAN, 6.0] {
            nan.extend(v.to_le_bytes());
        }
        let e = read_bytes(&nan).expect_err("must fail").to_string();
        assert!(e.contains("point 1"), "{e}");
        let two_times = format!(
            "{head}property float z\nproperty double t\nproperty double time\nend_header\n1 2 3 4 5\n"
        );
        assert!(
            read_bytes(two_times.as_bytes())
                .expect_err("must fail")
                .to_string()
                .contains("both")
        );
        let short = "ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\n\
                     property double x\nproperty double y\nproperty double z\nend_header\n";
        assert!(
            read_bytes(short.as_bytes())
                .expect_err("must fail")
                .to_string()
                .contains("truncated")
        );
        assert!(read_bytes(b"plx\n").is_err());
    }

    #[test]
    fn round_trip_is_exact() {
        let scan = Scan {
            name: "r".into(),
            points: vec![[1.0e5 + 0.123_456_789, -2.0, 3.5], [0.0, 1.0, 2.0]],
            intensity: Some(vec![0.25, 1.0]),
            time_s: Some(vec![1.7e9 + 1e-6, 1.7e9 + 2e-6]),
            color: Some(vec![[1, 2, 3], [250, 251, 252]]),
            row: Some(vec![7, 8]),
            column: Some(vec![9, 10]),
            ..Default::default()
        };
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("r.ply");
        write(&path, &scan).expect("write");
        let back = read(&path).expect("read").remove(0);
        assert_eq!(back, scan);
    }
}
