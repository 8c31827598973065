//! Tests of the reader and the writer together: round trips, crafted files, garbage.

use super::read::Range01;
use super::write::{content_digest, guid, write_prototype};
use super::*;
use crate::scan::Scan;
use ::e57::{E57Writer, Record, RecordDataType, RecordName, RecordValue};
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
    let back = read_from_reader(Cursor::new(buf.into_inner()), Path::new("rel.e57")).expect("read");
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
