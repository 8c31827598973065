//! Writing flyscan's scans as E57: the prototype each scan's fields need, the pose, and
//! deterministic GUIDs (the same scans give the same bytes), through a temporary sibling.

use super::e57_error;
use crate::error::{Error, Result};
use crate::formats::temporary_sibling;
use crate::scan::Scan;
use ::e57::{
    E57Writer, Quaternion, Record, RecordDataType, RecordName, RecordValue, Transform, Translation,
};
use nalgebra::Isometry3;
use std::io::{Read, Seek, Write};
use std::path::Path;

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

pub(super) fn write_prototype(scan: &Scan) -> Vec<Record> {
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
pub(super) fn content_digest(scans: &[Scan]) -> u64 {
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
pub(super) fn guid(digest: u64, salt: u64) -> String {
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
